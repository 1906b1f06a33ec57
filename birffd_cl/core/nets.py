"""Valid nets by construction or by snapping: `from_planes` (hexahedral), `from_apex` (type
1,1,2) and `snap` (the nearest valid net to a measured one, MATH.md section 4)."""

from __future__ import annotations

import itertools

import numpy as np
from numpy.typing import ArrayLike

from .geometry import fit_plane, normalising_transform, project_to_planes, wedge
from .solver import (
    QUADRIC_AXIS_OF_KIND,
    BirationalFFD,
    NotBirationalError,
    _as_control_points,
    face_points,
    solve,
)


def snap(
    control_points: ArrayLike, kind: str | None = None, *, tol: float | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Move a nearly-valid net to the nearest net of class `kind` (or the nearest class).

    Hexahedral: fit the six face planes, rebuild the vertices as plane intersections.
    Type (1,1,2) and permutations: fit the four planar faces, force them through one
    point `V` (nearest rank-3 matrix, `V` may be at infinity) and project each
    control point onto its line through `V`. Returns `(points, displacement)`,
    `displacement[i, j, k]` being how far `p_ijk` moved (world units).
    """
    cp = _as_control_points(control_points)
    kinds = [kind] if kind is not None else ["111", "112", "121", "211"]
    for k in kinds:
        if k not in QUADRIC_AXIS_OF_KIND:
            raise ValueError(f"kind must be one of 111, 112, 121, 211, got {k!r}")
    s, s_inv, diameter = normalising_transform(cp)
    cpn = (cp - s_inv[1:, 0]) / diameter
    best = None
    errors = []
    for k in kinds:
        try:
            snapped_n = _snap_normalised(cpn, QUADRIC_AXIS_OF_KIND[k])
            snapped = snapped_n * diameter + s_inv[1:, 0]
            solve(snapped, tol=tol)
        except (NotBirationalError, np.linalg.LinAlgError) as exc:
            errors.append(f"{k}: {exc}")
            continue
        moved = np.linalg.norm(snapped - cp, axis=-1)
        if best is None or moved.max() < best[1].max():
            best = (snapped, moved)
    if best is None:
        raise NotBirationalError("cannot snap the net to a birational one: " + "; ".join(errors))
    return best


def _snap_normalised(cpn: np.ndarray, quadric_axis: int | None) -> np.ndarray:
    planes = np.zeros((3, 2, 4))
    for axis, side in itertools.product(range(3), range(2)):
        planes[axis, side] = fit_plane(face_points(cpn, axis, side))[0]
    out = np.empty_like(cpn)
    if quadric_axis is None:
        for i, j, k in itertools.product(range(2), repeat=3):
            x = wedge(planes[0, i], planes[1, j], planes[2, k])
            out[i, j, k] = x[1:] / x[0]
        return out
    a, b = (ax for ax in range(3) if ax != quadric_axis)
    m = np.stack([planes[a, 0], planes[a, 1], planes[b, 0], planes[b, 1]])
    u, sv, vt = np.linalg.svd(m)
    m3 = (u[:, :3] * sv[:3]) @ vt[:3]
    for ijk in itertools.product(range(2), repeat=3):
        rows = m3[[ijk[a], 2 + ijk[b]]]
        out[ijk] = project_to_planes(cpn[ijk], rows)
    return out


def from_planes(
    sigma0: ArrayLike,  # (4,) each
    sigma1: ArrayLike,
    tau0: ArrayLike,
    tau1: ArrayLike,
    ups0: ArrayLike,
    ups1: ArrayLike,
    free_weights: ArrayLike | None = None,  # (w000, w100, w010, w001)
    *,
    tol: float | None = None,
) -> BirationalFFD:
    """Hexahedral map from its six boundary planes `(a0, a1, a2, a3)`: a0 + a1 x + a2 y + a3 z = 0.

    Vertices are the plane intersections `p_ijk = σ_i ∩ τ_j ∩ υ_k`.
    """
    planes = [
        np.asarray(p, dtype=float).reshape(4) for p in (sigma0, sigma1, tau0, tau1, ups0, ups1)
    ]
    cp = np.zeros((2, 2, 2, 3))
    for i, j, k in itertools.product(range(2), repeat=3):
        x = wedge(planes[i], planes[2 + j], planes[4 + k])
        if abs(x[0]) <= 1e-14 * np.linalg.norm(x):
            raise NotBirationalError(f"planes Σ{i}, T{j}, Υ{k} do not meet in one point")
        cp[i, j, k] = x[1:] / x[0]
    return solve(cp, free_weights, tol=tol)


def from_apex(
    V: ArrayLike,  # (3,), or (4,) homogeneous
    directions: ArrayLike,  # (2, 2, 3)
    distances: ArrayLike,  # (2, 2, 2)
    free_weights: ArrayLike | None = None,  # (w000, w100, w010, w001)
    *,
    tol: float | None = None,
) -> BirationalFFD:
    """Type (1,1,2) map from an apex and four lines through it (paper section 5).

    `V` `(3,)`; `directions` `(2, 2, 3)`, the line of `p_ij0, p_ij1`; `distances`
    `(2, 2, 2)`: `p_ijk = V + distances[i, j, k] * directions[i, j] / |directions[i, j]|`.
    For `V` at infinity (parallel lines, Remark 4.3) pass a homogeneous `(0, dx, dy, dz)`:
    `directions[i, j]` is then a point on line `ij` and `p_ijk = that point + distances
    [i, j, k] * (dx, dy, dz) / |(dx, dy, dz)|`.
    """
    v = np.asarray(V, dtype=float).reshape(-1)
    d = np.asarray(directions, dtype=float).reshape(2, 2, 3)
    dist = np.asarray(distances, dtype=float).reshape(2, 2, 2)
    if v.shape == (4,) and v[0] == 0:
        step = v[1:] / np.linalg.norm(v[1:])
        cp = d[:, :, None, :] + dist[..., None] * step
    else:
        if v.shape == (4,):
            v = v[1:] / v[0]
        unit = d / np.linalg.norm(d, axis=-1, keepdims=True)
        cp = v + dist[..., None] * unit[:, :, None, :]
    return solve(cp, free_weights, tol=tol)
