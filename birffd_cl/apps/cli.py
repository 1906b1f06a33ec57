"""The `birffd` command line."""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
from pathlib import Path

import numpy as np

from ..core import closed_form

EXIT_USER_ERROR = 2


class UserError(Exception):
    """An error the user can fix; printed as one line, exit status 2."""


def _resolve_lattice(name: str):
    """`load_lattice(name)`: a file, or a bundled example named by a bare word."""
    from ..core.lattice import load_lattice

    return load_lattice(name)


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


def solve_report(ffd) -> dict:
    """Machine-readable summary of a solved map (`birffd solve --json`); a chain's maps
    under `"chain"`; a net in box units is reported on the unit box."""
    from ..core.chain import Chain
    from ..core.lattice import BoxLattice

    if isinstance(ffd, Chain):
        return {"kind": ffd.kind, "chain": [solve_report(m) for m in ffd.maps]}
    box_units = isinstance(ffd, BoxLattice)
    rest_box = ffd.rest_box
    ffd = ffd.unit if box_units else ffd
    report = {
        "kind": ffd.kind,
        "weights": {f"w{i}{j}{k}": float(ffd.weights[i, j, k])
                    for i in range(2) for j in range(2) for k in range(2)},
        "free_weights": ffd.free_weights.tolist(),
        "planes": {name: plane.tolist() for name, plane in ffd.planes.items()},
        "apex": None if ffd.apex is None else ffd.apex.tolist(),
        "constants": {k: float(v) for k, v in ffd.details.items()
                      if k in ("alpha", "beta", "gamma", "epsilon")},
        "bounds": None if box_units else [b.tolist() for b in ffd.bounds()],
        "inverse_coefficients": ffd.inverse_coefficients().tolist(),
        "inverse_layout": "3 axes (s,t,u) x planes (P,Q,A0,B0,A1,B1) x (c,x,y,z); "
                          "N=P*A0+Q*B0, M=P*A1+Q*B1, param=N/(N+M)",
        "inverse": inverse_formulas(ffd),
        "rest_box": None if rest_box is None else [rest_box[0].tolist(), rest_box[1].tolist()],
        "box_units": box_units,
    }
    return report


def cmd_solve(args) -> int:
    ffd = _resolve_lattice(args.lattice)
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


def _print_solve(ffd, report: dict, pad: str) -> None:
    def say(text: str) -> None:
        print(pad + text)

    if report["box_units"]:
        ffd = ffd.unit
        say("control points in box units: planes, V and inverse are on the unit box "
            "[0,1]^3 (the rest box is the input's box)")
    if report["rest_box"] is not None:
        say(f"rest box (x, y, z): {_box_text(report['rest_box'])}")
    kinds = {"111": "hexahedral, type (1,1,1)", "112": "type (1,1,2): Υ faces are quadrics",
             "121": "type (1,2,1): T faces are quadrics",
             "211": "type (2,1,1): Σ faces are quadrics"}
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


# --------------------------------------------------------------------------------------------
# option parsing helpers

DTYPES = ("uint8", "int8", "uint16", "int16", "uint32", "int32", "float16", "float32",
          "float64")
_SIZE_UNITS = {"": 1, "k": 1 << 10, "m": 1 << 20, "g": 1 << 30, "t": 1 << 40}


class _Parser(argparse.ArgumentParser):
    """An argparse parser whose errors are one line on stderr (exit status 2)."""

    def error(self, message: str):
        self.exit(EXIT_USER_ERROR, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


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
            f"memory limit: cannot read {text!r} (use e.g. 2G, 512M, 1.5GiB)")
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
        raise argparse.ArgumentTypeError(
            f"dtype: {text!r} is not one of {', '.join(DTYPES)}")
    return name


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def _show_progress(args) -> bool:
    return not _quiet(args) and sys.stderr.isatty()


def _quiet(args) -> bool:
    return bool(getattr(args, "quiet", False) or getattr(args, "global_quiet", False))


def _check_output_path(path: str, what: str = "output") -> None:
    """Fail early (before any work) on an output path write_volume would refuse."""
    from ..io.volume_io import _detect, _is_pattern

    _detect(path, for_write=True)  # unknown or 2D-only extensions
    target = Path(path)
    parent = target.parent.parent if _is_pattern(path) else target.parent
    if not parent.is_dir():
        raise UserError(f"{path}: {what} directory {parent} does not exist")


def _lattice_inputs(name: str) -> list[str]:
    return [name] if Path(name).is_file() else []


def _check_backend(args) -> None:
    if args.backend == "numpy" and args.device:
        raise UserError("--device applies to --backend opencl only")


