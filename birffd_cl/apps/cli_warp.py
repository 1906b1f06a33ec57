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
    VOLUME_HELP,
    UserError,
    add_backend,
    add_command,
    add_flag,
    add_lattice,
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
    """warp a volume through a lattice

    Warp INPUT through the birational FFD of LATTICE and write OUTPUT.

    The parameter cube [0,1]^3 is the lattice's rest box, by default INPUT's world box
    (edge to edge); the control points are in world units (or fractions of the rest
    box: "units": "box"; a lattice whose "units" is a length, e.g. "mm", is converted to
    INPUT's unit when that is known; --fit maps any lattice onto INPUT's box). The output
    grid defaults to the deformed region at the input spacing. Formats: .tif/.tiff
    (ImageJ and OME-TIFF voxel sizes kept), .exr, .nii/.nii.gz, .vti, .npy, .zarr
    (OME-NGFF or the project's array; Zarr to Zarr runs on Dask), slice patterns
    (DIR/%04d.png) and, for input, directories of slices. Writes are atomic; OUTPUT may
    not be INPUT (or any other input).

    examples:
      birffd warp head.nii.gz warped.nii.gz --lattice figure2
      birffd warp stack.tif out.tif --lattice net.json --order 3 --dtype uint16
      birffd warp in.npy out.vti --lattice figure3 --output-shape 64,64,64 --jacobian jac.nii.gz
      birffd warp in.nii.gz out.nii.gz --lattice net.json --like reference.nii.gz
      birffd warp frog.vti bent.vti --lattice figure3 --fit
      birffd warp cells.ome.zarr bent.ome.zarr --lattice net.json --pyramid 3
    """
    if _is_zarr(args.input) and _is_zarr(args.output):
        return cmd_warp_zarr(args)
    from ..io.volume_io import read_volume, write_volume
    from .jobs import FitError, run_warp_job

    if args.pyramid and not _is_zarr(args.output):
        raise UserError("--pyramid needs an OME-Zarr OUTPUT (.zarr)")
    if args.level and not _is_zarr(args.input):
        raise UserError("--level needs an OME-Zarr INPUT (.zarr)")

    t_start = time.perf_counter()
    check_backend(args)
    job = warp_job(args)
    _check_paths(args)
    volumes = []

    def read(path):  # the input, kept to name its dtype in an error
        volumes.append(read_volume(path, level=args.level))
        return volumes[-1]

    def write(path, volume):
        return write_volume(path, volume, pyramid=args.pyramid)

    try:
        result = run_warp_job(
            job,
            device=args.device,
            read=read,
            write=write,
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
    from dataclasses import fields

    from .jobs import WarpJob, WarpOptions

    grid = (args.output_shape, args.output_spacing, args.output_origin, args.output_direction)
    if args.like and any(v is not None for v in grid):
        raise UserError(
            "--like gives the whole output grid; drop --output-shape, "
            "--output-spacing, --output-origin and --output-direction"
        )
    # the options are named as their flags; the direction is kept hashable
    options = {f.name: getattr(args, f.name) for f in fields(WarpOptions)}
    if args.output_direction is not None:
        rows = np.asarray(args.output_direction).tolist()
        options["output_direction"] = tuple(tuple(row) for row in rows)
    return WarpJob(
        index=0,
        name=args.output,
        input=args.input,
        lattice=args.lattice,
        output=args.output,
        options=WarpOptions(**options),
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
    p = add_command(sub, "warp", cmd_warp)
    p.add_argument("input", metavar="INPUT", help=f"input {VOLUME_HELP}")
    p.add_argument("output", metavar="OUTPUT", help="output volume (format from the extension)")
    add_lattice(p, "-l", "--lattice", required=True)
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
    add_like(
        p, "use the whole grid (shape, spacing, origin, direction) of volume REF for the output"
    )
    add_flag(
        p,
        "--fit",
        "scale and shift the lattice per axis so its control points' (a "
        "lattice of cells: its vertices') box is INPUT's world box, which "
        "becomes its rest box: bends the whole volume whatever the lattice's "
        "units",
    )
    p.add_argument(
        "--jacobian",
        metavar="OUT",
        help="also write the Jacobian determinant map (float32) on the output grid",
    )
    add_flag(
        p, "--mass-preserving", "scale by the inverse Jacobian so densities keep their integral"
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
    add_flag(z, "--resume", "finish an interrupted run: skip the blocks already written")
    add_flag(z, "--force", "replace an existing Zarr output")
    z.add_argument(
        "--level",
        type=_level,
        default=0,
        metavar="K",
        help="read level K of an OME-Zarr INPUT's pyramid (default 0, the finest)",
    )
    z.add_argument(
        "--pyramid",
        type=_level,
        default=0,
        metavar="N",
        help="write OUTPUT as OME-Zarr with N coarser levels (2x block means, each with its "
        "voxel size in the metadata); a .ome.zarr name or an OME-Zarr INPUT also give "
        "OME-Zarr",
    )
    add_quiet(p)


# ----------------------------------------------------------------------------- Zarr to Zarr


def _level(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = -1
    if value < 0:
        import argparse

        raise argparse.ArgumentTypeError(f"expected a whole number >= 0, got {text!r}")
    return value


def _is_zarr(path: str) -> bool:
    return str(path).rstrip("/").lower().endswith(".zarr")


ZARR_KEYWORDS = {
    "scheduler": "scheduler",
    "device": "device",
    "resume": "resume",
    "force": "overwrite",
    "workers": "n_workers",
}
"""`warp_zarr`'s keywords (values) of the Zarr warp's own options (keys, their flags)."""


def cmd_warp_zarr(args) -> int:
    """`birffd warp in.zarr out.zarr`: chunked, out-of-core, on Dask."""
    from .distributed import warp_zarr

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
        from ..io.zarr_store import open_input

        src, geom, _ = open_input(args.input, args.level)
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

    options = warp_job(args).options
    sampling = options.warp_options()
    del sampling["mass_preserving"]  # refused above
    try:
        summary = warp_zarr(
            args.input,
            args.output,
            ffd,
            chunks=chunks,
            **sampling,
            **options.grid_options(),
            **{keyword: getattr(args, flag) for flag, keyword in ZARR_KEYWORDS.items()},
            memory_limit=args.memory_limit or "auto",
            progress=progress,
            level=args.level,
            pyramid=args.pyramid,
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
    """write the deformation as an ITK displacement field (NIfTI)

    Write, at every voxel centre X of REF's grid, the displacement D^-1(X) - X to the input
    point `birffd warp IN OUT --lattice LATTICE --like REF` samples there, as NIfTI
    (intent 1006, 5D x,y,z,1,3, REF's affine). ITK/SimpleITK read it as a displacement
    field in LPS; sitk.Resample(IN, REF, sitk.DisplacementFieldTransform(field), ...)
    then reproduces the warp. Outside the deformed region the field sends the point
    far away, so ITK writes its default value there. The write is atomic; OUT may not
    be an input.

    examples:
      birffd export-field figure2 --like head.nii.gz field.nii.gz
      birffd export-field net.json --like ref.nii.gz --input head.nii.gz field.nii.gz
    """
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


def add_like(p, help_text: str, required: bool = False) -> None:
    """`--like REF`, a volume whose whole grid is the output's."""
    p.add_argument("--like", required=required, metavar="REF", help=help_text)


def add_export_field(sub) -> None:
    p = add_command(sub, "export-field", cmd_export_field)
    add_lattice(p)
    p.add_argument("output", metavar="OUT", help="the field, .nii or .nii.gz")
    add_like(p, "volume whose grid (shape, spacing, origin, direction) the field is on", True)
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
