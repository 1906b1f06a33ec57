"""An animation's render table on a real Dask cluster (a `dask scheduler` and `dask worker`
processes started here, and a LocalCluster of processes): frames bitwise those of the
serial run, one task per frame on the workers, resumable, and an unreachable scheduler
stopping the batch before anything is written."""

from __future__ import annotations

import json
import socket

import dask
import numpy as np
import pytest
from distributed import get_task_stream

import birffd_cl as b
from birffd_cl.apps.batch import BatchFileError, RenderClusterError, run_batch
from birffd_cl.apps.cli import main
from birffd_cl.bench.cluster import process_cluster
from birffd_cl.io.image import read_image
from tests.test_batch import write_jobs
from tests.test_batch_render import animation, check_video, scene  # noqa: F401 - the fixture

FRAMES = 3
RENDER = {
    "size": [48, 40],
    "transfer": "magma",
    "camera": {"orbit": {"start": 0, "end": 90}, "elevation": 20},
    "net": True,
    "video": False,
}


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """`dask scheduler` and `dask worker --nworkers 2`, as a user runs them."""
    with process_cluster(tmp_path_factory.mktemp("cluster"), 2) as (cl, client):
        yield cl, client


def images(root, pattern, frames=FRAMES):
    return [read_image(root / (pattern % n)) for n in range(frames)]


def test_cluster_frames_equal_serial(scene, cluster):  # noqa: F811
    """Frames (and warped volumes) written by the workers are bitwise the serial run's;
    the scheduler is not in the digest, so the cluster's frames resume a serial run."""
    root, vol, _ = scene
    cl, client = cluster
    serial = animation({**RENDER, "images": "serial/%02d.exr"}, output="sv/%d.npy")
    here = run_batch(write_jobs(root, serial), quiet=True)
    assert len(here.ok) == FRAMES
    render = {**RENDER, "images": "dask/%02d.exr", "scheduler": cl.address}
    doc = animation(render, output="dv/%d.npy")
    with get_task_stream(client) as stream:
        summary = run_batch(write_jobs(root, doc, "dask.json"), quiet=True)
    assert summary.failed == [] and len(summary.ok) == FRAMES
    assert summary.voxels == here.voxels > 0  # the workers' warps are counted
    tasks = [t for t in stream.data if "birffd-frame" in t["key"]]
    assert len(tasks) == FRAMES  # one task per frame, run on the cluster's workers
    workers = set(client.scheduler_info()["workers"])
    assert {t["worker"] for t in tasks} <= workers
    for got, want in zip(
        images(root, "dask/%02d.exr"), images(root, "serial/%02d.exr"), strict=True
    ):
        np.testing.assert_array_equal(got, want)
    assert len({a.tobytes() for a in images(root, "dask/%02d.exr")}) == FRAMES  # all differ
    for n in range(FRAMES):
        np.testing.assert_array_equal(
            b.read_volume(root / f"dv/{n}.npy").data, b.read_volume(root / f"sv/{n}.npy").data
        )
    # the same outputs, serially: nothing to redo (where frames ran is not in the digest)
    del doc["animation"]["render"]["scheduler"]
    again = run_batch(write_jobs(root, doc, "dask.json"), quiet=True)
    assert again.ok == [] and len(again.skipped) == FRAMES


def test_cluster_frames_make_the_video(scene, cluster):  # noqa: F811
    """Frames rendered by the workers are assembled here into the MP4, as test_mp4's."""
    root, _, _ = scene
    cl, _ = cluster
    render = {"size": [63, 47], "transfer": "magma", "scheduler": cl.address}
    check_video(root, write_jobs(root, animation(render, name="spin"), "video.json"))


