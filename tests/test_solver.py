"""The birational solver against the paper's exact examples and independent truths."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from nets import (
    FIG2_FREE,
    FIG2_WEIGHTS,
    FIG3_V,
    FIG3_WEIGHTS,
    PERMUTATIONS,
    fig2,
    fig3,
    parallelepiped,
    permute_free,
    permute_net,
    random_apex_net,
    random_hexahedral_planes,
    weight_array,
)

import birffd_cl
from birffd_cl import BirationalFFD, NotBirationalError, from_apex, from_planes, snap, solve

RNG = np.random.default_rng(20231)


def cube_points(n=2000, rng=RNG):
    return rng.random((n, 3))


def test_figure2_weights_exact():
    ffd = solve(fig2(), [float(w) for w in FIG2_FREE])
    assert ffd.kind == "111"
    np.testing.assert_allclose(ffd.weights, weight_array(FIG2_WEIGHTS), rtol=1e-12, atol=0)


def test_figure3_weights_exact_and_apex():
    ffd = solve(fig3())
    assert ffd.kind == "112"
    np.testing.assert_allclose(ffd.weights, weight_array(FIG3_WEIGHTS), rtol=1e-12, atol=0)
    np.testing.assert_allclose(ffd.apex, [1.0, *FIG3_V], atol=1e-12)


@pytest.mark.parametrize("perm", PERMUTATIONS)
@pytest.mark.parametrize("example", ["fig2", "fig3"])
def test_round_trip_all_permutations(example, perm):
    cp, free, weights = (
        (fig2(), [float(w) for w in FIG2_FREE], weight_array(FIG2_WEIGHTS))
        if example == "fig2"
        else (fig3(), None, weight_array(FIG3_WEIGHTS))
    )
    base = solve(cp, free)
    ffd = solve(permute_net(cp, perm), permute_free(free or [1, 1, 1, 1], perm))
    expected_kind = "111" if example == "fig2" else {2: "112", 1: "121", 0: "211"}[perm.index(2)]
    assert ffd.kind == expected_kind
    np.testing.assert_allclose(ffd.weights, weights.transpose(perm), rtol=1e-12)
    p = cube_points()
    np.testing.assert_allclose(ffd.inverse(ffd.forward(p)), p, atol=1e-10, rtol=0)
    # The permuted inverse is the base inverse with its parameters relabelled.
    x = base.forward(p)
    np.testing.assert_allclose(ffd.inverse(x), base.inverse(x)[:, list(perm)], atol=1e-10)


def test_inverse_of_points_outside_cube_are_outside():
    ffd = solve(fig3())
    p = RNG.uniform(-0.5, 1.5, size=(4000, 3))
    p = p[np.any((p < -0.01) | (p > 1.01), axis=1)]
    back = ffd.inverse(ffd.forward(p))
    np.testing.assert_allclose(back, p, atol=1e-8)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1), scale=st.sampled_from([1e-3, 1.0, 250.0]))
def test_random_hexahedral_nets(seed, scale):
    rng = np.random.default_rng(seed)
    planes = random_hexahedral_planes(rng, scale=scale)
    free = rng.uniform(0.2, 5.0, size=4)
    ffd = from_planes(*planes, free_weights=free)
    assert ffd.kind == "111"
    assert np.all(ffd.weights > 0)
    np.testing.assert_allclose(ffd.weights.ravel()[[0, 4, 2, 1]], free, rtol=1e-12)
    p = cube_points(500, rng)
    np.testing.assert_allclose(ffd.inverse(ffd.forward(p)), p, atol=1e-10)
    perm = PERMUTATIONS[seed % 6]
    other = solve(permute_net(ffd.control_points, perm), permute_free(free, perm))
    np.testing.assert_allclose(other.weights, ffd.weights.transpose(perm), rtol=1e-10)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**32 - 1),
    at_infinity=st.booleans(),
    scale=st.sampled_from([1e-2, 1.0, 300.0]),
)
def test_random_apex_nets(seed, at_infinity, scale):
    rng = np.random.default_rng(seed)
    cp = random_apex_net(rng, at_infinity=at_infinity, scale=scale)
    free = rng.uniform(0.2, 5.0, size=4)
    perm = PERMUTATIONS[seed % 6]
    cp = permute_net(cp, perm)
    ffd = solve(cp, free)
    assert ffd.kind == {2: "112", 1: "121", 0: "211"}[perm.index(2)]
    assert np.all(ffd.weights > 0)
    p = cube_points(500, rng)
    np.testing.assert_allclose(ffd.inverse(ffd.forward(p)), p, atol=1e-10)
    if at_infinity:
        assert abs(ffd.apex[0]) < 1e-9
    else:
        assert ffd.apex[0] == 1.0


def test_apex_at_infinity_unit_weights_remark_4_3():
    # Parallel lines over a parallelogram: Σ0 ∥ Σ1 and T0 ∥ T1, quadric Υ faces.
    base = np.array([[[0, 0], [0.3, 1.0]], [[1.2, 0.1], [1.5, 1.1]]])
    heights = np.array([[[0.0, 1.0], [0.2, 1.4]], [[-0.1, 0.8], [0.3, 1.1]]])
    cp = (
        np.concatenate(
            [np.broadcast_to(base[:, :, None, :], (2, 2, 2, 2)), heights[..., None]], axis=-1
        )
        @ np.diag([1.0, 1.0, 2.0]).T
    )
    cp = cp @ random_rotation_fixed().T + [3.0, -1.0, 2.0]
    ffd = solve(cp)
    assert ffd.kind == "112"
    assert abs(ffd.apex[0]) < 1e-12
    np.testing.assert_allclose(ffd.weights, np.ones((2, 2, 2)), rtol=1e-12)


def random_rotation_fixed():
    from nets import random_rotation

    return random_rotation(np.random.default_rng(11))


def test_parallelepiped_unit_weights_remark_3_4():
    for seed in range(5):
        cp = parallelepiped(np.random.default_rng(seed))
        ffd = solve(cp)
        assert ffd.kind == "111"
        np.testing.assert_allclose(ffd.weights, np.ones((2, 2, 2)), rtol=1e-12)
        p = cube_points(200)
        edges = np.stack(
            [cp[1, 0, 0] - cp[0, 0, 0], cp[0, 1, 0] - cp[0, 0, 0], cp[0, 0, 1] - cp[0, 0, 0]],
            axis=1,
        )
        np.testing.assert_allclose(ffd.forward(p), cp[0, 0, 0] + p @ edges.T, atol=1e-12)


def test_homography_of_unit_cube_reproduced():
    rng = np.random.default_rng(3)
    h = np.eye(4) + rng.uniform(-0.2, 0.2, size=(4, 4))
    corners = np.array(list(itertools.product(range(2), repeat=3)), dtype=float)
    hc = np.concatenate([np.ones((8, 1)), corners], axis=1) @ h.T
    w = hc[:, 0].reshape(2, 2, 2)
    cp = (hc[:, 1:] / hc[:, :1]).reshape(2, 2, 2, 3)
    free = [w[0, 0, 0], w[1, 0, 0], w[0, 1, 0], w[0, 0, 1]]
    ffd = solve(cp, free)
    np.testing.assert_allclose(ffd.weights, w, rtol=1e-12)
    p = cube_points(500)
    hp = np.concatenate([np.ones((500, 1)), p], axis=1) @ h.T
    np.testing.assert_allclose(ffd.forward(p), hp[:, 1:] / hp[:, :1], atol=1e-12)
    np.testing.assert_allclose(ffd.inverse(hp[:, 1:] / hp[:, :1]), p, atol=1e-12)


def test_identity_box():
    ffd = BirationalFFD.identity(((-1, 2, 3), (4, 5, 10)))
    x = RNG.uniform([-1, 2, 3], [4, 5, 10], size=(100, 3))
    np.testing.assert_allclose(ffd.inverse(x), (x - [-1, 2, 3]) / [5, 3, 7], atol=1e-14)
    np.testing.assert_array_equal(ffd.weights, np.ones((2, 2, 2)))


@pytest.mark.parametrize(
    "make",
    [
        lambda: solve(fig2(), [1, 1, 2 / 3, 1]),
        lambda: solve(fig3()),
        lambda: solve(permute_net(fig3(), (2, 0, 1))),
    ],
)
def test_jacobians(make):
    ffd = make()
    p = RNG.uniform(0.05, 0.95, size=(50, 3))
    jac = ffd.jacobian(p)
    h = 1e-6
    fd = np.stack(
        [(ffd.forward(p + h * e) - ffd.forward(p - h * e)) / (2 * h) for e in np.eye(3)], axis=-1
    )
    np.testing.assert_allclose(jac, fd, rtol=1e-6, atol=1e-7)
    x = ffd.forward(p)
    ijac = ffd.inverse_jacobian(x)
    fdi = np.stack(
        [(ffd.inverse(x + h * e) - ffd.inverse(x - h * e)) / (2 * h) for e in np.eye(3)], axis=-1
    )
    np.testing.assert_allclose(ijac, fdi, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(ijac, np.linalg.inv(jac), rtol=1e-9, atol=1e-12)


def test_bounds_contain_dense_samples():
    for ffd in (solve(fig3()), solve(fig2(), [1, 1, 2 / 3, 1])):
        lo, hi = ffd.bounds()
        g = np.linspace(0, 1, 41)
        pts = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
        x = ffd.forward(pts)
        assert np.all(x >= lo - 1e-12) and np.all(x <= hi + 1e-12)
        np.testing.assert_allclose(x.min(0), lo, atol=1e-12)
        np.testing.assert_allclose(x.max(0), hi, atol=1e-12)


def test_immutable():
    ffd = solve(fig3())
    with pytest.raises(ValueError):
        ffd.weights[0, 0, 0] = 2.0
    with pytest.raises(AttributeError):
        ffd.kind = "111"


def test_inverse_coefficients_block():
    ffd = solve(fig3())
    block = ffd.inverse_coefficients()
    assert block.shape == (birffd_cl.core.closed_form.BLOCK_SIZE,) and block.dtype == np.float64
    x = ffd.forward(cube_points(100))
    np.testing.assert_allclose(birffd_cl.core.closed_form.inverse_map(block, x), ffd.inverse(x))


# --- rejections (MATH.md section 4) -------------------------------------------------------


def trilinear_random_net(rng):
    cp = np.array(list(itertools.product(range(2), repeat=3)), float).reshape(2, 2, 2, 3)
    return cp + rng.uniform(-0.2, 0.2, size=cp.shape)


def test_reject_fewer_than_two_planar_pairs():
    with pytest.raises(NotBirationalError, match="at least two opposite face pairs") as err:
        solve(trilinear_random_net(np.random.default_rng(1)))
    assert "residual" in str(err.value) and "Σ0" in str(err.value)


def test_one_quadric_face_planar():
    """Two planar pairs and a quadric pair with one face planar: still Theorem 3 (a plane is a
    degenerate doubly ruled quadric; Property B.1 only excludes u-surfaces that are all
    planes). Checked independently: the forward map against the closed-form inverse."""
    cp = fig2()
    cp[1, 1, 1] += [0.0, 0.0, 0.3]  # Σ1, T1 and Υ1 stop being planar: one pair only
    with pytest.raises(NotBirationalError, match="planar"):
        solve(cp)
    cp = fig3()
    # Figure 3's Υ faces are quadrics: make Υ0 planar by sliding p110 along its line through V.
    y0 = cp[:, :, 0].reshape(4, 3)
    normal = np.cross(y0[1] - y0[0], y0[2] - y0[0])
    target = cp[1, 1, 0]
    v = np.array(FIG3_V)
    d = target - v
    t = normal @ (y0[0] - v) / (normal @ d)
    cp[1, 1, 0] = v + t * d
    ffd = solve(cp)
    assert ffd.kind == "112" and np.all(ffd.weights > 0)
    p = np.random.default_rng(0).random((2000, 3))
    np.testing.assert_allclose(ffd.inverse(ffd.forward(p)), p, atol=1e-12)
    face = p.copy()
    face[:, 2] = 0.0  # the planar face maps into its plane
    x = ffd.forward(face)
    assert np.abs((x - y0[0]) @ normal).max() < 1e-12 * np.abs(normal).max() * 10


def test_reject_property_c():
    # Four planes not through one point: Σ, T planar, Υ quadric.
    sig = [np.array([0.0, 1, 0, 0.15]), np.array([-1.0, -1, 0, 0.1])]
    tau = [np.array([0.0, 0, 1, 0.12]), np.array([-1.0, 0, -1, 0.05])]
    cp = np.zeros((2, 2, 2, 3))
    for i, j in itertools.product(range(2), repeat=2):
        a, b = sig[i], tau[j]
        direction = np.cross(a[1:], b[1:])
        base = np.linalg.lstsq(np.stack([a[1:], b[1:]]), -np.array([a[0], b[0]]), rcond=None)[0]
        for k in range(2):
            zt = k + 0.15 * i * j * (2 * k - 1)
            cp[i, j, k] = base + (zt - base[2]) / direction[2] * direction
    with pytest.raises(NotBirationalError, match="Property C fails") as err:
        solve(cp)
    assert "distance" in str(err.value)


def test_reject_configuration_1():
    planes = [
        np.array([0.0, 1, 0, 0]),
        np.array([1.0, -1, 0, 0]),
        np.array([0.0, 0, 1, 0]),
        np.array([1.0, 0, -1, 0]),
        np.array([0.0, 0, 0, 1]),
        np.array([1.0, 0.0, 0, -1]),
    ]
    planes[1] = np.array([1.0, -1, 0, -1.6])  # Σ1 tilted: crosses Σ0 inside the box
    with pytest.raises(NotBirationalError, match=r"Configuration 1 .* control point p\d{3}"):
        from_planes(*planes)


def test_reject_configuration_2():
    cp = fig3()
    v = np.array(FIG3_V)
    # Push p111 beyond the opposite quadric along its line through V.
    cp[1, 1, 1] = v + 0.2 * (cp[1, 1, 1] - v)
    with pytest.raises(NotBirationalError, match="Configuration 2"):
        solve(cp)


def unit_cube():
    return np.array(list(itertools.product(range(2), repeat=3)), float).reshape(2, 2, 2, 3)


def test_reject_degenerate_repeated_points():
    cp = fig2()
    cp[1, 1, 1] = cp[0, 1, 1]
    with pytest.raises(NotBirationalError, match="p011 and p111 coincide"):
        solve(cp)


def test_reject_degenerate_collinear_face():
    cp = unit_cube()
    # Face Σ0 squashed onto the line x = 0, y = z.
    for j, k in itertools.product(range(2), repeat=2):
        cp[0, j, k] = [0.0, 0.5 * j + k, 0.5 * j + k]
    with pytest.raises(NotBirationalError, match="points of face Σ0 are collinear"):
        solve(cp)


def test_reject_three_planes_through_one_line():
    # Σ0, T0 and T1 all contain the z axis: Σ0's four points then lie on that line.
    cp = np.zeros((2, 2, 2, 3))
    for i, j, k in itertools.product(range(2), repeat=3):
        radius = 0.0 if i == 0 else 1.0
        angle = 0.3 + 0.6 * j
        cp[i, j, k] = [radius * np.cos(angle), radius * np.sin(angle), k * (1 + 0.3 * i * j) + j]
    with pytest.raises(NotBirationalError, match="collinear|coincide"):
        solve(cp)


def test_reject_zero_delta_planes_without_a_vertex():
    # Σ1 coincides with T1: the planes of vertex p11k share a line (Δ11k = 0).
    planes = [
        [0, 1, 0, 0],
        [1, -1, -1, 0],
        [0, 0, 1, 0],
        [1, -1, -1, 0],
        [0, 0, 0, 1],
        [1, 0, 0, -1],
    ]
    with pytest.raises(NotBirationalError, match="do not meet in one point"):
        from_planes(*planes)


def test_reject_control_point_at_apex():
    # δ = 0 needs a control point on the line T0 ∩ T1; the nearest such net puts p110 at V,
    # which Configuration 2 already rejects (p110 on the plane T0).
    cp = fig3()
    cp[1, 1, 0] = FIG3_V
    with pytest.raises(NotBirationalError, match="Configuration 2 .* p110"):
        solve(cp)


def test_reject_bad_input():
    bad = fig2()
    bad[0, 0, 0, 0] = np.nan
    with pytest.raises(NotBirationalError, match="p000 are not finite"):
        solve(bad)
    with pytest.raises(NotBirationalError, match="shape"):
        solve(np.zeros((3, 3)))
    with pytest.raises(NotBirationalError, match="free weights"):
        solve(fig2(), [1, -1, 1, 1])
    with pytest.raises(NotBirationalError, match="free_weights"):
        solve(fig2(), [1, 1, 1])


# --- snapping and designer constructors ---------------------------------------------------


@pytest.mark.parametrize("which", ["fig2", "fig3"])
def test_snap_recovers_valid_net(which):
    rng = np.random.default_rng(5)
    cp = fig2() if which == "fig2" else fig3()
    noisy = cp + rng.normal(scale=1e-4, size=cp.shape)
    with pytest.raises(NotBirationalError):
        solve(noisy)
    snapped, moved = snap(noisy)
    ffd = solve(snapped)
    assert ffd.kind == ("111" if which == "fig2" else "112")
    assert moved.shape == (2, 2, 2)
    np.testing.assert_allclose(moved, np.linalg.norm(snapped - noisy, axis=-1))
    assert moved.max() < 1e-3
    assert np.abs(snapped - cp).max() < 1e-3


def test_snap_far_from_any_class_fails():
    with pytest.raises(NotBirationalError):
        snap(trilinear_random_net(np.random.default_rng(2)) * [1, 1, 0.05] + [0, 0, 0], "112")


def test_snap_rejects_unknown_kind():
    with pytest.raises(ValueError, match="kind"):
        snap(fig2(), "222")


def test_from_planes_reproduces_figure2():
    planes = [
        [8, 4, 1, 0],
        [10, -20, 7.5, 0],
        [24, -14.5, 16, -9],
        [24, -0.5, -16, 3],
        [0, 0, 0, 1],
        [6, 2, 0, -3],
    ]
    ffd = from_planes(*planes, free_weights=[1, 1, 2 / 3, 1])
    np.testing.assert_allclose(ffd.control_points, fig2(), atol=1e-12)
    np.testing.assert_allclose(ffd.weights, weight_array(FIG2_WEIGHTS), rtol=1e-12)


def test_from_apex_reproduces_figure3():
    cp = fig3()
    v = np.array(FIG3_V)
    directions = cp[:, :, 1] - v
    distances = np.linalg.norm(cp - v, axis=-1)
    ffd = from_apex(v, directions, distances)
    np.testing.assert_allclose(ffd.control_points, cp, atol=1e-12)
    np.testing.assert_allclose(ffd.weights, weight_array(FIG3_WEIGHTS), rtol=1e-12)


def test_from_apex_at_infinity():
    anchors = np.array([[[0, 0, 0], [0.2, 1, 0]], [[1, 0, 0], [1.2, 1, 0]]], dtype=float)
    distances = np.array([[[0, 1], [0.1, 1.3]], [[-0.1, 0.9], [0.2, 1.25]]])
    ffd = from_apex([0, 0, 0, 1], anchors, distances)
    assert ffd.kind == "112" and abs(ffd.apex[0]) < 1e-12
    np.testing.assert_allclose(ffd.weights, np.ones((2, 2, 2)), rtol=1e-12)
