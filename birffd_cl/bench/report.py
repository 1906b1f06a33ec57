"""What a benchmark run reports: result rows and their ratios, the printed tables, the
settings and header text, and the JSON document's encoding."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..engine.warp import PARAM_ERROR_BOUND
from .baselines import NEWTON_MAX_ITER
from .lattices import LATTICE_NOTE, print_lattice_targets
from .measure import MAX_REPEATS, MIN_TIMED_SECONDS, Timing
from .runs import OFF_THRESHOLD, WARMUP_EDGE, Case

FLAT_RATIO = 1.25
"""Cost per voxel counts as flat across sizes when its max/min ratio is at most this."""

HEADER = (
    f"{'net':8} {'size':>5} {'method':36} {'ord':>3} {'dtype':7} {'runs':>4} "
    f"{'best':>9} {'median':>9} {'warm s':>7} {'MiB tr':>7} {'MiB rss':>7} "
    f"{'x numpy':>8} {'x newton':>8} {'x vtk':>7} {'%copy':>6} {'max err':>8} "
    f"{'%off':>6}"
)


def format_row(row: dict) -> str:
    """One line of a case's table (`HEADER`)."""

    def f(key, fmt):
        v = row.get(key)
        return format(v, fmt) if isinstance(v, int | float) else "-"

    off = format(100 * row["fraction_off"], "6.3f") if "fraction_off" in row else "-"
    return (
        f"{row['net']:8} {row['size']:>5} {row['method']:36} {f('order', '>3')} "
        f"{row.get('dtype') or '-':7} {row['runs']:>4} {f('best_mvox_s', '9.2f')} "
        f"{f('median_mvox_s', '9.2f')} {f('warmup_s', '7.2f')} {f('traced_mib', '7.1f')} "
        f"{f('rss_mib', '7.1f')} {f('x_numpy', '8.1f')} {f('x_newton', '8.1f')} "
        f"{f('x_vtk', '7.1f')} {f('percent_of_copy', '6.1f')} "
        f"{f('max_abs_error', '8.1e')} {off:>6}"
    )


def result_row(case: Case, method: str, timing: Timing, clock: str, **extra) -> dict:
    """A row of the results: one method's figures on one clock, for one case."""
    row = {
        "net": case.net,
        "size": case.size,
        "output_edge": case.out_size,
        "method": method,
        "clock": clock,
        **timing.figures(clock, case.n_out),
        "warmup_s": timing.warmup_s,
        "slow": timing.slow,
        **extra,
    }
    if clock == "e2e":
        row["traced_mib"] = None if timing.traced_peak is None else timing.traced_peak / 2**20
        row["rss_mib"] = None if timing.rss_peak is None else timing.rss_peak / 2**20
    return row


def settings_record(
    lists: dict[str, Sequence],
    *,
    output_size: int | None,
    repeats: int,
    slow_repeats: int,
    slow_seconds: float,
    quick: bool,
    methods: Sequence[str],
) -> dict:
    """The `settings` of the JSON document, with the header's notes on method; `lists` are
    the sizes, orders, dtypes, nets and slow sizes (an empty one: "all")."""
    listed = {key: list(values) for key, values in lists.items()}
    return {
        **{key: listed[key] for key in ("sizes", "orders", "dtypes", "nets")},
        "output": f"{output_size}^3" if output_size else "N^3 (= input)",
        "repeats": repeats,
        "slow_repeats": slow_repeats,
        "slow_seconds": slow_seconds,
        "slow_sizes": listed["slow_sizes"] or "all",
        "quick": quick,
        "methods": list(methods),
        "timing": (
            f"best and median of at least {repeats} timed runs (fast methods: more, up "
            f"to {MAX_REPEATS}, until {MIN_TIMED_SECONDS:g} s were timed) after one "
            "warm-up; a method whose "
            f"first timed run takes over {slow_seconds:g} s gets {slow_repeats} timed "
            f"run(s) instead ('runs' column). Warm-up: a {WARMUP_EDGE}^3 warp for "
            "OpenCL (builds the kernel the timed runs use); a "
            f"{WARMUP_EDGE}^3 output for the host baselines (nothing to compile). "
            "Mvoxel/s of output voxels."
        ),
        "memory": (
            "measured during the first timed run: 'MiB tr' = tracemalloc peak (numpy "
            "and Python allocations only), 'MiB rss' = RSS high-water mark above the "
            "RSS before the run (all allocations: OpenCL, VTK, numpy; memory the "
            "process already holds from earlier runs is reused and not counted)"
        ),
        "newton": (
            f"newton_inverse: float64, analytic Jacobian, tolerance {PARAM_ERROR_BOUND:g}"
            " in parameter space (= PARAM_ERROR_BOUND, the kernels' guaranteed error), "
            f"at most {NEWTON_MAX_ITER} iterations, affine start, step capped at 0.5; "
            "sampled with scipy.ndimage.map_coordinates order 1 at Newton's positions"
        ),
        "vtk": (
            "vtkImageReslice (linear, 2 threads) with the inverse of a vtkGridTransform "
            "sampling φ over the input box; grid, margin, tolerance and iterations chosen "
            "per net by measurement (table below)"
        ),
        "errors": (
            f"against the numpy reference (float64, exact); 'max err' and '%off' (voxels "
            f"off by > {OFF_THRESHOLD:g}) leave out the voxels within "
            f"{PARAM_ERROR_BOUND:g} (parameter space) of a face of the deformed region, "
            "which any method may put either side"
        ),
        "lattices": LATTICE_NOTE,
    }


