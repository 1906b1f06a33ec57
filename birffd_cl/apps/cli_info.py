"""`birffd solve`, `birffd info` and `birffd devices`: commands that describe a lattice,
a volume or the OpenCL devices, as text or as JSON."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from ..core import closed_form
from .cli_common import VOLUME_HELP, UserError, add_command, add_json, load_lattice_arg

# ------------------------------------------------------------------------------------ solve


def _box_text(box) -> str:
    return f"{_fmt_vec(box[0])} .. {_fmt_vec(box[1])}"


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


def _weights_dict(weights: np.ndarray) -> dict:
    return {
        f"w{i}{j}{k}": float(weights[i, j, k]) for i in range(2) for j in range(2) for k in range(2)
    }


def _box_list(box):
    return None if box is None else [box[0].tolist(), box[1].tolist()]


def lattice_solve_report(lat, rest_box, box_units: bool) -> dict:
    """`birffd solve --json` of a lattice of cells: kind, cells, outside, rest box, free
    weights, multipliers and every cell's kind and weights."""
    from ..core.lattice import lattice_multipliers

    nl, nm, nn = lat.cells
    cells = []
    for a in range(nl):
        for b in range(nm):
            for c in range(nn):
                cell = lat.cell(a, b, c)
                cells.append(
                    {
                        "cell": [a, b, c],
                        "kind": cell.kind,
                        "weights": _weights_dict(cell.weights),
                        "free_weights": cell.free_weights.tolist(),
                    }
                )
    return {
        "kind": lat.kind,
        "cells": list(lat.cells),
        "vertices": list(lat.control_points.shape[:3]),
        "outside": lat.outside,
        "free_weights": lat.free_weights.tolist(),
        "multipliers": lattice_multipliers(lat),
        "apex": None if lat.apex is None else lat.apex.tolist(),
        "rest": None if lat.rest_lattice is None else lat.rest.tolist(),
        "rest_box": _box_list(rest_box),
        "bounds": None if box_units else _box_list(lat.bounds()),
        "box_units": box_units,
        "cell_maps": cells,
    }


def solve_report(ffd) -> dict:
    """Machine-readable summary of a solved map (`birffd solve --json`); a chain's maps
    under `"chain"`; a net in box units is reported on the unit box; a lattice of cells
    per cell (`lattice_solve_report`)."""
    from ..core.cells import BirationalLattice
    from ..core.chain import Chain
    from ..core.lattice import BoxLattice

    if isinstance(ffd, Chain):
        return {"kind": ffd.kind, "chain": [solve_report(m) for m in ffd.maps]}
    box_units = isinstance(ffd, BoxLattice)
    rest_box = ffd.rest_box
    ffd = ffd.unit if box_units else ffd
    if isinstance(ffd, BirationalLattice):
        return lattice_solve_report(ffd, rest_box, box_units)
    report = {
        "kind": ffd.kind,
        "weights": _weights_dict(ffd.weights),
        "free_weights": ffd.free_weights.tolist(),
        "planes": {name: plane.tolist() for name, plane in ffd.planes.items()},
        "apex": None if ffd.apex is None else ffd.apex.tolist(),
        "constants": {
            k: float(v)
            for k, v in ffd.details.items()
            if k in ("alpha", "beta", "gamma", "epsilon")
        },
        "bounds": None if box_units else [b.tolist() for b in ffd.bounds()],
        "inverse_coefficients": ffd.inverse_coefficients().tolist(),
        "inverse_layout": "3 axes (s,t,u) x planes (P,Q,A0,B0,A1,B1) x (c,x,y,z); "
        "N=P*A0+Q*B0, M=P*A1+Q*B1, param=N/(N+M)",
        "inverse": inverse_formulas(ffd),
        "rest_box": _box_list(rest_box),
        "box_units": box_units,
    }
    return report


def cmd_solve(args) -> int:
    ffd = load_lattice_arg(args.lattice)
    report = solve_report(ffd)
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    if "chain" not in report:
        _print_solve(ffd, report, "")
        return 0
    print(f"chain of {len(ffd.maps)} maps, applied first to last")
    for n, (m, sub) in enumerate(zip(ffd.maps, report["chain"], strict=True)):
        print(f"map {n}:")
        _print_solve(m, sub, "  ")
    return 0


