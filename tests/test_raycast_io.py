"""The ray marcher's camera, transfer functions, image files, command line and benchmark.

Truths: matplotlib's colormaps, the emission-absorption law `1 - (1 - a)^L` over a
constant slab, the camera's own geometry, OpenImageIO reading the files back.
"""

from __future__ import annotations

import matplotlib
import numpy as np
import OpenImageIO as oiio
import pytest

import birffd_cl as bf
from birffd_cl.apps.cli import main
from birffd_cl.core.camera import Camera
from birffd_cl.core.grid import Grid
from birffd_cl.core.transfer import Transfer
from birffd_cl.io.image import read_image, write_image


def test_presets_window_and_clim():
    bone = Transfer.preset("ct-bone", window=(400.0, 1000.0))
    assert bone.clim == (-100.0, 900.0)
    assert Transfer.preset("ct-soft", clim=(-160, 240)).clim == (-160.0, 240.0)
    assert Transfer.preset("ct-bone").clim == (-200.0, 1800.0)  # Hounsfield units
    data = np.linspace(0.0, 200.0, 1001)
    mri = Transfer.preset("mri", data=data)
    np.testing.assert_allclose(mri.clim, np.percentile(data, (1.0, 99.5)))
    labels = Transfer.preset("labels", data=np.array([0, 3, 7]))
    assert labels.labels and len(labels.table) == 8 and labels.table[0, 3] == 0
    assert np.all(labels.table[1:, 3] == 1)
    with pytest.raises(ValueError, match="unknown transfer preset"):
        Transfer.preset("ct-lung")
    with pytest.raises(ValueError, match="clim or window"):
        Transfer.preset("ct-bone", clim=(0, 1), window=(0, 1))
    with pytest.raises(ValueError, match="width"):
        Transfer.preset("ct-bone", window=(0, 0))


def test_colormap_colours_and_opacity_ramp():
    tf = Transfer.from_cmap(
        "viridis", clim=(10.0, 20.0), opacity=((0.0, 0.0), (0.5, 0.2), (1.0, 0.2))
    )
    cm = matplotlib.colormaps["viridis"]
    rgba = tf.lookup(np.array([10.0, 20.0, 5.0, 25.0, 12.5]))
    np.testing.assert_allclose(rgba[0, :3], cm(0.0)[:3], atol=1e-6)
    np.testing.assert_allclose(rgba[1, :3], cm(1.0)[:3], atol=1e-6)
    np.testing.assert_allclose(rgba[2], rgba[0])  # below the range: the first entry
    np.testing.assert_allclose(rgba[3], rgba[1])
    np.testing.assert_allclose(rgba[4, 3], 0.1, atol=1e-3)  # a quarter up the ramp
    # opacity per voxel corrected for the step: two half steps absorb as one voxel
    half = tf.for_step(0.5)[:, 3].astype(float)
    np.testing.assert_allclose((1 - half) ** 2, 1 - tf.table[:, 3], atol=1e-6)


def test_composite_of_a_constant_slab_is_the_absorption_law():
    """Parallel rays through a constant volume of opacity a per voxel: alpha is
    `1 - (1 - a)^(step * samples)`, whatever the step."""
    grid = Grid((10, 4, 5))
    vol = bf.Volume(np.ones(grid.shape, np.float32), grid.spacing, grid.origin)
    a = 0.05
    tf = Transfer(np.array([[1.0, 0.5, 0.25, a]] * 2), (0.0, 2.0))
    cam = Camera.along("z", grid)
    for step in (1.0, 0.5, 0.25):
        img = bf.raycast(vol, camera=cam, mode="composite", transfer=tf, step=step, shading=False)
        t = np.arange(0, 40 / step) * step - 1.0  # sample z from the start, one voxel before
        count = np.count_nonzero((t >= -0.5) & (t <= 9.5))
        alpha = 1 - (1 - a) ** (step * count)
        np.testing.assert_allclose(img[..., 3], alpha, rtol=1e-5)
        np.testing.assert_allclose(
            img[..., :3], alpha * np.ones((4, 5, 1)) * [1.0, 0.5, 0.25], rtol=1e-5
        )


