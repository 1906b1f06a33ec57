"""The marcher's empty-space tables built on the device and the distance jumps over them.

Truths: numpy's block reductions (the host's own `block_ranges`), the float64 map
(`WarpMap.params`), brute-force Chebyshev distances, and the float64 marcher, which steps
through every sample the kernel jumps over.
"""

from __future__ import annotations

import numpy as np
import pytest

import birffd_cl as bf
from birffd_cl.engine import launch
from birffd_cl.engine import raycast as rc
from birffd_cl.engine import raycast_reference as rr
from birffd_cl.engine.opencl import get_runtime
from tests.test_raycast import CAMERA, DEFS, SIZE, smooth


def _device_ranges(setup):
    rt = get_runtime()
    src = np.ascontiguousarray(setup.data, dtype=launch.device_dtype(rt, setup.data.dtype))
    buf = launch.host_buffer(rt, src, write=False)
    return rc.device_block_ranges(rt, rc.kernel_defines(setup, src.dtype), buf, src.shape)


@pytest.mark.parametrize("dtype", [np.float32, np.uint8, np.int16])
def test_block_ranges_on_the_device_are_numpys(dtype):
    """Ragged blocks on every axis (19 x 13 x 22 voxels, blocks of 8), a NaN in one block."""
    rng = np.random.default_rng(5)
    data = (rng.random((19, 13, 22)) * 200 - (0 if dtype == np.uint8 else 60)).astype(dtype)
    if dtype == np.float32:
        data[9, 12, 3] = np.nan  # block (1, 1, 0), a ragged one along y
    setup = rc.build_setup(bf.Volume(data), camera=CAMERA, size=SIZE, order=1)
    lo, hi = _device_ranges(setup)
    ref_lo, ref_hi = rc.block_ranges(setup.data)
    np.testing.assert_array_equal(lo, ref_lo)
    np.testing.assert_array_equal(hi, ref_hi)
    if dtype == np.float32:
        assert np.isnan(lo[1, 1, 0]) and np.isnan(hi[1, 1, 0])
        assert np.count_nonzero(np.isnan(lo)) == 1


@pytest.mark.parametrize("name", ["bend", "quadric", "chain", "lattice"])
def test_frame_corners_on_the_device_follow_the_float64_map(name):
    """The corners' input indices: NaN exactly where the float64 map samples nothing (up to
    corners within float32 rounding of the region's faces), else within 1e-3 voxels
    (float32 plane values of indices below ~100: relative 2^-24 per operation)."""
    setup = rc.build_setup(smooth(), DEFS[name], camera=CAMERA, size=SIZE, mode="composite")
    rt = get_runtime()
    blk = launch.constant_buffer(rt, setup.kblock.astype(np.float32))
    corners = rc.device_frame_corners(rt, rc.kernel_defines(setup, np.float32), blk, setup)
    edge = 1 << rc.SKIP_BLOCK_SHIFT
    lo = setup.box[0]
    nz, ny, nx = corners.shape[:3]
    z, y, x = np.meshgrid(
        *(lo[a] + edge * np.arange(n) for a, n in ((2, nz), (1, ny), (0, nx))), indexing="ij"
    )
    pts = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)
    _, f, ok = setup.wmap.params(pts, "constant")
    got = corners.reshape(-1, 3)
    mapped = np.isfinite(got).all(axis=1)
    assert np.isfinite(got).all(axis=1).sum() == np.isfinite(got).any(axis=1).sum()
    assert np.mean(mapped != ok) <= 0.01 and ok.any() and not ok.all()
    both = mapped & ok
    assert np.abs(got[both] - f[both]).max() <= 1e-3


def _chebyshev_brute(flags):
    occ = np.argwhere(flags)
    idx = np.argwhere(np.ones_like(flags, bool))
    if len(occ) == 0:
        return np.full(flags.shape, rc.SKIP_DISTANCE_CAP)
    d = np.abs(idx[:, None, :] - occ[None, :, :]).max(axis=2).min(axis=1)
    return np.minimum(d, rc.SKIP_DISTANCE_CAP).reshape(flags.shape)


