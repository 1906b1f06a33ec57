"""The inverse coefficient block and its numpy evaluation.

This module is the numpy mirror of `kernels/closed_form.cl`; both use the same
names. The block is the only thing the kernels know about a deformation.

Block layout (`BLOCK_SIZE = 72` floats): for each parameter axis `a` in
`(s, t, u)`, six planes of 4 coefficients each, at offset `24 * a`::

    P, Q, A0, B0, A1, B1          (each a 4-vector pi, <pi, X> with X = (1, x, y, z))

and, writing `L(x) = <L, (1, x)>` for the value of a plane at a point::

    N_a = P(x) A0(x) + Q(x) B0(x)
    M_a = P(x) A1(x) + Q(x) B1(x)
    param_a = N_a / (N_a + M_a)

A planar axis (MATH.md eq. 3.11) has `P = (1, 0, 0, 0)`, `Q = B0 = B1 = 0`,
`A0 = sigma0`, `A1 = -alpha sigma1`. The quadric axis of a type (1,1,2) map has
`P = sigma1`, `Q = sigma0`, `A0 = ups00/delta00`, `B0 = -eps ups10/delta10`,
`A1 = -gamma ups01/delta01`, `B1 = gamma eps ups11/delta11` (MATH.md section 3.7).
Inside the deformed region `N_a > 0` and `M_a > 0` for every axis (both terms of
every denominator positive: no cancellation).
"""

from __future__ import annotations

import numpy as np

PLANES_PER_AXIS = 6
BLOCK_SIZE = 3 * PLANES_PER_AXIS * 4
PLANE_NAMES = ("P", "Q", "A0", "B0", "A1", "B1")
PLANE_P, PLANE_Q, PLANE_A0, PLANE_B0, PLANE_A1, PLANE_B1 = range(PLANES_PER_AXIS)
"""Each plane's index within its axis, in `PLANE_NAMES` order. These constants and
`PLANES_PER_AXIS`, `BLOCK_SIZE` reach every kernel build as `-D` defines
(`opencl.shared_defines`); `kernels/closed_form.cl` holds the same values as fallbacks."""


def planar_axis(plane0: np.ndarray, plane1_scaled: np.ndarray) -> np.ndarray:
    """The 6 planes of an axis `param = L0 / (L0 + L1)`."""
    axis = np.zeros((PLANES_PER_AXIS, 4))
    axis[0, 0] = 1.0
    axis[2] = plane0
    axis[4] = plane1_scaled
    return axis


def as_planes(block: np.ndarray) -> np.ndarray:
    """View a flat block as `(3 axes, 6 planes, 4)`."""
    return np.asarray(block, dtype=float).reshape(3, PLANES_PER_AXIS, 4)


