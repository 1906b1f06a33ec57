"""`birffd batch` and `birffd bench`: commands whose whole run belongs to another module,
the jobs-file runner (`birffd_cl.apps.batch`) and the benchmark (`birffd_cl.bench`)."""

from __future__ import annotations

from .cli_common import (
    UserError,
    add_command,
    add_device,
    add_flag,
    add_quiet,
    error_text,
    quiet,
)

# ------------------------------------------------------------------------------------ batch


def cmd_batch(args) -> int:
    """run the warp jobs listed in a jobs file

    Run the warp jobs (and keyframed animation) of a JSON or TOML jobs file; relative
    paths are relative to the file, outputs must stay in its directory, and jobs whose
    outputs are up to date are skipped. Exit status 1 if any job failed, 2 for a bad
    jobs file or an unreachable Dask scheduler.

    An animation with a render table renders its frames on a Dask cluster with
    --scheduler (or the table's scheduler field), one task per frame; the workers
    write the images, so they need the jobs file's directory at the same path.

    example jobs.toml:
      [[jobs]]
      input = "head.nii.gz"
      lattice = "figure2"
      output = "out/head_fig2.nii.gz"
      jacobian = "out/head_fig2_jac.nii.gz"

    examples:
      birffd batch jobs.toml
      birffd batch jobs.json --quiet --device 0:0
      birffd batch spin.toml --scheduler tcp://10.0.0.5:8786
      birffd batch spin.toml --scheduler local --workers 4
    """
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
            args.jobs,
            device=args.device,
            quiet=quiet(args),
            allow_outside=args.allow_outside,
            scheduler=args.scheduler,
            n_workers=args.workers,
        )
    except (batch.BatchFileError, batch.RenderClusterError) as exc:
        raise UserError(error_text(exc)) from None
    if not quiet(args):
        print(summary)
    return 1 if summary.failed else 0


def add_batch(sub) -> None:
    p = add_command(sub, "batch", cmd_batch)
    p.add_argument("jobs", metavar="JOBS", help="jobs file")
    add_device(p)
    add_flag(p, "--allow-outside", "allow outputs outside the jobs file's directory")
    p.add_argument(
        "--scheduler",
        type=_scheduler,
        metavar="ADDRESS|local",
        help="render the animation's frames on this Dask cluster (a scheduler address, or "
        "'local': a LocalCluster here); default the render table's scheduler, else here",
    )
    p.add_argument(
        "--workers",
        type=_workers,
        metavar="N",
        help="workers of a local cluster (default the render table's workers, 2)",
    )
    add_quiet(p)


def _scheduler(text: str) -> str:
    import argparse

    from .anim_dask import scheduler_problem

    problem = scheduler_problem(text)
    if problem:
        raise argparse.ArgumentTypeError(problem)
    return text


def _workers(text: str) -> int:
    import argparse

    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {text!r}")
    return value


# ------------------------------------------------------------------------------------ bench


def cmd_bench(args) -> int:
    """benchmark the kernels against numpy, scipy, Newton inversion and VTK

    Warp throughput of every method side by side, on the same data and the same output
    grid: OpenCL (kernel only, end to end, row and voxel variants), the numpy reference,
    numpy + scipy map_coordinates, per-voxel Newton inversion, VTK's inverted grid
    transform, and the copy floor.

    examples:
      birffd bench --sizes 128,256 --orders 1 --dtypes float32
      birffd bench --json bench.json --plot bench.png
    """
    from ..bench.bench import bench_main

    return bench_main(args)


def add_bench(sub) -> None:
    from ..bench.bench import add_bench_arguments

    p = add_command(sub, "bench", cmd_bench)
    add_bench_arguments(p)