# --------------------------------------------------------------------------------------------
# warp


def cmd_warp(args) -> int:
    import time

    if _is_zarr(args.input) or _is_zarr(args.output):
        return cmd_warp_zarr(args)
    from ..core.grid import Grid
    from ..engine.warp import WarpStats, jacobian_volume, warp_volume
    from ..io.volume_io import read_volume, refuse_overwrite, same_file, write_volume

    t_start = time.perf_counter()
    _check_backend(args)
    grid_opts = {"output_shape": args.output_shape, "output_spacing": args.output_spacing,
                 "output_origin": args.output_origin, "output_direction": args.output_direction}
    if args.like and any(v is not None for v in grid_opts.values()):
        raise UserError("--like gives the whole output grid; drop --output-shape, "
                        "--output-spacing, --output-origin and --output-direction")
    inputs = [args.input] + ([args.like] if args.like else []) + _lattice_inputs(args.lattice)
    _check_output_path(args.output)
    refuse_overwrite(args.output, *inputs)
    if args.jacobian:
        if same_file(args.jacobian, args.output):
            raise UserError(f"--jacobian {args.jacobian} is the same file as OUTPUT")
        _check_output_path(args.jacobian, "--jacobian")
        refuse_overwrite(args.jacobian, args.output, *inputs)
        refuse_overwrite(args.output, args.jacobian)
    ffd = _resolve_lattice(args.lattice)
    volume = read_volume(args.input)
    if args.fit:
        ffd = _fit(ffd, Grid.of(volume))
    like = read_volume(args.like) if args.like else None
    grid = {"like": like} if like is not None else grid_opts
    stats = WarpStats()
    try:
        out = warp_volume(volume, ffd, order=args.order, mode=args.mode, cval=args.cval,
                          backend=args.backend, device=args.device, output_dtype=args.dtype,
                          mass_preserving=args.mass_preserving, memory_limit=args.memory_limit,
                          progress=True if _show_progress(args) else None, stats=stats, **grid)
        jac = None
        if args.jacobian:
            jac = jacobian_volume(volume, ffd, backend=args.backend, device=args.device, **grid)
    except TypeError as exc:
        if "unsupported dtype" not in str(exc):
            raise
        raise UserError(f"{args.input}: input dtype {volume.data.dtype}: {exc}") from None
    except MemoryError as exc:
        text = str(exc).replace("memory_limit", "--memory-limit")
        if "memory available" in text:  # refused before allocating; drop the API hint
            text = text.split("; ")[0]
        if "memory limit" not in text:
            text = (f"{text or 'allocation failed'}; use a smaller output grid "
                    "(--output-shape / --output-spacing)")
        raise UserError(f"out of memory: {text}") from None
    except ValueError as exc:
        raise UserError(str(exc)) from None
    write_volume(args.output, out)
    if jac is not None:
        write_volume(args.jacobian, jac)
    if not _quiet(args):
        shape = "x".join(str(n) for n in out.shape) + (
            f"x{out.channels}ch" if out.channels > 1 else "")
        warp_s = stats.total_seconds
        mvox = float(np.prod(out.shape)) / max(warp_s, 1e-9) / 1e6
        extra = f", Jacobian -> {args.jacobian}" if jac is not None else ""
        print(f"{args.output}: {shape} (z,y,x) {out.data.dtype}; warp {warp_s:.2f} s, "
              f"{mvox:.3g} Mvoxel/s ({args.backend}, order {args.order}, {stats.slabs} "
              f"slab{'s' if stats.slabs != 1 else ''}); total "
              f"{time.perf_counter() - t_start:.2f} s{extra}")
    return 0


def _fit(ffd, grid):
    """`--fit`: the lattice's control-point box onto `grid`'s world box."""
    from ..core.lattice import fit_to_box

    try:
        return fit_to_box(ffd, grid.world_box())
    except ValueError as exc:  # a flat net, or not birational on that box
        raise UserError(f"--fit: {exc}") from None


# --------------------------------------------------------------------------------------------
# info


def _is_lattice_arg(name: str) -> bool:
    path = Path(name)
    if name.lower().endswith(".json"):
        return True
    return not path.exists() and not path.suffix and "/" not in name and "%" not in name