def compose_affine(block: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Block for coordinates `y` where `(1, x) = h @ (1, y)` (h: 4x4 homogeneous)."""
    planes = as_planes(block)
    return (planes @ np.asarray(h, dtype=float)).reshape(BLOCK_SIZE)


def plane_values(block: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    """Values of all 18 planes at points `(n, 3)`: shape `(n, 3, 6)`."""
    planes = as_planes(block)
    xyz = np.asarray(xyz, dtype=float)
    return planes[None, :, :, 0] + np.einsum("apk,nk->nap", planes[:, :, 1:], xyz)


def numerators(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`(N, M)` per axis from plane values `(n, 3, 6)`."""
    p, q, a0, b0, a1, b1 = (values[..., i] for i in range(PLANES_PER_AXIS))
    return p * a0 + q * b0, p * a1 + q * b1


def inverse_map(block: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    """Closed-form `phi^-1`: world points `(n, 3)` to parameters `(n, 3)`."""
    n, m = numerators(plane_values(block, xyz))
    with np.errstate(divide="ignore", invalid="ignore"):
        return n / (n + m)


def inverse_jacobian(block: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    """`d(s, t, u) / d(x, y, z)` at world points: `(n, 3, 3)`, row = parameter."""
    planes = as_planes(block)
    values = plane_values(block, xyz)
    grads = planes[:, :, 1:]  # (3, 6, 3)
    p, q, a0, b0, a1, b1 = (values[..., i, None] for i in range(PLANES_PER_AXIS))
    gp, gq, ga0, gb0, ga1, gb1 = (grads[None, :, i, :] for i in range(PLANES_PER_AXIS))
    n = p * a0 + q * b0
    m = p * a1 + q * b1
    grad_n = gp * a0 + p * ga0 + gq * b0 + q * gb0
    grad_m = gp * a1 + p * ga1 + gq * b1 + q * gb1
    with np.errstate(divide="ignore", invalid="ignore"):
        return (m * grad_n - n * grad_m) / (n + m) ** 2


def kernel_block(
    block: np.ndarray, n_in, out_extent: float, quadric_axis: int, rtol: float = 1e-9
) -> tuple[np.ndarray, int]:
    """The block as the kernels take it, and its `AFFINE_MASK`.

    A planar axis whose `N + M` is constant over the output grid (within `rtol` across
    `out_extent` voxels) is affine: its two planes are rescaled so that `N + M = n`,
    the input size along that axis, making `param * n = N` exact without a division.
    The rescaled block represents the same map (`N / (N + M)` is scale-invariant).
    """
    planes = as_planes(block).copy()
    mask = 0
    for axis in range(3):
        if axis == quadric_axis:
            continue
        total = planes[axis, 2] + planes[axis, 4]
        if total[0] != 0 and np.abs(total[1:]).sum() * out_extent <= rtol * abs(total[0]):
            a0 = planes[axis, 2] * (n_in[axis] / total[0])
            planes[axis, 2] = a0
            planes[axis, 4] = -a0
            planes[axis, 4, 0] += n_in[axis]
            mask |= 1 << axis
    return fit_float32(planes, mask, quadric_axis), mask


def fit_float32(block: np.ndarray, mask: int = 0, quadric_axis: int | None = None) -> np.ndarray:
    """The block with its plane groups rescaled by powers of two into float32's range.

    `N/(N+M)` is invariant under scaling `(P, Q)` together and `(A0, B0, A1, B1)` together;
    powers of two are exact, and only far-out blocks change. Axes in `mask` are left as
    they are; `quadric_axis=None` treats every axis in the full form (later chain stages).
    """
    planes = as_planes(block).copy()
    for axis in range(3):
        if (mask >> axis) & 1:
            continue
        full = quadric_axis is None or axis == quadric_axis
        groups = [[0, 1], [2, 3, 4, 5]] if full else [[2, 3, 4, 5]]
        for group in groups:
            big = float(np.abs(planes[axis, group]).max())
            if np.isfinite(big) and big > 0 and not 2.0**-60 <= big <= 2.0**60:
                planes[axis, group] *= 2.0 ** -int(np.frexp(big)[1])
    return planes.reshape(BLOCK_SIZE)


def inverse_map_grid(
    block: np.ndarray,
    z_range: tuple[int, int],
    ny: int,
    nx: int,
    dtype=np.float64,
    *,
    y0: int = 0,
    x0: int = 0,
) -> np.ndarray:
    """`inverse_map` on the index grid `iz in z_range`, `y0 <= iy < y0 + ny`,
    `x0 <= ix < x0 + nx`: `(nz', ny, nx, 3)`.

    Plane values are sums of broadcast 1D terms, and the constant planes of a planar
    axis (P = 1, Q = B0 = B1 = 0) are not evaluated at all.
    """
    planes = as_planes(block).astype(dtype)
    ix = np.arange(x0, x0 + nx, dtype=dtype)[None, None, :]
    iy = np.arange(y0, y0 + ny, dtype=dtype)[None, :, None]
    iz = np.arange(*z_range, dtype=dtype)[:, None, None]

    def value(pl):
        return pl[0] + pl[1] * ix + pl[2] * iy + pl[3] * iz

    out = np.empty((z_range[1] - z_range[0], ny, nx, 3), dtype)
    for axis in range(3):
        p, q, a0, b0, a1, b1 = planes[axis]
        n = value(a0)
        m = value(a1)
        if np.any(p[1:]) or p[0] != 1.0 or np.any(q) or np.any(b0) or np.any(b1):
            pv, qv = value(p), value(q)
            n = pv * n + qv * value(b0)
            m = pv * m + qv * value(b1)
        with np.errstate(divide="ignore", invalid="ignore"):
            out[..., axis] = n / (n + m)
    return out
