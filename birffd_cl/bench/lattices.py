"""The lattice part of `birffd bench`: 4x4x4 lattices of birational cells against the
single-cell map on the same grid, and against numpy + scipy on the same lattice.

Per case (net and size) two lattices are built on the case's input box (its rest box):

- a plane lattice whose outer planes are the box's faces and whose inner planes are
  gently tilted (`PLANE_TILT`, alternating in sign from plane to plane);
- a column lattice whose interior vertices slide along z by a smooth bump,
  `COLUMN_BUMP` of the box height at the centre, zero on the outer faces (so the
  deformation is the identity outside the lattice).

Each is warped by OpenCL (`warp`, order 1, float32, both kernel variants; clocks "e2e"
and "kernel") onto the case's output grid, and by the numpy closed form + scipy: the
lattice's stage evaluation in float64 (`WarpMap.params`: input indices `f` and validity
per output voxel, the `WarpSpec` built in the timed call) sampled with
`scipy.ndimage.map_coordinates(order=1)`. The ratios: to the single-cell map's OpenCL
throughput on the same grid, same variant and clock (target `SINGLE_TARGET`), and to
numpy + scipy on the same lattice (target `SCIPY_TARGET`).
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from ..core.cells import BirationalLattice, column_lattice, plane_lattice
from ..core.grid import Grid
from ..engine.spec import WarpSpec
from ..engine.warpmap import WarpMap
from .runs import Case

CELLS = (4, 4, 4)
PLANE_TILT = 0.03
"""Inner planes' tilt: the plane of axis `a` leans by this times `ext[a] / ext[b]` per unit
of axis `b` (its offset across the box is 1.5% of `ext[a]`, a slab being 25%)."""
COLUMN_BUMP = 0.08
"""Largest z displacement of the column lattice's vertices, as a fraction of the box's
height (at the centre vertex; a product of sines, zero on the outer faces)."""
FILL_TILT = 0.03
"""The grid-filling single cell's top face drops by this fraction of the box height along x
(a hexahedral map that samples the input at about 98.5% of the output voxels, as the
lattices do at 100%, where the paper nets fill about 26% of their grid)."""
SINGLE_TARGET = 0.5
SCIPY_TARGET = 10.0
LATTICE_KINDS = ("plane", "column")
SCIPY_METHOD = "numpy closed form + map_coordinates"


def _box(case_or_box) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(case_or_box, Case):
        return np.asarray(case_or_box.lo, float), np.asarray(case_or_box.hi, float)
    lo, hi = case_or_box
    return np.asarray(lo, float), np.asarray(hi, float)


def tilted_plane_lattice(box, tilt: float = PLANE_TILT, cells=CELLS) -> BirationalLattice:
    """A plane lattice on `box` (a `Case` or `(lo, hi)`): outer planes the box's faces,
    inner planes tilted by `tilt` (s planes towards y, t towards z, u towards x)."""
    lo, hi = _box(box)
    ext, centre = hi - lo, (lo + hi) / 2
    families = []
    for axis, lean in ((0, 1), (1, 2), (2, 0)):
        n_planes = cells[axis] + 1
        fam = []
        for i in range(n_planes):
            normal = np.zeros(3)
            normal[axis] = 1.0
            if 0 < i < n_planes - 1:
                normal[lean] = tilt * (-1) ** i * ext[axis] / ext[lean]
            point = centre.copy()
            point[axis] = lo[axis] + i / (n_planes - 1) * ext[axis]
            fam.append((-float(normal @ point), *normal))
        families.append(fam)
    return plane_lattice(*families, rest_box=(lo, hi))


def bumped_column_lattice(box, bump: float = COLUMN_BUMP, cells=CELLS) -> BirationalLattice:
    """A column lattice on `box`: interior vertices moved along z by a smooth bump
    (`bump` of the box height at most), the outer faces at rest (identity outside)."""
    lo, hi = _box(box)
    sines = []
    for n in cells:
        s = np.sin(np.pi * np.arange(n + 1) / n)
        s[[0, -1]] = 0.0
        sines.append(s)
    off = bump * (hi - lo)[2] * np.einsum("i,j,k->ijk", *sines)
    return column_lattice((lo, hi), cells, offsets=off)


def filling_cell(box, tilt: float = FILL_TILT):
    """A single-cell map on `box` that fills it: the box with its top face tilted by `tilt`
    of its height (a hexahedral net: the fair single-cell reference for the lattices)."""
    from ..core.solver import solve

    lo, hi = _box(box)
    corners = np.array(
        [[[lo + (hi - lo) * np.array([i, j, k]) for k in (0, 1)] for j in (0, 1)] for i in (0, 1)]
    )
    corners[1, :, 1, 2] -= tilt * (hi - lo)[2]
    return solve(corners, rest_box=(lo, hi))


BUILDERS = {"plane": tilted_plane_lattice, "column": bumped_column_lattice}
REFERENCES = ("single", "single-fill")
"""The single-cell rows: the case's net, and `filling_cell` on its box."""