LATTICE_KINDS = {
    "plane": "plane lattice: every cell face on one of three families of planes",
    "column": "column lattice: cells of type (1,1,2) along columns through V",
}


def _print_lattice_solve(report: dict, pad: str) -> None:
    def say(text: str) -> None:
        print(pad + text)

    cells = " x ".join(map(str, report["cells"]))
    verts = " x ".join(map(str, report["vertices"]))
    say(f"kind: {report['kind']} ({LATTICE_KINDS[report['kind']]})")
    say(f"cells: {cells} (vertices {verts})")
    say(
        "outside: "
        + (
            "identity (the deformation is the identity outside the lattice)"
            if report["outside"] == "identity"
            else "none (nothing outside the lattice is deformed onto)"
        )
    )
    if report["box_units"]:
        say(
            "rest box: the input's box; control points in box units (cells reported on the "
            "unit box)"
        )
    elif report["rest_box"] is None:
        say("rest box: the input's box (its axis-aligned world bounding box)")
    else:
        say(f"rest box (x, y, z): {_box_text(report['rest_box'])}")
    say(
        f"free weights of cell (0, 0, 0) (w000, w100, w010, w001): "
        f"{_fmt_vec(report['free_weights'])}"
    )
    if any(v != 1.0 for row in report["multipliers"] for v in row):
        say("multipliers (s, t, u): " + ", ".join(_fmt_vec(r) for r in report["multipliers"]))
    say("cells (a, b, c): kind, weights min .. max:")
    for cell in report["cell_maps"]:
        w = list(cell["weights"].values())
        say(
            f"  ({', '.join(map(str, cell['cell']))}): {cell['kind']}, {min(w):.6g} .. {max(w):.6g}"
        )


def _print_solve(ffd, report: dict, pad: str) -> None:
    def say(text: str) -> None:
        print(pad + text)

    if "cells" in report:
        _print_lattice_solve(report, pad)
        return
    if report["box_units"]:
        ffd = ffd.unit
        say(
            "control points in box units: planes, V and inverse are on the unit box "
            "[0,1]^3 (the rest box is the input's box)"
        )
    if report["rest_box"] is not None:
        say(f"rest box (x, y, z): {_box_text(report['rest_box'])}")
    kinds = {
        "111": "hexahedral, type (1,1,1)",
        "112": "type (1,1,2): Υ faces are quadrics",
        "121": "type (1,2,1): T faces are quadrics",
        "211": "type (2,1,1): Σ faces are quadrics",
    }
    say(f"kind: {ffd.kind} ({kinds[ffd.kind]})")
    say("weights:")
    for name, w in report["weights"].items():
        say(f"  {name} = {w:.12g}")
    say("boundary planes (unit normals, world units):")
    for name, plane in ffd.planes.items():
        say(f"  {name}: {_fmt_plane(np.asarray(plane))} = 0")
    if ffd.apex is not None:
        v = ffd.apex
        if v[0] == 1:
            say(f"V = ({v[1]:.9g}, {v[2]:.9g}, {v[3]:.9g})")
        else:
            say(f"V at infinity, direction ({v[1]:.9g}, {v[2]:.9g}, {v[3]:.9g})")
    consts = ", ".join(f"{k} = {v:.9g}" for k, v in report["constants"].items())
    say(f"constants: {consts}")
    say("inverse (closed form):")
    for line in report["inverse"]:
        say(f"  {line}")


def add_solve(sub) -> None:
    p = sub.add_parser(
        "solve",
        help="classify a control net, solve its weights, print the inverse",
        description="Classify a lattice, compute the 8 weights that make it birational and "
        "print the closed-form inverse; for a lattice of cells its kind, cells, "
        "outside, rest box and every cell's kind and weights.",
        epilog="example: birffd solve figure2   (a bundled example)   "
        "birffd solve my_net.json --json   birffd solve bump   (a lattice of cells)",
    )
    p.add_argument(
        "lattice",
        nargs="?",
        default="figure2",
        help="lattice JSON file, or the name of a bundled example "
        "(figure2, figure3, bump); default figure2",
    )
    add_json(p)
    p.set_defaults(func=cmd_solve)


