"""How much memory is available, and refusing allocations that cannot fit *before* making
them: with Linux's overcommit a too-large `np.empty` may succeed and the process is then
killed by the OOM killer when the pages are touched, with no message and no cleanup."""

from __future__ import annotations

import os

from ..core.errors import HintedError


class OutOfMemoryError(HintedError, MemoryError):
    """An allocation refused before it is made (or a working set over its limit): what
    needs how much, and the hint how to need less."""


def available_memory() -> int | None:
    """Bytes of memory available now (Linux `MemAvailable`), or None if unknown."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return int(os.sysconf("SC_AVPHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (AttributeError, OSError, ValueError):
        return None


def byte_budget(env: str, divisor: int, cap: int) -> int:
    """Bytes from the environment variable `env` (0 or more), else the memory available
    now (8 GiB if unknown) / `divisor`, at most `cap`."""
    value = os.environ.get(env)
    if value is not None:
        return max(0, int(value))
    return min(cap, (available_memory() or (8 << 30)) // divisor)


def format_bytes(n: float) -> str:
    """`1536` -> `'1.5 KiB'`."""
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB", "EiB"):
        if abs(n) < 1024 or unit == "EiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.3g} {unit}"
        n /= 1024
    raise AssertionError("unreachable")


def check_allocation(
    nbytes: int, what: str, hint: str | None = None, cli_hint: str | None = None
) -> None:
    """Raise `OutOfMemoryError` naming `what` (with the `HintedError` hints) if `nbytes`
    exceed the memory available now."""
    avail = available_memory()
    if avail is not None and nbytes > avail:
        raise OutOfMemoryError(
            f"{what} needs {format_bytes(nbytes)}, more than the {format_bytes(avail)} of "
            "memory available",
            hint=hint,
            cli_hint=cli_hint,
        )
