"""The `birffd` command line: real files, real OpenCL (PoCL), real renders."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import pytest
import zarr

from birffd_cl import Volume, jacobian_volume, load_lattice, read_volume, warp_volume
from birffd_cl.apps.cli import main, parse_bytes
from birffd_cl.apps.phantom import phantom_volume, shepp_logan_3d, shepp_logan_labels
from birffd_cl.core.lattice import example_path
from birffd_cl.io.volume_io import write_volume

SHAPE = (10, 12, 14)  # small input (z, y, x)
SUBCOMMANDS = ("solve", "warp", "info", "render", "devices", "demo", "batch")


@pytest.fixture(scope="module")
def fig2():
    return load_lattice(example_path("figure2"))


def input_volume(ffd, shape=SHAPE) -> Volume:
    """A phantom plus a ramp, filling the box the net deforms."""
    vol = phantom_volume(shape, box=ffd.bounds())
    ramp = np.linspace(0.0, 0.5, shape[2], dtype=np.float32)
    return Volume(vol.data + ramp, vol.spacing, vol.origin)


def write_input(tmp_path: Path, ffd, name="in.npy", shape=SHAPE) -> Path:
    path = tmp_path / name
    write_volume(path, input_volume(ffd, shape))
    return path


def cli(capsys, *args) -> tuple[int, str, str]:
    rc = main([str(a) for a in args])
    out, err = capsys.readouterr()
    return rc, out, err


def cli_subprocess(*args, cwd=None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "birffd_cl.apps.cli", *map(str, args)],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=120,
    )


def assert_one_line_error(rc: int, err: str, command: str) -> None:
    assert rc == 2, err
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith(f"birffd {command}: error: "), err


# ------------------------------------------------------------------------------------ warp


@pytest.mark.parametrize("ext", [".npy", ".nii.gz", ".tif"])
def test_warp_round_trip_matches_warp_volume(tmp_path, capsys, fig2, ext):
    src = write_input(tmp_path, fig2, "in" + ext)
    dst = tmp_path / ("out" + ext)
    rc, out, err = cli(capsys, "warp", src, dst, "--lattice", "figure2")
    assert rc == 0, err
    expected = warp_volume(read_volume(src), fig2)
    got = read_volume(dst)
    assert got.shape == expected.shape and got.data.dtype == expected.data.dtype
    np.testing.assert_array_equal(got.data, expected.data)
    np.testing.assert_allclose(got.spacing, expected.spacing, rtol=1e-6)
    np.testing.assert_allclose(got.origin, expected.origin, rtol=1e-6, atol=1e-6)
    assert expected.data.max() > 0.5  # the warp produced content
    lines = out.strip().splitlines()
    assert len(lines) == 1 and "Mvoxel/s" in lines[0] and "float32" in lines[0]
    assert "x".join(map(str, expected.shape)) in lines[0]


def test_warp_quiet_prints_nothing(tmp_path, capsys, fig2):
    src = write_input(tmp_path, fig2)
    rc, out, err = cli(capsys, "warp", src, tmp_path / "o.npy", "-l", "figure2", "--quiet")
    assert (rc, out, err) == (0, "", "")
    rc, out, err = cli(capsys, "-q", "warp", src, tmp_path / "o.npy", "-l", "figure2")
    assert (rc, out, err) == (0, "", "")


def test_warp_options_are_passed_through(tmp_path, capsys, fig2):
    src = write_input(tmp_path, fig2, "in.nii.gz")
    dst = tmp_path / "out.nii.gz"
    options = "-l figure2 --order 3 --mode nearest --dtype uint16".split()
    options += "--output-spacing 0.25 --memory-limit 16M".split()
    rc, _, err = cli(capsys, "warp", src, dst, *options, "--quiet")
    assert rc == 0, err
    vol = read_volume(src)
    scaled = Volume(vol.data * 1000, vol.spacing, vol.origin)
    write_volume(tmp_path / "scaled.nii.gz", scaled)
    dst2 = tmp_path / "out2.nii.gz"
    assert (
        cli(capsys, "warp", tmp_path / "scaled.nii.gz", dst2, *options, "--cval", "7", "-q")[0] == 0
    )
    expected = warp_volume(
        read_volume(tmp_path / "scaled.nii.gz"),
        fig2,
        order=3,
        mode="nearest",
        output_dtype=np.uint16,
        output_spacing=0.25,
        memory_limit=16 << 20,
        cval=7.0,
    )
    got = read_volume(dst2)
    assert got.data.dtype == np.uint16
    np.testing.assert_array_equal(got.data, expected.data)
    np.testing.assert_allclose(got.spacing, (0.25, 0.25, 0.25))


def test_warp_mass_preserving_numpy_backend(tmp_path, capsys, fig2):
    src = write_input(tmp_path, fig2)
    dst = tmp_path / "out.npy"
    rc, out, err = cli(
        capsys, "warp", src, dst, "-l", "figure2", "--mass-preserving", "--backend", "numpy"
    )
    assert rc == 0, err
    assert "numpy" in out
    expected = warp_volume(read_volume(src), fig2, mass_preserving=True, backend="numpy")
    np.testing.assert_array_equal(read_volume(dst).data, expected.data)


def test_warp_jacobian(tmp_path, capsys, fig2):
    src = write_input(tmp_path, fig2)
    rc, out, err = cli(
        capsys,
        "warp",
        src,
        tmp_path / "out.nii.gz",
        "-l",
        "figure2",
        "--jacobian",
        tmp_path / "jac.nii.gz",
    )
    assert rc == 0, err
    assert "Jacobian" in out
    jac = read_volume(tmp_path / "jac.nii.gz")
    expected = jacobian_volume(read_volume(src), fig2)
    assert jac.data.dtype == np.float32
    np.testing.assert_array_equal(jac.data, expected.data)
    assert jac.shape == read_volume(tmp_path / "out.nii.gz").shape
    assert jac.data.max() > 0


def test_warp_like(tmp_path, capsys, fig2):
    src = write_input(tmp_path, fig2)
    ref = Volume(np.zeros((7, 9, 11), np.uint8), spacing=(0.4, 0.5, 0.3), origin=(-2.0, -2.5, 0.2))
    write_volume(tmp_path / "ref.vti", ref)
    rc, _, err = cli(
        capsys,
        "warp",
        src,
        tmp_path / "out.vti",
        "-l",
        "figure2",
        "--like",
        tmp_path / "ref.vti",
        "--jacobian",
        tmp_path / "jac.npy",
        "-q",
    )
    assert rc == 0, err
    got = read_volume(tmp_path / "out.vti")
    assert got.shape == ref.shape
    np.testing.assert_allclose(got.spacing, ref.spacing)
    np.testing.assert_allclose(got.origin, ref.origin)
    expected = warp_volume(read_volume(src), fig2, like=read_volume(tmp_path / "ref.vti"))
    np.testing.assert_array_equal(got.data, expected.data)
    assert read_volume(tmp_path / "jac.npy").shape == ref.shape


def test_warp_output_shape_and_origin(tmp_path, capsys, fig2):
    src = write_input(tmp_path, fig2)
    rc, _, err = cli(
        capsys,
        "warp",
        src,
        tmp_path / "out.npy",
        "-l",
        "figure2",
        "--output-shape",
        "6,7,8",
        "--output-origin=-2,-2.5,0.1",
        "-q",
    )
    assert rc == 0, err
    got = read_volume(tmp_path / "out.npy")
    assert got.shape == (6, 7, 8)
    np.testing.assert_allclose(got.origin, (-2, -2.5, 0.1))
    expected = warp_volume(
        read_volume(src), fig2, output_shape=(6, 7, 8), output_origin=(-2, -2.5, 0.1)
    )
    np.testing.assert_array_equal(got.data, expected.data)


def test_warp_refuses_to_overwrite_inputs(tmp_path, capsys, fig2):
    src = write_input(tmp_path, fig2, "in.nii.gz")
    before = src.read_bytes()
    mtime = src.stat().st_mtime_ns
    for extra in (
        [src],
        [tmp_path / "o.nii.gz", "--jacobian", src],
        [tmp_path / "o.nii.gz", "--jacobian", tmp_path / "o.nii.gz"],
        [tmp_path / "o.nii.gz", "--like", tmp_path / "o.nii.gz"],
    ):
        rc, out, err = cli(capsys, "warp", src, *extra, "-l", "figure2")
        assert_one_line_error(rc, err, "warp")
    assert src.read_bytes() == before and src.stat().st_mtime_ns == mtime
    assert not (tmp_path / "o.nii.gz").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in.nii.gz"]


def test_parse_bytes():
    assert parse_bytes("2G") == 2 << 30
    assert parse_bytes("512m") == 512 << 20
    assert parse_bytes("1.5GiB") == 3 << 29
    assert parse_bytes("2097152") == 2 << 20


# ------------------------------------------------------------------------------ user errors


def _user_error_cases(tmp: Path):
    corrupt = tmp / "corrupt.nii.gz"
    corrupt.write_bytes(b"\x1f\x8b not really gzip")
    bad_json = tmp / "bad.json"
    bad_json.write_text("{ not json")
    warped = tmp / "twisted.json"
    cp = np.array(
        [
            [[[0, 0, 0], [0, 0, 1]], [[0, 1, 0], [0, 1, 1]]],
            [[[1, 0, 0], [1, 0, 1]], [[1, 1, 0], [1.3, 0.8, 1.4]]],
        ],
        dtype=float,
    )
    warped.write_text(json.dumps({"control_points": cp.tolist()}))
    inp = str(tmp / "in.npy")
    out = str(tmp / "out.npy")
    return {
        "missing input": ["warp", tmp / "missing.npy", out, "-l", "figure2"],
        "corrupt input": ["warp", corrupt, out, "-l", "figure2"],
        "unknown lattice": ["warp", inp, out, "-l", "nosuchnet"],
        "lattice not json": ["warp", inp, out, "-l", bad_json],
        "not birational": ["warp", inp, out, "-l", warped],
        "bad order": ["warp", inp, out, "-l", "figure2", "--order", "2"],
        "bad shape": ["warp", inp, out, "-l", "figure2", "--output-shape", "4,0,4"],
        "bad memory": ["warp", inp, out, "-l", "figure2", "--memory-limit", "lots"],
        "bad dtype": ["warp", inp, out, "-l", "figure2", "--dtype", "complex64"],
        "like and shape": [
            "warp",
            inp,
            out,
            "-l",
            "figure2",
            "--like",
            inp,
            "--output-shape",
            "4,4,4",
        ],
        "2D output format": ["warp", inp, tmp / "out.png", "-l", "figure2"],
        "missing output dir": ["warp", inp, tmp / "no" / "out.npy", "-l", "figure2"],
        "no lattice": ["warp", inp, out],
        "opencl unavailable": ["warp", inp, out, "-l", "figure2", "--device", "nosuchdevice"],
        "device with numpy": [
            "warp",
            inp,
            out,
            "-l",
            "figure2",
            "--backend",
            "numpy",
            "--device",
            "0:0",
        ],
        "info missing": ["info", tmp / "missing.nii.gz"],
        "info corrupt": ["info", corrupt],
        "info bad lattice": ["info", bad_json],
        "render mip lattice": ["render", inp, "-o", tmp / "r.png", "--mip", "-l", "figure2"],
        "render bad suffix": ["render", inp, "-o", tmp / "r.txt"],
        "render over input": ["render", inp, "-o", inp],
        "render bad size": ["render", inp, "-o", tmp / "r.png", "--size", "0,10"],
        "demo into a file": ["demo", inp, "--size", "8"],
        "demo too small": ["demo", tmp / "d", "--size", "2"],
        "solve bad net": ["solve", warped],
    }


CASES = (
    "missing input",
    "corrupt input",
    "unknown lattice",
    "lattice not json",
    "not birational",
    "bad order",
    "bad shape",
    "bad memory",
    "bad dtype",
    "like and shape",
    "2D output format",
    "missing output dir",
    "no lattice",
    "opencl unavailable",
    "device with numpy",
    "info missing",
    "info corrupt",
    "info bad lattice",
    "render mip lattice",
    "render bad suffix",
    "render over input",
    "render bad size",
    "demo into a file",
    "demo too small",
    "solve bad net",
)


def test_user_error_cases_are_all_tested(tmp_path):
    assert sorted(_user_error_cases(tmp_path)) == sorted(CASES)


@pytest.mark.parametrize("case", CASES)
def test_user_errors_exit_2_with_one_line(tmp_path, capsys, fig2, case):
    write_input(tmp_path, fig2)
    args = _user_error_cases(tmp_path)[case]
    try:
        rc, _, err = cli(capsys, *args)
    except SystemExit as exc:  # argparse usage errors
        rc, err = exc.code, capsys.readouterr().err
    assert_one_line_error(rc, err, args[0])
    if case == "opencl unavailable":
        assert "--backend numpy" in err
    assert not (tmp_path / "out.npy").exists()


@pytest.mark.parametrize(
    "case", ["missing input", "not birational", "bad order", "opencl unavailable"]
)
def test_user_errors_in_a_subprocess(tmp_path, fig2, case):
    write_input(tmp_path, fig2)
    args = _user_error_cases(tmp_path)[case]
    r = cli_subprocess(*args, cwd=tmp_path)
    assert r.stdout == ""
    assert_one_line_error(r.returncode, r.stderr, args[0])


def test_subprocess_warp_works(tmp_path, fig2):
    src = write_input(tmp_path, fig2, "in.tif")
    r = cli_subprocess("warp", src, "out.tif", "-l", "figure2", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "Traceback" not in r.stderr
    np.testing.assert_array_equal(
        read_volume(tmp_path / "out.tif").data, warp_volume(read_volume(src), fig2).data
    )


# ------------------------------------------------------------------------------ info, devices


def test_info_volume(tmp_path, capsys, fig2):
    src = write_input(tmp_path, fig2, "in.nii.gz")
    rc, out, err = cli(capsys, "info", src)
    assert rc == 0, err
    for word in (
        "shape (z, y, x): 10 x 12 x 14",
        "dtype: float32",
        "channels: 1",
        "spacing",
        "origin",
        "direction: identity",
        "value range",
    ):
        assert word in out
    rc, out, _ = cli(capsys, "info", src, "--json")
    info = json.loads(out)
    vol = read_volume(src)
    assert info["shape"] == [10, 12, 14] and info["dtype"] == "float32"
    np.testing.assert_allclose(info["spacing"], vol.spacing)
    np.testing.assert_allclose(info["origin"], vol.origin)
    assert info["min"] == pytest.approx(float(vol.data.min()))
    assert info["max"] == pytest.approx(float(vol.data.max()))
    np.testing.assert_allclose(info["box"][0], fig2.bounds()[0], atol=1e-6)


def test_info_lattice(tmp_path, capsys, fig2):
    rc, out, err = cli(capsys, "info", "figure2")
    assert rc == 0, err
    assert "kind 111" in out and "w110 = " in out
    path = tmp_path / "net.json"
    path.write_text(example_path("figure3").read_text())
    rc, out, _ = cli(capsys, "info", path, "--json")
    info = json.loads(out)
    assert info["kind"] == "112" and info["type"] == "lattice"
    ffd3 = load_lattice(path)
    assert info["weights"]["w111"] == pytest.approx(float(ffd3.weights[1, 1, 1]))


def test_devices(capsys):
    rc, out, err = cli(capsys, "devices")
    assert rc == 0, err
    assert "compute units" in out and "PoCL kernel cache" in out and "(default)" in out
    rc, out, _ = cli(capsys, "devices", "--json")
    report = json.loads(out)
    assert report["devices"] and report["pocl_cache_dir"]
    dev = report["devices"][0]
    assert dev["compute_units"] >= 1 and dev["version"].startswith("OpenCL")
    assert sum(d["default"] for d in report["devices"]) == 1


# ------------------------------------------------------------------------------------ render


def _read_image(path: Path) -> np.ndarray:
    inp = oiio.ImageInput.open(str(path))
    assert inp is not None, oiio.geterror()
    try:
        return inp.read_image()
    finally:
        inp.close()


def test_render_png(tmp_path, capsys, fig2):
    src = write_input(tmp_path, fig2, "in.nii.gz")
    rc, _, err = cli(capsys, "warp", src, tmp_path / "w.nii.gz", "-l", "figure2", "-q")
    assert rc == 0, err
    rc, out, err = cli(
        capsys,
        "render",
        tmp_path / "w.nii.gz",
        "-o",
        tmp_path / "w.png",
        "--lattice",
        "figure2",
        "--size",
        "160,120",
    )
    assert rc == 0, err
    assert "w.png" in out
    img = _read_image(tmp_path / "w.png")
    assert img.shape[:2] == (120, 160) and img.std() > 0.01
    rc, _, err = cli(capsys, "render", src, "-o", tmp_path / "m.png", "--mip", "--axis", "y")
    assert rc == 0, err
    mip = _read_image(tmp_path / "m.png")
    assert mip.shape[:2] == (10, 14) and mip.std() > 0.01
    rc, _, err = cli(capsys, "render", src, "-o", tmp_path / "s.png", "--slices", "-q")
    assert rc == 0 and _read_image(tmp_path / "s.png").std() > 0.01


# -------------------------------------------------------------------------------------- demo


def test_phantom():
    p = shepp_logan_3d((24, 32, 28))
    assert p.shape == (24, 32, 28) and p.dtype == np.float32
    assert p.min() == 0.0 and p.max() == 1.0
    levels = np.unique(p)
    assert np.all(np.min(np.abs(levels[:, None] - [0.0, 0.1, 0.2, 0.3, 1.0]), axis=1) < 1e-6)
    labels = shepp_logan_labels((24, 32, 28))
    assert labels.max() >= 5 and labels.dtype == np.uint8
    assert np.all(p[labels == 0] == 0) and np.all(p[labels == 1] == 1)  # 1: the skull shell
    vol = phantom_volume(8, box=([0, 0, 0], [4, 8, 2]))
    np.testing.assert_allclose(vol.spacing, (0.5, 1.0, 0.25))
    np.testing.assert_allclose(vol.origin, (0.25, 0.5, 0.125))


def test_demo_writes_its_files_and_reruns_safely(tmp_path, capsys):
    outdir = tmp_path / "demo"
    rc, out, err = cli(capsys, "demo", outdir, "--size", "20")
    assert rc == 0, err
    assert str(outdir) in out and "index.md" in out
    expected = ["index.md"]
    for net in ("figure2", "figure3"):
        expected += [
            f"{net}_{s}"
            for s in (
                "input.nii.gz",
                "warped.nii.gz",
                "warped.vti",
                "labels_warped.nii.gz",
                "jacobian.nii.gz",
                "before_volume.png",
                "after_volume.png",
                "before_slices.png",
                "after_slices.png",
                "before_mip.png",
                "after_mip.png",
                "jacobian_slices.png",
                "raycast.png",
                "labels_raycast.png",
            )
        ]
    expected += ["local_bump_warped.nii.gz", "local_bump_slices.png"]  # a local deformation
    assert sorted(p.name for p in outdir.iterdir()) == sorted(expected)
    assert "local_bump" in out and "unchanged outside: True" in out
    bumped = read_volume(outdir / "local_bump_warped.nii.gz")
    assert bumped.shape == (20, 20, 20) and bumped.data.max() > 0.5
    assert _read_image(outdir / "local_bump_slices.png").std() > 0.01
    index = (outdir / "index.md").read_text()
    assert all(name in index for name in expected[1:])
    for net in ("figure2", "figure3"):
        before = read_volume(outdir / f"{net}_input.nii.gz")
        after = read_volume(outdir / f"{net}_warped.nii.gz")
        assert before.shape == (20, 20, 20)
        assert after.data.max() > 0.5
        assert after.shape != before.shape or not np.allclose(after.data, before.data)
        np.testing.assert_array_equal(read_volume(outdir / f"{net}_warped.vti").data, after.data)
        labels = read_volume(outdir / f"{net}_labels_warped.nii.gz")
        assert labels.data.dtype == np.uint8 and labels.data.max() >= 2
        assert np.abs(read_volume(outdir / f"{net}_jacobian.nii.gz").data).max() > 0
        assert _read_image(outdir / f"{net}_after_volume.png").std() > 0.01
        pair = _read_image(outdir / f"{net}_raycast.png")
        assert pair.shape[:2] == (768, 1024) and pair[:, :512].std() > 0.01
        assert pair[:, 512:].std() > 0.01
    # a rerun overwrites the demo's own files and leaves others alone
    (outdir / "keep.txt").write_text("mine")
    rc, out, err = cli(capsys, "demo", outdir, "--size", "12", "--quiet")
    assert (rc, out) == (0, ""), err
    assert (outdir / "keep.txt").read_text() == "mine"
    assert sorted(p.name for p in outdir.iterdir()) == sorted(expected + ["keep.txt"])
    assert read_volume(outdir / "figure2_input.nii.gz").shape == (12, 12, 12)


# ------------------------------------------------------------------------------ help, batch


@pytest.mark.parametrize("command", SUBCOMMANDS)
def test_help_exits_0_and_shows_an_example(capsys, command):
    with pytest.raises(SystemExit) as exc:
        main([command, "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert "example" in out and f"birffd {command}" in out


def test_top_level_help_and_usage_error(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0 and "example" in capsys.readouterr().out
    with pytest.raises(SystemExit) as exc:
        main([])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("birffd: error: ") and len(err.strip().splitlines()) == 1


def test_batch_without_batch_module(monkeypatch, capsys, tmp_path):
    monkeypatch.setitem(sys.modules, "birffd_cl.apps.batch", None)
    rc, _, err = cli(capsys, "batch", tmp_path / "jobs.json")
    assert_one_line_error(rc, err, "batch")


def test_batch_exit_codes(monkeypatch, capsys, tmp_path):
    from birffd_cl import batch

    bad = tmp_path / "jobs.json"
    bad.write_text("{ this is not a jobs file")
    rc, _, err = cli(capsys, "batch", bad)
    assert_one_line_error(rc, err, "batch")

    class Summary:
        def __init__(self, failed):
            self.failed, self.ok = failed, 2

        def __str__(self):
            return f"2 ok, {len(self.failed)} failed"

    calls = []

    def fake(jobs, *, device=None, quiet=False, allow_outside=False, failed=(), **cluster):
        calls.append((jobs, device, quiet, allow_outside, cluster))
        return Summary(list(failed))

    monkeypatch.setattr(batch, "run_batch", fake)
    rc, out, _ = cli(capsys, "batch", bad, "--device", "0:0", "--allow-outside")
    assert rc == 0 and "2 ok" in out
    assert calls[-1] == (str(bad), "0:0", False, True, {"scheduler": None, "n_workers": None})
    rc, _, _ = cli(capsys, "batch", bad, "--scheduler", "tcp://h:8786", "--workers", "3")
    assert rc == 0 and calls[-1][4] == {"scheduler": "tcp://h:8786", "n_workers": 3}
    monkeypatch.setattr(batch, "run_batch", lambda jobs, **kw: fake(jobs, **kw, failed=["x"]))
    rc, _, _ = cli(capsys, "batch", bad, "--quiet")
    assert rc == 1 and calls[-1][2] is True


def test_batch_real_jobs(tmp_path, capsys, fig2):
    src = write_input(tmp_path, fig2)
    good = {"input": "in.npy", "lattice": "figure2", "output": "out/a.nii.gz"}
    jobs = tmp_path / "jobs.json"
    jobs.write_text(json.dumps({"jobs": [good]}))
    rc, out, err = cli(capsys, "batch", jobs)
    assert rc == 0, err
    assert "1 ok" in out
    np.testing.assert_array_equal(
        read_volume(tmp_path / "out" / "a.nii.gz").data, warp_volume(read_volume(src), fig2).data
    )
    broken = {"input": "missing.npy", "lattice": "figure2", "output": "out/b.nii.gz"}
    jobs.write_text(json.dumps({"jobs": [good, broken]}))
    rc, out, err = cli(capsys, "batch", jobs, "--quiet")
    assert rc == 1 and "Traceback" not in err
    outside = {"input": "in.npy", "lattice": "figure2", "output": "../escaped.nii.gz"}
    jobs.write_text(json.dumps({"jobs": [outside]}))
    assert cli(capsys, "batch", jobs, "-q")[0] == 1
    assert not (tmp_path.parent / "escaped.nii.gz").exists()


def test_module_entry_point_help():
    r = cli_subprocess("--help")
    assert r.returncode == 0 and "birffd" in r.stdout


def test_bench_command_quick(tmp_path):
    out = tmp_path / "bench.json"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "birffd_cl.apps.cli",
            "bench",
            "--quick",
            "--methods",
            "opencl,scipy,copy",
            "--json",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    report = json.loads(out.read_text())
    assert report and "environment" in report


def test_warp_zarr_to_zarr(tmp_path):
    ffd = load_lattice(example_path("figure3"))
    lo, hi = ffd.bounds()
    vol = np.random.default_rng(3).random((24, 26, 28), dtype=np.float32)
    spacing = (hi - lo) / np.array(vol.shape[::-1])
    src = zarr.create_array(
        store=str(tmp_path / "in.zarr"), shape=vol.shape, chunks=(8, 8, 8), dtype=vol.dtype
    )
    src[...] = vol
    src.attrs["spacing"] = spacing.tolist()
    src.attrs["origin"] = (lo + spacing / 2).tolist()
    cmd = [
        sys.executable,
        "-m",
        "birffd_cl.apps.cli",
        "warp",
        str(tmp_path / "in.zarr"),
        str(tmp_path / "out.zarr"),
        "-l",
        "figure3",
        "--chunks",
        "10",
        "--scheduler",
        "synchronous",
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    out = zarr.open_array(str(tmp_path / "out.zarr"), mode="r")
    ref = warp_volume(Volume(vol, spacing, lo + spacing / 2), ffd)
    np.testing.assert_array_equal(out[...], ref.data)
    np.testing.assert_allclose(out.attrs["spacing"], ref.spacing)
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert again.returncode == 2 and "--force" in again.stderr and "Traceback" not in again.stderr
    resumed = subprocess.run(cmd + ["--resume"], capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0 and "0 blocks computed" in resumed.stdout


def test_warp_options_reach_both_engines(tmp_path, capsys, fig2):
    """`--cval`, `--order`, `--dtype` and the output grid flags reach the in-memory warp
    and the Zarr warp alike (`WarpOptions.warp_options`, `grid_options`)."""
    src = write_input(tmp_path, fig2)
    vol = read_volume(src)
    lo = np.asarray(vol.origin) - 4 * np.asarray(vol.spacing)  # part of the grid is outside
    flags = ["--cval", "7", "--order", "0", "--dtype", "float64", "--output-shape", "9,10,11"]
    flags += [f"--output-origin={','.join(map(str, lo))}", "--backend", "numpy", "-q"]
    want = warp_volume(
        vol, fig2, cval=7.0, order=0, output_dtype=np.float64, output_shape=(9, 10, 11),
        output_origin=lo, backend="numpy",
    ).data  # fmt: skip
    assert (want == 7).sum() > 0.05 * want.size and (want != 7).sum() > 0.05 * want.size
    assert cli(capsys, "warp", src, tmp_path / "out.npy", "-l", "figure2", *flags)[0] == 0
    np.testing.assert_array_equal(read_volume(tmp_path / "out.npy").data, want)
    store = zarr.create_array(
        store=str(tmp_path / "in.zarr"), shape=vol.shape, chunks=(8, 8, 8), dtype=vol.data.dtype
    )
    store[...] = vol.data
    store.attrs["spacing"], store.attrs["origin"] = list(vol.spacing), list(vol.origin)
    args = [tmp_path / "in.zarr", tmp_path / "out.zarr", "-l", "figure2", *flags]
    assert cli(capsys, "warp", *args, "--scheduler", "synchronous")[0] == 0
    np.testing.assert_array_equal(zarr.open_array(str(tmp_path / "out.zarr"), mode="r")[...], want)
