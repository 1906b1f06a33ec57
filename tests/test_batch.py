"""`run_batch`: real volumes and lattices on disk, warped through the OpenCL kernels."""

from __future__ import annotations

import itertools
import json
import os
import time

import numpy as np
import pytest

import birffd_cl as b
from birffd_cl.apps.batch import MANIFEST_NAME, BatchFileError, load_jobs, run_batch
from birffd_cl.core.grid import Grid
from tests.worldcheck import world_truth

SHAPE = (10, 12, 14)  # (z, y, x)


def box_of(volume):
    return Grid(volume.shape, volume.spacing, volume.origin).box()


def bent_box(lo, hi, tilt=0.08, shift=0.1):
    """A hexahedral net around the box (lo, hi): top face tilted, one side moved."""
    size = hi - lo
    planes = []
    for axis, side in itertools.product(range(3), range(2)):
        n = np.zeros(3)
        n[axis] = 1.0 if side == 0 else -1.0
        point = lo.copy() if side == 0 else hi.copy()
        planes.append(np.concatenate([[-n @ point], n]))
    planes[5][1] += tilt  # Υ1 (z = hi) tilts along x
    planes[5][1:] /= np.linalg.norm(planes[5][1:])
    planes[1][0] += shift * size[0]  # Σ1 (x = hi) moves out
    return b.from_planes(*planes, free_weights=[1.0, 1.2, 0.9, 1.1])


def apex_box(lo, hi):
    """A type (1,1,2) net around the box: four lines from an apex below it."""
    size = hi - lo
    v = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2] - 3 * size[2]])
    corners = np.array([[[lo[0], lo[1]], [lo[0], hi[1]]], [[hi[0], lo[1]], [hi[0], hi[1]]]])
    targets = np.concatenate([corners, np.full((2, 2, 1), lo[2])], axis=-1)
    dirs = targets - v
    base = np.linalg.norm(dirs, axis=-1)
    dist = np.stack([base, base * (1 + size[2] / (3 * size[2]))], axis=-1)
    dist[1, 1, 1] *= 1.05
    dist[0, 1, 0] *= 0.98
    return b.from_apex(v, dirs, dist)


@pytest.fixture
def project(tmp_path):
    """A jobs directory with an .npy and a .nii.gz volume and three lattices."""
    root = tmp_path / "project"
    root.mkdir()
    rng = np.random.default_rng(7)
    z, y, x = np.meshgrid(*(np.linspace(-1, 1, n) for n in SHAPE), indexing="ij")
    phantom = (np.exp(-4 * (x**2 + y**2 + z**2)) + 0.1 * rng.random(SHAPE)).astype(np.float32)
    vol_npy = b.Volume(phantom, spacing=(1.0, 1.5, 2.0), origin=(3.0, -2.0, 1.0))
    b.write_volume(root / "in.npy", vol_npy)
    labels = (rng.random(SHAPE) * 5).astype(np.int16)
    direction = np.diag([-1.0, 1.0, 1.0])
    vol_nii = b.Volume(
        labels, spacing=(2.0, 2.0, 2.0), origin=(30.0, -10.0, 5.0), direction=direction
    )
    b.write_volume(root / "labels.nii.gz", vol_nii)
    lo, hi = box_of(vol_npy)
    b.save_lattice(root / "bend.json", bent_box(lo, hi))
    b.save_lattice(root / "apex.json", apex_box(lo, hi))
    # The labels' scanner-space box (x flipped): build the net on its world corners.
    corners = np.array(
        [
            vol_nii.affine @ [i, j, k, 1]
            for i, j, k in itertools.product(*[(-0.5, n - 0.5) for n in SHAPE[::-1]])
        ]
    )[:, :3]
    b.save_lattice(
        root / "bend_nii.json",
        bent_box(corners.min(axis=0), corners.max(axis=0), tilt=0.1, shift=0.05),
    )
    return root


def write_jobs(root, doc, name="jobs.json"):
    path = root / name
    path.write_text(json.dumps(doc, indent=1))
    return path


def standard_jobs():
    return {
        "jobs": [
            {"input": "in.npy", "lattice": "bend.json", "output": "out/bend.nii.gz"},
            {
                "input": "in.npy",
                "lattice": "apex.json",
                "output": "out/apex.npy",
                "order": 3,
                "mode": "nearest",
                "output_spacing": [0.75, 1.0, 1.5],
                "jacobian": "out/apex_jac.vti",
            },
            {
                "input": "labels.nii.gz",
                "lattice": "bend_nii.json",
                "output": "out/labels.nii.gz",
                "order": 0,
                "name": "labels",
            },
            {
                "input": "in.npy",
                "lattice": "bend.json",
                "output": "out/bend_f64.npy",
                "backend": "numpy",
                "dtype": "float64",
                "output_shape": [8, 9, 10],
                "cval": -1.0,
            },
        ]
    }


