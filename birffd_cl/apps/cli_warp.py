"""`birffd warp` and `birffd export-field`: a volume through a lattice (in memory through
`run_warp_job`, the function batch jobs run too, or Zarr to Zarr on Dask), and the same
deformation as an ITK displacement field."""

from __future__ import annotations

import os
import time

import numpy as np

from ..core.errors import HintedError
from .cli_common import (
    DTYPES,
    RAW,
    UserError,
    add_backend,
    add_quiet,
    check_backend,
    check_output_path,
    error_text,
    lattice_inputs,
    load_lattice_arg,
    parse_bytes,
    parse_chunks,
    parse_direction,
    parse_dtype,
    parse_point,
    parse_shape,
    parse_spacing,
    quiet,
    show_progress,
)

# ------------------------------------------------------------------------------------- warp


def cmd_warp(args) -> int:
    if _is_zarr(args.input) or _is_zarr(args.output):
        return cmd_warp_zarr(args)
    from ..io.volume_io import read_volume
    from .jobs import FitError, run_warp_job

    t_start = time.perf_counter()
    check_backend(args)
    job = warp_job(args)
    _check_paths(args)
    volumes = []

    def read(path):  # the input, kept to name its dtype in an error
        volumes.append(read_volume(path))
        return volumes[-1]

    try:
        result = run_warp_job(
            job,
            device=args.device,
            read=read,
            memory_limit=args.memory_limit,
            progress=True if show_progress(args) else None,
        )
    except FitError as exc:  # a flat net, or not birational on that box
        raise UserError(f"--fit: {error_text(exc)}") from None
    except TypeError as exc:
        if "unsupported dtype" not in str(exc) or not volumes:
            raise
        raise UserError(f"{args.input}: input dtype {volumes[0].data.dtype}: {exc}") from None
    except MemoryError as exc:
        raise UserError(f"out of memory: {_memory_text(exc)}") from None
    except ValueError as exc:
        raise UserError(error_text(exc)) from None
    if not quiet(args):
        _print_summary(args, result, time.perf_counter() - t_start)
    return 0


def warp_job(args):
    """The `WarpJob` of `birffd warp`'s arguments (paths as given)."""
    from .jobs import WarpJob, WarpOptions

    grid = (args.output_shape, args.output_spacing, args.output_origin, args.output_direction)
    if args.like and any(v is not None for v in grid):
        raise UserError(
            "--like gives the whole output grid; drop --output-shape, "
            "--output-spacing, --output-origin and --output-direction"
        )
    direction = args.output_direction
    if direction is not None:
        direction = tuple(tuple(row) for row in np.asarray(direction).tolist())
    options = WarpOptions(
        order=args.order,
        mode=args.mode,
        cval=args.cval,
        output_shape=args.output_shape,
        output_spacing=args.output_spacing,
        backend=args.backend,
        dtype=args.dtype,
        mass_preserving=args.mass_preserving,
        output_origin=args.output_origin,
        output_direction=direction,
    )
    return WarpJob(
        index=0,
        name=args.output,
        input=args.input,
        lattice=args.lattice,
        output=args.output,
        options=options,
        like=args.like or None,
        jacobian=args.jacobian or None,
        fit=args.fit,
    )


def _check_paths(args) -> None:
    """Refuse, before any work, outputs that would overwrite an input or each other."""
    from ..io.volume_io import refuse_overwrite, same_file

    inputs = [args.input] + ([args.like] if args.like else []) + lattice_inputs(args.lattice)
    check_output_path(args.output)
    refuse_overwrite(args.output, *inputs)
    if args.jacobian:
        if same_file(args.jacobian, args.output):
            raise UserError(f"--jacobian {args.jacobian} is the same file as OUTPUT")
        check_output_path(args.jacobian, "--jacobian")
        refuse_overwrite(args.jacobian, args.output, *inputs)
        refuse_overwrite(args.output, args.jacobian)


