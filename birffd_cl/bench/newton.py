"""Per-voxel Newton inversion of φ: the iterative baseline every non-birational FFD needs.

`newton_inverse` solves `φ(s, t, u) = x` for many points at once (float64, vectorised
over an active set that shrinks as points converge), with the analytic Jacobian of
`BirationalFFD.jacobian`. It exists to be compared with the closed form
(`BirationalFFD.inverse`), which needs no iteration at all.
"""

from __future__ import annotations

import numpy as np

from ..engine.warp import PARAM_ERROR_BOUND

CHUNK_POINTS = 1 << 12
"""Points per vectorised batch: small batches stay in cache and keep BLAS single-threaded
(measured fastest on 2 cores)."""
EVALUATORS = ("fused", "ffd")


def _monomial_coefficients(ffd) -> np.ndarray:
    """`(8, 4)` coefficients of the homogeneous trilinear form `H = Σ w_ijk (p_ijk, 1) B B B`
    on the monomials `1, s, t, u, st, su, tu, stu`."""
    h = np.concatenate(
        [ffd.weights[..., None] * ffd.control_points, ffd.weights[..., None]], axis=-1
    )  # (2, 2, 2, 4) [i, j, k]
    c = np.empty((2, 2, 2, 4))
    for a, b, g in np.ndindex(2, 2, 2):
        c[a, b, g] = sum(
            (-1) ** ((a - i) + (b - j) + (g - k)) * h[i, j, k]
            for i in range(a + 1)
            for j in range(b + 1)
            for k in range(g + 1)
        )
    order = [(0, 0, 0), (1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 1, 0), (1, 0, 1), (0, 1, 1), (1, 1, 1)]
    return np.stack([c[m] for m in order])


