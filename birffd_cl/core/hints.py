"""Type aliases of the public API's hints: points, boxes, vectors, shapes, deformations.

Hints only: every function still takes what numpy can read (`np.asarray`)."""

from __future__ import annotations

from typing import TYPE_CHECKING, TypeAlias

from numpy.typing import ArrayLike

Points: TypeAlias = ArrayLike
"""Points `(n, 3)` (world `(x, y, z)` or parameters `(s, t, u)`), anything numpy reads."""
Box: TypeAlias = tuple[ArrayLike, ArrayLike]
"""An axis-aligned box `(lo, hi)`, each `(x, y, z)`."""
Vec3: TypeAlias = float | tuple[float, float, float] | ArrayLike
"""One number for all three axes, or `(x, y, z)`."""
Shape: TypeAlias = tuple[int, int, int]
"""Voxel counts `(z, y, x)`."""
Deformation: TypeAlias = "BirationalFFD | BirationalLattice | Chain"
"""What every warp takes: one map, a lattice of cells, or a chain from `compose` (lattice
files in box units resolve to one on the input's box)."""
Size: TypeAlias = tuple[int, int]
"""An image size `(width, height)` in pixels."""
Range: TypeAlias = tuple[float, float]
"""A value range `(lo, hi)`, or a window `(centre, width)`."""
Colour: TypeAlias = tuple[float, ...] | ArrayLike
"""An RGB or RGBA colour, components in [0, 1]."""
DeviceLike: TypeAlias = "str | pyopencl.Device"
"""An OpenCL device: a `pyopencl.Device`, a `"platform:device"` index or a name substring."""

if TYPE_CHECKING:
    import pyopencl

    from .cells import BirationalLattice
    from .chain import Chain
    from .solver import BirationalFFD
