"""Lattice files: a small JSON format for control nets and lattices of cells.

    {
      "format": "birffd-lattice", "version": 1,
      "units": "mm",                               # "box": fractions of the rest box
      "control_points": [[[[x, y, z], ...]]],      # (2, 2, 2, 3) indexed [i][j][k], or 8 points
      "free_weights": [w000, w100, w010, w001],    # optional, default all 1
      "rest_box": [[x, y, z], [x, y, z]],          # optional: world (lo, hi) of the cube [0,1]^3
      "weights": [[[w000, w001], [w010, w011]], [[w100, w101], [w110, w111]]],  # optional
      "kind": "111",                               # optional: 111, 112, 121, 211
      "name": "...", "description": "...", "metadata": {...}   # optional
    }

Control points `(L+1, M+1, N+1, 3)` larger than `(2, 2, 2)` (or `"kind"` "plane" or
"column") are a lattice of `L x M x N` glued cells (`solve_lattice`): `free_weights` are
cell (0, 0, 0)'s, and it may have `"multipliers"` (three lists of L, M, N numbers),
`"outside": "identity" | "none"`, `"weights"` per cell `(L, M, N, 2, 2, 2)`, `"apex"`
(`[x, y, z]`: a column lattice's finite apex, checked: every s- and t-plane passes through
it) and `"rest"` (rest positions `(L+1, M+1, N+1, 3)` other than the regular grid of the
rest box, e.g. a finite apex's frustum: `D = φ ∘ φ_rest⁻¹`; in box units with the control
points).

or a chain, `{"format": "birffd-lattice", "version": 1, "chain": [member, ...]}`, whose
members (applied first to last) are such documents, bundled names or paths relative to the
file. Numbers may be JSON numbers or exact rational strings such as "-208/157". Solved
`weights` and `kind` present in a file are checked against a fresh solve.

Without a `rest_box` a map rests on the box of the volume it is applied to. With
`"units": "box"` the control points are fractions of the rest box (`[0, 0, 0]` its low
corner, `[1, 1, 1]` its high corner): converted at load when the file has a `rest_box`,
else loaded as a `BoxLattice` that `warp` and friends resolve against the input's box.
"""

from __future__ import annotations

import json
import math
import os
from fractions import Fraction
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike

from ..io.atomic import atomic_write_text
from .cells import BirationalLattice, solve_lattice
from .chain import Chain, compose
from .errors import HintedError
from .hints import Box
from .solver import BirationalFFD, NotBirationalError, as_box, solve

FORMAT = "birffd-lattice"
VERSION = 1
BOX_UNITS = "box"
META_FIELDS = ("units", "name", "description", "metadata")
KNOWN_FIELDS = {
    "format",
    "version",
    "control_points",
    "free_weights",
    "weights",
    "kind",
    "rest_box",
    "chain",
    "multipliers",
    "outside",
    "apex",
    "rest",
    *META_FIELDS,
}
LATTICE_KINDS = ("plane", "column")
OUTSIDE = ("none", "identity")
UNIT_BOX = (np.zeros(3), np.ones(3))
CHAIN_FIELDS = {"format", "version", "chain", "name", "description", "metadata"}
MAX_CHAIN_DEPTH = 32
WEIGHT_RTOL = 1e-9
UNRESOLVED = (
    "this net is in box units and has no rest box yet: call on_box((lo, hi)) or "
    "with_rest_box((lo, hi)), or warp it (the input's box is used)"
)


class LatticeFileError(HintedError, ValueError):
    """A lattice file is missing, unreadable or invalid; the message names the file (and a
    `hint`, where there is one, what to give instead)."""


def _number(value, where: str, path: str) -> float:
    if isinstance(value, bool):
        raise LatticeFileError(f"{path}: {where} must be a number, got {value!r}")
    if isinstance(value, int | float):
        try:
            out = float(value)
        except OverflowError:
            out = math.inf
    elif isinstance(value, str):
        try:
            # Decimal text through float() (a huge exponent such as "1e999999999" would make
            # Fraction build a gigantic integer); only "p/q" goes through Fraction (exact).
            text = value.strip()
            out = float(Fraction(text)) if "/" in text else float(text)
        except OverflowError:
            out = math.inf
        except (ValueError, ZeroDivisionError):
            raise LatticeFileError(
                f"{path}: {where} must be a number or a rational like '3/4', got {value!r}"
            ) from None
    else:
        raise LatticeFileError(f"{path}: {where} must be a number, got {type(value).__name__}")
    if not math.isfinite(out):
        raise LatticeFileError(
            f"{path}: {where} is not finite ({value!r}: beyond float64's range)"
            if math.isinf(out)
            else f"{path}: {where} is not finite ({value!r})"
        )
    return out


