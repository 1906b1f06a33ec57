"""An animation's `render` table: frames ray-marched directly through each frame's
deformation (real OpenCL, real image files), resumable, with clear errors."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest

import birffd_cl as b
from birffd_cl.apps.batch import BatchFileError, load_jobs, run_batch
from birffd_cl.apps.cli import main
from birffd_cl.core.keyframes import frame_at
from birffd_cl.io.image import read_image, write_image
from tests.test_batch import bent_box, box_of, write_jobs

N = 32
SIZE = (64, 48)
FRAMES = 3


@pytest.fixture
def scene(tmp_path):
    """A 32³ smooth volume and two keyframe nets around it."""
    root = tmp_path / "scene"
    root.mkdir()
    z, y, x = np.meshgrid(*(np.linspace(-1, 1, N),) * 3, indexing="ij")
    blob = np.exp(-3 * ((x - 0.2) ** 2 + y**2 + (z + 0.1) ** 2)) + 0.5 * (x > 0.4)
    vol = b.Volume(blob.astype(np.float32), spacing=(1.0, 1.2, 0.8), origin=(2.0, -1.0, 0.5))
    b.write_volume(root / "in.npy", vol)
    lo, hi = box_of(vol)
    keys = [bent_box(lo, hi), bent_box(lo, hi, tilt=-0.2, shift=-0.2)]
    b.save_lattice(root / "a.json", keys[0])
    b.save_lattice(root / "b.json", keys[1])
    return root, vol, keys


def animation(render, **extra):
    return {
        "animation": {
            "input": "in.npy",
            "frames": FRAMES,
            "keyframes": [{"time": 0, "lattice": "a.json"}, {"time": 1, "lattice": "b.json"}],
            "render": render,
            **extra,
        }
    }


def frames_and_bounds(keys):
    """Every frame's deformation and the box around all of them (the camera's)."""
    ffds = [frame_at(list(zip((0.0, 1.0), keys, strict=True)), t) for t in (0, 0.5, 1)]
    boxes = [f.bounds() for f in ffds]
    lo = np.min([lo for lo, _ in boxes], axis=0)
    hi = np.max([hi for _, hi in boxes], axis=0)
    return ffds, (lo, hi)


def test_orbit_frames_equal_raycast(scene):
    root, vol, keys = scene
    render = {
        "size": list(SIZE),
        "transfer": "magma",
        "step": 0.75,
        "camera": {"orbit": {"start": 0, "end": 90}, "elevation": 20, "zoom": 1.1},
        "images": "shots/f%02d.exr",
        "video": False,
    }
    summary = run_batch(write_jobs(root, animation(render)), quiet=True)
    assert summary.failed == [] and len(summary.ok) == FRAMES
    assert sorted(p.name for p in (root / "shots").iterdir()) == ["f00.exr", "f01.exr", "f02.exr"]
    assert not (root / "frames").exists()  # no warped volume written
    ffds, bounds = frames_and_bounds(keys)
    opts = dict(size=SIZE, transfer="magma", step=0.75)
    images = []
    for n, (ffd, az) in enumerate(zip(ffds, (0.0, 45.0, 90.0), strict=True)):
        cam = b.Camera.orbit(bounds, az, 20.0, 1.1)
        want = b.raycast(vol, ffd, camera=cam, **opts)
        got = read_image(root / f"shots/f{n:02d}.exr")
        assert got.shape == (SIZE[1], SIZE[0], 4)
        np.testing.assert_array_equal(got, want)  # the same code path: bitwise
        images.append(got)
    # The camera moves: the middle frame from the first frame's camera looks different.
    still = b.raycast(vol, ffds[1], camera=b.Camera.orbit(bounds, 0.0, 20.0, 1.1), **opts)
    assert np.abs(still - images[1]).max() > 0.1
    assert images[1][..., 3].max() > 0.2  # something is drawn


def test_fixed_camera_png_sequence_resumes(scene):
    root, vol, keys = scene
    render = {
        "size": list(SIZE),
        "mode": "mip",
        "window": [0.6, 1.2],
        "camera": {"azimuth": 30, "elevation": 10},
        "video": False,
    }
    jobs = write_jobs(root, animation(render))
    assert len(run_batch(jobs, quiet=True).ok) == FRAMES
    pngs = [root / f"frames/{n:04d}.png" for n in range(FRAMES)]
    assert sorted((root / "frames").iterdir()) == pngs
    ffds, bounds = frames_and_bounds(keys)
    cam = b.Camera.orbit(bounds, 30.0, 10.0)  # the same camera in every frame
    mip = b.raycast(vol, ffds[2], camera=cam, size=SIZE, mode="mip", window=(0.6, 1.2))
    write_image(root / "want.png", mip, bits=16, clim=(0.0, 1.2))
    np.testing.assert_array_equal(read_image(pngs[2]), read_image(root / "want.png"))
    again = run_batch(jobs, quiet=True)
    assert again.ok == [] and len(again.skipped) == FRAMES
    pngs[1].unlink()
    assert run_batch(jobs, quiet=True).ok == ["animation frame 1 (t=0.5)"]
    render["step"] = 1.0  # a changed option redoes every frame
    assert len(run_batch(write_jobs(root, animation(render)), quiet=True).ok) == FRAMES


def test_render_table_with_volumes(scene):
    root, _, _ = scene
    doc = animation({"size": [32, 24], "video": False}, output="vols/%d.npy")
    assert run_batch(write_jobs(root, doc), quiet=True).failed == []
    assert len(list((root / "vols").glob("*.npy"))) == FRAMES
    assert len(list((root / "frames").glob("*.png"))) == FRAMES


@pytest.mark.skipif(
    importlib.util.find_spec("imageio_ffmpeg") is None, reason="imageio-ffmpeg not installed"
)
def test_mp4(scene):
    root, _, _ = scene
    render = {"size": [63, 47], "transfer": "magma"}  # odd sizes: padded to even
    check_video(root, write_jobs(root, animation(render, name="spin")))


def check_video(root, jobs) -> None:
    """`jobs` (63 x 47 frames in frames/, video spin.mp4) makes the MP4 of its frames:
    each decoded frame nearest its own PNG; a rerun skips it."""
    import imageio_ffmpeg

    summary = run_batch(jobs, quiet=True)
    assert summary.failed == [] and summary.ok[-1] == "spin video"
    reader = imageio_ffmpeg.read_frames(str(root / "spin.mp4"))
    meta = next(reader)
    decoded = [np.frombuffer(f, np.uint8).reshape(48, 64, 3) for f in reader]
    assert tuple(meta["size"]) == (64, 48) and len(decoded) == FRAMES
    pngs = [read_image(root / f"frames/{n:04d}.png")[..., :3] * 255 for n in range(FRAMES)]
    err = np.array([[np.abs(f[:47, :63] - p).mean() for p in pngs] for f in decoded])
    # lossy H.264 (measured 0.55-0.64 of 255 on average): each frame nearest its own PNG
    assert np.all(np.diag(err) < 1.5) and np.all(err.argmin(axis=1) == np.arange(FRAMES))
    assert run_batch(jobs, quiet=True).skipped[-1] == "spin video"


@pytest.mark.parametrize(
    "render, extra, match",
    [
        ({"mode": "volume"}, {}, r"render\.mode: must be one of"),
        ({"size": [64]}, {}, r"render\.size: must be a list of 2"),
        ({"step": 0}, {}, r"render\.step: must be in \[0\.01, 16\]"),
        ({"transfer": "nope"}, {}, r"'nope' is neither a preset"),
        ({"window": [1, -2]}, {}, r"render\.window\[1\]: must be > 0"),
        ({"camera": {"azimuth": 0, "orbit": {"start": 0, "end": 1}}}, {}, "not both"),
        ({"camera": {"orbit": {"start": 0}}}, {}, r"missing required field\(s\) 'end'"),
        ({"camera": {"zoom": -1}}, {}, r"camera\.zoom: must be > 0"),
        ({"images": "frames/x.jpg"}, {}, "exactly one %d-style field"),
        ({"iso": 0.5}, {}, "only with mode = 'iso'"),
        ({"fov": 30}, {}, r"unknown field\(s\) 'fov'"),
        ({"video": "a.avi"}, {}, r"must end in \.mp4"),
        ({"net": True, "mode": "mip"}, {}, "a MIP has no depth"),
        ({"net": 1}, {}, r"render\.net: must be true or false"),
        ({"net_colour": [1, 0, 0]}, {}, r"render\.net_colour: only with net = true"),
        ({"net": True, "net_colour": [1, 2, 0]}, {}, r"net_colour\[1\]: must be in \[0, 1\]"),
        ({"net": True, "net_colour": [1, 0]}, {}, r"net_colour: must be \[r, g, b\]"),
        ({"net": True, "net_behind": -0.5}, {}, r"net_behind: must be in \[0, 1\]"),
        ({"scheduler": "threads"}, {}, "'threads' is not a cluster"),
        ({"scheduler": "myhost"}, {}, r"render\.scheduler: expected 'local' or a scheduler"),
        ({"workers": 0}, {}, r"render\.workers: must be >= 1"),
        ({}, {"render_size": [64, 48]}, "'render_size' belong to render = PATTERN"),
        (None, {}, "missing required field 'output'"),
    ],
)
def test_bad_render_options(scene, capsys, render, extra, match):
    root, _, _ = scene
    doc = animation(render, **extra)
    if render is None:
        del doc["animation"]["render"]
    jobs = write_jobs(root, doc)
    with pytest.raises(BatchFileError, match=match):
        load_jobs(jobs)
    assert main(["batch", str(jobs)]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and err.startswith("birffd batch: error: ")


# --------------------------------------------------------------------------- the net


NET = (0.0, 1.0, 0.0)
BEHIND = 0.25


def net_pixels(camera, size, ffd, samples=400):
    """Pixels `(H, W)` bool within one pixel of the projected net edges, from the pixel
    rays: a point P is seen in pixel (i, j) where P - eye = t (p00 - eye + j du + i dv),
    a 3x3 linear solve per point (not the overlay's projection)."""
    w, h = size
    eye, p00, du, dv = camera.pixel_grid(size)
    cp = np.asarray(ffd.control_points, float)
    ends = []
    for axis in range(3):
        a = np.moveaxis(cp, axis, 0)
        ends.append(np.stack([a[:-1], a[1:]], axis=-2).reshape(-1, 2, 3))
    ends = np.concatenate(ends)
    u = np.linspace(0, 1, samples)[None, :, None]
    pts = (ends[:, :1] + u * (ends[:, 1:] - ends[:, :1])).reshape(-1, 3)
    m = np.stack([p00 - eye, du, dv], axis=1)
    t, tj, ti = np.linalg.solve(m, (pts - eye).T)
    j, i = np.rint(tj / t).astype(int), np.rint(ti / t).astype(int)
    mask = np.zeros((h + 2, w + 2), bool)
    ok = (t > 0) & (j >= -1) & (j <= w) & (i >= -1) & (i <= h)
    mask[i[ok] + 1, j[ok] + 1] = True
    near = np.zeros_like(mask)
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            near |= np.roll(np.roll(mask, di, 0), dj, 1)
    return near[1:-1, 1:-1]


def test_net_drawn_with_depth(scene):
    """`net = true`: the frame's deformed net over the iso surface. Pixels far from the
    projected edges are bitwise the plain frame's; where the net passes in front of the
    surface (or over the background) it is the net's colour, behind the surface it shows
    through at `net_behind`."""
    root, vol, keys = scene
    plain = {
        "size": [48, 40],
        "mode": "iso",
        "iso": 0.5,
        "camera": {"azimuth": 35, "elevation": 25, "zoom": 0.9},
        "images": "plain/%02d.exr",
        "video": False,
    }
    net = {**plain, "images": "net/%02d.exr", "net": True, "net_colour": list(NET)}
    net["net_behind"] = BEHIND
    for render in (plain, net):
        assert len(run_batch(write_jobs(root, animation(render)), quiet=True).ok) == FRAMES
    ffds, bounds = frames_and_bounds(keys)
    cam = b.Camera.orbit(bounds, 35.0, 25.0, 0.9)
    colour = np.array([*NET, 1.0], np.float32)
    for n, ffd in enumerate(ffds):
        a = read_image(root / f"plain/{n:02d}.exr")
        got = read_image(root / f"net/{n:02d}.exr")
        near = net_pixels(cam, (48, 40), ffd)
        changed = np.any(got != a, axis=-1)
        assert changed.sum() > 40  # the net is drawn: a frame with net = true differs
        np.testing.assert_array_equal(got[~near], a[~near])  # far from it: bitwise plain
        front = np.all(got == colour, axis=-1)
        blended = changed & ~front
        empty = a[..., 3] == 0  # no surface there: nothing to hide the net
        assert front.sum() > 10 and not (changed & empty & ~front).any()
        assert blended.sum() > 10 and np.all(a[blended, 3] > 0)
        once = np.all(np.abs(got - (BEHIND * colour + (1 - BEHIND) * a)) < 1e-6, axis=-1)
        assert (blended & once).sum() > 5  # drawn once behind the surface: at net_behind


def test_net_is_in_the_digest(scene):
    root, _, _ = scene
    render = {"size": [32, 24], "video": False}
    jobs = write_jobs(root, animation(render))
    assert len(run_batch(jobs, quiet=True).ok) == FRAMES
    first = read_image(root / "frames/0000.png")
    for change, redone in (
        ({}, 0),
        ({"net": False}, 0),  # the default: the same frames
        ({"net": True}, FRAMES),
        ({"net": True}, 0),
        ({"net": True, "net_colour": [1, 0, 0]}, FRAMES),
        ({"net": True, "net_colour": [1, 0, 0], "net_behind": 0.5}, FRAMES),
        ({}, FRAMES),
    ):
        summary = run_batch(write_jobs(root, animation({**render, **change})), quiet=True)
        assert len(summary.ok) == redone and len(summary.skipped) == FRAMES - redone, change
        if change.get("net"):
            assert not np.array_equal(read_image(root / "frames/0000.png"), first)
    np.testing.assert_array_equal(read_image(root / "frames/0000.png"), first)


def test_a_failed_frame_write_leaves_the_old_frame(scene, monkeypatch):
    """A frame whose image write fails (the encoder reports an error after writing) keeps
    the frame written before, bit for bit, and leaves no temporary file."""
    import OpenImageIO as oiio

    root, _, _ = scene
    render = {"size": [32, 24], "video": False}
    assert len(run_batch(write_jobs(root, animation(render)), quiet=True).ok) == FRAMES
    before = {p.name: p.read_bytes() for p in (root / "frames").iterdir()}
    real = oiio.ImageOutput

    class Failing:
        def __init__(self, out):
            self.out = out

        def open(self, *args):
            return self.out.open(*args)

        def write_image(self, *args):
            self.out.write_image(*args)  # every byte written, then an error
            return False

        def geterror(self):
            return "disk full (simulated)"

        def close(self):
            return self.out.close()

    class Factory:
        @staticmethod
        def create(name):
            return Failing(real.create(name))

    monkeypatch.setattr(oiio, "ImageOutput", Factory)
    render["step"] = 1.0  # every frame is redone
    summary = run_batch(write_jobs(root, animation(render)), quiet=True)
    assert len(summary.failed) == FRAMES and "disk full" in summary.failed[0][1]
    assert {p.name: p.read_bytes() for p in (root / "frames").iterdir()} == before
    monkeypatch.setattr(oiio, "ImageOutput", real)
    assert len(run_batch(write_jobs(root, animation(render)), quiet=True).ok) == FRAMES
