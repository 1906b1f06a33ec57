"""birffd_cl: birational free-form deformations of 3D volumes.

The host side solves the weights that make a rational trilinear map birational
(González-Mazón & Busé 2023) and builds its closed-form inverse; OpenCL kernels
on PoCL apply it per voxel. Layers: `core` (maths, nets, grids), `engine` (OpenCL,
kernels' launchers, warps, the numpy reference), `io` (volumes and file formats),
`bench` (the benchmark), `apps` (command line, batch, demo, renders, Dask).
"""

import importlib
import importlib.abc
import importlib.util
import sys

from .core.camera import Camera
from .core.cells import BirationalLattice, column_lattice, plane_lattice, solve_lattice
from .core.chain import Chain, compose
from .core.grid import Grid, output_grid
from .core.lattice import BoxLattice, LatticeFileError, fit_to_box, load_lattice, save_lattice
from .core.nets import from_apex, from_planes, snap
from .core.solver import DEFAULT_TOL, BirationalFFD, NotBirationalError, solve
from .core.transfer import Transfer
from .engine.overlay import draw_net
from .engine.raycast import RenderStats, raycast
from .engine.warp import (
    PARAM_ERROR_BOUND,
    WarpStats,
    jacobian_map,
    jacobian_volume,
    warp,
    warp_volume,
)
from .io.field import displacement_field, write_displacement_field
from .io.volume import Volume
from .io.volume_io import VolumeFileError, read_volume, write_volume

__all__ = [
    "DEFAULT_TOL",
    "PARAM_ERROR_BOUND",
    "BirationalFFD",
    "BirationalLattice",
    "BoxLattice",
    "Camera",
    "Chain",
    "Grid",
    "LatticeFileError",
    "NotBirationalError",
    "RenderStats",
    "Transfer",
    "Volume",
    "VolumeFileError",
    "WarpStats",
    "jacobian_map",
    "jacobian_volume",
    "raycast",
    "read_volume",
    "warp",
    "warp_volume",
    "write_volume",
    "column_lattice",
    "compose",
    "displacement_field",
    "draw_net",
    "fit_to_box",
    "from_apex",
    "from_planes",
    "output_grid",
    "plane_lattice",
    "write_displacement_field",
    "load_lattice",
    "save_lattice",
    "snap",
    "solve",
    "solve_lattice",
]
__version__ = "0.1.0"

_MOVED = {
    "geometry": "core",
    "solver": "core",
    "closed_form": "core",
    "chain": "core",
    "lattice": "core",
    "keyframes": "core",
    "grid": "core",
    "opencl": "engine",
    "launch": "engine",
    "warp": "engine",
    "warpmap": "engine",
    "reference": "engine",
    "pool": "engine",
    "memory": "engine",
    "points": "engine",
    "volume": "io",
    "volume_io": "io",
    "atomic": "io",
    "field": "io",
    "newton": "bench",
    "cli": "apps",
    "batch": "apps",
    "demo": "apps",
    "phantom": "apps",
    "render": "apps",
    "distributed": "apps",
}
"""Modules of the flat layout before the layers, still importable under their old names."""


class _MovedModule(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """`import birffd_cl.warp` (an old path) gives the module `birffd_cl.engine.warp`."""

    def find_spec(self, name, path=None, target=None):
        head, _, tail = name.partition(".")
        if head == __name__ and tail in _MOVED:
            return importlib.util.spec_from_loader(name, self)
        return None

    def create_module(self, spec):
        tail = spec.name.partition(".")[2]
        return importlib.import_module(f"{__name__}.{_MOVED[tail]}.{tail}")

    def exec_module(self, module) -> None:
        pass


sys.meta_path.append(_MovedModule())
# `warp` is also the top-level function: its old module path is bound here, so that a later
# `import birffd_cl.warp` finds it loaded and leaves the function in place.
sys.modules[f"{__name__}.warp"] = sys.modules[f"{__name__}.engine.warp"]


def __getattr__(name: str):
    """`birffd_cl.warp_dask` without importing Dask until it is used; old module paths
    (`birffd_cl.lattice`) as attributes."""
    if name in ("warp_dask", "warp_zarr"):
        from .apps import distributed

        return getattr(distributed, name)
    if name in _MOVED:
        return importlib.import_module(f"{__name__}.{_MOVED[name]}.{name}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
