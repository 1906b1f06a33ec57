"""`birffd batch` and `birffd bench`: commands whose whole run belongs to another module,
the jobs-file runner (`birffd_cl.apps.batch`) and the benchmark (`birffd_cl.bench`)."""

from __future__ import annotations

from .cli_common import RAW, UserError, add_quiet, error_text, quiet

# ------------------------------------------------------------------------------------ batch


def cmd_batch(args) -> int:
    import importlib

    try:
        batch = importlib.import_module(f"{__package__}.batch")
    except ModuleNotFoundError as exc:
        if exc.name != f"{__package__}.batch":
            raise
        raise UserError(
            "batch jobs are not available in this build (birffd_cl.apps.batch is missing)"
        ) from None
    try:
        summary = batch.run_batch(
            args.jobs, device=args.device, quiet=quiet(args), allow_outside=args.allow_outside
        )
    except batch.BatchFileError as exc:
        raise UserError(error_text(exc)) from None
    if not quiet(args):
        print(summary)
    return 1 if summary.failed else 0


def add_batch(sub) -> None:
    p = sub.add_parser(
        "batch",
        formatter_class=RAW,
        help="run the warp jobs listed in a jobs file",
        description="Run the warp jobs (and keyframed animation) of a JSON or TOML jobs "
        "file; relative\npaths are relative to the file, outputs must stay in its "
        "directory, and jobs whose\noutputs are up to date are skipped. Exit "
        "status 1 if any job failed, 2 for a bad\njobs file.",
        epilog="example jobs.toml:\n"
        "  [[jobs]]\n"
        '  input = "head.nii.gz"\n'
        '  lattice = "figure2"\n'
        '  output = "out/head_fig2.nii.gz"\n'
        '  jacobian = "out/head_fig2_jac.nii.gz"\n\n'
        "examples:\n  birffd batch jobs.toml\n  birffd batch jobs.json --quiet "
        "--device 0:0",
    )
    p.add_argument("jobs", metavar="JOBS", help="jobs file")
    p.add_argument("--device", metavar="D", help="OpenCL device (see `birffd devices`)")
    p.add_argument(
        "--allow-outside",
        action="store_true",
        help="allow outputs outside the jobs file's directory",
    )
    add_quiet(p)
    p.set_defaults(func=cmd_batch)


# ------------------------------------------------------------------------------------ bench


def cmd_bench(args) -> int:
    from ..bench.bench import bench_main

    return bench_main(args)


def add_bench(sub) -> None:
    from ..bench.bench import add_bench_arguments

    p = sub.add_parser(
        "bench",
        formatter_class=RAW,
        help="benchmark the kernels against numpy, scipy, Newton inversion and VTK",
        description="Warp throughput of every method side by side, on the same data and the "
        "same output\ngrid: OpenCL (kernel only, end to end, row and voxel "
        "variants), the numpy reference,\nnumpy + scipy map_coordinates, per-voxel "
        "Newton inversion, VTK's inverted grid\ntransform, and the copy floor.",
        epilog="examples:\n  birffd bench --sizes 128,256 --orders 1 --dtypes float32\n"
        "  birffd bench --json bench.json --plot bench.png",
    )
    add_bench_arguments(p)
    p.set_defaults(func=cmd_bench)
