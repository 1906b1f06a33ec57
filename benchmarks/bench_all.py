"""Every warp method side by side in one run (the same as `birffd bench`).

    python benchmarks/bench_all.py                          # 128^3, 256^3, 384^3
    python benchmarks/bench_all.py --sizes 128 --orders 1 --dtypes float32 --json out.json
    python benchmarks/bench_all.py --quick --plot quick.png  # smoke test, tiny sizes

Options and method: `birffd_cl.bench` (`suite.py`; run with --help).
"""

from __future__ import annotations

import sys

from birffd_cl.bench import main

if __name__ == "__main__":
    sys.exit(main())
