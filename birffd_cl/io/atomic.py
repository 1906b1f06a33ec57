"""Atomic writes: a temporary sibling, fsync, rename. A failed or interrupted write leaves
the old file (or no file), never a partial one.

A write that raises removes its temporary. A writer killed outright (SIGKILL, power loss)
cannot: its hidden sibling `.NAME.tmp-XXXXXXXX.EXT` stays behind. The next successful write
of the same target removes such siblings once they are `STALE_TEMP_SECONDS` old (younger
ones may belong to another writer that is still running)."""

from __future__ import annotations

import contextlib
import os
import re
import secrets
import shutil
import stat
import time
from collections.abc import Iterator
from pathlib import Path

MULTI_SUFFIXES = (".nii.gz", ".tar.gz")
STALE_TEMP_SECONDS = 3600.0


def _stem_ext(target: Path, directory: bool) -> tuple[str, str]:
    name = target.name
    ext = ""
    if not directory:
        ext = next((s for s in MULTI_SUFFIXES if name.lower().endswith(s)), "")
        ext = name[-len(ext) :] if ext else os.path.splitext(name)[1]
    return (name[: len(name) - len(ext)] if ext else name), ext


def temp_sibling(target: Path, *, directory: bool = False) -> Path:
    """A fresh hidden name beside `target` that keeps its extension (`.nii.gz` included)."""
    stem, ext = _stem_ext(target, directory)
    return target.parent / f".{stem}.tmp-{secrets.token_hex(4)}{ext}"


def remove_stale_temps(
    target: str | os.PathLike, *, directory: bool = False, max_age: float = STALE_TEMP_SECONDS
) -> list[Path]:
    """Remove `target`'s temporary siblings (see `temp_sibling`) older than `max_age`
    seconds, left by killed writers; returns what was removed. Never raises."""
    target = Path(target)
    stem, ext = _stem_ext(target, directory)
    pattern = re.compile(re.escape(f".{stem}.tmp-") + "[0-9a-f]{8}" + re.escape(ext))
    removed = []
    now = time.time()
    try:
        entries = list(os.scandir(target.parent))
    except OSError:
        return removed
    for entry in entries:
        if not pattern.fullmatch(entry.name):
            continue
        try:
            st = entry.stat(follow_symlinks=False)
            if now - st.st_mtime < max_age:
                continue
            if stat.S_ISDIR(st.st_mode):
                if not directory:
                    continue
                shutil.rmtree(entry.path)
            else:
                os.unlink(entry.path)
            removed.append(Path(entry.path))
        except OSError:
            pass
    return removed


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
    remove_stale_temps(target)


def atomic_write_text(target: str | os.PathLike, text: str) -> Path:
    """Write `text` (UTF-8) to `target` atomically."""
    target = Path(target)
    with atomic_path(target) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return target


@contextlib.contextmanager
def atomic_directory(target: str | os.PathLike) -> Iterator[Path]:
    """Yield a new hidden directory beside `target`; on success fsync it and swap it in
    for `target` (an old `target` is moved aside, then deleted once the new one is in
    place). On error the temporary is removed and the old `target` is untouched."""
    target = Path(target)
    tmp = temp_sibling(target, directory=True)
    tmp.mkdir()
    backup = None
    try:
        yield tmp
        fsync_path(tmp)
        if target.exists():
            backup = temp_sibling(target, directory=True)
            os.rename(target, backup)
        try:
            os.rename(tmp, target)
        except BaseException:
            if backup is not None:
                os.rename(backup, target)
                backup = None
            raise
        fsync_path(target.parent)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        if backup is not None:
            shutil.rmtree(backup, ignore_errors=True)
    remove_stale_temps(target, directory=True)
