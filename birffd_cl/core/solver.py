"""Classify a control net, solve its weights, build the closed-form inverse.

Follows `shared/MATH.md` (the checked reading of González-Mazón & Busé 2023):
Theorem 2 for hexahedral nets (type 1,1,1), Theorem 3 for one quadric face pair
(types 1,1,2 / 1,2,1 / 2,1,1). All host arithmetic is float64 and happens in a
normalised frame (net centred, unit diameter); the weights are invariant under
that change of frame and the inverse planes are mapped back to world units.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import ArrayLike

from . import closed_form
from .errors import HintedError
from .geometry import (
    fit_plane,
    homogeneous,
    normalising_transform,
    spatial_det,
    unit_plane,
    wedge,
)
from .hints import Box, Points

DEFAULT_TOL = 1e-8
"""Default relative tolerance: planarity residuals, Property C distances and
degeneracy tests are measured in units of the net's diameter."""
ROUND_TRIP_TOL = 1e-6
"""Every solved map is checked in float64 on a lattice of parameters (faces included):
`|φ⁻¹(φ(p)) - p| <= max(ROUND_TRIP_TOL, 100 * tol)` and both terms of every inverse
denominator non-negative with a positive sum. A net that passes the theorems' tests but
not this one (e.g. coordinates so large or so far from the origin that float64 cannot
resolve the net) is refused with `NotBirationalError`."""
_CHECK_SAMPLES = 5

AXIS_NAMES = ("s", "t", "u")
FACE_NAMES = ("Σ", "T", "Υ")
KIND_OF_QUADRIC_AXIS = {None: "111", 2: "112", 1: "121", 0: "211"}
QUADRIC_AXIS_OF_KIND = {v: k for k, v in KIND_OF_QUADRIC_AXIS.items()}


class NotBirationalError(HintedError, ValueError):
    """The net is outside the birational classes of MATH.md, with the reason (and, where
    there is one, a `hint`)."""


def _idx(i: int, j: int, k: int) -> str:
    return f"p{i}{j}{k}"


def face_points(cp: np.ndarray, axis: int, side: int) -> np.ndarray:
    """The 4 control points of face `side` of `axis` (Σ_i, T_j or Υ_k), `(4, 3)`."""
    return np.take(cp, side, axis=axis).reshape(4, 3)


def _face_label(axis: int, side: int) -> str:
    return f"{FACE_NAMES[axis]}{side}"


def _as_control_points(control_points) -> np.ndarray:
    cp = np.asarray(control_points, dtype=float)
    if cp.shape == (8, 3):
        cp = cp.reshape(2, 2, 2, 3)
    if cp.shape != (2, 2, 2, 3):
        raise NotBirationalError(
            f"control_points must have shape (2, 2, 2, 3) indexed [i, j, k] (or (8, 3)), "
            f"got {cp.shape}"
        )
    if not np.all(np.isfinite(cp)):
        bad = [
            _idx(*ijk)
            for ijk in itertools.product(range(2), repeat=3)
            if not np.all(np.isfinite(cp[ijk]))
        ]
        raise NotBirationalError(f"control points {', '.join(bad)} are not finite")
    return cp


def _as_free_weights(free_weights) -> np.ndarray:
    if free_weights is None:
        return np.ones(4)
    w = np.asarray(free_weights, dtype=float).reshape(-1)
    if w.shape != (4,):
        raise NotBirationalError(
            f"free_weights must be (w000, w100, w010, w001), got {w.size} values"
        )
    if not np.all(np.isfinite(w)) or np.any(w <= 0):
        raise NotBirationalError(f"free weights must be finite and > 0, got {w.tolist()}")
    return w


@dataclass(frozen=True)
class _Frame:
    """The normalised frame: `Xn = S @ X` (homogeneous), diameter `d`."""

    s: np.ndarray
    s_inv: np.ndarray
    diameter: float

    def plane_to_world(self, plane: np.ndarray) -> np.ndarray:
        return self.s.T @ plane

    def point_to_world(self, point: np.ndarray) -> np.ndarray:
        return self.s_inv @ point


