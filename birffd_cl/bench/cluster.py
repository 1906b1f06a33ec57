"""An external Dask cluster, as users run one, for the tests and benchmarks: a
`dask scheduler` process and `dask worker` processes (the command lines that come with
`distributed`, the `[dask]` extra), on loopback with OS-chosen ports, always torn down
(process groups terminated, then killed) when the `with` block ends, even after a
failure."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

STARTUP_S = 60.0


def _dask() -> list[str]:
    """The `dask` command of this interpreter's environment (`python -m dask` without it)."""
    exe = shutil.which("dask", path=os.path.dirname(sys.executable))
    return [exe] if exe else [sys.executable, "-m", "dask"]


class ProcessCluster:
    """Scheduler and worker processes; `address` is the scheduler's."""

    def __init__(self, workdir: Path, env: dict | None = None):
        self.env = {**os.environ, **(env or {})}
        self.workdir = Path(workdir)
        self.workdir.mkdir(parents=True, exist_ok=True)
        self.file = self.workdir / "scheduler.json"
        self.procs: list[subprocess.Popen] = []
        self.address = ""
        self._logs = []

    def _spawn(self, args: list[str], tag: str) -> subprocess.Popen:
        log = open(self.workdir / f"{tag}.log", "wb")  # noqa: SIM115 - closed in close()
        self._logs.append(log)
        proc = subprocess.Popen(
            _dask() + args,
            stdout=log,
            stderr=subprocess.STDOUT,
            env=self.env,
            start_new_session=True,
        )
        self.procs.append(proc)
        return proc

    def start_scheduler(self) -> str:
        self._spawn(
            [
                "scheduler",
                "--host",
                "127.0.0.1",
                "--port",
                "0",
                "--no-dashboard",
                "--scheduler-file",
                str(self.file),
            ],
            "scheduler",
        )
        deadline = time.monotonic() + STARTUP_S
        while time.monotonic() < deadline:
            if self.file.exists():
                with contextlib.suppress(ValueError):
                    self.address = json.loads(self.file.read_text())["address"]
                    return self.address
            self._check_alive()
            time.sleep(0.05)
        raise TimeoutError(
            f"dask scheduler did not start in {STARTUP_S} s: {self.log('scheduler')}"
        )

    def start_workers(self, nworkers: int, name: str = "w") -> subprocess.Popen:
        """`dask worker --nworkers N` (one nanny per worker process, one thread each)."""
        return self._spawn(
            [
                "worker",
                "--scheduler-file",
                str(self.file),
                "--nworkers",
                str(nworkers),
                "--nthreads",
                "1",
                "--host",
                "127.0.0.1",
                "--no-dashboard",
                "--memory-limit",
                "1GiB",
                "--name",
                name,
                "--death-timeout",
                "60",
            ],
            f"worker-{name}",
        )

    def wait_workers(self, client, n: int, timeout: float = STARTUP_S) -> None:
        deadline = time.monotonic() + timeout
        while len(client.scheduler_info(n_workers=-1)["workers"]) < n:
            if time.monotonic() > deadline:
                raise TimeoutError(f"{n} dask workers did not join in {timeout} s")
            self._check_alive()
            time.sleep(0.05)

    def log(self, tag: str) -> str:
        p = self.workdir / f"{tag}.log"
        return p.read_text(errors="replace")[-3000:] if p.exists() else ""

    def _check_alive(self) -> None:
        for proc in self.procs:
            if proc.poll() is not None and proc.returncode not in (0, -signal.SIGKILL):
                raise RuntimeError(f"{proc.args[1]} exited with {proc.returncode}")

    def close(self) -> None:
        for proc in reversed(self.procs):
            if proc.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGTERM)
        deadline = time.monotonic() + 10
        for proc in reversed(self.procs):
            try:
                proc.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(10)
        for log in self._logs:
            log.close()


@contextlib.contextmanager
def process_cluster(workdir, nworkers: int = 2, env: dict | None = None):
    """`(cluster, client)`: a scheduler and one `dask worker --nworkers N` process, with
    `env` added to their environment (e.g. `DASK_DISTRIBUTED__...` settings)."""
    import distributed

    cluster = ProcessCluster(workdir, env)
    try:
        cluster.start_scheduler()
        if nworkers:
            cluster.start_workers(nworkers)
        with distributed.Client(cluster.address, timeout=STARTUP_S) as client:
            cluster.wait_workers(client, nworkers)
            yield cluster, client
    finally:
        cluster.close()