def lattice_info(ffd, source: str | None) -> dict:
    """Summary of a lattice for `birffd info` (a chain's maps under `"chain"`). `rest_box`
    is None where the map rests on the input's box; `bounds` None where that is unknown."""
    from ..core.chain import Chain
    from ..core.lattice import BOX_UNITS, BoxLattice

    def box_list(box):
        return None if box is None else [box[0].tolist(), box[1].tolist()]

    if isinstance(ffd, Chain):
        maps = [lattice_info(m, None) for m in ffd.maps]
        known = all(m["rest_box"] is not None for m in maps)
        return {"file": source, "type": "lattice", "kind": ffd.kind, "chain": maps,
                "rest_box": maps[0]["rest_box"], "bounds": box_list(ffd.bounds()) if known
                else None}
    meta = ffd.details.get("file", {})
    box_units = isinstance(ffd, BoxLattice)
    return {
        "file": source,
        "type": "lattice",
        "kind": ffd.kind,
        "name": meta.get("name"),
        "description": meta.get("description"),
        "units": meta.get("units"),
        "box_units": box_units or meta.get("units") == BOX_UNITS,
        "weights": {f"w{i}{j}{k}": float(ffd.weights[i, j, k])
                    for i in range(2) for j in range(2) for k in range(2)},
        "free_weights": ffd.free_weights.tolist(),
        "rest_box": box_list(ffd.rest_box),
        "bounds": None if box_units else box_list(ffd.bounds()),
    }


def _print_lattice(info: dict, pad: str) -> None:
    units = "" if info.get("box_units") or info.get("units") in (None, "", "1") else (
        f" {info['units']}")
    if info["description"]:
        print(f"{pad}description: {info['description']}")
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
    if _is_lattice_arg(args.file):
        ffd = _resolve_lattice(args.file)
        info = lattice_info(ffd, args.file)
        if args.json:
            print(json.dumps(info, indent=2))
            return 0
        if "chain" not in info:
            print(f"{args.file}: lattice, kind {info['kind']}"
                  + (f" ({info['name']})" if info["name"] else ""))
            _print_lattice(info, "  ")
            return 0
        print(f"{args.file}: lattice, chain of {len(info['chain'])} maps, applied first to last")
        for n, sub in enumerate(info["chain"]):
            print(f"  map {n}: kind {sub['kind']}" + (f" ({sub['name']})" if sub["name"] else ""))
            _print_lattice(sub, "    ")
        if info["bounds"] is not None:
            print(f"  bounds (x, y, z): {_box_text(info['bounds'])}")
        return 0
    from ..io.volume_io import read_volume

    volume = read_volume(args.file)
    info = volume_info(volume, args.file)
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    fmt = f" ({info['format']})" if info.get("format") else ""
    print(f"{args.file}: volume{fmt}")
    print(f"  shape (z, y, x): {' x '.join(str(n) for n in info['shape'])}")
    print(f"  channels: {info['channels']}")
    print(f"  dtype: {info['dtype']} ({info['nbytes'] / 2**20:.2f} MiB)")
    print(f"  spacing (x, y, z): {_fmt_vec(info['spacing'])}")
    print(f"  origin (x, y, z): {_fmt_vec(info['origin'])}  (centre of voxel 0)")
    direction = np.asarray(info["direction"])
    if np.allclose(direction, np.eye(3)):
        print("  direction: identity")
    else:
        print("  direction: " + ", ".join(_fmt_vec(row) for row in direction))
    if "box" in info:
        print(f"  box (x, y, z): {_fmt_vec(info['box'][0])} .. {_fmt_vec(info['box'][1])}")
    if "rest_box" in info:
        print(f"  rest box (x, y, z): {_box_text(info['rest_box'])}  (where a lattice without "
              "one rests: the world bounding box, edge to edge)")
    if info["min"] is None:
        print("  value range: (no finite values)")
    else:
        nan = f", {info['nan_count']} NaN" if info["nan_count"] else ""
        print(f"  value range: {info['min']:.6g} .. {info['max']:.6g}{nan}")
    return 0


# --------------------------------------------------------------------------------------------
# render


def cmd_render(args) -> int:
    from ..io.volume_io import read_volume, refuse_overwrite

    style = "mip" if args.mip else "slices" if args.slices else "volume"
    if style == "mip" and args.lattice:
        raise UserError("--mip cannot draw a lattice; drop --lattice or use --slices")
    out = Path(args.output)
    if not out.parent.is_dir():
        raise UserError(f"{out}: output directory {out.parent} does not exist")
    refuse_overwrite(args.output, args.volume, *(_lattice_inputs(args.lattice)
                                                 if args.lattice else []))
    ffd = _resolve_lattice(args.lattice) if args.lattice else None
    volume = read_volume(args.volume)
    if ffd is not None:
        from ..core.chain import Chain
        from ..core.grid import Grid
        from ..engine.warp import resolve

        if isinstance(ffd, Chain):
            raise UserError(f"--lattice {args.lattice} is a chain: no single control net to "
                            "draw (draw one of its members)")
        ffd = resolve(ffd, Grid.of(volume))
    from .render import RenderUnavailableError, render_volume

    try:
        path = render_volume(volume, out, ffd=ffd, style=style, window_size=args.size,
                             cmap=args.cmap, clim=args.clim, channel=args.channel,
                             axis=args.axis)
    except (ValueError, RenderUnavailableError) as exc:
        raise UserError(str(exc)) from None
    if not _quiet(args):
        what = f"MIP along {args.axis}" if style == "mip" else (
            f"{style}, {args.size[0]}x{args.size[1]}")
        print(f"{path}: {what}" + (f", lattice {args.lattice}" if ffd is not None else ""))
    return 0


