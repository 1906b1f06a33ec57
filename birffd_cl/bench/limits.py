"""How close the warp gets to this machine's own limits (`birffd bench --methods limits,cores`).

- The locality floor: the identity net (control points on the corners of the case's box)
  warped by the same `warp()`, order 1, float32, onto the same grid as a bending net (the
  case's, and `tilted_net`, which fills the box). The identity's gathers have perfect
  input locality; a bend's ratio to it per output voxel is what its locality costs.
- The gather probe (kernels/probe.cl): the 8 trilinear gathers per voxel alone, without
  the closed-form inverse, at the identity's locality, at a rotation's (input rows and
  planes crossed every voxel or two, as in a bend) and scattered (every gather a cache
  miss): Mvoxel/s and gathers/s of this CPU.
- The input layouts (`layout_ab`): the same three nets end to end in C order and in bricks
  (`engine/layout.py`), interleaved, against the identity in C order, with the layout
  `warp()` chooses for each (the locality floor's lines name it too).
- Order 3 against order 1 (`order_ratio`): the same warps, interleaved, per net.
- The prefilter's floors (`prefilter_floors`): its two passes beside probes of their data
  flow without the recursions (kernels/probe.cl), interleaved, per size.
- Compute-unit scaling: order 1 and 3 end to end in child processes with
  `POCL_CPU_MAX_CU_COUNT` (and `POCL_MAX_PTHREAD_COUNT`) 1 and all, interleaved.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import time
from collections.abc import Callable

import numpy as np

from ..core.nets import from_planes
from ..core.solver import BirationalFFD, solve
from ..engine import launch
from .runs import Case, run_opencl

PROBE_EDGE = 256
"""Edge of the gather probe's volume (a power of two; 64 MiB of float32 at 256)."""
ROTATION_DEG = 30.0
ROTATION_AXIS = (1.0, 2.0, 3.0)
"""The probe's rotated pattern: 30 degrees about (1, 2, 3), so an output row crosses
input rows and planes every one to three voxels."""
PATTERNS = ("identity", "rotated", "scattered")
PROBES = (("identity", 1), ("rotated", 1), ("scattered", 1), ("identity", 8), ("rotated", 8))
"""(pattern, brick edge) pairs `probe_rows` measures: C order, then 8³ bricks."""
GATHERS_PER_VOXEL = 8
SCALING_NET = "figure3"
TILT = 0.25
"""Face tilt (radians, about) of `tilted_net`."""


def identity_net(case: Case) -> BirationalFFD:
    """The identity map of the case's box: control points on the box's corners (the rest
    box `warp()` takes from the case's input is the same box)."""
    ijk = np.indices((2, 2, 2)).transpose(1, 2, 3, 0).astype(float)
    return solve(case.lo + ijk * (case.hi - case.lo))


def tilted_net(case: Case, tilt: float = TILT) -> BirationalFFD:
    """A bending hexahedral net on the case's box: each face plane through its face's
    centre, its normal tilted by `tilt` (far faces) and -tilt/2 (near faces) towards the
    other two axes, so that output rows curve through the input and most output voxels
    sample it (unlike the paper's nets, whose box is mostly outside the deformed region)."""
    centre, planes = (case.lo + case.hi) / 2, []
    for axis in range(3):
        a, b = [k for k in range(3) if k != axis]
        for side in (0, 1):
            normal = np.zeros(3)
            normal[axis] = 1.0
            normal[a] += tilt if side else -tilt / 2
            normal[b] += 0.6 * tilt if side else -0.3 * tilt
            normal /= np.linalg.norm(normal)
            point = centre.copy()
            point[axis] = case.hi[axis] if side else case.lo[axis]
            planes.append(np.concatenate([[-normal @ point], normal]))
    return from_planes(*planes)


def _rotation(deg: float, axis) -> np.ndarray:
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    t = np.radians(deg)
    return np.eye(3) + np.sin(t) * k + (1 - np.cos(t)) * k @ k


