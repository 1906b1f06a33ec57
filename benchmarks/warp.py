"""Engine throughput (issue 3's benchmark): a 128^3, 256^3 and 384^3 float32 volume warped
through the paper's Figure 2 and Figure 3 nets onto a 256^3 grid over the net's bounds,
trilinear: OpenCL (kernel only and end to end, row and voxel variants), the numpy
reference, numpy closed-form coordinates + scipy.ndimage.map_coordinates, and the plain
OpenCL copy kernel (memory-traffic floor), all measured in one run.

    python benchmarks/warp.py [--sizes 128,256,384] [--repeats 5] [--json out.json]

The full comparison with Newton and VTK is `birffd bench` (benchmarks/bench_all.py).
"""

from __future__ import annotations

import argparse
import sys

from birffd_cl.bench import run_bench


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="128,256,384", help="input edge sizes")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--json", help="write the results here")
    parser.add_argument("--plot", help="write a throughput plot (PNG) here")
    args = parser.parse_args(argv)
    run_bench(
        args.sizes,
        orders=[1],
        dtypes=["float32"],
        repeats=args.repeats,
        output_size=256,
        methods="opencl,numpy,scipy,copy",
        json_path=args.json,
        plot_path=args.plot,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
