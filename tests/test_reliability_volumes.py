"""Reliability: hostile volume contents and shapes, memory refusals, determinism.

NaN / inf policy (docs/reliability.md): order 0 gives a non-finite output voxel exactly
where its nearest input voxel is non-finite; order 1 where one of the 2x2x2 taps it reads
is (a tap of weight 0 included, as 0 * NaN is NaN), so non-finite regions grow by at most
one voxel; order 3 refuses non-finite input (the prefilter would spread it along whole
lines). Integer outputs turn NaN into 0 and saturate inf.
"""

from __future__ import annotations

import subprocess
import sys
import time

import numpy as np
import pytest
from nets import fig3

import birffd_cl as bf
from birffd_cl import closed_form, memory
from birffd_cl.core.grid import Grid, output_grid

BACKENDS = ("opencl", "numpy")
SHAPE = (12, 13, 14)


def box_net(shape=SHAPE):
    """Figure 3's net squeezed onto the input box [-0.5, n - 0.5]: a real (1,1,2) bend."""
    cp = fig3()
    lo, hi = cp.reshape(8, 3).min(0), cp.reshape(8, 3).max(0)
    n = np.array(shape[::-1], float)
    return bf.solve((cp - lo) / (hi - lo) * n - 0.5)


def preimage_index(ffd, in_shape, out_grid: Grid) -> np.ndarray:
    """Continuous input index (x, y, z) of every output voxel centre, float64: (z, y, x, 3)."""
    pts = out_grid.world_points().reshape(-1, 3)
    stu = closed_form.inverse_map(ffd.inverse_coefficients(), pts)
    n = np.array(in_shape[::-1], float)
    return (stu * n - 0.5).reshape(out_grid.shape + (3,))


def poisoned(rng):
    data = rng.random(SHAPE).astype(np.float32)
    bad = [(3, 4, 5), (3, 4, 6), (8, 2, 11), (0, 0, 0), (11, 12, 13), (6, 7, 1)]
    values = [np.nan, np.nan, np.inf, -np.inf, np.nan, np.inf]
    for idx, v in zip(bad, values, strict=True):
        data[idx] = v
    clean = data.copy()
    clean[~np.isfinite(clean)] = 0.0
    return data, clean, np.array([b[::-1] for b in bad], float)  # bad as (x, y, z)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("order", [0, 1])
@pytest.mark.parametrize("mode", ["constant", "nearest"])
def test_non_finite_voxels_reach_only_the_voxels_that_sample_them(backend, order, mode):
    data, clean, bad_xyz = poisoned(np.random.default_rng(order))
    ffd = box_net()
    kw = dict(order=order, mode=mode, backend=backend, output_shape=(15, 14, 13))
    out = bf.warp(data, ffd, **kw)
    ref = bf.warp(clean, ffd, **kw)
    assert np.all(np.isfinite(ref))
    changed = ~(out == ref)
    assert changed.any(), "the poisoned voxels were never sampled: weak test"
    grid = output_grid(ffd, Grid(SHAPE), output_shape=(15, 14, 13))
    top = np.array(SHAPE[::-1]) - 0.5
    raw = preimage_index(ffd, SHAPE, grid)
    inside = np.all((raw >= -0.5) & (raw <= top), axis=-1)
    f = np.clip(raw, 0, top - 0.5)  # clamped to the cube, then stencils clamp to the volume
    reach = 0.5 if order == 0 else 1.0
    dist = np.abs(f[changed][:, None, :] - bad_xyz[None, :, :]).max(axis=-1).min(axis=-1)
    assert dist.max() <= reach + 1e-3, "a non-finite value travelled beyond its stencil"
    assert np.all(~np.isfinite(out[changed]))  # changed voxels are exactly the non-finite ones
    if order == 0:  # and every voxel whose nearest input voxel is non-finite is non-finite
        near = np.abs(f[..., None, :] - bad_xyz).max(axis=-1).min(axis=-1) < 0.5 - 1e-3
        sampled = near & (inside | (mode == "nearest"))
        assert sampled.any() and np.all(changed[sampled])


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("dtype", [np.uint8, np.int16])
def test_non_finite_input_to_integer_output(backend, dtype):
    """NaN -> 0, +inf -> the type's max, -inf -> its min (int16 tells -inf from NaN), finite
    values rounded half to even and saturated: against the float result of the same warp,
    converted here by that rule."""
    data, _, _ = poisoned(np.random.default_rng(2))
    data *= 100
    data[3, 4, 8] = -np.inf  # a -inf tap next to no NaN, so some output voxel reads only it
    data[5:7, 5:7, 5:7], data[8:10, 8:10, 8:10] = 1e6, -1e6  # finite, saturating both ways
    kw = dict(order=1, backend=backend, output_shape=(15, 14, 13))
    out = bf.warp(data, box_net(), output_dtype=dtype, **kw)
    assert out.dtype == dtype
    values = bf.warp(data, box_net(), output_dtype=np.float64, **kw)
    info = np.iinfo(dtype)
    nan, pos, neg = np.isnan(values), values == np.inf, values == -np.inf
    assert nan.any() and pos.any() and neg.any(), "the test must reach every case"
    assert np.all(out[nan] == 0) and np.all(out[pos] == info.max) and np.all(out[neg] == info.min)
    finite = np.isfinite(values)
    want = np.clip(np.rint(values[finite]), info.min, info.max)
    np.testing.assert_array_equal(out[finite], want.astype(dtype))
    assert (out[finite] == info.max).any() and (out[finite] == info.min).any()


