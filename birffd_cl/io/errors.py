"""The error every volume reader and writer raises, and the checks readers share.

:class:`VolumeFileError` names the offending file; :func:`_check_readable_file` and
:func:`_check_claimed_size` refuse missing, empty or impossible files before anything is
allocated (see ``docs/reliability.md``).
"""

from __future__ import annotations

import os
from pathlib import Path

from ..core.errors import HintedError
from ..engine import memory

PathArg = str | os.PathLike


class VolumeFileError(HintedError, ValueError):
    """A volume file is missing, unsupported, corrupt or cannot be written.

    The message always starts with the offending path; ``.path`` holds it. `hint` and
    `cli_hint` are `HintedError`'s.
    """

    def __init__(
        self, path: PathArg, problem: str, *, hint: str | None = None, cli_hint: str | None = None
    ) -> None:
        self.path = os.fspath(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}", hint=hint, cli_hint=cli_hint)


def _check_readable_file(path: Path) -> None:
    if not path.exists():
        raise VolumeFileError(path, "file does not exist")
    if not path.is_file():
        raise VolumeFileError(path, "is not a regular file")
    if path.stat().st_size == 0:
        raise VolumeFileError(path, "file is empty (0 bytes)")


_MAX_COMPRESSION_RATIO = 1100
"""Upper bound on uncompressed / compressed size (deflate cannot exceed about 1032:1)."""


def _check_claimed_size(
    path: PathArg, nbytes: int, what: str, *, stored: int | None = None, compressed: bool = False
) -> None:
    """Refuse, before allocating, a header whose data cannot be in the file or in memory.

    `stored` is how many bytes of an uncompressed file can hold the data; `compressed`
    bounds the data by `_MAX_COMPRESSION_RATIO` times the file size.
    """
    size = os.path.getsize(path)
    fmt = memory.format_bytes
    if stored is not None and nbytes > stored:
        raise VolumeFileError(
            path,
            f"{what} needs {fmt(nbytes)} of voxel data but the file holds only "
            f"{fmt(max(stored, 0))}: truncated file or corrupt header",
        )
    if compressed and nbytes > _MAX_COMPRESSION_RATIO * size + (1 << 20):
        raise VolumeFileError(
            path,
            f"{what} claims {fmt(nbytes)} of voxel data, more than a compressed file "
            f"of {fmt(size)} can hold: corrupt header",
        )
    avail = memory.available_memory()
    if avail is not None and nbytes > avail:
        raise VolumeFileError(
            path, f"{what} needs {fmt(nbytes)}, more than the {fmt(avail)} of memory available"
        )
