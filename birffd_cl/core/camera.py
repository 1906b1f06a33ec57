"""A camera in world space with VTK's names, and the pixel rays it casts.

`position` is the eye, `focal_point` the point looked at, `view_up` the direction shown
upwards (orthogonalised against the view direction), `view_angle` the vertical field of
view in degrees, `parallel_scale` half the image height in world units for
`parallel_projection`. Images are `(H, W)`, row 0 at the top: pixel `(i, j)`'s centre
lies at `(j + 1/2) / W` across and `(i + 1/2) / H` down the view. `pixel_aspect` is the
width of a pixel over its height (1: square pixels; `Camera.along` sets it for voxels that
are not square in the view plane).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from .grid import Grid
from .hints import Box, Size

AXES = ("x", "y", "z")


def _vec(value, name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be 3 finite numbers, got {value!r}")
    return arr


def as_bounds(bounds) -> tuple[np.ndarray, np.ndarray]:
    """`(lo, hi)` from `(lo, hi)` points, VTK's 6 numbers `(xmin, xmax, ymin, ymax, zmin,
    zmax)`, or a `Grid`/`Volume` (its world box)."""
    if hasattr(bounds, "shape") and hasattr(bounds, "spacing"):
        return Grid.of(bounds).world_box()
    flat = np.asarray(bounds, dtype=float)
    if flat.shape == (6,):
        lo, hi = flat[0::2], flat[1::2]
    elif flat.shape == (2, 3):
        lo, hi = flat
    else:
        raise ValueError(f"bounds must be (lo, hi) or 6 numbers, got shape {flat.shape}")
    if not (np.all(np.isfinite(flat)) and np.all(hi >= lo)):
        raise ValueError(f"bounds need finite lo <= hi, got lo={lo.tolist()}, hi={hi.tolist()}")
    return lo, hi


@dataclass(frozen=True, eq=False)
class Camera:
    """A pinhole or parallel camera (VTK's `vtkCamera` names)."""

    position: tuple[float, float, float]
    focal_point: tuple[float, float, float]
    view_up: tuple[float, float, float]
    view_angle: float = 30.0
    parallel_projection: bool = False
    parallel_scale: float | None = None
    pixel_aspect: float = 1.0
    size: tuple[int, int] | None = None
    """The image size `(W, H)` this camera was made for (`Camera.along`), or None."""

    def __post_init__(self):
        pos, foc = _vec(self.position, "position"), _vec(self.focal_point, "focal_point")
        up = _vec(self.view_up, "view_up")
        for name, value in (("position", pos), ("focal_point", foc), ("view_up", up)):
            object.__setattr__(self, name, tuple(float(v) for v in value))
        if not np.linalg.norm(foc - pos) > 0:
            raise ValueError("position and focal_point must differ")
        fwd = (foc - pos) / np.linalg.norm(foc - pos)
        if not np.linalg.norm(np.cross(fwd, up)) > 1e-9 * (np.linalg.norm(up) + 1e-300):
            raise ValueError(f"view_up {up.tolist()} is parallel to the view direction")
        if not 0.0 < float(self.view_angle) < 180.0:
            raise ValueError(f"view_angle must be in (0, 180) degrees, got {self.view_angle}")
        if self.parallel_scale is not None and not float(self.parallel_scale) > 0:
            raise ValueError(f"parallel_scale must be positive, got {self.parallel_scale}")
        if not float(self.pixel_aspect) > 0:
            raise ValueError(f"pixel_aspect must be positive, got {self.pixel_aspect}")

    @property
    def distance(self) -> float:
        return float(np.linalg.norm(np.subtract(self.focal_point, self.position)))

    def basis(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Unit `(forward, right, up)`: right = forward x view_up, up = right x forward."""
        fwd = np.subtract(self.focal_point, self.position)
        fwd = fwd / np.linalg.norm(fwd)
        right = np.cross(fwd, self.view_up)
        right /= np.linalg.norm(right)
        return fwd, right, np.cross(right, fwd)

    @property
    def half_height(self) -> float:
        """Half the image height: world units at the focal point (parallel; the default
        `parallel_scale` matches the perspective view there) or at unit distance."""
        if self.parallel_projection:
            if self.parallel_scale is not None:
                return float(self.parallel_scale)
            return self.distance * float(np.tan(np.radians(self.view_angle) / 2))
        return float(np.tan(np.radians(self.view_angle) / 2))

    def pixel_grid(
        self, size: Size | None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """World `(eye, p00, du, dv)`: pixel `(i, j)`'s point `p00 + j du + i dv` on the
        image plane (through `position` for parallel projection, at unit distance in front
        of the eye otherwise); parallel rays start there along `forward`, perspective rays
        start at `eye` through it."""
        w, h = check_size(size)
        fwd, right, up = self.basis()
        hh = self.half_height
        hw = hh * w / h * float(self.pixel_aspect)
        eye = np.asarray(self.position, dtype=float)
        centre = eye if self.parallel_projection else eye + fwd
        du = right * (2 * hw / w)
        dv = -up * (2 * hh / h)
        p00 = centre - right * hw + up * hh + du / 2 + dv / 2
        return eye, p00, du, dv

    def with_size(self, size: Size) -> Camera:
        return replace(self, size=check_size(size))

    @classmethod
    def orbit(
        cls,
        bounds: Box,
        azimuth: float = 0.0,
        elevation: float = 0.0,
        zoom: float = 1.0,
        *,
        view_angle: float = 30.0,
        parallel_projection: bool = False,
    ) -> Camera:
        """Look at the centre of `bounds` (see `as_bounds`) from `azimuth` degrees about +z
        (0: from -y, 90: from +x) and `elevation` degrees above the xy plane, far enough
        that the bounding sphere fills the view's height at `zoom` 1 (`zoom` 2: twice as
        large, VTK's `Zoom`). View up is +z (+y looking straight down or up)."""
        lo, hi = as_bounds(bounds)
        if not float(zoom) > 0:
            raise ValueError(f"zoom must be positive, got {zoom}")
        centre = (lo + hi) / 2
        radius = max(float(np.linalg.norm(hi - lo)) / 2, 1e-12)
        az, el = np.radians(float(azimuth)), np.radians(float(elevation))
        out = np.array([np.sin(az) * np.cos(el), -np.cos(az) * np.cos(el), np.sin(el)])
        half = np.radians(view_angle) / 2
        dist = radius / np.sin(half) / float(zoom)
        up = (0.0, 0.0, 1.0) if abs(np.cos(el)) > 1e-6 else (0.0, np.sign(np.sin(el)) * 1.0, 0)
        return cls(
            tuple(centre + dist * out),
            tuple(centre),
            up,
            view_angle,
            parallel_projection,
            radius / float(zoom) if parallel_projection else None,
        )

    @classmethod
    def along(cls, axis: str, grid: Grid) -> Camera:
        """Orthographic view along the grid's index `axis` ("x", "y" or "z") with pixel
        centres on its voxel centres: the image is the array projected along that axis,
        `(ny, nx)` for "z", `(nz, nx)` for "y", `(nz, ny)` for "x" (rows and columns in
        index order), so its MIP is `array.max(axis=...)`. Rays start one voxel before the
        grid, so samples at whole steps land on voxel centres. Sets `size`."""
        if axis not in AXES:
            raise ValueError(f"axis must be one of {AXES}, got {axis!r}")
        g = Grid.of(grid)
        n = g.size_xyz
        sp = np.asarray(g.spacing)
        a = AXES.index(axis)
        col, row = {0: (1, 2), 1: (0, 2), 2: (0, 1)}[a]
        # forward so that right = +col and up = -row (row 0 at the top): forward = col x row
        axes = g.direction
        fwd = np.cross(axes[:, col], axes[:, row])
        sign = 1.0 if np.dot(fwd, axes[:, a]) > 0 else -1.0
        start = (n - 1) / 2
        start[a] = -1.0 if sign > 0 else n[a]
        centre = (n - 1) / 2
        to_world = g.index_to_world()
        pos = to_world[1:, 0] + to_world[1:, 1:] @ start
        foc = to_world[1:, 0] + to_world[1:, 1:] @ centre
        return cls(
            tuple(pos),
            tuple(foc),
            tuple(-axes[:, row]),
            30.0,
            True,
            float(n[row] * sp[row] / 2),
            float(sp[col] / sp[row]),
            (int(n[col]), int(n[row])),
        )


def check_size(size) -> tuple[int, int]:
    """`(W, H)` positive integers."""
    try:
        w, h = (int(v) for v in size)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"size must be (width, height), got {size!r}") from exc
    if w < 1 or h < 1 or (w, h) != tuple(size):
        raise ValueError(f"size must be two positive integers (width, height), got {size!r}")
    return w, h