def _memory_text(exc: MemoryError) -> str:
    """The library's own out-of-memory errors carry their hint; any other allocation
    failure is told how to need less."""
    if isinstance(exc, HintedError):
        return error_text(exc)
    return (
        f"{exc or 'allocation failed'}; use a smaller output grid "
        "(--output-shape / --output-spacing)"
    )


def _print_summary(args, result, seconds: float) -> None:
    out, stats = result.output, result.stats
    shape = "x".join(str(n) for n in out.shape) + (f"x{out.channels}ch" if out.channels > 1 else "")
    warp_s = stats.total_seconds
    mvox = float(np.prod(out.shape)) / max(warp_s, 1e-9) / 1e6
    extra = f", Jacobian -> {args.jacobian}" if result.jacobian is not None else ""
    print(
        f"{args.output}: {shape} (z,y,x) {out.data.dtype}; warp {warp_s:.2f} s, "
        f"{mvox:.3g} Mvoxel/s ({args.backend}, order {args.order}, {stats.slabs} "
        f"slab{'s' if stats.slabs != 1 else ''}); total {seconds:.2f} s{extra}"
    )


def _fit(ffd, grid):
    """`--fit` of a Zarr warp: the lattice's control-point box onto `grid`'s world box."""
    from ..core.lattice import fit_to_box

    try:
        return fit_to_box(ffd, grid.world_box())
    except ValueError as exc:  # a flat net, or not birational on that box
        raise UserError(f"--fit: {error_text(exc)}") from None


def add_warp(sub) -> None:
    p = sub.add_parser(
        "warp",
        formatter_class=RAW,
        help="warp a volume through a lattice",
        description="Warp INPUT through the birational FFD of LATTICE and write OUTPUT.\n\n"
        "The parameter cube [0,1]^3 is the lattice's rest box, by default INPUT's "
        "world box\n(edge to edge); the control points are in world units (or "
        'fractions of the rest\nbox: "units": "box"; --fit maps any '
        "lattice onto INPUT's box). The output grid\ndefaults to the deformed "
        "region at the input spacing. Formats: .tif/.tiff, .exr, .nii/.nii.gz, "
        ".vti, .npy, slice patterns\n(DIR/%04d.png) and, for input, directories "
        "of slices. Writes are atomic; OUTPUT\nmay not be INPUT (or any other "
        "input).",
        epilog="examples:\n"
        "  birffd warp head.nii.gz warped.nii.gz --lattice figure2\n"
        "  birffd warp stack.tif out.tif --lattice net.json --order 3 --dtype uint16\n"
        "  birffd warp in.npy out.vti --lattice figure3 --output-shape 64,64,64 "
        "--jacobian jac.nii.gz\n"
        "  birffd warp in.nii.gz out.nii.gz --lattice net.json --like reference.nii.gz\n"
        "  birffd warp frog.vti bent.vti --lattice figure3 --fit",
    )
    p.add_argument("input", metavar="INPUT", help="input volume file, slice pattern or folder")
    p.add_argument("output", metavar="OUTPUT", help="output volume (format from the extension)")
    p.add_argument(
        "-l",
        "--lattice",
        required=True,
        metavar="LATTICE",
        help="lattice JSON file or a bundled example (figure2, figure3, bump)",
    )
    p.add_argument(
        "--order",
        type=int,
        choices=(0, 1, 3),
        default=1,
        help="interpolation: 0 nearest, 1 trilinear (default), 3 cubic B-spline",
    )
    p.add_argument(
        "--mode",
        choices=("constant", "nearest"),
        default="constant",
        help="outside the deformed region: cval (constant, default) or the "
        "nearest face of the input (nearest)",
    )
    p.add_argument(
        "--cval",
        type=float,
        default=0.0,
        metavar="V",
        help="value outside the deformed region (default 0)",
    )
    p.add_argument(
        "--output-shape",
        type=parse_shape,
        metavar="Z,Y,X",
        help="output voxel counts; spacing then fits the deformed region",
    )
    p.add_argument(
        "--output-spacing",
        type=parse_spacing,
        metavar="X,Y,Z",
        help="output voxel size (one number for all axes); default the input's",
    )
    p.add_argument(
        "--output-origin",
        type=parse_point,
        metavar="X,Y,Z",
        help="world position of the centre of output voxel 0 (write negative "
        "values as --output-origin=-1,0,0)",
    )
    p.add_argument(
        "--output-direction",
        type=parse_direction,
        metavar="D11,D12,...,D33",
        help="output axes: 9 numbers, a row-major orthonormal 3x3 whose columns "
        "are the world directions of the x, y, z index axes; default the "
        "input's (negative first value: --output-direction=-1,0,0,...)",
    )
    p.add_argument(
        "--like",
        metavar="REF",
        help="use the whole grid (shape, spacing, origin, direction) of volume REF for the output",
    )
    p.add_argument(
        "--fit",
        action="store_true",
        help="scale and shift the lattice per axis so its control points' (a "
        "lattice of cells: its vertices') box is INPUT's world box, which "
        "becomes its rest box: bends the whole volume whatever the lattice's "
        "units",
    )
    p.add_argument(
        "--jacobian",
        metavar="OUT",
        help="also write the Jacobian determinant map (float32) on the output grid",
    )
    p.add_argument(
        "--mass-preserving",
        action="store_true",
        help="scale by the inverse Jacobian so densities keep their integral",
    )
    p.add_argument(
        "--dtype",
        type=parse_dtype,
        metavar="D",
        help=f"output dtype ({', '.join(DTYPES)}); default the input's; "
        "integers are rounded and saturated",
    )
    add_backend(p)
    p.add_argument(
        "--memory-limit",
        type=parse_bytes,
        metavar="SIZE",
        help="working-memory cap such as 2G or 512M (default half the free RAM); "
        "the output is computed in z slabs that fit (Zarr: per Dask worker)",
    )
    z = p.add_argument_group("Zarr in, Zarr out (out-of-core, on Dask)")
    z.add_argument(
        "--chunks",
        type=parse_chunks,
        default=(128,),
        metavar="N|Z,Y,X",
        help="output chunk size (default 128)",
    )
    z.add_argument(
        "--scheduler",
        metavar="ADDRESS|local",
        help="Dask scheduler address; default (or 'local'): a LocalCluster here",
    )
    z.add_argument(
        "--workers",
        type=int,
        default=2,
        metavar="N",
        help="workers of the LocalCluster (default 2)",
    )
    z.add_argument(
        "--resume",
        action="store_true",
        help="finish an interrupted run: skip the blocks already written",
    )
    z.add_argument("--force", action="store_true", help="replace an existing Zarr output")
    add_quiet(p)
    p.set_defaults(func=cmd_warp)


