"""Lattices of cells in files, on the command line, in batch jobs and in keyframes.

Truths: `solve_lattice` of the same vertices (every cell's weights), `warp_volume` with the
lattice built in Python, the vertices' own grid (for the wireframe and the columns), and
plane fits of the interpolated slab boundaries.
"""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import pytest

import birffd_cl as bf
from birffd_cl.apps.batch import run_batch
from birffd_cl.apps.cli import main
from birffd_cl.apps.jobs import WarpJob, WarpOptions, run_warp_job
from birffd_cl.apps.render import lattice_polydata, render_volume
from birffd_cl.core.cells import column_lattice, plane_lattice, solve_lattice
from birffd_cl.core.geometry import fit_plane
from birffd_cl.core.keyframes import KeyframeError, frame_at, interpolate
from birffd_cl.core.lattice import (
    BoxLattice,
    LatticeFileError,
    fit_to_box,
    lattice_document,
    load_lattice,
    parse_lattice,
    save_lattice,
)

LO, HI = np.array([0.0, 0.0, 0.0]), np.array([20.0, 22.0, 24.0])
GRID = bf.Grid((24, 22, 20), (1, 1, 1), (0.5, 0.5, 0.5))  # its world box is (LO, HI)
MULT = [[1.0, 1.3, 0.8], [1.0, 0.9], [1.0, 1.1]]


def column_vertices() -> np.ndarray:
    """A 4 x 3 x 3 column lattice's vertices on (LO, HI): interior vertices slid along z."""
    off = np.zeros((4, 3, 3))
    off[1:3, 1, 1] = [-2.5, 1.5]
    return column_lattice((LO, HI), (3, 2, 2), offsets=off).control_points


def tilted(turn: float = 0.0, shift: float = 0.0):
    """A 3 x 3 x 4 plane lattice (vertices) around (LO, HI); `turn` tilts its planes."""
    sp = [(-(x0 + shift), 1, (0.02 + turn) * i, 0) for i, x0 in enumerate([0, 10, 20])]
    tp = [(-y0, 0.01 * i, 1, turn * i) for i, y0 in enumerate([0, 11, 22])]
    up = [(-z0, turn * i, 0.015 * i, 1) for i, z0 in enumerate([0, 8, 16, 24])]
    return sp, tp, up


def vol(grid=GRID) -> bf.Volume:
    x, y, z = (grid.world_points()[..., m] for m in range(3))
    data = np.sin(x / 2.3) + np.cos(y / 1.9) + 0.2 * z
    return bf.Volume(data.astype(np.float32), grid.spacing, grid.origin)


def doc_of(cp, **fields) -> dict:
    return {"format": "birffd-lattice", "version": 1, "control_points": cp.tolist(), **fields}


def assert_same_cells(lat, truth) -> None:
    assert isinstance(lat, bf.BirationalLattice)
    assert lat.kind == truth.kind and lat.cells == truth.cells
    np.testing.assert_allclose(lat.control_points, truth.control_points, rtol=0, atol=1e-12)
    for key in itertools.product(*(range(n) for n in truth.cells)):
        np.testing.assert_allclose(
            lat.cell(*key).weights, truth.cell(*key).weights, rtol=1e-12, err_msg=str(key)
        )


def cli(capsys, *args) -> tuple[int, str, str]:
    rc = main([str(a) for a in args])
    out, err = capsys.readouterr()
    return rc, out, err


# ------------------------------------------------------------------------------- files


def test_file_lattice_equals_solve_lattice(tmp_path):
    """Vertices (L+1)(M+1)(N+1), free weights, multipliers, outside and rest box in a file
    load as `solve_lattice` of the same; a (2, 2, 2) file stays a single net."""
    cp = column_vertices()
    free = [1.0, 1.2, 0.9, 1.1]
    path = tmp_path / "col.json"
    path.write_text(
        json.dumps(
            doc_of(cp, free_weights=free, multipliers=MULT, rest_box=[LO.tolist(), HI.tolist()])
        )
    )
    lat = load_lattice(path)
    truth = solve_lattice(cp, free, rest_box=(LO, HI), multipliers=MULT)
    assert_same_cells(lat, truth)
    assert lat.cell(1, 0, 0).free_weights[1] == pytest.approx(1.3)  # the multiplier is used
    np.testing.assert_array_equal(lat.rest_box[1], HI)
    sp, tp, up = tilted()
    plane = plane_lattice(sp, tp, up)
    loaded = parse_lattice(doc_of(plane.control_points, kind="plane"))
    assert_same_cells(loaded, solve_lattice(plane.control_points))
    assert loaded.rest_box is None and loaded.outside == "none"
    single = parse_lattice(doc_of(cp[:2, :2, :2]))
    assert isinstance(single, bf.BirationalFFD)


