"""Markdown tables for the README from a `birffd bench` / `benchmarks/warp.py` JSON file.

python benchmarks/readme_table.py bench.json [--orders 1] [--dtypes float32]
python benchmarks/readme_table.py bench.json --targets   # or --scaling, --limits
"""

from __future__ import annotations

import argparse
import json
import sys


def _fmt(v, digits=1):
    return "–" if v is None else f"{v:,.{digits}f}"


def _pocl_vars(env: dict) -> str:
    names = sorted(k for k in env.get("env", {}) if k.startswith("POCL_"))
    return ", ".join(f"`{k}`" for k in names) or "none"


def tables(doc: dict, orders=None, dtypes=None) -> str:
    env = doc["environment"]
    lines = []
    lines.append(
        f"{env.get('cpu', '?')}, {env.get('cores', '?')} cores; PoCL {env.get('pocl', '?')}, "
        f"LLVM {env.get('llvm', '?')}, {env.get('compute_units', '?')} compute units; "
        f"POCL_* variables set: {_pocl_vars(env)}; work-groups: row kernel "
        f"{env.get('work_group', {}).get('row', '?')}; voxel kernel "
        f"{env.get('work_group', {}).get('voxel', '?')}; best and median of "
        f"at least {doc.get('settings', {}).get('repeats', '?')} runs after a warm-up "
        "(`runs` column). "
        "Mvoxel/s of output voxels."
    )
    lines.append("")
    floors = {f["size"]: f for f in doc.get("floors", [])}
    header = (
        "| net | input | output | method | order | dtype | runs | best | median | "
        "× numpy ref | × Newton | × VTK | % copy | peak MiB (rss) |"
    )
    lines += [header, "|" + "---|" * 14]
    for r in doc["rows"]:
        if orders and r.get("order") not in orders and r["method"].startswith("opencl"):
            continue
        if dtypes and r.get("dtype") not in dtypes and r["method"].startswith("opencl"):
            continue
        out = r.get("output_edge", r["size"])
        lines.append(
            f"| {r['net']} | {r['size']}³ | {out}³ | {r['method']} | {r.get('order', '')} | "
            f"{r.get('dtype', '')} | {r.get('runs', '')} | {_fmt(r['best_mvox_s'])} | "
            f"{_fmt(r['median_mvox_s'])} | {_fmt(r.get('x_numpy'))} | "
            f"{_fmt(r.get('x_newton'))} | {_fmt(r.get('x_vtk'))} | "
            f"{_fmt(r.get('percent_of_copy'))} | {_fmt(r.get('rss_mib'), 0)} |"
        )
    if floors:
        lines.append("")
        lines.append("| size | copy kernel best (floor) | median | numpy memcpy best |")
        lines.append("|---|---|---|---|")
        for size, f in sorted(floors.items()):
            lines.append(
                f"| {size}³ | {_fmt(f['copy_kernel']['best_mvox_s'], 0)} | "
                f"{_fmt(f['copy_kernel']['median_mvox_s'], 0)} | "
                f"{_fmt(f['numpy_memcpy']['best_mvox_s'], 0)} |"
            )
    return "\n".join(lines)


def targets(doc: dict) -> str:
    """The issue's end-to-end targets (order 1, float32, best OpenCL variant) per net/size."""
    lines = [
        "| net | N (N³ in and out) | OpenCL end to end, Mvoxel/s | × Newton (≥ 300) | "
        "× VTK at equal accuracy (≥ 100) |",
        "|---|---|---|---|---|",
    ]

    def ratio(v, ok):
        return "not run" if v is None else f"{v:,.0f}× ({'met' if ok else 'NOT met'})"

    for t in doc.get("targets", []):
        lines.append(
            f"| {t['net']} | {t['size']} | {t['mvox_s']:,.0f} | "
            f"{ratio(t.get('x_newton'), t.get('newton_ok'))} | "
            f"{ratio(t.get('x_vtk'), t.get('vtk_ok'))} |"
        )
    return "\n".join(lines)


def scaling(doc: dict, methods=("opencl row end to end", "opencl row kernel only")) -> str:
    """ns per output voxel by size and the max/min ratio, for the chosen methods."""
    sizes = sorted({int(k) for s in doc.get("scaling", []) for k in s["ns_per_voxel"]})
    lines = [
        "| net | method | order | dtype | " + " | ".join(f"{n}³" for n in sizes) + " | max/min |",
        "|---|---|---|---|" + "---|" * (len(sizes) + 1),
    ]
    for s in doc.get("scaling", []):
        if s["method"] not in methods:
            continue
        per = [s["ns_per_voxel"].get(str(n)) for n in sizes]
        lines.append(
            f"| {s['net']} | {s['method']} | {s['order']} | {s['dtype']} | "
            + " | ".join(_fmt(v, 2) for v in per)
            + f" | {s['ratio']:.2f} |"
        )
    return "\n".join(lines)