def test_results_equal_direct_warp(project):
    summary = run_batch(write_jobs(project, standard_jobs()), quiet=True)
    assert summary.failed == [] and len(summary.ok) == 4 and summary.success
    vol = b.read_volume(project / "in.npy")
    labels = b.read_volume(project / "labels.nii.gz")
    bend = b.load_lattice(project / "bend.json")
    apex = b.load_lattice(project / "apex.json")
    expect = {
        "bend.nii.gz": b.warp_volume(vol, bend),
        "apex.npy": b.warp_volume(
            vol, apex, order=3, mode="nearest", output_spacing=[0.75, 1.0, 1.5]
        ),
        "labels.nii.gz": b.warp_volume(labels, b.load_lattice(project / "bend_nii.json"), order=0),
        "bend_f64.npy": b.warp_volume(
            vol, bend, backend="numpy", output_dtype="float64", output_shape=(8, 9, 10), cval=-1.0
        ),
    }
    for name, want in expect.items():
        got = b.read_volume(project / "out" / name)
        assert got.data.dtype == want.data.dtype
        np.testing.assert_array_equal(got.data, want.data)
        np.testing.assert_allclose(got.affine, want.affine, atol=1e-6)
    got = b.read_volume(project / "out" / "labels.nii.gz")
    np.testing.assert_allclose(got.direction, labels.direction)  # scanner axes kept
    assert set(np.unique(got.data)) <= set(np.unique(labels.data))
    # Independent world-space truth for the flipped labels: every voxel is the input label
    # nearest to D⁻¹(X), found through the input's own affine (tests/worldcheck.py).
    want, valid = world_truth(
        labels, b.load_lattice(project / "bend_nii.json"), got.affine, got.shape, order=0
    )
    assert valid.sum() > 0.3 * valid.size
    np.testing.assert_array_equal(got.data[valid], want[valid])
    jac = b.read_volume(project / "out" / "apex_jac.vti")
    want_jac = b.jacobian_volume(vol, apex, output_spacing=[0.75, 1.0, 1.5])
    np.testing.assert_array_equal(jac.data, want_jac.data)
    assert jac.shape == expect["apex.npy"].shape
    assert summary.voxels == sum(int(np.prod(v.shape)) for v in expect.values())
    text = str(summary)
    assert "4 ok, 0 skipped, 0 failed" in text and "Mvoxel/s" in text


def test_like_grid_and_toml(project):
    like = b.Volume(np.zeros((5, 6, 7), np.uint8), spacing=(2.0, 2.0, 2.0), origin=(4, 0, 2))
    b.write_volume(project / "like.npy", like)
    path = project / "jobs.toml"
    path.write_text(
        '[[jobs]]\ninput = "in.npy"\nlattice = "bend.json"\n'
        'output = "out/like.nii.gz"\nlike = "like.npy"\n'
    )
    summary = run_batch(path, quiet=True)
    assert summary.failed == []
    got = b.read_volume(project / "out" / "like.nii.gz")
    assert got.shape == like.shape and got.spacing == like.spacing
    np.testing.assert_allclose(got.origin, like.origin)
    want = b.warp_volume(
        b.read_volume(project / "in.npy"), b.load_lattice(project / "bend.json"), like=like
    )
    np.testing.assert_array_equal(got.data, want.data)


