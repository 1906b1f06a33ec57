"""The numpy reference of the warp pipeline (float64), mirroring `kernels/warp.cl`.

Same names and structure as the kernels: the chain's stages from output-index
coordinates (`WarpMap.params`, the mirror of `map_point` and `input_index`), then
`sample_nearest`, `sample_linear` or `sample_cubic` from a block of the input that
starts at `offset`. It differs from the kernels only in precision: float64 throughout.
"""

from __future__ import annotations

import numpy as np

NUMPY_CHUNK_POINTS = 1 << 19
"""Output voxels the numpy reference evaluates at a time (about 400 bytes each)."""


def _index_grid(dst_shape, z_range, y0: int = 0, x0: int = 0) -> np.ndarray:
    """Output-index points `(ix, iy, iz)` of planes `z_range` as `(n, 3)`."""
    _, ny, nx = dst_shape
    iz, iy, ix = np.meshgrid(
        np.arange(*z_range), np.arange(y0, y0 + ny), np.arange(x0, x0 + nx), indexing="ij"
    )
    return np.stack([ix.ravel(), iy.ravel(), iz.ravel()], axis=-1).astype(float)


def _src_index(src_shape, offset, ix, iy, iz):
    """Flat voxel index into the block (clamped to it for safety), as in interpolation.cl."""
    nz, ny, nx = src_shape
    ix = np.clip(ix - offset[0], 0, nx - 1)
    iy = np.clip(iy - offset[1], 0, ny - 1)
    iz = np.clip(iz - offset[2], 0, nz - 1)
    return (iz * ny + iy) * nx + ix


def sample_nearest(src, offset, full, f):
    idx = [np.clip(np.floor(f[:, a] + 0.5).astype(np.int64), 0, full[a] - 1) for a in range(3)]
    flat = src.reshape(-1, src.shape[3])
    return flat[_src_index(src.shape[:3], offset, *idx)].astype(float)


def linear_tap(f, n):
    f = np.clip(f, 0.0, n - 1)
    i0 = np.minimum(np.floor(f).astype(np.int64), max(n - 2, 0))
    return i0, f - i0


def sample_linear(src, offset, full, f):
    flat = src.reshape(-1, src.shape[3])
    taps = [linear_tap(f[:, a], full[a]) for a in range(3)]
    out = 0.0
    for dz, dy, dx in np.ndindex(2, 2, 2):
        w = 1.0
        idx = []
        for a, d in zip(range(3), (dx, dy, dz), strict=True):
            i0, t = taps[a]
            idx.append(np.minimum(i0 + d, full[a] - 1))
            w = w * (t if d else 1.0 - t)
        out = out + w[:, None] * flat[_src_index(src.shape[:3], offset, *idx)]
    return out


def bspline_weights(t):
    """Cubic B-spline weights of the taps floor(f)-1 .. floor(f)+2: `(n, 4)`."""
    s = 1.0 - t
    return (
        np.stack([s**3, 4 - 6 * t**2 + 3 * t**3, 1 + 3 * t + 3 * t**2 - 3 * t**3, t**3], axis=-1)
        / 6.0
    )


def sample_cubic(src, offset, full, f):
    flat = src.reshape(-1, src.shape[3])
    base = np.floor(f).astype(np.int64) - 1
    w = [bspline_weights(f[:, a] - np.floor(f[:, a])) for a in range(3)]
    out = 0.0
    for k, j, i in np.ndindex(4, 4, 4):
        weight = w[0][:, i] * w[1][:, j] * w[2][:, k]
        idx = _src_index(src.shape[:3], offset, base[:, 0] + i, base[:, 1] + j, base[:, 2] + k)
        out = out + weight[:, None] * flat[idx]
    return out


SAMPLERS = {0: sample_nearest, 1: sample_linear, 3: sample_cubic}


def warp_planes(
    src,
    offset,
    full,
    wmap,
    dst_shape,
    z_range,
    *,
    order,
    mode,
    cval,
    mass_preserving=False,
    cubic_pad=0,
    y0=0,
    x0=0,
) -> np.ndarray:
    """Warp output planes `z_range`, rows `y0:y0+ny`, columns `x0:x0+nx` (output indices):
    float64 `(nz', ny, nx, c)`.

    `src` is the input block `(z, y, x, c)` (or cubic coefficients), `offset` its
    start `(x, y, z)` in the full volume of shape `full` `(x, y, z)`; `wmap` is the
    `WarpMap` (stage 0 in output-index coordinates of the whole output).
    """
    x = _index_grid(dst_shape, z_range, y0, x0)
    _, f, valid = wmap.params(x, mode)
    out = np.full((len(x), src.shape[3]), float(cval))
    f = f[valid] + cubic_pad
    if len(f):
        with np.errstate(invalid="ignore"):  # 0 * NaN in a stencil: NaN, as in the kernels
            v = SAMPLERS[order](src, offset, full, f)
        if mass_preserving:
            det = wmap.inverse_jacobian_det(x[valid], mode)
            v = v * np.abs(det * wmap.det_scale)[:, None]
        out[valid] = v
    return out.reshape((z_range[1] - z_range[0],) + tuple(dst_shape[1:]) + (src.shape[3],))


def jacobian_planes(wmap, z_range, *, cval) -> np.ndarray:
    """Forward volume change per output voxel of planes `z_range` (float64)."""
    x = _index_grid(wmap.out_grid.shape, z_range)
    inside = np.ones(len(x), bool)
    p = x
    for st in wmap.stage_list:
        p, ident = st.inverse(p, with_identity=True)
        with np.errstate(invalid="ignore"):
            inside &= ident | np.all((p >= 0.0) & (p <= 1.0), axis=1)
        p = st.rest_forward(p, ident, np.ones(3))
    out = np.full(len(x), float(cval))
    if inside.any():
        det = wmap.inverse_jacobian_det(x[inside])
        out[inside] = 1.0 / (wmap.det_scale * det)
    return out.reshape((z_range[1] - z_range[0],) + tuple(wmap.out_grid.shape[1:]))
