"""Homogeneous points and planes in R^3 (MATH.md section 1).

Points are 4-vectors `(1, x, y, z)` (or `(0, dx, dy, dz)` at infinity); a plane is
a 4-vector `pi` with equation `<pi, X> = 0`.
"""

from __future__ import annotations

import numpy as np


def homogeneous(points: np.ndarray) -> np.ndarray:
    """`(..., 3)` points to `(..., 4)` homogeneous points `(1, x, y, z)`."""
    points = np.asarray(points, dtype=float)
    ones = np.ones(points.shape[:-1] + (1,))
    return np.concatenate([ones, points], axis=-1)


def wedge(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """The 4-vector `n` with `<n, X> = det[X; a; b; c]`.

    For three points it is the plane through them; for three planes, the point
    where they meet. `n[0]` is the determinant of the three spatial parts.
    """
    rows = np.stack([a, b, c])
    n = np.empty(4)
    for m in range(4):
        minor = np.delete(rows, m, axis=1)
        n[m] = (-1) ** m * np.linalg.det(minor)
    return n


def spatial_det(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> float:
    """Determinant of the spatial parts of three planes (their `Delta`)."""
    return float(np.linalg.det(np.stack([a[1:], b[1:], c[1:]])))


def unit_plane(plane: np.ndarray) -> np.ndarray:
    """Scale a plane so that its spatial normal has unit length."""
    norm = np.linalg.norm(plane[1:])
    return plane / norm


def fit_plane(points: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Least-squares plane through `(n, 3)` points.

    Returns `(plane, residual, flatness)`: the plane with unit normal, the largest
    distance of a point from it, and the second singular value of the centred
    points (0 when the points are collinear).
    """
    points = np.asarray(points, dtype=float)
    centre = points.mean(axis=0)
    _, sing, vt = np.linalg.svd(points - centre)
    normal = vt[-1]
    plane = np.concatenate([[-normal @ centre], normal])
    residual = float(np.max(np.abs(points @ normal - normal @ centre)))
    return plane, residual, float(sing[1])


def normalising_transform(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Homogeneous 4x4 `S` with `S @ (1, x) = (1, (x - c) / d)`.

    `c` is the centroid of the points and `d` their diameter, so that in the new
    frame the net is centred with unit size. Returns `(S, S_inverse, d)`.
    """
    pts = np.asarray(points, dtype=float).reshape(-1, 3)
    # Work at the scale of the largest coordinate (a power of two: exact), so that sums,
    # differences and squares neither overflow for huge nets nor underflow for tiny ones.
    biggest = float(np.abs(pts).max()) if pts.size else 0.0
    scale = 2.0 ** (np.frexp(biggest)[1] - 1) if np.isfinite(biggest) and biggest > 0 else 1.0
    q = pts / scale
    centre = q.mean(axis=0) * scale
    diff = q[:, None, :] - q[None, :, :]
    diameter = float(np.sqrt((diff**2).sum(-1)).max()) * scale
    if not np.isfinite(diameter) or diameter <= 0:
        diameter = 1.0
    s = np.eye(4)
    s[1:, 1:] /= diameter
    s[1:, 0] = -centre / diameter
    s_inv = np.eye(4)
    s_inv[1:, 1:] *= diameter
    s_inv[1:, 0] = centre
    return s, s_inv, diameter


def project_to_planes(point: np.ndarray, planes: np.ndarray) -> np.ndarray:
    """Closest point to `point` that lies on every plane in `planes` `(m, 4)`."""
    normals = planes[:, 1:]
    resid = planes[:, 0] + normals @ point
    return point - normals.T @ np.linalg.lstsq(normals @ normals.T, resid, rcond=None)[0]
