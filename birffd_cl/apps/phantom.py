"""A 3D Shepp–Logan head phantom (ten ellipsoids) for demos and tests.

The ellipsoids are the usual 3D extension of the Shepp–Logan head (Kak & Slaney,
*Principles of Computerized Tomographic Imaging*, 1988, and M. Schabel's "3D Shepp-Logan
phantom", 2005) with the high-contrast "modified" intensities of Toft (1996): each
ellipsoid adds its intensity to every point inside it. Coordinates are normalised to
the cube ``[-1, 1]^3``; angles are z-x-z Euler angles ``(phi, theta, psi)`` in degrees.
"""

from __future__ import annotations

import numpy as np

from ..io.volume import Volume

__all__ = ["ELLIPSOIDS", "phantom_volume", "shepp_logan_3d", "shepp_logan_labels"]

# intensity, semi-axes (a, b, c), centre (x0, y0, z0), Euler angles (phi, theta, psi) in degrees
ELLIPSOIDS: tuple[tuple[float, ...], ...] = (
    # A      a       b      c      x0     y0      z0     phi  theta  psi
    (1.0, 0.6900, 0.920, 0.810, 0.00, 0.0000, 0.00, 0.0, 0.0, 0.0),  # skull
    (-0.8, 0.6624, 0.874, 0.780, 0.00, -0.0184, 0.00, 0.0, 0.0, 0.0),  # brain
    (-0.2, 0.1100, 0.310, 0.220, 0.22, 0.0000, 0.00, -18.0, 0.0, 10.0),  # right ventricle
    (-0.2, 0.1600, 0.410, 0.280, -0.22, 0.0000, 0.00, 18.0, 0.0, 10.0),  # left ventricle
    (0.1, 0.2100, 0.250, 0.410, 0.00, 0.3500, -0.15, 0.0, 0.0, 0.0),  # upper blob
    (0.1, 0.0460, 0.046, 0.050, 0.00, 0.1000, 0.25, 0.0, 0.0, 0.0),
    (0.1, 0.0460, 0.046, 0.050, 0.00, -0.1000, 0.25, 0.0, 0.0, 0.0),
    (0.1, 0.0460, 0.023, 0.050, -0.08, -0.6050, 0.00, 0.0, 0.0, 0.0),  # three small
    (0.1, 0.0230, 0.023, 0.020, 0.00, -0.6060, 0.00, 0.0, 0.0, 0.0),  # tumours at
    (0.1, 0.0230, 0.046, 0.020, 0.06, -0.6050, 0.00, 0.0, 0.0, 0.0),  # the bottom
)


def _euler_zxz(phi: float, theta: float, psi: float) -> np.ndarray:
    """Rotation taking world offsets into an ellipsoid's frame: ``Rz(psi) Rx(theta) Rz(phi)``."""

    def rz(a):
        c, s = np.cos(a), np.sin(a)
        return np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])

    def rx(a):
        c, s = np.cos(a), np.sin(a)
        return np.array([[1.0, 0.0, 0.0], [0.0, c, s], [0.0, -s, c]])

    phi, theta, psi = np.radians([phi, theta, psi])
    return rz(psi) @ rx(theta) @ rz(phi)


def _shape3(shape) -> tuple[int, int, int]:
    if np.isscalar(shape):
        shape = (shape,) * 3
    out = tuple(int(n) for n in shape)
    if len(out) != 3 or min(out) < 1:
        raise ValueError(f"shape must be 3 positive sizes (z, y, x), got {shape!r}")
    return out