def test_skip_distances_are_chebyshev_distances_in_blocks():
    rng = np.random.default_rng(2)
    flags = (rng.random((7, 9, 11)) < 0.02).astype(np.uint8)
    flags[0, 0, 0] = 1
    np.testing.assert_array_equal(rc.skip_distances(flags), _chebyshev_brute(flags))
    one = np.zeros((3, 4, 300), np.uint8)
    one[1, 2, 0] = 1  # distances past the uint8 cap stay at the cap
    got = rc.skip_distances(one)
    assert got[1, 2, 0] == 0 and got[0, 0, 299] == rc.SKIP_DISTANCE_CAP and got.dtype == np.uint8
    assert (rc.skip_distances(np.zeros((2, 3, 4), np.uint8)) == rc.SKIP_DISTANCE_CAP).all()


@pytest.mark.parametrize("name", [None, "bend", "lattice"])
@pytest.mark.parametrize("mode", ["composite", "labels"])
def test_long_jumps_over_empty_space_change_nothing(name, mode):
    """One small spot in a large volume: most frame blocks lie several blocks from any
    visible one, so rays jump far; the image is the float64 marcher's (which steps through
    every sample) and the kernel steps through fewer."""
    from birffd_cl.core.grid import Grid

    big = Grid((96, 80, 72))
    x = big.world_points()
    data = 4.0 * np.exp(-((x - [30, 50, 40]) ** 2).sum(axis=-1) / 80)
    if mode == "labels":
        data = np.rint(data).astype(np.uint8)
    vol = bf.Volume(data.astype(np.float32) if mode != "labels" else data, big.spacing)
    d = None
    if name is not None:
        from birffd_cl.bench.render_bench import deformations

        d = deformations(vol)[name]
    cam = bf.Camera.orbit(big, 35.0, 25.0, 1.2)
    setup = rc.build_setup(vol, d, camera=cam, size=(40, 32), mode=mode, clim=(1.0, 4.0))
    occ = rc.occupancy(setup)
    focc, _ = rc.frame_occupancy(setup, occ)
    assert rc.skip_distances(focc).max() >= 2  # jumps over cubes of 3 blocks or more
    got, counts, _, _ = rc.run_kernel(setup)
    ref, ref_counts, _ = rr.march(setup)
    err = np.abs(got - ref)
    assert np.mean(err > 1e-4) <= 0.01 and err.max() <= (1.0 if mode == "labels" else 1e-3)
    assert (got[..., 3] > 0).sum() >= 20  # the spot is drawn
    mask = ~np.uint32(rc.EARLY_BIT)
    assert (counts & mask).sum() < 0.8 * (ref_counts & mask).sum()
    # no jump passes a flagged frame block: a ray that runs to its end steps through every
    # sample whose block is flagged (brute force over all its samples; float32 block
    # faces may move a sample or two)
    need = _flagged_samples(setup, focc).reshape(counts.shape)
    full = counts < rc.EARLY_BIT
    assert full.mean() > 0.5
    assert np.mean((counts[full] & mask).astype(int) < need[full] - 2) <= 0.01


def _flagged_samples(setup, focc):
    o, d = setup.rays()
    u = setup.offsets()
    k0, k1 = rr.ray_samples(setup, o, d, u)
    edge = 1 << rc.SKIP_BLOCK_SHIFT
    dims = np.array(focc.shape[::-1])
    k = np.arange(max(int(k1.max()) + 1, 1))
    t = (k[None, :] + u[:, None]) * setup.step
    x = o[:, None, :] + t[..., None] * d[:, None, :]
    b = np.clip(np.floor((x - setup.box[0]) / edge).astype(int), 0, dims - 1)
    flagged = focc[b[..., 2], b[..., 1], b[..., 0]] > 0
    inside = (k[None, :] >= k0[:, None]) & (k[None, :] <= k1[:, None])
    return (flagged & inside).sum(axis=1)
