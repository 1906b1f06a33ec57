"""`birffd render` and `birffd demo`: pictures of a volume, and the phantom demo that
warps, renders and indexes its own results."""

from __future__ import annotations

from pathlib import Path

from .cli_common import (
    VOLUME_HELP,
    UserError,
    add_backend,
    add_command,
    add_quiet,
    check_backend,
    error_text,
    lattice_inputs,
    load_lattice_arg,
    parse_clim,
    parse_window,
    quiet,
    show_progress,
)
from .cli_raycast import add_raycast_options, engine_of, render_direct

# ----------------------------------------------------------------------------------- render


def cmd_render(args) -> int:
    """render a volume to an image (off-screen)

    Render VOLUME off-screen: a volume rendering (default), three orthogonal slices
    (--slices) or a maximum intensity projection (--mip, written as .png or .exr).
    --lattice draws a control net (not with --mip). --deform renders VOLUME deformed,
    ray-marched through the closed-form inverse without resampling (--engine opencl,
    the default; --engine pyvista warps, then renders with VTK).

    examples:
      birffd render scan.nii.gz -o out.png --deform bump --camera 30,20,1.2
      birffd render seg.vti -o labels.png --mode labels --deform bump --size 512,512
      birffd render warped.nii.gz -o warped.png --lattice figure2
      birffd render warped.nii.gz -o slices.png --slices --size 1024,768
      birffd render warped.nii.gz -o mip.png --mip --axis y
    """
    from ..io.volume_io import read_volume, refuse_overwrite

    style = "mip" if args.mip else "slices" if args.slices else "volume"
    if style == "mip" and args.lattice:
        raise UserError("--mip cannot draw a lattice; drop --lattice or use --slices")
    out = Path(args.output)
    if not out.parent.is_dir():
        raise UserError(f"{out}: output directory {out.parent} does not exist")
    nets = [n for n in (args.lattice, args.deform) if n]
    refuse_overwrite(args.output, args.volume, *(p for n in nets for p in lattice_inputs(n)))
    engine = engine_of(args)
    if engine == "opencl":
        path, what = render_direct(args, read_volume(args.volume))
        if not quiet(args):
            print(f"{path}: {what}" + (f", deformed by {args.deform}" if args.deform else ""))
        return 0
    ffd = load_lattice_arg(args.lattice) if args.lattice else None
    volume = read_volume(args.volume)
    if args.deform:  # the baseline: warp, then render the warped volume with VTK
        from ..engine.warp import warp_volume

        volume = warp_volume(volume, load_lattice_arg(args.deform))
    if ffd is not None:
        from ..core.chain import Chain
        from ..core.grid import Grid
        from ..engine.warp import resolve

        if isinstance(ffd, Chain):
            raise UserError(
                f"--lattice {args.lattice} is a chain: no single control net to "
                "draw (draw one of its members)"
            )
        ffd = resolve(ffd, Grid.of(volume))
    from .render import RenderUnavailableError, render_volume

    try:
        path = render_volume(
            volume,
            out,
            ffd=ffd,
            style=style,
            window_size=args.size or (800, 600),
            cmap=args.cmap,
            clim=args.clim,
            channel=args.channel,
            axis=args.axis,
        )
    except (ValueError, RenderUnavailableError) as exc:
        raise UserError(error_text(exc)) from None
    if not quiet(args):
        what = (
            f"MIP along {args.axis}"
            if style == "mip"
            else (f"{style}, {(args.size or (800, 600))[0]}x{(args.size or (800, 600))[1]}")
        )
        print(f"{path}: {what}" + (f", lattice {args.lattice}" if ffd is not None else ""))
    return 0


def add_render(sub) -> None:
    p = add_command(sub, "render", cmd_render)
    p.add_argument("volume", metavar="VOLUME", help=VOLUME_HELP)
    p.add_argument(
        "-o",
        "--output",
        required=True,
        metavar="OUT.png",
        help="image to write (.png; also .jpg/.tif, or .exr for --mip)",
    )
    p.add_argument(
        "-l",
        "--lattice",
        metavar="L",
        help="lattice JSON file or bundled example to draw as a wireframe (a "
        "lattice of cells: all its cell edges)",
    )
    style = p.add_mutually_exclusive_group()
    style.add_argument("--slices", action="store_true", help="three orthogonal slices")
    style.add_argument("--mip", action="store_true", help="maximum intensity projection")
    p.add_argument(
        "--axis", choices=("x", "y", "z"), default="z", help="projection axis for --mip (default z)"
    )
    p.add_argument(
        "--size",
        type=parse_window,
        default=None,
        metavar="W,H",
        help="image size in pixels (default 800,600 with pyvista, 1024,768 with opencl; "
        "not for --mip)",
    )
    p.add_argument("--cmap", default="gray", help="matplotlib colour map (default gray)")
    p.add_argument(
        "--clim",
        type=parse_clim,
        metavar="LO,HI",
        help="value range mapped to the colour map (default the data range)",
    )
    p.add_argument("--channel", type=int, metavar="C", help="channel of a multi-channel volume")
    add_raycast_options(p)
    add_quiet(p)


# ------------------------------------------------------------------------------------- demo


def cmd_demo(args) -> int:
    """warp a 3D Shepp-Logan phantom through the paper's nets

    Build a 3D Shepp-Logan phantom, warp it through the bundled figure2 and figure3
    nets, and write the warped volumes (.nii.gz, .vti), Jacobian maps, before/after
    renders and an index.md into OUTDIR. Re-running overwrites the demo's own files.

    examples:
      birffd demo
      birffd demo /tmp/birffd-demo --size 64
    """
    from .demo import run_demo

    check_backend(args)
    try:
        run_demo(
            args.outdir,
            size=args.size,
            quiet=quiet(args),
            backend=args.backend,
            device=args.device,
            progress=show_progress(args),
        )
    except ValueError as exc:
        raise UserError(error_text(exc)) from None
    return 0


def add_demo(sub) -> None:
    p = add_command(sub, "demo", cmd_demo)
    p.add_argument(
        "outdir",
        metavar="OUTDIR",
        nargs="?",
        default="birffd-demo",
        help="output directory (default ./birffd-demo; created if needed)",
    )
    p.add_argument(
        "--size", type=int, default=128, metavar="N", help="phantom size N^3 (default 128)"
    )
    add_backend(p)
    add_quiet(p)
