"""Lattices of birational cells: many cells, glued continuously, each inverse in closed form.

`shared/MATH.md` section 7. A lattice has `(L+1, M+1, N+1)` vertices and `L x M x N` cells;
cell `(a, b, c)` is a `BirationalFFD` on the vertices `[a:a+2, b:b+2, c:c+2]` and spans the
global parameters `[a/L, (a+1)/L] x [b/M, (b+1)/M] x [c/N, (c+1)/N]`.

- **Plane lattice**: every cell face lies on one of three families of planes (`L+1` for
  `s`, `M+1` for `t`, `N+1` for `u`); every cell is hexahedral and each parameter depends
  only on its own family (the slab of a point is found per axis).
- **Column lattice**: every `s`- and `t`-plane passes through one apex `V` (or is parallel
  to one direction: `V` at infinity); the vertices `(a, b, ·)` lie on the line `σ^a ∩ τ^b`
  through `V`; cells are type (1,1,2) with quadric `u` faces. `(a, b)` come from the plane
  sides, then `c` along the column.

Gluing rule: cell `(0, 0, 0)` takes the free weights; every other cell takes its free
weights from the corner weights its solved neighbours give the shared corners (any common
scale); a corner no neighbour fixes (a new slab) takes the ratio 1 to the cell's `w000`, or
a user multiplier. Each cell is solved by `solve` (so its weights are the paper's), and the
lattice checks that neighbouring cells' weights agree on every shared face.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import ArrayLike

from .columns import check_apex, check_order, column_rest, find_apex
from .geometry import fit_plane
from .hints import Box, Points
from .solver import DEFAULT_TOL, BirationalFFD, NotBirationalError, as_box, solve

GLUE_TOL = 1e-9
"""Largest relative spread of the ratio of two neighbours' weights over their shared face."""
FACE_SAMPLES = 9
"""Samples per edge of an outer face for the `outside="identity"` check."""


def _as_vertices(control_points) -> np.ndarray:
    cp = np.asarray(control_points, dtype=float)
    if cp.ndim != 4 or cp.shape[-1] != 3 or min(cp.shape[:3]) < 2:
        raise NotBirationalError(
            f"lattice control points must have shape (L+1, M+1, N+1, 3) with L, M, N >= 1, "
            f"got {cp.shape}"
        )
    if not np.all(np.isfinite(cp)):
        raise NotBirationalError("lattice control points must be finite")
    return cp


def _cell_label(a: int, b: int, c: int) -> str:
    return f"cell ({a}, {b}, {c})"


def _regular_grid(box, shape) -> np.ndarray:
    lo, hi = as_box(box)
    axes = [np.linspace(lo[m], hi[m], shape[m]) for m in range(3)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)


def _kind_of(cp: np.ndarray, tol: float) -> str:
    """'plane' when every slab boundary is one plane, else 'column'."""
    diameter = float(np.ptp(cp.reshape(-1, 3), axis=0).max()) or 1.0
    for axis in range(3):
        for a in range(cp.shape[axis]):
            pts = np.take(cp, a, axis=axis).reshape(-1, 3)
            if fit_plane(pts)[1] > tol * diameter:
                return "column"
    return "plane"


def _free_from_neighbours(cells: dict, a: int, b: int, c: int, free0, multipliers):
    """The four free weights of cell `(a, b, c)` from its solved neighbours (gluing rule).

    The neighbour one step back along an axis shares this cell's face on that axis, so it
    gives the ratios of the shared corners' weights to corner `(0, 0, 0)`'s (its own scale
    cancels): `w100` from the `t` or `u` neighbour, `w010` from `s` or `u`, `w001` from `s`
    or `t`. A ratio no neighbour gives (a new slab) is 1, or the slab's multiplier."""
    if (a, b, c) == (0, 0, 0):
        return np.asarray(free0, dtype=float)
    ratios: dict[int, float] = {}
    for axis in range(3):
        idx = [a, b, c]
        idx[axis] -= 1
        nb = cells.get(tuple(idx))
        if nb is None:
            continue
        w = nb.weights

        def shared(ijk, axis=axis, w=w):
            src = list(ijk)
            src[axis] = 1
            return w[tuple(src)]

        base = shared((0, 0, 0))
        for m in range(3):
            if m != axis:
                corner = [0, 0, 0]
                corner[m] = 1
                ratios.setdefault(m, shared(tuple(corner)) / base)
    free = [1.0]
    for m in range(3):
        if m in ratios:
            free.append(ratios[m])
        else:
            free.append(1.0 if multipliers is None else float(multipliers[m][(a, b, c)[m]]))
    return np.asarray(free)


