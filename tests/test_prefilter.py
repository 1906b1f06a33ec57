"""The device cubic B-spline prefilter (kernels/prefilter.cl) against scipy's float64 one.

Tolerance, derived: on a device with fp64 the work volume and all arithmetic are double,
so before the final store the coefficients are within a few float64 rounding errors of
scipy's (the recursion is stable: |z| < 1, and the line gain is at most 3 per axis);
storing rounds them to float32 once. Hence |got - exact| <= eps32/2 |exact| (the
rounding) + 1e-12 max|exact| (the double arithmetic, generously). The truncated causal
initial sum adds |z|^24 < 2e-14 relative. On a device without fp64 the passes run in
float32 and the test is skipped (none of the machines this runs on lack fp64).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from birffd_cl import launch
from birffd_cl.engine.launch import CUBIC_PAD, PREFILTER_RUN
from birffd_cl.engine.opencl import get_runtime
from birffd_cl.engine.runners import cubic_coefficients
from birffd_cl.engine.warp import CUBIC_GAIN

EPS32 = float(np.finfo(np.float32).eps)


@pytest.fixture(scope="module")
def rt():
    rt = get_runtime()
    if not rt.device.double_fp_config:
        pytest.skip("the strict bound needs a device with fp64")
    return rt


def coefficients(rt, data, pad=CUBIC_PAD):
    c, finite = launch.cubic_coefficients(rt, data, pad)
    assert finite
    return c


def assert_rounded_from(got, exact):
    assert got.dtype == np.float32 and got.shape == exact.shape
    bound = 0.5 * EPS32 * np.abs(exact) + 1e-12 * np.abs(exact).max()
    excess = np.abs(got.astype(np.float64) - exact) - bound
    assert excess.max() <= 0, f"worst excess {excess.max():.3g} over the rounding bound"


@pytest.mark.parametrize(
    "shape", [(1, 1, 1), (1, 1, 7), (3, 1, 4), (2, 30, 2), (5, 7, 9), (18, 21, 24), (40, 3, 33)]
)
def test_matches_scipy_float64(rt, shape):
    data = np.random.default_rng(sum(shape)).normal(size=shape + (1,)).astype(np.float32)
    assert_rounded_from(coefficients(rt, data), cubic_coefficients(data, np.float64))


@pytest.mark.parametrize("dtype", ["uint8", "int16", "uint16", "float16", "float64"])
def test_input_dtypes_and_channels(rt, dtype):
    rng = np.random.default_rng(2)
    data = rng.random((9, 11, 13, 3)) * (200 if np.dtype(dtype).kind in "iu" else 4) - (
        0 if np.dtype(dtype).kind == "u" else 2
    )
    data = data.astype(dtype)
    # the device reads float64 input as float32, so the exact reference uses that too
    exact_in = data.astype(np.float32) if dtype == "float64" else data
    assert_rounded_from(coefficients(rt, data), cubic_coefficients(exact_in, np.float64))


def test_uneven_padding_as_numpy_pad(rt):
    data = np.random.default_rng(5).random((10, 12, 14, 1)).astype(np.float32)
    pad = ((CUBIC_PAD, 0), (0, 3), (5, CUBIC_PAD))
    got = coefficients(rt, data, pad)
    assert got.shape == (10 + CUBIC_PAD, 12 + 3, 14 + 5 + CUBIC_PAD, 1)
    assert_rounded_from(got, cubic_coefficients(data, np.float64, pad))


def test_interpolates_the_padded_input(rt):
    """Independent of scipy's prefilter: sampling the B-spline with the coefficients at
    integer positions gives the (edge-padded) input back, the defining property."""
    data = np.random.default_rng(7).random((12, 10, 14, 1))
    c = coefficients(rt, data.astype(np.float32)).astype(np.float64)[..., 0]
    k = np.array([1.0, 4.0, 1.0]) / 6.0  # B-spline values at -1, 0, 1
    back = c
    for axis in range(3):
        back = ndimage.correlate1d(back, k, axis=axis, mode="mirror")
    padded = np.pad(data[..., 0], CUBIC_PAD, mode="edge")
    np.testing.assert_allclose(back, padded, atol=8 * EPS32)


def test_checkerboard_reaches_the_gain_bound(rt):
    """`CUBIC_GAIN` (27) is the largest |coefficient| / |input|: reached by an alternating
    volume, never exceeded (the overflow check relies on it)."""
    idx = np.indices((30, 30, 30)).sum(axis=0)
    data = np.where(idx % 2 == 0, 1.0, -1.0)[..., None].astype(np.float32)
    c = coefficients(rt, data)
    assert 0.97 * CUBIC_GAIN <= np.abs(c).max() <= CUBIC_GAIN


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_input_is_reported(rt, bad):
    data = np.random.default_rng(1).random((6, 7, 8, 1)).astype(np.float32)
    data[3, 2, 5] = bad
    _, finite = launch.cubic_coefficients(rt, data)
    assert not finite


def test_float32_overflow_is_reported(rt):
    data = np.full((6, 6, 6, 1), 3e38, np.float32)
    data[::2] = -3e38
    _, finite = launch.cubic_coefficients(rt, data)
    assert not finite
    _, finite = launch.cubic_coefficients(rt, data / 1e3)
    assert finite


@pytest.mark.parametrize(
    "shape, pad",
    [
        # rows of RUN + 50: two z-pass runs, x tiles with a tail of 2
        ((6, 37, PREFILTER_RUN + 50 - 2 * CUBIC_PAD, 1), CUBIC_PAD),
        # a run starting in the input, the second one inside it
        ((4, 20, PREFILTER_RUN + 70, 1), ((0, CUBIC_PAD), (3, 0), (0, 3))),
        ((5, 18, 30, 2), CUBIC_PAD),  # two channels in one run, the lane fallback
        # channels interleaved over two z-pass runs: rows of (x + 2 pad) * nc > RUN values
        ((5, 18, PREFILTER_RUN // 2 + 20 - 2 * CUBIC_PAD, 2), CUBIC_PAD),
        ((4, 6, PREFILTER_RUN // 3 + 9, 3), ((1, 2), (0, 3), (2, 1))),
        ((3, 40, 20, 1), ((0, 0), (0, 0), (2, 2))),  # x lines of 24 (exact initial sum)
    ],
)
def test_runs_tiles_and_fallbacks(rt, shape, pad):
    """The z pass's runs of PREFILTER_RUN columns (boundaries inside the input and in the
    padding), the x pass's transposed 16 x 8 tiles (with partial last tiles) and its
    line fallback (channels, the last rows of a plane, short lines)."""
    data = np.random.default_rng(len(shape) + shape[2]).normal(size=shape).astype(np.float32)
    assert_rounded_from(coefficients(rt, data, pad), cubic_coefficients(data, np.float64, pad))


def test_non_finite_reported_from_the_tiles(rt):
    """A plane of exactly 16 rows: the tiled x pass alone filters it, and must report a
    NaN (and an overflow) in it."""
    data = np.zeros((1, 16, 40, 1), np.float32)
    data[0, 3, 5] = np.nan
    pad = ((0, 0), (0, 0), (CUBIC_PAD, CUBIC_PAD))
    _, finite = launch.cubic_coefficients(rt, data, pad)
    assert not finite
    data[0, 3, 5] = 0
    data[0, 9, 38] = 3e38  # the last tile (a tail of 64 % 8 = 0: full) and its row
    data[0, 10, 38] = -3e38
    _, finite = launch.cubic_coefficients(rt, data, pad)
    assert not finite
    _, finite = launch.cubic_coefficients(rt, data / 1e3, pad)
    assert finite


@pytest.mark.parametrize(
    "shape, pad",
    [
        ((5, 7, 9, 1), CUBIC_PAD),
        # x rows of RUN: one whole z-pass run (with reach, the input columns: a partial one)
        ((18, 21, PREFILTER_RUN - 2 * CUBIC_PAD, 1), CUBIC_PAD),
        # 41 needed rows per plane: two tiles and a 9-row tail; two z-pass runs
        ((6, 37, PREFILTER_RUN + 26, 1), CUBIC_PAD),
        ((5, 18, 30, 2), CUBIC_PAD),  # two channels
        # channels over two z-pass runs of the input's columns
        ((4, 6, PREFILTER_RUN // 3 + 9, 3), CUBIC_PAD),
        ((4, 20, 70, 1), ((0, CUBIC_PAD), (3, 0), (0, 3))),  # pads below the reach
        ((1, 1, 1, 1), CUBIC_PAD),
    ],
)
def test_needed_box_only(rt, shape, pad):
    """With `reach`, the coefficients within `reach` of the input are bitwise those of the
    full prefilter (and within the rounding bound of scipy's); the planes and rows beyond
    it are zero, the rest of the needed rows (the x padding) exact too."""
    data = np.random.default_rng(shape[1]).normal(size=shape).astype(np.float32)
    full = coefficients(rt, data, pad)
    c, finite = launch.cubic_coefficients(rt, data, pad, reach=launch.CUBIC_REACH)
    assert finite
    pads = [(pad, pad)] * 3 if np.ndim(pad) == 0 else pad
    (z0, z1), (y0, y1), (x0, x1) = launch.needed_box(c.shape[:3], pads, launch.CUBIC_REACH)
    for (lo, hi), (plo, _), n, m in zip(
        ((z0, z1), (y0, y1), (x0, x1)), pads, shape[:3], c.shape[:3], strict=True
    ):
        assert (lo, hi) == (max(0, plo - 2), min(m, plo + n + 2))
    assert np.array_equal(c[z0:z1, y0:y1], full[z0:z1, y0:y1])
    exact = cubic_coefficients(data, np.float64, pad)
    assert_rounded_from(c[z0:z1, y0:y1, x0:x1], exact[z0:z1, y0:y1, x0:x1])
    outside = np.ones(c.shape[:3], bool)
    outside[z0:z1, y0:y1] = False
    assert not c[outside].any()


def test_needed_box_reports_non_finite(rt):
    data = np.random.default_rng(3).random((6, 7, 8, 1)).astype(np.float32)
    data[0, 0, 0] = np.nan  # a corner: its lines reach the needed box
    _, finite = launch.cubic_coefficients(rt, data, reach=launch.CUBIC_REACH)
    assert not finite
    with pytest.raises(ValueError, match="reach"):
        launch.cubic_coefficients(rt, data, reach=-1)


@pytest.mark.parametrize("mode", ["nearest", "constant"])
def test_warp_reads_only_the_needed_box(rt, mode, monkeypatch):
    """An identity net on the input's box, onto an output grid 4 voxels wider per side:
    `mode="nearest"` clamps the continuous index to the box edges -1/2 and n - 1/2, whose
    stencils reach index -2 and n + 1 (`CUBIC_REACH`), constant mode samples up to them.
    Against the float64 numpy backend (every coefficient computed): on these aligned grids
    the indices are exact (half-integers), so the difference is the float32 arithmetic:
    the coefficients' rounding (eps32/2 max|c|), the weights' and the three levels of
    4-term sums (a few eps32 each, the weights summing to 1): 8 eps32 max|c| (measured
    2.4e-7, 1/20 of it). With one coefficient ring fewer (reach 1) tap -2 reads 0: errors
    near 1e-2. And bitwise the same output as with every coefficient filtered."""
    from birffd_cl import solve, warp
    from birffd_cl.engine import runners

    shape = (12, 14, 16)
    vol = np.random.default_rng(11).random(shape).astype(np.float32)
    ijk = np.indices((2, 2, 2)).transpose(1, 2, 3, 0).astype(float)
    ffd = solve(ijk * np.array(shape[::-1], float))
    kw = dict(
        order=3,
        mode=mode,
        output_shape=tuple(n + 8 for n in shape),
        output_origin=(-3.5, -3.5, -3.5),
        output_spacing=(1.0, 1.0, 1.0),
        spacing=(1.0, 1.0, 1.0),
        origin=(0.5, 0.5, 0.5),
    )
    ours = warp(vol, ffd, **kw)
    ref = warp(vol.astype(np.float64), ffd, backend="numpy", **kw)
    tol = 8 * EPS32 * np.abs(cubic_coefficients(vol[..., None], np.float64)).max()
    np.testing.assert_allclose(ours, ref, atol=tol, rtol=0)
    assert mode == "constant" or ours.all()  # nearest: every voxel samples the box
    full = runners.OpenCLRunner.cubic_coefficients
    monkeypatch.setattr(
        runners.OpenCLRunner,
        "cubic_coefficients",
        lambda self, source, pad=CUBIC_PAD, reach=None, cache=False: full(self, source, pad),
    )
    assert np.array_equal(warp(vol, ffd, **kw), ours)


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_causal_horizon(rt, axis):
    """The truncated causal initial sum keeps HORIZON = 24 terms (|z|^24 < 2e-14): a line
    (z, y or x; 16 of them, so the x pass's tiles run) that is zero except at its element
    23, the last term kept (the input's index 11 behind 12 voxels of edge padding). scipy
    sums the whole line, so the coefficients agree to the rounding of each value itself,
    the tiny ones near the start included (|c_0| ~ 1.7 |z|^23 ~ 1e-13 max|c|): 0.5 eps32
    |c| + 1e-15 max|c| (the double arithmetic, relative to the local values). One term
    fewer loses the spike's z^23 from c_0, about |c_0| itself."""
    shape = [1, 1, 1]
    shape[axis] = 40
    shape[2 if axis != 2 else 1] = 16
    data = np.zeros(tuple(shape) + (1,), np.float32)
    spike = [slice(None)] * 3
    spike[axis] = 11
    data[tuple(spike)] = 1.0
    pad = [(0, 0)] * 3
    pad[axis] = (CUBIC_PAD, CUBIC_PAD)
    got = coefficients(rt, data, pad).astype(np.float64)
    exact = cubic_coefficients(data, np.float64, pad)
    bound = 0.5 * EPS32 * np.abs(exact) + 1e-15 * np.abs(exact).max()
    excess = np.abs(got - exact) - bound
    assert excess.max() <= 0, f"worst excess {excess.max():.3g}"


def float32_inputs(n=40):
    rng = np.random.default_rng(4)
    idx = np.indices((n, n, n))
    return {
        "uniform noise": rng.random((n, n, n)),
        "smooth": ndimage.gaussian_filter(rng.random((n, n, n)), 4),
        "steps": (idx[0] > n // 2) + 3.0 * (idx[2] > n // 3),
        "checkerboard": np.where(idx.sum(axis=0) % 2, 1.0, -1.0),
        "dynamic range 1e-3..1e3": rng.random((n, n, n)) * 10.0 ** rng.integers(-3, 4, (n,) * 3),
    }


@pytest.mark.parametrize("name", list(float32_inputs(4)))
def test_float32_passes_bound(rt, name):
    """The float32 passes (`float32_passes`, and every pass on a device without fp64):
    within `PREFILTER_FLOAT32_ERROR` (284, derived in its docstring) float32 epsilons of
    max|input| of scipy's float64 coefficients on the needed box; the checkerboard, which
    drives every pass to its gain, reaches a quarter of the bound (measured 75), the others
    2-12 (the double passes: 0.5-8)."""
    data = float32_inputs()[name].astype(np.float32)[..., None]
    c, finite = launch.cubic_coefficients(rt, data, reach=launch.CUBIC_REACH, float32_passes=True)
    assert finite
    exact = cubic_coefficients(data, np.float64)
    box = tuple(slice(CUBIC_PAD - 2, n - CUBIC_PAD + 2) for n in exact.shape[:3])
    err = np.abs(c[box].astype(np.float64) - exact[box]).max() / (EPS32 * np.abs(data).max())
    assert err <= launch.PREFILTER_FLOAT32_ERROR
    if name == "checkerboard":
        assert err >= 0.2 * launch.PREFILTER_FLOAT32_ERROR
    double, _ = launch.cubic_coefficients(rt, data, reach=launch.CUBIC_REACH)
    assert not np.array_equal(c[box], double[box])  # float32 passes indeed


def test_float32_passes_fall_back_to_double_on_overflow(rt):
    """Intermediates of the float32 passes reach 74 max|input|: an alternating volume at
    1e37 overflows them, though its coefficients (27 max|input| at most) fit; the passes
    then run in double and give the double result."""
    idx = np.indices((12, 12, 12)).sum(axis=0)
    data = np.where(idx % 2, 1e37, -1e37)[..., None].astype(np.float32)
    c, finite = launch.cubic_coefficients(rt, data, reach=2, float32_passes=True)
    double, finite64 = launch.cubic_coefficients(rt, data, reach=2)
    assert finite and finite64 and np.array_equal(c, double)
    data[3, 4, 5] = np.nan
    assert not launch.cubic_coefficients(rt, data, reach=2, float32_passes=True)[1]


@pytest.mark.parametrize(
    "shape, reach",
    [
        ((40, 37, 41, 1), None),  # odd rows: the streams' unaligned ends
        ((40, 37, 41, 1), 2),  # the zeroed planes and rows streamed too
        ((20, 30, 28, 2), 2),  # channels: filter_lines' plain stores
        ((6, 20, 990, 1), 2),  # rows of 1014: staged (NT_STAGE_MAX 1024)
        ((6, 20, 1001, 1), 2),  # rows of 1025: too long to stage, plain stores
    ],
)
def test_streamed_stores_change_no_bit(rt, shape, reach, monkeypatch):
    """`PREFILTER_NT_STORES` (streamed output, staged rows) gives bitwise the coefficients
    of the plain stores, which the tests above hold to scipy; the streamed ones to scipy
    too, and a non-finite value in a staged row is reported."""
    real = launch.prefilter_defines
    data = np.random.default_rng(5).standard_normal(shape).astype(np.float32)
    got = {}
    for nt in (0, 1):
        monkeypatch.setattr(
            launch,
            "prefilter_defines",
            lambda *a, nt=nt, **k: {**real(*a, **k), "PREFILTER_NT_STORES": nt},
        )
        c, finite = launch.cubic_coefficients(rt, data, reach=reach)
        assert finite
        got[nt] = c.copy()
    np.testing.assert_array_equal(got[1].view(np.uint32), got[0].view(np.uint32))
    exact = cubic_coefficients(data, np.float64)
    box = tuple(slice(CUBIC_PAD - 2, n - CUBIC_PAD + 2) for n in exact.shape[:3])
    bound = 0.5 * EPS32 * np.abs(exact[box]) + 1e-12 * np.abs(exact).max()
    assert (np.abs(got[1][box] - exact[box]) <= bound).all()
    data[shape[0] // 2, shape[1] // 2, shape[2] - 3] = np.inf
    assert not launch.cubic_coefficients(rt, data, reach=reach)[1]


def test_streaming_from_a_volume_size(rt):
    """Coefficient volumes from `PREFILTER_STREAM_BYTES` are streamed, smaller ones not."""
    n = round((launch.PREFILTER_STREAM_BYTES / 4) ** (1 / 3))
    below, at = (n - 1, n, n, 1), (n + 1, n, n, 1)
    assert 4 * np.prod(below) < launch.PREFILTER_STREAM_BYTES <= 4 * np.prod(at)
    assert launch.prefilter_defines(rt, np.float32, shape=below)["PREFILTER_NT_STORES"] == 0
    assert launch.prefilter_defines(rt, np.float32, shape=at)["PREFILTER_NT_STORES"] == 1


@pytest.mark.parametrize("row", [3, 11])
def test_streamed_overflow_reported_per_tile_half(rt, row, monkeypatch):
    """A coefficient beyond float32 in rows 0-7 or 8-15 of a staged 16-row group only (a
    3e38 spike: the rows within one of it overflow, |c| >= 0.46 * 3 * 3e38) is reported."""
    real = launch.prefilter_defines
    monkeypatch.setattr(
        launch, "prefilter_defines", lambda *a, **k: {**real(*a, **k), "PREFILTER_NT_STORES": 1}
    )
    data = np.zeros((20, 30, 41, 1), np.float32)
    ylo = launch.prefilter_grid(data.shape, CUBIC_PAD, launch.CUBIC_REACH).need[0]
    data[10, ylo + row - CUBIC_PAD, 20] = 3e38
    c, finite = launch.cubic_coefficients(rt, data, reach=launch.CUBIC_REACH)
    assert not finite
    rows = np.nonzero(~np.isfinite(c).all(axis=(0, 2, 3)))[0] - ylo
    assert set(rows) == {row - 1, row, row + 1}