def test_box_units_and_bundled_bump():
    """`bump` is a 3x3x3 column lattice in box units, identity outside: resolved on a box it
    is `solve_lattice` of `lo + fraction (hi - lo)` with the centre vertex 0.15 lower."""
    bump = load_lattice("bump")
    assert isinstance(bump, BoxLattice) and bump.kind == "column" and bump.unit.cells == (2,) * 3
    box = (np.array([-1.0, 2.0, 3.0]), np.array([5.0, 7.0, 9.0]))
    on = bump.on_box(box)
    g = np.stack(np.meshgrid(*[np.linspace(0, 1, 3)] * 3, indexing="ij"), -1)
    g[1, 1, 1, 2] -= 0.15
    truth = solve_lattice(box[0] + g * (box[1] - box[0]), rest_box=box, outside="identity")
    assert_same_cells(on, truth)
    assert on.outside == "identity"
    # a file in box units with a rest box is converted at load
    lat = parse_lattice(
        doc_of(g, units="box", outside="identity", rest_box=[box[0].tolist(), box[1].tolist()])
    )
    assert_same_cells(
        lat, solve_lattice(box[0] + g * (box[1] - box[0]), rest_box=box, outside="identity")
    )


def test_save_and_document_round_trip(tmp_path):
    """`save_lattice` of a lattice, a box-units lattice and a chain holding lattices loads
    back with the same vertices, weights, multipliers, outside and rest box."""
    lat = solve_lattice(
        column_vertices(), [1.0, 1.2, 0.9, 1.1], rest_box=(LO, HI), multipliers=MULT
    )
    back = load_lattice(save_lattice(tmp_path / "a.json", lat))
    assert_same_cells(back, lat)
    assert back.cell(0, 0, 1).free_weights[3] == pytest.approx(1.1)
    np.testing.assert_array_equal(back.rest_box[0], LO)
    bump = load_lattice("bump")
    again = parse_lattice(lattice_document(bump))
    assert isinstance(again, BoxLattice)
    assert_same_cells(again.unit, bump.unit)
    assert again.unit.outside == "identity"
    chain = bf.compose(lat, bf.load_lattice("figure2").with_rest_box((LO, HI)), bump)
    loaded = load_lattice(save_lattice(tmp_path / "chain.json", chain))
    assert isinstance(loaded, bf.Chain) and len(loaded) == 3
    assert_same_cells(loaded.maps[0], lat)
    assert isinstance(loaded.maps[1], bf.BirationalFFD)
    assert_same_cells(loaded.maps[2].unit, bump.unit)


def test_file_errors_name_the_file_and_the_cell(tmp_path):
    cp = column_vertices()
    folded = cp.copy()
    folded[1, :, :, 0], folded[2, :, :, 0] = cp[2, :, :, 0], cp[1, :, :, 0]
    path = tmp_path / "folded.json"
    path.write_text(json.dumps(doc_of(folded)))
    with pytest.raises(bf.NotBirationalError, match=r"folded\.json.*cell \("):
        load_lattice(path)
    good = solve_lattice(cp)
    doc = lattice_document(good)
    doc["weights"][2][1][0][1][1][1] *= 1.01
    with pytest.raises(LatticeFileError, match=r"cell \(2, 1, 0\) w111"):
        parse_lattice(doc)
    with pytest.raises(LatticeFileError, match="multipliers"):
        parse_lattice(doc_of(cp, multipliers=[[1, 2], [1, 1], [1, 1]]))
    with pytest.raises(LatticeFileError, match="outside"):
        parse_lattice(doc_of(cp, outside="mirror"))
    with pytest.raises(LatticeFileError, match="belong to lattices"):
        parse_lattice(doc_of(cp[:2, :2, :2], outside="identity"))
    moved = cp.copy()
    moved[0, 0, 0, 2] -= 1.0
    with pytest.raises(bf.NotBirationalError, match="outer faces"):
        parse_lattice(doc_of(moved, outside="identity", rest_box=[LO.tolist(), HI.tolist()]))