def probe_map(pattern: str, n: int) -> tuple[np.ndarray, bool]:
    """The 16 floats of the probe's affine map (columns dx, dy, dz, origin; see
    kernels/probe.cl) and its scatter flag for `pattern`."""
    if pattern not in PATTERNS:
        raise ValueError(f"unknown probe pattern {pattern!r}; choose from {', '.join(PATTERNS)}")
    r = np.eye(3) if pattern != "rotated" else _rotation(ROTATION_DEG, ROTATION_AXIS)
    m = np.zeros(16, np.float32)
    for col in range(3):
        m[4 * col : 4 * col + 3] = r[:, col]
    m[12:15] = 4 * n + 0.25  # positive positions (wrapped into the volume), off the grid
    return m, pattern == "scattered"


def bricked(volume: np.ndarray, brick: int) -> np.ndarray:
    """A cube volume stored in bricks of edge `brick` (x fastest, then y, z; each brick C
    order), flat: the layout the probe reads with bricks."""
    n = volume.shape[0]
    if brick < 1 or n % brick or brick & (brick - 1):
        raise ValueError(f"bricks need a power-of-two edge dividing {n}, got {brick}")
    nb = n // brick
    b = volume.reshape(nb, brick, nb, brick, nb, brick).transpose(0, 2, 4, 1, 3, 5)
    return np.ascontiguousarray(b).ravel()


def gather_probe(rt, pattern: str, n: int = PROBE_EDGE, brick: int = 1) -> Callable:
    """A timed-run function of the gather probe over an `n`³ volume in `pattern`, the
    input stored in bricks of edge `brick` (1: C order); its output is the probe's result
    volume (the same for every `brick`: the bricks hold the same values)."""
    src = np.random.default_rng(n).random((n, n, n), dtype=np.float32)
    dst = np.empty_like(src)
    if brick > 1:
        src = bricked(src, brick)
    sbuf = launch.host_buffer(rt, src, write=False)
    dbuf = launch.host_buffer(rt, dst, write=True)
    m, scatter = probe_map(pattern, n)

    def run(first=False):
        t = time.perf_counter()
        ev = launch.launch_gather_probe(rt, sbuf, dbuf, n, m, scatter, brick)
        ev.wait()
        total = time.perf_counter() - t
        launch.sync_to_host(rt, dbuf, dst)
        return dst, {"kernel": (ev.profile.end - ev.profile.start) * 1e-9, "e2e": total}

    return run


def probe_rows(run, n: int = PROBE_EDGE) -> list[dict]:
    """The gather probe for every `PROBES` pair (`run` a `suite._Run`), each against the
    identity pattern in C order; prints one line each."""
    rows = []
    for pattern, brick in PROBES:
        fig = run.timed(gather_probe(run.rt, pattern, n, brick)).figures("kernel", n**3)
        fig.update(
            pattern=pattern,
            brick=brick,
            edge=n,
            gathers_per_s=fig["best_mvox_s"] * 1e6 * GATHERS_PER_VOXEL,
        )
        rows.append(fig)
    base = rows[0]["median_mvox_s"]
    for r in rows:
        r["x_identity"] = r["median_mvox_s"] / base
        layout = "C order" if r["brick"] == 1 else f"{r['brick']}^3 bricks"
        run.out(
            f"# gather probe {n}^3, {r['pattern']:9s} {layout:10s}: median "
            f"{r['median_mvox_s']:.0f} Mvoxel/s ({r['median_mvox_s'] * 8e-3:.2f} G gathers/s), "
            f"best {r['best_mvox_s']:.0f}; {r['x_identity']:.2f}x the identity in C order"
        )
    return rows


def _inside(out: np.ndarray) -> float:
    return float(np.count_nonzero(out)) / out.size