def _check_distinct(cpn: np.ndarray, tol: float) -> None:
    flat = cpn.reshape(8, 3)
    names = [_idx(*ijk) for ijk in itertools.product(range(2), repeat=3)]
    for a, b in itertools.combinations(range(8), 2):
        dist = np.linalg.norm(flat[a] - flat[b])
        if dist <= tol:
            raise NotBirationalError(
                f"degenerate net: control points {names[a]} and {names[b]} coincide "
                f"(distance {dist:.3g} of the net's diameter)"
            )


def _face_planes(cpn: np.ndarray, tol: float):
    """Fit all six faces. Returns plane[axis][side], residual[axis][side]."""
    planes = np.zeros((3, 2, 4))
    residuals = np.zeros((3, 2))
    for axis, side in itertools.product(range(3), range(2)):
        pts = face_points(cpn, axis, side)
        plane, resid, flatness = fit_plane(pts)
        if flatness <= tol:
            raise NotBirationalError(
                f"degenerate net: the points of face {_face_label(axis, side)} are collinear"
            )
        # Orient so that the opposite face lies on the positive side.
        opposite = homogeneous(face_points(cpn, axis, 1 - side))
        if np.sum(opposite @ plane) < 0:
            plane = -plane
        planes[axis, side] = plane
        residuals[axis, side] = resid
    return planes, residuals


def _classify(residuals: np.ndarray, tol: float) -> int | None:
    """The quadric axis (`None` for hexahedral), or raise."""
    planar = residuals <= tol
    pairs = [axis for axis in range(3) if planar[axis].all()]
    if len(pairs) == 3:
        return None
    if len(pairs) == 2:
        # Theorem 3 with one face of the quadric pair planar: a plane is a degenerate doubly
        # ruled quadric, and Property B.1 only serves to exclude a 0x0x1 syzygy (u-surfaces a
        # pencil of planes), impossible while the other face is not planar. Such cells are
        # what lattices with fixed outer faces are made of (MATH.md section 7).
        return ({0, 1, 2} - set(pairs)).pop()
    bent = [
        f"{_face_label(a, s)} (residual {residuals[a, s]:.3g})"
        for a in range(3)
        for s in range(2)
        if not planar[a, s]
    ]
    raise NotBirationalError(
        "not birational by Theorems 2-3: at least two opposite face pairs must be planar; "
        f"faces not planar (relative to the net's diameter, tol {tol:.1g}): " + ", ".join(bent)
    )


def _check_side(value: float, tol: float, point: str, face: str, config: str):
    if not value > tol:
        raise NotBirationalError(
            f"{config} fails: control point {point} must lie strictly inside face {face}, "
            f"but its signed distance is {value:.3g} of the net's diameter"
        )


def _check_planar_inequalities(cpn, planes, axes, tol, config):
    """`<sigma_î, P_ijk> > 0` for each planar axis (inequalities 3.8 / 4.1)."""
    for ijk in itertools.product(range(2), repeat=3):
        p = homogeneous(cpn[ijk])
        for axis in axes:
            other = 1 - ijk[axis]
            _check_side(p @ planes[axis, other], tol, _idx(*ijk), _face_label(axis, other), config)


def _hexahedral(cpn, planes, w_free, tol):
    """Theorem 2: weights and inverse block in the normalised frame."""
    _check_planar_inequalities(cpn, planes, range(3), tol, "Configuration 1 (inequalities 3.8)")
    sig, tau, ups = planes
    delta = np.zeros((2, 2, 2))
    for i, j, k in itertools.product(range(2), repeat=3):
        delta[i, j, k] = spatial_det(sig[i], tau[j], ups[k])
        if abs(delta[i, j, k]) <= tol:
            raise NotBirationalError(
                f"degenerate net: planes Σ{i}, T{j}, Υ{k} do not meet in one point "
                f"(Δ{i}{j}{k} = {delta[i, j, k]:.3g})"
            )
    w000, w100, w010, w001 = w_free
    r = w000 / delta[0, 0, 0]
    alpha = (w100 / delta[1, 0, 0]) / r
    beta = (w010 / delta[0, 1, 0]) / r
    gamma = (w001 / delta[0, 0, 1]) / r
    weights = np.zeros((2, 2, 2))
    for i, j, k in itertools.product(range(2), repeat=3):
        weights[i, j, k] = alpha**i * beta**j * gamma**k * delta[i, j, k] * r
    block = np.stack(
        [
            closed_form.planar_axis(sig[0], -alpha * sig[1]),
            closed_form.planar_axis(tau[0], -beta * tau[1]),
            closed_form.planar_axis(ups[0], -gamma * ups[1]),
        ]
    )
    return weights, block, None, {"alpha": alpha, "beta": beta, "gamma": gamma}


