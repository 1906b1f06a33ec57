"""birffd_cl: birational free-form deformations of 3D volumes.

The host side solves the weights that make a rational trilinear map birational
(González-Mazón & Busé 2023) and builds its closed-form inverse; OpenCL kernels
on PoCL apply it per voxel.
"""

from .chain import Chain, compose
from .field import displacement_field, write_displacement_field
from .grid import Grid, output_grid
from .lattice import BoxLattice, LatticeFileError, fit_to_box, load_lattice, save_lattice
from .solver import (
    DEFAULT_TOL,
    BirationalFFD,
    NotBirationalError,
    from_apex,
    from_planes,
    snap,
    solve,
)
from .volume import Volume
from .volume_io import VolumeFileError, read_volume, write_volume
from .warp import (
    PARAM_ERROR_BOUND,
    WarpStats,
    jacobian_map,
    jacobian_volume,
    warp,
    warp_volume,
)

__all__ = [
    "DEFAULT_TOL",
    "PARAM_ERROR_BOUND",
    "BirationalFFD",
    "BoxLattice",
    "Chain",
    "Grid",
    "LatticeFileError",
    "NotBirationalError",
    "Volume",
    "VolumeFileError",
    "WarpStats",
    "jacobian_map",
    "jacobian_volume",
    "read_volume",
    "warp",
    "warp_volume",
    "write_volume",
    "compose",
    "displacement_field",
    "fit_to_box",
    "from_apex",
    "from_planes",
    "output_grid",
    "write_displacement_field",
    "load_lattice",
    "save_lattice",
    "snap",
    "solve",
]
__version__ = "0.1.0"