def test_camera_geometry():
    lo, hi = np.zeros(3), np.array([10.0, 20.0, 30.0])
    cam = Camera.orbit((lo, hi), 0.0, 0.0, 2.0)
    centre = (lo + hi) / 2
    assert cam.focal_point == tuple(centre)
    radius = np.linalg.norm(hi - lo) / 2
    np.testing.assert_allclose(
        cam.position, centre - [0, radius / np.sin(np.radians(15)) / 2, 0], atol=1e-9
    )
    fwd, right, up = cam.basis()
    np.testing.assert_allclose((fwd, right, up), [(0, 1, 0), (1, 0, 0), (0, 0, 1)], atol=1e-12)
    eye, p00, du, dv = cam.pixel_grid((3, 3))
    np.testing.assert_allclose(p00 + du + dv - eye, fwd, atol=1e-12)  # the centre pixel
    assert Camera.orbit([0, 1, 0, 1, 0, 1], 90, 0).position[0] > 1  # VTK's 6 numbers
    with pytest.raises(ValueError, match="parallel"):
        Camera((0, 0, 0), (0, 0, 1), (0, 0, 2))
    with pytest.raises(ValueError, match="differ"):
        Camera((0, 0, 0), (0, 0, 0), (0, 1, 0))
    with pytest.raises(ValueError, match="axis"):
        Camera.along("w", Grid((2, 2, 2)))


def test_bad_render_options_are_refused():
    vol = bf.Volume(np.zeros((4, 4, 4), np.float32))
    for kw, match in (
        (dict(mode="xray"), "mode"),
        (dict(step=0.0), "step"),
        (dict(order=2), "order"),
        (dict(background=(0, 0, 0)), "background"),
        (dict(size=(0, 10)), "size"),
        (dict(backend="cuda"), "backend"),
        (dict(transfer=3), "transfer"),
    ):
        with pytest.raises((ValueError, TypeError), match=match):
            bf.raycast(vol, **kw)
    with pytest.raises(ValueError, match="channel"):
        bf.raycast(np.zeros((4, 4, 4, 2), np.float32))


def test_image_files(tmp_path):
    img = np.zeros((6, 8, 4), np.float32)
    img[..., 0], img[..., 3] = 0.25, 0.5  # premultiplied: straight red 0.5 at alpha 0.5
    write_image(tmp_path / "a.exr", img)
    back = read_image(tmp_path / "a.exr")
    np.testing.assert_array_equal(back, img)  # EXR keeps associated alpha as it is
    write_image(tmp_path / "a.png", img, bits=16)
    spec = oiio.ImageInput.open(str(tmp_path / "a.png"))
    assert spec.spec().format == oiio.UINT16 and spec.spec().nchannels == 4
    spec.close()
    png = read_image(tmp_path / "a.png")
    np.testing.assert_allclose(png[..., 3], 0.5, atol=1 / 65535)
    mip = np.array([[0.0, 1.0], [np.nan, 2.0]], np.float32)
    write_image(tmp_path / "m.png", mip)
    np.testing.assert_allclose(
        read_image(tmp_path / "m.png")[..., 0], [[0, 0.5], [0, 1]], atol=1 / 255
    )
    with pytest.raises(ValueError, match="bits"):
        write_image(tmp_path / "b.png", img, bits=12)
    assert not (tmp_path / "b.png").exists()


@pytest.fixture
def volume_file(tmp_path):
    from birffd_cl.apps.phantom import shepp_logan_3d

    path = tmp_path / "in.nii.gz"
    bf.write_volume(path, bf.Volume(shepp_logan_3d((20, 22, 24)).astype(np.float32)))
    return path


def test_cli_render_deformed_without_resampling(tmp_path, capsys, volume_file):
    out = tmp_path / "r.png"
    args = ["render", volume_file, "-o", out, "--deform", "bump", "--size", "64,48"]
    assert main([str(a) for a in args + ["--camera", "40,25,1.2", "--window", "0.5,1"]]) == 0
    assert "deformed by bump" in capsys.readouterr().out
    img = read_image(out)
    assert img.shape == (48, 64, 4) and img[..., 3].max() > 0.2
    exr = tmp_path / "r.exr"
    assert (
        main(
            [
                str(a)
                for a in [
                    "render",
                    volume_file,
                    "-o",
                    exr,
                    "--mode",
                    "iso",
                    "--iso",
                    "0.15",
                    "--size",
                    "32,24",
                    "-q",
                ]
            ]
        )
        == 0
    )
    img = read_image(exr)
    assert img.shape == (24, 32, 4) and set(np.unique(img[..., 3])) <= {0.0, 1.0}
    mip = tmp_path / "m.png"
    assert main([str(a) for a in ["render", volume_file, "-o", mip, "--mip", "-q"]]) == 0
    proj = read_image(mip)[..., 0]
    data = bf.read_volume(volume_file).data
    np.testing.assert_allclose(proj, data.max(axis=0) / data.max(), atol=1 / 65535)
    x = tmp_path / "x.png"
    for bad in (["--camera", "1,2,0"], ["--step", "0"], ["--mode", "x"]):
        with pytest.raises(SystemExit) as exc:  # argparse: one line, status 2
            main([str(a) for a in ["render", volume_file, "-o", x, *bad]])
        assert exc.value.code == 2
    for bad in (["--transfer", "nope"], ["--engine", "opencl", "--slices"]):
        assert main([str(a) for a in ["render", volume_file, "-o", x, *bad]]) == 2
    assert not (tmp_path / "x.png").exists()