# --------------------------------------------------------------------------------------------
# devices


def device_report() -> dict:
    """OpenCL platforms and devices, the default device and PoCL's cache dir."""
    from ..engine.opencl import get_runtime, list_devices

    devices = list_devices()
    import pyopencl as cl

    default = get_runtime(None).device
    rows = []
    for pi, di, dev in devices:
        rows.append({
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
        })
    env = {k: os.environ[k] for k in ("BIRFFD_DEVICE", "PYOPENCL_CTX") if os.environ.get(k)}
    return {"pocl_cache_dir": os.environ.get("POCL_CACHE_DIR"), "environment": env,
            "devices": rows}


def cmd_devices(args) -> int:
    report = device_report()
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    for row in report["devices"]:
        mark = "  (default)" if row["default"] else ""
        print(f"[{row['id']}] {row['device']}{mark}")
        print(f"    platform: {row['platform']} ({row['platform_version']})")
        print(f"    type {row['type']}, {row['compute_units']} compute units, "
              f"{row['max_clock_mhz']} MHz, {row['global_mem_bytes'] / 2**30:.1f} GiB, "
              f"fp64 {'yes' if row['fp64'] else 'no'}")
        print(f"    {row['version']}; {row['opencl_c_version']}; driver {row['driver_version']}")
    print(f"PoCL kernel cache: {report['pocl_cache_dir']}")
    for key, value in report["environment"].items():
        print(f"{key}={value}")
    print("choose one with --device ID (e.g. --device 0:0) or a name substring; "
          "BIRFFD_DEVICE sets the default")
    return 0


# --------------------------------------------------------------------------------------------
# demo, batch


def cmd_demo(args) -> int:
    from .demo import run_demo

    _check_backend(args)
    try:
        run_demo(args.outdir, size=args.size, quiet=_quiet(args), backend=args.backend,
                 device=args.device, progress=_show_progress(args))
    except ValueError as exc:
        raise UserError(str(exc)) from None
    return 0


def cmd_batch(args) -> int:
    import importlib

    try:
        batch = importlib.import_module(f"{__package__}.batch")
    except ModuleNotFoundError as exc:
        if exc.name != f"{__package__}.batch":
            raise
        raise UserError("batch jobs are not available in this build "
                        "(birffd_cl.apps.batch is missing)") from None
    try:
        summary = batch.run_batch(args.jobs, device=args.device, quiet=_quiet(args),
                                  allow_outside=args.allow_outside)
    except batch.BatchFileError as exc:
        raise UserError(str(exc)) from None
    if not _quiet(args):
        print(summary)
    return 1 if summary.failed else 0


# --------------------------------------------------------------------------------------------
# parser

_RAW = argparse.RawDescriptionHelpFormatter


def _add_quiet(p: argparse.ArgumentParser) -> None:
    p.add_argument("-q", "--quiet", action="store_true",
                   help="no progress bar and no summary line (warp, render and demo show "
                        "progress only on a terminal)")


def _add_backend(p: argparse.ArgumentParser) -> None:
    p.add_argument("--backend", choices=("opencl", "numpy"), default="opencl",
                   help="opencl (default; PoCL on the CPU) or the float64 numpy reference, "
                        "the fallback when OpenCL is unavailable")
    p.add_argument("--device", metavar="D",
                   help="OpenCL device: 'PLATFORM:DEVICE' index or a name substring "
                        "(see `birffd devices`); default $BIRFFD_DEVICE or the first CPU")


