"""The `birffd` command line: the parser, assembled from the command modules, and `main`.

Commands live by what they do: `cli_warp` (warp, export-field), `cli_info` (solve, info,
devices), `cli_render` (render, demo) and `cli_batch` (batch, bench); what they share
(errors and exit codes, argument types, common options) is `cli_common`.
"""

from __future__ import annotations

import argparse
import os
import sys

from .cli_batch import add_batch, add_bench
from .cli_common import (
    EXIT_USER_ERROR,
    RAW,
    Parser,
    UserError,
    error_message,
    one_line,
    parse_bytes,
    parse_chunks,
    parse_clim,
    parse_direction,
    parse_dtype,
    parse_point,
    parse_shape,
    parse_spacing,
    parse_window,
)
from .cli_info import (
    add_devices,
    add_info,
    add_solve,
    device_report,
    inverse_formulas,
    lattice_info,
    solve_report,
    volume_info,
)
from .cli_render import add_demo, add_render
from .cli_warp import add_export_field, add_warp

__all__ = [
    "EXIT_USER_ERROR",
    "UserError",
    "build_parser",
    "device_report",
    "inverse_formulas",
    "lattice_info",
    "main",
    "parse_bytes",
    "parse_chunks",
    "parse_clim",
    "parse_direction",
    "parse_dtype",
    "parse_point",
    "parse_shape",
    "parse_spacing",
    "parse_window",
    "solve_report",
    "volume_info",
]


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(
        prog="birffd",
        description="Birational free-form deformations of 3D volumes (closed-form inverse, "
        "OpenCL on PoCL).",
        formatter_class=RAW,
        epilog="examples:\n  birffd demo                 phantom through the paper's nets\n"
        "  birffd solve figure2        weights and closed-form inverse of a net\n"
        "  birffd warp in.nii.gz out.nii.gz --lattice figure2\n"
        "run `birffd COMMAND --help` for a command's options",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    parser.add_argument(
        "-q",
        "--quiet",
        dest="global_quiet",
        action="store_true",
        help="no progress bars or summary lines in any command",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add in (
        add_solve,
        add_warp,
        add_info,
        add_render,
        add_devices,
        add_demo,
        add_batch,
        add_bench,
        add_export_field,
    ):
        add(sub)
    return parser


def _version() -> str:
    from .. import __version__

    return __version__


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except KeyboardInterrupt:
        print(f"birffd {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # e.g. `birffd info x --json | head`
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1
    except Exception as exc:
        message = error_message(exc)
        if message is None:
            raise
        print(f"birffd {args.command}: error: {one_line(message)}", file=sys.stderr)
        return EXIT_USER_ERROR


if __name__ == "__main__":
    sys.exit(main())
