"""Ray jitter: each perspective pixel's samples start a hashed offset `u` in [0, 1) steps.

Truths: a labelled cube's hit depths (the hit is a sample, so `depth / step - u` is an
integer), the hash's own statistics, and the absorption law through a constant volume
(a chord of length `L` holds `floor(L / s)` or one more samples, the second with
probability `frac(L / s)` over a uniform offset).
"""

from __future__ import annotations

import numpy as np
import pytest

import birffd_cl as bf
from birffd_cl.core.grid import Grid
from birffd_cl.engine import raycast as rc
from birffd_cl.engine import raycast_reference as rr

N = 16
BOX = (np.full(3, -0.5), np.full(3, N - 0.5))
CAM = bf.Camera.orbit(BOX, 35.0, 25.0, 1.3)
SIZE = (48, 40)


def test_pixel_jitter_is_a_uniform_hash_in_unit_steps():
    w, h = 256, 192
    jj, ii = np.meshgrid(np.arange(w), np.arange(h))
    u = rc.pixel_jitter(ii, jj, w)
    assert u.min() >= 0.0 and u.max() < 1.0
    np.testing.assert_array_equal(u, rc.pixel_jitter(ii, jj, w))  # deterministic
    # uniform: mean 1/2 and neighbours' mean distance 1/3 (independent uniforms), within
    # 5 standard errors (std of u is 1/sqrt(12), of |u - v| is 1/sqrt(18))
    n = u.size
    assert abs(u.mean() - 0.5) <= 5 / np.sqrt(12 * n)
    assert abs(np.abs(np.diff(u, axis=1)).mean() - 1 / 3) <= 5 / np.sqrt(18 * n)
    counts = np.histogram(u, 16, (0, 1))[0]
    assert np.all(np.abs(counts - n / 16) <= 5 * np.sqrt(n / 16))


def test_jitter_moves_samples_by_the_pixels_offset():
    """Labels: the depth is the first labelled sample's `t = (k + u) step` (voxel units,
    so world = index distance): the kernel's `u` is the host's, and no jitter is `u = 0`."""
    labels = np.zeros((N, N, N), np.uint8)
    labels[3:13, 4:12, 2:14] = 1
    step = 0.7
    for jitter in (True, False):
        setup = rc.build_setup(
            labels, camera=CAM, size=SIZE, mode="labels", step=step, jitter=jitter
        )
        assert setup.jitter == jitter
        u = setup.offsets().reshape(SIZE[::-1])
        assert (u.any()) == jitter and u.min() >= 0 and u.max() < 1
        _, _, depth, _ = rc.run_kernel(setup)
        _, _, ref_depth = rr.march(setup)
        hit = np.isfinite(depth)
        assert hit.mean() > 0.2
        k = depth[hit] / step - u[hit]
        # float32 t ~ 30 voxels: a few ulps, 1e-5 steps (measured 2e-5)
        assert np.abs(k - np.round(k)).max() <= 1e-4
        both = hit & np.isfinite(ref_depth)
        assert np.mean(both != hit) <= 0.01
        assert np.mean(np.abs(depth[both] - ref_depth[both]) > 1e-3) <= 0.01
    # MIP and parallel views keep samples on k * step (voxel centres for Camera.along)
    for kw in (dict(mode="mip"), dict(camera=bf.Camera.along("z", Grid((N, N, N))))):
        setup = rc.build_setup(labels, **{"camera": CAM, "size": SIZE, **kw})
        assert not setup.jitter and not setup.offsets().any()


def chord(o, d):
    """Length of each ray `o + t d` (t >= 0) inside the box `[-0.5, N - 0.5]^3` (slabs)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        ta, tb = (BOX[0] - o) / d, (BOX[1] - o) / d
    t0 = np.maximum(np.fmin(ta, tb).max(axis=1), 0.0)
    t1 = np.fmax(ta, tb).min(axis=1)
    return np.maximum(t1 - t0, 0.0)


@pytest.mark.parametrize("step", [0.5, 1.3])
def test_jitter_keeps_the_mean_of_a_constant_volume(step):
    """A constant volume of opacity a per voxel (`q = (1 - a)^step` per sample): a chord of
    length L holds `n = floor(L / step)` samples or n + 1, so alpha `1 - q^n` or
    `1 - q^(n+1)` with or without jitter (each pixel within `q^n (1 - q)` of the other); over
    uniform offsets the n + 1 comes with probability `p = frac(L / step)`, mean alpha
    `1 - q^n (1 - p (1 - q))`. The jittered image's mean is that within 5 standard errors
    (per pixel `sqrt(p (1 - p)) q^n (1 - q)`)."""
    vol = np.ones((N, N, N), np.float32)
    a = 0.04
    tf = bf.Transfer(np.array([[1.0, 1.0, 1.0, a]] * 2), (0.0, 2.0))
    kw = dict(camera=CAM, size=SIZE, transfer=tf, step=step, shading=False, order=0)
    on = bf.raycast(vol, jitter=True, **kw)[..., 3].ravel().astype(float)
    off = bf.raycast(vol, jitter=False, **kw)[..., 3].ravel().astype(float)
    setup = rc.build_setup(vol, **kw)
    # the kernel's samples per ray are the reference's jittered k0 .. k1 (no empty blocks,
    # no early ends; float32 may move an end past a boundary on a few rays)
    _, counts, _, _ = rc.run_kernel(setup)
    k0, k1 = rr.ray_samples(setup, *setup.rays())
    assert np.mean(counts.ravel() != np.maximum(k1 - k0 + 1, 0)) <= 0.01
    length = chord(*setup.rays())
    inside = length > 2 * step  # away from grazing rays at the edges and corners
    assert inside.mean() > 0.3
    q = (1 - a) ** step
    n = np.floor(length / step)
    spread = q**n * (1 - q)
    assert np.all(1 - q ** (n + 1) < rc.ERT_ALPHA)  # no early termination
    tol = 1e-5  # float32 compositing of <= 60 samples
    assert np.all(np.abs(on - off)[inside] <= spread[inside] + tol)
    assert np.all((on >= 1 - q**n - tol) & (on <= 1 - q ** (n + 1) + tol))
    p = length / step - n
    expect = 1 - q**n * (1 - p * (1 - q))
    # per pixel alpha is Bernoulli(p) times the spread: std sqrt(p (1 - p)) spread
    sd = np.sqrt(np.sum((p * (1 - p) * spread**2)[inside])) / inside.sum()
    bound = 5 * sd + tol
    err = abs(on[inside].mean() - expect[inside].mean())
    assert err <= bound, (err, bound)
    # and no-jitter's mean is the same within the per-pixel spread
    assert abs(on[inside].mean() - off[inside].mean()) <= spread[inside].mean() + tol


def test_jitter_must_be_a_bool():
    with pytest.raises(TypeError, match="jitter"):
        bf.raycast(np.zeros((4, 4, 4), np.float32), jitter="yes")
