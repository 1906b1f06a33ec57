"""Voxel grids in world space and the default output grid.

Arrays are `(z, y, x[, c])`; `shape` here is that `(nz, ny, nx)`. `spacing` and
`origin` are in world order `(x, y, z)`; `origin` is the centre of voxel `[0, 0, 0]`
and `direction` is the 3x3 matrix whose columns are the world directions of the x, y
and z index axes (ITK's convention): world = origin + direction @ (spacing * index).
A grid's box runs edge to edge, index `-1/2 … n - 1/2` on every axis.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike

from .hints import Deformation, Shape, Vec3

if TYPE_CHECKING:
    from ..io.volume import Volume

DIRECTION_TOL = 1e-6
"""Largest deviation of `directionᵀ direction` from the identity accepted as orthonormal."""


def _triple(value, name: str, positive: bool = False) -> np.ndarray:
    arr = np.broadcast_to(np.asarray(value, dtype=float), (3,)).copy()
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {value!r}")
    if positive and np.any(arr <= 0):
        raise ValueError(f"{name} must be positive, got {value!r}")
    return arr


def as_direction(value, name: str = "direction") -> np.ndarray:
    """A checked orthonormal 3x3 direction matrix (columns: world directions of x, y, z)."""
    d = np.eye(3) if value is None else np.asarray(value, dtype=float)
    if d.shape != (3, 3) or not np.all(np.isfinite(d)):
        raise ValueError(f"{name} must be a finite 3x3 matrix, got {np.shape(value)}")
    err = float(np.abs(d.T @ d - np.eye(3)).max())
    if err > DIRECTION_TOL:
        raise ValueError(
            f"{name} must be orthonormal (columns of unit length, at right "
            f"angles); |DᵀD - I| is {err:.3g}, over {DIRECTION_TOL:g}"
        )
    return d


@dataclass(frozen=True, eq=False)
class Grid:
    """A voxel grid: `shape` `(nz, ny, nx)`, `spacing`/`origin` `(x, y, z)`, `direction`."""

    shape: tuple[int, int, int]
    spacing: tuple[float, float, float] = (1.0, 1.0, 1.0)
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    direction: np.ndarray = field(default_factory=lambda: np.eye(3))

    def __post_init__(self):
        shape = tuple(int(n) for n in self.shape)
        if len(shape) != 3 or min(shape) < 1:
            raise ValueError(f"grid shape must be 3 positive sizes (z, y, x), got {self.shape}")
        object.__setattr__(self, "shape", shape)
        object.__setattr__(self, "spacing", tuple(_triple(self.spacing, "spacing", True)))
        object.__setattr__(self, "origin", tuple(_triple(self.origin, "origin")))
        direction = as_direction(self.direction).copy()
        direction.flags.writeable = False
        object.__setattr__(self, "direction", direction)

    @classmethod
    def of(cls, obj: Grid | Volume) -> Grid:
        """The grid of a `Grid` or a `Volume` (shape, spacing, origin and direction)."""
        if isinstance(obj, Grid):
            return obj
        return cls(obj.shape, obj.spacing, obj.origin, obj.direction)

    def __eq__(self, other) -> bool:
        return (
            isinstance(other, Grid)
            and self.shape == other.shape
            and self.spacing == other.spacing
            and self.origin == other.origin
            and bool(np.array_equal(self.direction, other.direction))
        )

    def __hash__(self) -> int:
        return hash((self.shape, self.spacing, self.origin, self.direction.tobytes()))

    @property
    def size_xyz(self) -> np.ndarray:
        """Voxel counts in world order `(nx, ny, nz)`."""
        return np.array(self.shape[::-1], dtype=float)

    @property
    def is_axis_aligned(self) -> bool:
        return bool(np.allclose(self.direction, np.eye(3), atol=1e-9))

    def box(self) -> tuple[np.ndarray, np.ndarray]:
        """Box `(lo, hi)` covered by the voxels, edge to edge, along the grid's own axes
        (world coordinates for an axis-aligned grid; see `world_box` otherwise)."""
        sp, org = np.asarray(self.spacing), np.asarray(self.origin)
        return org - sp / 2, org + (self.size_xyz - 0.5) * sp

    def corners(self) -> np.ndarray:
        """World positions `(8, 3)` of the box corners (index -1/2 and n - 1/2)."""
        n = self.size_xyz
        idx = np.array(
            [
                [n[a] - 0.5 if c[a] else -0.5 for a in range(3)]
                for c in itertools.product((0, 1), repeat=3)
            ]
        )
        return idx @ self.affine()[:3, :3].T + np.asarray(self.origin)

    def world_box(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned world bounding box `(lo, hi)` of the grid's box (its 8 corners)."""
        c = self.corners()
        return c.min(axis=0), c.max(axis=0)

    def affine(self) -> np.ndarray:
        """4x4 `A` with `(x, y, z, 1) = A @ (ix, iy, iz, 1)` (nibabel's / ITK's order)."""
        a = np.eye(4)
        a[:3, :3] = self.direction * np.asarray(self.spacing)[None, :]
        a[:3, 3] = self.origin
        return a

    def index_to_world(self) -> np.ndarray:
        """4x4 `H` with `(1, x, y, z) = H @ (1, ix, iy, iz)` (the planes' order)."""
        h = np.eye(4)
        h[1:, 0] = self.origin
        h[1:, 1:] = self.direction * np.asarray(self.spacing)[None, :]
        return h

    def world_to_index(self) -> np.ndarray:
        """Inverse of `index_to_world`: `(1, i) = W @ (1, x)`."""
        w = np.eye(4)
        rot = self.direction.T / np.asarray(self.spacing)[:, None]
        w[1:, 1:] = rot
        w[1:, 0] = -rot @ np.asarray(self.origin)
        return w

    def world_points(self, z_range: tuple[int, int] | None = None) -> np.ndarray:
        """World coordinates of voxel centres `(nz', ny, nx, 3)` for slices `z_range`."""
        z0, z1 = z_range or (0, self.shape[0])
        iz, iy, ix = np.meshgrid(
            np.arange(z0, z1), np.arange(self.shape[1]), np.arange(self.shape[2]), indexing="ij"
        )
        idx = np.stack([ix, iy, iz], axis=-1).astype(float)
        return np.asarray(self.origin) + (idx * np.asarray(self.spacing)) @ self.direction.T

    def slab(self, z0: int, z1: int) -> Grid:
        """The sub-grid of output slices `z0:z1`."""
        org = np.asarray(self.origin) + self.direction[:, 2] * (z0 * self.spacing[2])
        return Grid(
            (z1 - z0, self.shape[1], self.shape[2]), self.spacing, tuple(org), self.direction
        )

    @classmethod
    def covering(
        cls, lo: ArrayLike, hi: ArrayLike, spacing: Vec3, direction: ArrayLike | None = None
    ) -> Grid:
        """Grid at `spacing` whose box covers `[lo, hi]`, centred on it; `lo`, `hi` are
        along the grid's own axes (the frame `directionᵀ world`)."""
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        spacing = _triple(spacing, "spacing", True)
        direction = as_direction(direction)
        n = np.maximum(1, np.ceil((hi - lo) / spacing - 1e-9)).astype(int)
        centre = direction @ ((lo + hi) / 2)
        origin = centre - direction @ ((n - 1) / 2 * spacing)
        return cls(tuple(int(v) for v in n[::-1]), tuple(spacing), tuple(origin), direction)