def test_resumable(project):
    jobs = write_jobs(project, standard_jobs())
    first = run_batch(jobs, quiet=True)
    assert len(first.ok) == 4
    manifest = json.loads((project / MANIFEST_NAME).read_text())
    assert set(manifest["outputs"]) == {
        "out/bend.nii.gz",
        "out/apex.npy",
        "out/apex_jac.vti",
        "out/labels.nii.gz",
        "out/bend_f64.npy",
    }

    second = run_batch(jobs, quiet=True)
    assert second.ok == [] and len(second.skipped) == 4 and second.voxels == 0

    doc = standard_jobs()
    doc["jobs"][0]["order"] = 0  # options changed: that job's output is stale
    jobs = write_jobs(project, doc)
    third = run_batch(jobs, quiet=True)
    assert third.ok == ["jobs[0] out/bend.nii.gz"] and len(third.skipped) == 3
    want = b.warp_volume(
        b.read_volume(project / "in.npy"), b.load_lattice(project / "bend.json"), order=0
    )
    np.testing.assert_array_equal(b.read_volume(project / "out/bend.nii.gz").data, want.data)

    (project / "out/apex_jac.vti").unlink()  # a missing output reruns its job
    assert run_batch(jobs, quiet=True).ok == ["jobs[1] out/apex.npy"]
    assert (project / "out/apex_jac.vti").exists()

    # An output changed behind the batch's back (size/mtime) reruns its job.
    stat = (project / "out/labels.nii.gz").stat()
    os.utime(project / "out/labels.nii.gz", ns=(stat.st_atime_ns, stat.st_mtime_ns + 10**9))
    assert run_batch(jobs, quiet=True).ok == ["labels"]

    # A changed lattice file reruns the jobs that use it; a changed input too.
    time.sleep(0.01)
    b.save_lattice(
        project / "apex.json", apex_box(*box_of(b.read_volume(project / "in.npy"))), name="renamed"
    )
    assert run_batch(jobs, quiet=True).ok == ["jobs[1] out/apex.npy"]
    vol = b.read_volume(project / "labels.nii.gz")
    b.write_volume(
        project / "labels.nii.gz", b.Volume(vol.data + 1, vol.spacing, vol.origin, vol.direction)
    )
    assert run_batch(jobs, quiet=True).ok == ["labels"]
    assert len(run_batch(jobs, quiet=True).skipped) == 4

    # A damaged manifest is ignored (with a warning): everything is redone, then recorded.
    (project / MANIFEST_NAME).write_text("{not json")
    assert len(run_batch(jobs, quiet=True).ok) == 4
    assert len(run_batch(jobs, quiet=True).skipped) == 4


def test_failures_do_not_stop_the_others(project):
    bad = {
        "format": "birffd-lattice",
        "version": 1,
        "control_points": np.random.default_rng(0).uniform(0, 10, (2, 2, 2, 3)).tolist(),
    }
    (project / "bad.json").write_text(json.dumps(bad))
    doc = {
        "jobs": [
            {"input": "missing.npy", "lattice": "bend.json", "output": "out/a.nii.gz"},
            {"input": "in.npy", "lattice": "bad.json", "output": "out/b.nii.gz"},
            {"input": "in.npy", "lattice": "bend.json", "output": "out/c.nii.gz"},
            {"input": "in.npy", "lattice": "nowhere.json", "output": "out/d.nii.gz"},
            {"input": "in.npy", "lattice": "bend.json", "output": "in.npy"},
        ]
    }
    summary = run_batch(write_jobs(project, doc), quiet=True)
    assert summary.ok == ["jobs[2] out/c.nii.gz"]
    assert (project / "out/c.nii.gz").exists()
    assert not (project / "out/a.nii.gz").exists() and not (project / "out/b.nii.gz").exists()
    failed = dict(summary.failed)
    assert len(failed) == 4 and not summary.success
    assert "missing.npy" in failed["jobs[0] out/a.nii.gz"]
    assert "does not exist" in failed["jobs[0] out/a.nii.gz"]
    assert "bad.json" in failed["jobs[1] out/b.nii.gz"]
    assert "not birational" in failed["jobs[1] out/b.nii.gz"]
    assert "no such lattice file" in failed["jobs[3] out/d.nii.gz"]
    assert "refusing to overwrite input" in failed["jobs[4] in.npy"]
    text = str(summary)
    assert "1 ok, 0 skipped, 4 failed" in text and "FAILED jobs[1] out/b.nii.gz" in text
    # Failed jobs are not recorded: a rerun retries them and skips the good one.
    again = run_batch(write_jobs(project, doc), quiet=True)
    assert again.skipped == ["jobs[2] out/c.nii.gz"] and len(again.failed) == 4


def test_outputs_must_stay_inside(project, tmp_path):
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    (project / "link").symlink_to(outside, target_is_directory=True)
    doc = {
        "jobs": [
            {"input": "in.npy", "lattice": "bend.json", "output": "../elsewhere/up.nii.gz"},
            {"input": "in.npy", "lattice": "bend.json", "output": "link/linked.nii.gz"},
            {"input": "in.npy", "lattice": "bend.json", "output": str(outside / "abs.nii.gz")},
            {"input": "in.npy", "lattice": "bend.json", "output": "sub/../inside.nii.gz"},
        ]
    }
    jobs = write_jobs(project, doc)
    summary = run_batch(jobs, quiet=True)
    assert summary.ok == ["jobs[3] sub/../inside.nii.gz"]
    assert len(summary.failed) == 3
    for _, msg in summary.failed:
        assert "outside the jobs file's directory" in msg and "allow_outside" in msg
    assert list(outside.iterdir()) == []
    summary = run_batch(jobs, quiet=True, allow_outside=True)
    assert len(summary.ok) == 3 and summary.skipped == ["jobs[3] sub/../inside.nii.gz"]
    assert sorted(p.name for p in outside.iterdir()) == ["abs.nii.gz", "linked.nii.gz", "up.nii.gz"]
    assert len(run_batch(jobs, quiet=True, allow_outside=True).skipped) == 4


