"""Lattice files: a small JSON format for control nets.

    {
      "format": "birffd-lattice", "version": 1,
      "units": "mm",
      "control_points": [[[[x, y, z], ...]]],      # (2, 2, 2, 3) indexed [i][j][k], or 8 points
      "free_weights": [w000, w100, w010, w001],    # optional, default all 1
      "weights": [[[w000, w001], [w010, w011]], [[w100, w101], [w110, w111]]],  # optional
      "kind": "111",                               # optional: 111, 112, 121, 211
      "name": "...", "description": "...", "metadata": {...}   # optional
    }

Numbers may be JSON numbers or exact rational strings such as "-208/157".
Solved `weights` and `kind` present in a file are checked against a fresh solve.
"""

from __future__ import annotations

import json
import math
import os
from fractions import Fraction
from pathlib import Path

import numpy as np

from .atomic import atomic_write_text
from .solver import BirationalFFD, solve

FORMAT = "birffd-lattice"
VERSION = 1
KNOWN_FIELDS = {
    "format", "version", "units", "control_points", "free_weights", "weights", "kind",
    "name", "description", "metadata",
}
WEIGHT_RTOL = 1e-9


class LatticeFileError(ValueError):
    """A lattice file is missing, unreadable or invalid; the message names the file."""


def _number(value, where: str, path: Path) -> float:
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
            if math.isinf(out) else
            f"{path}: {where} is not finite ({value!r})")
    return out


def _array(value, shape_options, where: str, path: Path) -> np.ndarray:
    def convert(v, loc):
        if isinstance(v, list):
            return [convert(x, f"{loc}[{n}]") for n, x in enumerate(v)]
        return _number(v, loc, path)

    nested = convert(value, where)
    try:
        arr = np.asarray(nested, dtype=float)
    except ValueError:
        raise LatticeFileError(f"{path}: {where} is a ragged list") from None
    for shape in shape_options:
        if arr.shape == shape:
            return arr
    want = " or ".join(str(s) for s in shape_options)
    raise LatticeFileError(f"{path}: {where} must have shape {want}, got {arr.shape}")


def parse_lattice(doc, path: str | os.PathLike = "<lattice>") -> BirationalFFD:
    """Validate a decoded lattice document and solve it."""
    path = Path(path)
    if not isinstance(doc, dict):
        raise LatticeFileError(f"{path}: the top level must be a JSON object")
    unknown = sorted(set(doc) - KNOWN_FIELDS)
    if unknown:
        raise LatticeFileError(
            f"{path}: unknown field(s) {', '.join(unknown)}; allowed: "
            + ", ".join(sorted(KNOWN_FIELDS)) + " (put anything else under 'metadata')"
        )
    if doc.get("format", FORMAT) != FORMAT:
        raise LatticeFileError(f"{path}: 'format' must be {FORMAT!r}, got {doc['format']!r}")
    version = doc.get("version", VERSION)
    if version != VERSION:
        raise LatticeFileError(f"{path}: unsupported version {version!r} (this reads {VERSION})")
    if "control_points" not in doc:
        raise LatticeFileError(f"{path}: missing field 'control_points'")
    cp = _array(doc["control_points"], [(2, 2, 2, 3), (8, 3)], "control_points", path)
    free = None
    if doc.get("free_weights") is not None:
        free = _array(doc["free_weights"], [(4,)], "free_weights", path)
    for key in ("units", "name", "description", "kind"):
        if key in doc and not isinstance(doc[key], str):
            raise LatticeFileError(f"{path}: '{key}' must be a string")
    if "metadata" in doc and not isinstance(doc["metadata"], dict):
        raise LatticeFileError(f"{path}: 'metadata' must be an object")
    from .solver import NotBirationalError

    try:
        ffd = solve(cp.reshape(2, 2, 2, 3), free)
    except NotBirationalError as exc:
        raise NotBirationalError(f"{path}: {exc}") from None
    if "kind" in doc and doc["kind"] != ffd.kind:
        raise LatticeFileError(f"{path}: 'kind' says {doc['kind']}, the net is of kind {ffd.kind}")
    if doc.get("weights") is not None:
        stored = _array(doc["weights"], [(2, 2, 2)], "weights", path)
        if not np.allclose(stored, ffd.weights, rtol=WEIGHT_RTOL, atol=0):
            worst = np.unravel_index(np.argmax(np.abs(stored / ffd.weights - 1)), (2, 2, 2))
            raise LatticeFileError(
                f"{path}: stored weight w{''.join(map(str, worst))} = {stored[worst]!r} "
                f"differs from the solved {ffd.weights[worst]!r}"
            )
    meta = {k: doc[k] for k in ("units", "name", "description", "metadata") if k in doc}
    object.__setattr__(ffd, "details", {**ffd.details, "file": meta})
    return ffd


def _json_int(text: str):
    """JSON integers: Python ints, but floats (possibly inf) past float64's range, so that
    a 5000-digit literal is "not finite" rather than an int-conversion error."""
    return int(text) if len(text) <= 300 else float(text)


MAX_LATTICE_BYTES = 16 << 20


def load_lattice(path: str | os.PathLike) -> BirationalFFD:
    """Read, validate and solve a lattice JSON file."""
    path = Path(path)
    try:
        if path.is_file() and path.stat().st_size > MAX_LATTICE_BYTES:
            raise LatticeFileError(
                f"{path}: {path.stat().st_size} bytes is too large for a lattice file "
                f"(limit {MAX_LATTICE_BYTES >> 20} MiB)")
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
    return parse_lattice(doc, path)


def lattice_document(ffd: BirationalFFD, **meta) -> dict:
    """The JSON document for `ffd` (solved weights and kind included)."""
    doc = {
        "format": FORMAT,
        "version": VERSION,
        "kind": ffd.kind,
        "control_points": ffd.control_points.tolist(),
        "free_weights": ffd.free_weights.tolist(),
        "weights": ffd.weights.tolist(),
    }
    stored = ffd.details.get("file", {})
    for key in ("units", "name", "description", "metadata"):
        value = meta.get(key, stored.get(key))
        if value is not None:
            doc[key] = value
    return doc


def save_lattice(path: str | os.PathLike, ffd: BirationalFFD, **meta) -> Path:
    """Write `ffd` as a lattice file, atomically (temporary file + rename)."""
    return atomic_write_text(path, json.dumps(lattice_document(ffd, **meta), indent=2) + "\n")


def example_path(name: str) -> Path:
    """Path of a bundled example lattice (`figure2`, `figure3`, ...)."""
    from importlib.resources import files

    p = Path(str(files("birffd_cl.data.lattices") / f"{name}.json"))
    if not p.exists():
        available = sorted(q.stem for q in p.parent.glob("*.json"))
        raise LatticeFileError(f"no bundled lattice {name!r}; available: {', '.join(available)}")
    return p