def test_render_bench_quick():
    from birffd_cl.bench.render_bench import format_row, run_render_bench

    rows = run_render_bench(quick=True, repeats=1, out=open("/dev/null", "w"))  # noqa: SIM115
    assert {(r["volume"], r["deformation"]) for r in rows} == {
        ("smooth", "bend"),
        ("smooth", "lattice"),
    }
    for r in rows:
        assert r["direct_fps"] > 0 and r["samples_per_frame"] > 0 and 0 <= r["early_share"] <= 1
        assert "fps" in format_row(r)


def test_net_drawn_with_depth(tmp_path, capsys, volume_file):
    from birffd_cl.engine.overlay import draw_net, project
    from tests.test_raycast import identity_ffd

    grid = Grid((24, 24, 24))
    cam = Camera.along("z", grid)
    voxel = np.array([[3.0, 2.0, 5.0]])  # world = index here
    px, depth = project(cam, cam.size, voxel)
    np.testing.assert_allclose(px, [[3.0, 2.0]], atol=1e-9)  # pixel centres on voxel centres
    np.testing.assert_allclose(depth, [6.0])  # rays start one voxel before the grid
    x = grid.world_points()
    ball = (((x - 11.5) ** 2).sum(-1) < 8.0**2).astype(np.float32)
    vol = bf.Volume(ball, grid.spacing, grid.origin)
    orbit = Camera.orbit(grid, 30, 20, 1.0)
    stats = bf.RenderStats()
    tf = Transfer(np.array([[0.5, 0.5, 0.5, 1.0]] * 2), (0.0, 1.0))
    img = bf.raycast(
        vol,
        camera=orbit,
        size=(64, 64),
        mode="iso",
        iso=0.5,
        transfer=tf,
        shading=False,
        background=(0, 0, 0, 1),
        stats=stats,
    )
    assert np.isfinite(stats.depth).sum() == (img[..., 0] > 0.25).sum()
    drawn = draw_net(img, identity_ffd(grid), orbit, stats.depth, color=(1.0, 0.0, 0.0), behind=0.3)
    full = np.all(np.isclose(drawn[..., :3], [1, 0, 0]), axis=-1)
    dimmed = np.all(np.isclose(drawn[..., :3], [0.3 + 0.7 * 0.5, 0.35, 0.35]), axis=-1)
    assert full.sum() > 50  # the box's edges in front of the ball or beside it
    assert dimmed.sum() > 5  # its hidden edge behind the ball shows through
    assert np.all(np.isfinite(stats.depth[dimmed]))  # only over the ball
    out = tmp_path / "net.png"
    args = ["render", volume_file, "-o", out, "--engine", "opencl", "--lattice", "bump", "-q"]
    assert main([str(a) for a in args + ["--size", "48,36"]]) == 0
    assert read_image(out).shape == (36, 48, 4)


def test_render_bench_vtk_frame_is_rendered_anew():
    """The baseline renders every frame: after one deformation, a second one's VTK picture
    matches the direct render of the second (an independent renderer), not the first's."""
    pytest.importorskip("pyvista")
    from birffd_cl.bench.render_bench import VTKFrame, cases, deformations, image_difference

    case = cases(quick=True)[0]
    bend = deformations(case.volume)["bend"]
    lo, hi = Grid.of(case.volume).world_box()
    corners = np.stack(np.meshgrid(*zip(lo, hi, strict=True), indexing="ij"), axis=-1)
    first = bf.solve((lo + hi) / 2 + 0.5 * (corners - (lo + hi) / 2), rest_box=(lo, hi))
    lo, hi = bend.bounds()
    camera = Camera.orbit((lo, hi), 30.0, 20.0, 1.0)
    size = (64, 64)
    kw = dict(camera=camera, size=size, mode=case.mode, transfer=case.transfer, step=0.5)
    want = bf.raycast(case.volume, bend, shading=False, **kw)
    other = bf.raycast(case.volume, first, shading=False, **kw)
    try:
        vtk = VTKFrame(case, camera, size)
    except Exception as exc:  # no off-screen GL here
        pytest.skip(f"no VTK off-screen render: {exc}")
    try:
        vtk(first)
        got = vtk(bend)
    finally:
        vtk.close()
    # Measured 8e-4 at 512² and 2e-3 here (sampling and colour-table rounding differ);
    # the first deformation's picture is 0.023 away.
    assert image_difference(got, want) < 0.006
    assert image_difference(got, other) > 0.015