GOOD = {"input": "in.npy", "lattice": "bend.json", "output": "out/x.nii.gz"}
ANIM = {
    "input": "in.npy",
    "frames": 3,
    "output": "f/%03d.nii.gz",
    "keyframes": [{"time": 0, "lattice": "bend.json"}, {"time": 1, "lattice": "apex.json"}],
}


@pytest.mark.parametrize(
    "doc, match",
    [
        ({"jobs": [{**GOOD, "ordr": 1}]}, r"jobs\[0\]: unknown field\(s\) 'ordr'"),
        (
            {"jobs": [GOOD, {"input": "in.npy", "output": "o.nii"}]},
            r"jobs\[1\]: missing required field\(s\) 'lattice'",
        ),
        ({"jobs": [{**GOOD, "order": "1"}]}, r"jobs\[0\]\.order: must be one of 0, 1, 3"),
        ({"jobs": [{**GOOD, "order": 2}]}, r"jobs\[0\]\.order: must be one of"),
        ({"jobs": [{**GOOD, "cval": True}]}, r"jobs\[0\]\.cval: must be a number"),
        ({"jobs": [{**GOOD, "output_shape": [4, 4]}]}, r"jobs\[0\]\.output_shape: must be a list"),
        ({"jobs": [{**GOOD, "output_shape": [4, 0, 4]}]}, r"jobs\[0\]\.output_shape\[1\]: must be"),
        ({"jobs": [{**GOOD, "output_spacing": -1}]}, r"jobs\[0\]\.output_spacing: must be > 0"),
        ({"jobs": [{**GOOD, "dtype": "object"}]}, r"jobs\[0\]\.dtype: must name a numeric dtype"),
        ({"jobs": [{**GOOD, "like": "in.npy", "output_shape": [2, 2, 2]}]}, r"either 'like'"),
        ({"jobs": [{**GOOD, "output": "out/x.png"}]}, r"jobs\[0\]\.output: 'out/x.png' is not a"),
        ({"jobs": [{**GOOD, "input": 3}]}, r"jobs\[0\]\.input: must be a non-empty string"),
        ({"jobs": [GOOD, GOOD]}, r"jobs\[1\]\.output writes the same file as jobs\[0\]\.output"),
        ({"jobs": {"input": "in.npy"}}, r"jobs: must be a list"),
        ({"jobs": ["in.npy"]}, r"jobs\[0\]: must be a table"),
        ({"job": [GOOD]}, r"unknown top-level field\(s\) 'job'"),
        ({}, r"nothing to do"),
        ({"animation": {**ANIM, "frames": 0}}, r"animation\.frames: must be >= 1"),
        ({"animation": {**ANIM, "output": "f/x.nii.gz"}}, r"animation\.output: must hold exactly"),
        ({"animation": {**ANIM, "render": "f/%d.nii.gz"}}, r"animation\.render: .* must end in"),
        ({"animation": {**ANIM, "render_style": "glow"}}, r"animation\.render_style: must be one"),
        ({"animation": {**ANIM, "keyframes": []}}, r"animation\.keyframes: must be a non-empty"),
        (
            {
                "animation": {
                    **ANIM,
                    "keyframes": [
                        {"time": 1, "lattice": "a.json"},
                        {"time": 0.5, "lattice": "b.json"},
                    ],
                }
            },
            r"animation\.keyframes\[1\]\.time: keyframe times must increase",
        ),
        (
            {"animation": {**ANIM, "keyframes": [{"time": 0, "lattice": "a.json", "w": 1}]}},
            r"animation\.keyframes\[0\]: unknown field\(s\) 'w'",
        ),
    ],
)
def test_bad_job_files_name_the_field(project, doc, match):
    path = write_jobs(project, doc)
    with pytest.raises(BatchFileError, match=match) as info:
        run_batch(path, quiet=True)
    assert str(path) in str(info.value)
    assert not (project / MANIFEST_NAME).exists()


def test_unreadable_job_files(project):
    with pytest.raises(BatchFileError, match="no such jobs file"):
        load_jobs(project / "none.json")
    bad = project / "bad.toml"
    bad.write_text("[[jobs]\ninput = 1\n")
    with pytest.raises(BatchFileError, match=r"bad\.toml: not valid TOML"):
        load_jobs(bad)
    bad = project / "bad.json"
    bad.write_text('{"jobs": [}')
    with pytest.raises(BatchFileError, match=r"bad\.json: not valid JSON \(line 1"):
        load_jobs(bad)