def print_header(env: dict, settings: dict, out) -> None:
    out(
        f"# birffd bench: {env['cpu']}, {env['cores']} cores; Python {env['python']}, "
        f"numpy {env['numpy']}, scipy {env['scipy']}"
    )
    if "device" in env:
        out(
            f"# OpenCL: {env['device']}, PoCL {env['pocl']}, LLVM {env['llvm']}, "
            f"{env['compute_units']} compute units, max work-group {env['max_work_group_size']}"
            f"; POCL_*/PYOPENCL_* env {env['env'] or '{}'}"
        )
        out(f"# work-groups: row {env['work_group']['row']}; voxel {env['work_group']['voxel']}")
    if env.get("vtk"):
        out(f"# VTK {env['vtk']} ({env['vtk_threads']} threads, SMP {env['vtk_smp_backend']})")
    out(
        f"# sizes {settings['sizes']}, output {settings['output']}, repeats "
        f"{settings['repeats']}, slow repeats {settings['slow_repeats']} (runs over "
        f"{settings['slow_seconds']:g} s), Newton/VTK sizes {settings['slow_sizes']}, skipped "
        f"where one run is predicted over {settings['slow_max_seconds']:g} s (0: never)"
    )
    for key in ("timing", "memory", "newton", "vtk", "errors", "lattices"):
        if key != "lattices" or "lattices" in settings["methods"]:
            out(f"# {key}: {settings[key]}")


def json_default(o):
    """`json.dump`'s encoder for numpy scalars and arrays (anything else: its `str`)."""
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def add_ratios(case_rows: list[dict], floor: float | None) -> None:
    """Speed-ups over numpy, Newton and VTK, and the share of the copy floor, per row."""

    def best(method):
        return next((r["best_mvox_s"] for r in case_rows if r["method"] == method), None)

    refs = {
        "x_numpy": best("numpy reference"),
        "x_newton": best("newton + map_coordinates"),
        "x_vtk": best("vtk reslice (inverse grid transform)"),
    }
    for row in case_rows:
        for key, ref in refs.items():
            row[key] = row["best_mvox_s"] / ref if ref else None
        row["percent_of_copy"] = 100 * row["best_mvox_s"] / floor if floor else None


def local_label(ls) -> str:
    return "x".join(str(v) for v in ls) if isinstance(ls, tuple | list) else str(ls)


def print_tail(results: dict, sizes, out) -> None:
    """The tables after the per-case rows: Newton, VTK calibration, work-group sweep,
    scaling, targets and the lattices' targets (`results["scaling"]`, `results["targets"]`
    and `results["lattice_targets"]` are filled here)."""
    print_newton(results["newton"], out)
    for cal in results["vtk_calibration"]:
        print_vtk_calibration(cal, out)
    print_sweep(results["workgroup_sweep"], out)
    results["scaling"] = scaling(results["rows"], sizes, out)
    results["targets"] = targets(results["rows"], out)
    results["lattice_targets"] = print_lattice_targets(results.get("lattices", []), out)


def print_newton(newton: list[dict], out) -> None:
    if not newton:
        return
    out("\n# Newton (per voxel, inside = inside the deformed region by the closed form)")
    out(
        f"{'net':8} {'size':>5} {'evaluator':9} {'inside':>10} {'it mean':>7} {'it p99':>6} "
        f"{'it max':>6} {'it all':>6} {'%nonconv':>9} {'err conv':>9} {'err inside':>10}"
    )
    for n in newton:
        out(
            f"{n['net']:8} {n['size']:>5} {n['evaluator']:9} {n['inside_voxels']:>10} "
            f"{n['iterations_inside_mean']:7.2f} {n['iterations_inside_p99']:6.0f} "
            f"{n['iterations_inside_max']:6d} {n['iterations_all_mean']:6.2f} "
            f"{100 * n['nonconverged_inside_fraction']:9.4f} "
            f"{n['param_error_max_converged']:9.1e} {n['param_error_max_inside']:10.1e}"
        )