def build_lattices(case: Case) -> dict[str, BirationalLattice]:
    """The bench's lattices on the case's input box, by kind."""
    return {kind: BUILDERS[kind](case) for kind in LATTICE_KINDS}


def lattice_label(kind: str, cells=CELLS) -> str:
    return f"{kind} {'x'.join(map(str, cells))}"


# --- numpy closed form + scipy on a lattice -------------------------------------------------


def _index_points(shape, z0: int, z1: int) -> np.ndarray:
    _, ny, nx = shape
    iz, iy, ix = np.meshgrid(np.arange(z0, z1), np.arange(ny), np.arange(nx), indexing="ij")
    return np.stack([ix, iy, iz], axis=-1).reshape(-1, 3).astype(np.float64)


def lattice_scipy_baseline(
    vol: np.ndarray, wmap: WarpMap, planes: int = 16, cval: float = 0.0
) -> np.ndarray:
    """The stages' float64 evaluation (`WarpMap.params`, mode constant: input indices `f`
    and validity) per slab of `planes` output planes, then
    `scipy.ndimage.map_coordinates(order=1)` at the valid voxels' `f`, clamped to the voxel
    centres (as the kernels and the numpy reference sample); `cval` elsewhere."""
    from scipy import ndimage

    shape = wmap.out_grid.shape
    n = wmap.in_grid.size_xyz
    out = np.empty(shape, np.float32)
    for z0 in range(0, shape[0], planes):
        z1 = min(shape[0], z0 + planes)
        _, f, valid = wmap.params(_index_points(shape, z0, z1), "constant")
        slab = np.full(len(f), cval, np.float32)
        coords = np.clip(f[valid], 0.0, n - 1)[:, ::-1].T
        slab[valid] = ndimage.map_coordinates(vol, coords, order=1, mode="nearest")
        out[z0:z1] = slab.reshape((z1 - z0,) + tuple(shape[1:]))
    return out


def run_lattice_scipy(case: Case, lattice, grid: Grid | None = None) -> Callable[[bool], tuple]:
    """`lattice_scipy_baseline` on the case's input and `grid` (default: its output grid),
    the `WarpSpec` built in the timed call (as `warp()` builds its own)."""
    vol = case.volume("float32")

    def run(first=False):
        t = time.perf_counter()
        spec = WarpSpec.build(lattice, case.in_grid, like=grid or case.out_grid)
        out = lattice_scipy_baseline(vol, spec.map)
        return out, {"e2e": time.perf_counter() - t}

    return run


# --- ratios and targets ---------------------------------------------------------------------


def inside_fraction(out) -> float | None:
    """Share of output voxels that sample the input (differ from cval 0: the bench's input
    is random in (0, 1), so an interpolated sample is never exactly 0)."""
    return None if out is None else float(np.count_nonzero(out) / np.size(out))


