"""Atomic writes: a temporary sibling, fsync, rename. A failed or interrupted write leaves
the old file (or no file), never a partial one."""

from __future__ import annotations

import contextlib
import os
import secrets
import stat
from collections.abc import Iterator
from pathlib import Path

MULTI_SUFFIXES = (".nii.gz", ".tar.gz")


def temp_sibling(target: Path, *, directory: bool = False) -> Path:
    """A fresh hidden name beside `target` that keeps its extension (`.nii.gz` included)."""
    name = target.name
    ext = ""
    if not directory:
        ext = next((s for s in MULTI_SUFFIXES if name.lower().endswith(s)), "")
        ext = name[-len(ext):] if ext else os.path.splitext(name)[1]
    stem = name[: len(name) - len(ext)] if ext else name
    return target.parent / f".{stem}.tmp-{secrets.token_hex(4)}{ext}"


def fsync_path(path: Path) -> None:
    """fsync a file or directory (directories may refuse on some filesystems)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_path(target: str | os.PathLike, *, overwrite: bool = True) -> Iterator[Path]:
    """Yield a temporary path beside `target`; on success fsync it and rename it onto
    `target` (keeping an existing file's permissions, else the umask's)."""
    target = Path(target)
    tmp = temp_sibling(target)
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    os.close(fd)
    try:
        if target.exists():
            os.chmod(tmp, stat.S_IMODE(target.stat().st_mode))
        yield tmp
        fsync_path(tmp)
        if not overwrite and target.exists():
            raise FileExistsError(f"{target} already exists")
        os.replace(tmp, target)
        fsync_path(target.parent)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


def atomic_write_text(target: str | os.PathLike, text: str) -> Path:
    """Write `text` (UTF-8) to `target` atomically."""
    target = Path(target)
    with atomic_path(target) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return target
