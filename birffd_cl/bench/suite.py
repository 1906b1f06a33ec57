"""Kernel benchmark: birffd_cl's OpenCL warp against the iterative tools, side by side.

One run measures, on the same input data and the same output grid per net and size:

- birffd_cl OpenCL, kernel only and end to end, per order, dtype and kernel variant
  ("row": one work-item per output row, linear forms evaluated incrementally along x,
  each row clipped analytically to the deformed region; "voxel": one work-item per
  voxel), plus a work-group-size sweep;
- the numpy reference backend (float64; its output is the exact image);
- numpy closed-form inverse + `scipy.ndimage.map_coordinates(order=1)`;
- per-voxel Newton inversion of the same φ (`birffd_cl.bench.newton`, tolerance
  `PARAM_ERROR_BOUND` in parameter space) + the same `map_coordinates` sampling;
- VTK: `vtkImageReslice` through the inverse of a `vtkGridTransform` sampled from φ;
- a plain OpenCL copy kernel and numpy memcpy over the same output (memory floor);
- the limits of this machine (`birffd_cl.bench.limits`): the locality floor (the
  identity net on the same grid as a bend), the gather probe, order 3 against order 1
  (interleaved, when the orders include 3) and the prefilter's passes against their
  floors (per size, the same), and (`--methods cores`)
  the speed-up from 1 compute unit to all;
- 4x4x4 lattices of birational cells (a plane and a column lattice) on each case's box,
  against the single-cell map on the same grid and numpy + scipy on the same lattice
  (`birffd_cl.bench.lattices`; `--methods lattices` runs only them).

Figures are Mvoxel/s of output: best and median of the timed runs after a warm-up.

This module runs it all (`run_bench`) and is the `birffd bench` command line; the pieces
are `measure` (environment, memory, timing), `runs` (cases, birffd_cl's methods, the
work-group sweep), `baselines` (scipy, Newton, VTK), `report` (rows and tables) and
`plot`.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from ..core.lattice import example_path, load_lattice
from ..engine import launch
from .baselines import run_newton, run_scipy, run_vtk, vtk_calibrate
from .lattices import (
    SCIPY_METHOD,
    add_lattice_ratios,
    build_lattices,
    filling_cell,
    inside_fraction,
    lattice_label,
    print_lattice_rows,
    run_lattice_scipy,
)
from .limits import (
    PROBE_EDGE,
    cu_scaling,
    layout_ab,
    locality,
    order_ratio,
    prefilter_floors,
    probe_rows,
)
from .measure import MAX_REPEATS, MIN_TIMED_SECONDS, SLOW_SECONDS, Timing, environment, timed
from .plot import plot_results
from .report import (
    HEADER,
    add_ratios,
    format_row,
    json_default,
    print_header,
    print_tail,
    result_row,
    settings_record,
)
from .runs import (
    Case,
    copy_kernel,
    face_band,
    image_error,
    memcpy,
    run_numpy_reference,
    run_opencl,
    workgroup_sweep,
)

DEFAULT_SIZES = (128, 256, 384)
DEFAULT_ORDERS = (0, 1, 3)
DEFAULT_DTYPES = ("uint8", "float32")
NETS = ("figure2", "figure3")
QUICK_SIZES = (12, 20)
METHODS = ("opencl", "numpy", "scipy", "newton", "vtk", "copy", "lattices", "limits", "cores")
DEFAULT_METHODS = METHODS[:-1]
"""All but "cores" (compute-unit scaling in child processes: `--methods cores` asks for it)."""
F32 = {"order": 1, "dtype": "float32"}
"""The row fields of the methods that all run at order 1 on the float32 input."""
SLOW_MAX_SECONDS = 300.0


def _parse_list(text, cast) -> tuple:
    if isinstance(text, str):
        return tuple(cast(v) for v in text.split(",") if v.strip())
    return tuple(cast(v) for v in text)


def _sweep_size(sizes) -> int:
    """The size the work-group sweep runs at: the largest not above 256."""
    small = [s for s in sizes if s <= 256]
    return max(small) if small else min(sizes)


@dataclass
class _Run:
    """What `run_bench` measures with, and what it has found so far."""

    rt: object
    methods: tuple
    orders: tuple
    dtypes: tuple
    repeats: int
    slow_repeats: int
    slow_seconds: float
    quick: bool
    sweep_size: int
    slow_sizes: tuple
    slow_max_seconds: float
    results: dict
    out: Callable[[str], object]
    vtk: dict = field(default_factory=dict)

    def too_slow(self, case: Case, method: str, prev: list[dict] | None = None) -> bool:
        """Skip `method` at this size when one run, predicted from its seconds per voxel at
        the previous size of the same net, would exceed `slow_max_seconds` (0: never).
        `prev`: its earlier rows (default: the result rows of this net and method)."""
        if prev is None:
            prev = [
                r for r in self.results["rows"] if r["net"] == case.net and r["method"] == method
            ]
        if not prev or self.slow_max_seconds <= 0:
            return False
        predicted = case.n_out / (prev[-1]["best_mvox_s"] * 1e6)
        if predicted <= self.slow_max_seconds:
            return False
        note = (
            f"{method} skipped for {case.net} {case.size}^3: one run predicted "
            f"{predicted:.0f} s > --slow-max-seconds {self.slow_max_seconds:g}"
        )
        self.results["skipped"].append(note)
        self.out(f"# {note}")
        return True

    def timed(self, run, warmup=None) -> Timing:
        return timed(
            run,
            repeats=self.repeats,
            slow_repeats=self.slow_repeats,
            warmup=warmup,
            slow_seconds=self.slow_seconds,
            min_seconds=0.0 if self.quick else MIN_TIMED_SECONDS,
        )

    def floors(self, size: int, n_out: int, out) -> float:
        t_copy = self.timed(copy_kernel(self.rt, n_out))
        t_mem = self.timed(memcpy(n_out))
        floor = t_copy.figures("kernel", n_out)
        self.results["floors"].append(
            {
                "size": size,
                "output_voxels": n_out,
                "copy_kernel": floor,
                "copy_kernel_e2e": t_copy.figures("e2e", n_out),
                "numpy_memcpy": t_mem.figures("e2e", n_out),
            }
        )
        out(
            f"\n# {round(n_out ** (1 / 3))}^3 output: OpenCL copy kernel (memory-traffic floor) "
            f"best {floor['best_mvox_s']:.0f} Mvoxel/s, median {floor['median_mvox_s']:.0f}; "
            f"numpy memcpy best {t_mem.figures('e2e', n_out)['best_mvox_s']:.0f} Mvoxel/s"
        )
        return floor["best_mvox_s"]

    def case(self, case: Case) -> list[dict]:
        """Every method on one case; rows with errors against the exact image."""
        rows, exact, band = [], None, None
        if "numpy" in self.methods:
            exact, band = self.numpy(case, rows)
        if "scipy" in self.methods:
            tm = self.timed(run_scipy(case), run_scipy(case, case.warm_grid))
            rows.append(
                result_row(
                    case,
                    "numpy closed form + map_coordinates",
                    tm,
                    "e2e",
                    **F32,
                    **image_error(tm.output, exact, band),
                )
            )
        slow_ok = not self.slow_sizes or case.size in self.slow_sizes
        if (
            "newton" in self.methods
            and slow_ok
            and not self.too_slow(case, "newton + map_coordinates")
        ):
            self.newton(case, rows, exact, band)
        if (
            "vtk" in self.methods
            and slow_ok
            and not self.too_slow(case, "vtk reslice (inverse grid transform)")
        ):
            self.vtk_rows(case, rows, exact, band)
        if "opencl" in self.methods:
            self.opencl(case, rows, exact, band)
        return rows

    def lattices(self, case: Case) -> list[dict]:
        """The lattice part on one case: the single-cell map (timed here, next to the
        lattices), each lattice by OpenCL (both variants, both clocks) and by numpy + scipy
        (a slow baseline: `slow_sizes` and `slow_max_seconds` apply), with their ratios."""
        rows = []
        self.opencl_f32(case, case.ffd, "single", rows)
        self.opencl_f32(case, filling_cell(case), "single-fill", rows)
        for kind, lattice in build_lattices(case).items():
            label = lattice_label(kind)
            ref = None
            prev = [
                r
                for r in self.results["lattices"]
                if r["net"] == case.net and r["lattice"] == kind and r["method"] == SCIPY_METHOD
            ]
            slow_ok = not self.slow_sizes or case.size in self.slow_sizes
            if slow_ok and not self.too_slow(case, f"{label} {SCIPY_METHOD}", prev):
                tm = self.timed(
                    run_lattice_scipy(case, lattice),
                    run_lattice_scipy(case, lattice, case.warm_grid),
                )
                ref = tm.output.astype(np.float64)
                rows.append(
                    result_row(
                        case,
                        SCIPY_METHOD,
                        tm,
                        "e2e",
                        **F32,
                        variant=None,
                        lattice=kind,
                        label=label,
                        inside_fraction=inside_fraction(tm.output),
                    )
                )
                tm.output = None
            self.opencl_f32(case, lattice, kind, rows, ref)
            del ref
        add_lattice_ratios(rows)
        return rows

    def opencl_f32(self, case: Case, deformation, kind: str, rows: list, ref=None) -> None:
        """OpenCL `warp` of `deformation` on the case, order 1 float32, both variants; the
        errors against `ref` (numpy + scipy on the same deformation), if given."""
        label = {"single": "single cell", "single-fill": "filling cell"}.get(kind) or (
            lattice_label(kind)
        )
        for variant in launch.VARIANTS:
            tm = self.timed(
                run_opencl(case, 1, "float32", variant, deformation=deformation),
                run_opencl(case, 1, "float32", variant, warm=True, deformation=deformation),
            )
            extra = dict(
                **F32,
                variant=variant,
                lattice=kind,
                label=label,
                inside_fraction=inside_fraction(tm.output),
                **image_error(tm.output, ref),
            )
            tm.output = None
            for clock, name in (("kernel", "kernel only"), ("e2e", "end to end")):
                rows.append(result_row(case, f"opencl {variant} {name}", tm, clock, **extra))

    def numpy(self, case: Case, rows: list) -> tuple[np.ndarray, np.ndarray]:
        """The numpy reference: its row, and the exact image and face band."""
        tm = self.timed(run_numpy_reference(case), run_numpy_reference(case, case.warm_grid))
        exact = tm.output.astype(np.float64)
        band = face_band(case)
        self.results["face_band"].append(
            {
                "net": case.net,
                "size": case.size,
                "voxels": int(band.sum()),
                "fraction": float(band.mean()),
            }
        )
        rows.append(
            result_row(case, "numpy reference", tm, "e2e", **F32, **image_error(exact, exact))
        )
        return exact, band

    def newton(self, case: Case, rows: list, exact, band) -> None:
        """Newton (fused evaluator; at the smallest size also through `ffd.forward`)."""
        smallest = case.size == min(self.slow_sizes or self.results["settings"]["sizes"])
        for evaluator in ("fused", "ffd") if smallest else ("fused",):
            info = {"net": case.net, "size": case.size}
            tm = self.timed(
                run_newton(case, evaluator=evaluator, info=info),
                run_newton(case, case.warm_grid, evaluator),
            )
            label = (
                "newton + map_coordinates"
                if evaluator == "fused"
                else "newton (ffd.forward/.jacobian)"
            )
            rows.append(
                result_row(case, label, tm, "e2e", **F32, **image_error(tm.output, exact, band))
            )
            self.results["newton"].append(info)

    def vtk_rows(self, case: Case, rows: list, exact, band) -> None:
        """VTK, its grid transform calibrated once per net."""
        if case.net not in self.vtk:
            cfg, table, reached = vtk_calibrate(case, quick=self.quick)
            self.vtk[case.net] = (cfg, next(r for r in table if r.get("chosen")), reached)
            self.results["vtk_calibration"].append(
                {
                    "net": case.net,
                    "size": case.size,
                    "candidates": table,
                    "chosen": cfg.__dict__,
                    "equal_accuracy": reached,
                }
            )
        cfg, chosen, reached = self.vtk[case.net]
        tm = self.timed(run_vtk(case, cfg), run_vtk(case, cfg, case.warm_grid))
        extra = dict(
            vtk_config=cfg.label(),
            vtk_equal_accuracy=reached,
            vtk_param_error_max=chosen["param_error_max"],
            vtk_wrong_root_fraction=chosen["wrong_root_fraction"],
            **image_error(tm.output, exact, band),
        )
        rows.append(
            result_row(case, "vtk reslice (inverse grid transform)", tm, "e2e", **F32, **extra)
        )
        rows.append(result_row(case, "vtk reslice, Update() only", tm, "reslice", **F32, **extra))

    def opencl(self, case: Case, rows: list, exact, band) -> None:
        """OpenCL `warp` per order, dtype and variant; the work-group sweep at its size."""
        for order in self.orders:
            for dtype in self.dtypes:
                for variant in launch.VARIANTS:
                    tm = self.timed(
                        run_opencl(case, order, dtype, variant),
                        run_opencl(case, order, dtype, variant, warm=True),
                    )
                    err = (
                        image_error(tm.output, exact, band)
                        if order == 1 and dtype == "float32"
                        else {}
                    )
                    for clock, name in (("kernel", "kernel only"), ("e2e", "end to end")):
                        rows.append(
                            result_row(
                                case,
                                f"opencl {variant} {name}",
                                tm,
                                clock,
                                order=order,
                                dtype=dtype,
                                variant=variant,
                                **err,
                            )
                        )
        if case.size == self.sweep_size:
            self.results["workgroup_sweep"].extend(workgroup_sweep(self.rt, case, self.repeats))


def _size_limits(run: _Run, size: int, orders, results: dict) -> None:
    """The gather probe (at the first size), and the prefilter's passes against their
    floors at `size`³ when `orders` has 3."""
    if not results["gather_probe"]:
        results["gather_probe"] = probe_rows(run, min(PROBE_EDGE, 32 if run.quick else 256))
    if 3 in orders:
        results["prefilter_floors"].append(prefilter_floors(run, size))


def _limits(run: _Run, case: Case, orders, results: dict) -> None:
    """The locality floor of `case`, and order 3 against order 1 when `orders` has 3."""
    results["locality"].append(locality(run, case))
    results["layout_ab"].append(layout_ab(run, case))
    if 3 in orders:
        results["order_ratio"].append(order_ratio(run, case))


def run_bench(
    sizes: Sequence[int] | str | None = DEFAULT_SIZES,
    orders: Sequence[int] | str | None = DEFAULT_ORDERS,
    dtypes: Sequence[str] | str | None = DEFAULT_DTYPES,
    *,
    repeats: int = 5,
    slow_repeats: int = 5,
    json_path: str | None = None,
    plot_path: str | None = None,
    quick: bool = False,
    out: Callable[[str], object] = print,
    nets: Sequence[str] = NETS,
    output_size: int | None = None,
    methods: Sequence[str] | str = DEFAULT_METHODS,
    slow_sizes: Sequence[int] | str | None = None,
    slow_seconds: float = SLOW_SECONDS,
    slow_max_seconds: float = SLOW_MAX_SECONDS,
) -> dict:
    """Run the benchmark; print its tables through `out` and return the results (the JSON
    document: environment, settings, rows, Newton and VTK details, sweep, scaling, targets).

    Per net and size N: an N³ input (random float32; uint8 = its rounded ×255) whose box is
    the net's bounding box, warped onto an `output_size`³ grid (default N³) over the same
    bounds, mode constant. `quick` swaps the default sizes for `QUICK_SIZES` and tries fewer
    VTK settings (for tests). A method whose timed run takes over `slow_seconds` gets
    `slow_repeats` timed runs instead of `repeats`. `slow_sizes` limits the sizes Newton,
    VTK and the lattices' numpy + scipy baseline run at (default: all); each is skipped,
    with a note, at a size where one run is predicted (from the previous size) to take over
    `slow_max_seconds` (0: never). Method "lattices" adds, per case, the 4x4x4 plane and
    column lattices on the case's box (`birffd_cl.bench.lattices`; `results["lattices"]`
    and `results["lattice_targets"]`).
    """
    t_start = time.perf_counter()
    sizes = _parse_list(sizes or DEFAULT_SIZES, int)
    if quick and sizes == DEFAULT_SIZES:
        sizes = QUICK_SIZES
    orders = _parse_list(orders or DEFAULT_ORDERS, int)
    dtypes = _parse_list(dtypes or DEFAULT_DTYPES, str)
    methods = _parse_list(methods or DEFAULT_METHODS, str)
    slow_sizes = _parse_list(slow_sizes or (), int)
    nets = _parse_list(nets or NETS, str)
    bad = [m for m in methods if m not in METHODS]
    if bad:
        raise ValueError(f"unknown methods {bad}; choose from {','.join(METHODS)}")
    if repeats < 1 or slow_repeats < 1 or min(sizes) < 2:
        raise ValueError("need repeats >= 1, slow_repeats >= 1 and sizes >= 2")
    from ..engine.opencl import get_runtime

    rt = get_runtime() if {"opencl", "copy", "lattices", "limits"} & set(methods) else None
    env = environment(rt)
    settings = settings_record(
        dict(sizes=sizes, orders=orders, dtypes=dtypes, nets=nets, slow_sizes=slow_sizes),
        output_size=output_size,
        repeats=repeats,
        slow_repeats=slow_repeats,
        slow_seconds=slow_seconds,
        quick=quick,
        methods=methods,
    )
    settings["slow_max_seconds"] = slow_max_seconds
    print_header(env, settings, out)
    results = {
        "environment": env,
        "settings": settings,
        "rows": [],
        "floors": [],
        "face_band": [],
        "newton": [],
        "vtk_calibration": [],
        "workgroup_sweep": [],
        "lattices": [],
        "gather_probe": [],
        "locality": [],
        "layout_ab": [],
        "cu_scaling": [],
        "order_ratio": [],
        "prefilter_floors": [],
        "skipped": [],
    }
    run = _Run(
        rt,
        methods,
        orders,
        dtypes,
        repeats,
        slow_repeats,
        slow_seconds,
        quick,
        _sweep_size(sizes),
        slow_sizes,
        slow_max_seconds,
        results,
        out,
    )
    for size in sizes:
        edge = output_size or size
        floor = run.floors(size, edge**3, out) if "copy" in methods else None
        if "limits" in methods:
            _size_limits(run, size, orders, results)
        for net in nets:
            case = Case(net, load_lattice(example_path(net)), size, edge)
            rows = run.case(case)
            add_ratios(rows, floor)
            if rows:
                out("\n" + HEADER)
                for row in rows:
                    out(format_row(row))
            results["rows"].extend(rows)
            if "limits" in methods:
                _limits(run, case, orders, results)
            if "lattices" in methods:
                lattice_rows = run.lattices(case)
                print_lattice_rows(lattice_rows, out)
                results["lattices"].extend(lattice_rows)
            del case, rows
    if "cores" in methods:
        results["cu_scaling"] = [
            cu_scaling(run.sweep_size, orders=[o for o in orders if o in (1, 3)] or [1], out=out)
        ]
    print_tail(results, sizes, out)
    for note in results["skipped"]:
        out(f"# {note}")
    results["wall_seconds"] = time.perf_counter() - t_start
    out(f"\n# total wall time {results['wall_seconds']:.0f} s")
    if json_path:
        with open(json_path, "w") as fh:
            json.dump(results, fh, indent=1, default=json_default)
        out(f"# wrote {json_path}")
    if plot_path:
        plot_results(results, plot_path)
        out(f"# wrote {plot_path}")
    return results


# --- command line ----------------------------------------------------------------------------


def add_bench_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the `birffd bench` options to `parser`."""
    parser.add_argument(
        "--sizes",
        default=",".join(map(str, DEFAULT_SIZES)),
        help="volume edges N (N^3 input and output), default 128,256,384",
    )
    parser.add_argument(
        "--orders",
        default=",".join(map(str, DEFAULT_ORDERS)),
        help="interpolation orders for the OpenCL kernels (default 0,1,3)",
    )
    parser.add_argument(
        "--dtypes",
        default=",".join(DEFAULT_DTYPES),
        help="input dtypes for the OpenCL kernels (default uint8,float32)",
    )
    parser.add_argument("--nets", default=",".join(NETS), help="bundled nets (figure2,figure3)")
    parser.add_argument(
        "--output-size",
        type=int,
        metavar="M",
        help="fixed M^3 output grid (default: N^3, the input size)",
    )
    parser.add_argument(
        "--methods",
        default=",".join(DEFAULT_METHODS),
        help=f"subset of {','.join(METHODS)} (default all but cores; lattices: the 4x4x4 "
        "plane and column lattices against the single-cell map and numpy + scipy, "
        "--methods lattices runs only them; limits: the locality floor and the gather "
        "probe; cores: order 1 and 3 with 1 compute unit against all)",
    )
    parser.add_argument(
        "--slow-sizes",
        metavar="N,...",
        help="sizes Newton, VTK and the lattices' numpy + scipy baseline run "
        "at (default: all of --sizes)",
    )
    parser.add_argument(
        "--slow-max-seconds",
        type=float,
        default=SLOW_MAX_SECONDS,
        help="skip Newton/VTK/lattice numpy + scipy at a size where one run "
        "is predicted to take "
        f"longer (default {SLOW_MAX_SECONDS:g}; 0: never skip)",
    )
    parser.add_argument(
        "--repeats",
        type=int,
        default=5,
        help="timed runs per figure, at least (5; fast methods run until "
        f"{MIN_TIMED_SECONDS:g} s were timed, at most {MAX_REPEATS} runs)",
    )
    parser.add_argument(
        "--slow-repeats",
        type=int,
        default=5,
        help=f"timed runs for methods slower than {SLOW_SECONDS:g} s a run "
        "(5; fewer for a quicker run)",
    )
    parser.add_argument(
        "--render",
        action="store_true",
        help="benchmark the direct ray marcher against warp + VTK instead (frog labels and "
        "a 256^3 volume, under a bend and a lattice, at 512^2 and 1024^2)",
    )
    parser.add_argument("--json", metavar="OUT", help="write all results as JSON")
    parser.add_argument("--plot", metavar="OUT.png", help="plot throughput against size")
    parser.add_argument(
        "--quick",
        action="store_true",
        help=f"tiny sizes ({','.join(map(str, QUICK_SIZES))}) for a smoke test",
    )
    return parser


