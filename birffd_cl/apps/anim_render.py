"""An animation's `render` table: its frames ray-marched directly (`birffd_cl.raycast`
through each frame's deformation, no warped volume), the camera fixed or orbiting, written
as an image sequence and, when `imageio-ffmpeg` is importable, an MP4.

In a jobs file::

    [animation.render]
    mode = "composite"              # or "mip", "iso", "labels"
    size = [1024, 768]              # (W, H)
    transfer = "ct-bone"            # a preset or a matplotlib colormap name
    step = 0.5                      # input voxels, in [0.01, 16]
    window = [40, 400]              # (centre, width); optional
    camera = {azimuth = 30, elevation = 20, zoom = 1.0}
    # or: camera = {orbit = {start = 0, end = 350}, elevation = 20, zoom = 1.2}
    images = "frames/%04d.png"      # the default; .png, .exr or .tif
    video = "animation.mp4"         # default NAME.mp4 when imageio-ffmpeg is installed;
                                    # false: none
    fps = 24
    shading = true
    iso = 0.5                       # mode "iso" only
    net = true                      # draw each frame's deformed net (lattice edges) over it,
                                    # with depth; not with mode "mip"
    net_colour = [1.0, 0.8, 0.2]    # RGB in [0, 1]
    net_behind = 0.3                # opacity of the net where it is behind the volume
    scheduler = "tcp://host:8786"   # frames on a Dask cluster (or "local"; see anim_dask)
    workers = 2                     # workers of a "local" cluster
"""

from __future__ import annotations

import importlib.util
import re
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from ..core.camera import Camera
    from ..core.hints import Deformation, DeviceLike, Range
    from ..io.volume import Volume

RENDER_FIELDS = {
    "mode",
    "size",
    "transfer",
    "step",
    "window",
    "camera",
    "images",
    "video",
    "fps",
    "shading",
    "iso",
    "net",
    "net_colour",
    "net_behind",
    "scheduler",
    "workers",
}
NET_FIELDS = ("net_colour", "net_behind")
RUN_FIELDS = ("scheduler", "workers")
"""Where the frames run, not what they show: not part of a frame's digest."""
NET_COLOUR = (1.0, 0.8, 0.2)
NET_BEHIND = 0.3
RAYCAST_KEYS = ("size", "mode", "transfer", "step", "window", "shading", "iso")
CAMERA_FIELDS = {"azimuth", "elevation", "zoom", "orbit"}
IMAGE_SUFFIXES = (".png", ".exr", ".tif", ".tiff")
DEFAULT_IMAGES = "frames/%04d.png"
_SAFE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")


@dataclass(frozen=True)
class DirectRender:
    """How an animation's frames are ray-marched: `raycast`'s options, the camera
    (`azimuth` fixed, or from `orbit[0]` at frame 0 to `orbit[1]` at the last frame),
    the image pattern and the optional video (relative to the jobs file's directory), the
    net drawn over (`net`, `net_colour`, `net_behind`: `draw_net`'s `color` and `behind`)
    and the Dask cluster the frames run on (`scheduler`: None serial, "local" or an
    address; `workers` of a local one)."""

    mode: str = "composite"
    size: tuple[int, int] = (1024, 768)
    transfer: str | None = None
    step: float = 0.5
    window: tuple[float, float] | None = None
    azimuth: float = 30.0
    elevation: float = 20.0
    zoom: float = 1.0
    orbit: tuple[float, float] | None = None
    images: str = DEFAULT_IMAGES
    video: str | None = None
    fps: float = 24.0
    shading: bool = True
    iso: float | None = None
    net: bool = False
    net_colour: tuple[float, float, float] = NET_COLOUR
    net_behind: float = NET_BEHIND
    scheduler: str | None = None
    workers: int = 2

    def as_dict(self) -> dict:
        """The options as hashed into a frame's digest: what the frames show, not where
        they run (`RUN_FIELDS`); the net's fields only with `net`, so that manifests
        written before the net existed stay valid."""
        doc = asdict(self)
        for key in RUN_FIELDS + ("net",) + (() if self.net else NET_FIELDS):
            del doc[key]
        if self.net:
            doc["net"] = True
        return doc

    def azimuth_at(self, n: int, frames: int) -> float:
        """The camera's azimuth in frame `n` of `frames`."""
        if self.orbit is None:
            return self.azimuth
        start, end = self.orbit
        return start + (end - start) * (n / (frames - 1) if frames > 1 else 0.0)

    def camera(self, bounds, n: int, frames: int):
        """Frame `n`'s `Camera.orbit` about `bounds`, the same box in every frame."""
        from ..core.camera import Camera

        return Camera.orbit(bounds, self.azimuth_at(n, frames), self.elevation, self.zoom)

    def raycast_options(self) -> dict:
        return {key: getattr(self, key) for key in RAYCAST_KEYS}