def test_animation_frames_and_renders(project):
    frames = 5
    doc = {
        "animation": {
            "input": "in.npy",
            "frames": frames,
            "output": "frames/frame_%04d.nii.gz",
            "render": "frames/frame_%04d.png",
            "render_size": [160, 120],
            "order": 1,
            "keyframes": [
                {"time": 0.0, "lattice": "bend.json"},
                {"time": 2.0, "lattice": "bend2.json"},
            ],
        }
    }
    vol = b.read_volume(project / "in.npy")
    lo, hi = box_of(vol)
    key0 = b.load_lattice(project / "bend.json")
    key1 = bent_box(lo, hi, tilt=-0.15, shift=-0.15)
    b.save_lattice(project / "bend2.json", key1)
    summary = run_batch(write_jobs(project, doc), quiet=True)
    assert summary.failed == [] and len(summary.ok) == frames
    vols = [b.read_volume(project / f"frames/frame_{n:04d}.nii.gz") for n in range(frames)]
    pngs = [project / f"frames/frame_{n:04d}.png" for n in range(frames)]
    assert all(p.stat().st_size > 1000 for p in pngs)
    assert len(list((project / "frames").iterdir())) == 2 * frames
    for v in vols:  # one shared output grid, so frames line up
        assert v.shape == vols[0].shape
        np.testing.assert_allclose(v.affine, vols[0].affine)
    mid = vols[frames // 2].data
    assert np.abs(mid - vols[0].data).max() > 0.05 and np.abs(mid - vols[-1].data).max() > 0.05
    assert pngs[frames // 2].read_bytes() != pngs[0].read_bytes()
    grid = Grid(vols[0].shape, vols[0].spacing, vols[0].origin)
    for v, ffd in ((vols[0], key0), (vols[-1], key1)):  # (NIfTI stores the origin in float32)
        np.testing.assert_allclose(v.data, b.warp_volume(vol, ffd, like=grid).data, atol=1e-5)
    # The grid covers every frame: its box holds both keyframes' boxes.
    glo, ghi = grid.box()
    for ffd in (key0, key1):
        assert np.all(ffd.bounds()[0] >= glo - 1e-9) and np.all(ffd.bounds()[1] <= ghi + 1e-9)
    again = run_batch(project / "jobs.json", quiet=True)
    assert len(again.skipped) == frames and again.ok == []
    pngs[2].unlink()
    assert run_batch(project / "jobs.json", quiet=True).ok == ["animation frame 2 (t=1)"]


def test_animation_with_mismatched_keyframes_fails_clearly(project):
    doc = {
        "animation": {
            **ANIM,
            "keyframes": [{"time": 0, "lattice": "bend.json"}, {"time": 1, "lattice": "apex.json"}],
        },
        "jobs": [GOOD],
    }
    summary = run_batch(write_jobs(project, doc), quiet=True)
    assert summary.ok == ["jobs[0] out/x.nii.gz"]
    assert len(summary.failed) == 1
    name, msg = summary.failed[0]
    assert name == "animation" and "keyframes 0" in msg and "different kinds" in msg


def test_an_output_gone_before_it_is_recorded_fails_its_job(project, monkeypatch):
    """A job whose output is removed between its write and the manifest (another process
    cleaning up) fails naming the output, is not recorded, and reruns next time."""
    from birffd_cl.apps import batch

    jobs = write_jobs(project, standard_jobs())
    real = batch.run_warp_job

    def then_removed(job, **kw):
        result = real(job, **kw)
        if job.name == "labels":
            job.outputs[0].unlink()
        return result

    monkeypatch.setattr(batch, "run_warp_job", then_removed)
    first = run_batch(jobs, quiet=True)
    assert len(first.ok) == 3
    [(name, msg)] = first.failed
    assert name == "labels" and "labels.nii.gz" in msg and "is not there" in msg
    done = ("out/bend.nii.gz", "out/apex.npy", "out/bend_f64.npy")
    voxels = sum(b.read_volume(project / p).data.size for p in done)
    assert first.voxels == voxels  # the failed job's warp is not counted
    manifest = json.loads((project / MANIFEST_NAME).read_text())
    assert "out/labels.nii.gz" not in manifest["outputs"]
    monkeypatch.setattr(batch, "run_warp_job", real)
    assert run_batch(jobs, quiet=True).ok == ["labels"]