def locality(run, case: Case) -> dict:
    """The locality floor for `case` (`run` a `suite._Run`): the identity net, the case's
    net and `tilted_net`, order 1, float32, row variant, both clocks, measured side by
    side on the same grid, with each bend's ratio to the identity per output voxel and
    the share of output voxels that sample the input."""
    nets = {"identity": identity_net(case), case.net: case.ffd, "tilted": tilted_net(case)}
    times = {}
    for name, ffd in nets.items():
        job = run_opencl(case, 1, "float32", "row", deformation=ffd)
        times[name] = run.timed(job, run_opencl(case, 1, "float32", "row", True, ffd))
        times[name].info["input_layout"] = job.stats.details.get("input_layout", "c")
    rec = {"net": case.net, "size": case.size, "output_edge": case.out_size, "nets": {}}
    base = {c: times["identity"].figures(c, case.n_out) for c in ("e2e", "kernel")}
    for name, tm in times.items():
        entry = {"inside": _inside(tm.output), "input_layout": tm.info["input_layout"]}
        for clock in ("e2e", "kernel"):
            fig = tm.figures(clock, case.n_out)
            entry[clock] = {**fig, "x_identity": base[clock]["median_s"] / fig["median_s"]}
        rec["nets"][name] = entry
        if name != "identity":
            run.out(
                f"# locality floor {case.size}^3, {name} net against the identity net, "
                f"end to end: {entry['e2e']['median_mvox_s']:.0f} / "
                f"{base['e2e']['median_mvox_s']:.0f} Mvoxel/s = "
                f"{entry['e2e']['x_identity']:.2f}x (kernel only "
                f"{entry['kernel']['x_identity']:.2f}x; {100 * entry['inside']:.0f}% of its "
                f"output voxels sample the input; input layout {entry['input_layout']}, "
                f"identity {rec['nets']['identity']['input_layout']})"
            )
    return rec


def interleaved(jobs: dict, rounds: int) -> dict:
    """Each job once (warm-up), then all of them in turn `rounds` times: `{"wall": {key:
    median seconds}, "cpu": {key: median process CPU seconds}}`."""
    clocks = {"wall": {j: [] for j in jobs}, "cpu": {j: [] for j in jobs}}
    for job in jobs.values():
        job()
    for _ in range(rounds):
        for key, job in jobs.items():
            c, t = time.process_time(), time.perf_counter()
            job()
            clocks["wall"][key].append(time.perf_counter() - t)
            clocks["cpu"][key].append(time.process_time() - c)
    return {k: {j: statistics.median(v[j]) for j in jobs} for k, v in clocks.items()}


LAYOUT_ROUNDS = 5
"""Interleaved rounds of `layout_ab` (2 in a quick bench)."""


def layout_ab(run, case: Case) -> dict:
    """The input layouts A/B (`run` a `suite._Run`): the identity, the case's net and
    `tilted_net`, order 1, float32, end to end, each in C order and in bricks, all
    interleaved for `LAYOUT_ROUNDS` rounds after a warm-up; medians of wall and process CPU
    time, each as a ratio to the identity in C order, and the layout `warp()` chooses.
    Prints one line per net."""
    nets = {"identity": identity_net(case), case.net: case.ffd, "tilted": tilted_net(case)}
    rounds = 2 if run.quick else LAYOUT_ROUNDS
    layouts = ("c", "bricks")
    jobs = {
        (name, lay): run_opencl(case, 1, "float32", "row", deformation=ffd, input_layout=lay)
        for name, ffd in nets.items()
        for lay in layouts
    }
    chosen = {}
    for name, ffd in nets.items():
        auto = run_opencl(case, 1, "float32", "row", deformation=ffd)
        auto()
        chosen[name] = auto.stats.details.get("input_layout", "c")
    load0 = os.getloadavg()
    med = interleaved(jobs, rounds)
    rec = {"net": case.net, "size": case.size, "load_before": load0, "nets": {}}
    for name in nets:
        entry = {"chosen": chosen[name]}
        for lay in layouts:
            entry[lay] = {
                k: med[k][("identity", "c")] / med[k][(name, lay)] for k in ("wall", "cpu")
            }
            entry[lay]["seconds"] = med["wall"][(name, lay)]
        rec["nets"][name] = entry
        run.out(
            f"# input layout {case.size}^3, {name} net, end to end x identity in C order: "
            f"C order {entry['c']['wall']:.2f} (cpu {entry['c']['cpu']:.2f}), bricks "
            f"{entry['bricks']['wall']:.2f} (cpu {entry['bricks']['cpu']:.2f}); warp() "
            f"chooses {chosen[name]} (load average {os.getloadavg()[0]:.2f})"
        )
    rec["load_after"] = os.getloadavg()
    return rec


ORDER_ROUNDS = 7
"""Interleaved order 1 / order 3 pairs `order_ratio` times per net (2 in a quick bench)."""