def _paint(shape, paint) -> None:
    """Call ``paint(index, slices, inside)`` per ellipsoid, over its bounding block only.

    Voxel centres of an axis of ``n`` voxels sit at ``-1 + (2 i + 1) / n``.
    """
    nz, ny, nx = shape
    axes = [(np.arange(n) * 2.0 + 1.0) / n - 1.0 for n in (nx, ny, nz)]
    for index, (_, a, b, c, x0, y0, z0, phi, theta, psi) in enumerate(ELLIPSOIDS):
        rot = _euler_zxz(phi, theta, psi)
        semi = np.array([a, b, c])
        centre = np.array([x0, y0, z0])
        # half extent along world axis j: norm of row j of R^T diag(semi)
        half = np.linalg.norm(rot.T * semi[None, :], axis=1)
        ranges = []
        for coords, lo, hi in zip(axes, centre - half, centre + half, strict=True):
            i0, i1 = np.searchsorted(coords, [lo, hi], side="left")
            ranges.append((int(i0), int(min(i1 + 1, len(coords)))))
        (x_0, x_1), (y_0, y_1), (z_0, z_1) = ranges
        if x_1 <= x_0 or y_1 <= y_0 or z_1 <= z_0:
            continue
        x = axes[0][x_0:x_1][None, None, :] - x0
        y = axes[1][y_0:y_1][None, :, None] - y0
        z = axes[2][z_0:z_1][:, None, None] - z0
        q = [rot[r, 0] * x + rot[r, 1] * y + rot[r, 2] * z for r in range(3)]
        inside = (q[0] / a) ** 2 + (q[1] / b) ** 2 + (q[2] / c) ** 2 <= 1.0
        paint(index, (slice(z_0, z_1), slice(y_0, y_1), slice(x_0, x_1)), inside)


def shepp_logan_3d(shape=(128, 128, 128), dtype=np.float32) -> np.ndarray:
    """The modified 3D Shepp–Logan phantom as a `(z, y, x)` array with values in [0, 1].

    `shape` is `(nz, ny, nx)` or one size; the phantom fills the normalised cube
    `[-1, 1]^3` mapped onto the array (x along the last axis, z along the first).
    """
    shape = _shape3(shape)
    acc = np.zeros(shape, dtype=np.float64)

    def paint(index, where, inside):
        acc[where] += ELLIPSOIDS[index][0] * inside

    _paint(shape, paint)
    np.clip(acc, 0.0, 1.0, out=acc)
    dtype = np.dtype(dtype)
    if dtype.kind in "iu":
        return np.rint(acc * np.iinfo(dtype).max).astype(dtype)
    return acc.astype(dtype)


def shepp_logan_labels(shape=(128, 128, 128)) -> np.ndarray:
    """Label map of the phantom, uint8 `(z, y, x)`: 0 outside, else the number (1-10) of
    the last ellipsoid of `ELLIPSOIDS` containing the voxel centre."""
    shape = _shape3(shape)
    labels = np.zeros(shape, dtype=np.uint8)

    def paint(index, where, inside):
        labels[where][inside] = index + 1

    _paint(shape, paint)
    return labels


def phantom_volume(
    shape=(128, 128, 128), *, box=None, labels: bool = False, dtype=np.float32
) -> Volume:
    """The phantom as a `Volume` whose box (edge to edge) is `box = (lo, hi)` in world
    `(x, y, z)` units, default `[-1, 1]^3`: `spacing = (hi - lo) / (nx, ny, nz)`,
    `origin = lo + spacing / 2`. Pass `box=ffd.bounds()` to fill a net's bounding box.
    `labels=True` gives the uint8 label map instead of intensities.
    """
    shape = _shape3(shape)
    lo, hi = (
        (np.full(3, -1.0), np.full(3, 1.0))
        if box is None
        else (np.asarray(b, dtype=float).reshape(3) for b in box)
    )
    if not np.all(hi > lo):
        raise ValueError(f"box needs hi > lo on every axis, got lo={lo}, hi={hi}")
    spacing = (hi - lo) / np.array(shape[::-1], dtype=float)
    origin = lo + spacing / 2
    data = shepp_logan_labels(shape) if labels else shepp_logan_3d(shape, dtype)
    meta = {"description": "3D Shepp-Logan phantom" + (" labels" if labels else "")}
    return Volume(data, tuple(spacing), tuple(origin), metadata=meta)