@pytest.mark.parametrize("backend", BACKENDS)
def test_order3_refuses_non_finite_input(backend):
    data, clean, _ = poisoned(np.random.default_rng(3))
    with pytest.raises(ValueError, match="order=3 needs finite input.*6 voxel"):
        bf.warp(data, box_net(), order=3, backend=backend)
    assert np.all(np.isfinite(bf.warp(clean, box_net(), order=3, backend=backend)))


def test_order3_float32_overflow_is_refused():
    a = np.full((6, 6, 6), 3e38, np.float32)
    a[::2] = -3e38  # alternating: the B-spline coefficients exceed float32
    ffd = bf.BirationalFFD.identity(([-0.5] * 3, [5.5] * 3))
    with pytest.raises(ValueError, match="overflow float32"):
        bf.warp(a, ffd, order=3)
    np.testing.assert_array_equal(bf.warp(a, ffd, order=3, backend="numpy"), a)


@pytest.mark.parametrize("shape", [(1, 1, 1), (1, 5, 7), (6, 1, 1), (1, 1, 9), (3, 1, 4)])
@pytest.mark.parametrize("backend", BACKENDS)
def test_thin_and_single_voxel_volumes(shape, backend):
    data = np.random.default_rng(4).random(shape).astype(np.float32)
    ffd = bf.BirationalFFD.identity(([-0.5] * 3, [n - 0.5 for n in shape[::-1]]))
    for order in (0, 1):
        np.testing.assert_array_equal(bf.warp(data, ffd, order=order, backend=backend), data)
    np.testing.assert_allclose(bf.warp(data, ffd, order=3, backend=backend), data, atol=1e-6)
    bent = box_net(shape)
    for order in (0, 1, 3):
        out = bf.warp(data, bent, order=order, backend=backend, output_shape=(3, 4, 5))
        assert out.shape == (3, 4, 5) and np.all(np.isfinite(out))
        assert out.min() >= -0.5 and out.max() <= 1.5


@pytest.mark.parametrize("shape", [(0, 3, 3), (3, 0, 3), (3, 3, 0), (0, 0, 0)])
def test_empty_volumes_are_clear_errors(tmp_path, shape):
    ffd = bf.BirationalFFD.identity(([-0.5] * 3, [2.5] * 3))
    with pytest.raises(ValueError, match="empty"):
        bf.warp(np.zeros(shape, np.float32), ffd)
    with pytest.raises(bf.VolumeFileError, match="empty volume"):
        bf.write_volume(tmp_path / "e.nii.gz", bf.Volume(np.zeros(shape, np.float32)))
    np.save(tmp_path / "e.npy", np.zeros(shape, np.float32))
    with pytest.raises(bf.VolumeFileError, match="no voxels"):
        bf.read_volume(tmp_path / "e.npy")
    with pytest.raises(ValueError, match="must be"):
        bf.warp(np.zeros((3, 3), np.float32), ffd)