def timed_median(samples: list[float]) -> float:
    """Median of an `interleaved` job's per-call samples without the first, its warm-up."""
    return statistics.median(samples[1:])


def _keeping_prefilter(job: Callable, seconds: list) -> Callable:
    """`job` (a `run_opencl` run) appending each run's prefilter wall time to `seconds`."""

    def run(first=False):
        result = job(first)
        seconds.append(job.stats.details["prefilter_seconds"])
        return result

    return run


def order_ratio(run, case: Case) -> dict:
    """Order 3 against order 1 end to end (`warp()`, float32, row variant) for the case's
    net, `tilted_net` and the identity (`run` a `suite._Run`): after a warm-up, order 1 and
    3 alternate `ORDER_ROUNDS` times; the ratio of the medians, of wall time and of the
    process's CPU time (which other jobs' load disturbs less). Order 3 filters afresh
    each time, as one warp does; "3c" beside it takes the coefficients of its earlier runs
    from `engine.coeff_cache`, as frames of one input do (`x_order1_cached`). Order 3
    is split into its prefilter (`WarpStats.details["prefilter_seconds"]`, median of
    the timed runs) and the rest (the cubic stencil, the map, the host), which bounds the
    ratio a faster prefilter could reach (`x_order1_free_prefilter`) and gives the
    prefilter time 0.5x would need (`prefilter_budget_s`). Prints two lines per net."""
    nets = {case.net: case.ffd, "tilted": tilted_net(case), "identity": identity_net(case)}
    rounds = 2 if run.quick else ORDER_ROUNDS
    rec = {"net": case.net, "size": case.size, "load_before": os.getloadavg(), "nets": {}}
    for name, ffd in nets.items():
        jobs = {o: run_opencl(case, int(o), "float32", "row", deformation=ffd) for o in ("1", "3")}
        jobs["3c"] = run_opencl(case, 3, "float32", "row", deformation=ffd, cached=True)
        prefilter: list[float] = []
        jobs["3"] = _keeping_prefilter(jobs["3"], prefilter)
        med = interleaved(jobs, rounds)
        t1, t3 = med["wall"]["1"], med["wall"]["3"]
        tp = timed_median(prefilter)
        entry = {
            "seconds": med,
            "x_order1": t1 / t3,
            "x_order1_cpu": med["cpu"]["1"] / med["cpu"]["3"],
            "order3_mvox_s": case.n_out / t3 / 1e6,
            "x_order1_cached": t1 / med["wall"]["3c"],
            "x_order1_cached_cpu": med["cpu"]["1"] / med["cpu"]["3c"],
            "prefilter_s": tp,
            "prefilter_fraction": tp / t3,
            "x_order1_free_prefilter": t1 / (t3 - tp),
            "prefilter_budget_s": 2 * t1 - (t3 - tp),
        }
        rec["nets"][name] = entry
        run.out(
            f"# order 3 / order 1 {case.size}^3, {name} net, end to end, interleaved: "
            f"{entry['x_order1']:.2f}x (cpu {entry['x_order1_cpu']:.2f}x; order 3 "
            f"{entry['order3_mvox_s']:.0f} Mvoxel/s; coefficients cached "
            f"{entry['x_order1_cached']:.2f}x, cpu {entry['x_order1_cached_cpu']:.2f}x; "
            f"load average {os.getloadavg()[0]:.2f})"
        )
        budget = entry["prefilter_budget_s"]
        run.out(
            f"#   order 3 = prefilter {tp * 1e3:.1f} ms ({entry['prefilter_fraction']:.0%}) + "
            f"the rest {(t3 - tp) * 1e3:.1f} ms; with a free prefilter "
            f"{entry['x_order1_free_prefilter']:.2f}x; 0.5x needs a prefilter of "
            + (f"{budget * 1e3:.1f} ms" if budget > 0 else "less than nothing")
        )
    rec["load_after"] = os.getloadavg()
    return rec


FLOOR_ROUNDS = 7
"""Interleaved rounds of `prefilter_floors` after its warm-up (2 in a quick bench)."""


