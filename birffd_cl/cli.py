"""The `birffd` command line."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from . import closed_form

EXIT_USER_ERROR = 2


class UserError(Exception):
    """An error the user can fix; printed as one line, exit status 2."""


def _resolve_lattice(name: str):
    from .lattice import example_path, load_lattice

    path = Path(name)
    if not path.exists() and not path.suffix and "/" not in name:
        path = example_path(name)
    return load_lattice(path)


def _fmt_plane(plane: np.ndarray) -> str:
    scale = np.abs(plane).max()
    terms = []
    for coef, var in zip(plane, ("", "x", "y", "z"), strict=True):
        if abs(coef) <= 1e-13 * scale:
            continue
        sign = "-" if coef < 0 else "+"
        terms.append(f"{sign} {abs(coef):.6g}{var}" if terms else f"{coef:.6g}{var}")
    return " ".join(terms) or "0"


def _fmt_form(planes: np.ndarray, n_idx: tuple[int, int], pq: tuple[int, int]) -> str:
    """Text of `P*A + Q*B` for one axis, dropping zero products."""
    parts = []
    for pi, ai in zip(pq, n_idx, strict=True):
        p, a = planes[pi], planes[ai]
        if not np.any(p) or not np.any(a):
            continue
        if np.allclose(p, [1, 0, 0, 0]):
            parts.append(f"({_fmt_plane(a)})")
        else:
            parts.append(f"({_fmt_plane(p)})·({_fmt_plane(a)})")
    return " + ".join(parts)


def inverse_formulas(ffd) -> list[str]:
    """Human-readable closed-form inverse, one line per parameter."""
    planes = closed_form.as_planes(ffd.inverse_coefficients())
    lines = []
    for axis, name in enumerate("stu"):
        n = _fmt_form(planes[axis], (2, 3), (0, 1))
        m = _fmt_form(planes[axis], (4, 5), (0, 1))
        lines.append(f"{name} = N/(N+M),  N = {n},  M = {m}")
    return lines


def solve_report(ffd) -> dict:
    """Machine-readable summary of a solved map (`birffd solve --json`)."""
    report = {
        "kind": ffd.kind,
        "weights": {f"w{i}{j}{k}": float(ffd.weights[i, j, k])
                    for i in range(2) for j in range(2) for k in range(2)},
        "free_weights": ffd.free_weights.tolist(),
        "planes": {name: plane.tolist() for name, plane in ffd.planes.items()},
        "apex": None if ffd.apex is None else ffd.apex.tolist(),
        "constants": {k: float(v) for k, v in ffd.details.items()
                      if k in ("alpha", "beta", "gamma", "epsilon")},
        "bounds": [b.tolist() for b in ffd.bounds()],
        "inverse_coefficients": ffd.inverse_coefficients().tolist(),
        "inverse_layout": "3 axes (s,t,u) x planes (P,Q,A0,B0,A1,B1) x (c,x,y,z); "
                          "N=P*A0+Q*B0, M=P*A1+Q*B1, param=N/(N+M)",
        "inverse": inverse_formulas(ffd),
    }
    return report


def cmd_solve(args) -> int:
    ffd = _resolve_lattice(args.lattice)
    report = solve_report(ffd)
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    kinds = {"111": "hexahedral, type (1,1,1)", "112": "type (1,1,2): Υ faces are quadrics",
             "121": "type (1,2,1): T faces are quadrics",
             "211": "type (2,1,1): Σ faces are quadrics"}
    print(f"kind: {ffd.kind} ({kinds[ffd.kind]})")
    print("weights:")
    for name, w in report["weights"].items():
        print(f"  {name} = {w:.12g}")
    print("boundary planes (unit normals, world units):")
    for name, plane in ffd.planes.items():
        print(f"  {name}: {_fmt_plane(np.asarray(plane))} = 0")
    if ffd.apex is not None:
        v = ffd.apex
        if v[0] == 1:
            print(f"V = ({v[1]:.9g}, {v[2]:.9g}, {v[3]:.9g})")
        else:
            print(f"V at infinity, direction ({v[1]:.9g}, {v[2]:.9g}, {v[3]:.9g})")
    consts = ", ".join(f"{k} = {v:.9g}" for k, v in report["constants"].items())
    print(f"constants: {consts}")
    print("inverse (closed form):")
    for line in report["inverse"]:
        print(f"  {line}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="birffd",
        description="Birational free-form deformations of 3D volumes (closed-form inverse, "
                    "OpenCL on PoCL).",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    p = sub.add_parser(
        "solve",
        help="classify a control net, solve its weights, print the inverse",
        description="Classify a lattice, compute the 8 weights that make it birational and "
                    "print the closed-form inverse.",
        epilog="example: birffd solve figure2   (a bundled example)   "
               "birffd solve my_net.json --json",
    )
    p.add_argument("lattice", nargs="?", default="figure2",
                   help="lattice JSON file, or the name of a bundled example "
                        "(figure2, figure3); default figure2")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=cmd_solve)
    return parser


def main(argv: list[str] | None = None) -> int:
    from .lattice import LatticeFileError
    from .solver import NotBirationalError

    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except (UserError, LatticeFileError, NotBirationalError, FileNotFoundError) as exc:
        print(f"birffd {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_USER_ERROR
    except KeyboardInterrupt:
        print(f"birffd {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