def _check_glue(cells: dict, shape, tol: float) -> None:
    """Neighbouring cells' weights on each shared face are proportional."""
    for (a, b, c), cell in cells.items():
        for axis in range(3):
            idx = [a, b, c]
            idx[axis] += 1
            nb = cells.get(tuple(idx))
            if nb is None:
                continue
            mine = np.take(cell.weights, 1, axis=axis)
            theirs = np.take(nb.weights, 0, axis=axis)
            ratio = mine / theirs
            spread = float(np.ptp(ratio) / np.abs(ratio).mean())
            if spread > tol:
                raise NotBirationalError(
                    f"{_cell_label(a, b, c)} and {_cell_label(*idx)} do not glue: their "
                    f"weights on the shared {'stu'[axis]} face are not proportional (spread "
                    f"{spread:.3g} > {tol:g}); the lattice is neither a plane nor a column "
                    "lattice"
                )


def _check_orientation(cells: dict) -> None:
    """Every cell keeps the orientation of cell (0, 0, 0): a flipped cell folds the lattice."""
    centre = np.full((1, 3), 0.5)
    first = np.sign(np.linalg.det(cells[(0, 0, 0)].jacobian(centre))[0])
    for key, cell in cells.items():
        if np.sign(np.linalg.det(cell.jacobian(centre))[0]) != first:
            raise NotBirationalError(
                f"{_cell_label(*key)} is flipped: its orientation is opposite to cell "
                "(0, 0, 0)'s, so the lattice folds over itself (vertices out of order along "
                "an axis)"
            )


def _pick(vs: np.ndarray) -> np.ndarray:
    """The slab of each point from its local parameter in every slab `(n, count)`: the
    first that holds it (the first slab also below 0, the last also above 1), else the
    nearest (a point on a shared face may round just outside both slabs)."""
    count = vs.shape[1]
    with np.errstate(invalid="ignore"):
        hold = (vs >= 0) & (vs <= 1)
        hold[:, 0] |= vs[:, 0] < 0
        hold[:, -1] |= vs[:, -1] > 1
        dist = np.maximum(np.maximum(-vs, vs - 1), 0.0)
    nearest = np.argmin(np.where(np.isnan(dist), np.inf, dist), axis=1)
    first = hold.argmax(axis=1)
    return np.clip(np.where(hold.any(axis=1), first, nearest), 0, count - 1)


