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
"""

from __future__ import annotations

import importlib.util
import re
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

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
}
RAYCAST_KEYS = ("size", "mode", "transfer", "step", "window", "shading", "iso")
CAMERA_FIELDS = {"azimuth", "elevation", "zoom", "orbit"}
IMAGE_SUFFIXES = (".png", ".exr", ".tif", ".tiff")
DEFAULT_IMAGES = "frames/%04d.png"
_SAFE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")


@dataclass(frozen=True)
class DirectRender:
    """How an animation's frames are ray-marched: `raycast`'s options, the camera
    (`azimuth` fixed, or from `orbit[0]` at frame 0 to `orbit[1]` at the last frame),
    the image pattern and the optional video (relative to the jobs file's directory)."""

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

    def as_dict(self) -> dict:
        return asdict(self)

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
    return DirectRender(**kw)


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


def render_frame(spec: DirectRender, volume, ffd, camera, path: Path, clim, device=None):
    """Ray-march one frame through `ffd` and write it atomically to `path`."""
    from ..engine.raycast import raycast
    from ..io.image import write_image

    image = raycast(volume, ffd, camera=camera, device=device, **spec.raycast_options())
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
