"""An animation's frames spread over a Dask cluster: one task per frame.

The cluster is named as `birffd warp --scheduler` names one (`dask_cluster._client`, the
same client handling): "local" starts a LocalCluster of `workers` processes here, an
address (``tcp://HOST:PORT``) or a `distributed.Client` uses that cluster. Every worker
gets its own PoCL kernel cache (`dask_worker.PoclCachePlugin`); workers are separate
processes (spawned, or `dask worker` processes), so PoCL is never used after a fork.

The client does everything but the frames: it validates the jobs file, interpolates the
keyframes, decides from the manifest which frames are missing or out of date, and records
each frame in the manifest when its task reports it done. The input volume is sent to
the cluster once (`scatter`); each task gets its frame's index, deformation and output
paths, ray-marches the frame (`anim_frames.write_frame`, the serial path's own code, so frames
are bitwise those of a serial run) and writes its files atomically. Workers therefore
need the jobs file's directory at the same path (a shared file system), as `warp_zarr`'s
workers need the Zarr output.
"""

from __future__ import annotations

import contextlib
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..core.errors import HintedError

if TYPE_CHECKING:
    from distributed import Client

    from ..core.hints import Deformation, DeviceLike
    from ..io.volume import Volume
    from .jobs import AnimationJob


def scheduler_problem(text: str) -> str | None:
    """What is wrong with `text` as a cluster's name ("local" or a scheduler address such
    as tcp://10.0.0.5:8786, as `birffd warp --scheduler`), None when nothing is."""
    if text in ("synchronous", "threads"):
        return f"{text!r} is not a cluster; give 'local' or a scheduler address"
    if text != "local" and ":" not in text:
        return f"expected 'local' or a scheduler address (tcp://HOST:PORT), got {text!r}"
    return None


class RenderClusterError(HintedError, RuntimeError):
    """The Dask cluster named for an animation's frames cannot be reached (an address is
    connected before the batch writes anything), or a frame was lost with it."""


def open_cluster(
    stack: contextlib.ExitStack, scheduler: str | Client, n_workers: int, first: bool = False
) -> Client:
    """A `distributed.Client` for `scheduler` ("local", an address or a `Client`), closed
    with `stack`; raises `RenderClusterError` when the scheduler cannot be reached (`first`:
    before the batch wrote anything, which the message says)."""
    from .dask_cluster import _client

    try:
        client = stack.enter_context(_client(scheduler, n_workers, "auto"))
    except (OSError, TimeoutError) as exc:  # distributed: "Timed out trying to connect"
        raise RenderClusterError(
            f"cannot reach the Dask scheduler {scheduler} ({exc})"
            + ("; nothing was written" if first else ""),
            hint="start it (dask scheduler; dask worker ADDRESS), correct the address, "
            "or use scheduler='local'",
            cli_hint="start it (dask scheduler; dask worker ADDRESS), correct the address, "
            "or use --scheduler local",
        ) from None
    if client is None:  # pragma: no cover - parse_render and run_batch refuse dask's local ones
        raise RenderClusterError(f"{scheduler!r} is not a Dask cluster")
    return client


def frame_task(
    anim: AnimationJob,
    volume: Volume,
    shared: dict[str, Any],
    n: int,
    ffd: Deformation,
    outputs: list[Path],
    device: DeviceLike | None,
) -> tuple[int, float]:
    """On a worker: frame `n`'s files (`anim_frames.write_frame`); returns the output voxels
    warped and the warp's seconds."""
    from .anim_frames import write_frame

    return write_frame(anim, {**shared, "volume": volume}, n, ffd, outputs, device)


def run_frames(
    client: Client,
    anim: AnimationJob,
    state: dict[str, Any],
    frames: list[tuple[int, Deformation, list[Path]]],
    device: DeviceLike | None,
    done: Callable[[int, tuple[int, float] | None, BaseException | None], None],
) -> None:
    """Frames `(n, deformation, outputs)` as tasks on `client`'s cluster; `done(n, result,
    error)` is called here as each one finishes (or fails, or is lost with its cluster)."""
    from distributed import as_completed

    run = uuid.uuid4().hex[:16]  # this run's keys only
    shared = {k: v for k, v in state.items() if k != "volume"}
    futures: dict = {}
    finished: set[int] = set()
    try:
        volume = client.scatter(state["volume"], hash=False)
        for n, ffd, outputs in frames:
            fut = client.submit(
                frame_task,
                anim,
                volume,
                shared,
                n,
                ffd,
                outputs,
                device,
                pure=False,
                key=f"birffd-frame-{run}-{n}",
            )
            futures[fut] = n
        # this client's loop, as in dask_cluster: not default_client()'s
        for fut in as_completed(list(futures), loop=client.loop):
            n = futures[fut]
            done(n, *_outcome(fut, n))
            finished.add(n)
    except Exception as exc:  # the cluster went away: every frame not reported fails
        with contextlib.suppress(Exception):
            client.cancel(list(futures))
        lost = RenderClusterError(
            f"the Dask cluster failed ({type(exc).__name__}: {exc})",
            hint="rerun to render the frames not written",
        )
        for n, _, _ in frames:
            if n not in finished:
                done(n, None, lost)


def _outcome(fut, n: int) -> tuple[tuple[int, float] | None, BaseException | None]:
    """A finished future's result, or the error of one that failed or was lost."""
    if fut.status == "finished":
        return fut.result(), None
    try:
        error = fut.exception()
    except Exception as exc:
        error = exc
    if error is None or "Cancelled" in type(error).__name__:
        error = RenderClusterError(
            f"frame {n}'s task was {fut.status}: its worker or the scheduler was lost",
            hint="rerun to render the frames not written",
        )
    return None, error
