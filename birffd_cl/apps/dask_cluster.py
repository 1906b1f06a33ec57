"""Running `warp_zarr`'s block tasks: on a Dask cluster (a new LocalCluster, a scheduler
address or a `Client`) or on dask's local schedulers, with progress and a clear error,
naming what is written and how to finish, when workers die."""

from __future__ import annotations

import contextlib
import os
import time
import uuid

import dask

from ..core.errors import HintedError
from .dask_store import OutputTarget, _done_dir, _marker, _warp_store
from .dask_worker import PoclCachePlugin


class WarpZarrError(HintedError, RuntimeError):
    """`warp_zarr` stopped part way; the blocks written so far are recorded for a resume."""


@contextlib.contextmanager
def _client(scheduler, n_workers: int, memory_limit):
    """A `distributed.Client` for `scheduler` (None/"local": a new LocalCluster), or None
    for `"synchronous"`/`"threads"` (dask's local schedulers)."""
    if scheduler in ("synchronous", "threads"):
        yield None
        return
    from distributed import Client, LocalCluster

    if scheduler is None or scheduler == "local":
        with (
            LocalCluster(
                n_workers=n_workers,
                threads_per_worker=1,
                processes=True,
                memory_limit=memory_limit,
                dashboard_address=":0",
            ) as cluster,
            Client(cluster) as client,
        ):
            cores = max(1, (os.cpu_count() or 1) // n_workers)
            client.register_plugin(PoclCachePlugin(max_cu=cores))
            yield client
        return
    if isinstance(scheduler, Client):
        scheduler.register_plugin(PoclCachePlugin())
        yield scheduler
        return
    with Client(scheduler) as client:
        client.register_plugin(PoclCachePlugin())
        yield client


def _compute_blocks(
    settings,
    plans,
    src,
    target: OutputTarget,
    scheduler,
    n_workers,
    memory_limit,
    progress,
    already,
    total,
) -> tuple[list[dict], float]:
    """Run the block tasks; returns their reports and the seconds they took (cluster
    start-up excluded)."""
    if not plans:
        return [], 0.0
    with _client(scheduler, n_workers, memory_limit) as client:
        t0 = time.perf_counter()
        if client is None:
            tasks = [dask.delayed(_warp_store, pure=False)(settings, p, src, target) for p in plans]
            results = list(dask.compute(*tasks, scheduler=scheduler))
            return results, time.perf_counter() - t0
        from distributed import as_completed
        from distributed.scheduler import KilledWorker

        run = uuid.uuid4().hex[:16]  # keys of this call only: two runs never share a key
        futures = [
            client.submit(
                _warp_store,
                settings,
                p,
                src,
                target,
                pure=False,
                key=f"birffd-block-{run}-{_marker(p.index)}",
            )
            for p in plans
        ]
        results = []
        try:
            # this client's loop: without `loop`, as_completed takes `default_client()`'s,
            # in a thread that is the newest Client (another caller's), and its results
            # stop arriving when that client closes
            for fut in as_completed(futures, loop=client.loop):
                results.append(fut.result())
                if progress:
                    progress(already + len(results), total)
        except KilledWorker as exc:
            client.cancel(futures)
            raise WarpZarrError(
                f"warp_zarr: workers kept dying while warping ({exc}); "
                f"{already + len(results)} of {total} blocks are written and recorded in "
                f"{_done_dir(target.path)}",
                hint="rerun with resume=True to finish the rest",
                cli_hint="rerun with --resume to finish the rest",
            ) from exc
        except Exception as exc:
            client.cancel(futures)
            raise WarpZarrError(
                f"warp_zarr failed after {already + len(results)} of {total} blocks "
                f"({type(exc).__name__}: {exc})",
                hint="finished blocks are recorded, rerun with resume=True to finish the rest",
                cli_hint="finished blocks are recorded, rerun with --resume to finish the rest",
            ) from exc
        return results, time.perf_counter() - t0
