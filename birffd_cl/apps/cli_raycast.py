"""`birffd render` through the OpenCL ray marcher (`--engine opencl`, the default): the
volume, deformed by `--deform` without resampling, rendered straight to PNG/EXR."""

from __future__ import annotations

import argparse
from pathlib import Path

from .cli_common import UserError, _numbers, error_text, load_lattice_arg

ENGINES = ("opencl", "pyvista")
MODE_CHOICES = ("composite", "mip", "iso", "labels")
DEFAULT_CAMERA = (30.0, 20.0, 1.0)
OPENCL_SIZE = (1024, 768)


def parse_camera(text: str) -> tuple[float, float, float]:
    """`AZ,EL[,ZOOM]`: degrees about +z, degrees above the xy plane, zoom (> 0)."""
    values = _numbers(text, float, (2, 3), "camera AZ,EL[,ZOOM]")
    az, el, zoom = values if len(values) == 3 else (*values, 1.0)
    if not zoom > 0:
        raise argparse.ArgumentTypeError(f"camera zoom must be positive, got {text!r}")
    return az, el, zoom


def parse_centre_width(text: str) -> tuple[float, float]:
    """`CENTRE,WIDTH` of a value window (width > 0)."""
    centre, width = _numbers(text, float, (2,), "window CENTRE,WIDTH")
    if not width > 0:
        raise argparse.ArgumentTypeError(f"window width must be positive, got {text!r}")
    return centre, width


def parse_step(text: str) -> float:
    (step,) = _numbers(text, float, (1,), "step")
    if not 0.01 <= step <= 16:
        raise argparse.ArgumentTypeError(f"step must be in [0.01, 16] voxels, got {text!r}")
    return step


def add_raycast_options(p: argparse.ArgumentParser) -> None:
    """The ray marcher's options of `birffd render`."""
    g = p.add_argument_group("direct rendering (--engine opencl)")
    g.add_argument(
        "--engine",
        choices=ENGINES,
        help="opencl: ray-march the volume (through --deform, no resampling; the default; "
        "--lattice: the net drawn over it with depth); pyvista: VTK off-screen (the default "
        "with --slices or --lattice; warps first with --deform)",
    )
    g.add_argument(
        "--deform",
        metavar="LATTICE",
        help="deformation (lattice JSON file or bundled example) to render the volume through",
    )
    g.add_argument("--mode", choices=MODE_CHOICES, help="composite (default), mip, iso or labels")
    g.add_argument(
        "--camera",
        type=parse_camera,
        metavar="AZ,EL,ZOOM",
        help=f"orbit camera: azimuth, elevation (degrees), zoom (default {DEFAULT_CAMERA})",
    )
    g.add_argument(
        "--window",
        type=parse_centre_width,
        metavar="C,W",
        help="value window centre,width for the transfer function (instead of --clim)",
    )
    g.add_argument(
        "--step", type=parse_step, default=0.5, metavar="S", help="ray step in input voxels (0.5)"
    )
    g.add_argument(
        "--transfer",
        metavar="NAME",
        help="transfer preset: ct-bone, ct-soft, mri, labels (default: --cmap with a "
        "linear opacity ramp)",
    )
    g.add_argument("--iso", type=float, metavar="V", help="iso value for --mode iso")
    g.add_argument(
        "--bits",
        type=int,
        choices=(8, 16, 32),
        help="bits per channel: PNG 8 (default) or 16, EXR 32 (default) or 16",
    )
    g.add_argument("--no-shading", action="store_true", help="no lighting")


def engine_of(args) -> str:
    """The engine: `--engine`, else pyvista for --slices or --lattice, else opencl."""
    if args.engine:
        if args.engine == "opencl" and args.slices:
            raise UserError("--slices needs --engine pyvista")
        return args.engine
    return "pyvista" if args.slices or args.lattice else "opencl"


def render_direct(args, volume) -> tuple[Path, str]:
    """Render with the ray marcher; returns the path written and a description."""
    from ..core.camera import Camera
    from ..core.transfer import PRESETS
    from ..engine.raycast import RenderStats, raycast
    from ..io.image import write_image

    out = Path(args.output)
    if out.suffix.lower() not in (".png", ".exr", ".tif", ".tiff"):
        raise UserError(f"{out}: the ray marcher writes .png, .exr or .tif, got {out.suffix!r}")
    deformation = load_lattice_arg(args.deform) if args.deform else None
    mode = "mip" if args.mip else (args.mode or "composite")
    if args.transfer and args.transfer not in PRESETS:
        raise UserError(f"--transfer {args.transfer!r}: presets are {', '.join(PRESETS)}")
    if args.window and args.clim:
        raise UserError("give --window or --clim, not both")
    along = args.mip and args.camera is None  # the array's projection, as the numpy MIP
    stats = RenderStats()
    kw = dict(
        mode=mode,
        transfer=args.transfer or (None if mode == "labels" else args.cmap),
        step=1.0 if along else args.step,
        shading=not args.no_shading,
        window=args.window,
        clim=args.clim,
        iso=args.iso,
        device=getattr(args, "device", None),
        stats=stats,
    )
    try:
        if along:
            camera = Camera.along(args.axis, _frame(deformation, volume))
            size = camera.size
        else:
            bounds = volume if deformation is None else _bounds(deformation, volume)
            camera = Camera.orbit(bounds, *(args.camera or DEFAULT_CAMERA))
            size = tuple(args.size) if args.size else OPENCL_SIZE
        image = raycast(volume, deformation, camera=camera, size=size, **kw)
        if args.lattice and mode != "mip":
            from ..core.grid import Grid
            from ..engine.overlay import draw_net
            from ..engine.spec import resolve

            net = resolve(load_lattice_arg(args.lattice), Grid.of(volume))
            image = draw_net(image, net, camera, stats.depth)
        bits, clim = args.bits, args.clim
        if args.window:
            clim = (args.window[0] - args.window[1] / 2, args.window[0] + args.window[1] / 2)
        if mode == "mip":  # as the pyvista engine's MIP: 16-bit PNG unless 8-bit data
            clim = clim or _data_range(volume.data)
            small = volume.data.dtype.itemsize == 1 and volume.data.dtype.kind in "biu"
            bits = bits or (8 if small else 16)
        write_image(out, image, bits=bits, clim=clim)
    except (ValueError, TypeError) as exc:
        raise UserError(error_text(exc)) from None
    what = (
        f"{mode}, {size[0]}x{size[1]}, {stats.kernel_seconds:.2f} s, "
        f"{stats.msamples_per_second:.0f} Msamples/s, "
        f"{100 * stats.early_share:.0f}% rays ended early"
    )
    return out, what


def _data_range(data) -> tuple[float, float]:
    import numpy as np

    finite = data[np.isfinite(data)] if data.dtype.kind == "f" else data
    return (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)


def _bounds(deformation, volume):
    from ..core.grid import Grid
    from ..engine.spec import resolve

    return resolve(deformation, Grid.of(volume)).bounds()


def _frame(deformation, volume):
    from ..core.grid import Grid, output_grid
    from ..engine.spec import resolve

    grid = Grid.of(volume)
    return grid if deformation is None else output_grid(resolve(deformation, grid), grid)


__all__ = ["add_raycast_options", "engine_of", "render_direct"]