def test_cluster_resumes_a_partial_run(scene, cluster):  # noqa: F811
    """A frame that fails on its worker leaves the others recorded; the rerun on the
    cluster renders only that frame, then a deleted one; a changed option redoes all."""
    root, _, _ = scene
    cl, _ = cluster
    render = {**RENDER, "images": "f/%02d.exr", "scheduler": cl.address}
    jobs = write_jobs(root, animation(render))
    (root / "f/01.exr").mkdir(parents=True)  # the worker cannot rename its image there
    first = run_batch(jobs, quiet=True)
    assert sorted(first.ok) == ["animation frame 0 (t=0)", "animation frame 2 (t=1)"]
    assert [name for name, _ in first.failed] == ["animation frame 1 (t=0.5)"]
    assert "01.exr" in first.failed[0][1]
    (root / "f/01.exr").rmdir()
    assert not list((root / "f").glob(".*tmp*"))  # no temporary left behind
    kept = (root / "f/00.exr").stat().st_mtime_ns
    again = run_batch(jobs, quiet=True)
    assert again.ok == ["animation frame 1 (t=0.5)"] and len(again.skipped) == 2
    assert (root / "f/00.exr").stat().st_mtime_ns == kept
    (root / "f/02.exr").unlink()
    assert run_batch(jobs, quiet=True).ok == ["animation frame 2 (t=1)"]
    serial = {**render, "images": "s/%02d.exr"}
    del serial["scheduler"]
    run_batch(write_jobs(root, animation(serial), "serial.json"), quiet=True)
    for got, want in zip(images(root, "f/%02d.exr"), images(root, "s/%02d.exr"), strict=True):
        np.testing.assert_array_equal(got, want)
    render["step"] = 1.0
    assert len(run_batch(write_jobs(root, animation(render)), quiet=True).ok) == FRAMES
    manifest = json.loads((root / ".birffd-batch.json").read_text())["outputs"]
    assert {f"f/{n:02d}.exr" for n in range(FRAMES)} <= set(manifest)


def free_address() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp://127.0.0.1:{s.getsockname()[1]}"


def test_unreachable_scheduler(scene, capsys):  # noqa: F811
    """An address nobody listens on: a clear error, exit 2, and nothing written, not even
    the warp job that comes before the animation."""
    root, _, _ = scene
    address = free_address()
    doc = animation({**RENDER, "scheduler": address})
    doc["jobs"] = [{"input": "in.npy", "lattice": "a.json", "output": "out/w.npy"}]
    jobs = write_jobs(root, doc)
    before = sorted(p.name for p in root.iterdir())
    with dask.config.set({"distributed.comm.timeouts.connect": "2s"}):
        with pytest.raises(RenderClusterError, match=f"cannot reach the Dask scheduler {address}"):
            run_batch(jobs, quiet=True)
        assert main(["batch", str(jobs)]) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"birffd batch: error: cannot reach the Dask scheduler {address}")
        assert "Traceback" not in err and "--scheduler local" in err
        assert "nothing was written" in err
        del doc["animation"]["render"]["scheduler"]
        plain = write_jobs(root, doc, "plain.json")
        assert main(["batch", str(plain), "--scheduler", address, "-q"]) == 2
    assert sorted(p.name for p in root.iterdir()) == sorted(before + ["plain.json"])


def test_scheduler_needs_a_render_table(scene, capsys):  # noqa: F811
    root, _, _ = scene
    doc = animation(None, output="v/%d.npy")
    del doc["animation"]["render"]
    jobs = write_jobs(root, doc)
    with pytest.raises(BatchFileError, match=r"no \[animation\.render\] table"):
        run_batch(jobs, quiet=True, scheduler="local")
    assert main(["batch", str(jobs), "--scheduler", "tcp://127.0.0.1:1"]) == 2
    assert "no [animation.render] table" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(["batch", str(jobs), "--scheduler", "nohost"])
    assert exc.value.code == 2
    assert "expected 'local' or a scheduler address" in capsys.readouterr().err
    assert not (root / "v").exists()


def test_run_batch_refuses_a_scheduler_that_is_no_cluster(scene):  # noqa: F811
    """The Python API checks the name as the jobs file and `--scheduler` do, before any write."""
    root, _, _ = scene
    jobs = write_jobs(root, animation({**RENDER, "images": "n/%02d.exr"}))
    for bad, why in (
        ("nohost", "expected 'local' or a scheduler address"),
        ("threads", "not a cluster"),
    ):
        with pytest.raises(BatchFileError, match=why):
            run_batch(jobs, quiet=True, scheduler=bad)
    assert not (root / "n").exists()


def test_local_cluster_from_the_command_line(scene):  # noqa: F811
    """`birffd batch --scheduler local --workers 2`: a LocalCluster of worker processes."""
    root, _, _ = scene
    serial = {**RENDER, "images": "s/%02d.exr", "mode": "iso", "iso": 0.5}
    run_batch(write_jobs(root, animation(serial), "serial.json"), quiet=True)
    jobs = write_jobs(root, animation({**serial, "images": "l/%02d.exr"}))
    assert main(["batch", str(jobs), "--scheduler", "local", "--workers", "2", "-q"]) == 0
    for got, want in zip(images(root, "l/%02d.exr"), images(root, "s/%02d.exr"), strict=True):
        np.testing.assert_array_equal(got, want)


