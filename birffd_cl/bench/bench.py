"""The benchmark's command-line entry under its earlier module name.

`birffd_cl.bench` is now a package of modules (see its docstring); this module keeps
`from birffd_cl.bench.bench import bench_main, add_bench_arguments, run_bench, main`
(`birffd_cl/apps/cli.py`) and `python -m birffd_cl.bench.bench` working.
"""

from __future__ import annotations

import sys

from .suite import add_bench_arguments, bench_main, main, run_bench

__all__ = ["add_bench_arguments", "bench_main", "main", "run_bench"]

if __name__ == "__main__":
    sys.exit(main())
