"""What every `birffd` command shares: errors and exit codes, the parser class and its
formatter, argument types, the common options, and the lattice and output arguments.

Errors: a command raises `UserError` for what the user can fix; `error_message` gives
the one line `main` prints for it or for a library error (`error_text`: an error's
`message` and, from a `HintedError`, its command-line hint, never an edited text).
"""

from __future__ import annotations

import argparse
import inspect
import re
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np

from ..core.errors import HintedError

EXIT_USER_ERROR = 2
RAW = argparse.RawDescriptionHelpFormatter
"""The formatter of every parser: descriptions and epilogs keep their line breaks."""


class UserError(Exception):
    """An error the user can fix; printed as one line, exit status 2."""


# --------------------------------------------------------------------------------- errors


def error_text(exc: BaseException) -> str:
    """An error's text for the command line: a `HintedError`'s message and its hint in the
    command line's terms (`cli_hint`, else `hint`); any other error's `str`."""
    if not isinstance(exc, HintedError):
        return str(exc)
    hint = exc.cli_hint if exc.cli_hint is not None else exc.hint
    return f"{exc.message}; {hint}" if hint else exc.message


def error_message(exc: BaseException) -> str | None:
    """The one-line message for a user-fixable error, or None for an internal one."""
    if isinstance(exc, MemoryError):
        return f"out of memory ({error_text(exc) or 'allocation failed'})"
    if isinstance(exc, UserError | HintedError):
        return error_text(exc)
    if "pyopencl" in sys.modules:
        import pyopencl as cl

        if isinstance(exc, cl.Error):
            return f"OpenCL error: {exc}; --backend numpy is the fallback"
    if isinstance(exc, OSError):
        where = f"{exc.filename}: " if exc.filename else ""
        return f"{where}{exc.strerror or exc}"
    return None


def one_line(text: str) -> str:
    return " ".join(str(text).split())