def _nested(value, where: str, path: str) -> np.ndarray:
    def convert(v, loc):
        if isinstance(v, list):
            return [convert(x, f"{loc}[{n}]") for n, x in enumerate(v)]
        return _number(v, loc, path)

    nested = convert(value, where)
    try:
        return np.asarray(nested, dtype=float)
    except ValueError:
        raise LatticeFileError(f"{path}: {where} is a ragged list") from None


def _array(value, shape_options, where: str, path: str) -> np.ndarray:
    arr = _nested(value, where, path)
    for shape in shape_options:
        if arr.shape == shape:
            return arr
    want = " or ".join(str(s) for s in shape_options)
    raise LatticeFileError(f"{path}: {where} must have shape {want}, got {arr.shape}")


def cell_weights(lat: BirationalLattice) -> np.ndarray:
    """The solved weights of every cell, `(L, M, N, 2, 2, 2)`."""
    nl, nm, nn = lat.cells
    return np.array(
        [[[lat.cell(a, b, c).weights for c in range(nn)] for b in range(nm)] for a in range(nl)]
    )


def lattice_multipliers(lat: BirationalLattice) -> list[list[float]]:
    """The `multipliers` that rebuild `lat`'s slabs (`solve_lattice`): slab `a` of axis `m`
    is the ratio of cell `a e_m`'s free weight `m` to its `w000` (slab 0 unused: 1)."""
    out = []
    for m, count in enumerate(lat.cells):
        row = [1.0]
        for a in range(1, count):
            key = [0, 0, 0]
            key[m] = a
            free = lat.cell(*key).free_weights
            row.append(float(free[m + 1] / free[0]))
        out.append(row)
    return out


def relattice(lat: BirationalLattice, control_points, rest_box, moved=None) -> BirationalLattice:
    """`lat`'s free weights, multipliers and `outside` on other vertices and rest box; its
    rest positions and apex, where it has them, go through `moved` (the affine map that
    took its vertices to `control_points`)."""
    rest = None if lat.rest_lattice is None else moved(lat.rest)
    return solve_lattice(
        control_points,
        lat.free_weights,
        rest,
        rest_box=rest_box,
        multipliers=lattice_multipliers(lat),
        outside=lat.outside,
        apex=None if lat.apex is None else moved(lat.apex),
    )


def _with_details(ffd, details: dict):
    object.__setattr__(ffd, "details", details)
    return ffd