def test_scheduler_lost_mid_run(scene, tmp_path):  # noqa: F811
    """Half the frames are written; on the cluster the rest queue behind a long task on
    the only worker, then the scheduler dies: those frames fail naming the lost cluster,
    the written ones are kept, and a rerun (here, serially) renders only the failed ones."""
    import os
    import signal
    import threading
    import time

    root, _, _ = scene
    frames = 6
    doc = animation({**RENDER, "images": "f/%02d.exr"})
    doc["animation"]["frames"] = frames
    jobs = write_jobs(root, doc)
    assert len(run_batch(jobs, quiet=True).ok) == frames
    for n in range(3, frames):
        (root / f"f/{n:02d}.exr").unlink()
    kept = {n: (root / f"f/{n:02d}.exr").read_bytes() for n in range(3)}
    with process_cluster(tmp_path / "cluster", 1) as (cl, client):
        busy = client.submit(time.sleep, 300, pure=False)  # the worker's only thread
        doc["animation"]["render"]["scheduler"] = cl.address
        result = {}

        def run():
            result["summary"] = run_batch(write_jobs(root, doc), quiet=True)

        thread = threading.Thread(target=run)
        thread.start()
        deadline = time.monotonic() + 60

        def queued(dask_scheduler) -> int:  # by value: the scheduler cannot import tests
            return sum("birffd-frame" in str(key) for key in dask_scheduler.tasks)

        while client.run_on_scheduler(queued) < frames - 3:
            assert thread.is_alive() and time.monotonic() < deadline, result
            time.sleep(0.01)
        assert not busy.done()
        os.killpg(cl.procs[0].pid, signal.SIGKILL)  # the scheduler
        thread.join(120)
    assert not thread.is_alive()
    summary = result["summary"]
    names = [f"animation frame {n} (t={t:g})" for n, t in enumerate(np.linspace(0, 1, frames))]
    assert summary.skipped == names[:3] and summary.ok == []
    assert [name for name, _ in summary.failed] == names[3:]
    lost = ("its worker or the scheduler was lost", "the Dask cluster failed")
    assert all(any(text in msg for text in lost) for _, msg in summary.failed), summary.failed
    assert {n: (root / f"f/{n:02d}.exr").read_bytes() for n in range(3)} == kept
    assert not (root / "f/03.exr").exists()
    del doc["animation"]["render"]["scheduler"]
    again = run_batch(write_jobs(root, doc), quiet=True)
    assert again.ok == names[3:] and again.skipped == names[:3]


def test_frames_reported_but_not_here(scene, monkeypatch):  # noqa: F811
    """Workers without the jobs file's directory (no shared file system) report frames
    written that the client cannot see: each fails saying so, none is recorded. (The
    cluster is stood in for: workers that write elsewhere cannot be made on one host.)"""
    from birffd_cl.apps import anim_dask

    root, _, _ = scene
    monkeypatch.setattr(anim_dask, "open_cluster", lambda stack, scheduler, n, first: "client")

    def elsewhere(client, anim, state, frames, device, done):
        for n, _, _ in frames:
            done(n, (0, 0.0), None)

    monkeypatch.setattr(anim_dask, "run_frames", elsewhere)
    jobs = write_jobs(root, animation({**RENDER, "scheduler": "local"}))
    summary = run_batch(jobs, quiet=True)
    assert summary.ok == [] and len(summary.failed) == FRAMES
    assert all("need the jobs file's directory" in msg for _, msg in summary.failed)
    assert not (root / ".birffd-batch.json").exists()


def test_unreadable_input_fails_the_frames(scene, cluster):  # noqa: F811
    root, _, _ = scene
    cl, _ = cluster
    (root / "in.npy").write_bytes(b"not a volume")
    jobs = write_jobs(root, animation({**RENDER, "scheduler": cl.address}))
    summary = run_batch(jobs, quiet=True)
    assert summary.ok == [] and len(summary.failed) == FRAMES
    assert all("in.npy" in msg for _, msg in summary.failed), summary.failed
    assert main(["batch", str(jobs), "-q"]) == 1
