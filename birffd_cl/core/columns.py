"""Column lattices' geometry (MATH.md section 7): the apex, the lines, the rest frustum.

Every `s`- and `t`-plane of a column lattice passes through one apex `V` (finite), or is
parallel to one direction (`V` at infinity); vertex `(a, b, c)` lies on the line
`σ^a ∩ τ^b` and slides along it. `column_rest` builds the rest vertices on a rest box and
the lines' directions; `check_order` refuses vertices that leave their line, cross their
neighbour on it or pass the apex; `find_apex` and `check_apex` read, or check, the apex of
given vertices.
"""

from __future__ import annotations

import itertools

import numpy as np

from .geometry import fit_plane
from .solver import NotBirationalError

UP = np.array([0.0, 0.0, 1.0])


def _point(v) -> str:
    return "(" + ", ".join(f"{float(c):.6g}" for c in v) + ")"


def _diameter(pts: np.ndarray) -> float:
    return float(np.ptp(pts.reshape(-1, 3), axis=0).max()) or 1.0


def column_rest(lo, hi, shape, apex=None, direction=None) -> tuple[np.ndarray, np.ndarray]:
    """Rest vertices `shape + (3,)` and unit directions `(L+1, M+1, 3)` of the lines.

    `V` at infinity: the regular grid of the box, lines parallel to `direction` (±z).
    A finite `apex` must lie beyond the box's `u = 0` or `u = 1` face (below or above it
    along z): the face farther from `V` carries the regular `(L+1) x (M+1)` grid, the
    lines run from `V` through it, and vertex `(a, b, c)` is where its line meets the
    plane `z = z_c` of the regular grid (a frustum of frustum cells, inside the box).
    Directions point away from `V`."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    axes = [np.linspace(lo[m], hi[m], shape[m]) for m in range(3)]
    if apex is None:
        d = UP if direction is None else np.asarray(direction, float)
        d = d / np.linalg.norm(d)
        if not np.allclose(d[:2], 0.0, atol=1e-12):
            raise NotBirationalError(
                "a column lattice on a rest box slides its vertices along its columns, the "
                f"u (z) axis: direction must be ±z, got {d.tolist()}"
            )
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
        return grid, np.broadcast_to(d, shape[:2] + (3,)).copy()
    v = np.asarray(apex, dtype=float).reshape(-1)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise NotBirationalError(f"apex must be a finite point (x, y, z), got {apex!r}")
    if lo[2] <= v[2] <= hi[2]:
        raise NotBirationalError(
            f"the apex {_point(v)} lies inside the lattice's u range (z from {lo[2]:g} to "
            f"{hi[2]:g}): its lines would cross inside the lattice; put the apex below the "
            "u = 0 face or above the u = 1 face of the rest box"
        )
    far = hi[2] if v[2] < lo[2] else lo[2]
    foot = np.stack(np.meshgrid(axes[0], axes[1], [far], indexing="ij"), axis=-1)[:, :, 0]
    d = foot - v
    along = (axes[2] - v[2]) / (far - v[2])
    grid = v + d[:, :, None, :] * along[None, None, :, None]
    return grid, d / np.linalg.norm(d, axis=-1, keepdims=True)


def check_order(rest, cp, dirs, apex, tol: float) -> None:
    """Every vertex on its line, in the rest order along it, and on the apex's far side."""
    diameter = _diameter(rest)
    origin = rest[:, :, :1] if apex is None else np.asarray(apex, float)[None, None, None]
    d = dirs[:, :, None, :]
    r_rest = np.einsum("abck,abck->abc", rest - origin, np.broadcast_to(d, rest.shape))
    r = np.einsum("abck,abck->abc", cp - origin, np.broadcast_to(d, cp.shape))
    off = np.linalg.norm(cp - origin - r[..., None] * d, axis=-1)
    worst = np.unravel_index(np.argmax(off), off.shape)
    if off[worst] > tol * diameter:
        raise NotBirationalError(
            f"vertex {tuple(int(i) for i in worst)} is off its column's line by "
            f"{off[worst]:.3g}: a column lattice's vertices slide along their lines"
        )
    sign = np.sign(np.diff(r_rest, axis=2))
    step = np.diff(r, axis=2) * sign
    if np.any(step <= tol * diameter):
        a, b, c = (int(i) for i in np.unravel_index(np.argmin(step), step.shape))
        cell = (min(a, cp.shape[0] - 2), min(b, cp.shape[1] - 2), c)
        raise NotBirationalError(
            f"cell {cell} turns inside out: vertex {(a, b, c)} passes vertex {(a, b, c + 1)} "
            f"along its column by {-step[a, b, c]:.3g} (vertices keep their order along "
            "their line)"
        )
    if apex is not None and np.any(r <= tol * diameter):
        a, b, c = (int(i) for i in np.unravel_index(np.argmin(r), r.shape))
        raise NotBirationalError(
            f"vertex {(a, b, c)} moves past the apex (to {r[a, b, c]:.3g} along its line, "
            "which starts at the apex): the apex must stay outside the lattice"
        )


