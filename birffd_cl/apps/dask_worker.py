"""Per worker process: its own PoCL kernel cache directory and thread count.

Every Dask worker process (and every other process that warps) keeps its own OpenCL
context (`engine.opencl.get_runtime`, per process) and its own PoCL kernel cache
(`POCL_CACHE_DIR`): two live processes never share one, a restarted worker reuses its
predecessor's. `PoclCachePlugin` sets both up when a worker starts.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

try:
    from distributed import WorkerPlugin as _WorkerPlugin
except ImportError:  # pragma: no cover - warp_dask works with dask alone
    _WorkerPlugin = object

CACHE_BASE_ENV = "BIRFFD_POCL_CACHE_BASE"

_CACHE_STATE: dict = {}


def ensure_process_cache_dir(tag: str | None = None, base: str | None = None) -> str:
    """Give this process its own `POCL_CACHE_DIR` before its first OpenCL use.

    The directory is `<base>-w<tag>` (tag: the Dask worker name, else `p<pid>`), held with
    an exclusive lock for the process's lifetime so that two live processes never share
    it (a second one gets `<base>-w<tag>-p<pid>`); a restarted worker reuses its
    predecessor's compiled kernels. `base` defaults to `$BIRFFD_POCL_CACHE_BASE`, the
    inherited `POCL_CACHE_DIR`, or the project's default cache directory. Once
    `pyopencl` is imported here the variable is left alone (PoCL may have read it).
    """
    pid = os.getpid()
    if _CACHE_STATE.get("pid") == pid:
        return _CACHE_STATE["path"]
    if "pyopencl" in sys.modules:
        path = os.environ.get("POCL_CACHE_DIR", "")
        _CACHE_STATE.update(pid=pid, path=path, lock=None)
        return path
    import fcntl

    from ..engine.opencl import default_cache_dir

    base = (
        base
        or os.environ.get(CACHE_BASE_ENV)
        or os.environ.get("POCL_CACHE_DIR")
        or str(default_cache_dir())
    )
    if tag is None:
        tag = _worker_name()
    tag = "".join(c if c.isalnum() or c in "-_." else "_" for c in (tag or f"p{pid}"))
    lock = None
    for path in (f"{base}-w{tag}", f"{base}-w{tag}-p{pid}"):
        try:
            Path(path).mkdir(parents=True, exist_ok=True)
            lock = open(os.path.join(path, ".lock"), "w")  # noqa: SIM115 - held for life
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
            break
        except OSError:
            if lock is not None:
                lock.close()
                lock = None
    else:  # pragma: no cover - unwritable cache base
        import tempfile

        path = tempfile.mkdtemp(prefix="birffd-pocl-")
    os.environ[CACHE_BASE_ENV] = base
    os.environ["POCL_CACHE_DIR"] = path
    _CACHE_STATE.update(pid=pid, path=path, lock=lock)
    return path


def _worker_name() -> str | None:
    if "distributed" not in sys.modules:
        return None
    try:
        from distributed import get_worker

        return str(get_worker().name)
    except (ImportError, ValueError):
        return None


class PoclCachePlugin(_WorkerPlugin):
    """`distributed` WorkerPlugin: a per-worker `POCL_CACHE_DIR` set at worker start and,
    with `max_cu`, PoCL's thread count per worker (`POCL_MAX_PTHREAD_COUNT`, PoCL <= 3,
    and `POCL_CPU_MAX_CU_COUNT`, later PoCL) unless already set."""

    name = "birffd-pocl-cache"

    def __init__(self, base: str | None = None, max_cu: int | None = None):
        self.base = base
        self.max_cu = max_cu

    def setup(self, worker) -> None:
        if self.max_cu and "pyopencl" not in sys.modules:
            for var in ("POCL_MAX_PTHREAD_COUNT", "POCL_CPU_MAX_CU_COUNT"):
                os.environ.setdefault(var, str(int(self.max_cu)))
        ensure_process_cache_dir(str(worker.name), self.base)
