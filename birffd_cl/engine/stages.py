"""The stages of a warp map: one map's or one lattice's closed-form inverse, written in the
coordinates of the stage before it (float64, the mirror of the kernels' `lattice_stage`).

A stage holds the blocks of its cells (one for a single map), each composed with the 4x4
affine `H` from the stage's input coordinates to world. A lattice stage finds a point's
cell per axis by counting the slab boundaries it lies past (the sign of each inner
boundary plane, `A0` of the cell beyond it), takes that slab's planar parameter, and for
a column lattice the `u` cell along the column: the first whose quadric `u` parameter is
in `[0, 1]` (the ends extrapolate). Outside its cube a lattice with `outside="identity"`
returns the rest-box parameters `B⁻¹(H x)` of the point: the identity there.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core import closed_form
from ..core.cells import BirationalLattice

SINGLE, PLANE, COLUMN = 0, 1, 2
A0, A1 = closed_form.PLANE_NAMES.index("A0"), closed_form.PLANE_NAMES.index("A1")
KIND_CODES = {"plane": PLANE, "column": COLUMN}
REST_BLOCK = 32
"""Floats of a rest cell: 8 homogeneous control points `(w q, w)` (lattice.cl's
REST_BLOCK, passed to every build by `opencl.shared_defines`)."""


@dataclass(frozen=True, eq=False)
class Stage:
    """One map or lattice of a chain, in the coordinates of the stage before it."""

    kind: int
    cells: tuple[int, int, int]
    blocks: np.ndarray
    """`(L*M*N, BLOCK_SIZE)`, cell `(a, b, c)` at `(a*M + b)*N + c`."""
    quadric_axis: int
    identity_outside: bool
    to_rest: np.ndarray
    """4x4: stage input coordinates to rest-box parameters, `(1, p) = to_rest @ (1, x)`."""
    rest_blocks: np.ndarray | None = None
    """`(L*M*N, REST_BLOCK)` for a lattice with a rest lattice (`φ_rest`, not the rest
    box's map): each rest cell's homogeneous control points `(w q, w)` in rest-box
    parameters `q`, `[i][j][k]` in C order. `rest_forward` takes the stage's global
    parameters there."""

    def cell_index(self, a, b, c):
        _, m, n = self.cells
        return (np.asarray(a) * m + np.asarray(b)) * n + np.asarray(c)

    def _planes(self, cell, axis: int, plane: int, x: np.ndarray) -> np.ndarray:
        blk = self.blocks[cell]
        coeff = blk.reshape(blk.shape[:-1] + (3, closed_form.PLANES_PER_AXIS, 4))[
            ..., axis, plane, :
        ]
        return coeff[..., 0] + np.einsum("...k,...k->...", coeff[..., 1:], x)

    def _slab(self, axis: int, x: np.ndarray) -> np.ndarray:
        count = np.zeros(len(x), int)
        for a in range(1, self.cells[axis]):
            idx = [0, 0, 0]
            idx[axis] = a
            a0 = self._planes(int(self.cell_index(*idx)), axis, A0, x)
            count += a0 >= 0
        return count

    def _planar_local(self, axis: int, slab: np.ndarray, x: np.ndarray) -> np.ndarray:
        idx = [np.zeros_like(slab)] * 3
        idx[axis] = slab
        cell = self.cell_index(*idx)
        a0 = self._planes(cell, axis, A0, x)
        a1 = self._planes(cell, axis, A1, x)
        with np.errstate(divide="ignore", invalid="ignore"):
            return a0 / (a0 + a1)

    def inverse(self, x: np.ndarray, with_identity: bool = False):
        """Parameters `(n, 3)` of this stage at points `(n, 3)` of its input coordinates
        (and, `with_identity`, the mask of points mapped by the identity outside)."""
        x = np.asarray(x, dtype=float)
        if self.kind == SINGLE:
            p = closed_form.inverse_map(self.blocks[0], x)
        else:
            n = np.array(self.cells, float)
            slabs, local = [], []
            for axis in range(2 if self.kind == COLUMN else 3):
                s = self._slab(axis, x)
                slabs.append(s)
                local.append(self._planar_local(axis, s, x))
            if self.kind == COLUMN:
                c, u = self._column(slabs[0], slabs[1], x)
                slabs.append(c)
                local.append(u)
            p = (np.stack(slabs, axis=1) + np.stack(local, axis=1)) / n
        off = np.zeros(len(x), bool)
        if self.identity_outside:
            with np.errstate(invalid="ignore"):
                off = ~np.all((p >= 0) & (p <= 1), axis=1)
            p[off] = x[off] @ self.to_rest[1:, 1:].T + self.to_rest[1:, 0]
        return (p, off) if with_identity else p

    def _column(self, a, b, x):
        """`(c, u)` along the column `(a, b)` of each point."""
        n_cells = self.cells[2]
        us = []
        for c in range(n_cells):
            cell = self.cell_index(a, b, np.full_like(a, c))
            vals = closed_form.numerators(_values(self.blocks[cell], x))
            with np.errstate(divide="ignore", invalid="ignore"):
                us.append(vals[0][:, 2] / (vals[0][:, 2] + vals[1][:, 2]))
        us = np.stack(us, axis=1)
        with np.errstate(invalid="ignore"):
            inside = (us >= 0) & (us <= 1)
        first = np.where(
            inside.any(axis=1), inside.argmax(axis=1), np.where(us[:, 0] < 0, 0, n_cells - 1)
        )
        return first, us[np.arange(len(x)), first]

    def rest_forward(self, p: np.ndarray, ident: np.ndarray, scale) -> np.ndarray:
        """Rest-box parameters `φ_rest(g)` (scaled) of the global parameters `p = g scale`
        (scaled) of the points not mapped by the identity (`ident`); unchanged without a
        rest lattice. The cell is `floor(g n)` clamped (NaN: cell 0), so points off the
        cube extrapolate its outer cells, as the kernels' `lattice_rest_v`."""
        if self.rest_blocks is None:
            return p
        g = p / scale
        q, _ = self._rest_eval(g)
        return np.where(ident[:, None], p, q * scale)

    def _rest_eval(self, g: np.ndarray):
        n = np.array(self.cells, float)
        scaled = g * n
        idx = np.clip(np.floor(np.nan_to_num(scaled)), 0, n - 1).astype(int)
        blk = self.rest_blocks[self.cell_index(idx[:, 0], idx[:, 1], idx[:, 2])]
        q, jac = rational_trilinear(blk.reshape(len(g), 8, 4), scaled - idx)
        return q, jac * n[None, None, :]

    def rest_det(self, g: np.ndarray) -> np.ndarray:
        """`det d φ_rest / d g` (rest-box over global parameters) at `g` clamped to the
        cube; 1 without a rest lattice."""
        if self.rest_blocks is None:
            return np.ones(len(g))
        _, jac = self._rest_eval(np.clip(g, 0.0, 1.0))
        return np.linalg.det(jac)

    def locate_cells(self, x: np.ndarray) -> np.ndarray:
        """Flat cell index of each point (0 for a single map)."""
        if self.kind == SINGLE:
            return np.zeros(len(x), int)
        p = self.inverse(x)
        idx = np.clip(
            np.floor(np.nan_to_num(p) * np.array(self.cells)), 0, np.array(self.cells) - 1
        ).astype(int)
        return self.cell_index(idx[:, 0], idx[:, 1], idx[:, 2])

    def inverse_jacobian_det(self, x: np.ndarray) -> np.ndarray:
        """`det d p / d x` (global parameters) at points of the stage's input coordinates."""
        x = np.asarray(x, dtype=float)
        cells = self.locate_cells(x)
        det = np.empty(len(x))
        for cell in np.unique(cells):
            sel = cells == cell
            det[sel] = np.linalg.det(closed_form.inverse_jacobian(self.blocks[cell], x[sel]))
        det /= float(np.prod(self.cells))
        if self.rest_blocks is not None:
            det *= self.rest_det(self.inverse(x))
        if self.identity_outside:
            _, off = self.inverse(x, with_identity=True)
            det[off] = np.linalg.det(self.to_rest[1:, 1:])
        return det


def rational_trilinear(blocks: np.ndarray, local: np.ndarray):
    """Rational trilinear maps `(n, 8, 4)` (homogeneous `(w q, w)`, `[i][j][k]` in C
    order) at local parameters `(n, 3)`: the points `(n, 3)` and `d q / d local`
    `(n, 3, 3)`."""
    b = np.stack([1.0 - local, local], axis=1)  # (n, 2, 3): B_i of each axis
    db = np.array([-1.0, 1.0])
    h = np.zeros((len(local), 4))
    dh = np.zeros((len(local), 3, 4))
    for n, (i, j, k) in enumerate(np.ndindex(2, 2, 2)):
        bi, bj, bk = b[:, i, 0], b[:, j, 1], b[:, k, 2]
        c = blocks[:, n]
        h += (bi * bj * bk)[:, None] * c
        dh[:, 0] += (db[i] * bj * bk)[:, None] * c
        dh[:, 1] += (bi * db[j] * bk)[:, None] * c
        dh[:, 2] += (bi * bj * db[k])[:, None] * c
    w = h[:, 3:]
    with np.errstate(divide="ignore", invalid="ignore"):
        q = h[:, :3] / w
        jac = (dh[:, :, :3] - dh[:, :, 3:] * q[:, None, :]) / w[:, None, :]
    return q, np.swapaxes(jac, 1, 2)


def _values(blocks: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Plane values `(n, 3, 6)` of per-point blocks `(n, BLOCK_SIZE)` at points `(n, 3)`."""
    pl = blocks.reshape(len(blocks), 3, closed_form.PLANES_PER_AXIS, 4)
    return pl[..., 0] + np.einsum("napk,nk->nap", pl[..., 1:], x)


def rest_blocks(rest: BirationalLattice, box) -> np.ndarray:
    """`(L*M*N, REST_BLOCK)`: each cell of `rest` as homogeneous `(w q, w)` with `q` its
    control points in the parameters of `box`."""
    lo, hi = box
    out = []
    for cell in rest.cell_maps:
        w = cell.weights[..., None] / np.abs(cell.weights).max()  # float32's range
        q = (cell.control_points - lo) / (hi - lo)
        out.append(np.concatenate([w * q, w], axis=-1).reshape(REST_BLOCK))
    return np.stack(out)


def make_stage(m, h: np.ndarray) -> Stage:
    """The stage of map or lattice `m` whose input coordinates reach world by `h`."""
    lo, hi = m.rest_box
    to_world_inv = np.linalg.inv(h)
    unit = np.eye(4)
    unit[1:, 0] = -lo / (hi - lo)
    unit[1:, 1:] = np.diag(1.0 / (hi - lo))
    to_rest = unit @ to_world_inv
    if isinstance(m, BirationalLattice):
        blocks = np.stack(
            [closed_form.compose_affine(c.inverse_coefficients(), h) for c in m.cell_maps]
        )
        rest = None if m.rest_lattice is None else rest_blocks(m.rest_lattice, (lo, hi))
        return Stage(
            KIND_CODES[m.kind], m.cells, blocks, -1, m.outside == "identity", to_rest, rest
        )
    block = closed_form.compose_affine(m.inverse_coefficients(), h)
    return Stage(SINGLE, (1, 1, 1), block[None], m.quadric_axis, False, to_rest)
