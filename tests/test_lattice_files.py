"""Lattice files in physical space: bundled names, rest boxes, box units, chains, `--fit`,
`--like` / `--output-direction`, and their path through keyframes and batch jobs."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import nibabel as nib
import numpy as np
import pytest
import zarr
from nets import FIG2_WEIGHTS, FIG3_WEIGHTS, fig2, fig3, weight_array

import birffd_cl as b
from birffd_cl.apps.cli import main
from birffd_cl.core.chain import Chain, compose
from birffd_cl.core.grid import Grid
from birffd_cl.core.keyframes import KeyframeError, interpolate
from birffd_cl.core.lattice import (
    BoxLattice,
    LatticeFileError,
    example_path,
    fit_to_box,
    load_lattice,
    parse_lattice,
    save_lattice,
)
from birffd_cl.engine.warp import resolve

UNIT_CORNERS = np.array([[[[i, j, k] for k in (0, 1)] for j in (0, 1)] for i in (0, 1)], float)


def world_box(shape, spacing, origin):
    """Edge-to-edge world box of an axis-aligned `(z, y, x)` grid, from first principles."""
    n = np.array(shape[::-1], float)
    sp, org = np.asarray(spacing, float), np.asarray(origin, float)
    return org - sp / 2, org + (n - 0.5) * sp


def fractions(cp):
    """A net as fractions of its own control-point box (a valid box-unit net)."""
    pts = cp.reshape(8, 3)
    return (cp - pts.min(axis=0)) / np.ptp(pts, axis=0)


def write_json(path: Path, doc) -> Path:
    path.write_text(json.dumps(doc))
    return path


def volume(shape, spacing, origin, seed=0, direction=None) -> b.Volume:
    data = np.random.default_rng(seed).random(shape).astype(np.float32)
    return b.Volume(data, spacing, origin, np.eye(3) if direction is None else direction)


def cli(capsys, *args) -> tuple[int, str, str]:
    rc = main([str(a) for a in args])
    out, err = capsys.readouterr()
    return rc, out, err


def assert_one_line_error(rc, err, command, words):
    assert rc == 2, err
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"birffd {command}: error: "), err
    for word in words:
        assert word in err, err


# ------------------------------------------------------------------------- bundled names


@pytest.mark.parametrize("name,weights", [("figure2", FIG2_WEIGHTS), ("figure3", FIG3_WEIGHTS)])
def test_load_lattice_accepts_bundled_names(name, weights):
    ffd = load_lattice(name)
    np.testing.assert_allclose(ffd.weights, weight_array(weights), rtol=1e-12)
    np.testing.assert_allclose(
        ffd.control_points, fig2() if name == "figure2" else fig3(), rtol=1e-15
    )


def test_existing_path_wins_over_bundled_name(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "figure2").write_text(example_path("figure3").read_text())
    assert load_lattice("figure2").kind == "112"
    with pytest.raises(LatticeFileError, match="no bundled lattice 'nosuch'.*figure2"):
        load_lattice("nosuch")
    with pytest.raises(LatticeFileError, match="no such lattice file"):
        load_lattice("missing.json")


# ------------------------------------------------------------------------------- rest box


def test_rest_box_round_trip(tmp_path):
    box = (np.array([-2.0, 0.5, 1.0]), np.array([3.0, 4.0, 9.25]))
    ffd = b.solve(fig3(), [1.0, 2.0, 0.5, 1.5], rest_box=box)
    path = save_lattice(tmp_path / "net.json", ffd)
    assert json.loads(path.read_text())["rest_box"] == [[-2.0, 0.5, 1.0], [3.0, 4.0, 9.25]]
    back = load_lattice(path)
    for got, want in zip(back.rest_box, box, strict=True):
        np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(back.control_points, ffd.control_points)
    np.testing.assert_array_equal(back.weights, ffd.weights)
    # No rest box: none written, none loaded; rationals accepted in a hand-written file.
    plain = save_lattice(tmp_path / "plain.json", b.solve(fig3()))
    assert "rest_box" not in json.loads(plain.read_text())
    assert load_lattice(plain).rest_box is None
    doc = json.loads(example_path("figure3").read_text()) | {
        "rest_box": [["-1/2", 0, 0], [1, "9/4", 2]]
    }
    np.testing.assert_array_equal(parse_lattice(doc).rest_box[1], [1.0, 2.25, 2.0])


# ------------------------------------------------------------------------------ box units


def test_box_units_resolve_on_each_volumes_world_box(tmp_path):
    frac = fractions(fig3())
    path = write_json(
        tmp_path / "box.json",
        {"units": "box", "control_points": frac.tolist(), "free_weights": [1, 2, 1, "1/2"]},
    )
    lattice = load_lattice(path)
    assert isinstance(lattice, BoxLattice) and lattice.kind == "112"
    assert lattice.rest_box is None
    with pytest.raises(ValueError, match="box units"):
        lattice.bounds()
    for shape, spacing, origin in (
        ((8, 9, 10), (0.5, 0.5, 1.0), (10.0, -5.0, 3.0)),
        ((6, 12, 7), (2.0, 1.0, 3.0), (-40.0, 7.0, 0.0)),
    ):
        vol = volume(shape, spacing, origin)
        lo, hi = world_box(shape, spacing, origin)
        ffd = resolve(lattice, Grid.of(vol))
        np.testing.assert_allclose(ffd.control_points, lo + frac * (hi - lo), rtol=1e-14)
        np.testing.assert_allclose(ffd.rest_box, (lo, hi), rtol=1e-15)
        # warp resolves it the same way: equal to the explicit map on that box.
        explicit = b.solve(lo + frac * (hi - lo), [1, 2, 1, 0.5], rest_box=(lo, hi))
        np.testing.assert_array_equal(
            b.warp_volume(vol, lattice, backend="numpy").data,
            b.warp_volume(vol, explicit, backend="numpy").data,
        )
    # With a rest box in the file the fractions are converted at load.
    box = [[1.0, 2.0, 3.0], [5.0, 4.0, 11.0]]
    doc = json.loads(path.read_text()) | {"rest_box": box}
    ffd = load_lattice(write_json(tmp_path / "boxrb.json", doc))
    lo, hi = np.array(box)
    np.testing.assert_allclose(ffd.control_points, lo + frac * (hi - lo), rtol=1e-15)
    back = json.loads(save_lattice(tmp_path / "again.json", ffd).read_text())
    assert back["units"] == "box"
    np.testing.assert_allclose(back["control_points"], frac, atol=1e-15)
    assert json.loads(save_lattice(tmp_path / "b.json", lattice).read_text())["units"] == "box"


@pytest.mark.parametrize("backend", ["opencl", "numpy"])
def test_identity_in_box_units_reproduces_the_input(tmp_path, backend):
    path = write_json(
        tmp_path / "id.json", {"units": "box", "control_points": UNIT_CORNERS.tolist()}
    )
    vol = volume((7, 9, 11), (0.5, 0.5, 1.0), (10.0, -5.0, 3.0), seed=3)
    out = b.warp_volume(vol, load_lattice(path), like=vol, backend=backend)
    np.testing.assert_array_equal(out.data, vol.data)


# --------------------------------------------------------------------------------- chains


def test_chain_file_equals_composed_members(tmp_path):
    a = b.solve(fig2() * 3 + 1, [1, 1, 2 / 3, 1])
    save_lattice(tmp_path / "a.json", a)
    inline = {
        "units": "box",
        "control_points": fractions(fig3()).tolist(),
        "rest_box": [[0, 0, 0], [8, 16, 10]],
    }
    path = write_json(
        tmp_path / "chain.json", {"chain": ["a.json", "figure3", inline], "name": "three"}
    )
    sources: list[Path] = []
    chain = load_lattice(path, sources=sources)
    assert sources == [path, tmp_path / "a.json", example_path("figure3")]
    want = compose(
        load_lattice(tmp_path / "a.json"), load_lattice("figure3"), parse_lattice(inline)
    )
    assert isinstance(chain, Chain) and len(chain) == 3
    for got, exp in zip(chain.maps, want.maps, strict=True):
        np.testing.assert_array_equal(got.control_points, exp.control_points)
        np.testing.assert_array_equal(got.weights, exp.weights)
        assert (got.rest_box is None) == (exp.rest_box is None)
    np.testing.assert_allclose(chain.maps[2].rest_box, ((0, 0, 0), (8, 16, 10)))
    back = load_lattice(save_lattice(tmp_path / "saved.json", chain))
    for got, exp in zip(back.maps, chain.maps, strict=True):
        np.testing.assert_allclose(got.control_points, exp.control_points, rtol=1e-15)
        np.testing.assert_array_equal(got.weights, exp.weights)
    write_json(tmp_path / "loop.json", {"chain": ["figure2", "loop.json"]})
    with pytest.raises(LatticeFileError, match="includes itself"):
        load_lattice(tmp_path / "loop.json")
    with pytest.raises(LatticeFileError, match="cannot have control_points"):
        parse_lattice({"chain": ["figure2"], "control_points": fig2().tolist()})


def test_chain_with_box_units_members_resolves_on_the_input(tmp_path):
    frac = fractions(fig3())
    path = write_json(
        tmp_path / "c.json",
        {
            "chain": [
                {"units": "box", "control_points": UNIT_CORNERS.tolist()},
                {"units": "box", "control_points": frac.tolist()},
            ]
        },
    )
    chain = load_lattice(path)
    vol = volume((6, 7, 8), (1.0, 2.0, 0.5), (3.0, 1.0, -2.0))
    lo, hi = world_box(vol.shape, vol.spacing, vol.origin)
    resolved = resolve(chain, Grid.of(vol))
    np.testing.assert_allclose(resolved.maps[1].control_points, lo + frac * (hi - lo))
    got = b.warp_volume(vol, chain, backend="numpy").data
    want = b.warp_volume(
        vol, b.solve(lo + frac * (hi - lo), rest_box=(lo, hi)), backend="numpy"
    ).data
    np.testing.assert_allclose(got, want, atol=1e-5)


# ---------------------------------------------------------------------------------- --fit


FIT_SHAPE, FIT_SPACING, FIT_ORIGIN = (40, 50, 60), (0.5, 0.5, 1.0), (10.0, -5.0, 3.0)


def test_fit_to_box_scales_the_net_per_axis():
    lo, hi = world_box(FIT_SHAPE, FIT_SPACING, FIT_ORIGIN)
    fitted = fit_to_box(load_lattice("figure3"), (lo, hi))
    pts = fig3().reshape(8, 3)
    want = lo + (fig3() - pts.min(axis=0)) / np.ptp(pts, axis=0) * (hi - lo)
    np.testing.assert_allclose(fitted.control_points, want, rtol=1e-14)
    np.testing.assert_allclose(fitted.rest_box, (lo, hi))
    np.testing.assert_allclose(fitted.weights, weight_array(FIG3_WEIGHTS), rtol=1e-9)
    np.testing.assert_allclose(fitted.bounds(), (lo, hi), rtol=1e-14)


def test_cli_warp_fit_bends_the_whole_volume(tmp_path, capsys):
    src = tmp_path / "in.nii.gz"
    b.write_volume(src, volume(FIT_SHAPE, FIT_SPACING, FIT_ORIGIN, seed=5))
    lo, hi = world_box(FIT_SHAPE, FIT_SPACING, FIT_ORIGIN)
    rc, _, err = cli(capsys, "warp", src, tmp_path / "fit.nii.gz", "-l", "figure3", "--fit")
    assert rc == 0, err
    out = b.read_volume(tmp_path / "fit.nii.gz")
    olo, ohi = world_box(out.shape, out.spacing, out.origin)
    voxel = np.asarray(FIT_SPACING)
    assert np.all(np.abs(olo - lo) <= voxel) and np.all(np.abs(ohi - hi) <= voxel)
    # The deformed volume spans the output on every axis (a net's box is its image's box).
    for axis, idx in enumerate(np.nonzero(out.data)):
        assert idx.max() - idx.min() + 1 >= 0.9 * out.shape[axis]
    assert np.count_nonzero(out.data) > 0.2 * out.data.size
    rc, _, err = cli(capsys, "warp", src, tmp_path / "raw.nii.gz", "-l", "figure3")
    assert rc == 0, err
    raw = b.read_volume(tmp_path / "raw.nii.gz")
    assert raw.data.size < out.data.size / 10  # without --fit figure3 is a few units wide


def test_zarr_warp_fit_and_output_direction(tmp_path, capsys):
    data = np.random.default_rng(3).random((12, 13, 14), dtype=np.float32)
    src = zarr.create_array(
        store=str(tmp_path / "in.zarr"), shape=data.shape, chunks=(8, 8, 8), dtype=data.dtype
    )
    src[...] = data
    src.attrs["spacing"], src.attrs["origin"] = [0.5, 0.5, 1.0], [10.0, -5.0, 3.0]
    d = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    rc, _, err = cli(
        capsys,
        "warp",
        tmp_path / "in.zarr",
        tmp_path / "out.zarr",
        "-l",
        "figure3",
        "--fit",
        "--scheduler",
        "synchronous",
        "--output-direction",
        "0,1,0,1,0,0,0,0,1",
    )
    assert rc == 0, err
    box = world_box(data.shape, (0.5, 0.5, 1.0), (10.0, -5.0, 3.0))
    want = b.warp_volume(
        b.Volume(data, (0.5, 0.5, 1.0), (10.0, -5.0, 3.0)),
        fit_to_box(load_lattice("figure3"), box),
        output_direction=d,
    )
    out = zarr.open_array(str(tmp_path / "out.zarr"), mode="r")
    np.testing.assert_array_equal(out[...], want.data)
    np.testing.assert_allclose(out.attrs["direction"], d)


# ------------------------------------------------------------------- --like, --output-direction


def test_like_takes_the_whole_grid_and_nifti_affine(tmp_path, capsys):
    src = tmp_path / "in.nii.gz"
    b.write_volume(src, volume((10, 12, 14), (1.0, 1.5, 2.0), (3.0, -2.0, 1.0)))
    c, s = np.cos(0.5), np.sin(0.5)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    ref = tmp_path / "ref.nii.gz"
    b.write_volume(ref, volume((9, 8, 7), (2.0, 1.0, 1.5), (8.0, 4.0, 6.0), direction=rot))
    lat = write_json(
        tmp_path / "id.json", {"units": "box", "control_points": UNIT_CORNERS.tolist()}
    )
    dst = tmp_path / "out.nii.gz"
    rc, _, err = cli(capsys, "warp", src, dst, "-l", lat, "--like", ref)
    assert rc == 0, err
    np.testing.assert_allclose(nib.load(dst).affine, nib.load(ref).affine, atol=1e-6)
    got, want_grid = b.read_volume(dst), Grid.of(b.read_volume(ref))
    assert got.shape == want_grid.shape
    np.testing.assert_allclose(got.direction, rot, atol=1e-6)


def test_output_direction_option(tmp_path, capsys):
    vol = volume((10, 12, 14), (1.0, 1.5, 2.0), (3.0, -2.0, 1.0))
    src = tmp_path / "in.nii.gz"
    b.write_volume(src, vol)
    d = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    dst = tmp_path / "out.nii.gz"
    rc, _, err = cli(
        capsys,
        "warp",
        src,
        dst,
        "-l",
        "figure3",
        "--fit",
        "--output-direction",
        ",".join(f"{v:g}" for v in d.ravel()),
    )
    assert rc == 0, err
    got = b.read_volume(dst)
    np.testing.assert_allclose(got.direction, d)
    box = world_box(vol.shape, vol.spacing, vol.origin)
    want = b.warp_volume(
        b.read_volume(src), fit_to_box(load_lattice("figure3"), box), output_direction=d
    )
    np.testing.assert_allclose(got.data, want.data, atol=1e-6)
    with pytest.raises(SystemExit) as exc:
        main(
            ["warp", str(src), str(dst), "-l", "figure3", "--output-direction", "1,0,0,0,2,0,0,0,1"]
        )
    assert exc.value.code == 2 and "orthonormal" in capsys.readouterr().err


# ------------------------------------------------------------------------ info and solve


def test_info_and_solve_show_rest_boxes(tmp_path, capsys):
    rc, out, _ = cli(capsys, "info", "figure3")
    assert rc == 0 and "rest box: the input's box" in out
    box_path = write_json(
        tmp_path / "box.json", {"units": "box", "control_points": UNIT_CORNERS.tolist()}
    )
    rc, out, _ = cli(capsys, "info", box_path)
    assert rc == 0 and "box units" in out and "rest box: the input's box" in out
    rb = save_lattice(tmp_path / "rb.json", b.solve(fig3(), rest_box=((0, 1, 2), (4, 5, 6))))
    rc, out, _ = cli(capsys, "info", rb)
    assert rc == 0 and "rest box (x, y, z): (0, 1, 2) .. (4, 5, 6)" in out
    rc, out, _ = cli(capsys, "solve", rb)
    assert rc == 0 and "rest box (x, y, z): (0, 1, 2) .. (4, 5, 6)" in out
    rc, out, _ = cli(capsys, "solve", rb, "--json")
    assert json.loads(out)["rest_box"] == [[0, 1, 2], [4, 5, 6]]
    rc, out, _ = cli(capsys, "solve", "figure3")
    assert rc == 0 and "rest box" not in out
    src = tmp_path / "v.nii.gz"
    b.write_volume(src, volume((4, 5, 6), (0.5, 2.0, 1.0), (1.0, -3.0, 7.0)))
    rc, out, _ = cli(capsys, "info", src, "--json")
    lo, hi = world_box((4, 5, 6), (0.5, 2.0, 1.0), (1.0, -3.0, 7.0))
    np.testing.assert_allclose(json.loads(out)["rest_box"], [lo, hi])
    rc, out, _ = cli(capsys, "info", src)
    assert "rest box (x, y, z): (0.75, -4, 6.5) .. (3.75, 6, 10.5)" in out


# -------------------------------------------------------------------------- user errors


def _bad_files(tmp: Path) -> dict[str, tuple[Path, list[str]]]:
    twisted = UNIT_CORNERS.copy()
    twisted[1, 1, 1] = [1.3, 0.8, 1.4]
    doc = json.loads(example_path("figure3").read_text())
    return {
        "invalid box units": (
            write_json(tmp / "tw.json", {"units": "box", "control_points": twisted.tolist()}),
            ["box units"],
        ),
        "bad rest box": (
            write_json(tmp / "rb.json", doc | {"rest_box": [[0, 0, 5], [1, 1, 5]]}),
            ["rest_box", "lo < hi", "on z"],
        ),
        "unknown field": (
            write_json(tmp / "uf.json", doc | {"restbox": 1}),
            ["unknown field(s) restbox"],
        ),
    }


@pytest.mark.parametrize("case", ["invalid box units", "bad rest box", "unknown field"])
def test_cli_errors_exit_2_with_one_line(tmp_path, capsys, case):
    path, words = _bad_files(tmp_path)[case]
    src = tmp_path / "in.npy"
    b.write_volume(src, volume((4, 5, 6), 1.0, 0.0))
    for args in (["warp", src, tmp_path / "out.npy", "-l", path], ["info", path], ["solve", path]):
        rc, _, err = cli(capsys, *args)
        assert_one_line_error(rc, err, args[0], words)
    assert not (tmp_path / "out.npy").exists()
    r = subprocess.run(
        [sys.executable, "-m", "birffd_cl.apps.cli", "info", str(path)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.stdout == ""
    assert_one_line_error(r.returncode, r.stderr, "info", words)


# ---------------------------------------------------------------------- keyframes, batch


def test_keyframes_keep_rest_boxes_and_interpolate_chains():
    a = b.solve(fig3(), rest_box=((0, 0, 0), (2, 2, 2)))
    c = b.solve(fig3() * 1.1 + 0.2, rest_box=((1, 0, 0), (3, 4, 2)))
    mid = interpolate(a, c, 0.5)
    np.testing.assert_allclose(mid.rest_box, ((0.5, 0, 0), (2.5, 3, 2)))
    np.testing.assert_allclose(
        mid.control_points,
        interpolate(a.with_rest_box(None), c.with_rest_box(None), 0.5).control_points,
    )
    with pytest.raises(KeyframeError, match="one has a rest box"):
        interpolate(a, c.with_rest_box(None), 0.5)
    h1, h2 = b.solve(fig2()), b.solve(fig2() * 0.9 + 0.1)
    chain = interpolate(compose(a, h1), compose(c, h2), 0.25)
    assert isinstance(chain, Chain)
    np.testing.assert_allclose(
        chain.maps[1].control_points, interpolate(h1, h2, 0.25).control_points
    )
    np.testing.assert_allclose(chain.maps[0].rest_box, interpolate(a, c, 0.25).rest_box)
    with pytest.raises(KeyframeError, match="chains of different lengths"):
        interpolate(compose(a, h1), compose(c), 0.5)
    with pytest.raises(KeyframeError, match="one is a chain"):
        interpolate(compose(a), c, 0.5)
    ba, bc = BoxLattice(fractions(fig3())), BoxLattice(fractions(fig3() * [1, 1.2, 1]))
    got = interpolate(ba, bc, 0.5)
    assert isinstance(got, BoxLattice)
    np.testing.assert_allclose(got.fractions, interpolate(ba.unit, bc.unit, 0.5).control_points)


def test_batch_chain_job_and_member_changes(tmp_path):
    from birffd_cl.apps.batch import run_batch

    vol = volume((8, 9, 10), (1.0, 1.5, 2.0), (3.0, -2.0, 1.0))
    b.write_volume(tmp_path / "in.npy", vol)
    write_json(tmp_path / "m.json", {"units": "box", "control_points": fractions(fig3()).tolist()})
    write_json(
        tmp_path / "chain.json",
        {"chain": [{"units": "box", "control_points": UNIT_CORNERS.tolist()}, "m.json"]},
    )
    jobs = write_json(
        tmp_path / "jobs.json",
        {"jobs": [{"input": "in.npy", "lattice": "chain.json", "output": "out.npy"}]},
    )
    assert run_batch(jobs, quiet=True).ok == ["jobs[0] out.npy"]
    want = b.warp_volume(vol, load_lattice(tmp_path / "chain.json"))
    np.testing.assert_array_equal(b.read_volume(tmp_path / "out.npy").data, want.data)
    assert len(run_batch(jobs, quiet=True).skipped) == 1
    frac = fractions(fig3() * [1.0, 1.0, 1.3])
    write_json(tmp_path / "m.json", {"units": "box", "control_points": frac.tolist()})
    assert run_batch(jobs, quiet=True).ok == ["jobs[0] out.npy"]  # a member changed