# ------------------------------------------------------------------------------------- info


def _is_lattice_arg(name: str) -> bool:
    path = Path(name)
    if name.lower().endswith(".json"):
        return True
    return not path.exists() and not path.suffix and "/" not in name and "%" not in name


def lattice_info(ffd, source: str | None) -> dict:
    """Summary of a lattice for `birffd info` (a chain's maps under `"chain"`). `rest_box`
    is None where the map rests on the input's box; `bounds` None where that is unknown; a
    lattice of cells gives its cells, `outside` and cell kinds instead of weights."""
    from ..core.cells import BirationalLattice
    from ..core.chain import Chain
    from ..core.lattice import BOX_UNITS, BoxLattice

    if isinstance(ffd, Chain):
        maps = [lattice_info(m, None) for m in ffd.maps]
        known = all(m["rest_box"] is not None for m in maps)
        return {
            "file": source,
            "type": "lattice",
            "kind": ffd.kind,
            "chain": maps,
            "rest_box": maps[0]["rest_box"],
            "bounds": _box_list(ffd.bounds()) if known else None,
        }
    meta = getattr(ffd, "details", {}).get("file", {})
    box_units = isinstance(ffd, BoxLattice)
    lat = ffd.unit if box_units else ffd
    if isinstance(lat, BirationalLattice):
        return {
            "file": source,
            "type": "lattice",
            "kind": lat.kind,
            "cells": list(lat.cells),
            "outside": lat.outside,
            "name": meta.get("name"),
            "description": meta.get("description"),
            "units": meta.get("units"),
            "box_units": box_units or meta.get("units") == BOX_UNITS,
            "free_weights": lat.free_weights.tolist(),
            "cell_kinds": sorted({lat.cell(*k).kind for k in np.ndindex(*lat.cells)}),
            "apex": None if lat.apex is None else lat.apex.tolist(),
            "rest_lattice": lat.rest_lattice is not None,
            "rest_box": _box_list(ffd.rest_box),
            "bounds": None if box_units else _box_list(ffd.bounds()),
        }
    return {
        "file": source,
        "type": "lattice",
        "kind": ffd.kind,
        "name": meta.get("name"),
        "description": meta.get("description"),
        "units": meta.get("units"),
        "box_units": box_units or meta.get("units") == BOX_UNITS,
        "weights": _weights_dict(ffd.weights),
        "free_weights": ffd.free_weights.tolist(),
        "rest_box": _box_list(ffd.rest_box),
        "bounds": None if box_units else _box_list(ffd.bounds()),
    }


def _print_lattice(info: dict, pad: str) -> None:
    units = (
        ""
        if info.get("box_units") or info.get("units") in (None, "", "1")
        else (f" {info['units']}")
    )
    if info["description"]:
        print(f"{pad}description: {info['description']}")
    if "cells" in info:
        print(
            f"{pad}cells: {' x '.join(map(str, info['cells']))} (of kind "
            f"{', '.join(info['cell_kinds'])}); outside: {info['outside']}"
        )
        if info.get("apex") is not None:
            print(f"{pad}apex (x, y, z): {_fmt_vec(info['apex'])}")
        if info.get("rest_lattice"):
            print(f"{pad}rest positions: a rest lattice of its own (not the rest box's grid)")
    else:
        print(f"{pad}weights: " + ", ".join(f"{k} = {v:.9g}" for k, v in info["weights"].items()))
    print(f"{pad}free weights (w000, w100, w010, w001): {_fmt_vec(info['free_weights'])}")
    box_units = "; control points in box units (fractions of it)" if info["box_units"] else ""
    if info["rest_box"] is None:
        print(f"{pad}rest box: the input's box (its axis-aligned world bounding box){box_units}")
    else:
        print(f"{pad}rest box (x, y, z): {_box_text(info['rest_box'])}{units}{box_units}")
    if info["bounds"] is not None:
        print(f"{pad}bounds (x, y, z): {_box_text(info['bounds'])}{units}")


