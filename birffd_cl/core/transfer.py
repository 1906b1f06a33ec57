"""Transfer functions: a value -> colour and opacity table for the ray marcher.

A ramp transfer holds `TABLE_SIZE` RGBA entries spread evenly over its value range
`clim = (lo, hi)` (values beyond it take the end entries); colours are straight (not
premultiplied) in [0, 1] and the opacity is per input voxel of path: a ray crossing one
voxel of opacity `a` keeps `1 - a` of the light behind it (`for_step` corrects it for the
marcher's step). A label transfer holds one entry per label value (`labels=True`: nearest
sampling, label `i` takes entry `i`, values beyond the table are transparent).

Presets (`Transfer.preset`): "ct-bone" and "ct-soft" (Hounsfield units), "mri" (the
data's 1st to 99.5th percentile), "labels" (a categorical table, label 0 transparent).
Any matplotlib colormap gives the colours of `from_cmap`, with an opacity ramp.
`window=(centre, width)` or `clim=(lo, hi)` set the value range of any of them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import ArrayLike

from .hints import Range

TABLE_SIZE = 256
PRESETS = ("ct-bone", "ct-soft", "mri", "labels")
_CT = {
    # value range (HU), colour stops (u, r, g, b), opacity stops (u, alpha per voxel)
    "ct-bone": (
        (-200.0, 1800.0),
        ((0.0, 0.55, 0.25, 0.15), (0.3, 0.85, 0.65, 0.45), (1.0, 1.0, 0.98, 0.92)),
        ((0.0, 0.0), (0.2, 0.0), (0.3, 0.08), (0.6, 0.5), (1.0, 0.8)),
    ),
    "ct-soft": (
        (-300.0, 500.0),
        (
            (0.0, 0.3, 0.1, 0.05),
            (0.4, 0.75, 0.35, 0.3),
            (0.6, 0.95, 0.7, 0.6),
            (1.0, 1.0, 1.0, 1.0),
        ),
        ((0.0, 0.0), (0.3, 0.0), (0.4, 0.01), (0.55, 0.05), (0.75, 0.12), (1.0, 0.5)),
    ),
}
LINEAR_RAMP = ((0.0, 0.0), (1.0, 0.1))
"""The default opacity ramp: 0 at the range's low end to 0.1 per voxel at its top."""


def _stops(points, what: str) -> np.ndarray:
    arr = np.asarray(points, dtype=float)
    if arr.ndim != 2 or len(arr) < 1 or not np.all(np.isfinite(arr)):
        raise ValueError(f"{what} must be a list of finite (position, ...) stops, got {points!r}")
    if np.any(np.diff(arr[:, 0]) < 0):
        raise ValueError(f"{what} positions must not decrease, got {arr[:, 0].tolist()}")
    return arr


def _interp(stops: np.ndarray, u: np.ndarray) -> np.ndarray:
    return np.stack([np.interp(u, stops[:, 0], stops[:, c]) for c in range(1, stops.shape[1])], 1)