@dataclass(frozen=True, eq=False)
class BirationalLattice:
    """`L x M x N` glued birational cells; `forward`/`inverse` act on global parameters."""

    control_points: np.ndarray
    kind: str
    cell_maps: tuple = field(repr=False)
    free_weights: np.ndarray = field(repr=False)
    rest: np.ndarray | None = field(default=None, repr=False)
    rest_box: tuple[np.ndarray, np.ndarray] | None = None
    outside: str = "none"
    rest_lattice: BirationalLattice | None = field(default=None, repr=False)
    """The lattice of the rest positions where they are not the regular grid of the rest
    box (`D = φ ∘ φ_rest⁻¹`); `None`: `φ_rest` is the rest box's affine map."""
    apex: np.ndarray | None = None
    """A column lattice's finite apex `V` (`None`: at infinity, or a plane lattice)."""

    @property
    def cells(self) -> tuple[int, int, int]:
        return tuple(n - 1 for n in self.control_points.shape[:3])

    def cell(self, a: int, b: int, c: int) -> BirationalFFD:
        """Cell `(a, b, c)`'s map (its own parameters in `[0, 1]³`) with its weights."""
        nl, nm, nn = self.cells
        return self.cell_maps[(a * nm + b) * nn + c]

    @property
    def maps(self) -> tuple[BirationalLattice, ...]:
        return (self,)

    def __repr__(self) -> str:
        return f"BirationalLattice(kind={self.kind!r}, cells={self.cells})"

    def with_rest_box(self, rest_box: Box | None) -> BirationalLattice:
        """The same lattice on another rest box (`None`: the volume's box; a lattice with
        rest positions keeps them, and the box must hold them)."""
        if self.rest_lattice is not None:
            if rest_box is None:
                return self
            _check_rest_in_box(self.rest, as_box(rest_box), DEFAULT_TOL)
        return replace(self, rest_box=None if rest_box is None else as_box(rest_box))

    # -- parameters <-> cells
    def _split(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n = np.array(self.cells, float)
        scaled = p * n
        idx = np.clip(np.floor(np.nan_to_num(scaled)), 0, n - 1).astype(int)
        return idx, scaled - idx

    def _by_cell(self, idx: np.ndarray, shape, value) -> np.ndarray:
        """`value(cell, mask)` for the points of each cell in `idx` `(n, 3)`, gathered."""
        out = np.empty(shape)
        for key in {tuple(r) for r in idx}:
            sel = np.all(idx == key, axis=1)
            out[sel] = value(self.cell(*key), sel)
        return out

    def forward(self, stu: Points, *, backend: str = "numpy") -> np.ndarray:
        """φ of global parameters `(n, 3)` (each in its cell)."""
        if backend != "numpy":
            from ..engine.points import lattice_forward_points

            return lattice_forward_points(self, stu, backend=backend)
        p = np.asarray(stu, dtype=float)
        idx, local = self._split(p)
        return self._by_cell(idx, p.shape, lambda cell, sel: cell.forward(local[sel]))

    def jacobian(self, stu: Points) -> np.ndarray:
        """`dφ/d(global parameters)` `(n, 3, 3)`."""
        p = np.asarray(stu, dtype=float)
        idx, local = self._split(p)
        n = np.array(self.cells, float)
        return self._by_cell(idx, (len(p), 3, 3), lambda cell, sel: cell.jacobian(local[sel]) * n)

    def locate(self, xyz: Points) -> tuple[np.ndarray, np.ndarray]:
        """`(cell index (n, 3), local parameters (n, 3))` of world points: per axis the
        slab whose planes have the point on their inner sides (plane lattice), or `(a, b)`
        that way and `c` along the column (column lattice). Points outside keep the
        nearest outer cell, so their parameters fall outside `[0, 1]`."""
        x = np.asarray(xyz, dtype=float)
        nl, nm, nn = self.cells
        idx = np.zeros((len(x), 3), int)
        for axis in (0, 1) if self.kind == "column" else (0, 1, 2):
            vs = []
            for a in range(self.cells[axis]):
                key = [0, 0, 0]
                key[axis] = a
                vs.append(self.cell(*key).inverse(x)[:, axis])
            idx[:, axis] = _pick(np.stack(vs, axis=1))
        if self.kind == "column":
            for ab in {tuple(r) for r in idx[:, :2]}:
                sel = np.all(idx[:, :2] == ab, axis=1)
                vs = [self.cell(*ab, c).inverse(x[sel])[:, 2] for c in range(nn)]
                idx[sel, 2] = _pick(np.stack(vs, axis=1))
        local = self._by_cell(idx, (len(x), 3), lambda cell, sel: cell.inverse(x[sel]))
        return idx, local

    def inverse(self, xyz: Points, *, backend: str = "numpy") -> np.ndarray:
        """Global parameters `(n, 3)` of world points, in closed form per cell
        (`backend="opencl"`: float32 on the device, lattice.cl's cell search)."""
        if backend != "numpy":
            from ..engine.points import lattice_inverse_points

            return lattice_inverse_points(self, xyz, backend=backend)
        idx, local = self.locate(xyz)
        return (idx + local) / np.array(self.cells, float)

    def inverse_jacobian(self, xyz: Points) -> np.ndarray:
        """`d(global parameters)/d(x, y, z)` `(n, 3, 3)`."""
        x = np.asarray(xyz, dtype=float)
        idx, _ = self.locate(x)
        n = np.array(self.cells, float)[None, :, None]
        return self._by_cell(
            idx, (len(x), 3, 3), lambda cell, sel: cell.inverse_jacobian(x[sel]) / n
        )

    def bounds(self, direction: ArrayLike | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Box of φ([0,1]³): the box of all vertices (each cell's is exact, see
        `BirationalFFD.bounds`)."""
        pts = self.control_points.reshape(-1, 3)
        if direction is not None:
            pts = pts @ np.asarray(direction, dtype=float)
        return pts.min(axis=0), pts.max(axis=0)

    # -- world space (as BirationalFFD.deform / deform_inverse)
    def _resolved_box(self):
        if self.rest_box is None:
            raise ValueError(
                "this lattice has no rest box: give rest= or rest_box, or call "
                "with_rest_box((lo, hi)) (warp() uses the input volume's box)"
            )
        return self.rest_box

    def deform(self, xyz: Points, *, backend: str = "numpy") -> np.ndarray:
        """`D(x) = φ(φ_rest⁻¹(x))`, `φ_rest = B` the rest box's map unless the rest positions
        are not its regular grid (NaN outside the rest lattice; the identity there with
        `outside="identity"`)."""
        lo, hi = self._resolved_box()
        x = np.asarray(xyz, dtype=float)
        if self.rest_lattice is None:
            p = (x - lo) / (hi - lo)
        else:
            p = self.rest_lattice.inverse(x, backend=backend)
        out = self.forward(p, backend=backend)
        with np.errstate(invalid="ignore"):
            off = ~np.all((p >= 0) & (p <= 1), axis=1)
        out[off] = x[off] if self.outside == "identity" else np.nan
        return out

    def deform_inverse(self, xyz: Points, *, backend: str = "numpy") -> np.ndarray:
        """`D⁻¹(x) = φ_rest(φ⁻¹(x))` (NaN outside the deformed region; the identity there with
        `outside="identity"`)."""
        lo, hi = self._resolved_box()
        x = np.asarray(xyz, dtype=float)
        p = self.inverse(x, backend=backend)
        if self.rest_lattice is None:
            out = lo + p * (hi - lo)
        else:
            out = self.rest_lattice.forward(p, backend=backend)
        with np.errstate(invalid="ignore"):
            off = ~np.all((p >= 0) & (p <= 1), axis=1)
        out[off] = x[off] if self.outside == "identity" else np.nan
        return out


def _check_identity_outside(lat: BirationalLattice, tol: float) -> None:
    """The outer faces must stay at rest pointwise for `outside="identity"`."""
    lo, hi = lat.rest_box
    g = np.linspace(0.0, 1.0, FACE_SAMPLES)
    a, b = (v.ravel() for v in np.meshgrid(g, g, indexing="ij"))
    diameter = float(np.linalg.norm(hi - lo))
    for axis in range(3):
        for side in (0.0, 1.0):
            p = np.empty((a.size, 3))
            p[:, axis] = side
            p[:, [m for m in range(3) if m != axis]] = np.stack([a, b], axis=-1)
            at_rest = (
                lo + p * (hi - lo) if lat.rest_lattice is None else lat.rest_lattice.forward(p)
            )
            moved = float(np.abs(lat.forward(p) - at_rest).max())
            if moved > tol * diameter:
                face = f"{'stu'[axis]} = {int(side)}"
                raise NotBirationalError(
                    f'outside="identity" needs the outer faces at rest, but the face '
                    f"{face} moves by up to {moved:.3g} (tolerance {tol * diameter:.3g}); "
                    "move only interior vertices"
                )


def _check_rest_in_box(rest: np.ndarray, box, tol: float) -> None:
    lo, hi = box
    pts = rest.reshape(-1, 3)
    slack = tol * float(np.linalg.norm(hi - lo))
    out = np.maximum(lo - pts, pts - hi).max(axis=1)
    if out.max() > slack:
        n = int(np.argmax(out))
        vertex = tuple(int(i) for i in np.unravel_index(n, rest.shape[:3]))
        raise NotBirationalError(
            f"rest vertex {vertex} at {pts[n].tolist()} lies outside the rest box "
            f"{lo.tolist()}..{hi.tolist()} by {out[n]:.3g}: the rest box must hold the rest "
            "lattice"
        )


def _rest_lattice(rest, cp, rest_box, free0, multipliers, tol):
    """`(rest vertices, rest box, rest lattice or None)`: `None` where the rest positions
    are the regular grid of the rest box (`φ_rest` is then the box's affine map)."""
    shape = cp.shape[:3]
    if rest is None:
        return (None if rest_box is None else _regular_grid(rest_box, shape)), rest_box, None
    rest = _as_vertices(rest)
    if rest.shape != cp.shape:
        raise NotBirationalError(f"rest positions have shape {rest.shape}, the lattice {cp.shape}")
    if rest_box is None:
        pts = rest.reshape(-1, 3)
        rest_box = (pts.min(axis=0), pts.max(axis=0))
    box = as_box(rest_box)
    diameter = float(np.ptp(rest.reshape(-1, 3), axis=0).max())
    if np.allclose(rest, _regular_grid(box, shape), atol=tol * diameter, rtol=0):
        return rest, box, None
    _check_rest_in_box(rest, box, tol)
    try:
        lat = solve_lattice(rest, free0, tol=tol, rest_box=box, multipliers=multipliers)
    except NotBirationalError as exc:
        raise NotBirationalError(f"the rest lattice: {exc.message}") from None
    return rest, box, lat


def solve_lattice(
    control_points: ArrayLike,
    free_weights: ArrayLike | None = None,
    rest: ArrayLike | None = None,
    tol: float = DEFAULT_TOL,
    *,
    rest_box: Box | None = None,
    multipliers: ArrayLike | None = None,
    outside: str = "none",
    apex: ArrayLike | None = None,
) -> BirationalLattice:
    """Classify, glue and solve a lattice of `(L+1, M+1, N+1, 3)` vertices.

    `free_weights` are cell `(0, 0, 0)`'s `(w000, w100, w010, w001)`; `multipliers` (three
    lists of `L`, `M`, `N` numbers) the ratio a new slab's first free weight takes where
    no neighbour fixes it (default 1). `rest` are the rest positions of the vertices
    (default: the regular grid of `rest_box`; other positions make a rest lattice of the
    same free weights, `D = φ ∘ φ_rest⁻¹`, inside `rest_box`, default their box);
    `outside="identity"` makes the deformation the identity outside the lattice, and is
    refused unless the outer faces stay at rest. `apex` (a point) checks that every s- and
    t-plane passes through it (a column lattice's apex; found from the vertices when not
    given). Raises `NotBirationalError` naming the cell, the face and the property that
    fails.
    """
    cp = _as_vertices(control_points)
    if outside not in ("none", "identity"):
        raise ValueError(f'outside must be "none" or "identity", got {outside!r}')
    shape = cp.shape[:3]
    free0 = np.ones(4) if free_weights is None else np.asarray(free_weights, dtype=float)
    rest, rest_box, rest_lat = _rest_lattice(rest, cp, rest_box, free0, multipliers, tol)
    kind = _kind_of(cp, tol)
    if apex is not None:
        apex = np.asarray(apex, dtype=float).reshape(3)
        check_apex(cp, apex, tol)
    elif kind == "column" and shape != (2, 2, 2):
        apex = find_apex(cp, tol)
    cells: dict = {}
    for a, b, c in itertools.product(*(range(n - 1) for n in shape)):
        free = _free_from_neighbours(cells, a, b, c, free0, multipliers)
        try:
            cell = solve(cp[a : a + 2, b : b + 2, c : c + 2], free, tol=tol)
        except NotBirationalError as exc:
            raise NotBirationalError(f"{_cell_label(a, b, c)}: {exc}") from None
        allowed = ("111",) if kind == "plane" else ("111", "112")
        if shape != (2, 2, 2) and cell.kind not in allowed:
            raise NotBirationalError(
                f"{_cell_label(a, b, c)} is of type {cell.kind}, but the cells of a {kind} "
                f"lattice are of type {' or '.join(allowed)} (its quadric faces must be the "
                "u faces, along the columns)"
            )
        cells[(a, b, c)] = cell
    _check_glue(cells, shape, GLUE_TOL)
    _check_orientation(cells)
    if shape == (2, 2, 2):
        kind = "plane" if cells[(0, 0, 0)].kind == "111" else "column"
    order = sorted(cells)
    lat = BirationalLattice(
        cp,
        kind,
        tuple(cells[k] for k in order),
        free0,
        rest,
        None if rest_box is None else as_box(rest_box),
        outside,
        rest_lat,
        apex,
    )
    if outside == "identity":
        if lat.rest_box is None:
            raise NotBirationalError('outside="identity" needs rest positions or a rest_box')
        _check_identity_outside(lat, max(tol, 1e-9))
    return lat


def plane_lattice(
    s_planes: ArrayLike,  # (L + 1, 4)
    t_planes: ArrayLike,  # (M + 1, 4)
    u_planes: ArrayLike,  # (N + 1, 4)
    multipliers: ArrayLike | None = None,  # lists of L, M and N numbers
    *,
    free_weights: ArrayLike | None = None,
    rest_box: Box | None = None,
    outside: str = "none",
    tol: float = DEFAULT_TOL,
    rest_planes: tuple[ArrayLike, ArrayLike, ArrayLike] | None = None,
) -> BirationalLattice:
    """A plane lattice from its three families of planes `(a0, a1, a2, a3)`:
    `a0 + a1 x + a2 y + a3 z = 0`; vertex `(a, b, c)` is `σ^a ∩ τ^b ∩ υ^c`.
    `rest_planes` (three families of the same sizes) give the rest positions (default:
    the regular grid of `rest_box`): `D` takes the rest lattice onto this one."""
    cp = _plane_vertices(s_planes, t_planes, u_planes)
    rest = None if rest_planes is None else _plane_vertices(*rest_planes)
    if rest is not None and rest.shape != cp.shape:
        raise NotBirationalError(
            f"rest_planes make {rest.shape[:3]} vertices, the planes {cp.shape[:3]}"
        )
    return solve_lattice(
        cp,
        free_weights,
        rest,
        tol=tol,
        rest_box=rest_box,
        multipliers=multipliers,
        outside=outside,
    )


def _plane_vertices(s_planes, t_planes, u_planes) -> np.ndarray:
    """Vertex `(a, b, c)` = `σ^a ∩ τ^b ∩ υ^c` of three families of planes."""
    fam = [np.asarray(f, dtype=float).reshape(-1, 4) for f in (s_planes, t_planes, u_planes)]
    shape = tuple(len(f) for f in fam)
    cp = np.zeros(shape + (3,))
    for a, b, c in itertools.product(*(range(n) for n in shape)):
        m = np.stack([fam[0][a], fam[1][b], fam[2][c]])
        try:
            cp[a, b, c] = np.linalg.solve(m[:, 1:], -m[:, 0])
        except np.linalg.LinAlgError:
            raise NotBirationalError(f"planes σ{a}, τ{b}, υ{c} do not meet in one point") from None
    return cp


def column_lattice(
    rest_box: Box,
    cells: tuple[int, int, int],
    *,
    direction: ArrayLike | None = None,
    apex: ArrayLike | None = None,
    offsets: ArrayLike | None = None,
    free_weights: ArrayLike | None = None,
    outside: str | None = None,
    tol: float = DEFAULT_TOL,
    rest_offsets: ArrayLike | None = None,
) -> BirationalLattice:
    """A column lattice on `rest_box` with `cells` `(L, M, N)`.

    `V` at infinity (default): the vertices start on the regular grid of the rest box and
    each slides along its column, parallel to `direction` (±z, the `u` axis; default +z),
    by `offsets` `(L+1, M+1, N+1)` world distances (default 0): a displacement along one
    direction, e.g. to flatten a curved layer. A finite `apex` `V` (below or above the
    box along z): the rest lattice is the frustum of lines from `V` through the regular
    grid of the box's face farther from `V`, cut by the regular `z` planes
    (`columns.column_rest`), and each vertex slides along its line by `offsets`, positive
    away from `V`: a radial deformation, growing or shrinking a region about `V`. With
    only interior vertices moved the outer faces stay fixed, and `outside` defaults to
    "identity" (the deformation is the identity outside the lattice: a local
    deformation). `rest_offsets` `(L+1, M+1, N+1)` put the rest vertices themselves off
    that grid, along the same lines (`D` takes each rest vertex to its vertex).
    """
    lo, hi = as_box(rest_box)
    shape = tuple(int(n) + 1 for n in np.broadcast_to(cells, (3,)))
    if apex is not None and direction is not None:
        raise NotBirationalError(
            "give a column lattice's direction (apex at infinity) or its apex, not both"
        )
    base, dirs = column_rest(lo, hi, shape, apex=apex, direction=direction)
    off, rest_off = (
        _offsets(v, name, shape)
        for v, name in ((offsets, "offsets"), (rest_offsets, "rest_offsets"))
    )
    grid = base + rest_off[..., None] * dirs[:, :, None, :]
    cp = base + off[..., None] * dirs[:, :, None, :]
    check_order(base, grid, dirs, apex, tol)
    check_order(base, cp, dirs, apex, tol)
    moved = off - rest_off
    interior_only = not (
        np.any(moved[[0, -1]]) or np.any(moved[:, [0, -1]]) or np.any(moved[:, :, [0, -1]])
    )
    if outside is None:
        outside = "identity" if interior_only else "none"
    return solve_lattice(
        cp, free_weights, rest=grid, tol=tol, rest_box=(lo, hi), outside=outside, apex=apex
    )


def _offsets(value, name: str, shape) -> np.ndarray:
    off = np.zeros(shape) if value is None else np.asarray(value, dtype=float)
    if off.shape != shape:
        raise NotBirationalError(f"{name} must have shape {shape}, got {off.shape}")
    if not np.all(np.isfinite(off)):
        raise NotBirationalError(f"{name} must be finite")
    return off