class Parser(argparse.ArgumentParser):
    """An argparse parser whose errors are one line on stderr (exit status 2)."""

    def error(self, message: str):
        self.exit(EXIT_USER_ERROR, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


# ------------------------------------------------------------------------- argument types

DTYPES = ("uint8", "int8", "uint16", "int16", "uint32", "int32", "float16", "float32", "float64")
_SIZE_UNITS = {"": 1, "k": 1 << 10, "m": 1 << 20, "g": 1 << 30, "t": 1 << 40}


def _numbers(text: str, kind, count: tuple[int, ...], what: str) -> tuple:
    parts = [p for p in text.replace("x", ",").replace(" ", ",").split(",") if p]
    try:
        values = tuple(kind(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{what}: cannot read {text!r}") from None
    if len(values) not in count:
        need = " or ".join(str(c) for c in count)
        raise argparse.ArgumentTypeError(f"{what}: expected {need} numbers, got {text!r}")
    if not all(np.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"{what}: values must be finite, got {text!r}")
    return values


def parse_shape(text: str) -> tuple[int, int, int]:
    """`Z,Y,X` voxel counts (all >= 1)."""
    shape = _numbers(text, int, (3,), "shape Z,Y,X")
    if min(shape) < 1:
        raise argparse.ArgumentTypeError(f"shape Z,Y,X must be positive, got {text!r}")
    return shape


def parse_spacing(text: str) -> tuple[float, float, float]:
    """`X,Y,Z` voxel sizes, or one size for all three (all > 0)."""
    values = _numbers(text, float, (1, 3), "spacing X,Y,Z")
    if min(values) <= 0:
        raise argparse.ArgumentTypeError(f"spacing must be positive, got {text!r}")
    return values * 3 if len(values) == 1 else values


def parse_point(text: str) -> tuple[float, float, float]:
    """`X,Y,Z` world coordinates."""
    return _numbers(text, float, (3,), "point X,Y,Z")


def parse_direction(text: str) -> np.ndarray:
    """9 numbers, row-major 3x3, whose columns are the world directions of the x, y and z
    index axes (orthonormal)."""
    from ..core.grid import as_direction

    values = _numbers(text, float, (9,), "direction (row-major 3x3)")
    try:
        return as_direction(np.reshape(values, (3, 3)), "direction")
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def parse_window(text: str) -> tuple[int, int]:
    """`W,H` (or `WxH`) in pixels."""
    size = _numbers(text, int, (2,), "size W,H")
    if min(size) < 1 or max(size) > 16384:
        raise argparse.ArgumentTypeError(f"size W,H must be between 1 and 16384, got {text!r}")
    return size


def parse_clim(text: str) -> tuple[float, float]:
    lo, hi = _numbers(text, float, (2,), "range LO,HI")
    if not hi > lo:
        raise argparse.ArgumentTypeError(f"range LO,HI needs HI > LO, got {text!r}")
    return lo, hi


def parse_bytes(text: str) -> int:
    """A byte count such as `2G`, `512M`, `1.5GiB` or `1000000` (K/M/G/T are powers of 1024)."""
    m = re.fullmatch(r"\s*(\d+(?:\.\d*)?|\.\d+)\s*([kmgt]?)(?:i?b)?\s*", text, re.IGNORECASE)
    if not m:
        raise argparse.ArgumentTypeError(
            f"memory limit: cannot read {text!r} (use e.g. 2G, 512M, 1.5GiB)"
        )
    value = int(float(m.group(1)) * _SIZE_UNITS[m.group(2).lower()])
    if value < 1 << 20:
        raise argparse.ArgumentTypeError(f"memory limit {text!r} is below 1 MiB")
    return value


def parse_dtype(text: str) -> str:
    try:
        name = np.dtype(text.strip()).name
    except TypeError:
        name = None
    if name not in DTYPES:
        raise argparse.ArgumentTypeError(f"dtype: {text!r} is not one of {', '.join(DTYPES)}")
    return name


def parse_chunks(text: str) -> tuple[int, ...]:
    """`128` or `64,128,128` (z, y, x) as positive ints."""
    try:
        values = tuple(int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected N or Z,Y,X, got {text!r}") from None
    if len(values) not in (1, 3) or min(values) < 1:
        raise argparse.ArgumentTypeError(f"expected N or Z,Y,X of positive sizes, got {text!r}")
    return values


# ------------------------------------------------------------------------- common options


def add_command(
    sub: argparse._SubParsersAction, name: str, func: Callable[[argparse.Namespace], int]
) -> argparse.ArgumentParser:
    """The subcommand `name`, which runs `func`, its texts `func`'s docstring: the first
    line is its help, the paragraphs up to the first that starts with "example" its
    description and the rest its epilog (line breaks kept, `RAW`)."""
    help_text, _, rest = inspect.cleandoc(func.__doc__).partition("\n\n")
    paragraphs = rest.split("\n\n")
    first = next(
        (n for n, par in enumerate(paragraphs) if par.startswith("example")), len(paragraphs)
    )
    p = sub.add_parser(
        name,
        formatter_class=RAW,
        help=help_text,
        description="\n\n".join(paragraphs[:first]),
        epilog="\n\n".join(paragraphs[first:]) or None,
    )
    p.set_defaults(func=func)
    return p


def add_flag(p: argparse.ArgumentParser | argparse._ActionsContainer, flag: str, help: str) -> None:
    """An on/off option `flag` (default off)."""
    p.add_argument(flag, action="store_true", help=help)


LATTICE_HELP = "lattice JSON file or a bundled example (figure2, figure3, bump)"
VOLUME_HELP = "volume file, slice pattern or folder"


def add_lattice(p: argparse.ArgumentParser, *flags: str, **options) -> None:
    """The lattice argument: the positional `LATTICE`, or the option `flags` (such as
    `-l`, `--lattice`); `options` are `add_argument`'s (default help `LATTICE_HELP`)."""
    options = {"metavar": "LATTICE", "help": LATTICE_HELP, **options}
    p.add_argument(*(flags or ("lattice",)), **options)


def add_json(p: argparse.ArgumentParser) -> None:
    add_flag(p, "--json", "machine-readable output")


def add_quiet(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "-q",
        "--quiet",
        action="store_true",
        help="no progress bar and no summary line (warp, render and demo show "
        "progress only on a terminal)",
    )


def add_backend(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--backend",
        choices=("opencl", "numpy"),
        default="opencl",
        help="opencl (default; PoCL on the CPU) or the float64 numpy reference, "
        "the fallback when OpenCL is unavailable",
    )
    add_device(p)


def add_device(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--device",
        metavar="D",
        help="OpenCL device: 'PLATFORM:DEVICE' index or a name substring "
        "(see `birffd devices`); default $BIRFFD_DEVICE or the first CPU",
    )


def quiet(args) -> bool:
    return bool(getattr(args, "quiet", False) or getattr(args, "global_quiet", False))


def show_progress(args) -> bool:
    return not quiet(args) and sys.stderr.isatty()


def check_backend(args) -> None:
    if args.backend == "numpy" and args.device:
        raise UserError("--device applies to --backend opencl only")


# ------------------------------------------------------------------- lattices and outputs


def load_lattice_arg(name: str):
    """`load_lattice(name)`: a file, or a bundled example named by a bare word."""
    from ..core.lattice import load_lattice

    return load_lattice(name)


def lattice_inputs(name: str) -> list[str]:
    """The files a lattice argument reads (none for a bundled example)."""
    return [name] if Path(name).is_file() else []


def check_output_path(path: str, what: str = "output") -> None:
    """Fail early (before any work) on an output path write_volume would refuse."""
    from ..io.volume_io import _detect, _is_pattern

    _detect(path, for_write=True)  # unknown or 2D-only extensions
    target = Path(path)
    parent = target.parent.parent if _is_pattern(path) else target.parent
    if not parent.is_dir():
        raise UserError(f"{path}: {what} directory {parent} does not exist")