def _add_warp(sub) -> None:
    p = sub.add_parser(
        "warp", formatter_class=_RAW,
        help="warp a volume through a lattice",
        description="Warp INPUT through the birational FFD of LATTICE and write OUTPUT.\n\n"
                    "The parameter cube [0,1]^3 is the lattice's rest box, by default INPUT's "
                    "world box\n(edge to edge); the control points are in world units (or "
                    "fractions of the rest\nbox: \"units\": \"box\"; --fit maps any "
                    "lattice onto INPUT's box). The output grid\ndefaults to the deformed "
                    "region at the input spacing. Formats: .tif/.tiff, .exr, .nii/.nii.gz, "
                    ".vti, .npy, slice patterns\n(DIR/%04d.png) and, for input, directories "
                    "of slices. Writes are atomic; OUTPUT\nmay not be INPUT (or any other "
                    "input).",
        epilog="examples:\n"
               "  birffd warp head.nii.gz warped.nii.gz --lattice figure2\n"
               "  birffd warp stack.tif out.tif --lattice net.json --order 3 --dtype uint16\n"
               "  birffd warp in.npy out.vti --lattice figure3 --output-shape 64,64,64 "
               "--jacobian jac.nii.gz\n"
               "  birffd warp in.nii.gz out.nii.gz --lattice net.json --like reference.nii.gz\n"
               "  birffd warp frog.vti bent.vti --lattice figure3 --fit",
    )
    p.add_argument("input", metavar="INPUT", help="input volume file, slice pattern or folder")
    p.add_argument("output", metavar="OUTPUT", help="output volume (format from the extension)")
    p.add_argument("-l", "--lattice", required=True, metavar="LATTICE",
                   help="lattice JSON file or a bundled example (figure2, figure3)")
    p.add_argument("--order", type=int, choices=(0, 1, 3), default=1,
                   help="interpolation: 0 nearest, 1 trilinear (default), 3 cubic B-spline")
    p.add_argument("--mode", choices=("constant", "nearest"), default="constant",
                   help="outside the deformed region: cval (constant, default) or the "
                        "nearest face of the input (nearest)")
    p.add_argument("--cval", type=float, default=0.0, metavar="V",
                   help="value outside the deformed region (default 0)")
    p.add_argument("--output-shape", type=parse_shape, metavar="Z,Y,X",
                   help="output voxel counts; spacing then fits the deformed region")
    p.add_argument("--output-spacing", type=parse_spacing, metavar="X,Y,Z",
                   help="output voxel size (one number for all axes); default the input's")
    p.add_argument("--output-origin", type=parse_point, metavar="X,Y,Z",
                   help="world position of the centre of output voxel 0 (write negative "
                        "values as --output-origin=-1,0,0)")
    p.add_argument("--output-direction", type=parse_direction, metavar="D11,D12,...,D33",
                   help="output axes: 9 numbers, a row-major orthonormal 3x3 whose columns "
                        "are the world directions of the x, y, z index axes; default the "
                        "input's (negative first value: --output-direction=-1,0,0,...)")
    p.add_argument("--like", metavar="REF",
                   help="use the whole grid (shape, spacing, origin, direction) of volume REF "
                        "for the output")
    p.add_argument("--fit", action="store_true",
                   help="scale and shift the lattice per axis so its control points' box is "
                        "INPUT's world box, which becomes its rest box: bends the whole "
                        "volume whatever the lattice's units")
    p.add_argument("--jacobian", metavar="OUT",
                   help="also write the Jacobian determinant map (float32) on the output grid")
    p.add_argument("--mass-preserving", action="store_true",
                   help="scale by the inverse Jacobian so densities keep their integral")
    p.add_argument("--dtype", type=parse_dtype, metavar="D",
                   help=f"output dtype ({', '.join(DTYPES)}); default the input's; "
                        "integers are rounded and saturated")
    _add_backend(p)
    p.add_argument("--memory-limit", type=parse_bytes, metavar="SIZE",
                   help="working-memory cap such as 2G or 512M (default half the free RAM); "
                        "the output is computed in z slabs that fit (Zarr: per Dask worker)")
    z = p.add_argument_group("Zarr in, Zarr out (out-of-core, on Dask)")
    z.add_argument("--chunks", type=parse_chunks, default=(128,), metavar="N|Z,Y,X",
                   help="output chunk size (default 128)")
    z.add_argument("--scheduler", metavar="ADDRESS|local",
                   help="Dask scheduler address; default (or 'local'): a LocalCluster here")
    z.add_argument("--workers", type=int, default=2, metavar="N",
                   help="workers of the LocalCluster (default 2)")
    z.add_argument("--resume", action="store_true",
                   help="finish an interrupted run: skip the blocks already written")
    z.add_argument("--force", action="store_true", help="replace an existing Zarr output")
    _add_quiet(p)
    p.set_defaults(func=cmd_warp)


