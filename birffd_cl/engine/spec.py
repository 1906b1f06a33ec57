"""One warp, specified once: the deformation bound to its grids and every option.

`WarpSpec.build` checks the options, resolves missing rest boxes, builds the output grid
and the `WarpMap`; every engine (`warp`, `jacobian_map`, Dask blocks, the benchmark)
carries the one frozen spec to a runner (`runners.py`) instead of loose values.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core.chain import MAP_TYPES, Chain
from ..core.grid import Grid, output_grid
from . import warpmap

ORDERS = (0, 1, 3)
MODES = ("constant", "nearest")
BACKENDS = ("opencl", "numpy")


def check_options(order, mode, backend, cval) -> None:
    """Refuse an unknown order, mode or backend, or a `cval` that is not a number."""
    if order not in ORDERS:
        raise ValueError(f"order must be one of {ORDERS}, got {order!r}")
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if not isinstance(cval, int | float | np.number):
        raise ValueError(f"cval must be a number, got {cval!r}")


def resolve(deformation, in_grid: Grid):
    """`deformation` with every missing rest box set to the input's axis-aligned world box."""
    box = in_grid.world_box()
    if isinstance(deformation, Chain):
        return deformation.with_rest_box(box)
    if isinstance(deformation, MAP_TYPES):
        return deformation if deformation.rest_box is not None else deformation.with_rest_box(box)
    if (
        callable(getattr(deformation, "with_rest_box", None))
        and getattr(deformation, "rest_box", 0) is None
    ):
        resolved = deformation.with_rest_box(box)  # e.g. a net in box units
        if isinstance(resolved, MAP_TYPES + (Chain,)):
            return resolved
    raise TypeError(
        f"deformation must be a BirationalFFD, a BirationalLattice or a Chain "
        f"(birffd_cl.compose), got {type(deformation).__name__}"
    )


@dataclass(frozen=True, eq=False)
class WarpSpec:
    """Everything one warp needs (small and picklable: no OpenCL state)."""

    map: warpmap.WarpMap
    order: int = 1
    mode: str = "constant"
    cval: float = 0.0
    out_dtype: np.dtype = np.dtype(np.float32)
    channels: int = 1
    mass_preserving: bool = False
    channel_axis: bool = False
    """Whether arrays carry a channel axis `(z, y, x, c)` (the input's layout, even for c=1)."""

    @classmethod
    def build(
        cls,
        deformation,
        in_grid: Grid,
        *,
        order: int = 1,
        mode: str = "constant",
        cval: float = 0.0,
        out_dtype=np.float32,
        channels: int | None = None,
        mass_preserving: bool = False,
        rest_box=None,
        backend: str = "opencl",
        **grid_options,
    ) -> WarpSpec:
        """Check the options, resolve the deformation on `in_grid` (`rest_box` overrides
        its own) and build the output grid from `grid_options` (`output_grid`'s).
        `channels=None`: arrays `(z, y, x)`; a number: arrays `(z, y, x, c)`."""
        check_options(order, mode, backend, cval)
        if rest_box is not None:
            deformation = deformation.with_rest_box(rest_box)
        deformation = resolve(deformation, in_grid)
        out_grid = output_grid(deformation, in_grid, **grid_options)
        return cls(
            warpmap.build(deformation, in_grid, out_grid),
            order,
            mode,
            float(cval),
            np.dtype(out_dtype),
            int(channels or 1),
            bool(mass_preserving),
            channels is not None,
        )

    @classmethod
    def for_array(
        cls, deformation, in_grid: Grid, shape, dtype, *, output_dtype=None, **options
    ) -> WarpSpec:
        """`build` for an input array of `shape` `(z, y, x[, c])` and `dtype`: the output
        dtype defaults to the input's, a 4th axis is the channels."""
        return cls.build(
            deformation,
            in_grid,
            out_dtype=output_dtype if output_dtype is not None else dtype,
            channels=None if len(shape) == 3 else int(shape[3]),
            **options,
        )

    @property
    def in_grid(self) -> Grid:
        return self.map.in_grid

    @property
    def out_grid(self) -> Grid:
        return self.map.out_grid

    @property
    def deformation(self):
        """The resolved deformation: its single map, or the chain."""
        chain = self.map.chain
        return chain.maps[0] if len(chain) == 1 else chain

    @property
    def out_shape(self) -> tuple[int, ...]:
        """The output array's shape: `(z, y, x)`, or `(z, y, x, c)` for channels."""
        return self.out_grid.shape + ((self.channels,) if self.channel_axis else ())

    @property
    def stencil(self) -> int:
        """Voxels the interpolation reaches beyond the sample's cell."""
        return 2 if self.order == 3 else 1