def limits(doc: dict) -> str:
    """The machine-limit tables (`birffd bench --methods ...,limits,cores`): the locality
    floor, the prefilter's passes against their floors (event time), order 3 against
    order 1, the gather probe and the compute-unit scaling."""
    lines = [
        "| input | output | net | inside | input layout | end to end, median Mvoxel/s | "
        "× identity | kernel only × identity |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for rec in doc.get("locality", []):
        for name, v in rec["nets"].items():
            lines.append(
                f"| {rec['size']}³ | {rec['output_edge']}³ | {name} | {100 * v['inside']:.0f}% | "
                f"{v.get('input_layout', 'c')} | "
                f"{_fmt(v['e2e']['median_mvox_s'], 0)} | {v['e2e']['x_identity']:.2f} | "
                f"{v['kernel']['x_identity']:.2f} |"
            )
    lines += [
        "",
        "| size | net | chosen | C order × identity (cpu) | bricks × identity (cpu) | load |",
        "|---|---|---|---|---|---|",
    ]
    for rec in doc.get("layout_ab", []):
        for name, v in rec["nets"].items():
            lines.append(
                f"| {rec['size']}³ | {name} | {v['chosen']} | {v['c']['wall']:.2f} "
                f"({v['c']['cpu']:.2f}) | {v['bricks']['wall']:.2f} ({v['bricks']['cpu']:.2f}) "
                f"| {rec['load_before'][0]:.2f} |"
            )
    probe = [
        f"| {r['pattern']} | {r.get('brick', 1)}³ | {r['edge']}³ | "
        f"{_fmt(r['median_mvox_s'], 0)} | {_fmt(r['best_mvox_s'], 0)} | "
        f"{r['gathers_per_s'] / 1e9:.2f} | {r['x_identity']:.2f} |"
        for r in doc.get("gather_probe", [])
    ]
    cores = [
        f"| {rec['net']} | {rec['size']}³ | {order} | "
        + " → ".join(str(v) for v in rec["compute_units"].values())
        + f" | {s:.2f}× | {rec['load_before'][0]:.2f} |"
        for rec in doc.get("cu_scaling", [])
        for order, s in rec["speedup"].items()
    ]
    ratios = [
        f"| {rec['size']}³ | {rec['net']} | {name} | {v['x_order1']:.2f} | "
        f"{v['x_order1_cpu']:.2f} | {_fmt(v.get('x_order1_cached'), 2)} | "
        f"{_fmt(v['order3_mvox_s'], 0)} | "
        f"{rec['load_before'][0]:.2f}–{rec['load_after'][0]:.2f} |"
        for rec in doc.get("order_ratio", [])
        for name, v in rec["nets"].items()
    ]
    floors = []
    for rec in doc.get("prefilter_floors", []):
        ms, r = {k: v * 1e3 for k, v in rec["event_s"].items()}, rec["event_ratios"]
        floors.append(
            f"| {rec['size']}³ | {ms['z']:.1f} | {ms['z_floor']:.1f} | {ms['z_floor_back']:.1f} | "
            f"{ms['yx']:.1f} | {ms['yx_floor_0']:.1f} | {ms['yx_floor_1']:.1f} | "
            f"{ms['yx_floor_2']:.1f} | {r['x_floors']:.2f} ({rec['cpu_ratios']['x_floors']:.2f}) "
            f"| {rec['load_before'][0]:.2f} |"
        )
    for header, rows in (
        (
            "| size | z pass ms | floor: conversion | + anticausal round trip | yx pass ms | "
            "floor: conversion | + y round trip | + x transposes | passes ÷ floors (cpu) | "
            "load average |",
            floors,
        ),
        (
            "| size | case | net | order 3 ÷ order 1 | (cpu) | coefficients cached | "
            "order 3 Mvoxel/s | load average |",
            ratios,
        ),
        (
            "| gather probe pattern | brick | edge | median Mvoxel/s | best | "
            "best G gathers/s | × identity (median) |",
            probe,
        ),
        ("| net | size | order | compute units | speed-up | load average |", cores),
    ):
        if rows:
            lines += ["", header, "|" + "---|" * header.count(" |")] + rows
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("json")
    parser.add_argument("--orders", default="", help="only these OpenCL orders")
    parser.add_argument("--dtypes", default="", help="only these OpenCL dtypes")
    parser.add_argument(
        "--targets", action="store_true", help="the targets table (Newton, VTK) instead"
    )
    parser.add_argument(
        "--scaling", action="store_true", help="the cost-per-voxel table of the row kernel instead"
    )
    parser.add_argument(
        "--limits", action="store_true", help="the locality, gather-probe and core tables instead"
    )
    args = parser.parse_args(argv)
    with open(args.json) as fh:
        doc = json.load(fh)
    if args.limits:
        print(limits(doc))
        return 0
    if args.targets or args.scaling:
        print(targets(doc) if args.targets else scaling(doc))
        return 0
    orders = [int(o) for o in args.orders.split(",") if o]
    dtypes = [d for d in args.dtypes.split(",") if d]
    print(tables(doc, orders or None, dtypes or None))
    return 0


if __name__ == "__main__":
    sys.exit(main())
