"""birffd_cl: birational free-form deformations of 3D volumes.

The host side solves the weights that make a rational trilinear map birational
(González-Mazón & Busé 2023) and builds its closed-form inverse; OpenCL kernels
on PoCL apply it per voxel.
"""

from .lattice import LatticeFileError, load_lattice, save_lattice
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

__all__ = [
    "DEFAULT_TOL",
    "BirationalFFD",
    "LatticeFileError",
    "NotBirationalError",
    "Volume",
    "from_apex",
    "from_planes",
    "load_lattice",
    "save_lattice",
    "snap",
    "solve",
]
__version__ = "0.1.0"
