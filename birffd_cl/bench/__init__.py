"""`birffd bench`: birffd_cl's warp against numpy, scipy, Newton inversion and VTK.

The modules, one job each: `measure` (environment record, memory probe, timing loop),
`runs` (cases and their `WarpSpec`, birffd_cl's methods, the memory floors, the
work-group sweep), `newton` (per-voxel Newton inversion), `baselines` (scipy, Newton and
VTK runs, VTK's calibration), `lattices` (4x4x4 plane and column lattices against the
single-cell map and numpy + scipy), `report` (rows, ratios, tables, JSON), `plot`
(`plot_results`) and `suite` (`run_bench` and the command line). The public names are
re-exported here: `from birffd_cl.bench import run_bench, bench_main, ...`.
"""

from .baselines import (
    NEWTON_MAX_ITER,
    VtkConfig,
    run_newton,
    run_scipy,
    run_vtk,
    sample_at_params,
    scipy_baseline,
    vtk_calibrate,
    vtk_candidates,
    vtk_grid_transform,
    vtk_map_points,
    vtk_reslice,
)
from .lattices import (
    build_lattices,
    bumped_column_lattice,
    lattice_scipy_baseline,
    run_lattice_scipy,
    tilted_plane_lattice,
)
from .measure import (
    DEFAULT_LOCAL,
    MAX_REPEATS,
    MIN_TIMED_SECONDS,
    SLOW_SECONDS,
    MemoryProbe,
    Timing,
    environment,
    timed,
)
from .newton import newton_inverse
from .plot import plot_results
from .report import FLAT_RATIO
from .runs import (
    OFF_THRESHOLD,
    SWEEP_LOCAL,
    WARMUP_EDGE,
    Case,
    copy_kernel,
    face_band,
    grid_params,
    image_error,
    kernel_launcher,
    memcpy,
    run_numpy_reference,
    run_opencl,
    workgroup_sweep,
)
from .suite import (
    DEFAULT_DTYPES,
    DEFAULT_ORDERS,
    DEFAULT_SIZES,
    METHODS,
    NETS,
    QUICK_SIZES,
    SLOW_MAX_SECONDS,
    add_bench_arguments,
    bench_main,
    main,
    run_bench,
)

__all__ = [
    "DEFAULT_DTYPES",
    "DEFAULT_LOCAL",
    "DEFAULT_ORDERS",
    "DEFAULT_SIZES",
    "FLAT_RATIO",
    "MAX_REPEATS",
    "METHODS",
    "MIN_TIMED_SECONDS",
    "NETS",
    "NEWTON_MAX_ITER",
    "OFF_THRESHOLD",
    "QUICK_SIZES",
    "SLOW_MAX_SECONDS",
    "SLOW_SECONDS",
    "SWEEP_LOCAL",
    "WARMUP_EDGE",
    "Case",
    "MemoryProbe",
    "Timing",
    "VtkConfig",
    "add_bench_arguments",
    "bench_main",
    "build_lattices",
    "bumped_column_lattice",
    "copy_kernel",
    "environment",
    "face_band",
    "grid_params",
    "image_error",
    "kernel_launcher",
    "lattice_scipy_baseline",
    "main",
    "memcpy",
    "newton_inverse",
    "plot_results",
    "run_bench",
    "run_lattice_scipy",
    "run_newton",
    "run_numpy_reference",
    "run_opencl",
    "run_scipy",
    "run_vtk",
    "sample_at_params",
    "scipy_baseline",
    "tilted_plane_lattice",
    "timed",
    "vtk_calibrate",
    "vtk_candidates",
    "vtk_grid_transform",
    "vtk_map_points",
    "vtk_reslice",
    "workgroup_sweep",
]
