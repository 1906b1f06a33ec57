"""Warp throughput: birffd_cl's OpenCL kernels against the numpy reference, numpy +
scipy.ndimage.map_coordinates, and a plain OpenCL copy kernel, measured in one run.

    python benchmarks/warp.py                       # 128^3, 256^3, 384^3 inputs -> 256^3 output
    python benchmarks/warp.py --sizes 128 --repeats 3 --json out.json

Each input volume (float32) is placed so that its box is the net's bounding box and is
warped through the paper's Figure 2 (type 1,1,1) and Figure 3 (type 1,1,2) nets onto a
256^3 grid over the net's bounds, trilinear, mode constant. Figures are Mvoxel/s of
output: best and median of `--repeats` runs after one warm-up run (the warm-up includes
the kernel build; its time is reported separately).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
import tracemalloc

import numpy as np
from scipy import ndimage

from birffd_cl import closed_form, launch
from birffd_cl.grid import Grid
from birffd_cl.lattice import example_path, load_lattice
from birffd_cl.opencl import get_runtime
from birffd_cl.warp import WarpStats, env_summary, warp

OUT = (256, 256, 256)


def timed(fn, repeats):
    """(best, median, warm-up) seconds and the last result; fn returns (result, seconds|None)."""
    t0 = time.perf_counter()
    _, inner = fn()
    warm = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        result, inner = fn()
        times.append(inner if inner is not None else time.perf_counter() - t0)
    return min(times), statistics.median(times), warm, result


def peak_bytes(fn):
    tracemalloc.start()
    tracemalloc.reset_peak()
    fn()
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return peak


def scipy_baseline(vol, ffd, spacing, origin, out_grid):
    """numpy closed-form coordinates + scipy.ndimage.map_coordinates(order=1).

    Coordinates are evaluated with broadcasting (float64) per slab of 16 planes, and
    map_coordinates only samples the voxels inside the deformed region.
    """
    block = closed_form.compose_affine(ffd.inverse_coefficients(), out_grid.index_to_world())
    n = np.array(vol.shape[::-1], float)
    out = np.zeros(out_grid.shape, np.float32)
    nz, ny, nx = out_grid.shape
    for z0 in range(0, nz, 16):
        z1 = min(nz, z0 + 16)
        stu = closed_form.inverse_map_grid(block, (z0, z1), ny, nx)
        inside = np.all((stu >= 0) & (stu <= 1), axis=-1)
        coords = np.clip(stu[inside] * n - 0.5, 0, n - 1)[:, ::-1].T
        out[z0:z1][inside] = ndimage.map_coordinates(vol, coords, order=1, mode="nearest")
    return out


def copy_kernel(rt, n_voxels):
    src = np.ones(n_voxels, np.float32)
    dst = np.empty(n_voxels, np.float32)
    sbuf = launch.host_buffer(rt, src, write=False)
    dbuf = launch.host_buffer(rt, dst, write=True)

    def run():
        ev = launch.launch_copy(rt, sbuf, dbuf, n_voxels)
        ev.wait()
        return None, (ev.profile.end - ev.profile.start) * 1e-9

    return run


def measure_case(ffd, vol, spacing, origin, out_grid, args) -> dict:
    """All methods on one net and input size: label -> figures and output."""
    n_out = int(np.prod(out_grid.shape))
    common = dict(spacing=spacing, origin=origin, like=out_grid, order=1)

    def run_cl(variant, kernel_only):
        def fn():
            stats = WarpStats()
            t = time.perf_counter()
            out = warp(vol, ffd, variant=variant, stats=stats, **common)
            total = time.perf_counter() - t
            return out, stats.kernel_seconds if kernel_only else total
        return fn

    methods = [
        ("opencl row kernel-only", run_cl("row", True), args.repeats),
        ("opencl row end-to-end", run_cl("row", False), args.repeats),
        ("opencl voxel kernel-only", run_cl("voxel", True), args.repeats),
        ("numpy+map_coordinates",
         lambda: (scipy_baseline(vol, ffd, spacing, origin, out_grid), None),
         args.numpy_repeats),
        ("numpy reference", lambda: (warp(vol, ffd, backend="numpy", **common), None),
         args.numpy_repeats),
    ]
    results = {}
    for label, fn, reps in methods:
        best, med, warm, out = timed(fn, reps)
        peak = peak_bytes(fn) if "kernel-only" not in label else None
        results[label] = dict(best=n_out / best / 1e6, median=n_out / med / 1e6,
                              warmup_s=warm, peak_mib=None if peak is None else peak / 2**20,
                              output=out)
    return results


def environment(rt) -> dict:
    d = rt.description
    cpu = platform.processor()
    try:
        with open("/proc/cpuinfo") as fh:
            cpu = next(line.split(":", 1)[1].strip() for line in fh if "model name" in line)
    except (OSError, StopIteration):
        pass
    return {
        "cpu": cpu, "cores": os.cpu_count(), "python": sys.version.split()[0],
        "numpy": np.__version__, "pocl": d["platform_version"], "device": d["device"],
        "compute_units": d["compute_units"], "env": env_summary(),
        "work_group": {"row": "(1, 1): one output row of 8-wide float8 chunks per work-item",
                       "voxel": "(16, 1, 1): one voxel per work-item"},
    }


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="128,256,384", help="input edge sizes")
    parser.add_argument("--nets", default="figure2,figure3")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--numpy-repeats", type=int, default=1)
    parser.add_argument("--json", help="write the results here")
    args = parser.parse_args(argv)
    rt = get_runtime()
    env = environment(rt)
    print(f"# {env['cpu']}, {env['cores']} cores; {env['pocl']}; device {env['device']}, "
          f"{env['compute_units']} compute units; POCL env {env['env'] or '{}'}")
    print(f"# output grid {OUT[::-1]} (x,y,z) over the net's bounds, float32, order 1")
    rows = []
    n_out = int(np.prod(OUT))
    copy_best, copy_med, _, _ = timed(copy_kernel(rt, n_out), args.repeats)
    floor = n_out / copy_best / 1e6
    print(f"copy kernel (memory-traffic floor): best {floor:.0f} Mvoxel/s, "
          f"median {n_out / copy_med / 1e6:.0f}")
    memcpy_src = np.ones(n_out, np.float32)
    memcpy_dst = np.empty_like(memcpy_src)
    t_mc = timed(lambda: (np.copyto(memcpy_dst, memcpy_src), None), args.repeats)[0]
    print(f"numpy memcpy: {n_out / t_mc / 1e6:.0f} Mvoxel/s")
    header = (f"{'net':8} {'input':>6} {'method':28} {'best':>8} {'median':>8} "
              f"{'warm-up s':>9} {'peak MiB':>8} {'x scipy':>8} {'% copy':>7}")
    print(header)
    for name in args.nets.split(","):
        ffd = load_lattice(example_path(name))
        lo, hi = ffd.bounds()
        out_spacing = (hi - lo) / np.array(OUT[::-1])
        out_grid = Grid(OUT, out_spacing, lo + out_spacing / 2)
        for size in (int(s) for s in args.sizes.split(",")):
            vol = np.random.default_rng(size).random((size,) * 3, dtype=np.float32)
            spacing = (hi - lo) / size
            origin = lo + spacing / 2
            results = measure_case(ffd, vol, spacing, origin, out_grid, args)
            base = results["numpy+map_coordinates"]["best"]
            ref = results["numpy reference"]["output"]
            for label, r in results.items():
                # Voxels on the region's faces may fall either side in float32: count them.
                err = float((np.abs(r["output"] - ref) > 1e-3).mean())
                peak = "" if r["peak_mib"] is None else f"{r['peak_mib']:.0f}"
                print(f"{name:8} {size:>5}³ {label:28} {r['best']:8.1f} {r['median']:8.1f} "
                      f"{r['warmup_s']:9.2f} {peak:>8} {r['best'] / base:8.1f} "
                      f"{100 * r['best'] / floor:6.1f}%  ({100 * err:.3f}% voxels off reference)")
                rows.append({"net": name, "input": size, "method": label,
                             **{k: v for k, v in r.items() if k != "output"},
                             "speedup_vs_scipy": r["best"] / base,
                             "percent_of_copy": 100 * r["best"] / floor,
                             "fraction_off_reference": err})
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"environment": env, "copy_floor_mvox_s": floor, "rows": rows}, fh,
                      indent=2)


if __name__ == "__main__":
    main()
