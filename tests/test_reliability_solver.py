"""Reliability: the solver on random and adversarial control nets.

Property: `solve` either returns a map whose float64 round trip holds, whose 8 weights are
finite and positive and whose inverse denominators N + M (every axis) stay positive on a
dense sample of φ([0,1]³), or it raises `NotBirationalError`; never another exception.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from nets import (
    PERMUTATIONS,
    fig2,
    fig3,
    parallelepiped,
    permute_net,
    random_apex_net,
    random_hexahedral_planes,
)

from birffd_cl import DEFAULT_TOL, NotBirationalError, closed_form, from_planes, solve
from birffd_cl.core.solver import face_points

ROUND_TRIP = 1e-6  # birffd_cl.core.solver.ROUND_TRIP_TOL at the default tol
_G = np.linspace(0.0, 1.0, 11)
DENSE = np.stack(np.meshgrid(_G, _G, _G, indexing="ij"), axis=-1).reshape(-1, 3)
INTERIOR = np.random.default_rng(5).random((500, 3))
SAMPLE = np.concatenate([DENSE, INTERIOR])


def check_solve(cp, free=None, tol=None) -> str:
    """Apply the property to one net; return "ok" or "refused"."""
    try:
        ffd = solve(cp, free, tol=tol)
    except NotBirationalError as exc:
        assert str(exc), "an empty error message"
        return "refused"
    w = ffd.weights
    assert w.shape == (2, 2, 2) and np.all(np.isfinite(w)) and np.all(w > 0), w
    with np.errstate(over="raise", invalid="raise", divide="raise", under="ignore"):
        x = ffd.forward(SAMPLE)
        assert np.all(np.isfinite(x))
        back = ffd.inverse(x)
        n, m = closed_form.numerators(closed_form.plane_values(ffd.inverse_coefficients(), x))
    limit = max(ROUND_TRIP, 100 * (tol or DEFAULT_TOL))
    assert np.abs(back - SAMPLE).max() <= limit
    scale = np.abs(n) + np.abs(m)
    assert np.all(n + m > 0), "a denominator N + M vanishes or changes sign in the cube"
    assert np.all(np.minimum(n, m) >= -limit * scale)
    return "ok"


def base_net(kind: str, rng: np.random.Generator) -> np.ndarray:
    if kind == "fig2":
        return fig2()
    if kind == "fig3":
        return fig3()
    if kind == "apex":
        return random_apex_net(rng)
    if kind == "apex_inf":
        return random_apex_net(rng, at_infinity=True)
    if kind == "box":
        return parallelepiped(rng)
    if kind == "hex":
        return from_planes(*random_hexahedral_planes(rng)).control_points.copy()
    return rng.normal(size=(2, 2, 2, 3))  # "random": almost never birational


def face_normal_push(cp, axis, side, corner, amount):
    """Move one point of a face along that face's normal by `amount` (world units)."""
    pts = face_points(cp, axis, side)
    centre = pts.mean(axis=0)
    normal = np.linalg.svd(pts - centre)[2][-1]
    out = cp.copy()
    idx = [0, 0, 0]
    idx[axis] = side
    others = [a for a in range(3) if a != axis]
    idx[others[0]], idx[others[1]] = corner // 2, corner % 2
    out[tuple(idx)] += amount * normal
    return out