def parse_chunks(text: str) -> tuple[int, ...]:
    """`128` or `64,128,128` (z, y, x) as positive ints."""
    try:
        values = tuple(int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected N or Z,Y,X, got {text!r}") from None
    if len(values) not in (1, 3) or min(values) < 1:
        raise argparse.ArgumentTypeError(f"expected N or Z,Y,X of positive sizes, got {text!r}")
    return values


def _is_zarr(path: str) -> bool:
    return str(path).rstrip("/").lower().endswith(".zarr")


def cmd_warp_zarr(args) -> int:
    """`birffd warp in.zarr out.zarr`: chunked, out-of-core, on Dask."""
    from .distributed import warp_zarr

    if not (_is_zarr(args.input) and _is_zarr(args.output)):
        raise UserError("Zarr warps need a .zarr INPUT and a .zarr OUTPUT")
    for flag, value in (("--jacobian", args.jacobian), ("--mass-preserving",
                        args.mass_preserving), ("--like", args.like)):
        if value:
            raise UserError(f"{flag} is not available for Zarr warps")
    if not os.path.isdir(args.input):
        raise UserError(f"{args.input}: no such Zarr array")
    ffd = _resolve_lattice(args.lattice)
    if args.fit:
        import zarr

        from ..core.grid import Grid
        from .distributed import read_geometry

        src = zarr.open_array(args.input, mode="r")
        ffd = _fit(ffd, Grid(src.shape[:3], **read_geometry(src.attrs)))
    chunks = args.chunks[0] if len(args.chunks) == 1 else args.chunks
    bar = None
    if _show_progress(args):
        from tqdm.auto import tqdm

        bar = tqdm(unit="block", leave=False)

    def progress(done, total):
        if bar is not None:
            bar.total = total
            bar.update(done - bar.n)

    try:
        summary = warp_zarr(
            args.input, args.output, ffd, chunks=chunks, scheduler=args.scheduler,
            order=args.order, mode=args.mode, cval=args.cval, output_shape=args.output_shape,
            output_spacing=args.output_spacing, output_origin=args.output_origin,
            output_direction=args.output_direction,
            output_dtype=args.dtype, backend=args.backend, device=args.device,
            resume=args.resume, overwrite=args.force, n_workers=args.workers,
            memory_limit=args.memory_limit or "auto", progress=progress)
    except (FileExistsError, RuntimeError, ValueError) as exc:
        text = str(exc).replace("overwrite=True", "--force").replace("resume=True", "--resume")
        raise UserError(text) from None
    finally:
        if bar is not None:
            bar.close()
    if not _quiet(args):
        print(f"{args.output}: {summary['computed']} blocks computed, {summary['skipped']} "
              f"skipped, of {summary['blocks']}; {summary['seconds']:.2f} s, "
              f"{summary['mvoxel_per_s']:.3g} Mvoxel/s on {len(summary['workers'])} "
              f"worker process(es)")
    return 0


def _add_info(sub) -> None:
    p = sub.add_parser(
        "info", formatter_class=_RAW,
        help="describe a volume or a lattice file",
        description="Print a volume's shape, dtype, channels, spacing, origin, direction and "
                    "value range,\nor a lattice's kind, weights and bounds.",
        epilog="examples:\n  birffd info head.nii.gz\n  birffd info slices/%04d.png --json\n"
               "  birffd info figure2        (a bundled lattice)",
    )
    p.add_argument("file", metavar="FILE", help="volume file / slice pattern / folder, or a "
                                                "lattice .json (or bundled name)")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=cmd_info)


def _add_render(sub) -> None:
    p = sub.add_parser(
        "render", formatter_class=_RAW,
        help="render a volume to an image (off-screen)",
        description="Render VOLUME off-screen: a volume rendering (default), three orthogonal "
                    "slices\n(--slices) or a maximum intensity projection (--mip, written "
                    "as .png or .exr).\n--lattice draws a control net (not with --mip).",
        epilog="examples:\n"
               "  birffd render warped.nii.gz -o warped.png --lattice figure2\n"
               "  birffd render warped.nii.gz -o slices.png --slices --size 1024,768\n"
               "  birffd render warped.nii.gz -o mip.png --mip --axis y",
    )
    p.add_argument("volume", metavar="VOLUME", help="volume file, slice pattern or folder")
    p.add_argument("-o", "--output", required=True, metavar="OUT.png",
                   help="image to write (.png; also .jpg/.tif, or .exr for --mip)")
    p.add_argument("-l", "--lattice", metavar="L",
                   help="lattice JSON file or bundled example to draw as a wireframe")
    style = p.add_mutually_exclusive_group()
    style.add_argument("--slices", action="store_true", help="three orthogonal slices")
    style.add_argument("--mip", action="store_true", help="maximum intensity projection")
    p.add_argument("--axis", choices=("x", "y", "z"), default="z",
                   help="projection axis for --mip (default z)")
    p.add_argument("--size", type=parse_window, default=(800, 600), metavar="W,H",
                   help="image size in pixels (default 800,600; not for --mip)")
    p.add_argument("--cmap", default="gray", help="matplotlib colour map (default gray)")
    p.add_argument("--clim", type=parse_clim, metavar="LO,HI",
                   help="value range mapped to the colour map (default the data range)")
    p.add_argument("--channel", type=int, metavar="C", help="channel of a multi-channel volume")
    _add_quiet(p)
    p.set_defaults(func=cmd_render)