def test_fit_to_box_maps_the_vertex_box():
    """`fit_to_box` of a lattice scales and shifts its vertices per axis onto the box, which
    becomes its rest box, and solves again (free weights and multipliers kept)."""
    lat = solve_lattice(column_vertices(), [1.0, 1.2, 0.9, 1.1], multipliers=MULT)
    box = (np.array([-3.0, 1.0, 2.0]), np.array([9.0, 4.0, 30.0]))
    fitted = fit_to_box(lat, box)
    cp = lat.control_points
    lo, ext = cp.reshape(-1, 3).min(axis=0), np.ptp(cp.reshape(-1, 3), axis=0)
    truth = solve_lattice(
        box[0] + (cp - lo) * (box[1] - box[0]) / ext,
        [1.0, 1.2, 0.9, 1.1],
        rest_box=box,
        multipliers=MULT,
    )
    assert_same_cells(fitted, truth)
    np.testing.assert_array_equal(fitted.rest_box[1], box[1])


# ----------------------------------------------------------------------------- command line


def test_cli_solve_and_info(tmp_path, capsys):
    lat = solve_lattice(
        column_vertices(), [1.0, 1.2, 0.9, 1.1], rest_box=(LO, HI), multipliers=MULT
    )
    path = save_lattice(tmp_path / "col.json", lat)
    rc, out, _ = cli(capsys, "solve", path)
    assert rc == 0
    assert "kind: column" in out and "cells: 3 x 2 x 2" in out and "outside: none" in out
    assert "rest box (x, y, z): (0, 0, 0) .. (20, 22, 24)" in out
    assert out.count("): 112, ") + out.count("): 111, ") == 12
    rc, out, _ = cli(capsys, "solve", path, "--json")
    report = json.loads(out)
    assert report["cells"] == [3, 2, 2] and report["outside"] == "none"
    assert sum(report["multipliers"], []) == pytest.approx(sum(MULT, []))
    for cell in report["cell_maps"]:
        w = lat.cell(*cell["cell"]).weights
        assert list(cell["weights"].values()) == pytest.approx(w.ravel().tolist(), rel=1e-12)
        assert cell["kind"] == lat.cell(*cell["cell"]).kind
    rc, out, _ = cli(capsys, "info", "bump")
    assert rc == 0 and "lattice of cells, kind column" in out
    assert "cells: 2 x 2 x 2" in out and "outside: identity" in out
    rc, out, _ = cli(capsys, "info", path, "--json")
    info = json.loads(out)
    assert info["cells"] == [3, 2, 2] and info["rest_box"] == [LO.tolist(), HI.tolist()]


def test_cli_warp_equals_warp_volume(tmp_path, capsys):
    """`birffd warp --lattice` of a lattice file (world units, and `bump` in box units, and
    `--fit`) equals `warp_volume` with the lattice built here."""
    v = vol()
    bf.write_volume(tmp_path / "in.npy", v)
    cp = column_vertices()
    lat = solve_lattice(cp, rest_box=(LO, HI), outside="identity")
    save_lattice(tmp_path / "col.json", lat)
    rc, _, err = cli(
        capsys,
        "warp",
        tmp_path / "in.npy",
        tmp_path / "out.npy",
        "--lattice",
        tmp_path / "col.json",
        "--backend",
        "numpy",
        "-q",
    )
    assert rc == 0, err
    truth = bf.warp_volume(v, lat, backend="numpy")
    got = bf.read_volume(tmp_path / "out.npy")
    assert got.shape == truth.shape
    np.testing.assert_allclose(got.data, truth.data, rtol=0, atol=1e-6)
    assert np.abs(got.data - v.data).max() > 0.1  # it did deform
    g = np.stack(np.meshgrid(*[np.linspace(0, 1, 3)] * 3, indexing="ij"), -1)
    g[1, 1, 1, 2] -= 0.15
    shifted = vol(bf.Grid((24, 22, 20), (1, 1, 1), (-3.5, 4.5, 2.5)))  # box (-4, 4, 2) + HI
    bf.write_volume(tmp_path / "shifted.npy", shifted)
    rc, _, err = cli(
        capsys,
        "warp",
        tmp_path / "shifted.npy",
        tmp_path / "bump.npy",
        "--lattice",
        "bump",
        "--backend",
        "numpy",
        "-q",
    )
    assert rc == 0, err
    lo = np.array([-4.0, 4.0, 2.0])
    bump = solve_lattice(lo + g * (HI - LO), rest_box=(lo, lo + HI), outside="identity")
    np.testing.assert_allclose(
        bf.read_volume(tmp_path / "bump.npy").data,
        bf.warp_volume(shifted, bump, backend="numpy").data,
        atol=1e-6,
    )
    # --fit: the vertices' box (here half the volume) onto the input's box
    small = solve_lattice(cp / 2)
    save_lattice(tmp_path / "small.json", small)
    rc, _, err = cli(
        capsys,
        "warp",
        tmp_path / "in.npy",
        tmp_path / "fit.npy",
        "--lattice",
        tmp_path / "small.json",
        "--fit",
        "--backend",
        "numpy",
        "-q",
    )
    assert rc == 0, err
    fitted = solve_lattice(cp, rest_box=(LO, HI))
    np.testing.assert_allclose(
        bf.read_volume(tmp_path / "fit.npy").data,
        bf.warp_volume(v, fitted, backend="numpy").data,
        atol=1e-5,
    )