def _property_c(planes, tol):
    """Null vectors of the 4x4 plane matrix: `V` (point) and the plane relation."""
    m = np.stack([planes[0, 0], planes[0, 1], planes[1, 0], planes[1, 1]])
    names = ("Σ0", "Σ1", "T0", "T1")
    for triple in itertools.combinations(range(4), 3):
        sv = np.linalg.svd(m[list(triple)], compute_uv=False)
        if sv[-1] <= tol:
            raise NotBirationalError(
                "degenerate net: planes "
                + ", ".join(names[t] for t in triple)
                + f" pass through one line (smallest singular value {sv[-1]:.3g})"
            )
    u, sv, vt = np.linalg.svd(m)
    v = vt[-1]
    if sv[-1] > tol:
        if abs(v[0]) > 1e-12:
            vp = v[1:] / v[0]
            dist = np.abs(m[:, 0] + m[:, 1:] @ vp)
            far = ", ".join(f"{n} {d:.3g}" for n, d in zip(names, dist, strict=True))
            how = f"the best common point is at distance {far} (net diameters) from them"
        else:
            how = "they are nearly parallel to a common direction but do not share it"
        raise NotBirationalError(
            "Property C fails: planes Σ0, Σ1, T0, T1 do not meet in one point V "
            f"(smallest singular value {sv[-1]:.3g}, tol {tol:.1g}); {how}"
        )
    relation = u[:, -1]  # c0 σ0 + c1 σ1 + d0 τ0 + d1 τ1 = 0
    return v, relation


def _points_on_line(tau0, tau1, v):
    """Two distinct points Q0, Q1 != V on the line T0 ∩ T1 (deterministic)."""
    _, _, vt = np.linalg.svd(np.stack([tau0, tau1]))
    basis = vt[2:]  # null space, spans the line
    vn = v / np.linalg.norm(v)
    # W: the unit vector of the null space orthogonal to V.
    coeffs = basis @ vn
    w = basis.T @ np.array([-coeffs[1], coeffs[0]])
    w /= np.linalg.norm(w)
    if w[np.argmax(np.abs(w))] < 0:
        w = -w
    return w - vn, w + vn