def _add_devices(sub) -> None:
    p = sub.add_parser(
        "devices", formatter_class=_RAW,
        help="list OpenCL platforms and devices",
        description="List OpenCL platforms and devices (compute units, versions), the default "
                    "device\nand PoCL's kernel cache directory.",
        epilog="examples:\n  birffd devices\n  birffd devices --json\n"
               "  BIRFFD_DEVICE=0:0 birffd warp in.nii.gz out.nii.gz --lattice figure2",
    )
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=cmd_devices)


def _add_demo(sub) -> None:
    p = sub.add_parser(
        "demo", formatter_class=_RAW,
        help="warp a 3D Shepp-Logan phantom through the paper's nets",
        description="Build a 3D Shepp-Logan phantom, warp it through the bundled figure2 and "
                    "figure3\nnets, and write the warped volumes (.nii.gz, .vti), Jacobian "
                    "maps, before/after\nrenders and an index.md into OUTDIR. Re-running "
                    "overwrites the demo's own files.",
        epilog="examples:\n  birffd demo\n  birffd demo /tmp/birffd-demo --size 64",
    )
    p.add_argument("outdir", metavar="OUTDIR", nargs="?", default="birffd-demo",
                   help="output directory (default ./birffd-demo; created if needed)")
    p.add_argument("--size", type=int, default=128, metavar="N",
                   help="phantom size N^3 (default 128)")
    _add_backend(p)
    _add_quiet(p)
    p.set_defaults(func=cmd_demo)


def _add_batch(sub) -> None:
    p = sub.add_parser(
        "batch", formatter_class=_RAW,
        help="run the warp jobs listed in a jobs file",
        description="Run the warp jobs (and keyframed animation) of a JSON or TOML jobs "
                    "file; relative\npaths are relative to the file, outputs must stay in its "
                    "directory, and jobs whose\noutputs are up to date are skipped. Exit "
                    "status 1 if any job failed, 2 for a bad\njobs file.",
        epilog="example jobs.toml:\n"
               "  [[jobs]]\n"
               "  input = \"head.nii.gz\"\n"
               "  lattice = \"figure2\"\n"
               "  output = \"out/head_fig2.nii.gz\"\n"
               "  jacobian = \"out/head_fig2_jac.nii.gz\"\n\n"
               "examples:\n  birffd batch jobs.toml\n  birffd batch jobs.json --quiet "
               "--device 0:0",
    )
    p.add_argument("jobs", metavar="JOBS", help="jobs file")
    p.add_argument("--device", metavar="D", help="OpenCL device (see `birffd devices`)")
    p.add_argument("--allow-outside", action="store_true",
                   help="allow outputs outside the jobs file's directory")
    _add_quiet(p)
    p.set_defaults(func=cmd_batch)


def cmd_bench(args) -> int:
    from ..bench.bench import bench_main

    return bench_main(args)


def _add_bench(sub) -> None:
    from ..bench.bench import add_bench_arguments

    p = sub.add_parser(
        "bench", formatter_class=_RAW,
        help="benchmark the kernels against numpy, scipy, Newton inversion and VTK",
        description="Warp throughput of every method side by side, on the same data and the "
                    "same output\ngrid: OpenCL (kernel only, end to end, row and voxel "
                    "variants), the numpy reference,\nnumpy + scipy map_coordinates, per-voxel "
                    "Newton inversion, VTK's inverted grid\ntransform, and the copy floor.",
        epilog="examples:\n  birffd bench --sizes 128,256 --orders 1 --dtypes float32\n"
               "  birffd bench --json bench.json --plot bench.png",
    )
    add_bench_arguments(p)
    p.set_defaults(func=cmd_bench)


# --------------------------------------------------------------------------------------------
# export-field


