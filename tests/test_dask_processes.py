"""`warp_zarr` on a real `dask scheduler` with `dask worker` processes (started here, on
loopback, torn down after): workers reused by a rerun with `--force` (the output's shape
changes), two warps at once, a worker that joins mid-run, and `resume` after a worker is
killed. Every output is bitwise equal to `warp()` of the same volume."""

from __future__ import annotations

import os
import signal
import threading
import time

import numpy as np
import pytest
import zarr

from birffd_cl import load_lattice, warp
from birffd_cl.apps.cli import main
from birffd_cl.apps.distributed import DONE_DIR, WarpZarrError, done_blocks, warp_zarr
from birffd_cl.bench.cluster import process_cluster
from birffd_cl.core.lattice import example_path
from tests.test_distributed import placed, write_input

RUN_TIMEOUT = 120.0


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """One scheduler (a task whose worker dies is failed at once: allowed-failures 0) and
    `dask worker --nworkers 2`, kept for the whole module as a long-lived cluster is."""
    env = {"DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES": "0"}
    with process_cluster(tmp_path_factory.mktemp("cluster"), 2, env) as (cl, client):
        yield cl, client


@pytest.fixture(scope="module")
def volume(tmp_path_factory):
    """A 32³ input on figure 3's box, stored as Zarr with its geometry."""
    path = tmp_path_factory.mktemp("input") / "in.zarr"
    ffd, vol, sp, org = placed("figure3", (32, 32, 32), seed=7)
    write_input(path, vol, sp, org, chunks=16)
    return path, vol, sp, org


def reference(vol, sp, org, lattice, **kw):
    return warp(vol, load_lattice(example_path(lattice)), spacing=sp, origin=org, **kw)


def read(path):
    return zarr.open_array(str(path), mode="r")[...]


def in_thread(fn, **kw):
    """Run `fn(**kw)` in a thread; returns `(thread, result dict)`."""
    result = {}

    def run():
        try:
            result["value"] = fn(**kw)
        except BaseException as exc:  # handed to the test
            result["error"] = exc

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread, result


def wait_for(predicate, timeout=RUN_TIMEOUT, what="condition"):
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise TimeoutError(f"{what} not reached in {timeout} s")
        time.sleep(0.01)


def worker_pids(client) -> dict:
    return client.run(os.getpid)


def test_rerun_with_force_on_the_same_workers(cluster, volume, tmp_path):
    """The issue's reproduction: `birffd warp --scheduler ADDRESS` once, then `--force`
    with another lattice and output shape, on the same long-lived workers."""
    cl, client = cluster
    path, vol, sp, org = volume
    out = tmp_path / "out.zarr"
    pids = set(worker_pids(client).values())
    runs = (("figure3", (32, 32, 32), []), ("figure2", (30, 36, 26), ["--force"]))
    for lattice, shape, extra in runs:
        args = ["warp", str(path), str(out), "-l", str(example_path(lattice))]
        args += ["--scheduler", cl.address, "--chunks", "12", "-q"]
        args += ["--output-shape", ",".join(map(str, shape)), *extra]
        assert main(args) == 0
        np.testing.assert_array_equal(
            read(out), reference(vol, sp, org, lattice, output_shape=shape)
        )
    assert set(worker_pids(client).values()) == pids  # the very same worker processes
    # and back to a bigger shape with other chunks (blocks that straddle the old edges)
    summary = warp_zarr(
        path, out, load_lattice(example_path("figure3")), chunks=(7, 9, 11),
        scheduler=cl.address, overwrite=True, output_shape=(34, 33, 35), order=0,
    )  # fmt: skip
    assert summary["computed"] == summary["blocks"] and len(summary["workers"]) == 2
    ref = reference(vol, sp, org, "figure3", output_shape=(34, 33, 35), order=0)
    np.testing.assert_array_equal(read(out), ref)


def test_two_warps_at_once(cluster, volume, tmp_path):
    cl, client = cluster
    path, vol, sp, org = volume
    jobs = {
        "a": dict(lattice="figure3", output_shape=(32, 32, 32), order=1, chunks=8),
        "b": dict(lattice="figure2", output_shape=(28, 30, 34), order=3, chunks=(10, 16, 12)),
    }
    running = {
        k: in_thread(
            warp_zarr,
            input_path=path,
            output_path=tmp_path / f"{k}.zarr",
            ffd=load_lattice(example_path(j["lattice"])),
            chunks=j["chunks"],
            scheduler=client if k == "a" else cl.address,  # this client, and a second one
            order=j["order"],
            output_shape=j["output_shape"],
        )
        for k, j in jobs.items()
    }
    for k, (thread, result) in running.items():
        thread.join(RUN_TIMEOUT)
        assert not thread.is_alive(), f"warp {k} did not finish"
        assert "error" not in result, result.get("error")
        j = jobs[k]
        ref = reference(
            vol, sp, org, j["lattice"], output_shape=j["output_shape"], order=j["order"]
        )
        np.testing.assert_array_equal(read(tmp_path / f"{k}.zarr"), ref)