def _event_timed(enqueue: Callable, seconds: list) -> Callable:
    """A job enqueuing one kernel (`enqueue()` returns its event), waiting for it and
    appending its event time to `seconds`."""

    def job():
        ev = enqueue()
        ev.wait()
        seconds.append((ev.profile.end - ev.profile.start) * 1e-9)

    return job


def prefilter_floors(run, size: int) -> dict:
    """Order 3's prefilter passes against their data-movement floors at `size`³ float32
    (`run` a `suite._Run`): `prefilter_z` and `prefilter_yx` enqueued as
    `launch.cubic_coefficients` enqueues them (reach `CUBIC_REACH`), and on the same grid
    and buffers the floor probes (kernels/probe.cl): the z pass's (its input read, the work
    volume written; then with the anticausal sweep's round trip) and the yx pass's stages
    (`launch.YX_FLOOR_STAGES`: the conversion to float32, + the y pass's round trip, + the
    x pass's transposes). All interleaved, the real passes first in each round, for
    `FLOOR_ROUNDS` rounds after a warm-up; medians of event time (the key figures) and of
    process CPU time. Prints two lines."""
    rt = run.rt
    data = np.random.default_rng(size).random((size, size, size, 1), dtype=np.float32)
    grid = launch.prefilter_grid(data.shape, launch.CUBIC_PAD, launch.CUBIC_REACH)
    defines = launch.prefilter_defines(rt, data.dtype, shape=grid.shape)
    work = np.zeros(grid.shape, np.float64 if defines["USE_FP64"] else np.float32)
    out, status = np.zeros(grid.shape, np.float32), np.zeros(1, np.int32)
    src_buf = launch.host_buffer(rt, data, write=False)
    work_buf, out_buf = launch.scratch_buffer(rt, work), launch.host_buffer(rt, out, write=True)
    status_buf = launch.scratch_buffer(rt, status)
    kz = rt.kernel("prefilter", "prefilter_z", defines)
    kyx = rt.kernel("prefilter", "prefilter_yx", defines)
    enqueue = {
        "z": lambda: launch.launch_prefilter_z(rt, kz, grid, src_buf, work_buf),
        "yx": lambda: launch.launch_prefilter_yx(rt, kyx, grid, work_buf, out_buf, status_buf),
        "z_floor": lambda: launch.launch_prefilter_z_floor(rt, defines, grid, src_buf, work_buf),
        "z_floor_back": lambda: launch.launch_prefilter_z_floor(
            rt, defines, grid, src_buf, work_buf, back=True
        ),
    }
    for stage in range(len(launch.YX_FLOOR_STAGES)):
        enqueue[f"yx_floor_{stage}"] = lambda stage=stage: launch.launch_prefilter_yx_floor(
            rt, defines, grid, work_buf, out_buf, status_buf, stage
        )
    events = {k: [] for k in enqueue}
    jobs = {k: _event_timed(f, events[k]) for k, f in enqueue.items()}
    rounds = 2 if run.quick else FLOOR_ROUNDS
    load0 = os.getloadavg()
    med = interleaved(jobs, rounds)
    event = {k: timed_median(v) for k, v in events.items()}
    rec = {"size": size, "padded_shape": list(grid.shape), "rounds": rounds}
    rec.update(load_before=load0, event_s=event, wall_s=med["wall"], cpu_s=med["cpu"])
    yx_last = f"yx_floor_{len(launch.YX_FLOOR_STAGES) - 1}"
    for clock in ("event", "cpu"):
        t = rec[f"{clock}_s"]
        rec[f"{clock}_ratios"] = {
            "z_x_floor": t["z"] / t["z_floor"],
            "z_x_floor_back": t["z"] / t["z_floor_back"],
            **{f"yx_x_floor_{s}": t["yx"] / t[f"yx_floor_{s}"] for s in range(3)},
            "passes_s": t["z"] + t["yx"],
            "floors_s": t["z_floor_back"] + t[yx_last],
            "x_floors": (t["z"] + t["yx"]) / (t["z_floor_back"] + t[yx_last]),
        }
    rec["load_after"] = os.getloadavg()
    ms, r = {k: v * 1e3 for k, v in event.items()}, rec["event_ratios"]
    run.out(
        f"# prefilter {size}^3 (event time): z pass {ms['z']:.1f} ms (floor "
        f"{ms['z_floor']:.1f}: {r['z_x_floor']:.2f}x; + anticausal round trip "
        f"{ms['z_floor_back']:.1f}: {r['z_x_floor_back']:.2f}x), yx pass {ms['yx']:.1f} ms "
        f"(floors: conversion {ms['yx_floor_0']:.1f}, + y round trip {ms['yx_floor_1']:.1f}, "
        f"+ x transposes {ms['yx_floor_2']:.1f}: {r['yx_x_floor_2']:.2f}x), sum of floors "
        f"{r['floors_s'] * 1e3:.1f} ms against {r['passes_s'] * 1e3:.1f} ms: "
        f"{r['x_floors']:.2f}x (load average {load0[0]:.2f})"
    )
    cpu, c = {k: v * 1e3 for k, v in med["cpu"].items()}, rec["cpu_ratios"]
    run.out(
        f"#   process CPU time: z pass {cpu['z']:.1f} ms (floors {cpu['z_floor']:.1f}, "
        f"{cpu['z_floor_back']:.1f}: {c['z_x_floor_back']:.2f}x), yx pass {cpu['yx']:.1f} ms "
        f"(floors {cpu['yx_floor_0']:.1f}, {cpu['yx_floor_1']:.1f}, {cpu['yx_floor_2']:.1f}: "
        f"{c['yx_x_floor_2']:.2f}x), sum of floors {c['floors_s'] * 1e3:.1f} ms against "
        f"{c['passes_s'] * 1e3:.1f} ms: {c['x_floors']:.2f}x"
    )
    return rec


