"""Keyframe interpolation keeps every frame birational (planes / apex + lines, not points)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from nets import permute_free, permute_net, random_hexahedral_planes, random_rotation

from birffd_cl import NotBirationalError, from_apex, from_planes, solve
from birffd_cl.core.geometry import fit_plane
from birffd_cl.core.keyframes import KeyframeError, frame_at, interpolate, keyframe_sequence

TIMES = np.linspace(0.0, 1.0, 11)
PLANE_NAMES = ("Σ0", "Σ1", "T0", "T1", "Υ0", "Υ1")


def diameter(cp):
    pts = cp.reshape(8, 3)
    return float(np.linalg.norm(pts[:, None] - pts[None], axis=-1).max())


def face_residuals(cp):
    """Largest distance of a face's 4 points from their plane, per (axis, side), relative."""
    d = diameter(cp)
    return np.array(
        [
            [fit_plane(np.take(cp, s, axis=a).reshape(4, 3))[1] / d for s in range(2)]
            for a in range(3)
        ]
    )


def assert_close_points(got, want, rtol=1e-9):
    err = np.abs(np.asarray(got) - np.asarray(want)).max()
    assert err <= rtol * diameter(np.asarray(want)), err


def hex_pair(seed):
    """Two hexahedral nets from the same perturbed box, each face moved/tilted a little."""
    rng = np.random.default_rng(seed)
    while True:
        base = random_hexahedral_planes(rng, tilt=0.1, shift=0.05)
        moved = []
        for p in base:
            n = p[1:] + rng.uniform(-0.12, 0.12, size=3)
            n /= np.linalg.norm(n)
            moved.append(np.concatenate([[p[0] + rng.uniform(-0.15, 0.15)], n]))
        try:
            a = from_planes(*base, free_weights=rng.uniform(0.5, 2.0, size=4))
            b = from_planes(*moved, free_weights=rng.uniform(0.5, 2.0, size=4))
        except NotBirationalError:
            continue
        return a, b


def _apex_net(rng, finite: bool, rot, shift):
    corners = np.array([[[-1, -1], [-1, 1]], [[1, -1], [1, 1]]], float)
    corners = corners + rng.uniform(-0.1, 0.1, size=corners.shape)
    base = np.concatenate([corners, np.zeros((2, 2, 1))], axis=-1)
    dist = np.stack([np.zeros((2, 2)), np.full((2, 2), 2.0)], axis=-1)
    dist = dist + rng.uniform(-0.2, 0.2, size=(2, 2, 2))
    if finite:
        v = np.array([0.0, 0.0, -rng.uniform(2.5, 5.0)]) + rng.uniform(-0.2, 0.2, size=3)
        dirs = base - v
        dist = dist + np.linalg.norm(dirs, axis=-1)[..., None]
        ffd = from_apex(v, dirs, dist)
    else:
        ffd = from_apex([0.0, 0.0, 0.0, 1.0], base, dist)
    return solve(ffd.control_points @ rot.T + shift, rng.uniform(0.5, 2.0, size=4))


def apex_pair(seed, finite_a: bool, finite_b: bool):
    """Two type (1,1,2) nets of similar shape in slightly different rigid positions."""
    rng = np.random.default_rng(seed)
    rot = random_rotation(rng)
    small = random_rotation(rng)
    # A rotation by at most ~0.15 rad: blend towards the identity.
    small = np.linalg.qr(np.eye(3) + 0.15 * (small - small.T) / 2)[0]
    small *= np.sign(np.diag(small))
    shift = rng.uniform(-3, 3, size=3)
    a = _apex_net(rng, finite_a, rot, shift)
    b = _apex_net(rng, finite_b, rot @ small, shift + rng.uniform(-0.3, 0.3, size=3))
    return a, b


APEX_CASES = [
    (s, fa, fb) for s in range(3) for fa, fb in ((True, True), (False, False), (True, False))
]