def output_grid(
    deformation: Deformation,
    input_grid: Grid,
    *,
    output_shape: Shape | None = None,
    output_spacing: Vec3 | None = None,
    output_origin: Vec3 | None = None,
    output_direction: ArrayLike | None = None,
    like: Grid | Volume | None = None,
) -> Grid:
    """The output grid.

    `like` (a `Grid` or `Volume`) is taken whole: shape, spacing, origin and direction.
    Otherwise the grid's axes follow `output_direction` (default: the input's direction)
    and its box covers the deformed region (`deformation.bounds(direction)`, the box of
    the deformed region along those axes) at the input spacing, or at `output_shape` /
    `output_spacing`, centred on it unless `output_origin` is given.
    """
    if like is not None:
        if any(
            v is not None for v in (output_shape, output_spacing, output_origin, output_direction)
        ):
            raise ValueError(
                "give either like= or output_shape/output_spacing/output_origin/output_direction"
            )
        return Grid.of(like)
    direction = (
        input_grid.direction
        if output_direction is None
        else as_direction(output_direction, "output_direction")
    )
    lo, hi = deformation.bounds(direction)
    if output_shape is not None:
        shape = tuple(int(n) for n in output_shape)
        if len(shape) != 3 or min(shape) < 1:
            raise ValueError(f"output_shape must be 3 positive sizes (z, y, x), got {output_shape}")
        n = np.array(shape[::-1], float)
        if output_spacing is None:
            spacing = (hi - lo) / n
            spacing = np.where(spacing > 0, spacing, np.asarray(input_grid.spacing))
        else:
            spacing = _triple(output_spacing, "output_spacing", True)
        if output_origin is None:
            origin = direction @ ((lo + hi) / 2 - (n - 1) / 2 * spacing)
        else:
            origin = _triple(output_origin, "output_origin")
        return Grid(shape, tuple(spacing), tuple(origin), direction)
    spacing = input_grid.spacing if output_spacing is None else output_spacing
    grid = Grid.covering(lo, hi, spacing, direction)
    if output_origin is not None:
        grid = Grid(
            grid.shape, grid.spacing, tuple(_triple(output_origin, "output_origin")), direction
        )
    return grid
