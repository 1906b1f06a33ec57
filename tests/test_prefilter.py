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
from birffd_cl.engine.launch import CUBIC_PAD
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
        ((6, 37, 90, 1), CUBIC_PAD),  # rows of 114: two z-pass runs, tiles with a tail of 2
        ((4, 20, 70, 1), ((0, CUBIC_PAD), (3, 0), (0, 3))),  # a run starting in the input
        ((5, 18, 30, 2), CUBIC_PAD),  # two channels: interleaved runs, the lane fallback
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