def test_endpoints_reproduce_keyframes():
    pairs = [hex_pair(0), apex_pair(0, True, False)]
    a, b = apex_pair(1, True, True)
    pairs.append(
        (
            solve(permute_net(a.control_points, (2, 0, 1))),
            solve(permute_net(b.control_points, (2, 0, 1))),
        )
    )
    for a, b in pairs:
        assert_close_points(interpolate(a, b, 0.0).control_points, a.control_points)
        assert_close_points(interpolate(a, b, 1.0).control_points, b.control_points)
        # The rebuild itself (planes or apex + lines) is continuous at the ends.
        assert_close_points(interpolate(a, b, 1e-12).control_points, a.control_points)
        assert_close_points(interpolate(a, b, 1 - 1e-12).control_points, b.control_points)
        np.testing.assert_allclose(interpolate(a, b, 1e-12).weights, a.weights, rtol=1e-8)


@pytest.mark.parametrize("seed", range(8))
def test_hexahedral_frames_stay_planar(seed):
    a, b = hex_pair(seed)
    for t in TIMES:
        f = interpolate(a, b, t)
        assert f.kind == "111"
        assert face_residuals(f.control_points).max() < 1e-10
        # The frame is the solved net of its own control points (it is birational).
        np.testing.assert_allclose(
            solve(f.control_points, f.free_weights).weights, f.weights, rtol=1e-9
        )
        # Its planes interpolate the keyframes' planes (same orientation, unit normals).
        for name in PLANE_NAMES:
            n = f.planes[name][1:]
            na, nb = a.planes[name][1:], b.planes[name][1:]
            lerp = (1 - t) * na + t * nb
            np.testing.assert_allclose(n, lerp / np.linalg.norm(lerp), atol=1e-9)
    # Free weights interpolate geometrically.
    np.testing.assert_allclose(
        interpolate(a, b, 0.5).free_weights, np.sqrt(a.free_weights * b.free_weights), rtol=1e-12
    )


@pytest.mark.parametrize("seed", range(8))
def test_linear_control_point_interpolation_breaks_hexahedral_pair(seed):
    """For the same pairs, averaging control points bends faces: not birational."""
    a, b = hex_pair(seed)
    linear = 0.5 * (a.control_points + b.control_points)
    assert face_residuals(linear).max() > 1e-5
    with pytest.raises(NotBirationalError):
        solve(linear)
    assert face_residuals(interpolate(a, b, 0.5).control_points).max() < 1e-10


@pytest.mark.parametrize("seed, finite_a, finite_b", APEX_CASES)
def test_apex_frames_keep_property_c(seed, finite_a, finite_b):
    a, b = apex_pair(seed, finite_a, finite_b)
    assert (a.apex[0] == 1, b.apex[0] == 1) == (finite_a, finite_b)
    for t in TIMES:
        f = interpolate(a, b, t)
        assert f.kind == "112"
        res = face_residuals(f.control_points)
        assert res[:2].max() < 1e-9  # Σ and T faces planar
        assert res[2].min() > 1e-4  # Υ faces stay quadrics
        # The four lines p_ij0 p_ij1 pass through the apex V (finite or at infinity).
        cp, v = f.control_points, f.apex
        for i, j in itertools.product(range(2), repeat=2):
            seg = cp[i, j, 1] - cp[i, j, 0]
            to_v = v[1:] - v[0] * cp[i, j, 0]
            sin = np.linalg.norm(np.cross(seg, to_v)) / (np.linalg.norm(seg) * np.linalg.norm(to_v))
            assert sin < 1e-9


@pytest.mark.parametrize("seed, finite_a, finite_b", APEX_CASES)
def test_linear_control_point_interpolation_breaks_apex_pair(seed, finite_a, finite_b):
    a, b = apex_pair(seed, finite_a, finite_b)
    linear = 0.5 * (a.control_points + b.control_points)
    with pytest.raises(NotBirationalError):
        solve(linear)
    assert interpolate(a, b, 0.5).kind == "112"