@pytest.mark.parametrize("backend", BACKENDS)
def test_huge_output_fails_fast_before_allocating(backend):
    data = np.zeros((4, 4, 4), np.float32)
    ffd = bf.BirationalFFD.identity(([-0.5] * 3, [3.5] * 3))
    t0 = time.perf_counter()
    with pytest.raises(MemoryError, match=r"\(100000, 100000, 100000\) float32 needs 3.55 PiB"):
        bf.warp(data, ffd, output_shape=(100000, 100000, 100000), backend=backend)
    with pytest.raises(MemoryError, match="memory available"):
        bf.jacobian_map(data, ffd, output_shape=(100000, 100000, 100000), backend=backend)
    with pytest.raises(MemoryError, match="memory available"):  # default grid at tiny spacing
        bf.warp(data, ffd, output_spacing=1e-5, backend=backend)
    assert time.perf_counter() - t0 < 5


def test_output_checked_against_available_memory(monkeypatch):
    """With 1 MiB "available", a 2 MiB output is refused before allocation; writing into a
    caller's `out=` needs no allocation and goes through; cubic counts its coefficients."""
    data = np.random.default_rng(0).random((8, 8, 8)).astype(np.float32)
    ffd = bf.BirationalFFD.identity(([-0.5] * 3, [7.5] * 3))
    monkeypatch.setattr(memory, "available_memory", lambda: 1 << 20)
    with pytest.raises(MemoryError, match="output array"):
        bf.warp(data, ffd, output_shape=(8, 256, 256))
    out = np.empty((8, 256, 256), np.float32)
    assert bf.warp(data, ffd, output_shape=(8, 256, 256), out=out) is out
    big = np.zeros((40, 40, 40), np.float32)
    with pytest.raises(MemoryError, match="cubic B-spline coefficients"):
        bf.warp(big, ffd, order=3, output_shape=(2, 2, 2))
    monkeypatch.setattr(memory, "available_memory", lambda: None)  # unknown: no refusal
    assert bf.warp(data, ffd, output_shape=(8, 64, 64)).shape == (8, 64, 64)


def test_cli_huge_output_is_one_line_exit_2(tmp_path, capsys):
    from birffd_cl.apps.cli import main

    bf.write_volume(tmp_path / "in.npy", bf.Volume(np.zeros((4, 4, 4), np.float32)))
    rc = main(
        [
            "warp",
            str(tmp_path / "in.npy"),
            str(tmp_path / "out.nii.gz"),
            "-l",
            "figure2",
            "--output-shape",
            "100000,100000,100000",
        ]
    )
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "out of memory" in err and "--output-shape" in err
    assert not (tmp_path / "out.nii.gz").exists()


# ------------------------------------------------------------------------------ determinism


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("order", [0, 1, 3])
def test_bitwise_identical_across_runs_and_slab_sizes(backend, order):
    data = np.random.default_rng(order).random(SHAPE).astype(np.float32)
    ffd = box_net()
    for mode in ("constant", "nearest"):
        kw = dict(order=order, mode=mode, backend=backend, output_shape=(17, 15, 16))
        ref = bf.warp(data, ffd, **kw)
        assert bf.warp(data, ffd, **kw).tobytes() == ref.tobytes()
        for depth in (1, 2, 5, 16):
            assert bf.warp(data, ffd, slab_depth=depth, **kw).tobytes() == ref.tobytes()
        assert bf.warp(data, ffd, memory_limit=1 << 20, **kw).tobytes() == ref.tobytes()


def test_bitwise_identical_in_a_fresh_process(tmp_path):
    """A new process (new OpenCL context, kernels from the PoCL cache) gives the same bits."""
    data = np.random.default_rng(9).random(SHAPE).astype(np.float32)
    np.save(tmp_path / "in.npy", data)
    code = (
        "import sys, hashlib, numpy as np, birffd_cl as bf\n"
        "sys.path.insert(0, sys.argv[2])\n"
        "from test_reliability_volumes import box_net\n"
        "d = np.load(sys.argv[1])\n"
        "for order in (0, 1, 3):\n"
        "    out = bf.warp(d, box_net(), order=order, output_shape=(9, 10, 11))\n"
        "    print(hashlib.sha256(out.tobytes()).hexdigest())\n"
    )
    here = str(__import__("pathlib").Path(__file__).parent)
    proc = subprocess.run(
        [sys.executable, "-c", code, str(tmp_path / "in.npy"), here],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    import hashlib

    mine = [
        hashlib.sha256(
            bf.warp(data, box_net(), order=o, output_shape=(9, 10, 11)).tobytes()
        ).hexdigest()
        for o in (0, 1, 3)
    ]
    assert proc.stdout.split() == mine