def test_lattice_polydata_joins_neighbouring_vertices():
    lat = solve_lattice(column_vertices())
    poly = lattice_polydata(lat)
    cp = lat.control_points
    shape = cp.shape[:3]
    truth = set()
    for ijk in itertools.product(*(range(n) for n in shape)):
        for axis in range(3):
            nb = list(ijk)
            nb[axis] += 1
            if nb[axis] < shape[axis]:
                truth.add((np.ravel_multi_index(ijk, shape), np.ravel_multi_index(nb, shape)))
    lines, segments, at = poly.lines, set(), 0
    while at < len(lines):
        n = lines[at]
        ids = lines[at + 1 : at + 1 + n]
        segments |= {
            (int(min(p, q)), int(max(p, q))) for p, q in zip(ids[:-1], ids[1:], strict=True)
        }
        at += n + 1
    assert segments == truth
    np.testing.assert_array_equal(poly.points, cp.reshape(-1, 3))
    assert int((poly.cell_data["kind"] == 0).sum()) == 12


def _orange(path: Path) -> np.ndarray:
    inp = oiio.ImageInput.open(str(path))
    img = np.asarray(inp.read_image(inp.spec().format))
    inp.close()
    rgb = img[..., :3].astype(float)
    return (rgb[..., 0] > 150) & (rgb[..., 1] > 60) & (rgb[..., 2] < 60)


def test_cli_render_draws_the_lattice(tmp_path, capsys):
    """`birffd render --lattice bump`: the orange wireframe appears (none without it), also
    inside the outer box, where the interior grid lines are."""
    bf.write_volume(tmp_path / "in.npy", vol())
    rc, _, err = cli(
        capsys,
        "render",
        tmp_path / "in.npy",
        "-o",
        tmp_path / "l.png",
        "--lattice",
        "bump",
        "--slices",
        "--size",
        "320,240",
        "-q",
    )
    assert rc == 0, err
    rc, _, err = cli(
        capsys,
        "render",
        tmp_path / "in.npy",
        "-o",
        tmp_path / "n.png",
        "--slices",
        "--size",
        "320,240",
        "-q",
    )
    assert rc == 0, err
    with_net, without = _orange(tmp_path / "l.png"), _orange(tmp_path / "n.png")
    assert without.sum() == 0 and with_net.sum() > 500
    # the same lattice without its interior lines draws fewer orange pixels
    outer = column_lattice((LO, HI), (1, 1, 1))
    render_volume(vol(), tmp_path / "o.png", ffd=outer, style="slices", window_size=(320, 240))
    ys, xs = np.nonzero(with_net)
    centre = with_net[ys.min() + 40 : ys.max() - 40, xs.min() + 40 : xs.max() - 40]
    ys, xs = np.nonzero(_orange(tmp_path / "o.png"))
    centre_outer = _orange(tmp_path / "o.png")[
        ys.min() + 40 : ys.max() - 40, xs.min() + 40 : xs.max() - 40
    ]
    assert centre.sum() > centre_outer.sum() + 50


# -------------------------------------------------------------------------- batch, keyframes


def test_keyframe_midpoint_of_column_lattices_stays_on_the_columns():
    rest = column_lattice((LO, HI), (3, 2, 2))
    bent = solve_lattice(column_vertices(), rest_box=(LO, HI), outside="identity")
    mid = interpolate(rest, bent, 0.5)
    np.testing.assert_allclose(
        mid.control_points[..., :2], rest.control_points[..., :2], atol=1e-12
    )
    np.testing.assert_allclose(
        mid.control_points[..., 2],
        (rest.control_points[..., 2] + bent.control_points[..., 2]) / 2,
        atol=1e-12,
    )
    assert_same_cells(mid, solve_lattice(mid.control_points, rest_box=(LO, HI), outside="identity"))
    assert mid.outside == "identity"