def print_vtk_calibration(cal: dict, out) -> None:
    out(
        f"\n# VTK grid transforms tried for {cal['net']} (parameter error vs the closed form "
        f"at inside points; target {PARAM_ERROR_BOUND:g}); equal accuracy "
        f"{'reached' if cal['equal_accuracy'] else 'NOT reached: chosen = most accurate'}"
    )
    for r in cal["candidates"]:
        out(
            f"  {'*' if r.get('chosen') else ' '} {r['config']['label']:48} max "
            f"{r['param_error_max']:8.1e} p99.9 {r['param_error_p999']:8.1e} median "
            f"{r['param_error_median']:8.1e} wrong root {100 * r['wrong_root_fraction']:6.2f}% "
            f"{r['all_mpts_s']:6.2f} Mpts/s"
        )


def print_sweep(sweep: list[dict], out) -> None:
    if not sweep:
        return
    out("\n# work-group sweep (kernel only, order 1, float32; * = the library's default)")
    for r in sweep:
        out(
            f"  {r['net']:8} {r['size']:>5} {r['variant']:6} local "
            f"{local_label(r['local_size']):>7}"
            f"{'*' if r['default'] else ' '} best {r['best_mvox_s']:9.1f} median "
            f"{r['median_mvox_s']:9.1f} Mvoxel/s"
        )
    for net in sorted({r["net"] for r in sweep}):
        top = max((r for r in sweep if r["net"] == net), key=lambda r: r["best_mvox_s"])
        out(f"  fastest for {net}: {top['variant']} local {local_label(top['local_size'])}")


def scaling(rows: list[dict], sizes, out) -> list[dict]:
    """ns per output voxel across sizes, per net, method, order and dtype."""
    per_key = {}
    for r in rows:
        key = (r["net"], r["method"], r.get("order"), r.get("dtype"))
        per_key.setdefault(key, {})[r["size"]] = 1e3 / r["best_mvox_s"]
    found = []
    if len(sizes) <= 1:
        return found
    out(
        f"\n# scaling: ns per output voxel (best) by size; ratio = max/min over sizes, "
        f"flat when <= {FLAT_RATIO:g}"
    )
    for (net, method, order, dtype), per in per_key.items():
        if len(per) < 2:
            continue
        ratio = max(per.values()) / min(per.values())
        flat = ratio <= FLAT_RATIO
        found.append(
            {
                "net": net,
                "method": method,
                "order": order,
                "dtype": dtype,
                "ns_per_voxel": per,
                "ratio": ratio,
                "flat": flat,
            }
        )
        cells = " ".join(f"{s}:{v:9.2f}" for s, v in sorted(per.items()))
        out(
            f"  {net:8} {method:36} o{order} {dtype or '-':7} {cells}  ratio {ratio:5.2f}"
            f" {'flat' if flat else 'NOT flat'}"
        )
    return found


def targets(rows: list[dict], out) -> list[dict]:
    """The best OpenCL variant, end to end, order 1 float32, against Newton and VTK."""
    found = []
    out(
        "\n# targets, end to end, order 1 float32 (best OpenCL variant): >= 300x Newton, "
        ">= 100x VTK"
    )
    for net, size in sorted({(r["net"], r["size"]) for r in rows}):
        sel = [r for r in rows if r["net"] == net and r["size"] == size]
        cl = [
            r
            for r in sel
            if r["method"].startswith("opencl")
            and r["clock"] == "e2e"
            and r.get("order") == 1
            and r.get("dtype") == "float32"
        ]
        if not cl:
            continue
        top = max(cl, key=lambda r: r["best_mvox_s"])
        t = {
            "net": net,
            "size": size,
            "variant": top["variant"],
            "mvox_s": top["best_mvox_s"],
            "x_newton": top.get("x_newton"),
            "x_vtk": top.get("x_vtk"),
        }
        vtk_row = next((r for r in sel if r["method"].startswith("vtk")), None)
        t["vtk_equal_accuracy"] = vtk_row["vtk_equal_accuracy"] if vtk_row else None
        t["newton_ok"] = None if t["x_newton"] is None else t["x_newton"] >= 300
        t["vtk_ok"] = None if t["x_vtk"] is None else t["x_vtk"] >= 100
        found.append(t)
        out(
            f"  {net:8} {size:>5} {top['variant']:5} {top['best_mvox_s']:9.1f} Mvoxel/s  "
            f"vs Newton {_verdict(t['x_newton'], t['newton_ok'])}  vs VTK "
            f"{_verdict(t['x_vtk'], t['vtk_ok'])}{_vtk_note(vtk_row)}"
        )
    return found


def _verdict(x, ok) -> str:
    return "-" if x is None else f"{x:7.1f}x ({'met' if ok else 'NOT met'})"


def _vtk_note(vtk_row: dict | None) -> str:
    if not vtk_row:
        return ""
    return (
        " [VTK "
        + (
            "at equal accuracy"
            if vtk_row["vtk_equal_accuracy"]
            else "NOT at equal accuracy (its best)"
        )
        + f": sampled param error {vtk_row['vtk_param_error_max']:.1e}, image max "
        f"err {vtk_row.get('max_abs_error', float('nan')):.1e}, "
        f"{100 * vtk_row.get('fraction_off', float('nan')):.3f}% voxels off]"
    )
