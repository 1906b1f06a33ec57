"""One warp, specified once: the deformation bound to its grids and every option.

`WarpSpec.build` checks the options, resolves missing rest boxes, builds the output grid
and the `WarpMap`; every engine (`warp`, `jacobian_map`, Dask blocks, the benchmark)
carries the one frozen spec to a runner (`runners.py`) instead of loose values.
`GridKeywords` are the keywords that place the input and choose the output grid, written
once for `warp` and `jacobian_map` (`grid_keywords` shows them in their signatures).
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ForwardRef, TypedDict, TypeVar

import numpy as np
from numpy.typing import ArrayLike, DTypeLike

from ..core.chain import MAP_TYPES, Chain
from ..core.grid import Grid, output_grid
from ..core.hints import Box, Deformation, Shape, Vec3
from . import warpmap

if TYPE_CHECKING:
    from ..io.volume import Volume

ORDERS = (0, 1, 3)
MODES = ("constant", "nearest")
BACKENDS = ("opencl", "numpy")


class GridKeywords(TypedDict, total=False):
    """The keywords (each default None) that place a warp's input in world space and choose
    its output grid: `warp`'s and `jacobian_map`'s, written once."""

    spacing: Vec3 | None
    origin: Vec3 | None
    direction: ArrayLike | None
    output_shape: Shape | None
    output_spacing: Vec3 | None
    output_origin: Vec3 | None
    output_direction: ArrayLike | None
    like: Grid | Volume | None
    rest_box: Box | None


INPUT_KEYWORDS = ("spacing", "origin", "direction")
"""The `GridKeywords` that place the input; the others choose the output grid."""
F = TypeVar("F", bound=Callable)


def grid_keywords(fn: F) -> F:
    """Show `GridKeywords` in `fn`'s signature (`help`, `inspect.signature`) as keyword-only
    parameters, default None, in place of its `**grid`."""
    sig = inspect.signature(fn)
    params = [p for p in sig.parameters.values() if p.kind is not p.VAR_KEYWORD]
    for name, hint in GridKeywords.__annotations__.items():
        hint = hint.__forward_arg__ if isinstance(hint, ForwardRef) else hint
        params.append(
            inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, default=None, annotation=hint)
        )
    fn.__signature__ = sig.replace(parameters=params)
    return fn


def split_grid_keywords(name: str, grid: dict) -> tuple[dict, dict]:
    """`(input placement, output grid options)` of `name()`'s `**grid`; refuses any other
    keyword as Python does."""
    for key in grid:
        if key not in GridKeywords.__annotations__:
            raise TypeError(f"{name}() got an unexpected keyword argument {key!r}")
    placement = {key: grid.get(key) for key in INPUT_KEYWORDS}
    return placement, {k: v for k, v in grid.items() if k not in INPUT_KEYWORDS}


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
        deformation: Deformation,
        in_grid: Grid,
        *,
        order: int = 1,
        mode: str = "constant",
        cval: float = 0.0,
        out_dtype: DTypeLike = np.float32,
        channels: int | None = None,
        mass_preserving: bool = False,
        rest_box: Box | None = None,
        backend: str = "opencl",
        **grid_options: Any,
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
        cls,
        deformation: Deformation,
        in_grid: Grid,
        shape: tuple[int, ...],
        dtype: DTypeLike,
        *,
        output_dtype: DTypeLike | None = None,
        **options: Any,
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
    def deformation(self) -> Deformation:
        """The resolved deformation: its single map, or the chain."""
        chain = self.map.chain
        return chain.maps[0] if len(chain) == 1 else chain

    @property
    def out_shape(self) -> tuple[int, ...]:
        """The output array's shape: `(z, y, x)`, or `(z, y, x, c)` for channels."""
        return self.out_grid.shape + ((self.channels,) if self.channel_axis else ())

    def sampling(self) -> dict:
        """How the input is sampled: `order`, `mode` and `mass_preserving` as keywords (of
        `reference.warp_planes` and `launch.warp_kernel`)."""
        return {"order": self.order, "mode": self.mode, "mass_preserving": self.mass_preserving}

    @property
    def stencil(self) -> int:
        """Voxels the interpolation reaches beyond the sample's cell."""
        return 2 if self.order == 3 else 1
