"""Dask scaling of `warp_zarr`: 1 vs 2 worker processes on the same Zarr input, and a
volume larger than the workers' memory limit.

    python benchmarks/dask_scaling.py                    # 256^3 float32, chunks 64
    python benchmarks/dask_scaling.py --big              # + 1024^3 (4 GiB) under 1 GiB/worker
    python benchmarks/dask_scaling.py --size 192 --json out.json
    python benchmarks/dask_scaling.py --external --codecs   # external scheduler; codecs

The input (float32, a smooth phantom plus noise) is generated chunk by chunk into a Zarr
array whose box is the net's bounds, and warped through the paper's Figure 3 net onto
a grid over the bounds at the input spacing (trilinear, mode constant). Each
configuration runs on its own `LocalCluster` (processes, one thread each): one warm-up
run (kernel build) and `--repeats` timed runs; Mvoxel/s are output voxels per second of
the block phase (best run). Two thread set-ups: PoCL threads split between the workers
(`cores / workers` each, what `warp_zarr` does by itself) and one PoCL thread per
worker (so 2 workers use twice the cores). The big run samples each worker's RSS
(psutil, every 50 ms) and the scheduler's view of worker memory, and checks that no
worker was restarted.

`--external` runs against an external cluster as users start one (a `dask scheduler`
process and `dask worker --nworkers N` processes, N = 1 and 2, PoCL threads split between
them) and reports the share of the block tasks' time spent on I/O and (de)compression
(`read` + `write` of `warp_zarr`'s summary) against the warp itself. `--codecs` warps,
on the 2-worker external cluster, an input and into an output both stored with each of
zarr's default (zstd level 0, no shuffle), blosc-lz4 and blosc-zstd with byte shuffle,
and no compression, and times reading the output back as a next stage would; the
decompression share of a whole-array read is that read less reading the chunk files'
bytes alone.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import tempfile
import threading
import time

import numpy as np

from birffd_cl.apps.distributed import geometry_attrs, warp_zarr
from birffd_cl.core.lattice import example_path, load_lattice
from birffd_cl.engine.warp import PARAM_ERROR_BOUND, warp


def make_input(path: str, n: int, chunk: int, ffd, seed: int = 0, compressors="auto") -> tuple:
    """Write an n^3 float32 Zarr array chunk by chunk (never whole in memory)."""
    import zarr

    lo, hi = ffd.bounds()
    spacing = (hi - lo) / n
    origin = lo + spacing / 2
    z = zarr.create_array(
        store=path,
        shape=(n,) * 3,
        chunks=(chunk,) * 3,
        dtype="float32",
        overwrite=True,
        attributes=geometry_attrs(spacing, origin),
        compressors=compressors,
    )
    rng = np.random.default_rng(seed)
    for k0 in range(0, n, chunk):
        for j0 in range(0, n, chunk):
            for i0 in range(0, n, chunk):
                kk, jj, ii = np.ogrid[
                    k0 : min(n, k0 + chunk), j0 : min(n, j0 + chunk), i0 : min(n, i0 + chunk)
                ]
                block = (np.sin(ii / 9.0) * np.cos(jj / 13.0) + np.sin(kk / 17.0)) * 100 + 200
                block = block + rng.normal(0, 5, block.shape)
                z[k0 : k0 + chunk, j0 : j0 + chunk, i0 : i0 + chunk] = block.astype(np.float32)
    return tuple(spacing), tuple(origin)


class MemorySampler:
    """Max RSS per worker process (psutil) and max worker memory seen by the scheduler."""

    def __init__(self, client, interval: float = 0.05):
        import psutil

        self.client = client
        self.interval = interval
        self.procs = {pid: psutil.Process(pid) for pid in client.run(os.getpid).values()}
        self.rss = dict.fromkeys(self.procs, 0)
        self.scheduler_peak = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        tick = 0
        while not self._stop.is_set():
            for pid, proc in self.procs.items():
                try:
                    self.rss[pid] = max(self.rss[pid], proc.memory_info().rss)
                except Exception:  # noqa: BLE001 - a dead worker is reported by pids
                    pass
            if tick % 10 == 0:
                try:
                    info = self.client.scheduler_info(n_workers=-1)["workers"].values()
                    self.scheduler_peak = max(
                        [self.scheduler_peak] + [w["metrics"]["memory"] for w in info]
                    )
                except Exception:  # noqa: BLE001
                    pass
            tick += 1
            self._stop.wait(self.interval)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()


def cluster(workers: int, memory_limit, pocl_threads: int):
    from distributed import Client, LocalCluster

    os.environ["POCL_MAX_PTHREAD_COUNT"] = str(pocl_threads)
    os.environ["POCL_CPU_MAX_CU_COUNT"] = str(pocl_threads)
    lc = LocalCluster(
        n_workers=workers,
        threads_per_worker=1,
        processes=True,
        memory_limit=memory_limit,
        dashboard_address=":0",
    )
    return lc, Client(lc)


def scaling(args, ffd, tmp: str) -> dict:
    src, dst = os.path.join(tmp, "in.zarr"), os.path.join(tmp, "out.zarr")
    t0 = time.perf_counter()
    make_input(src, args.size, args.chunks, ffd)
    gen = time.perf_counter() - t0
    import zarr

    cores = os.cpu_count() or 1
    table = {}
    for setup in ("split", "one-thread"):
        for workers in (1, 2):
            threads = max(1, cores // workers) if setup == "split" else 1
            lc, client = cluster(workers, "auto", threads)
            try:
                runs = []
                for _ in range(1 + args.repeats):
                    s = warp_zarr(
                        src, dst, ffd, chunks=args.chunks, scheduler=client, overwrite=True
                    )
                    runs.append(s["mvoxel_per_s"])
                    phases = {k: round(s[k], 3) for k in ("read", "warp", "write")}
            finally:
                client.close()
                lc.close()
            table[f"{setup}/{workers}"] = {
                "pocl_threads": threads,
                "warmup": runs[0],
                "best": max(runs[1:]),
                "runs": runs[1:],
                "task_seconds": phases,
            }
            print(
                f"{setup:10s} workers={workers} pocl_threads={threads}: "
                f"{max(runs[1:]):7.1f} Mvoxel/s (warm-up {runs[0]:.1f}); task seconds "
                f"read/warp/write {phases}",
                flush=True,
            )
    # check the last output against warp() in memory (after the clusters: an idle PoCL
    # runtime in this process would compete with the workers)
    vol = zarr.open_array(src, mode="r")
    attrs = dict(vol.attrs)
    vol = vol[...]
    t0 = time.perf_counter()
    ref = warp(vol, ffd, spacing=attrs["spacing"], origin=attrs["origin"])
    in_memory = ref.size / (time.perf_counter() - t0) / 1e6
    t0 = time.perf_counter()
    ref = warp(vol, ffd, spacing=attrs["spacing"], origin=attrs["origin"])
    in_memory = max(in_memory, ref.size / (time.perf_counter() - t0) / 1e6)
    out = zarr.open_array(dst, mode="r")[...]
    bound = 4 * PARAM_ERROR_BOUND * args.size * float(vol.max() - vol.min())
    diff = np.abs(out - ref)
    flips = diff > bound  # voxels on the deformed region's boundary: cval vs value
    edge_only = bool(np.all((out[flips] == 0) | (ref[flips] == 0)))
    err = float(diff[~flips].max())
    print(
        f"vs warp(): max |diff| {err:.3g} (bound {bound:.3g}) except {int(flips.sum())} "
        f"boundary voxels ({flips.mean():.1e}; cval on one side: {edge_only})",
        flush=True,
    )
    result = {
        "size": args.size,
        "chunks": args.chunks,
        "generate_s": gen,
        "in_memory_warp_mvoxel_s": in_memory,
        "tolerance": bound,
        "max_abs_diff": err,
        "boundary_flips": int(flips.sum()),
        "boundary_flips_cval_side": edge_only,
        "runs": table,
    }
    for setup in ("split", "one-thread"):
        ratio = table[f"{setup}/2"]["best"] / table[f"{setup}/1"]["best"]
        result[f"ratio_{setup}"] = ratio
        print(f"{setup:10s} 2-worker / 1-worker ratio: {ratio:.2f}", flush=True)
    print(f"in-memory warp() on one process: {in_memory:.1f} Mvoxel/s", flush=True)
    remove(src, dst)
    return result


def remove(*paths: str) -> None:
    for path in paths:
        shutil.rmtree(path, ignore_errors=True)


def io_share(summary: dict) -> float:
    """Share of the block tasks' seconds spent reading (I/O + decompression) and writing
    (compression + I/O), against warping."""
    parts = [summary[k] for k in ("read", "warp", "write")]
    return (parts[0] + parts[2]) / sum(parts)


def external_env(workers: int) -> dict:
    threads = str(max(1, (os.cpu_count() or 1) // workers))
    return {"POCL_MAX_PTHREAD_COUNT": threads, "POCL_CPU_MAX_CU_COUNT": threads}


def external(args, ffd, tmp: str) -> dict:
    """1 and 2 `dask worker` processes on an external `dask scheduler`."""
    from birffd_cl.bench.cluster import process_cluster

    src, dst = os.path.join(tmp, "ext-in.zarr"), os.path.join(tmp, "ext-out.zarr")
    make_input(src, args.size, args.chunks, ffd)
    table = {}
    for workers in (1, 2):
        with process_cluster(
            os.path.join(tmp, f"cluster{workers}"), workers, external_env(workers)
        ) as (
            cl,
            _,
        ):
            runs = [
                warp_zarr(src, dst, ffd, chunks=args.chunks, scheduler=cl.address, overwrite=True)
                for _ in range(1 + args.repeats)
            ]
        best = max(runs[1:], key=lambda r: r["mvoxel_per_s"])
        table[str(workers)] = {
            "best_mvoxel_s": best["mvoxel_per_s"],
            "warmup_mvoxel_s": runs[0]["mvoxel_per_s"],
            "task_seconds": {k: round(best[k], 3) for k in ("read", "warp", "write")},
            "io_share": io_share(best),
        }
        print(
            f"external  workers={workers}: {best['mvoxel_per_s']:7.1f} Mvoxel/s; I/O and "
            f"(de)compression {100 * io_share(best):.0f}% of task time "
            f"{table[str(workers)]['task_seconds']}",
            flush=True,
        )
    table["ratio"] = table["2"]["best_mvoxel_s"] / table["1"]["best_mvoxel_s"]
    print(f"external  2-worker / 1-worker ratio: {table['ratio']:.2f}", flush=True)
    remove(src, dst)
    return table


def codec_choices() -> dict:
    from zarr.codecs import BloscCodec

    return {
        "zarr default (zstd-0)": "auto",
        "blosc-lz4 shuffle": BloscCodec(cname="lz4", clevel=5, shuffle="shuffle"),
        "blosc-zstd shuffle": BloscCodec(cname="zstd", clevel=3, shuffle="shuffle"),
        "none": None,
    }


def _read_files(path: str) -> float:
    t0 = time.perf_counter()
    for root, _, names in os.walk(path):
        for name in names:
            with open(os.path.join(root, name), "rb") as fh:
                fh.read()
    return time.perf_counter() - t0


def codecs(args, ffd, tmp: str) -> dict:
    """Each codec for the input and the (intermediate) output, on 2 external workers."""
    import zarr

    from birffd_cl.bench.cluster import process_cluster

    table = {}
    with process_cluster(os.path.join(tmp, "cluster-codecs"), 2, external_env(2)) as (cl, _):
        for name, codec in codec_choices().items():
            src, dst = os.path.join(tmp, "c-in.zarr"), os.path.join(tmp, "c-out.zarr")
            make_input(src, args.size, args.chunks, ffd, compressors=codec)
            runs = [
                warp_zarr(
                    src, dst, ffd, chunks=args.chunks, scheduler=cl.address, overwrite=True,
                    compressors=codec,
                )
                for _ in range(1 + args.repeats)
            ]  # fmt: skip
            best = max(runs[1:], key=lambda r: r["mvoxel_per_s"])
            files = _read_files(dst)
            t0 = time.perf_counter()
            out = zarr.open_array(dst, mode="r")[...]
            whole = time.perf_counter() - t0
            disk = sum(os.path.getsize(os.path.join(r, f)) for r, _, fs in os.walk(dst) for f in fs)
            row = {
                "mvoxel_s": best["mvoxel_per_s"],
                "seconds": best["seconds"],
                "task_seconds": {k: round(best[k], 3) for k in ("read", "warp", "write")},
                "io_share": io_share(best),
                "read_back_s": whole,
                "read_back_decompress_s": max(0.0, whole - files),
                "output_bytes_ratio": disk / out.nbytes,
            }
            table[name] = row
            print(
                f"codec {name:22s}: {row['mvoxel_s']:6.1f} Mvoxel/s, I/O+codec "
                f"{100 * row['io_share']:3.0f}% of task time {row['task_seconds']}; output "
                f"{100 * row['output_bytes_ratio']:.0f}% of raw, read back {whole:.2f} s "
                f"({row['read_back_decompress_s']:.2f} s decompressing)",
                flush=True,
            )
            remove(src, dst)
    return table


def big(args, ffd, tmp: str) -> dict:
    from dask.utils import parse_bytes

    src, dst = os.path.join(tmp, "big-in.zarr"), os.path.join(tmp, "big-out.zarr")
    n = args.big_size
    print(f"generating {n}^3 float32 ({n**3 * 4 / 2**30:.1f} GiB) chunk by chunk ...", flush=True)
    t0 = time.perf_counter()
    make_input(src, n, args.big_chunks, ffd)
    gen = time.perf_counter() - t0
    limit = parse_bytes(args.memory_limit)
    cores = os.cpu_count() or 1
    lc, client = cluster(2, args.memory_limit, max(1, cores // 2))
    try:
        pids = set(client.run(os.getpid).values())
        with MemorySampler(client) as mem:
            s = warp_zarr(
                src,
                dst,
                ffd,
                chunks=args.big_chunks,
                scheduler=client,
                overwrite=True,
                memory_limit=args.memory_limit,
            )
        restarted = pids != set(client.run(os.getpid).values())
    finally:
        client.close()
        lc.close()
    peak = max(mem.rss.values())
    result = {
        "size": n,
        "input_bytes": n**3 * 4,
        "chunks": args.big_chunks,
        "memory_limit": limit,
        "peak_worker_rss": peak,
        "peak_rss_per_worker": list(mem.rss.values()),
        "scheduler_peak_worker_memory": mem.scheduler_peak,
        "workers_restarted": restarted,
        "generate_s": gen,
        **{
            k: s[k]
            for k in (
                "blocks",
                "computed",
                "split_blocks",
                "max_region_bytes",
                "seconds",
                "mvoxel_per_s",
            )
        },
    }
    print(
        f"big: {n}^3 in {s['seconds']:.1f} s ({s['mvoxel_per_s']:.1f} Mvoxel/s), "
        f"peak worker RSS {peak / 2**20:.0f} MiB (scheduler: "
        f"{mem.scheduler_peak / 2**20:.0f} MiB) vs limit {limit / 2**20:.0f} MiB, "
        f"{s['split_blocks']} of {s['blocks']} blocks in slabs, "
        f"restarted={restarted}",
        flush=True,
    )
    remove(src, dst)
    return result


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--size", type=int, default=256, help="input edge for the scaling runs")
    ap.add_argument("--chunks", type=int, default=64, help="output/input chunk edge")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--net", default="figure3")
    ap.add_argument("--big", action="store_true", help="also run the big-volume memory test")
    ap.add_argument("--big-size", type=int, default=1024, help="edge of the big input")
    ap.add_argument("--big-chunks", type=int, default=128)
    ap.add_argument("--memory-limit", default="1GiB", help="per-worker limit of the big run")
    ap.add_argument("--skip-scaling", action="store_true")
    ap.add_argument("--external", action="store_true", help="external scheduler, 1 and 2 workers")
    ap.add_argument("--codecs", action="store_true", help="input/output codecs, 2 external workers")
    ap.add_argument("--tmp", default=None, help="folder for the Zarr arrays")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    ffd = load_lattice(example_path(args.net))
    record = {
        "machine": {
            "python": platform.python_version(),
            "cpus": os.cpu_count(),
            "platform": platform.platform(),
        },
        "net": args.net,
    }
    tmp = tempfile.mkdtemp(prefix="birffd-dask-", dir=args.tmp)
    try:
        if not args.skip_scaling:
            record["scaling"] = scaling(args, ffd, tmp)
        if args.external:
            record["external"] = external(args, ffd, tmp)
        if args.codecs:
            record["codecs"] = codecs(args, ffd, tmp)
        if args.big:
            record["big"] = big(args, ffd, tmp)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(record, fh, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
