"""A volume: a voxel array plus the geometry that places it in world space."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..core.units import canonical_unit


def _vec3(value, name: str) -> tuple[float, float, float]:
    arr = np.broadcast_to(np.asarray(value, dtype=float), (3,))
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return tuple(float(v) for v in arr)


@dataclass(frozen=True)
class Volume:
    """Voxel array `(z, y, x[, c])` with world geometry.

    `spacing` and `origin` are in world order `(x, y, z)`, like control points:
    `origin` is the world position of the centre of voxel `[0, 0, 0]`.
    `direction` is a 3x3 matrix whose columns are the world directions of the
    x, y and z index axes (identity for axis-aligned grids).
    `unit` is the length unit of spacing and origin (canonical spelling of
    `core.units`, e.g. ``"mm"``, ``"um"``), or None where the file does not say.
    """

    data: np.ndarray
    spacing: tuple[float, float, float] = (1.0, 1.0, 1.0)
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    direction: np.ndarray = field(default_factory=lambda: np.eye(3))
    metadata: dict = field(default_factory=dict)
    unit: str | None = None

    def __post_init__(self) -> None:
        data = np.asarray(self.data)
        if data.ndim not in (3, 4):
            raise ValueError(
                f"volume data must be (z, y, x) or (z, y, x, c), got shape {data.shape}"
            )
        object.__setattr__(self, "data", data)
        spacing = _vec3(self.spacing, "spacing")
        if min(spacing) <= 0:
            raise ValueError(f"spacing must be positive, got {spacing}")
        object.__setattr__(self, "spacing", spacing)
        object.__setattr__(self, "origin", _vec3(self.origin, "origin"))
        direction = np.asarray(self.direction, dtype=float).reshape(3, 3)
        object.__setattr__(self, "direction", direction)
        object.__setattr__(self, "unit", canonical_unit(self.unit))

    @property
    def shape(self) -> tuple[int, int, int]:
        """Spatial shape `(z, y, x)`."""
        return tuple(self.data.shape[:3])

    @property
    def channels(self) -> int:
        return 1 if self.data.ndim == 3 else self.data.shape[3]

    @property
    def affine(self) -> np.ndarray:
        """4x4 matrix mapping homogeneous index `(i_x, i_y, i_z, 1)` to world `(x, y, z, 1)`."""
        a = np.eye(4)
        a[:3, :3] = self.direction * np.asarray(self.spacing)[None, :]
        a[:3, 3] = self.origin
        return a

    @property
    def is_axis_aligned(self) -> bool:
        return bool(np.allclose(self.direction, np.eye(3), atol=1e-9))