def volume_info(volume, source: str) -> dict:
    """`describe_volume` plus the file name and world box, for `birffd info`."""
    from ..core.grid import Grid
    from ..io.volume_io import describe_volume

    info = {"file": source, "type": "volume", **describe_volume(volume)}
    if volume.is_axis_aligned:
        lo, hi = Grid(volume.shape, volume.spacing, volume.origin).box()
        info["box"] = [lo.tolist(), hi.tolist()]
    try:
        lo, hi = Grid.of(volume).world_box()
        info["rest_box"] = [lo.tolist(), hi.tolist()]
    except ValueError:  # a direction that is not orthonormal
        pass
    return info


def _fmt_vec(values) -> str:
    return "(" + ", ".join(f"{float(v):.6g}" for v in values) + ")"


def cmd_info(args) -> int:
    """describe a volume or a lattice file

    Print a volume's shape, dtype, channels, spacing, origin, direction and value range,
    or a lattice's kind, weights and bounds.

    examples:
      birffd info head.nii.gz
      birffd info slices/%04d.png --json
      birffd info figure2        (a bundled lattice)
      birffd info cells.ome.zarr --level 2
    """
    if _is_lattice_arg(args.file):
        ffd = load_lattice_arg(args.file)
        info = lattice_info(ffd, args.file)
        if args.json:
            print(json.dumps(info, indent=2))
            return 0
        if "chain" not in info:
            what = "lattice of cells" if "cells" in info else "lattice"
            print(
                f"{args.file}: {what}, kind {info['kind']}"
                + (f" ({info['name']})" if info["name"] else "")
            )
            _print_lattice(info, "  ")
            return 0
        print(f"{args.file}: lattice, chain of {len(info['chain'])} maps, applied first to last")
        for n, sub in enumerate(info["chain"]):
            print(f"  map {n}: kind {sub['kind']}" + (f" ({sub['name']})" if sub["name"] else ""))
            _print_lattice(sub, "    ")
        if info["bounds"] is not None:
            print(f"  bounds (x, y, z): {_box_text(info['bounds'])}")
        return 0
    from ..io.volume_io import _detect, read_volume

    if _detect(args.file, for_write=False) == "zarr":
        info = zarr_info(args.file, args.level)
    else:
        if args.level:
            raise UserError("--level needs an OME-Zarr FILE (.zarr)")
        info = volume_info(read_volume(args.file), args.file)
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    _print_volume(args.file, info)
    return 0


def zarr_info(path: str, level: int = 0) -> dict:
    """`birffd info` of a Zarr store (OME-NGFF or the project's array), voxels unread."""
    from ..core.grid import Grid
    from ..io.ome_zarr import describe_zarr

    info = {"file": path, "type": "volume", **describe_zarr(path, level)}
    grid = Grid(info["shape"], info["spacing"], info["origin"], info["direction"])
    if np.allclose(grid.direction, np.eye(3)):
        lo, hi = Grid(grid.shape, grid.spacing, grid.origin).box()
        info["box"] = [lo.tolist(), hi.tolist()]
    lo, hi = grid.world_box()
    info["rest_box"] = [lo.tolist(), hi.tolist()]
    return info