def _quadric(cpn, planes, w_free, tol):
    """Theorem 3 for the canonical type (1,1,2): quadric faces Υ_k."""
    config = "Configuration 2 (inequalities 4.1)"
    _check_planar_inequalities(cpn, planes, (0, 1), tol, config)
    sig, tau = planes[0], planes[1]
    v, relation = _property_c(planes, tol)
    c0, c1 = relation[0], relation[1]
    if abs(c1) <= tol * np.linalg.norm(relation):
        raise NotBirationalError("degenerate net: planes Σ0, T0, T1 pass through one line")
    eps = -c0 / c1
    q = _points_on_line(tau[0], tau[1], v)
    ups = np.zeros((2, 2, 4))  # ups[i, k]
    P = homogeneous(cpn)
    for i, k in itertools.product(range(2), repeat=2):
        plane = wedge(P[i, 0, k], P[i, 1, k], q[k])
        norm = np.linalg.norm(plane[1:])
        if norm <= tol:
            raise NotBirationalError(
                f"degenerate net: control points {_idx(i, 0, k)}, {_idx(i, 1, k)} and the line "
                "T0 ∩ T1 do not span a plane"
            )
        plane = plane / norm
        if P[i, 0, 1 - k] @ plane < 0:
            plane = -plane
        for j in range(2):
            _check_side(
                P[i, j, 1 - k] @ plane,
                tol,
                _idx(i, j, 1 - k),
                f"υ{i}{k} (the plane through {_idx(i, 0, k)}, {_idx(i, 1, k)} "
                "and the line T0 ∩ T1)",
                config,
            )
        ups[i, k] = plane
    delta = np.zeros((2, 2, 2))
    dsmall = np.zeros((2, 2))
    for i, k in itertools.product(range(2), repeat=2):
        dsmall[i, k] = ups[i, k] @ v
        if abs(dsmall[i, k]) <= tol:
            raise NotBirationalError(
                f"degenerate net: V lies on the plane υ{i}{k} (δ{i}{k} = {dsmall[i, k]:.3g})"
            )
        for j in range(2):
            delta[i, j, k] = spatial_det(sig[i], tau[j], ups[i, k])
            if abs(delta[i, j, k]) <= tol:
                raise NotBirationalError(
                    f"degenerate net: planes Σ{i}, T{j}, υ{i}{k} do not meet in one point "
                    f"(Δ{i}{j}{k} = {delta[i, j, k]:.3g})"
                )
    w000, w100, w010, w001 = w_free
    r = w000 * dsmall[0, 0] / delta[0, 0, 0]
    alpha = (dsmall[1, 0] * w100 / delta[1, 0, 0]) / r
    beta = (w010 / delta[0, 1, 0]) / (w000 / delta[0, 0, 0])
    gamma = (dsmall[0, 1] * w001 / delta[0, 0, 1]) / r
    weights = np.zeros((2, 2, 2))
    for i, j, k in itertools.product(range(2), repeat=3):
        weights[i, j, k] = alpha**i * beta**j * gamma**k * (delta[i, j, k] / dsmall[i, k]) * r
    y = ups / dsmall[..., None]
    u_axis = np.stack(
        [
            sig[1],
            sig[0],
            y[0, 0],
            -eps * y[1, 0],
            -gamma * y[0, 1],
            gamma * eps * y[1, 1],
        ]
    )
    block = np.stack(
        [
            closed_form.planar_axis(sig[0], -alpha * sig[1]),
            closed_form.planar_axis(tau[0], -beta * tau[1]),
            u_axis,
        ]
    )
    centre = homogeneous(cpn.mean(axis=(0, 1, 2)))
    n_val, _ = closed_form.numerators(closed_form.plane_values(block.ravel(), centre[None, 1:]))
    if n_val[0, 2] < 0:
        block[2, 2:] *= -1
    extra = {"alpha": alpha, "beta": beta, "gamma": gamma, "epsilon": eps, "upsilon": ups}
    return weights, block, v, extra


def _permutation_for(quadric_axis: int | None) -> tuple[int, int, int]:
    """Axis order putting the quadric axis last (canonical type 1,1,2)."""
    if quadric_axis is None or quadric_axis == 2:
        return (0, 1, 2)
    rest = [a for a in range(3) if a != quadric_axis]
    return (rest[0], rest[1], quadric_axis)


def _permute_free(w_free: np.ndarray, perm) -> np.ndarray:
    """Free weights (w000, w_e0, w_e1, w_e2) relabelled for the permuted axes."""
    return np.array([w_free[0]] + [w_free[1 + perm[m]] for m in range(3)])