def test_finite_apex_recedes_to_infinity():
    a, b = apex_pair(4, True, False)
    ffds = [interpolate(a, b, t) for t in (0.0, 0.5, 0.9, 0.99, 1.0)]
    centre = a.control_points.reshape(8, 3).mean(axis=0)
    dist = [np.linalg.norm(f.apex[1:] - centre) for f in ffds[:-1]]
    assert np.all(np.diff(dist) > 0)  # the apex moves away monotonically...
    assert ffds[-1].apex[0] == 0  # ...to infinity


@pytest.mark.parametrize("perm", [(0, 2, 1), (2, 0, 1), (1, 2, 0)])
def test_permuted_kinds_interpolate_like_canonical(perm):
    a, b = apex_pair(2, True, True)
    pa = solve(permute_net(a.control_points, perm), permute_free(a.free_weights, perm))
    pb = solve(permute_net(b.control_points, perm), permute_free(b.free_weights, perm))
    assert pa.kind == pb.kind != "112"
    for t in (0.25, 0.5, 0.75):
        f, pf = interpolate(a, b, t), interpolate(pa, pb, t)
        assert pf.kind == pa.kind
        assert_close_points(pf.control_points, permute_net(f.control_points, perm))
        np.testing.assert_allclose(pf.weights, f.weights.transpose(perm), rtol=1e-8)


def test_keyframe_sequence_is_piecewise_and_clamps():
    a, b = hex_pair(3)
    c, _ = hex_pair(3)
    c = solve(c.control_points * 1.2, c.free_weights)
    keys = [(0.0, a), (1.0, b), (3.0, c)]
    frames = keyframe_sequence(keys, [-1.0, 0.0, 0.5, 1.0, 2.0, 3.0, 5.0])
    assert frames[0] is a and frames[1] is a
    assert_close_points(frames[2].control_points, interpolate(a, b, 0.5).control_points)
    assert frames[3] is b
    assert_close_points(frames[4].control_points, interpolate(b, c, 0.5).control_points)
    assert frames[5] is c and frames[6] is c
    assert_close_points(frame_at(keys, 2.0).control_points, frames[4].control_points)
    with pytest.raises(ValueError, match="increase strictly"):
        keyframe_sequence([(0.0, a), (0.0, b)], [0.0])


def test_different_kinds_name_the_keyframes():
    a, _ = hex_pair(0)
    b, _ = apex_pair(0, True, True)
    with pytest.raises(
        KeyframeError,
        match=r"keyframes 0 \(time 0, kind 111\) and 1 "
        r"\(time 2, kind 112\)",
    ):
        keyframe_sequence([(0.0, a), (2.0, b)], [1.0])
    with pytest.raises(NotBirationalError, match="different kinds"):
        interpolate(a, b, 0.5)


def test_failing_frame_names_its_time():
    """Both keyframes satisfy Configuration 1, their plane-wise midpoint does not."""
    pa = [
        [0.1, 1.2, 0.9, -0.4],
        [0.5, -1.2, -0.6, -0.4],
        [-0.3, -0.8, 0.5, -0.5],
        [0.9, -0.4, -0.8, -0.1],
        [0.2, -0.2, 0.9, 0.8],
        [0.9, -0.3, -0.3, -1.7],
    ]
    pb = [
        [-0.4, 1.4, 0.1, -0.7],
        [0.7, -1.0, -0.9, -0.1],
        [-0.4, -0.5, 0.5, 0.3],
        [1.2, 0.6, -1.1, -0.5],
        [0.3, 0.7, 0.7, 1.8],
        [1.2, -0.4, 0.8, -1.7],
    ]
    a, b = from_planes(*pa), from_planes(*pb)
    with pytest.raises(KeyframeError, match=r"frame at time 5 .*Configuration 1"):
        keyframe_sequence([(0.0, a), (10.0, b)], [0.0, 5.0, 10.0])
    assert interpolate(a, b, 0.1).kind == "111"