# --- compute-unit scaling --------------------------------------------------------------------


def _child(size: int, orders: list[int], repeats: int) -> dict:
    """In a child process: end-to-end seconds per order (median of `repeats`)."""
    from ..core.lattice import example_path, load_lattice
    from ..engine.opencl import get_runtime

    case = Case(SCALING_NET, load_lattice(example_path(SCALING_NET)), size, size)
    result = {"compute_units": int(get_runtime().device.max_compute_units)}
    for order in orders:
        run = run_opencl(case, order, "float32", "row")
        run()
        result[str(order)] = statistics.median(run()[1]["e2e"] for _ in range(repeats))
    return result


def cu_scaling(size: int, orders=(1, 3), repeats: int = 5, rounds: int = 3, out=print) -> dict:
    """Order 1 and 3 end to end on `SCALING_NET` at `size`³ with 1 compute unit and with
    all of them, each in child processes (`rounds` of each, interleaved); the speed-up
    is the ratio of the medians. Reports the load average beside it."""
    counts = (1, os.cpu_count() or 1)
    times = {c: {str(o): [] for o in orders} for c in counts}
    seen = {}
    load0 = os.getloadavg()
    for _ in range(rounds):
        for cu in counts:
            env = dict(os.environ, POCL_CPU_MAX_CU_COUNT=str(cu), POCL_MAX_PTHREAD_COUNT=str(cu))
            args = [sys.executable, "-m", __name__, str(size), ",".join(map(str, orders))]
            proc = subprocess.run(
                args + [str(repeats)], env=env, capture_output=True, text=True, check=True
            )
            got = json.loads(proc.stdout.strip().splitlines()[-1])
            seen[cu] = got["compute_units"]
            for o in orders:
                times[cu][str(o)].append(got[str(o)])
    rec = {
        "net": SCALING_NET,
        "size": size,
        "compute_units": seen,
        "load_before": load0,
        "load_after": os.getloadavg(),
        "seconds": times,
        "speedup": {},
    }
    lo, hi = counts
    for o in orders:
        s = statistics.median(times[lo][str(o)]) / statistics.median(times[hi][str(o)])
        rec["speedup"][str(o)] = s
        out(
            f"# compute units {seen[lo]} -> {seen[hi]}, order {o}, {SCALING_NET} {size}^3 end "
            f"to end: {s:.2f}x (load average {load0[0]:.2f} before, "
            f"{rec['load_after'][0]:.2f} after)"
        )
    return rec


if __name__ == "__main__":
    _size, _orders, _repeats = sys.argv[1:4]
    print(json.dumps(_child(int(_size), [int(o) for o in _orders.split(",")], int(_repeats))))
