"""Reliability: faults. A writer killed with SIGKILL leaves the old file or no file, never a
truncated one; stale temporaries are cleaned up by the next write; OpenCL build failures,
missing devices and out-of-resources errors are clear and name `--backend numpy`; two
processes sharing a fresh PoCL cache both succeed."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

import birffd_cl as bf
from birffd_cl import atomic, launch, opencl
from birffd_cl.apps.cli import main

WRITER = """
import sys, numpy as np, birffd_cl as bf
path, seed = sys.argv[1], int(sys.argv[2])
vol = bf.Volume(np.random.default_rng(seed).random((64, 256, 256)).astype(np.float32),
                spacing=(1.0, 1.0, 2.0))
print("go", flush=True)
bf.write_volume(path, vol)
print("done", flush=True)
"""


def volume(seed):
    return bf.Volume(
        np.random.default_rng(seed).random((64, 256, 256)).astype(np.float32),
        spacing=(1.0, 1.0, 2.0),
    )


def temps(directory: Path) -> list[str]:
    return sorted(p.name for p in directory.iterdir() if ".tmp-" in p.name)


def kill_during(argv, delay, wait_for_go=True) -> bool:
    """Start `argv`, SIGKILL it `delay` s after it prints "go" (or starts); True if killed
    before it finished."""
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        if wait_for_go:
            assert proc.stdout.readline().strip() == "go"
        time.sleep(delay)
        alive = proc.poll() is None
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=60)
        return alive
    finally:
        if proc.poll() is None:
            proc.kill()


def assert_old_or_complete_new(target: Path, old: bytes | None, new: np.ndarray):
    if not target.exists():
        assert old is None, "the old file was lost"
        return "absent"
    data = target.read_bytes()
    if old is not None and data == old:
        return "old"
    np.testing.assert_array_equal(bf.read_volume(target).data, new)  # complete, not truncated
    return "new"


@pytest.mark.parametrize(
    "ext,delays",
    [
        ("nii.gz", (0.0, 0.05, 0.2, 0.4)),
        ("tif", (0.02, 0.3)),
        ("npy", (0.0, 0.01, 0.03)),
    ],
)
def test_sigkill_during_write_leaves_old_or_complete_file(tmp_path, ext, delays):
    target = tmp_path / f"vol.{ext}"
    new = volume(1).data
    outcomes, killed_mid_write = [], False
    for n, delay in enumerate(delays):
        if n % 2 == 0:  # an old file to keep ...
            bf.write_volume(target, volume(0))
            old = target.read_bytes()
        else:  # ... or none at all
            for p in tmp_path.iterdir():
                if p.name.startswith("vol."):
                    p.unlink()
            old = None
        before = set(temps(tmp_path))
        kill_during([sys.executable, "-c", WRITER, str(target), "1"], delay)
        outcomes.append(assert_old_or_complete_new(target, old, new))
        killed_mid_write |= bool(set(temps(tmp_path)) - before)
        if ext == "npy" and target.exists():  # the array and its sidecar stay a pair
            assert Path(str(target) + ".json").exists()
    if ext != "npy":
        assert killed_mid_write, f"no kill landed inside a write: {outcomes}"
    # Temporaries of killed writers: older than STALE_TEMP_SECONDS they go with the next
    # successful write; a fresh one (a writer that may still be running) stays.
    left = temps(tmp_path)
    past = time.time() - atomic.STALE_TEMP_SECONDS - 60
    for name in left:
        os.utime(tmp_path / name, (past, past))
    fresh = tmp_path / f".vol.tmp-0123abcd.{ext}"
    fresh.write_bytes(b"in progress")
    stranger = tmp_path / f".other.tmp-0123abcd.{ext}"
    stranger.write_bytes(b"not ours")
    os.utime(stranger, (past, past))
    bf.write_volume(target, volume(2))
    assert temps(tmp_path) == sorted([fresh.name, stranger.name])
    np.testing.assert_array_equal(bf.read_volume(target).data, volume(2).data)


def test_sigkill_during_birffd_warp(tmp_path):
    """`birffd warp` killed at several moments of a run (timed from a complete run)."""
    src = tmp_path / "in.npy"
    data = np.random.default_rng(5).random((32, 64, 64)).astype(np.float32)
    bf.write_volume(src, bf.Volume(data))
    out = tmp_path / "out.nii.gz"
    argv = [
        sys.executable,
        "-m",
        "birffd_cl",
        "warp",
        str(src),
        str(out),
        "-l",
        "figure2",
        "--output-shape",
        "96,160,160",
        "-q",
    ]
    t0 = time.perf_counter()
    assert subprocess.run(argv, timeout=300).returncode == 0
    full = time.perf_counter() - t0
    expected = bf.read_volume(out).data
    bf.write_volume(out, bf.Volume(np.zeros((2, 2, 2), np.float32)))
    old = out.read_bytes()
    outcomes = []
    for fraction in (0.5, 0.7, 0.8, 0.9):
        kill_during(argv, fraction * full, wait_for_go=False)
        outcomes.append(assert_old_or_complete_new(out, old, expected))
        if outcomes[-1] == "new":
            out.write_bytes(old)
    assert "absent" not in outcomes
    assert subprocess.run(argv, timeout=300).returncode == 0  # a rerun completes
    np.testing.assert_array_equal(bf.read_volume(out).data, expected)


def test_remove_stale_temps_only_touches_its_targets_siblings(tmp_path):
    target = tmp_path / "a.nii.gz"
    past = time.time() - 2 * atomic.STALE_TEMP_SECONDS
    names = {
        ".a.tmp-deadbeef.nii.gz": True,
        ".a.tmp-0000000.nii.gz": False,
        ".a.tmp-deadbeef.nii": False,
        ".ab.tmp-deadbeef.nii.gz": False,
        "a.tmp-deadbeef.nii.gz": False,
    }
    for name in names:
        (tmp_path / name).write_bytes(b"x")
        os.utime(tmp_path / name, (past, past))
    (tmp_path / ".a.tmp-cafecafe.nii.gz").mkdir()  # a directory is not a file temporary
    os.utime(tmp_path / ".a.tmp-cafecafe.nii.gz", (past, past))
    removed = atomic.remove_stale_temps(target)
    assert [p.name for p in removed] == [".a.tmp-deadbeef.nii.gz"]
    for name, gone in names.items():
        assert (tmp_path / name).exists() != gone
    # Slice-pattern writes clean up their temporary directories the same way.
    old_dir = tmp_path / ".slices.tmp-0badf00d"
    old_dir.mkdir()
    (old_dir / "000.png").write_bytes(b"x")
    os.utime(old_dir, (past, past))
    bf.write_volume(tmp_path / "slices" / "%03d.png", bf.Volume(np.zeros((2, 3, 4), np.uint8)))
    assert not old_dir.exists() and (tmp_path / "slices" / "001.png").exists()


# ------------------------------------------------------------------------------ OpenCL faults


@pytest.fixture
def small_input(tmp_path):
    data = np.random.default_rng(0).random((6, 7, 8)).astype(np.float32)
    path = tmp_path / "in.npy"
    bf.write_volume(path, bf.Volume(data))
    return path


def one_line_exit_2(capsys, *argv):
    rc = main([str(a) for a in argv])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "Traceback" not in err, err
    return err


def test_build_failure_through_the_cli(monkeypatch, capsys, tmp_path, small_input):
    rt = opencl.get_runtime()
    real = opencl.kernel_source
    monkeypatch.setattr(
        opencl,
        "kernel_source",
        lambda name: "this is not OpenCL C;" if name == "warp.cl" else real(name),
    )
    monkeypatch.setattr(rt, "_programs", {})
    monkeypatch.setattr(rt, "_local", threading.local())
    out = tmp_path / "out.nii.gz"
    err = one_line_exit_2(capsys, "warp", small_input, out, "-l", "figure2")
    assert "OpenCL build of warp failed" in err and "--backend numpy is the fallback" in err
    assert not out.exists()
    assert (
        main(["warp", str(small_input), str(out), "-l", "figure2", "--backend", "numpy", "-q"]) == 0
    )
    assert out.exists()


def _raise(exc):
    def fail(*args, **kwargs):
        raise exc

    return fail


@pytest.mark.parametrize("error", ["MemoryError", "OUT_OF_RESOURCES"])
def test_out_of_resources_during_enqueue(monkeypatch, capsys, tmp_path, small_input, error):
    import pyopencl as cl

    if error == "MemoryError":
        exc = cl.MemoryError("clEnqueueNDRangeKernel failed: MEM_OBJECT_ALLOCATION_FAILURE")
    else:
        exc = cl.RuntimeError(
            cl._cl._ErrorRecord(
                "clEnqueueNDRangeKernel failed: OUT_OF_RESOURCES", -5, "clEnqueueNDRangeKernel"
            )
        )
    monkeypatch.setattr(launch, "launch_warp", _raise(exc))
    monkeypatch.setattr(launch, "launch_jacobian", _raise(exc))
    vol = bf.read_volume(small_input)
    ffd = bf.load_lattice(bf.lattice.example_path("figure2"))
    with pytest.raises(opencl.OpenCLRuntimeError) as info:
        bf.warp_volume(vol, ffd)
    text = str(info.value)
    assert "OpenCL failed on" in text and "warping output planes" in text
    assert "MEM_OBJECT_ALLOCATION_FAILURE" in text or "OUT_OF_RESOURCES" in text
    assert "smaller memory limit" in text and "backend='numpy'" in text
    with pytest.raises(opencl.OpenCLRuntimeError, match="Jacobian"):
        bf.jacobian_map(vol.data, ffd)
    out = tmp_path / "out.nii.gz"
    err = one_line_exit_2(capsys, "warp", small_input, out, "-l", "figure2")
    assert "--backend numpy is the fallback" in err and not out.exists()
    assert np.all(np.isfinite(bf.warp_volume(vol, ffd, backend="numpy").data))


def _env(**extra):
    env = {
        k: v
        for k, v in os.environ.items()
        if k not in ("POCL_CACHE_DIR", "PYOPENCL_CTX", "BIRFFD_DEVICE")
    }
    env.update(extra)
    return env


def test_no_opencl_device_cli_subprocess(tmp_path, small_input):
    argv = [
        sys.executable,
        "-m",
        "birffd_cl",
        "warp",
        str(small_input),
        str(tmp_path / "out.npy"),
        "-l",
        "figure2",
    ]
    proc = subprocess.run(
        argv, capture_output=True, text=True, timeout=300, env=_env(POCL_DEVICES="nosuch")
    )
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1, proc.stderr
    assert "no OpenCL device" in proc.stderr and "--backend numpy is the fallback" in proc.stderr
    assert not (tmp_path / "out.npy").exists()
    proc = subprocess.run(
        argv + ["--backend", "numpy", "-q"],
        capture_output=True,
        text=True,
        timeout=300,
        env=_env(POCL_DEVICES="nosuch"),
    )
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "out.npy").exists()


CONCURRENT = """
import sys, numpy as np, birffd_cl as bf
vol = bf.read_volume(sys.argv[1])
ffd = bf.load_lattice(bf.lattice.example_path("figure3"))
for order in (0, 1, 3):
    out = bf.warp_volume(vol, ffd, order=order, mass_preserving=order == 1)
    np.save(sys.argv[2] + f"_{order}.npy", out.data)
"""


def test_two_processes_share_a_fresh_pocl_cache(tmp_path, small_input):
    cache = tmp_path / "pocl-cache"
    env = _env(POCL_CACHE_DIR=str(cache))
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", CONCURRENT, str(small_input), str(tmp_path / f"p{n}")],
            env=env,
            stderr=subprocess.PIPE,
            text=True,
        )
        for n in range(2)
    ]
    errors = [p.communicate(timeout=300)[1] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], errors
    assert cache.is_dir() and any(cache.rglob("*"))
    vol = bf.read_volume(small_input)
    ffd = bf.load_lattice(bf.lattice.example_path("figure3"))
    for order in (0, 1, 3):
        mine = bf.warp_volume(vol, ffd, order=order, mass_preserving=order == 1).data
        for n in range(2):
            np.testing.assert_array_equal(np.load(tmp_path / f"p{n}_{order}.npy"), mine)