def cmd_export_field(args) -> int:
    from ..io.field import displacement_field, write_displacement_field
    from ..io.volume_io import read_volume, refuse_overwrite

    if not args.output.lower().endswith((".nii", ".nii.gz")):
        raise UserError(f"{args.output}: a displacement field is written as NIfTI "
                        "(.nii or .nii.gz)")
    _check_output_path(args.output)
    refuse_overwrite(args.output, args.like, *([args.input] if args.input else []),
                     *_lattice_inputs(args.lattice))
    ffd = _resolve_lattice(args.lattice)
    ref = read_volume(args.like)
    box = read_volume(args.input) if args.input else ref
    try:
        field = displacement_field(ffd, ref, input=box)
    except (TypeError, ValueError) as exc:
        raise UserError(str(exc)) from None
    write_displacement_field(args.output, field, dtype=args.dtype)
    if not _quiet(args):
        print(f"{args.output}: displacement field {'x'.join(map(str, ref.shape))} (z,y,x) x 3 "
              f"{args.dtype}, NIfTI intent 1006 (ITK reads it as LPS)")
    return 0


def _add_export_field(sub) -> None:
    p = sub.add_parser(
        "export-field", formatter_class=_RAW,
        help="write the deformation as an ITK displacement field (NIfTI)",
        description="Write, at every voxel centre X of REF's grid, the displacement "
                    "D^-1(X) - X to the input\npoint `birffd warp IN OUT --lattice LATTICE "
                    "--like REF` samples there, as NIfTI\n(intent 1006, 5D x,y,z,1,3, REF's "
                    "affine). ITK/SimpleITK read it as a displacement\nfield in LPS; "
                    "sitk.Resample(IN, REF, sitk.DisplacementFieldTransform(field), ...)\n"
                    "then reproduces the warp. Outside the deformed region the field sends "
                    "the point\nfar away, so ITK writes its default value there. The write "
                    "is atomic; OUT may not\nbe an input.",
        epilog="examples:\n"
               "  birffd export-field figure2 --like head.nii.gz field.nii.gz\n"
               "  birffd export-field net.json --like ref.nii.gz --input head.nii.gz "
               "field.nii.gz",
    )
    p.add_argument("lattice", metavar="LATTICE",
                   help="lattice JSON file or a bundled example (figure2, figure3)")
    p.add_argument("output", metavar="OUT", help="the field, .nii or .nii.gz")
    p.add_argument("--like", required=True, metavar="REF",
                   help="volume whose grid (shape, spacing, origin, direction) the field is on")
    p.add_argument("--input", metavar="IN",
                   help="volume to be warped: a net without a rest box rests on its world "
                        "box (default REF)")
    p.add_argument("--dtype", choices=("float64", "float32"), default="float64",
                   help="stored component type (default float64)")
    _add_quiet(p)
    p.set_defaults(func=cmd_export_field)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="birffd",
        description="Birational free-form deformations of 3D volumes (closed-form inverse, "
                    "OpenCL on PoCL).",
        formatter_class=_RAW,
        epilog="examples:\n  birffd demo                 phantom through the paper's nets\n"
               "  birffd solve figure2        weights and closed-form inverse of a net\n"
               "  birffd warp in.nii.gz out.nii.gz --lattice figure2\n"
               "run `birffd COMMAND --help` for a command's options",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    parser.add_argument("-q", "--quiet", dest="global_quiet", action="store_true",
                        help="no progress bars or summary lines in any command")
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
    for add in (_add_warp, _add_info, _add_render, _add_devices, _add_demo, _add_batch,
                _add_bench, _add_export_field):
        add(sub)
    return parser


def _version() -> str:
    from .. import __version__

    return __version__


def _error_message(exc: BaseException) -> str | None:
    """The one-line message for a user-fixable error, or None for an internal one."""
    from ..core.lattice import LatticeFileError
    from ..core.solver import NotBirationalError
    from ..engine.opencl import OpenCLUnavailableError
    from ..io.volume_io import VolumeFileError

    if isinstance(exc, UserError | LatticeFileError | NotBirationalError | VolumeFileError):
        return str(exc)
    if isinstance(exc, OpenCLUnavailableError):
        msg = str(exc).replace("use backend='numpy' as a fallback", "").replace(
            "or use backend='numpy'", "").rstrip("; ")
        return f"{msg}; --backend numpy is the fallback"
    if "pyopencl" in sys.modules:
        import pyopencl as cl

        if isinstance(exc, cl.Error):
            return f"OpenCL error: {exc}; --backend numpy is the fallback"
    if isinstance(exc, MemoryError):
        return f"out of memory ({exc or 'allocation failed'})"
    if isinstance(exc, OSError):
        where = f"{exc.filename}: " if exc.filename else ""
        return f"{where}{exc.strerror or exc}"
    return None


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
        message = _error_message(exc)
        if message is None:
            raise
        print(f"birffd {args.command}: error: {_one_line(message)}", file=sys.stderr)
        return EXIT_USER_ERROR


if __name__ == "__main__":
    sys.exit(main())