def _boundary_planes(cp: np.ndarray, tol: float):
    """The s- and t-planes `[(axis, index, plane 4-vector)]`, each checked planar."""
    diameter = _diameter(cp)
    planes = []
    for axis in (0, 1):
        for a in range(cp.shape[axis]):
            pts = np.take(cp, a, axis=axis).reshape(-1, 3)
            plane, resid, _ = fit_plane(pts)
            if resid > tol * diameter:
                raise NotBirationalError(
                    f"the {'st'[axis]}-boundary {a} of the lattice is not a plane (a vertex "
                    f"is off it by {resid:.3g}): in a column lattice every s- and t-boundary "
                    "is a plane through the apex"
                )
            planes.append((axis, a, np.asarray(plane, float)))
    return planes


def _lines(cp: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """Point and unit direction `(L+1, M+1, 3)` of each column's line (checked)."""
    diameter = _diameter(cp)
    pts = np.zeros(cp.shape[:2] + (3,))
    dirs = np.zeros(cp.shape[:2] + (3,))
    for a, b in itertools.product(range(cp.shape[0]), range(cp.shape[1])):
        col = cp[a, b]
        centre = col.mean(axis=0)
        _, _, vt = np.linalg.svd(col - centre)
        d = vt[0] * np.sign(vt[0] @ (col[-1] - col[0]) or 1.0)
        rel = col - centre
        off = np.linalg.norm(rel - (rel @ d)[:, None] * d, axis=1)
        if off.max() > tol * diameter:
            c = int(np.argmax(off))
            raise NotBirationalError(
                f"vertex {(a, b, c)} is off the line of its column ({a}, {b}) by "
                f"{off.max():.3g}: a column lattice's vertices lie on lines through the apex"
            )
        pts[a, b], dirs[a, b] = centre, d
    return pts, dirs


def find_apex(cp: np.ndarray, tol: float) -> np.ndarray | None:
    """The apex of a column lattice's vertices (`None`: at infinity, parallel lines)."""
    pts, dirs = _lines(cp, tol)
    _boundary_planes(cp, tol)
    p, d = pts.reshape(-1, 3), dirs.reshape(-1, 3)
    if np.abs(d @ d[0]).min() >= 1.0 - tol:
        return None
    # least-squares point nearest every line: sum (I - d d^T) (V - p) = 0
    proj = np.eye(3)[None] - d[:, :, None] * d[:, None, :]
    v = np.linalg.solve(proj.sum(axis=0), np.einsum("nij,nj->i", proj, p))
    check_apex(cp, v, tol)
    return v


def check_apex(cp: np.ndarray, apex, tol: float) -> None:
    """Every s- and t-plane of the vertices passes through `apex`, outside the lattice."""
    v = np.asarray(apex, dtype=float)
    diameter = _diameter(cp)
    for axis, a, plane in _boundary_planes(cp, tol):
        miss = abs(plane[0] + plane[1:] @ v) / np.linalg.norm(plane[1:])
        if miss > tol * diameter:
            raise NotBirationalError(
                f"the {'st'[axis]}-plane {a} misses the apex {_point(v)} by {miss:.3g}: "
                "every s- and t-plane of a column lattice passes through its apex"
            )
    pts, dirs = _lines(cp, tol)
    along = np.einsum("abck,abk->abc", cp - v, dirs)
    if not (np.all(along > tol * diameter) or np.all(along < -tol * diameter)):
        raise NotBirationalError(
            f"the apex {_point(v)} lies inside the lattice (between the vertices of a "
            "column): every vertex must lie on the same side of it"
        )