@st.composite
def adversarial_nets(draw):
    kind = draw(st.sampled_from(["fig2", "fig3", "apex", "apex_inf", "box", "hex", "random"]))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    cp = base_net(kind, rng)
    diameter = np.ptp(cp.reshape(8, 3), axis=0).max()
    flat = cp.reshape(8, 3)
    mutation = draw(
        st.sampled_from(
            [
                "none",
                "none",
                "nan",
                "inf",
                "repeat",
                "planar_edge",
                "planar_edge",
                "jitter",
                "collapse",
                "swap",
            ]
        )
    )
    if mutation == "nan":
        flat[draw(st.integers(0, 7)), draw(st.integers(0, 2))] = np.nan
    elif mutation == "inf":
        flat[draw(st.integers(0, 7)), draw(st.integers(0, 2))] = draw(
            st.sampled_from([np.inf, -np.inf])
        )
    elif mutation == "repeat":
        a, b = draw(st.lists(st.integers(0, 7), min_size=2, max_size=2, unique=True))
        flat[a] = flat[b] + draw(st.sampled_from([0.0, 1e-12, 1e-9])) * diameter
    elif mutation == "planar_edge":  # a face pushed just inside / outside the tolerance
        ratio = draw(st.sampled_from([0.25, 0.5, 0.9, 0.99, 1.0, 1.01, 1.1, 2.0, 10.0]))
        cp = face_normal_push(
            cp,
            draw(st.integers(0, 2)),
            draw(st.integers(0, 1)),
            draw(st.integers(0, 3)),
            2 * ratio * DEFAULT_TOL * diameter,
        )
    elif mutation == "jitter":
        cp = cp + rng.normal(size=cp.shape) * diameter * 10.0 ** draw(
            st.sampled_from([-12, -9, -8, -7, -3, -1])
        )
    elif mutation == "collapse":  # a face flattened onto a line
        axis = draw(st.integers(0, 2))
        idx = [slice(None)] * 3
        idx[axis] = draw(st.integers(0, 1))
        face = cp[tuple(idx)]
        face[...] = face[0, 0] + np.linspace(0, 1, 4).reshape(2, 2, 1) * (face[1, 1] - face[0, 0])
    elif mutation == "swap":  # two control points exchanged: a folded net
        a, b = draw(st.lists(st.integers(0, 7), min_size=2, max_size=2, unique=True))
        flat[[a, b]] = flat[[b, a]]
    cp = np.asarray(cp).reshape(2, 2, 2, 3)
    with np.errstate(all="ignore"):
        cp = cp * 10.0 ** draw(
            st.sampled_from([0] * 8 + [-320, -300, -150, -12, 12, 150, 300, 307])
        )
        cp = cp + draw(st.sampled_from([0.0] * 6 + [1e3, 1e9, 1e15, 1e250, -1e307]))
    free = draw(
        st.one_of(
            st.none(),
            st.lists(
                st.floats(1e-3, 1e3) | st.sampled_from([1e-300, 1e300]), min_size=4, max_size=4
            ),
        )
    )
    return cp, free


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(adversarial_nets())
def test_adversarial_nets_all_permutations(case):
    cp, free = case
    for perm in PERMUTATIONS:
        event(check_solve(permute_net(cp, perm), free))


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.floats(allow_nan=True, allow_infinity=True, width=64), min_size=24, max_size=24),
    st.one_of(
        st.none(), st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=4, max_size=4)
    ),
)
def test_arbitrary_floats(values, free):
    """Any 24 floats and 4 free weights: a map that holds or `NotBirationalError`."""
    check_solve(np.array(values).reshape(2, 2, 2, 3), free)


@pytest.mark.parametrize("kind", ["fig2", "fig3", "apex", "apex_inf", "hex"])
@pytest.mark.parametrize("exponent", [-200, -100, -20, 20, 100, 200, 300])
def test_valid_nets_at_extreme_scales_still_solve(kind, exponent):
    """Birationality is scale-invariant: a valid net scaled by 10^±k (within float64's
    range) still solves, and holds the same properties."""
    cp = base_net(kind, np.random.default_rng(3))
    assert check_solve(cp) == "ok"
    assert check_solve(cp * 10.0**exponent) == "ok"


def test_far_from_origin_is_refused_not_wrong():
    """A net 10^15 diameters from the origin cannot be resolved in float64: refused."""
    cp = fig3()
    with pytest.raises(NotBirationalError, match="numerically unusable|coincide|planar"):
        solve(cp + 1e15 * np.ptp(cp.reshape(8, 3), axis=0).max())
    assert check_solve(cp + 1e3) == "ok"


def test_overflowing_and_subnormal_nets_are_refused():
    cp = fig2()
    with pytest.raises(NotBirationalError, match="span more than float64"):
        solve(cp / np.abs(cp).max() * 1.7e308)  # finite points, infinite differences
    with pytest.raises(NotBirationalError):
        solve(fig2() * 1e-320)


def test_tolerance_boundary_both_sides():
    """A face bent by less than `tol` is planar (hexahedral map), by clearly more it is not:
    both sides satisfy the property, for every face and every corner."""
    cp = fig2()
    d = np.ptp(cp.reshape(8, 3), axis=0).max()
    outcomes = set()
    for axis, side, corner in itertools.product(range(3), range(2), range(4)):
        for ratio in (0.5, 40.0):
            bent = face_normal_push(cp, axis, side, corner, ratio * DEFAULT_TOL * d)
            outcome = check_solve(bent)
            outcomes.add((ratio, outcome))
            if ratio < 1:
                assert outcome == "ok" and solve(bent).kind == "111"
    assert (40.0, "refused") in outcomes


def test_bad_tolerance_is_a_value_error():
    for tol in (0.0, -1.0, float("nan"), 1.0, float("inf")):
        with pytest.raises(ValueError, match="tol must be"):
            solve(fig2(), tol=tol)