def value_range(clim=None, window=None, data=None, percentiles=(0.0, 100.0)):
    """`(lo, hi)` from `clim`, `window=(centre, width)`, or the data's percentiles."""
    if clim is not None and window is not None:
        raise ValueError("give clim or window, not both")
    if window is not None:
        c, w = (float(v) for v in window)
        if not (np.isfinite(c) and w > 0):
            raise ValueError(f"window must be (centre, width > 0), got {window!r}")
        return c - w / 2, c + w / 2
    if clim is not None:
        lo, hi = (float(v) for v in clim)
        if not (np.isfinite(lo) and np.isfinite(hi) and hi > lo):
            raise ValueError(f"clim must be (lo, hi) with lo < hi, got {clim!r}")
        return lo, hi
    if data is None:
        raise ValueError("a value range is needed: give clim, window or the data")
    values = np.asarray(data)
    if values.dtype.kind == "f":
        values = values[np.isfinite(values)]
    if values.size == 0:
        return 0.0, 1.0
    sample = values.ravel()[:: max(1, values.size // 1_000_000)]
    lo, hi = (float(v) for v in np.percentile(sample, percentiles))
    return (lo, hi) if hi > lo else (lo, lo + 1.0)


@dataclass(frozen=True, eq=False)
class Transfer:
    """An RGBA table over `clim` (or one entry per label)."""

    table: np.ndarray
    clim: tuple[float, float] = (0.0, 1.0)
    labels: bool = False
    iso: float | None = None
    """The iso mode's threshold (None: the middle of `clim`)."""

    def __post_init__(self):
        t = np.array(self.table, dtype=np.float32)
        if t.ndim != 2 or t.shape[1] != 4 or len(t) < 2 or not np.all(np.isfinite(t)):
            raise ValueError(f"table must be (n >= 2, 4) finite RGBA, got shape {t.shape}")
        if t.min() < 0 or t.max() > 1:
            raise ValueError("table entries must be in [0, 1]")
        t.flags.writeable = False
        object.__setattr__(self, "table", t)
        lo, hi = value_range(clim=self.clim)
        object.__setattr__(self, "clim", (lo, hi))

    @property
    def iso_value(self) -> float:
        return float(self.iso) if self.iso is not None else (self.clim[0] + self.clim[1]) / 2

    def with_range(self, clim: Range | None = None, window: Range | None = None) -> Transfer:
        """The same table over another value range (a label table keeps its entries)."""
        if clim is None and window is None:
            return self
        return replace(self, clim=value_range(clim, window))

    def for_step(self, step: float) -> np.ndarray:
        """float32 table whose opacity is per sample at `step` voxels:
        `1 - (1 - a) ** step` (labels: unchanged, every label hit is opaque)."""
        t = self.table.astype(np.float64)
        if not self.labels:
            t[:, 3] = 1.0 - (1.0 - np.minimum(t[:, 3], 1.0)) ** float(step)
        return np.ascontiguousarray(t, dtype=np.float32)

    def lookup(self, values: ArrayLike) -> np.ndarray:
        """RGBA (straight, opacity per voxel) of `values` (float64, as the marcher reads the
        table: linear between entries, labels by the nearest integer)."""
        return table_lookup(self.table, self.range_args(), values, self.labels)

    def range_args(self) -> tuple[float, float, int]:
        """`(lo, scale, size)`: table index `(v - lo) * scale`."""
        n = len(self.table)
        lo, hi = self.clim
        return lo, (n - 1) / (hi - lo), n

    @classmethod
    def from_cmap(
        cls,
        cmap: str | object = "gray",
        *,
        opacity: float | str | Sequence = "linear",
        clim: Range | None = None,
        window: Range | None = None,
        data: ArrayLike | None = None,
        iso: float | None = None,
    ) -> Transfer:
        """Colours from a matplotlib colormap (a name or a `Colormap`) over the value range,
        opacity from `opacity`: "linear" (`LINEAR_RAMP`), a constant, or stops `(u,
        alpha)` with `u` in [0, 1] across the range. The range: `clim`, `window`, or the
        data's 1st to 99.5th percentile."""
        import matplotlib

        cm = matplotlib.colormaps[cmap] if isinstance(cmap, str) else cmap
        u = np.linspace(0.0, 1.0, TABLE_SIZE)
        table = np.array(cm(u), dtype=float)
        table[:, 3] = opacity_ramp(opacity, u)
        return cls(table, value_range(clim, window, data, (1.0, 99.5)), False, iso)

    @classmethod
    def categorical(
        cls, count: int, cmap: str | object = "tab20", opacity: float = 1.0, background: int = 0
    ) -> Transfer:
        """`count` label entries coloured by a qualitative colormap in turn, label
        `background` transparent."""
        import matplotlib

        count = int(count)
        if count < 1:
            raise ValueError(f"a label table needs at least one label, got {count}")
        cm = matplotlib.colormaps[cmap] if isinstance(cmap, str) else cmap
        n = getattr(cm, "N", 20)
        table = np.array([cm(i % n) for i in range(max(count, 2))], dtype=float)
        table[:, 3] = float(opacity)
        if 0 <= background < len(table):
            table[background] = 0.0
        return cls(table, (0.0, float(len(table) - 1)), True)

    @classmethod
    def preset(
        cls,
        name: str,
        *,
        clim: Range | None = None,
        window: Range | None = None,
        data: ArrayLike | None = None,
    ) -> Transfer:
        """A named preset (`PRESETS`); `clim`/`window` move its value range."""
        if name in _CT:
            (lo, hi), colours, alphas = _CT[name]
            u = np.linspace(0.0, 1.0, TABLE_SIZE)
            table = np.concatenate(
                [_interp(_stops(colours, "colours"), u), _interp(_stops(alphas, "opacity"), u)], 1
            )
            rng = value_range(clim, window) if clim is not None or window is not None else (lo, hi)
            return cls(table, rng)
        if name == "mri":
            return cls.from_cmap(
                "gray",
                opacity=((0.0, 0.0), (0.15, 0.0), (1.0, 0.12)),
                clim=clim,
                window=window,
                data=data,
            )
        if name == "labels":
            top = 1 if data is None else int(np.nanmax(np.asarray(data, dtype=float)))
            return cls.categorical(max(top + 1, 2))
        raise ValueError(f"unknown transfer preset {name!r}; presets are {', '.join(PRESETS)}")


def opacity_ramp(opacity, u: np.ndarray) -> np.ndarray:
    """Opacity per voxel at positions `u` in [0, 1] of the range."""
    if isinstance(opacity, str):
        if opacity != "linear":
            raise ValueError(
                f"opacity must be 'linear', a number or (u, alpha) stops, got {opacity!r}"
            )
        opacity = LINEAR_RAMP
    if np.ndim(opacity) == 0:
        a = float(opacity)
        if not 0.0 <= a <= 1.0:
            raise ValueError(f"opacity must be in [0, 1], got {a}")
        return np.full_like(u, a)
    stops = _stops(opacity, "opacity")
    if stops.shape[1] != 2 or stops[:, 1].min() < 0 or stops[:, 1].max() > 1:
        raise ValueError("opacity stops must be (u, alpha) with alpha in [0, 1]")
    return np.interp(u, stops[:, 0], stops[:, 1])


def table_lookup(table, range_args, values, labels: bool) -> np.ndarray:
    """The marcher's table read (raycast.cl's `lookup`) in float64: `(n, 4)`."""
    t = np.asarray(table, dtype=np.float64)
    v = np.asarray(values, dtype=np.float64)
    lo, scale, n = range_args
    if labels:
        with np.errstate(invalid="ignore"):
            i = np.floor(v + 0.5)
        ok = (i >= 0) & (i < n)
        out = np.zeros((len(v), 4))
        out[ok] = t[i[ok].astype(np.int64)]
        return out
    with np.errstate(invalid="ignore"):
        u = np.clip((v - lo) * scale, 0.0, n - 1)
    u = np.nan_to_num(u, nan=0.0)
    i0 = np.minimum(np.floor(u).astype(np.int64), n - 2)
    w = (u - i0)[:, None]
    return (1.0 - w) * t[i0] + w * t[i0 + 1]