class FusedEvaluator:
    """φ and its analytic Jacobian from the monomial form of its numerator/denominator.

    The same rational map and quotient rule as `BirationalFFD.forward`/`.jacobian`:
    `H = (w x, w)` and its three partial derivatives are linear in the monomials
    `1, s, t, u, st, su, tu, stu`, so one `(n, 8) @ (8, 16)` product gives all of them.
    """

    def __init__(self, ffd):
        c = _monomial_coefficients(ffd)
        k = np.zeros((8, 4, 4))  # monomial row, (H, dH/ds, dH/dt, dH/du), component
        k[:, 0] = c
        for block, rows in (
            (1, {0: 1, 2: 4, 3: 5, 6: 7}),
            (2, {0: 2, 1: 4, 3: 6, 5: 7}),
            (3, {0: 3, 1: 5, 2: 6, 4: 7}),
        ):
            for row, mono in rows.items():
                k[row, block] = c[mono]
        self.c = c
        self.k = k.reshape(8, 16)

    @staticmethod
    def _monomials(stu):
        s, t, u = stu[:, 0], stu[:, 1], stu[:, 2]
        m = np.empty((len(stu), 8))
        m[:, 0] = 1.0
        m[:, 1:4] = stu
        np.multiply(s, t, out=m[:, 4])
        np.multiply(s, u, out=m[:, 5])
        np.multiply(t, u, out=m[:, 6])
        np.multiply(m[:, 4], u, out=m[:, 7])
        return m

    def value(self, stu: np.ndarray) -> np.ndarray:
        """φ at parameters `(n, 3)`."""
        h = self._monomials(stu) @ self.c
        return h[:, :3] / h[:, 3:]

    def value_and_jacobian(self, stu: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """φ `(n, 3)` and `dφ/d(s, t, u)` `(n, 3, 3)` (row = world axis, column = parameter)."""
        d = (self._monomials(stu) @ self.k).reshape(-1, 4, 4)
        w = d[:, 0, 3:]
        x = d[:, 0, :3] / w
        jac = (d[:, 1:, :3] - d[:, 1:, 3:] * x[:, None, :]) / w[:, :, None]
        return x, jac.transpose(0, 2, 1)


class _FfdEvaluator:
    """`BirationalFFD.forward` and `.jacobian` as they are."""

    def __init__(self, ffd):
        self.ffd = ffd

    def value(self, stu):
        return self.ffd.forward(stu)

    def value_and_jacobian(self, stu):
        return self.ffd.forward(stu), self.ffd.jacobian(stu)


def affine_guess(ffd) -> tuple[np.ndarray, np.ndarray]:
    """`(A, b)` of the least-squares affine fit `x ≈ A @ stu + b` to the 8 corners.

    Newton starts from `A⁻¹ (x - b)`; for an affine net (parallelepiped, unit weights)
    this is already the answer.
    """
    corners = np.array(list(np.ndindex(2, 2, 2)), float)
    design = np.concatenate([corners, np.ones((8, 1))], axis=1)
    coef, *_ = np.linalg.lstsq(design, ffd.control_points.reshape(8, 3), rcond=None)
    return coef[:3].T, coef[3]


def solve3(jac: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """Solve `jac @ d = rhs` for `(n, 3, 3)`, `(n, 3)` by cofactors (NaN where singular)."""
    a, b, c = jac[:, 0, 0], jac[:, 0, 1], jac[:, 0, 2]
    d, e, f = jac[:, 1, 0], jac[:, 1, 1], jac[:, 1, 2]
    g, h, i = jac[:, 2, 0], jac[:, 2, 1], jac[:, 2, 2]
    co_a, co_b, co_c = e * i - f * h, f * g - d * i, d * h - e * g
    det = a * co_a + b * co_b + c * co_c
    r0, r1, r2 = rhs[:, 0], rhs[:, 1], rhs[:, 2]
    out = np.empty_like(rhs)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_det = 1.0 / det
        out[:, 0] = (co_a * r0 + (c * h - b * i) * r1 + (b * f - c * e) * r2) * inv_det
        out[:, 1] = (co_b * r0 + (a * i - c * g) * r1 + (c * d - a * f) * r2) * inv_det
        out[:, 2] = (co_c * r0 + (b * g - a * h) * r1 + (a * e - b * d) * r2) * inv_det
    return out


def newton_inverse(
    ffd,
    xyz,
    tol: float = PARAM_ERROR_BOUND,
    max_iter: int = 20,
    *,
    evaluator: str = "fused",
    max_step: float = 0.5,
    margin: float = 1.0,
    chunk: int = CHUNK_POINTS,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Newton's method for `φ(s, t, u) = xyz` per point; returns `(stu, iterations, converged)`.

    `xyz` `(n, 3)` world points (float64). Each point starts at the affine guess
    (`affine_guess`) and takes full Newton steps `J⁻¹ (φ(stu) - x)`, each capped to
    `max_step` in parameter space (damping). A point has converged when its step is at
    most `tol` in every parameter (the default is the kernels' `PARAM_ERROR_BOUND`, so
    both are asked for the same accuracy); it stops early, unconverged, when its iterate
    leaves the cube widened by `margin` (it lies outside the deformed region) or the
    Jacobian is singular. `iterations` counts Jacobian evaluations per point.
    """
    if evaluator not in EVALUATORS:
        raise ValueError(f"evaluator must be one of {EVALUATORS}, got {evaluator!r}")
    if tol <= 0 or max_iter < 1:
        raise ValueError(f"need tol > 0 and max_iter >= 1, got {tol}, {max_iter}")
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    ev = FusedEvaluator(ffd) if evaluator == "fused" else _FfdEvaluator(ffd)
    a, b = affine_guess(ffd)
    a_inv_t = np.linalg.inv(a).T
    n = len(xyz)
    stu = np.empty((n, 3))
    iterations = np.zeros(n, np.int32)
    converged = np.zeros(n, bool)
    for c0 in range(0, n, chunk):
        c1 = min(n, c0 + chunk)
        _newton_chunk(
            ev,
            xyz[c0:c1],
            (xyz[c0:c1] - b) @ a_inv_t,
            tol,
            max_iter,
            max_step,
            margin,
            stu[c0:c1],
            iterations[c0:c1],
            converged[c0:c1],
        )
    return stu, iterations, converged


def _newton_chunk(ev, x, guess, tol, max_iter, max_step, margin, stu, iterations, converged):
    active = np.arange(len(x))
    s_act, x_act = guess, x
    stu[:] = guess
    for it in range(1, max_iter + 1):
        value, jac = ev.value_and_jacobian(s_act)
        step = solve3(jac, value - x_act)
        size = np.abs(step).max(axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            scale = np.minimum(1.0, max_step / size)
        s_new = s_act - step * scale[:, None]
        iterations[active] = it
        with np.errstate(invalid="ignore"):
            done = size <= tol
            lost = ~np.isfinite(size) | np.any(np.abs(s_new - 0.5) > 0.5 + margin, axis=1)
        finished = done | lost
        if finished.any():
            idx = active[finished]
            stu[idx] = np.where(np.isfinite(s_new[finished]), s_new[finished], s_act[finished])
            converged[active[done]] = True
            keep = ~finished
            active, s_act, x_act = active[keep], s_new[keep], x_act[keep]
        else:
            s_act = s_new
        if not len(active):
            break
    stu[active] = s_act