def _print_volume(name: str, info: dict) -> None:
    fmt = f" ({info['format']})" if info.get("format") else ""
    print(f"{name}: volume{fmt}")
    print(f"  shape (z, y, x): {' x '.join(str(n) for n in info['shape'])}")
    print(f"  channels: {info['channels']}")
    print(f"  dtype: {info['dtype']} ({info['nbytes'] / 2**20:.2f} MiB)")
    if "levels" in info:
        print(f"  level: {info['level']} of {info['levels']}; chunks: {info['chunks']}")
    for k, (shape, spacing) in enumerate(
        zip(info.get("level_shapes", []), info.get("level_spacings", []), strict=True)
    ):
        dims = " x ".join(map(str, shape))
        print(f"    level {k}: {dims}, spacing {_fmt_vec(spacing)}")
    print(f"  spacing (x, y, z): {_fmt_vec(info['spacing'])}")
    print(f"  unit: {info['unit'] or 'unknown (not stated by the file)'}")
    print(f"  origin (x, y, z): {_fmt_vec(info['origin'])}  (centre of voxel 0)")
    direction = np.asarray(info["direction"])
    if np.allclose(direction, np.eye(3)):
        print("  direction: identity")
    else:
        print("  direction: " + ", ".join(_fmt_vec(row) for row in direction))
    if "box" in info:
        print(f"  box (x, y, z): {_fmt_vec(info['box'][0])} .. {_fmt_vec(info['box'][1])}")
    if "rest_box" in info:
        print(
            f"  rest box (x, y, z): {_box_text(info['rest_box'])}  (where a lattice without "
            "one rests: the world bounding box, edge to edge)"
        )
    if "written_by" in info:
        print(f"  written by: {info['written_by']}")
    if "min" not in info:
        print("  value range: (not read: a Zarr store is described from its metadata)")
    elif info["min"] is None:
        print("  value range: (no finite values)")
    else:
        nan = f", {info['nan_count']} NaN" if info["nan_count"] else ""
        print(f"  value range: {info['min']:.6g} .. {info['max']:.6g}{nan}")


def add_info(sub) -> None:
    p = add_command(sub, "info", cmd_info)
    p.add_argument(
        "file", metavar="FILE", help=f"{VOLUME_HELP}, or a lattice .json or bundled name"
    )
    p.add_argument(
        "--level",
        type=int,
        default=0,
        metavar="K",
        help="describe level K of an OME-Zarr pyramid (default 0)",
    )
    add_json(p)


# ---------------------------------------------------------------------------------- devices


def device_report() -> dict:
    """OpenCL platforms and devices, the default device and PoCL's cache dir."""
    from ..engine.opencl import get_runtime, list_devices

    devices = list_devices()
    import pyopencl as cl

    default = get_runtime(None).device
    rows = []
    for pi, di, dev in devices:
        rows.append(
            {
                "id": f"{pi}:{di}",
                "default": dev.int_ptr == default.int_ptr,
                "platform": dev.platform.name,
                "platform_version": dev.platform.version,
                "device": dev.name,
                "type": cl.device_type.to_string(dev.type),
                "compute_units": int(dev.max_compute_units),
                "max_clock_mhz": int(dev.max_clock_frequency),
                "global_mem_bytes": int(dev.global_mem_size),
                "max_work_group_size": int(dev.max_work_group_size),
                "version": dev.version,
                "opencl_c_version": dev.opencl_c_version,
                "driver_version": dev.driver_version,
                "fp64": bool(dev.double_fp_config),
            }
        )
    env = {k: os.environ[k] for k in ("BIRFFD_DEVICE", "PYOPENCL_CTX") if os.environ.get(k)}
    return {"pocl_cache_dir": os.environ.get("POCL_CACHE_DIR"), "environment": env, "devices": rows}


def cmd_devices(args) -> int:
    """list OpenCL platforms and devices

    List OpenCL platforms and devices (compute units, versions), the default device
    and PoCL's kernel cache directory.

    examples:
      birffd devices
      birffd devices --json
      BIRFFD_DEVICE=0:0 birffd warp in.nii.gz out.nii.gz --lattice figure2
    """
    report = device_report()
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    for row in report["devices"]:
        mark = "  (default)" if row["default"] else ""
        print(f"[{row['id']}] {row['device']}{mark}")
        print(f"    platform: {row['platform']} ({row['platform_version']})")
        print(
            f"    type {row['type']}, {row['compute_units']} compute units, "
            f"{row['max_clock_mhz']} MHz, {row['global_mem_bytes'] / 2**30:.1f} GiB, "
            f"fp64 {'yes' if row['fp64'] else 'no'}"
        )
        print(f"    {row['version']}; {row['opencl_c_version']}; driver {row['driver_version']}")
    print(f"PoCL kernel cache: {report['pocl_cache_dir']}")
    for key, value in report["environment"].items():
        print(f"{key}={value}")
    print(
        "choose one with --device ID (e.g. --device 0:0) or a name substring; "
        "BIRFFD_DEVICE sets the default"
    )
    return 0


def add_devices(sub) -> None:
    p = add_command(sub, "devices", cmd_devices)
    add_json(p)
