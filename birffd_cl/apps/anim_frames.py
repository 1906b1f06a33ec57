"""An animation's frames: the keyframes interpolated, what every frame shares (the input,
the common output grid, the render range, the camera's box) and one frame's files written
(`write_frame`), here or on a Dask worker (`anim_dask`)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from ..core.hints import Deformation, DeviceLike
    from .jobs import AnimationJob, WarpOptions

__all__ = ["write_frame"]


def write_frame(
    anim: AnimationJob,
    s: dict[str, Any],
    n: int,
    ffd: Deformation,
    outputs: list[Path],
    device: DeviceLike | None = None,
) -> tuple[int, float]:
    """Write frame `n` of `anim` (here, or in a Dask worker: `anim_dask`): its direct
    render, and its warped volume and render; `s` holds the input `volume`, the common
    `grid`, `clim` and `bounds`. Returns the output voxels warped and the warp's seconds."""
    from ..engine.warp import WarpStats, warp_volume
    from ..io.volume_io import write_volume

    if anim.direct is not None:
        from .anim_render import render_frame

        camera = anim.direct.camera(s["bounds"], n, anim.frames)
        render_frame(anim.direct, s["volume"], ffd, camera, outputs[-1], s["clim"], device)
    if anim.output is None:
        return 0, 0.0
    stats = WarpStats()
    out = warp_volume(
        s["volume"],
        ffd,
        **anim.options.warp_options(),
        device=device,
        stats=stats,
        like=s["grid"],
    )
    write_volume(outputs[0], out)
    if anim.render:
        from ..core.chain import MAP_TYPES
        from ..core.grid import Grid
        from ..engine.warp import resolve
        from .render import render_volume

        net = None  # a chain has no single net (or lattice) to draw
        if anim.render_net and anim.render_style != "mip":
            net = resolve(ffd, Grid.of(s["volume"]))
            net = net if isinstance(net, MAP_TYPES) else None
        render_volume(
            out,
            outputs[1],
            ffd=net,
            style=anim.render_style,
            window_size=anim.render_size,
            clim=s["clim"],
        )
    return int(np.prod(out.shape)), stats.total_seconds


class _Union:
    """The union of several deformations, where only `bounds(direction)` is needed."""

    def __init__(self, maps):
        self.maps = maps

    def bounds(self, direction=None):
        boxes = [m.bounds(direction) for m in self.maps]
        return (np.min([lo for lo, _ in boxes], axis=0), np.max([hi for _, hi in boxes], axis=0))


def _interpolate(keys: list, times) -> tuple[list, list[str | None]]:
    """Every frame's deformation (None where it fails) and its error (None where not)."""
    from ..core.keyframes import KeyframeError, frame_at

    ffds: list = []
    errors: list[str | None] = []
    for t in times:
        try:
            ffds.append(frame_at(keys, t))
            errors.append(None)
        except KeyframeError as exc:
            ffds.append(None)
            errors.append(str(exc))
    return ffds, errors


def _shared_state(volume, ffds: list, options: WarpOptions) -> dict:
    """What every frame of an animation uses: the input `volume`, the common output
    `grid` (one grid covering every frame, along the volume's own axes), the render range
    `clim` (the input's) and the camera's `bounds` (every frame's deformed region; the
    input's box without frames)."""
    from ..core.grid import Grid, output_grid
    from ..engine.warp import resolve

    ffds = [f for f in ffds if f is not None]
    data = volume.data if volume.data.ndim == 3 else volume.data[..., 0]
    lo, hi = float(np.nanmin(data)), float(np.nanmax(data))
    in_grid = Grid.of(volume)
    grid, bounds = in_grid, in_grid.world_box()
    if ffds:
        union = _Union([resolve(f, in_grid) for f in ffds])
        grid = output_grid(
            union, in_grid, output_shape=options.output_shape, output_spacing=options.output_spacing
        )
        bounds = union.bounds()
    return {"volume": volume, "grid": grid, "clim": (lo, hi) if hi > lo else None, "bounds": bounds}
