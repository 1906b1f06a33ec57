"""Real off-screen renders (pyvista/VTK, no mocks) and OpenImageIO MIP output."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import OpenImageIO as oiio
import pytest

from birffd_cl.apps.render import mip, net_polydata, render_volume, volume_to_imagedata
from birffd_cl.core.solver import BirationalFFD, solve
from birffd_cl.io.volume import Volume

W, H = 320, 240
N = 32
LO, HI = np.zeros(3), np.full(3, N - 1.0)

_PROBE = """
import numpy as np, pyvista as pv
p = pv.Plotter(off_screen=True, window_size=(32, 24))
p.add_mesh(pv.Sphere())
img = p.screenshot(return_img=True)
p.close()
assert img.shape[:2] == (24, 32) and img.std() > 1, img.shape
"""


@pytest.fixture(scope="module")
def offscreen_gl():
    """Fail with a clear message (instead of a VTK segfault) when no headless GL is available."""
    r = subprocess.run([sys.executable, "-c", _PROBE], capture_output=True, text=True, timeout=120)
    if r.returncode != 0:
        pytest.fail(
            f"pyvista cannot render off-screen (rc={r.returncode}). On Debian/Ubuntu install "
            "EGL + Mesa:\n  apt-get install -y --no-install-recommends libegl1 libgl1-mesa-dri\n"
            + r.stderr[-2000:],
            pytrace=False,
        )


class TrilinearNet:
    """Plain trilinear map (unit weights): reference for comparisons and broken-ffd doubles."""

    def __init__(self, control_points):
        self.control_points = np.asarray(control_points, dtype=float)
        assert self.control_points.shape == (2, 2, 2, 3)

    def forward(self, stu):
        stu = np.asarray(stu, dtype=float)
        s, t, u = (stu[:, i, None] for i in range(3))
        c = self.control_points
        return sum(
            (s if i else 1 - s) * (t if j else 1 - t) * (u if k else 1 - u) * c[i, j, k]
            for i in (0, 1)
            for j in (0, 1)
            for k in (0, 1)
        )


def _identity() -> BirationalFFD:
    return BirationalFFD.identity((LO, HI))


def _frustum() -> BirationalFFD:
    """Hexahedral net (type 1,1,1): the u=1 face shrunk to half size within its plane."""
    cp = np.array(_identity().control_points)
    cp[:, :, 1, :2] = 15.5 + 0.5 * (cp[:, :, 1, :2] - 15.5)
    return solve(cp)


def _quadric() -> BirationalFFD:
    """Type (1,1,2) net: the four side edges lie on lines through an apex, the u-faces are
    quadrics (control points moved along those lines, off-plane)."""
    apex = np.array([15.5, 15.5, 100.0])
    bottom = {(0, 0): 0.0, (1, 0): 4.0, (0, 1): -3.0, (1, 1): 1.0}
    top = {(0, 0): 31.0, (1, 0): 24.0, (0, 1): 36.0, (1, 1): 28.0}
    cp = np.zeros((2, 2, 2, 3))
    for (i, j), h0 in bottom.items():
        base = np.array([31.0 * i, 31.0 * j, 0.0])
        for k, h in ((0, h0), (1, top[i, j])):
            cp[i, j, k] = base + (apex - base) * h / apex[2]
    return solve(cp)


@pytest.fixture(scope="module")
def blob() -> Volume:
    z, y, x = np.mgrid[:N, :N, :N].astype(np.float32)
    data = np.exp(-((x - 16) ** 2 + (y - 12) ** 2 + (z - 16) ** 2) / 60.0)
    return Volume(data.astype(np.float32))


def _read(path) -> np.ndarray:
    inp = oiio.ImageInput.open(str(path))
    assert inp is not None, oiio.geterror()
    try:
        spec = inp.spec()
        img = inp.read_image(spec.format)
    finally:
        inp.close()
    assert img is not None
    return np.asarray(img)


def _assert_rendered(path, size=(W, H)) -> np.ndarray:
    assert path.is_file()
    img = _read(path)
    assert img.shape[:2] == (size[1], size[0])
    rgb = img[..., :3].astype(np.float64)
    assert rgb.std() > 5.0
    assert len(np.unique(rgb.reshape(-1, 3), axis=0)) > 50
    return rgb


def _no_temp_files(directory):
    return [p.name for p in directory.iterdir() if p.name.startswith(".")] == []


# ---------------------------------------------------------------------------------------------
# plotter renders (all need headless GL)

needs_gl = pytest.mark.usefixtures("offscreen_gl")


@needs_gl
@pytest.mark.parametrize("style", ["volume", "slices"])
def test_render_with_net(tmp_path, blob, style):
    out = render_volume(
        blob, tmp_path / f"{style}.png", ffd=_identity(), style=style, window_size=(W, H)
    )
    assert out == tmp_path / f"{style}.png"
    _assert_rendered(out)
    assert _no_temp_files(tmp_path)


@needs_gl
def test_volume_without_net(tmp_path, blob):
    rgb = _assert_rendered(render_volume(blob, tmp_path / "v.png", window_size=(W, H)))
    # grey blob on black, no orange net: channels are (nearly) equal
    assert np.abs(rgb[..., 0] - rgb[..., 2]).max() < 30


@needs_gl
@pytest.mark.parametrize("make", [_frustum, _quadric])
@pytest.mark.parametrize("style", ["volume", "slices"])
def test_image_changes_with_lattice(tmp_path, blob, style, make):
    a = _assert_rendered(
        render_volume(blob, tmp_path / "a.png", ffd=_identity(), style=style, window_size=(W, H))
    )
    b = _assert_rendered(
        render_volume(blob, tmp_path / "b.png", ffd=make(), style=style, window_size=(W, H))
    )
    changed = np.abs(a - b).max(axis=-1) > 40
    assert changed.mean() > 0.03
    assert np.abs(a - b).mean() > 3.0


@needs_gl
def test_render_is_reproducible(tmp_path, blob):
    a = _read(render_volume(blob, tmp_path / "a.png", ffd=_quadric(), window_size=(W, H)))
    b = _read(render_volume(blob, tmp_path / "b.png", ffd=_quadric(), window_size=(W, H)))
    assert np.abs(a.astype(int) - b.astype(int)).max() <= 2


@needs_gl
def test_camera_frames_large_net(tmp_path, blob):
    """A net far larger than the volume is framed: it spans most of the image, inside it."""
    big = BirationalFFD.identity(((-40.0, -40.0, -40.0), (100.0, 80.0, 60.0)))
    rgb = _read(
        render_volume(
            blob,
            tmp_path / "big.png",
            ffd=big,
            style="slices",
            window_size=(W, H),
            net_color="orange",
        )
    ).astype(int)
    orange = (rgb[..., 0] > 150) & (rgb[..., 1] > 60) & (rgb[..., 2] < 80)
    rows, cols = np.nonzero(orange)
    assert rows.size > 500
    assert rows.min() > 0 and cols.min() > 0 and rows.max() < H - 1 and cols.max() < W - 1
    assert (rows.max() - rows.min()) > 0.6 * H or (cols.max() - cols.min()) > 0.6 * W


@needs_gl
def test_multichannel_uses_requested_channel(tmp_path, blob):
    data = np.stack([np.zeros_like(blob.data), blob.data], axis=-1)
    vol = Volume(data)
    _assert_rendered(render_volume(vol, tmp_path / "c1.png", channel=1, window_size=(W, H)))
    with pytest.raises(ValueError):
        render_volume(vol, tmp_path / "c5.png", channel=5)


@needs_gl
def test_failure_leaves_no_output(tmp_path, blob):
    class Broken(TrilinearNet):
        def forward(self, stu):
            raise RuntimeError("boom")

    target = tmp_path / "x.png"
    with pytest.raises(RuntimeError, match="boom"):
        render_volume(blob, target, ffd=Broken(_identity().control_points), window_size=(W, H))
    assert not target.exists() and _no_temp_files(tmp_path)

    target.write_bytes(b"old")
    with pytest.raises(RuntimeError):
        render_volume(blob, target, ffd=Broken(_identity().control_points), window_size=(W, H))
    assert target.read_bytes() == b"old" and _no_temp_files(tmp_path)


def test_bad_arguments(tmp_path, blob):
    with pytest.raises(ValueError):
        render_volume(blob, tmp_path / "a.png", style="iso")
    with pytest.raises(ValueError):
        render_volume(blob, tmp_path / "a.exr", style="volume")
    with pytest.raises(ValueError):
        render_volume(blob, tmp_path / "a.jpg", style="mip")
    with pytest.raises(ValueError):
        render_volume(blob, tmp_path / "a.png", style="mip", ffd=_identity())
    with pytest.raises(ValueError):
        render_volume(blob, tmp_path / "a.png", style="mip", axis="w")
    with pytest.raises(FileNotFoundError):
        render_volume(blob, tmp_path / "missing" / "a.png")
    assert list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------------------------------------
# geometry


def test_imagedata_world_placement_and_order():
    data = np.arange(4 * 5 * 6, dtype=np.float32).reshape(4, 5, 6)  # (z, y, x)
    grid = volume_to_imagedata(Volume(data, spacing=(0.5, 2.0, 3.0), origin=(1.0, -2.0, 7.0)))
    assert grid.dimensions == (6, 5, 4)
    np.testing.assert_allclose(grid.bounds, (1.0, 3.5, -2.0, 6.0, 7.0, 16.0))
    pid = grid.find_closest_point((1.0 + 0.5 * 3, -2.0 + 2.0 * 4, 7.0 + 3.0 * 2))
    assert grid.point_data["values"][pid] == data[2, 4, 3]


def test_net_polydata_identity():
    n, samples = 9, 32
    net = net_polydata(_identity(), n=n, samples=samples)
    n_lines = 12 + 12 * (n - 2)
    assert net.n_lines == n_lines and net.n_points == n_lines * samples
    assert (net.cell_data["kind"] == 0).sum() == 12
    pts = np.asarray(net.points)
    on_face = np.isclose(pts, 0.0) | np.isclose(pts, N - 1.0)
    assert on_face.any(axis=1).all()
    np.testing.assert_allclose(net.bounds, (0, N - 1, 0, N - 1, 0, N - 1))


@pytest.mark.parametrize("make", [_frustum, _quadric])
def test_net_polydata_follows_forward(make):
    ffd = make()
    net = net_polydata(ffd, n=5, samples=16)
    pts = np.asarray(net.points)
    # every sample is the image of a point on the boundary of the parameter cube
    stu = ffd.inverse(pts)
    np.testing.assert_allclose(ffd.forward(stu), pts, atol=1e-6)
    on_boundary = np.isclose(stu, 0.0, atol=1e-6) | np.isclose(stu, 1.0, atol=1e-6)
    assert on_boundary.any(axis=1).all()
    # the 12 edges pass through the 8 control points (corners are interpolated)
    edges = np.asarray(net.extract_cells(net.cell_data["kind"] == 0).points)
    corners = ffd.control_points.reshape(-1, 3)
    d = np.linalg.norm(edges[:, None] - corners[None], axis=-1)
    assert (d.min(axis=0) < 1e-9).all()
    with pytest.raises(ValueError):
        net_polydata(ffd, n=1)


def test_net_polydata_uses_rational_map():
    """The quadric net is not the plain trilinear one with the same control points."""
    q = _quadric()
    assert q.kind == "112"
    a = np.asarray(net_polydata(q).points)
    b = np.asarray(net_polydata(TrilinearNet(q.control_points)).points)
    assert np.abs(a - b).max() > 0.5


def test_net_polydata_rejects_bad_forward():
    class Bad(TrilinearNet):
        def forward(self, stu):
            return np.zeros((len(stu), 2))

    with pytest.raises(ValueError):
        net_polydata(Bad(_identity().control_points))


# ---------------------------------------------------------------------------------------------
# MIP


@pytest.fixture(scope="module")
def one_voxel() -> Volume:
    data = np.zeros((8, 10, 12), np.float32)  # (z, y, x)
    data[5, 3, 7] = 7.25
    return Volume(data)


@pytest.mark.parametrize(
    ("axis", "shape", "pos"),
    [("z", (10, 12), (3, 7)), ("y", (8, 12), (5, 7)), ("x", (8, 10), (5, 3))],
)
def test_mip_exr_keeps_float_values(tmp_path, one_voxel, axis, shape, pos):
    proj = mip(one_voxel, axis=axis)
    assert proj.shape == shape and proj[pos] == 7.25
    img = _read(render_volume(one_voxel, tmp_path / "m.exr", style="mip", axis=axis))
    assert img.dtype == np.float32 and img.shape == (*shape, 1)
    expected = np.zeros(shape, np.float32)
    expected[pos] = 7.25
    np.testing.assert_array_equal(img[..., 0], expected)


def test_mip_png_normalised(tmp_path, one_voxel):
    img = _read(render_volume(one_voxel, tmp_path / "m.png", style="mip"))
    assert img.dtype == np.uint16 and img.shape == (10, 12, 1)
    assert img[3, 7, 0] == 65535 and np.count_nonzero(img) == 1

    img = _read(render_volume(one_voxel, tmp_path / "c.png", style="mip", clim=(0.0, 14.5)))
    assert img[3, 7, 0] == 32768

    u8 = Volume((one_voxel.data * 20).astype(np.uint8))
    img = _read(render_volume(u8, tmp_path / "u8.png", style="mip"))
    assert img.dtype == np.uint8 and img[3, 7, 0] == 255 and np.count_nonzero(img) == 1
    assert _no_temp_files(tmp_path)


def test_mip_multichannel_and_nan(tmp_path):
    data = np.zeros((4, 5, 6, 2), np.float32)
    data[1, 2, 3, 1] = 3.0
    data[0, 0, 0, 0] = np.nan
    vol = Volume(data)
    assert mip(vol).max() == 0.0  # channel 0 by default; NaN ignored
    np.testing.assert_array_equal(mip(vol, channel=1)[2, 3], 3.0)
    img = _read(render_volume(vol, tmp_path / "m.exr", style="mip", channel=1))
    assert img[2, 3, 0] == 3.0 and np.isfinite(img).all()


def test_missing_gl_is_a_clear_error_not_a_crash(tmp_path):
    """With no usable GL (EGL pointed at nothing), rendering raises instead of crashing."""
    code = (
        "import numpy as np, birffd_cl as bf\n"
        "from birffd_cl.apps.render import RenderUnavailableError, render_volume\n"
        "v = bf.Volume(np.zeros((4, 4, 4), np.float32))\n"
        "try:\n"
        f"    render_volume(v, {str(tmp_path / 'x.png')!r})\n"
        "except RenderUnavailableError as e:\n"
        "    print('CLEAR', e)\n"
        f"render_volume(v, {str(tmp_path / 'm.png')!r}, style='mip')\n"
        "print('MIP OK')\n"
    )
    env = {
        **os.environ,
        "__EGL_VENDOR_LIBRARY_FILENAMES": "/nonexistent.json",
        "LIBGL_DRIVERS_PATH": "/nonexistent",
        "DISPLAY": "",
    }
    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=180
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "MIP OK" in proc.stdout
    if "CLEAR" not in proc.stdout:
        pytest.skip("this machine still renders with GL hidden; nothing to check")
    assert "libegl1" in proc.stdout
    assert not (tmp_path / "x.png").exists()


@needs_gl
def test_slices_colour_bar(tmp_path, blob):
    """`scalar_bar` draws a bar at the right edge: the grey ramp appears there (the plain
    slices leave the right eighth black) and nothing else moves much."""
    kw = dict(style="slices", window_size=(W, H))
    plain = _assert_rendered(render_volume(blob, tmp_path / "a.png", **kw))
    bar = _assert_rendered(render_volume(blob, tmp_path / "b.png", scalar_bar="value", **kw))
    right = slice(int(0.86 * W), int(0.92 * W))
    assert plain[:, right].max() < 10
    column = bar[int(0.2 * H) : int(0.8 * H), right].mean(axis=(1, 2))
    assert column.max() - column.min() > 100  # a ramp from black to white
    assert np.abs(plain[:, : int(0.8 * W)] - bar[:, : int(0.8 * W)]).mean() < 1.0


def test_demo_mip_window_is_a_percentile_window_of_a_slab():
    from birffd_cl.apps.demo import MIP_PERCENTILES, slab_mip_window
    from birffd_cl.apps.phantom import shepp_logan_3d

    data = shepp_logan_3d((30, 32, 34))
    data[15, 16:18, 16:18] = 5.0  # 4 hot pixels of 1088 (0.37%): above the window
    vol = Volume(data, (1.0, 2.0, 0.5))
    slab, kw = slab_mip_window(vol)
    assert slab.shape == (10, 32, 34) and slab.spacing == vol.spacing
    np.testing.assert_array_equal(slab.data, vol.data[10:20])
    proj = slab.data.max(axis=0)
    lo, hi = kw["clim"]
    assert (lo, hi) == tuple(np.percentile(proj, MIP_PERCENTILES)) == (0.0, 1.0)
    assert np.mean(proj > hi) <= 1 - MIP_PERCENTILES[1] / 100 + 1 / proj.size  # clipped
    assert np.mean(proj > 0.15) > 0.3  # the brain, not just the skull, is in the window