def test_worker_joins_mid_run(cluster, volume, tmp_path):
    """The two workers are paused after a few blocks, a third `dask worker` joins, then they
    go on: the newcomer computes blocks of the run that was under way."""
    cl, client = cluster
    path, vol, sp, org = volume
    out = tmp_path / "out.zarr"
    old = list(worker_pids(client).values())
    thread, result = in_thread(
        warp_zarr,
        input_path=path,
        output_path=out,
        ffd=load_lattice(example_path("figure3")),
        chunks=6,
        scheduler=client,
    )
    late = None
    try:
        wait_for(lambda: len(done_blocks(out)) >= 4 or not thread.is_alive(), what="4 blocks")
        assert thread.is_alive(), result
        for pid in old:
            os.kill(pid, signal.SIGSTOP)
        late = cl.start_workers(1, name="late")
        cl.wait_workers(client, 3)
    finally:
        for pid in old:
            os.kill(pid, signal.SIGCONT)
    try:
        thread.join(RUN_TIMEOUT)
        assert not thread.is_alive() and "error" not in result, result
        summary = result["value"]
        new = set(worker_pids(client).values()) - set(old)
        assert new and new <= set(summary["workers"]), (new, summary["workers"])
        assert summary["computed"] == summary["blocks"] == 216
        np.testing.assert_array_equal(read(out), reference(vol, sp, org, "figure3"))
    finally:
        os.killpg(late.pid, signal.SIGTERM)
        late.wait(30)
        wait_for(lambda: len(client.scheduler_info(n_workers=-1)["workers"]) == 2, 30, "leave")


def test_resume_after_a_worker_is_killed(cluster, volume, tmp_path):
    """SIGKILL of a worker process fails its task (allowed-failures 0): the run stops with
    a clear error naming `--resume`; the resumed run redoes only unrecorded blocks."""
    cl, client = cluster
    path, vol, sp, org = volume
    out = tmp_path / "out.zarr"
    ffd = load_lattice(example_path("figure3"))
    victim = next(iter(worker_pids(client).values()))
    thread, result = in_thread(
        warp_zarr, input_path=path, output_path=out, ffd=ffd, chunks=6, scheduler=client
    )
    # Stopped at the run's first block, the victim holds its queued blocks (a stopped worker
    # answers no steal request), so the run cannot finish before the kill, however loaded.
    wait_for(lambda: len(done_blocks(out)) >= 1 or not thread.is_alive(), what="a block")
    os.kill(victim, signal.SIGSTOP)
    try:
        wait_for(lambda: len(done_blocks(out)) >= 10 or not thread.is_alive(), what="10 blocks")
    finally:  # never leave a stopped worker in the module's cluster
        os.kill(victim, signal.SIGKILL)
    thread.join(RUN_TIMEOUT)
    assert not thread.is_alive()
    assert isinstance(result.get("error"), WarpZarrError), result
    assert "resume" in str(result["error"])
    written = done_blocks(out)
    assert 10 <= len(written) < 216
    cl.wait_workers(client, 2)  # the nanny restarted the killed worker
    assert victim not in worker_pids(client).values()
    summary = warp_zarr(path, out, ffd, chunks=6, scheduler=cl.address, resume=True)
    assert summary["skipped"] >= len(written)
    assert summary["computed"] + summary["skipped"] == summary["blocks"] == 216
    assert len(done_blocks(out)) == 216 and (out / DONE_DIR).is_dir()
    np.testing.assert_array_equal(read(out), reference(vol, sp, org, "figure3"))


def test_a_task_of_a_replaced_output_refuses_to_write(volume, tmp_path):
    """A task still in flight from an earlier run (same path, same shape and chunks) finds
    another run's token in the output and refuses, instead of writing a stale block."""
    from birffd_cl.apps.dask_plan import _make_settings
    from birffd_cl.apps.dask_store import OutputReplacedError, prepare_output

    path, vol, sp, org = volume
    settings = _make_settings(
        vol.shape, vol.dtype, load_lattice(example_path("figure3")), order=1,
        mode="constant", cval=0.0, spacing=sp, origin=org, output_shape=None,
        output_spacing=None, output_origin=None, like=None, output_dtype=None,
        backend="opencl", device=None,
    )  # fmt: skip
    out = tmp_path / "out.zarr"
    first, _ = prepare_output(settings, path, out, (8, 8, 8), resume=False, overwrite=False)
    assert first.open().shape == (32, 32, 32)
    second, _ = prepare_output(settings, path, out, (8, 8, 8), resume=False, overwrite=True)
    assert second.open().shape == (32, 32, 32) and second.run != first.run
    with pytest.raises(OutputReplacedError, match="replaced"):
        first.open()
    resumed, done = prepare_output(settings, path, out, (8, 8, 8), resume=True, overwrite=False)
    assert resumed == second and done == set()