# ----------------------------------------------------------------------------- Zarr to Zarr


def _is_zarr(path: str) -> bool:
    return str(path).rstrip("/").lower().endswith(".zarr")


def cmd_warp_zarr(args) -> int:
    """`birffd warp in.zarr out.zarr`: chunked, out-of-core, on Dask."""
    from .distributed import warp_zarr

    if not (_is_zarr(args.input) and _is_zarr(args.output)):
        raise UserError("Zarr warps need a .zarr INPUT and a .zarr OUTPUT")
    for flag, value in (
        ("--jacobian", args.jacobian),
        ("--mass-preserving", args.mass_preserving),
        ("--like", args.like),
    ):
        if value:
            raise UserError(f"{flag} is not available for Zarr warps")
    if not os.path.isdir(args.input):
        raise UserError(f"{args.input}: no such Zarr array")
    ffd = load_lattice_arg(args.lattice)
    if args.fit:
        from ..core.grid import Grid
        from .dask_store import open_input_array

        src, geom = open_input_array(args.input)
        ffd = _fit(ffd, Grid(src.shape[:3], **geom))
    chunks = args.chunks[0] if len(args.chunks) == 1 else args.chunks
    bar = None
    if show_progress(args):
        from tqdm.auto import tqdm

        bar = tqdm(unit="block", leave=False)

    def progress(done, total):
        if bar is not None:
            bar.total = total
            bar.update(done - bar.n)

    try:
        summary = warp_zarr(
            args.input,
            args.output,
            ffd,
            chunks=chunks,
            scheduler=args.scheduler,
            order=args.order,
            mode=args.mode,
            cval=args.cval,
            output_shape=args.output_shape,
            output_spacing=args.output_spacing,
            output_origin=args.output_origin,
            output_direction=args.output_direction,
            output_dtype=args.dtype,
            backend=args.backend,
            device=args.device,
            resume=args.resume,
            overwrite=args.force,
            n_workers=args.workers,
            memory_limit=args.memory_limit or "auto",
            progress=progress,
        )
    except (FileExistsError, RuntimeError, ValueError) as exc:
        raise UserError(error_text(exc)) from None
    finally:
        if bar is not None:
            bar.close()
    if not quiet(args):
        print(
            f"{args.output}: {summary['computed']} blocks computed, {summary['skipped']} "
            f"skipped, of {summary['blocks']}; {summary['seconds']:.2f} s, "
            f"{summary['mvoxel_per_s']:.3g} Mvoxel/s on {len(summary['workers'])} "
            f"worker process(es)"
        )
    return 0