PASSED_OPTIONS = (
    "repeats",
    "slow_repeats",
    "quick",
    "output_size",
    "slow_sizes",
    "slow_max_seconds",
)
"""The `birffd bench` options that go to `run_bench` as they are, under their own names."""


def bench_main(args: argparse.Namespace) -> int:
    """Run `run_bench` from parsed `add_bench_arguments` options; returns the exit status
    (0, or 2 with a one-line message on stderr for bad options)."""
    if getattr(args, "render", False):
        return _render_main(args)
    try:
        run_bench(
            args.sizes,
            args.orders,
            args.dtypes,
            json_path=args.json,
            plot_path=args.plot,
            nets=_parse_list(args.nets, str),
            methods=_parse_list(args.methods, str),
            **{key: getattr(args, key) for key in PASSED_OPTIONS},
        )
    except ValueError as exc:
        print(f"birffd bench: error: {exc}", file=sys.stderr)
        return 2
    return 0


def _render_main(args: argparse.Namespace) -> int:
    import json

    from .render_bench import run_render_bench

    rows = run_render_bench(quick=args.quick, repeats=max(1, min(args.repeats, 3)))
    if args.json:
        from ..io.atomic import atomic_write_text

        atomic_write_text(args.json, json.dumps(rows, indent=2))
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="birffd bench", description=__doc__.splitlines()[0])
    return bench_main(add_bench_arguments(parser).parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
