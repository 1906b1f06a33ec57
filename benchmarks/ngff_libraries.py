"""ome-zarr against ngff-zarr for OME-Zarr (NGFF 0.4) I/O: the measurement behind the
choice of ome-zarr (docs/microscopy.md).

    python benchmarks/ngff_libraries.py            # 128^3 float32, best of 5
    python benchmarks/ngff_libraries.py --size 64 --repeat 3

Times an NGFF 0.4 write of one level and of a 3-level pyramid (2x in z, y, x) and a read
of level 0 back, each library with its own writer and reader, plus the import time (in a
fresh interpreter) and the installed size of what each adds to birffd_cl's other dependencies.
"""

from __future__ import annotations

import argparse
import importlib.metadata as md
import json
import re
import shutil
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np


def closure(name: str, seen: set | None = None) -> set:
    """Installed distributions `name` needs (extras left out)."""
    seen = set() if seen is None else seen
    key = name.lower().replace("_", "-")
    if key in seen:
        return seen
    try:
        dist = md.distribution(name)
    except md.PackageNotFoundError:
        return seen
    seen.add(key)
    for req in dist.requires or []:
        if "extra ==" not in req:
            closure(re.split(r"[ <>=!;\[~(]", req, maxsplit=1)[0], seen)
    return seen


def installed_mib(names) -> float:
    total = 0
    for name in names:
        for f in md.distribution(name).files or []:
            p = Path(f.locate())
            if p.is_file():
                total += p.stat().st_size
    return total / 2**20


def import_seconds(module: str) -> float:
    code = f"import time; t = time.perf_counter(); import {module}; print(time.perf_counter() - t)"
    return float(subprocess.check_output([sys.executable, "-c", code], text=True).split()[-1])


def best(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args(argv)
    warnings.simplefilter("ignore")
    import logging

    import ngff_zarr
    import zarr
    from ome_zarr.format import FormatV04
    from ome_zarr.io import parse_url
    from ome_zarr.reader import Reader
    from ome_zarr.writer import write_image

    logging.getLogger("ome_zarr").setLevel(logging.ERROR)
    data = np.random.default_rng(0).random((args.size,) * 3, dtype=np.float32)
    tmp = Path(tempfile.mkdtemp())
    scale = {"z": 1.5, "y": 0.25, "x": 0.25}
    units = dict.fromkeys("zyx", "micrometer")

    def ome_write(levels):
        shutil.rmtree(tmp / "a.zarr", ignore_errors=True)
        group = zarr.open_group(str(tmp / "a.zarr"), mode="w", zarr_format=2)
        factors = [dict.fromkeys("zyx", 2**k) for k in range(1, levels)]
        write_image(
            data,
            group,
            axes=["z", "y", "x"],
            fmt=FormatV04(),
            scale=scale,
            axes_units=units,
            scale_factors=factors,
        )

    def ome_read():
        node = next(iter(Reader(parse_url(str(tmp / "a.zarr")))()))
        return np.asarray(node.data[0])

    def ngff_write(levels):
        img = ngff_zarr.to_ngff_image(data, dims=["z", "y", "x"], scale=scale, axes_units=units)
        ms = ngff_zarr.to_multiscales(img, scale_factors=[2**k for k in range(1, levels)])
        ngff_zarr.to_ngff_zarr(tmp / "b.zarr", ms, version="0.4")

    def ngff_read():
        return np.asarray(ngff_zarr.from_ngff_zarr(tmp / "b.zarr").images[0].data)

    base: set = set()  # what birffd_cl needs anyway (its core deps, and dask)
    for req in md.distribution("birffd_cl").requires or []:
        dep = re.split(r"[ <>=!;\[~(]", req, maxsplit=1)[0]
        if "extra ==" not in req and dep not in ("ome-zarr", "ngff-zarr"):
            closure(dep, base)
    closure("dask", base)
    report = {"size": args.size, "repeat": args.repeat}
    for name, module, write, read in (
        ("ome-zarr", "ome_zarr.writer", ome_write, ome_read),
        ("ngff-zarr", "ngff_zarr", ngff_write, ngff_read),
    ):
        extra = sorted(closure(name) - base)
        row = {
            "write_1_level_s": best(lambda w=write: w(1), args.repeat),
            "write_3_levels_s": best(lambda w=write: w(3), args.repeat),
            "read_level0_s": best(read, args.repeat),
            "import_s": import_seconds(module),
            "extra_packages": len(extra),
            "extra_installed_mib": round(installed_mib(extra), 1),
        }
        assert np.array_equal(read(), data)
        report[name] = row
    shutil.rmtree(tmp, ignore_errors=True)
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