# ----------------------------------------------------------------------------- export-field


def cmd_export_field(args) -> int:
    from ..io.field import displacement_field, write_displacement_field
    from ..io.volume_io import read_volume, refuse_overwrite

    if not args.output.lower().endswith((".nii", ".nii.gz")):
        raise UserError(
            f"{args.output}: a displacement field is written as NIfTI (.nii or .nii.gz)"
        )
    check_output_path(args.output)
    refuse_overwrite(
        args.output, args.like, *([args.input] if args.input else []), *lattice_inputs(args.lattice)
    )
    ffd = load_lattice_arg(args.lattice)
    ref = read_volume(args.like)
    box = read_volume(args.input) if args.input else ref
    try:
        field = displacement_field(ffd, ref, input=box)
    except (TypeError, ValueError) as exc:
        raise UserError(error_text(exc)) from None
    write_displacement_field(args.output, field, dtype=args.dtype)
    if not quiet(args):
        print(
            f"{args.output}: displacement field {'x'.join(map(str, ref.shape))} (z,y,x) x 3 "
            f"{args.dtype}, NIfTI intent 1006 (ITK reads it as LPS)"
        )
    return 0


def add_export_field(sub) -> None:
    p = sub.add_parser(
        "export-field",
        formatter_class=RAW,
        help="write the deformation as an ITK displacement field (NIfTI)",
        description="Write, at every voxel centre X of REF's grid, the displacement "
        "D^-1(X) - X to the input\npoint `birffd warp IN OUT --lattice LATTICE "
        "--like REF` samples there, as NIfTI\n(intent 1006, 5D x,y,z,1,3, REF's "
        "affine). ITK/SimpleITK read it as a displacement\nfield in LPS; "
        "sitk.Resample(IN, REF, sitk.DisplacementFieldTransform(field), ...)\n"
        "then reproduces the warp. Outside the deformed region the field sends "
        "the point\nfar away, so ITK writes its default value there. The write "
        "is atomic; OUT may not\nbe an input.",
        epilog="examples:\n"
        "  birffd export-field figure2 --like head.nii.gz field.nii.gz\n"
        "  birffd export-field net.json --like ref.nii.gz --input head.nii.gz "
        "field.nii.gz",
    )
    p.add_argument(
        "lattice",
        metavar="LATTICE",
        help="lattice JSON file or a bundled example (figure2, figure3, bump)",
    )
    p.add_argument("output", metavar="OUT", help="the field, .nii or .nii.gz")
    p.add_argument(
        "--like",
        required=True,
        metavar="REF",
        help="volume whose grid (shape, spacing, origin, direction) the field is on",
    )
    p.add_argument(
        "--input",
        metavar="IN",
        help="volume to be warped: a net without a rest box rests on its world box (default REF)",
    )
    p.add_argument(
        "--dtype",
        choices=("float64", "float32"),
        default="float64",
        help="stored component type (default float64)",
    )
    add_quiet(p)
    p.set_defaults(func=cmd_export_field)