def add_lattice_ratios(rows: list[dict]) -> None:
    """Per lattice row of one case: `x_single` (to the single-cell map's row of the same
    variant and clock), `x_single_inside` (the same per voxel that samples the input),
    `x_fill` (to the grid-filling single cell's row, `filling_cell`), `x_numpy_scipy` (to
    numpy + scipy on the same lattice), and the targets (`single_ok`: `x_fill`, where
    there is that row, else `x_single`, against `SINGLE_TARGET`)."""
    single = {(r["variant"], r["clock"]): r for r in rows if r["lattice"] == "single"}
    fill = {(r["variant"], r["clock"]): r for r in rows if r["lattice"] == "single-fill"}
    scipy = {r["lattice"]: r for r in rows if r["method"] == SCIPY_METHOD}
    for r in rows:
        if r["lattice"] in REFERENCES or r["method"] == SCIPY_METHOD:
            continue
        ref_fill = fill.get((r["variant"], r["clock"]))
        r["x_fill"] = r["best_mvox_s"] / ref_fill["best_mvox_s"] if ref_fill else None
        ref = single.get((r["variant"], r["clock"]))
        r["x_single"] = r["best_mvox_s"] / ref["best_mvox_s"] if ref else None
        if ref and r.get("inside_fraction") and ref.get("inside_fraction"):
            r["x_single_inside"] = r["x_single"] * r["inside_fraction"] / ref["inside_fraction"]
        else:
            r["x_single_inside"] = None
        sp = scipy.get(r["lattice"])
        r["x_numpy_scipy"] = r["best_mvox_s"] / sp["best_mvox_s"] if sp else None
        fair = r["x_fill"] if r["x_fill"] is not None else r["x_single"]
        r["single_ok"] = None if fair is None else fair >= SINGLE_TARGET
        r["scipy_ok"] = None if r["x_numpy_scipy"] is None else r["x_numpy_scipy"] >= SCIPY_TARGET


def lattice_targets(rows: list[dict]) -> list[dict]:
    """Per net, size and lattice: the best OpenCL variant end to end against the best
    single-cell variant end to end, and against numpy + scipy."""
    found = []
    keys = {(r["net"], r["size"], r["lattice"]) for r in rows if r["lattice"] not in REFERENCES}
    for net, size, kind in sorted(keys, key=lambda k: (k[0], k[1], LATTICE_KINDS.index(k[2]))):
        sel = [r for r in rows if r["net"] == net and r["size"] == size]
        lat = [
            r
            for r in sel
            if r["lattice"] == kind and r["clock"] == "e2e" and r["method"].startswith("opencl")
        ]
        one = [r for r in sel if r["lattice"] == "single" and r["clock"] == "e2e"]
        filled = [r for r in sel if r["lattice"] == "single-fill" and r["clock"] == "e2e"]
        sp = next((r for r in sel if r["lattice"] == kind and r["method"] == SCIPY_METHOD), None)
        if not lat:
            continue
        top = max(lat, key=lambda r: r["best_mvox_s"])
        ref = max(one, key=lambda r: r["best_mvox_s"]) if one else None
        ref_fill = max(filled, key=lambda r: r["best_mvox_s"]) if filled else None
        t = {
            "net": net,
            "size": size,
            "lattice": kind,
            "label": top["label"],
            "variant": top["variant"],
            "mvox_s": top["best_mvox_s"],
            "single_variant": ref["variant"] if ref else None,
            "single_mvox_s": ref["best_mvox_s"] if ref else None,
            "scipy_mvox_s": sp["best_mvox_s"] if sp else None,
            "fill_variant": ref_fill["variant"] if ref_fill else None,
            "fill_mvox_s": ref_fill["best_mvox_s"] if ref_fill else None,
        }
        t["x_single"] = t["mvox_s"] / t["single_mvox_s"] if ref else None
        t["x_fill"] = t["mvox_s"] / t["fill_mvox_s"] if ref_fill else None
        t["x_numpy_scipy"] = t["mvox_s"] / t["scipy_mvox_s"] if sp else None
        fair = t["x_fill"] if t["x_fill"] is not None else t["x_single"]
        t["single_ok"] = None if fair is None else fair >= SINGLE_TARGET
        t["scipy_ok"] = None if t["x_numpy_scipy"] is None else t["x_numpy_scipy"] >= SCIPY_TARGET
        found.append(t)
    return found


# --- printing -------------------------------------------------------------------------------