def test_keyframe_plane_lattices_interpolate_their_planes():
    """Between two plane lattices, every slab boundary of a frame is a plane whose unit
    normal is the normalised mean of the keyframes' (the 4-vectors are interpolated)."""
    a, b = plane_lattice(*tilted()), plane_lattice(*tilted(turn=0.08, shift=1.0))
    mid = interpolate(a, b, 0.5)
    assert mid.kind == "plane"
    for axis in range(3):
        for n in range(mid.control_points.shape[axis]):
            planes = [
                fit_plane(np.take(m.control_points, n, axis=axis).reshape(-1, 3))
                for m in (a, b, mid)
            ]
            assert planes[2][1] < 1e-9 * 30  # planar
            na, nb, nm = (p[0][1:] for p in planes)
            nb = nb if nb @ na > 0 else -nb
            want = (na + nb) / np.linalg.norm(na + nb)
            assert abs(abs(nm @ want) - 1) < 1e-9, (axis, n)
    # not the vertices' average: that one's boundaries are not planes
    avg = (a.control_points + b.control_points) / 2
    assert np.abs(mid.control_points - avg).max() > 1e-3


def test_keyframe_failure_names_the_time():
    def apex_lattice(v, top):
        cp = np.zeros((3, 3, 3, 3))
        for i, j in itertools.product(range(3), repeat=2):
            base = np.array([20.0 * i, 22.0 * j, 0.0])
            for k, h in enumerate(np.linspace(0, top, 3)):
                cp[i, j, k] = base + (np.asarray(v) - base) * (h + 0.03 * ((i, j, k) == (1,) * 3))
        return solve_lattice(cp)

    a, b = apex_lattice((20, 22, 200), 0.24), apex_lattice((60, -30, 100), 0.4)
    assert a.kind == b.kind == "column"
    with pytest.raises(KeyframeError, match=r"time 1 .*(cell|vertex) \("):
        frame_at([(0, a), (2, b)], 1.0)
    with pytest.raises(KeyframeError, match="different sizes"):
        frame_at([(0, a), (1, column_lattice((LO, HI), (3, 2, 2)))], 0.5)


def test_batch_lattice_job_and_animation(tmp_path):
    """A lattice job and an animation between two lattice files, through `run_batch` (and
    `run_warp_job`), equal `warp_volume` with the lattices built here."""
    v = vol()
    bf.write_volume(tmp_path / "in.npy", v)
    rest = column_lattice((LO, HI), (3, 2, 2))
    bent = solve_lattice(column_vertices(), rest_box=(LO, HI), outside="identity")
    save_lattice(tmp_path / "rest.json", rest)
    save_lattice(tmp_path / "bent.json", bent)
    job = WarpJob(
        0,
        "j",
        tmp_path / "in.npy",
        tmp_path / "bent.json",
        tmp_path / "j.npy",
        WarpOptions(backend="numpy"),
    )
    result = run_warp_job(job)
    truth = bf.warp_volume(v, bent, backend="numpy")
    np.testing.assert_allclose(result.output.data, truth.data, atol=1e-6)
    doc = {
        "jobs": [{"input": "in.npy", "lattice": "bump", "output": "bump.npy", "backend": "numpy"}],
        "animation": {
            "input": "in.npy",
            "frames": 3,
            "output": "f_%02d.npy",
            "render": "f_%02d.png",
            "render_style": "slices",
            "render_size": [160, 120],
            "backend": "numpy",
            "keyframes": [{"time": 0, "lattice": "rest.json"}, {"time": 1, "lattice": "bent.json"}],
        },
    }
    (tmp_path / "jobs.json").write_text(json.dumps(doc))
    summary = run_batch(tmp_path / "jobs.json", quiet=True)
    assert summary.success, summary.failed
    bump = load_lattice("bump").on_box((LO, HI))
    np.testing.assert_allclose(
        bf.read_volume(tmp_path / "bump.npy").data,
        bf.warp_volume(v, bump, backend="numpy").data,
        atol=1e-6,
    )
    cp = (rest.control_points + bent.control_points) / 2
    mid = solve_lattice(cp, rest_box=(LO, HI), outside="identity")
    frame = bf.read_volume(tmp_path / "f_01.npy")
    want = bf.warp_volume(v, mid, backend="numpy", like=bf.Grid.of(frame))
    np.testing.assert_allclose(frame.data, want.data, atol=1e-6)
    assert _orange(tmp_path / "f_01.png").sum() > 100  # the frame's lattice is drawn