class BoxLattice:
    """A net or lattice in box units: control points are fractions of a rest box not known
    yet.

    Solved on the unit box when built (birationality, kind and weights do not change
    under the affine map from the unit box to a rest box), so an invalid net fails early.
    `on_box(box)` is the map on a box; `warp` and friends resolve it on the input's
    axis-aligned world box (`birffd_cl.engine.warp.resolve`). Fractions larger than
    `(2, 2, 2, 3)`, or `lattice=True`, make a `BirationalLattice` (`solve_lattice`).
    """

    rest_box = None

    def __init__(
        self,
        fractions: ArrayLike,  # (2, 2, 2, 3), or a lattice's (L + 1, M + 1, N + 1, 3)
        free_weights: ArrayLike | None = None,
        *,
        details: dict | None = None,
        multipliers: ArrayLike | None = None,
        outside: str = "none",
        lattice: bool = False,
        rest: ArrayLike | None = None,
        apex: ArrayLike | None = None,
    ) -> None:
        cp = np.asarray(fractions, dtype=float)
        self.unit: BirationalFFD | BirationalLattice
        if lattice or cp.shape != (2, 2, 2, 3):
            self.unit = solve_lattice(
                cp,
                free_weights,
                rest,
                rest_box=UNIT_BOX,
                multipliers=multipliers,
                outside=outside,
                apex=apex,
            )
        else:
            self.unit = solve(cp, free_weights)
        self.details = dict(details or {})

    @property
    def is_lattice(self) -> bool:
        return isinstance(self.unit, BirationalLattice)

    @property
    def fractions(self) -> np.ndarray:
        """Control points (`(2, 2, 2, 3)`, or a lattice's vertices) as fractions of the rest
        box."""
        return self.unit.control_points

    @property
    def free_weights(self) -> np.ndarray:
        return self.unit.free_weights

    @property
    def weights(self) -> np.ndarray:
        """The solved weights (the same on every rest box); a lattice's per cell."""
        return cell_weights(self.unit) if self.is_lattice else self.unit.weights

    @property
    def kind(self) -> str:
        return self.unit.kind

    @property
    def maps(self) -> tuple[BoxLattice, ...]:
        return (self,)

    def on_box(self, box: Box) -> BirationalFFD | BirationalLattice:
        """The map on the rest box `(lo, hi)`: control points `lo + fraction (hi - lo)`."""
        lo, hi = as_box(box)
        cp = lo + self.fractions * (hi - lo)
        if isinstance(self.unit, BirationalLattice):
            out = relattice(self.unit, cp, (lo, hi), lambda x: lo + x * (hi - lo))
        else:
            out = solve(cp, self.free_weights, rest_box=(lo, hi))
        return _with_details(out, {**getattr(out, "details", {}), **self.details})

    def with_rest_box(self, rest_box: Box | None) -> BoxLattice | BirationalFFD | BirationalLattice:
        """`on_box(rest_box)`; `None` keeps the net unresolved."""
        return self if rest_box is None else self.on_box(rest_box)

    def _resolved_box(self):
        raise ValueError(UNRESOLVED)

    def bounds(self, direction: ArrayLike | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Not known before the rest box is: raises `ValueError`."""
        raise ValueError(UNRESOLVED)

    def __repr__(self) -> str:
        if self.is_lattice:
            return f"BoxLattice(kind={self.kind!r}, cells={self.unit.cells})"
        return f"BoxLattice(kind={self.kind!r}, weights={self.weights.round(6).tolist()})"


Lattice = BirationalFFD | BirationalLattice | BoxLattice | Chain
"""What a lattice file loads as."""


def _rest_box(value, where: str) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = _array(value, [(2, 3)], "rest_box", where)
    bad = [axis for axis, a, b in zip("xyz", lo, hi, strict=True) if not b > a]
    if bad:
        raise LatticeFileError(
            f"{where}: rest_box [lo, hi] needs lo < hi on every axis, not so on "
            f"{', '.join(bad)} (lo={lo.tolist()}, hi={hi.tolist()})"
        )
    return as_box((lo, hi))


def _check_header(doc, where: str) -> dict:
    """Checks shared by nets and chains; returns the metadata fields present."""
    if not isinstance(doc, dict):
        raise LatticeFileError(f"{where}: the top level must be a JSON object")
    unknown = sorted(set(doc) - KNOWN_FIELDS)
    if unknown:
        raise LatticeFileError(
            f"{where}: unknown field(s) {', '.join(unknown)}; allowed: "
            + ", ".join(sorted(KNOWN_FIELDS))
            + " (put anything else under 'metadata')"
        )
    if doc.get("format", FORMAT) != FORMAT:
        raise LatticeFileError(f"{where}: 'format' must be {FORMAT!r}, got {doc['format']!r}")
    version = doc.get("version", VERSION)
    if version != VERSION:
        raise LatticeFileError(f"{where}: unsupported version {version!r} (this reads {VERSION})")
    for key in ("units", "name", "description", "kind"):
        if key in doc and not isinstance(doc[key], str):
            raise LatticeFileError(f"{where}: '{key}' must be a string")
    if "metadata" in doc and not isinstance(doc["metadata"], dict):
        raise LatticeFileError(f"{where}: 'metadata' must be an object")
    return {k: doc[k] for k in META_FIELDS if k in doc}


def _control_points(value, where: str) -> np.ndarray:
    """`(2, 2, 2, 3)` (or 8 points) for a net, `(L+1, M+1, N+1, 3)` for a lattice."""
    cp = _nested(value, "control_points", where)
    if cp.shape == (8, 3):
        return cp.reshape(2, 2, 2, 3)
    if cp.ndim != 4 or cp.shape[-1] != 3 or min(cp.shape[:3]) < 2:
        raise LatticeFileError(
            f"{where}: control_points must have shape (2, 2, 2, 3), (8, 3) or, for a lattice "
            f"of cells, (L+1, M+1, N+1, 3) with every size >= 2, got {cp.shape}"
        )
    return cp


def _multipliers(value, cells, where: str) -> list[np.ndarray]:
    if not isinstance(value, list) or len(value) != 3:
        raise LatticeFileError(
            f"{where}: 'multipliers' must be three lists (of {cells[0]}, "
            f"{cells[1]} and {cells[2]} numbers: one per slab of s, t, u)"
        )
    out = []
    for m, (row, count) in enumerate(zip(value, cells, strict=True)):
        arr = _array(row, [(count,)], f"multipliers[{m}]", where)
        if not np.all(arr > 0):
            raise LatticeFileError(
                f"{where}: multipliers[{m}] must be positive, got {arr.tolist()}"
            )
        out.append(arr)
    return out


def _check_weights(doc: dict, ffd, where: str) -> None:
    """Stored `weights` against the fresh solve (a lattice's per cell)."""
    if doc.get("weights") is None:
        return
    solved = ffd.weights if isinstance(ffd, BirationalFFD | BoxLattice) else cell_weights(ffd)
    stored = _array(doc["weights"], [solved.shape], "weights", where)
    if np.allclose(stored, solved, rtol=WEIGHT_RTOL, atol=0):
        return
    worst = np.unravel_index(np.argmax(np.abs(stored / solved - 1)), solved.shape)
    cell = f"cell {tuple(int(v) for v in worst[:3])} " if len(worst) > 3 else ""
    raise LatticeFileError(
        f"{where}: stored weight {cell}w{''.join(map(str, worst[-3:]))} = {stored[worst]!r} "
        f"differs from the solved {solved[worst]!r}"
    )


def _parse(doc, where: str, base: Path, stack: tuple, sources: list | None) -> Lattice:
    meta = _check_header(doc, where)
    if "chain" in doc:
        return _parse_chain(doc, where, base, stack, sources)
    if "control_points" not in doc:
        raise LatticeFileError(f"{where}: missing field 'control_points'")
    cp = _control_points(doc["control_points"], where)
    is_lattice = cp.shape != (2, 2, 2, 3) or doc.get("kind") in LATTICE_KINDS
    cells = tuple(n - 1 for n in cp.shape[:3])
    if not is_lattice:
        extra = [k for k in ("multipliers", "outside", "apex", "rest") if k in doc]
        if extra:
            raise LatticeFileError(
                f"{where}: {', '.join(map(repr, extra))} belong to lattices of cells "
                "((L+1, M+1, N+1, 3) control points, or 'kind' plane or column)"
            )
    mult = (
        None if doc.get("multipliers") is None else _multipliers(doc["multipliers"], cells, where)
    )
    outside = doc.get("outside", "none")
    if outside not in OUTSIDE:
        raise LatticeFileError(
            f'{where}: \'outside\' must be "none" or "identity", got {outside!r}'
        )
    free = None
    if doc.get("free_weights") is not None:
        free = _array(doc["free_weights"], [(4,)], "free_weights", where)
    box = None if doc.get("rest_box") is None else _rest_box(doc["rest_box"], where)
    box_units = doc.get("units") == BOX_UNITS
    apex = None if doc.get("apex") is None else _array(doc["apex"], [(3,)], "apex", where)
    rest = None if doc.get("rest") is None else _array(doc["rest"], [cp.shape], "rest", where)
    ffd: BirationalFFD | BirationalLattice | BoxLattice
    try:
        if box_units and box is None:
            ffd = BoxLattice(
                cp,
                free,
                details={"file": meta},
                multipliers=mult,
                outside=outside,
                lattice=is_lattice,
                rest=rest,
                apex=apex,
            )
        else:
            if box_units:
                cp, rest, apex = (
                    None if v is None else box[0] + v * (box[1] - box[0]) for v in (cp, rest, apex)
                )
            if is_lattice:
                ffd = solve_lattice(
                    cp, free, rest, rest_box=box, multipliers=mult, outside=outside, apex=apex
                )
            else:
                ffd = solve(cp, free, rest_box=box)
    except NotBirationalError as exc:
        units = " (control points in box units)" if box_units else ""
        raise NotBirationalError(
            f"{where}{units}: {exc.message}", hint=exc.hint, cli_hint=exc.cli_hint
        ) from None
    if "kind" in doc and doc["kind"] != ffd.kind:
        what = "lattice" if is_lattice else "net"
        raise LatticeFileError(
            f"{where}: 'kind' says {doc['kind']}, the {what} is of kind {ffd.kind}"
        )
    _check_weights(doc, ffd, where)
    if not isinstance(ffd, BoxLattice):
        _with_details(ffd, {**getattr(ffd, "details", {}), "file": meta})
    return ffd


def _parse_chain(doc: dict, where: str, base: Path, stack: tuple, sources) -> Chain:
    extra = sorted(set(doc) - CHAIN_FIELDS)
    if extra:
        raise LatticeFileError(
            f"{where}: a chain document cannot have {', '.join(extra)} (give those to its members)"
        )
    members = doc["chain"]
    if not isinstance(members, list) or not members:
        raise LatticeFileError(
            f"{where}: 'chain' must be a non-empty list of lattice "
            "documents, bundled names or paths"
        )
    maps = []
    for n, member in enumerate(members):
        at = f"{where}: chain[{n}]"
        if isinstance(member, dict):
            maps.append(_parse(member, at, base, stack, sources))
        elif isinstance(member, str):
            try:
                path = lattice_path(member, base)
            except LatticeFileError as exc:
                raise LatticeFileError(f"{at}: {exc}") from None
            maps.append(_load(path, stack, sources))
        else:
            raise LatticeFileError(
                f"{at} must be a lattice document (an object) or a "
                f"bundled name or path (a string), got {type(member).__name__}"
            )
    return compose(*maps)


def parse_lattice(doc, path: str | os.PathLike = "<lattice>") -> Lattice:
    """Validate a decoded lattice document and solve it (chain members named by path are
    relative to `path`'s directory)."""
    return _parse(doc, str(path), Path(path).parent, (), None)


def _json_int(text: str):
    """JSON integers: Python ints, but floats (possibly inf) past float64's range, so that
    a 5000-digit literal is "not finite" rather than an int-conversion error."""
    return int(text) if len(text) <= 300 else float(text)


MAX_LATTICE_BYTES = 16 << 20


def lattice_path(name: str | os.PathLike, base: str | os.PathLike | None = None) -> Path:
    """The file a lattice argument names: an existing path (relative to `base` when given)
    wins; otherwise a bare word such as `figure3` names a bundled example."""
    text = os.fspath(name)
    path = Path(text) if base is None else Path(base) / text
    if path.exists():
        return path
    if text and not Path(text).suffix and "/" not in text and os.sep not in text:
        return example_path(text)
    return path


def _read(path: Path):
    try:
        if path.is_file() and path.stat().st_size > MAX_LATTICE_BYTES:
            raise LatticeFileError(
                f"{path}: {path.stat().st_size} bytes is too large for a lattice file "
                f"(limit {MAX_LATTICE_BYTES >> 20} MiB)"
            )
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise LatticeFileError(f"{path}: no such lattice file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise LatticeFileError(f"{path}: cannot read lattice file ({exc})") from None
    if not text.strip():
        raise LatticeFileError(f"{path}: lattice file is empty")
    try:
        doc = json.loads(text, parse_constant=lambda c: float("nan"), parse_int=_json_int)
    except json.JSONDecodeError as exc:
        raise LatticeFileError(
            f"{path}: not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})"
        ) from None
    except ValueError as exc:
        raise LatticeFileError(f"{path}: not valid JSON ({exc})") from None
    except RecursionError:
        raise LatticeFileError(f"{path}: JSON nested too deeply") from None
    return doc


def _load(path: Path, stack: tuple, sources: list | None) -> Lattice:
    key = os.path.realpath(path)
    if key in stack:
        raise LatticeFileError(f"{path}: the chain includes itself")
    if len(stack) >= MAX_CHAIN_DEPTH:
        raise LatticeFileError(f"{path}: chains nested more than {MAX_CHAIN_DEPTH} deep")
    doc = _read(path)
    if sources is not None:
        sources.append(path)
    return _parse(doc, str(path), path.parent, (*stack, key), sources)


def load_lattice(path: str | os.PathLike, *, sources: list[Path] | None = None) -> Lattice:
    """Read, validate and solve a lattice file, or the bundled example a bare word names
    (`"figure3"`; an existing path wins). A `BirationalFFD`, a `BirationalLattice`, a
    `BoxLattice` (box units, no rest box) or a `Chain`; `sources`, when given, collects
    every file read."""
    return _load(lattice_path(path), (), sources)


def _box_list(box) -> list:
    return [box[0].tolist(), box[1].tolist()]


def lattice_document(ffd: Lattice, **meta) -> dict:
    """The JSON document for `ffd` (solved weights, kind and rest box included; a chain's
    members in order; a lattice's multipliers and `outside` where not the defaults).
    `units="box"` writes control points as fractions of the rest box."""
    head = {"format": FORMAT, "version": VERSION}
    if isinstance(ffd, Chain):
        extra = {k: meta[k] for k in ("name", "description", "metadata") if meta.get(k)}
        return {**head, "chain": [lattice_document(m) for m in ffd.maps], **extra}
    stored = getattr(ffd, "details", {}).get("file", {})
    info = {k: meta.get(k, stored.get(k)) for k in META_FIELDS}
    box = ffd.rest_box
    lat = ffd.unit if isinstance(ffd, BoxLattice) else ffd
    points = {}
    if isinstance(lat, BirationalLattice):
        points = {"apex": lat.apex, "rest": None if lat.rest_lattice is None else lat.rest}
    points = {k: v for k, v in points.items() if v is not None}
    if isinstance(ffd, BoxLattice):
        cp, info["units"] = ffd.fractions, BOX_UNITS
    else:
        cp = ffd.control_points
        if info["units"] == BOX_UNITS and box is not None:
            cp = (cp - box[0]) / (box[1] - box[0])
            points = {k: (v - box[0]) / (box[1] - box[0]) for k, v in points.items()}
        elif info["units"] == BOX_UNITS:
            if meta.get("units") == BOX_UNITS:
                raise ValueError("units='box' needs a map with a rest box")
            info["units"] = None
    doc = {
        **head,
        "kind": ffd.kind,
        "control_points": cp.tolist(),
        "free_weights": ffd.free_weights.tolist(),
        "weights": ffd.weights.tolist()
        if not isinstance(ffd, BirationalLattice)
        else cell_weights(ffd).tolist(),
    }
    doc.update({k: v.tolist() for k, v in points.items()})
    if isinstance(lat, BirationalLattice):
        mult = lattice_multipliers(lat)
        if any(v != 1.0 for row in mult for v in row):
            doc["multipliers"] = mult
        if lat.outside != "none":
            doc["outside"] = lat.outside
    if box is not None:
        doc["rest_box"] = _box_list(box)
    return {**doc, **{k: v for k, v in info.items() if v is not None}}


def save_lattice(path: str | os.PathLike, ffd: Lattice, **meta: object) -> Path:
    """Write `ffd` (a map, a lattice of cells, a `BoxLattice` or a chain) as a lattice file,
    atomically."""
    return atomic_write_text(path, json.dumps(lattice_document(ffd, **meta), indent=2) + "\n")


def fit_to_box(ffd: Lattice, box: Box) -> BirationalFFD | BirationalLattice | Chain:
    """`ffd`'s net scaled and shifted per axis so that its control points' (a lattice's
    vertices') bounding box is `box` `(lo, hi)`, resting on `box` (`birffd warp --fit`); a
    chain's maps are each fitted so. Birational nets stay birational (the map is affine);
    a lattice keeps its free weights, multipliers and `outside`."""
    lo, hi = as_box(box, "box")
    if isinstance(ffd, Chain):
        return compose(*(fit_to_box(m, (lo, hi)) for m in ffd.maps))
    unit = ffd.unit if isinstance(ffd, BoxLattice) else ffd
    cp = unit.control_points
    pts = cp.reshape(-1, 3)
    nlo, extent = pts.min(axis=0), np.ptp(pts, axis=0)
    flat = [axis for axis, e in zip("xyz", extent, strict=True) if not e > 1e-12 * extent.max()]
    if flat:
        raise ValueError(f"cannot fit a net that is flat along {', '.join(flat)} to a box")
    fitted = lo + (cp - nlo) * ((hi - lo) / extent)
    out: BirationalFFD | BirationalLattice
    if isinstance(unit, BirationalLattice):
        out = relattice(unit, fitted, (lo, hi), lambda x: lo + (x - nlo) * ((hi - lo) / extent))
    else:
        out = solve(fitted, ffd.free_weights, rest_box=(lo, hi))
    details = getattr(ffd, "details", {})
    meta = {k: v for k, v in details.get("file", {}).items() if k != "units"}
    return _with_details(out, {**getattr(out, "details", {}), "file": meta})


def example_path(name: str) -> Path:
    """Path of a bundled example lattice (`figure2`, `figure3`, ...)."""
    from importlib.resources import files

    p = Path(str(files("birffd_cl.data.lattices") / f"{name}.json"))
    if not p.exists():
        available = sorted(q.stem for q in p.parent.glob("*.json"))
        raise LatticeFileError(
            f"no bundled lattice {name!r}", hint=f"available: {', '.join(available)}"
        )
    return p