def video_available() -> bool:
    """True when `imageio_ffmpeg` can be imported (MP4s are optional)."""
    return importlib.util.find_spec("imageio_ffmpeg") is not None


def parse_render(check, doc, where: str, name: str) -> DirectRender:
    """Validate a `render` table (`check` is the jobs file's `_Checker`)."""
    from ..core.transfer import PRESETS
    from ..engine.raycast import MODES

    doc = check.table(doc, where, RENDER_FIELDS, ())
    kw: dict = {}
    if "mode" in doc:
        kw["mode"] = check.choice(doc["mode"], f"{where}.mode", MODES)
    if "size" in doc:
        kw["size"] = check.int_list(doc["size"], f"{where}.size", 2)
    if "transfer" in doc:
        kw["transfer"] = _transfer(check, doc["transfer"], f"{where}.transfer", PRESETS)
    if "step" in doc:
        step = check.number(doc["step"], f"{where}.step")
        if not 0.01 <= step <= 16:
            check.fail(f"{where}.step", f"must be in [0.01, 16] input voxels, got {step:g}")
        kw["step"] = step
    if "window" in doc:
        kw["window"] = _window(check, doc["window"], f"{where}.window")
    if "camera" in doc:
        kw.update(_camera(check, doc["camera"], f"{where}.camera"))
    if "images" in doc:
        kw["images"] = check.frame_pattern(doc["images"], f"{where}.images", IMAGE_SUFFIXES)
    kw["video"] = _video(check, doc.get("video", True), f"{where}.video", name)
    if "fps" in doc:
        kw["fps"] = check.number(doc["fps"], f"{where}.fps", positive=True)
    if "shading" in doc:
        kw["shading"] = check.boolean(doc["shading"], f"{where}.shading")
    if "iso" in doc:
        if kw.get("mode") != "iso":
            check.fail(f"{where}.iso", "only with mode = 'iso'")
        kw["iso"] = check.number(doc["iso"], f"{where}.iso")
    kw.update(_net(check, doc, where, kw.get("mode", "composite")))
    if "scheduler" in doc:
        kw["scheduler"] = check_scheduler(check, doc["scheduler"], f"{where}.scheduler")
    if "workers" in doc:
        kw["workers"] = check.integer(doc["workers"], f"{where}.workers")
    return DirectRender(**kw)


def check_scheduler(check, value, where: str) -> str:
    """A Dask cluster as `birffd warp --scheduler` names one: "local" or an address."""
    from .anim_dask import scheduler_problem

    text = check.string(value, where)
    problem = scheduler_problem(text)
    if problem:
        check.fail(where, problem)
    return text


def _net(check, doc, where: str, mode: str) -> dict:
    kw: dict = {}
    if "net" in doc:
        kw["net"] = check.boolean(doc["net"], f"{where}.net")
    for key in NET_FIELDS:
        if key in doc and not kw.get("net"):
            check.fail(f"{where}.{key}", "only with net = true")
    if kw.get("net") and mode == "mip":
        check.fail(f"{where}.net", "not with mode = 'mip' (a MIP has no depth to draw it against)")
    if "net_colour" in doc:
        value = doc["net_colour"]
        if not isinstance(value, list) or len(value) != 3:
            check.fail(f"{where}.net_colour", f"must be [r, g, b] in [0, 1], got {value!r}")
        kw["net_colour"] = tuple(
            _unit(check, v, f"{where}.net_colour[{n}]") for n, v in enumerate(value)
        )
    if "net_behind" in doc:
        kw["net_behind"] = _unit(check, doc["net_behind"], f"{where}.net_behind")
    return kw


def _unit(check, value, where: str) -> float:
    v = check.number(value, where)
    if not 0 <= v <= 1:
        check.fail(where, f"must be in [0, 1], got {v:g}")
    return v