LATTICE_TITLES = "net size lattice method runs best median %in".split() + [
    *("x single", "x sng/in", "x fill", "x np+sc", "target")
]
LATTICE_WIDTHS = "8 >5 13 34 >4 >9 >9 >5 >8 >8 >6 >8 >10".split()
"""The lattice table's column titles and widths (format specs), for header and rows."""
LATTICE_HEADER = " ".join(map(format, LATTICE_TITLES, LATTICE_WIDTHS))


LATTICE_NOTE = (
    f"{lattice_label('plane')}: outer planes = the input box's faces, inner planes tilted "
    f"({PLANE_TILT:g}); {lattice_label('column')}: interior vertices moved along z by a smooth "
    f"bump, up to {100 * COLUMN_BUMP:g}% of the box height, identity outside; on each case's "
    "input box and output grid, order 1 float32, the single-cell map timed next to them. "
    "'%in': voxels that sample the input; 'x single': to the single-cell map's OpenCL row of "
    "the same variant and clock; 'x sng/in': the same per voxel that samples the input; "
    f"'x fill': to a single cell that fills the grid (the box, its top face tilted by "
    f"{FILL_TILT:g} of its height: the fair reference, which the target uses); "
    "'x np+sc': to numpy closed form (WarpMap.params, float64, spec built in the timed call) "
    f"+ map_coordinates(order=1) on the same lattice; target: x fill >= {SINGLE_TARGET:g} / "
    f"x np+sc >= {SCIPY_TARGET:g}; errors (JSON): OpenCL against numpy + scipy, no face band"
)


def _num(v, fmt: str) -> str:
    return format(v, fmt) if isinstance(v, int | float) else "-"


def _met(ok) -> str:
    return "-" if ok is None else ("met" if ok else "NOT")


def format_lattice_row(r: dict) -> str:
    if r["lattice"] in REFERENCES or r["method"] == SCIPY_METHOD:
        target = "(ref)"
    else:
        target = f"{_met(r.get('single_ok'))}/{_met(r.get('scipy_ok'))}"
    inside = r.get("inside_fraction")
    values = [r[key] for key in ("net", "size", "label", "method", "runs")]
    values += [format(r["best_mvox_s"], "9.2f"), format(r["median_mvox_s"], "9.2f")]
    values.append(_num(None if inside is None else 100 * inside, "5.1f"))
    for key, fmt in (
        ("x_single", "8.2f"),
        ("x_single_inside", "8.2f"),
        ("x_fill", "6.2f"),
        ("x_numpy_scipy", "8.1f"),
    ):
        values.append(_num(r.get(key), fmt))
    return " ".join(map(format, values + [target], LATTICE_WIDTHS))


def print_lattice_rows(rows: list[dict], out) -> None:
    """One case's lattice table (the columns: `LATTICE_NOTE`)."""
    if not rows:
        return
    out("\n" + LATTICE_HEADER)
    for r in rows:
        out(format_lattice_row(r))


def print_lattice_targets(rows: list[dict], out) -> list[dict]:
    """The targets' summary over all cases; returns `lattice_targets(rows)`."""
    found = lattice_targets(rows)
    if not found:
        return found
    out(
        f"\n# lattice targets, end to end (best OpenCL variant each): >= {SINGLE_TARGET:g}x "
        f"a single cell filling the same grid, >= {SCIPY_TARGET:g}x numpy + scipy "
        "(the paper net's ratio alongside)"
    )
    for t in found:
        single = (
            "-"
            if t["x_single"] is None
            else f"{t['x_single']:5.2f}x of {t['single_variant']} {t['single_mvox_s']:.1f}"
        )
        if t.get("x_fill") is not None:
            single = (
                f"{single}; filling cell {t['x_fill']:5.2f}x of {t['fill_variant']} "
                f"{t['fill_mvox_s']:.1f}"
            )
        single += f" ({'met' if t['single_ok'] else 'NOT met'})"
        scipy = (
            "-"
            if t["x_numpy_scipy"] is None
            else f"{t['x_numpy_scipy']:7.1f}x ({'met' if t['scipy_ok'] else 'NOT met'})"
        )
        out(
            f"  {t['net']:8} {t['size']:>5} {t['label']:13} {t['variant']:5} "
            f"{t['mvox_s']:9.1f} Mvoxel/s  vs single {single}  vs numpy+scipy {scipy}"
        )
    return found