@dataclass(frozen=True, eq=False)
class BirationalFFD:
    """A birational rational trilinear map φ with its closed-form inverse.

    `control_points` `(2, 2, 2, 3)` indexed `[i, j, k]` (i ↔ s, j ↔ t, k ↔ u),
    `weights` `(2, 2, 2)`, `kind` one of "111", "112", "121", "211".

    As a map of world space the deformation is `D = φ ∘ B⁻¹`, where `B(p) = lo + p (hi -
    lo)` puts the parameter cube on the axis-aligned `rest_box` `(lo, hi)` (s along +x,
    t along +y, u along +z). `rest_box=None` means "the box of the volume it is applied
    to" (its axis-aligned world bounding box), resolved by `warp` and friends.
    """

    control_points: np.ndarray
    weights: np.ndarray
    kind: str
    free_weights: np.ndarray
    _block: np.ndarray = field(repr=False)
    apex: np.ndarray | None = field(default=None, repr=False)
    planes: dict = field(default_factory=dict, repr=False)
    details: dict = field(default_factory=dict, repr=False)
    rest_box: tuple[np.ndarray, np.ndarray] | None = None

    def __post_init__(self):
        for name in ("control_points", "weights", "free_weights", "_block", "apex"):
            value = getattr(self, name)
            if value is not None:
                value = np.array(value, dtype=float)
                value.flags.writeable = False
                object.__setattr__(self, name, value)
        if self.rest_box is not None:
            object.__setattr__(self, "rest_box", as_box(self.rest_box, "rest_box"))

    def with_rest_box(self, rest_box: Box | None) -> BirationalFFD:
        """The same φ on another rest box (`None`: the volume's box)."""
        return replace(self, rest_box=None if rest_box is None else as_box(rest_box))

    @property
    def maps(self) -> tuple[BirationalFFD, ...]:
        """The maps applied in order: a single map is a chain of one."""
        return (self,)

    def deform(self, xyz: Points, *, backend: str = "numpy") -> np.ndarray:
        """`D(x) = φ(B⁻¹(x))` of world points `(n, 3)` (NaN outside the rest box)."""
        lo, hi = self._resolved_box()
        p = (np.asarray(xyz, dtype=float) - lo) / (hi - lo)
        out = self.forward(p, backend=backend)
        out[~_in_cube(p)] = np.nan
        return out

    def deform_inverse(self, xyz: Points, *, backend: str = "numpy") -> np.ndarray:
        """`D⁻¹(x) = B(φ⁻¹(x))` of world points `(n, 3)` (NaN outside the deformed region)."""
        lo, hi = self._resolved_box()
        p = self.inverse(xyz, backend=backend)
        out = lo + p * (hi - lo)
        out[~_in_cube(p)] = np.nan
        return out

    def _resolved_box(self) -> tuple[np.ndarray, np.ndarray]:
        if self.rest_box is None:
            raise ValueError(
                "this map has no rest box: give rest_box= to solve() or call "
                "with_rest_box((lo, hi)) (warp() uses the input volume's box)"
            )
        return self.rest_box

    @classmethod
    def identity(cls, box: Box) -> BirationalFFD:
        """The identity on the box `(lo, hi)`: corners as control points, unit weights."""
        lo, hi = (np.asarray(b, dtype=float).reshape(3) for b in box)
        if not np.all(hi > lo):
            raise NotBirationalError(f"identity box needs hi > lo on every axis, got {lo}, {hi}")
        cp = np.zeros((2, 2, 2, 3))
        for i, j, k in itertools.product(range(2), repeat=3):
            cp[i, j, k] = np.where([i, j, k], hi, lo)
        return solve(cp, rest_box=(lo, hi))

    @property
    def quadric_axis(self) -> int:
        """Index of the axis with quadric faces, -1 for hexahedral maps."""
        q = QUADRIC_AXIS_OF_KIND[self.kind]
        return -1 if q is None else q

    def forward(self, stu: Points, *, backend: str = "numpy") -> np.ndarray:
        """φ: parameters `(n, 3)` to world points `(n, 3)`."""
        if backend != "numpy":
            from ..engine.points import forward_points

            return forward_points(self, stu, backend=backend)
        stu = np.asarray(stu, dtype=float)
        basis = _bernstein(stu)
        wsum = np.einsum("nijk,ijk->n", basis, self.weights)
        wp = np.einsum("nijk,ijk,ijkc->nc", basis, self.weights, self.control_points)
        return wp / wsum[:, None]

    def inverse(self, xyz: Points, *, backend: str = "numpy") -> np.ndarray:
        """φ⁻¹ in closed form: world points `(n, 3)` to parameters `(n, 3)`."""
        if backend != "numpy":
            from ..engine.points import inverse_points

            return inverse_points(self, xyz, backend=backend)
        return closed_form.inverse_map(self._block, np.asarray(xyz, dtype=float))

    def jacobian(self, stu: Points) -> np.ndarray:
        """`dφ/d(s, t, u)` `(n, 3, 3)`: row = world coordinate, column = parameter."""
        stu = np.asarray(stu, dtype=float)
        basis = _bernstein(stu)
        dbasis = _bernstein_derivatives(stu)  # (3, n, 2, 2, 2)
        w = self.weights
        wsum = np.einsum("nijk,ijk->n", basis, w)
        wp = np.einsum("nijk,ijk,ijkc->nc", basis, w, self.control_points)
        dw = np.einsum("anijk,ijk->na", dbasis, w)
        dwp = np.einsum("anijk,ijk,ijkc->nca", dbasis, w, self.control_points)
        return (dwp * wsum[:, None, None] - wp[:, :, None] * dw[:, None, :]) / (
            wsum[:, None, None] ** 2
        )

    def inverse_jacobian(self, xyz: Points) -> np.ndarray:
        """`dφ⁻¹/d(x, y, z)` `(n, 3, 3)`: row = parameter, column = world coordinate."""
        return closed_form.inverse_jacobian(self._block, np.asarray(xyz, dtype=float))

    def bounds(self, direction: ArrayLike | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Box `(lo, hi)` of φ([0,1]³): world axes, or along the columns of `direction`
        (the extremes of `directionᵀ x`).

        Planar faces and doubly ruled quadric patches (negative curvature) take the
        extremes of any linear function on their edges, which are straight: the box
        of the 8 control points is exact.
        """
        pts = self.control_points.reshape(8, 3)
        if direction is not None:
            pts = pts @ np.asarray(direction, dtype=float)
        return pts.min(axis=0), pts.max(axis=0)

    def inverse_coefficients(self) -> np.ndarray:
        """The flat float64 block of `BLOCK_SIZE` inverse coefficients in world units.

        Layout and formulas: `birffd_cl.core.closed_form` (the kernels' only input).
        """
        return self._block.reshape(closed_form.BLOCK_SIZE).copy()

    def transformed(self, h: np.ndarray) -> BirationalFFD:
        """This map followed by the affine map `x -> h[:3, :3] @ x + h[:3, 3]` (4x4)."""
        h = np.asarray(h, dtype=float)
        cp = self.control_points @ h[:3, :3].T + h[:3, 3]
        return solve(cp, self.free_weights, rest_box=self.rest_box)

    def __repr__(self) -> str:
        return f"BirationalFFD(kind={self.kind!r}, weights={self.weights.round(6).tolist()})"


def as_box(box, name: str = "rest_box") -> tuple[np.ndarray, np.ndarray]:
    """A checked axis-aligned box `(lo, hi)` with `hi > lo` on every axis."""
    try:
        lo, hi = (np.array(b, dtype=float).reshape(3) for b in box)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be two points (lo, hi) of 3 numbers, got {box!r}") from exc
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))) or not np.all(hi > lo):
        raise ValueError(
            f"{name} needs finite lo < hi on every axis, got lo={lo.tolist()}, hi={hi.tolist()}"
        )
    lo.flags.writeable = hi.flags.writeable = False
    return lo, hi


def _in_cube(p: np.ndarray) -> np.ndarray:
    with np.errstate(invalid="ignore"):
        return np.all((p >= 0.0) & (p <= 1.0), axis=-1)


def _bernstein(stu: np.ndarray) -> np.ndarray:
    """Products `B_i(s) B_j(t) B_k(u)` for points `(n, 3)`: `(n, 2, 2, 2)`."""
    b = np.stack([1.0 - stu, stu], axis=-1)  # (n, 3, 2)
    return b[:, 0, :, None, None] * b[:, 1, None, :, None] * b[:, 2, None, None, :]


def _bernstein_derivatives(stu: np.ndarray) -> np.ndarray:
    """Derivatives of `_bernstein` along s, t, u: `(3, n, 2, 2, 2)`."""
    b = np.stack([1.0 - stu, stu], axis=-1)
    db = np.broadcast_to(np.array([-1.0, 1.0]), b.shape)
    out = []
    for a in range(3):
        f = [db[:, m] if m == a else b[:, m] for m in range(3)]
        out.append(f[0][:, :, None, None] * f[1][:, None, :, None] * f[2][:, None, None, :])
    return np.stack(out)


def _verify(ffd: BirationalFFD, tol: float) -> None:
    """The numerical self-check of `ROUND_TRIP_TOL` (raises `NotBirationalError`)."""
    g = np.linspace(0.0, 1.0, _CHECK_SAMPLES)
    stu = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)
    xyz = ffd.forward(stu)
    n, m = closed_form.numerators(closed_form.plane_values(ffd._block, xyz))
    back = n / (n + m)
    err = np.abs(back - stu).max() if np.all(np.isfinite(back)) else np.inf
    limit = max(ROUND_TRIP_TOL, 100.0 * tol)
    # Checked on a lattice with a 4x margin, so the guarantee holds between its points too.
    if not err <= limit / 4:
        miss = (
            f"misses φ by {err:.3g} in parameter units"
            if np.isfinite(err)
            else "is not finite on φ([0,1]³)"
        )
        raise NotBirationalError(
            f"numerically unusable net: the closed-form inverse {miss} "
            f"(limit {limit / 4:.1g}); the net is too close to degenerate or its "
            "coordinates are too large or too far from the origin for float64 (move it near "
            "the origin, rescale it, or snap() it)"
        )
    scale = np.abs(n) + np.abs(m)
    if not (np.all(n + m > 0) and np.all(np.minimum(n, m) >= -limit * scale)):
        raise NotBirationalError(
            "numerically unusable net: an inverse denominator N + M changes sign or "
            "vanishes on φ([0,1]³)"
        )


def solve(
    control_points: ArrayLike,
    free_weights: ArrayLike | None = None,
    *,
    tol: float | None = None,
    rest_box: Box | None = None,
) -> BirationalFFD:
    """Classify the net, check the configuration, compute the 8 weights.

    `free_weights` are `(w000, w100, w010, w001)`, default all 1, each > 0. `rest_box`
    `(lo, hi)` is the world box the parameter cube rests on (default: the box of the
    volume the map is applied to, see `BirationalFFD`).
    `tol` (default `DEFAULT_TOL`) is relative to the net's diameter. Raises
    `NotBirationalError` naming the property that fails; every returned map has passed
    the float64 round trip and denominator check described at `ROUND_TRIP_TOL`.
    """
    tol = DEFAULT_TOL if tol is None else float(tol)
    if not 0.0 < tol < 1.0:
        raise ValueError(f"tol must be in (0, 1), relative to the net's diameter, got {tol!r}")
    cp = _as_control_points(control_points)
    w_free = _as_free_weights(free_weights)
    try:
        with np.errstate(all="ignore"):
            if not np.all(np.isfinite(np.ptp(cp.reshape(8, 3), axis=0))):
                raise NotBirationalError(
                    "control points span more than float64 can represent", hint="rescale the net"
                )
            ffd = _solve(cp, w_free, tol)
            _verify(ffd, tol)
    except (np.linalg.LinAlgError, ZeroDivisionError, OverflowError) as exc:
        raise NotBirationalError(f"numerically degenerate net ({exc})") from None
    return ffd if rest_box is None else ffd.with_rest_box(rest_box)


def _solve(cp: np.ndarray, w_free: np.ndarray, tol: float) -> BirationalFFD:
    s, s_inv, diameter = normalising_transform(cp)
    frame = _Frame(s, s_inv, diameter)
    cpn = (cp - s_inv[1:, 0]) / diameter
    _check_distinct(cpn, tol)
    _, residuals = _face_planes(cpn, tol)
    quadric_axis = _classify(residuals, tol)
    perm = _permutation_for(quadric_axis)
    cpp = cpn.transpose(perm + (3,))
    planes, _ = _face_planes(cpp, tol)
    wp = _permute_free(w_free, perm)
    if quadric_axis is None:
        weights_p, block_p, v, extra = _hexahedral(cpp, planes, wp, tol)
    else:
        weights_p, block_p, v, extra = _quadric(cpp, planes, wp, tol)
    if not np.all(np.isfinite(weights_p)) or np.any(weights_p <= 0):
        raise NotBirationalError(
            f"solved weights are not all positive: {weights_p.round(6).tolist()}"
        )
    inv_perm = tuple(np.argsort(perm))
    weights = weights_p.transpose(inv_perm)
    block = np.empty_like(block_p)
    for m in range(3):
        block[perm[m]] = block_p[m]
    block_world = np.stack([[frame.plane_to_world(pl) for pl in axis] for axis in block])
    # Face planes in world units (unit normals), for reporting.
    world_planes = {}
    for axis, side in itertools.product(range(3), range(2)):
        if axis == quadric_axis:
            continue
        pa = perm.index(axis)
        world_planes[_face_label(axis, side)] = unit_plane(frame.plane_to_world(planes[pa, side]))
    apex = None if v is None else frame.point_to_world(v)
    if apex is not None:
        apex = apex / (
            apex[0] if abs(apex[0]) > 1e-12 * np.linalg.norm(apex) else np.linalg.norm(apex[1:])
        )
        apex[np.abs(apex) < 1e-13 * np.abs(apex).max()] = 0.0
    details = {k: val for k, val in extra.items() if k != "upsilon"}
    details["permutation"] = perm
    return BirationalFFD(
        control_points=cp,
        weights=weights,
        kind=KIND_OF_QUADRIC_AXIS[quadric_axis],
        free_weights=w_free,
        _block=block_world,
        apex=apex,
        planes=world_planes,
        details=details,
    )