def _video(check, value, where: str, name: str) -> str | None:
    if value is True:
        default = f"{name}.mp4" if _SAFE_NAME.match(name) else "animation.mp4"
        return default if video_available() else None
    if value is False:
        return None
    text = check.string(value, where)
    if not text.lower().endswith(".mp4"):
        check.fail(where, f"must end in .mp4 (or be false), got {text!r}")
    if not video_available():
        check.fail(where, "writing an MP4 needs imageio-ffmpeg (pip install imageio-ffmpeg)")
    return text


def _transfer(check, value, where: str, presets) -> str:
    text = check.string(value, where)
    if text in presets:
        return text
    import matplotlib

    if text not in matplotlib.colormaps:
        check.fail(
            where,
            f"{text!r} is neither a preset ({', '.join(presets)}) nor a matplotlib colormap",
        )
    return text


def _window(check, value, where: str) -> tuple[float, float]:
    if not isinstance(value, list) or len(value) != 2:
        check.fail(where, f"must be [centre, width], got {value!r}")
    centre = check.number(value[0], f"{where}[0]")
    width = check.number(value[1], f"{where}[1]", positive=True)
    return centre, width


def _camera(check, value, where: str) -> dict:
    value = check.table(value, where, CAMERA_FIELDS, ())
    if "orbit" in value and "azimuth" in value:
        check.fail(where, "give 'azimuth' (fixed) or 'orbit' (moving), not both")
    kw: dict = {}
    for key in ("azimuth", "elevation"):
        if key in value:
            kw[key] = check.number(value[key], f"{where}.{key}")
    if "zoom" in value:
        kw["zoom"] = check.number(value["zoom"], f"{where}.zoom", positive=True)
    if "orbit" in value:
        orbit = check.table(value["orbit"], f"{where}.orbit", {"start", "end"}, ("start", "end"))
        kw["orbit"] = (
            check.number(orbit["start"], f"{where}.orbit.start"),
            check.number(orbit["end"], f"{where}.orbit.end"),
        )
    return kw


def render_frame(
    spec: DirectRender,
    volume: Volume,
    ffd: Deformation,
    camera: Camera,
    path: Path,
    clim: Range | None,
    device: DeviceLike | None = None,
) -> None:
    """Ray-march one frame through `ffd` (with `spec.net`, its net drawn over with depth)
    and write it atomically to `path`."""
    from ..engine.raycast import RenderStats, raycast
    from ..io.image import write_image

    stats = RenderStats()
    image = raycast(
        volume, ffd, camera=camera, device=device, stats=stats, **spec.raycast_options()
    )
    if spec.net:
        from ..core.grid import Grid
        from ..engine.overlay import draw_net
        from ..engine.spec import resolve

        net = resolve(ffd, Grid.of(volume))
        image = draw_net(
            image, net, camera, stats.depth, color=spec.net_colour, behind=spec.net_behind
        )
    if spec.mode == "mip":  # values: a window, else the input's range, for every frame
        if spec.window is not None:
            c, w = spec.window
            clim = (c - w / 2, c + w / 2)
        write_image(path, image, bits=None if path.suffix.lower() == ".exr" else 16, clim=clim)
    else:
        write_image(path, image)


def write_video(path: Path, images: list[Path], fps: float) -> None:
    """Encode the written frames (read back, RGB over black) as an H.264 MP4, atomically;
    an odd width or height gets one repeated edge column or row."""
    import imageio_ffmpeg

    from ..io.atomic import atomic_path
    from ..io.image import read_image

    first = read_image(images[0])
    h, w = first.shape[:2]
    pad = ((0, h % 2), (0, w % 2), (0, 0))  # yuv420p wants even sizes: repeat an edge
    with atomic_path(path) as tmp:
        writer = imageio_ffmpeg.write_frames(
            str(tmp), (w + w % 2, h + h % 2), fps=fps, macro_block_size=1, pix_fmt_out="yuv420p"
        )
        writer.send(None)
        try:
            for p in images:
                img = read_image(p)
                rgb = img[..., :3] if img.shape[2] >= 3 else np.repeat(img[..., :1], 3, axis=2)
                frame = np.clip(np.nan_to_num(rgb) * 255 + 0.5, 0, 255).astype(np.uint8)
                writer.send(np.ascontiguousarray(np.pad(frame, pad, mode="edge")))
        finally:
            writer.close()
