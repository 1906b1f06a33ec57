"""A deformation bound to an input and an output grid: exactly what the kernels evaluate.

For an output voxel at index `x` (world point `X` through the output grid's affine,
direction included) the chain `D = dN ∘ … ∘ d1` is undone stage by stage, each stage one
closed-form inverse: stage 0 is `dN⁻¹`'s `φ_N⁻¹` written in output-index coordinates, stage
`k` is the next map's `φ⁻¹` written in the previous stage's parameters (its rest box `B`
folded in: planes are 4-vectors, so this is one 4x4 product). The last stage gives the
parameters `p` of `d1`; `q = K p` (per axis, `K` chosen below) and the continuous input
index is `f = M q + c`: `B_1` followed by the input grid's inverse affine (its spacing,
origin and direction), so a file's voxel order, flips and direction never change the
world result.

`K` is the column norm of that affine, so `M` is exactly `±1` / `0` for inputs whose axes
are world axes up to order and sign (`INDEX_MAP 0` when `M = I`, `c = -1/2`: today's
`f = q - 1/2`). Where the rest box is not the input's own box (an oblique input, or a
rest box given by the user), points inside the cube can fall outside the input; there
`INDEX_BOX` makes them `cval` (or clamps them, `mode="nearest"`), as ITK's resampler does
outside the buffer.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from ..core import closed_form
from ..core.chain import Chain, as_chain
from ..core.grid import Grid
from .stages import SINGLE, Stage, make_stage

STAGE_HEADER = 32
"""Floats of each stage's header at the start of the kernels' constant buffer: kind, L, M,
N, offset of its blocks, identity outside, rest cells follow the blocks (1/0), 1 spare, its
scaled `to_rest` rows (3x4), and for stage 0 the output-index -> input-index rows (3x4) its
identity voxels use."""
INDEX_MAP_FLOATS = 12
"""Floats of the index map `[M | c]` after the stage blocks (every kernel build's
`INDEX_MAP_FLOATS`, `opencl.shared_defines`; warp.cl holds the same value as a fallback)."""


def _rest_affine(box) -> np.ndarray:
    """4x4 `H` with `(1, x) = H @ (1, p)`: the parameter cube onto the box."""
    lo, hi = box
    h = np.eye(4)
    h[1:, 0] = lo
    h[1:, 1:] = np.diag(hi - lo)
    return h


def _snap(values: np.ndarray, targets, tol: float) -> np.ndarray:
    out = np.array(values, dtype=float)
    for t in targets:
        out[np.abs(out - t) <= tol] = t
    return out


@dataclass(frozen=True, eq=False)
class WarpMap:
    """The stages, scale, index map and volume factor of one warp (float64)."""

    chain: Chain
    in_grid: Grid
    out_grid: Grid
    stage_list: tuple[Stage, ...]
    """Stage 0 in output-index coordinates, stage k in stage k-1's parameters."""
    scale: np.ndarray
    """`K` `(x, y, z)`: the last stage's parameters are scaled to `q = K p`."""
    index_map: np.ndarray
    """`(3, 4)` `[M | c]`: continuous input index `f = M q + c`."""
    det_scale: float
    """`|det dB_1| / |det (output voxel)|`: world volume change from parameter space."""

    @property
    def stages(self) -> int:
        return len(self.stage_list)

    @property
    def quadric_axis(self) -> int:
        """Stage 0's quadric axis (-1: hexahedral, or a lattice; later stages are evaluated
        in the full form)."""
        return self.stage_list[0].quadric_axis

    @property
    def single_maps(self) -> bool:
        """Whether every stage is one map (no lattice)."""
        return all(st.kind == SINGLE for st in self.stage_list)

    @property
    def blocks(self) -> np.ndarray:
        """`(S, BLOCK_SIZE)`, one block a stage (single maps only)."""
        if not self.single_maps:
            raise ValueError("a lattice stage has one block per cell: use stage_list")
        return np.stack([st.blocks[0] for st in self.stage_list])

    def stage_scale(self, k: int) -> np.ndarray:
        """Scale of stage k's parameters: `K` for the last, 1 for the others."""
        return self.scale if k == self.stages - 1 else np.ones(3)

    @property
    def identity_outside(self) -> bool:
        """Whether a stage is the identity outside its cube (a lattice with fixed faces)."""
        return any(st.identity_outside for st in self.stage_list)

    @property
    def first_scale(self) -> np.ndarray:
        """Scale of stage 0's parameters: `K` for one map, 1 when more stages follow."""
        return self.stage_scale(0)

    @cached_property
    def identity_index(self) -> bool:
        """`f = q - 1/2` exactly (`INDEX_MAP 0`)."""
        return bool(
            np.array_equal(self.index_map[:, :3], np.eye(3))
            and np.all(self.index_map[:, 3] == -0.5)
        )

    @cached_property
    def direct_identity(self) -> bool:
        """One stage, the identity outside its cube: those voxels sample the input at their
        own point, through `to_index` (exact where the grids agree)."""
        return self.stages == 1 and self.stage_list[0].identity_outside

    @cached_property
    def to_index(self) -> np.ndarray:
        """`(3, 4)` rows `(c, x, y, z)`: output index -> input continuous index."""
        rows = (self.in_grid.world_to_index() @ self.out_grid.index_to_world())[1:]
        # float64 rounding of equal or voxel-shifted grids: snap to the exact half-integers
        half = np.rint(2 * rows) / 2
        return np.where(np.abs(rows - half) <= 1e-9 * (1 + np.abs(rows)), half, rows)

    @cached_property
    def index_box(self) -> bool:
        """Whether the cube maps onto more than the input box, or points off the cube
        sample the input (identity outside): `INDEX_BOX 1`."""
        if self.identity_outside:
            return True
        m = self.index_map[:, :3]
        perm = np.all(np.isin(m, (-1.0, 0.0, 1.0))) and np.all(np.abs(m).sum(axis=0) == 1)
        if not perm:
            return True
        corners = np.array([self.scale * np.array(c) for c in np.ndindex(2, 2, 2)])
        f = corners @ m.T + self.index_map[:, 3]
        n = self.in_grid.size_xyz
        return not (
            np.allclose(f.min(axis=0), -0.5, atol=1e-9)
            and np.allclose(f.max(axis=0), n - 0.5, atol=1e-9 * n)
        )

    def input_index(self, q: np.ndarray) -> np.ndarray:
        """`f = M q + c` of scaled parameters `(n, 3)`."""
        return q @ self.index_map[:, :3].T + self.index_map[:, 3]

    def index_range(self, plo: np.ndarray, phi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Box of input indices `f` over the parameter box `[plo, phi]` of the last map."""
        g = self.index_map[:, :3] * self.scale[None, :]
        a, b = g * plo[None, :], g * phi[None, :]
        c = self.index_map[:, 3]
        return c + np.minimum(a, b).sum(axis=1), c + np.maximum(a, b).sum(axis=1)

    def region_forward(self, p: np.ndarray) -> np.ndarray:
        """The chain's forward map of the last map's parameters `(n, 3)`, each later map
        extrapolated beyond its rest box (a rational map: finite but at its poles). For
        planning input regions only: a sample outside the chain's domain can only widen a
        region, and a domain thinner than the samples' spacing is not lost."""
        maps = self.chain.maps
        x = _rest_box_forward(maps[0], np.asarray(p, dtype=float))
        for m in maps[1:]:
            lo, hi = m.rest_box
            with np.errstate(all="ignore"):
                x = _rest_box_forward(m, (x - lo) / (hi - lo))
        return x

    def voxel_box(self, plo, phi, stencil: int) -> tuple[tuple[int, ...], tuple[int, ...]]:
        """Input voxel box `[lo, hi)` `(x, y, z)` read from the parameter box `[plo, phi]`
        (clipped to the cube) by a stencil reaching `stencil` voxels."""
        n = self.in_grid.size_xyz.astype(int)
        flo, fhi = self.index_range(np.clip(plo, 0.0, 1.0), np.clip(phi, 0.0, 1.0))
        lo = np.clip(np.floor(flo).astype(int) - stencil, 0, n - 1)
        hi = np.clip(np.ceil(fhi).astype(int) + stencil + 1, 1, n)
        return tuple(int(v) for v in lo), tuple(int(v) for v in hi)

    def output_index(self, world: np.ndarray) -> np.ndarray:
        """Output-grid continuous indices `(n, 3)` of world points."""
        w = self.out_grid.world_to_index()
        return world @ w[1:, 1:].T + w[1:, 0]

    def params(self, x: np.ndarray, mode: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Float64 mirror of the kernels' `map_point` at output-index points `(n, 3)`:
        `(q, f, valid)`: the last map's scaled parameters, input indices and the mask of
        points that sample the input (`mode="nearest"` clamps each stage instead)."""
        valid = np.ones(len(x), bool)
        p = x
        for k, st in enumerate(self.stage_list):
            scale = self.stage_scale(k)
            p, ident = st.inverse(p, with_identity=True)
            p = p * scale
            ok, clamped = _stage_ok(p, scale, mode, valid)
            p = np.where(ident[:, None], p, clamped)
            valid = np.where(ident, valid, ok)
            p = st.rest_forward(p, ident, scale)
        f = self.input_index(p)
        if self.direct_identity:
            direct = x @ self.to_index[:, 1:].T + self.to_index[:, 0]
            f = np.where(ident[:, None], direct, f)
        if self.index_box:
            n = self.in_grid.size_xyz
            if mode == "nearest":
                f = np.clip(f, -0.5, n - 0.5)
            else:
                with np.errstate(invalid="ignore"):
                    valid &= np.all((f >= -0.5) & (f <= n - 0.5), axis=1)
        return p, f, valid

    def raw_params(self, x: np.ndarray, mode: str = "constant") -> np.ndarray:
        """The last map's unscaled parameters at output-index points, unclamped; earlier
        stages as the kernels treat them (NaN where they leave their cube, or clamped to
        it with `mode="nearest"`)."""
        p = x
        for k, st in enumerate(self.stage_list):
            p, ident = st.inverse(p, with_identity=True)
            if k < self.stages - 1:
                _, q = _stage_ok(p, np.ones(3), mode, np.ones(len(p), bool))
                if mode != "nearest":
                    with np.errstate(invalid="ignore"):
                        q[~np.all((q >= 0.0) & (q <= 1.0), axis=1)] = np.nan
                p = np.where(ident[:, None], p, q)
            p = st.rest_forward(p, ident, np.ones(3))
        return p

    def inverse_jacobian_det(self, x: np.ndarray, mode: str = "constant") -> np.ndarray:
        """`det d p / d x` of the last map's (unscaled) parameters at output-index points."""
        det = np.ones(len(x))
        p = x
        for st in self.stage_list:
            det = det * st.inverse_jacobian_det(p)
            p, ident = st.inverse(p, with_identity=True)
            if mode == "nearest":
                p = np.where(ident[:, None], p, np.clip(p, 0.0, 1.0))
            p = st.rest_forward(p, ident, np.ones(3))
        return det

    def kernel_buffer(self, unit_scale: bool = False) -> tuple[np.ndarray, int]:
        """The kernels' constant buffer and stage 0's `AFFINE_MASK`.

        Layout: a header of `STAGE_HEADER` floats per stage, the index map `[M | c]`, then
        each stage's cell blocks (and after them its rest cells, `Stage.rest_blocks`, where
        header float 6 is 1). Stage 0 of one map is normalised by `kernel_block` (its
        affine axes exact); every other block only rescaled into float32's range.
        `unit_scale`: the last stage's parameters unscaled (the Jacobian kernel)."""
        header, blocks, offset, mask = [], [], 0, 0
        start = STAGE_HEADER * self.stages + INDEX_MAP_FLOATS
        for k, st in enumerate(self.stage_list):
            scale = np.ones(3) if unit_scale else self.stage_scale(k)
            if k == 0 and st.kind == SINGLE:
                first, mask = closed_form.kernel_block(
                    st.blocks[0], scale, max(self.out_grid.shape), st.quadric_axis
                )
                cells = [first]
            else:
                cells = [closed_form.fit_float32(b) for b in st.blocks]
            to_rest = st.to_rest[1:] * scale[:, None]  # rows (c, x, y, z) of scale * p
            direct = self.to_index if k == 0 else np.zeros((3, 4))
            rest = 0.0 if st.rest_blocks is None else 1.0
            header.append(
                np.concatenate(
                    [
                        [st.kind, *st.cells, start + offset, float(st.identity_outside), rest, 0.0],
                        to_rest.reshape(12),
                        direct.reshape(12),
                    ]
                )
            )
            blocks.extend(cells)
            offset += closed_form.BLOCK_SIZE * len(cells)
            if st.rest_blocks is not None:  # lattice.cl's rest cells, after the inverse's
                blocks.extend(st.rest_blocks)
                offset += st.rest_blocks.size
        values = np.concatenate([*header, self.index_map.reshape(INDEX_MAP_FLOATS), *blocks])
        return values, mask

    def stage_defines(self) -> dict:
        """The `-D` defines of this map's stages (warp.cl): stage 0's kind and cells, and
        whether a later stage needs the general (lattice or identity-outside) path."""
        first = self.stage_list[0]
        later = any(st.kind != SINGLE or st.identity_outside for st in self.stage_list[1:])
        return {
            "LATTICE0": first.kind,
            "LAT0_L": first.cells[0],
            "LAT0_M": first.cells[1],
            "LAT0_N": first.cells[2],
            "LATER_LATTICES": int(later),
        }


def _rest_box_forward(m, p: np.ndarray) -> np.ndarray:
    """`D(B(p))` of rest-box parameters: `φ(p)`, or for a lattice with a rest lattice
    `φ(φ_rest⁻¹(B p))` (the identity off it where the lattice is; else both extrapolated)."""
    rest = getattr(m, "rest_lattice", None)
    if rest is None:
        return m.forward(p)
    lo, hi = m.rest_box
    x = lo + p * (hi - lo)
    if m.outside == "identity":
        return m.deform(x)
    return m.forward(rest.inverse(x))


def _stage_ok(p, scale, mode, valid):
    if mode == "nearest":
        valid = valid & ~np.isnan(p).any(axis=1)
        return valid, np.clip(np.nan_to_num(p), 0.0, scale)
    with np.errstate(invalid="ignore"):
        return valid & np.all((p >= 0.0) & (p <= scale), axis=1), p


def build(deformation, in_grid: Grid, out_grid: Grid) -> WarpMap:
    """Bind `deformation` (a map, a lattice or a chain; maps without a rest box take the
    input's axis-aligned world box) to the grids."""
    chain = as_chain(deformation).with_rest_box(in_grid.world_box())
    maps = chain.maps[::-1]
    stages = [make_stage(maps[0], out_grid.index_to_world())]
    for prev, m in zip(maps, maps[1:], strict=False):
        stages.append(make_stage(m, _rest_affine(prev.rest_box)))
    first = chain.maps[0]
    to_index = in_grid.world_to_index() @ _rest_affine(first.rest_box)
    g, c = to_index[1:, 1:], to_index[1:, 0]
    k = np.abs(g).sum(axis=0)
    k = np.where(np.abs(k - np.rint(k)) <= 1e-9 * k, np.rint(k), k)
    m = _snap(g / k[None, :], (0.0, 1.0, -1.0), 1e-12)
    c = np.where(np.abs(c - np.rint(2 * c) / 2) <= 1e-9 * (1 + np.abs(c)), np.rint(2 * c) / 2, c)
    lo, hi = first.rest_box
    det_scale = float(np.prod(hi - lo) / np.prod(out_grid.spacing))
    return WarpMap(
        chain=chain,
        in_grid=in_grid,
        out_grid=out_grid,
        stage_list=tuple(stages),
        scale=k,
        index_map=np.concatenate([m, c[:, None]], axis=1),
        det_scale=det_scale,
    )
