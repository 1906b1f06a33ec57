"""Off-screen renders of volumes and FFD control nets (pyvista / OpenImageIO).

Styles ``"volume"`` and ``"slices"`` are rendered with an off-screen pyvista plotter; ``"mip"``
is a numpy maximum intensity projection written with OpenImageIO.

Headless Linux: the PyPI ``vtk`` wheel (>= 9.4) picks its OpenGL window at runtime (X11, then
EGL, then OSMesa).  Without an X server it renders through EGL + Mesa llvmpipe, which on Debian
needs ``apt-get install -y --no-install-recommends libegl1 libgl1-mesa-dri``.  If no GL
backend can be loaded, VTK 9.7 segfaults rather than raising.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import OpenImageIO as oiio
import pyvista as pv

from ..io.atomic import atomic_path
from ..io.volume import Volume

__all__ = [
    "STYLES",
    "lattice_polydata",
    "mip",
    "net_polydata",
    "render_volume",
    "volume_to_imagedata",
]

STYLES = ("volume", "slices", "mip")
_SCREENSHOT_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
_MIP_SUFFIXES = (".png", ".exr")
_AXES = {"z": 0, "y": 1, "x": 2}
# Parameter-space corners of the 12 cube edges: (varying axis, fixed values of the other two).
_EDGES = [(a, (p, q)) for a in range(3) for p in (0.0, 1.0) for q in (0.0, 1.0)]


class NetLike(Protocol):
    """What rendering needs from an FFD: its control points and its forward map."""

    control_points: np.ndarray

    def forward(self, stu: np.ndarray) -> np.ndarray: ...


# ---------------------------------------------------------------------------------------------
# geometry


def _channel_data(volume: Volume, channel: int | None) -> np.ndarray:
    data = volume.data
    if data.ndim == 3:
        if channel not in (None, 0):
            raise ValueError(f"volume has 1 channel, got channel={channel}")
        return data
    c = 0 if channel is None else int(channel)
    if not 0 <= c < data.shape[3]:
        raise ValueError(f"channel {c} out of range for {data.shape[3]} channels")
    return data[..., c]


def volume_to_imagedata(volume: Volume, *, channel: int | None = None) -> pv.ImageData:
    """Volume (one channel) as a world-placed ``pyvista.ImageData`` with point array "values"."""
    data = _channel_data(volume, channel)
    if data.dtype == bool:
        data = data.astype(np.uint8)
    nz, ny, nx = data.shape
    grid = pv.ImageData(
        dimensions=(nx, ny, nz),
        spacing=volume.spacing,
        origin=volume.origin,
        direction_matrix=None if volume.is_axis_aligned else volume.direction,
    )
    # C-order (z, y, x): x varies fastest, which is VTK's point order.
    grid.point_data["values"] = np.ascontiguousarray(data).ravel(order="C")
    return grid


def _forward(ffd: NetLike, stu: np.ndarray) -> np.ndarray:
    pts = np.asarray(ffd.forward(stu), dtype=float)
    if pts.shape != stu.shape:
        raise ValueError(f"ffd.forward returned shape {pts.shape}, expected {stu.shape}")
    if not np.all(np.isfinite(pts)):
        raise ValueError("ffd.forward returned non-finite points")
    return pts


def net_polydata(ffd: NetLike, n: int = 9, *, samples: int = 32) -> pv.PolyData:
    """Wireframe of the deformed unit cube: 12 edges plus, on each of the 6 faces, the interior
    iso-parameter lines of an ``n x n`` grid, all mapped through ``ffd.forward``.

    Every line is a polyline of ``samples`` points; cell array ``"kind"`` is 0 for cube edges
    and 1 for face lines.  There are ``12 + 12 * (n - 2)`` lines.
    """
    if n < 2 or samples < 2:
        raise ValueError(f"need n >= 2 and samples >= 2, got n={n}, samples={samples}")
    t = np.linspace(0.0, 1.0, samples)
    curves: list[np.ndarray] = []
    kinds: list[int] = []

    def add(axis: int, fixed: dict[int, float], kind: int) -> None:
        stu = np.empty((samples, 3))
        stu[:, axis] = t
        for ax, v in fixed.items():
            stu[:, ax] = v
        curves.append(stu)
        kinds.append(kind)

    for a, (p, q) in _EDGES:
        b, c = (ax for ax in range(3) if ax != a)
        add(a, {b: p, c: q}, 0)
    levels = np.linspace(0.0, 1.0, n)[1:-1]
    for face_axis in range(3):
        b, c = (ax for ax in range(3) if ax != face_axis)
        for v in (0.0, 1.0):
            for lvl in levels:
                add(c, {face_axis: v, b: float(lvl)}, 1)  # b = const, c varies
                add(b, {face_axis: v, c: float(lvl)}, 1)  # c = const, b varies

    stu = np.concatenate(curves)
    points = _forward(ffd, stu)
    n_lines = len(curves)
    ids = np.arange(n_lines * samples).reshape(n_lines, samples)
    cells = np.hstack([np.full((n_lines, 1), samples), ids]).ravel()
    poly = pv.PolyData(points, lines=cells)
    poly.cell_data["kind"] = np.asarray(kinds, dtype=np.uint8)
    return poly


def is_lattice(ffd) -> bool:
    """Whether `ffd` is a lattice of cells (a `BirationalLattice`: it has `cells`)."""
    return isinstance(getattr(ffd, "cells", None), tuple)


def lattice_polydata(lat) -> pv.PolyData:
    """Wireframe of a lattice of cells: every grid line of its vertices `(L+1, M+1, N+1, 3)`,
    one polyline per line along s, t and u (cell edges are straight: a rational linear map
    of one parameter moves along the segment between its two vertices).

    Cell array ``"kind"`` is 0 for the lines on the lattice's outer edges and 1 for the
    others; there are ``(M+1)(N+1) + (L+1)(N+1) + (L+1)(M+1)`` lines.
    """
    cp = np.asarray(lat.control_points, dtype=float)
    if cp.ndim != 4 or cp.shape[-1] != 3 or min(cp.shape[:3]) < 2:
        raise ValueError(f"lattice vertices must have shape (L+1, M+1, N+1, 3), got {cp.shape}")
    if not np.all(np.isfinite(cp)):
        raise ValueError("lattice vertices must be finite")
    shape = cp.shape[:3]
    index = np.arange(int(np.prod(shape))).reshape(shape)
    cells: list[np.ndarray] = []
    kinds: list[int] = []
    for axis in range(3):
        b, c = (ax for ax in range(3) if ax != axis)
        lines = np.moveaxis(index, axis, -1)  # (n_b, n_c, n_axis)
        for i in range(shape[b]):
            for j in range(shape[c]):
                ids = lines[i, j]
                cells.append(np.concatenate([[len(ids)], ids]))
                edge = i in (0, shape[b] - 1) and j in (0, shape[c] - 1)
                kinds.append(0 if edge else 1)
    poly = pv.PolyData(cp.reshape(-1, 3), lines=np.concatenate(cells))
    poly.cell_data["kind"] = np.asarray(kinds, dtype=np.uint8)
    return poly


def _control_points(ffd: NetLike) -> np.ndarray:
    cp = np.asarray(ffd.control_points, dtype=float)
    if is_lattice(ffd):
        return cp.reshape(-1, 3)
    if cp.shape != (2, 2, 2, 3):
        raise ValueError(f"control_points must have shape (2, 2, 2, 3), got {cp.shape}")
    return cp.reshape(-1, 3)


def _union_bounds(*bounds: Sequence[float]) -> np.ndarray:
    b = np.asarray(bounds, dtype=float).reshape(-1, 3, 2)
    return np.column_stack([b[:, :, 0].min(axis=0), b[:, :, 1].max(axis=0)]).ravel()


def _clim(data: np.ndarray, clim: tuple[float, float] | None) -> tuple[float, float]:
    if clim is None:
        finite = data[np.isfinite(data)] if np.issubdtype(data.dtype, np.floating) else data
        lo, hi = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
    else:
        lo, hi = (float(v) for v in clim)
    if not hi > lo:
        hi = lo + 1.0
    return lo, hi


# ---------------------------------------------------------------------------------------------
# atomic output


def _atomic_write(path: Path, write: Callable[[Path], Any]) -> Path:
    """Call ``write(tmp)`` on a temp file beside ``path`` (same suffix), then ``os.replace``."""
    path = Path(path)
    with atomic_path(path) as tmp:
        write(tmp)
        if not tmp.is_file() or tmp.stat().st_size == 0:
            raise RuntimeError(f"renderer wrote nothing to {tmp}")
    return path


def _oiio_write(path: Path, image: np.ndarray, fmt: Any) -> None:
    """Write a 2D (or HxWxC) array with OpenImageIO, checking every step."""
    image = np.ascontiguousarray(image if image.ndim == 3 else image[:, :, None])
    h, w, c = image.shape
    out = oiio.ImageOutput.create(str(path))
    if out is None:
        raise RuntimeError(f"OpenImageIO cannot create a writer for {path}: {oiio.geterror()}")
    spec = oiio.ImageSpec(w, h, c, fmt)
    if not out.open(str(path), spec):
        raise RuntimeError(f"OpenImageIO cannot open {path}: {out.geterror()}")
    try:
        if not out.write_image(image):
            raise RuntimeError(f"OpenImageIO failed writing {path}: {out.geterror()}")
    finally:
        out.close()


# ---------------------------------------------------------------------------------------------
# MIP


def mip(volume: Volume, *, axis: str = "z", channel: int | None = None) -> np.ndarray:
    """Maximum intensity projection along index ``axis`` ("x", "y" or "z").

    Returns a 2D array indexed by the two remaining index axes in ``(z, y, x)`` order:
    ``(y, x)`` for "z", ``(z, x)`` for "y", ``(z, y)`` for "x".  NaNs are ignored.
    """
    if axis not in _AXES:
        raise ValueError(f"axis must be one of 'x', 'y', 'z', got {axis!r}")
    data = _channel_data(volume, channel)
    if np.issubdtype(data.dtype, np.floating):
        return np.nan_to_num(np.fmax.reduce(data, axis=_AXES[axis]), nan=0.0)
    return data.max(axis=_AXES[axis])


def _write_mip(path: Path, proj: np.ndarray, data: np.ndarray, clim) -> None:
    if path.suffix.lower() == ".exr":
        _oiio_write(path, proj.astype(np.float32), oiio.FLOAT)
        return
    lo, hi = _clim(data, clim)
    eight_bit = data.dtype.itemsize == 1 and data.dtype.kind in "biu"
    dtype, fmt = (np.uint8, oiio.UINT8) if eight_bit else (np.uint16, oiio.UINT16)
    top = np.iinfo(dtype).max
    norm = np.clip((proj.astype(np.float64) - lo) / (hi - lo), 0.0, 1.0)
    _oiio_write(path, np.rint(norm * top).astype(dtype), fmt)


# ---------------------------------------------------------------------------------------------
# plotter renders


APT_HINT = "apt-get install -y --no-install-recommends libegl1 libgl1-mesa-dri"
_PROBE = """
import pyvista as pv
p = pv.Plotter(off_screen=True, window_size=(32, 24))
p.add_mesh(pv.Sphere())
img = p.screenshot(return_img=True)
p.close()
assert img.shape[:2] == (24, 32) and img.std() > 1
"""
_OFFSCREEN: list[str | None] = []


class RenderUnavailableError(RuntimeError):
    """No off-screen OpenGL here; the message names the packages that provide it."""


def require_offscreen() -> None:
    """Check once per process, in a child process, that pyvista can render off screen.

    Without a GL backend VTK crashes the process instead of raising: probing in a
    child turns that into a clear `RenderUnavailableError`.
    """
    if not _OFFSCREEN:
        import subprocess
        import sys

        try:
            proc = subprocess.run(
                [sys.executable, "-c", _PROBE], capture_output=True, text=True, timeout=120
            )
            ok = proc.returncode == 0
            detail = (proc.stderr.strip().splitlines() or [f"exit status {proc.returncode}"])[-1]
        except (OSError, subprocess.TimeoutExpired) as exc:
            ok, detail = False, str(exc)
        _OFFSCREEN.append(None if ok else detail)
    if _OFFSCREEN[0] is not None:
        raise RenderUnavailableError(
            f"pyvista cannot render off screen here ({_OFFSCREEN[0]}); EGL and Mesa provide "
            f"it (Debian/Ubuntu: {APT_HINT})"
        )


@contextmanager
def vtk_warnings_off() -> Iterator[None]:
    """Hide VTK's stderr warnings (e.g. "bad X server connection" on headless machines);
    VTK errors still show."""
    from vtkmodules.vtkCommonCore import vtkLogger

    old = vtkLogger.GetCurrentVerbosityCutoff()
    vtkLogger.SetStderrVerbosity(vtkLogger.VERBOSITY_ERROR)
    try:
        yield
    finally:
        vtkLogger.SetStderrVerbosity(old)


def _frame_isometric(plotter: pv.Plotter, bounds: np.ndarray) -> None:
    """Fixed isometric camera (from +x+y+z, z up) centred on and framing ``bounds``."""
    center = np.array([bounds[0] + bounds[1], bounds[2] + bounds[3], bounds[4] + bounds[5]]) / 2
    radius = 0.5 * float(
        np.linalg.norm([bounds[1] - bounds[0], bounds[3] - bounds[2], bounds[5] - bounds[4]])
    )
    cam = plotter.camera
    angle = np.radians(cam.view_angle)
    distance = max(radius, 1e-9) / np.sin(angle / 2) * 1.02
    cam.focal_point = tuple(center)
    cam.position = tuple(center + distance * np.ones(3) / np.sqrt(3))
    cam.up = (0.0, 0.0, 1.0)
    cam.clipping_range = (max(distance - 2 * radius, distance * 1e-3), distance + 2 * radius)
    plotter.camera_set = True


def _bar_args(title: str | None) -> dict:
    """A vertical colour bar at the right edge, white text (pyvista's scalar bar)."""
    if title is None:
        return {}
    return {
        "title": title,
        "vertical": True,
        "position_x": 0.86,
        "position_y": 0.15,
        "width": 0.06,
        "height": 0.7,
        "n_labels": 5,
        "fmt": "%.3g",
        "color": "white",
    }


def _render_plotter(
    path: Path,
    grid: pv.ImageData,
    ffd: NetLike | None,
    style: str,
    window_size: tuple[int, int],
    cmap: str,
    clim: tuple[float, float],
    background: str,
    net_color: str,
    scalar_bar: str | None = None,
) -> None:
    with vtk_warnings_off():
        plotter = pv.Plotter(off_screen=True, window_size=list(window_size))
    try:
        plotter.set_background(background)
        if style == "volume":
            plotter.add_volume(
                grid,
                scalars="values",
                cmap=cmap,
                clim=clim,
                opacity="linear",
                show_scalar_bar=scalar_bar is not None,
                scalar_bar_args=_bar_args(scalar_bar),
                reset_camera=False,
            )
        else:
            slices = grid.slice_orthogonal()
            plotter.add_mesh(
                slices,
                scalars="values",
                cmap=cmap,
                clim=clim,
                show_scalar_bar=scalar_bar is not None,
                scalar_bar_args=_bar_args(scalar_bar),
                lighting=False,
                opacity=0.8 if ffd is not None else 1.0,  # the net shows through
                reset_camera=False,
            )
        bounds = [grid.bounds]
        if ffd is not None:
            net = lattice_polydata(ffd) if is_lattice(ffd) else net_polydata(ffd)
            cps = pv.PolyData(_control_points(ffd))
            diag = float(np.linalg.norm(np.ptp(np.vstack([net.points, cps.points]), axis=0)))
            radius = max(diag, 1e-9) * 0.012
            plotter.add_mesh(
                net.extract_cells(net.cell_data["kind"] == 0),
                color=net_color,
                line_width=3,
                lighting=False,
                reset_camera=False,
            )
            inner = net.extract_cells(net.cell_data["kind"] == 1)
            if inner.n_cells:  # a one-cell lattice has only outer edges
                plotter.add_mesh(
                    inner,
                    color=net_color,
                    line_width=1,
                    opacity=0.8,
                    lighting=False,
                    reset_camera=False,
                )
            plotter.add_mesh(
                cps.glyph(geom=pv.Sphere(radius=radius), scale=False, orient=False),
                color="red",
                reset_camera=False,
            )
            bounds += [net.bounds, cps.bounds]
        _frame_isometric(plotter, _union_bounds(*bounds))
        with vtk_warnings_off():
            plotter.screenshot(str(path), return_img=False)
    finally:
        plotter.close()


# ---------------------------------------------------------------------------------------------
# public entry point


def render_volume(
    volume: Volume,
    path: str | os.PathLike[str],
    *,
    ffd: NetLike | None = None,
    style: str = "volume",
    window_size: tuple[int, int] = (800, 600),
    cmap: str = "gray",
    clim: tuple[float, float] | None = None,
    channel: int | None = None,
    axis: str = "z",
    background: str = "black",
    net_color: str = "orange",
    scalar_bar: str | None = None,
) -> Path:
    """Render ``volume`` to ``path`` and return the path.

    ``style="volume"`` (volume rendering) and ``"slices"`` (three orthogonal slices through the
    centre) write a screenshot of ``window_size`` from a fixed isometric camera framing the
    volume and, if ``ffd`` is given, its control net (edges, face iso-lines, control points;
    a lattice of cells: every grid line of its vertices).
    ``style="mip"`` writes the maximum intensity projection along ``axis`` (see :func:`mip`) at
    voxel resolution: ``.png`` normalised over ``clim`` (uint8 for 8-bit data, else uint16) or
    ``.exr`` with raw float32 values; ``window_size``, ``cmap`` and ``ffd`` do not apply (an
    ``ffd`` raises).  ``clim`` defaults to the data range.  Multi-channel volumes render
    ``channel`` (default 0).  ``scalar_bar``: the title of a colour bar over ``clim`` drawn
    at the right of a screenshot (None: none).  The file appears atomically; on failure
    nothing is left.
    """
    if style not in STYLES:
        raise ValueError(f"style must be one of {STYLES}, got {style!r}")
    path = Path(path)
    suffix = path.suffix.lower()
    if not path.parent.is_dir():
        raise FileNotFoundError(f"output directory does not exist: {path.parent}")
    data = _channel_data(volume, channel)
    if style == "mip":
        if suffix not in _MIP_SUFFIXES:
            raise ValueError(f"mip output must be one of {_MIP_SUFFIXES}, got {path.name!r}")
        if ffd is not None:
            raise ValueError("style='mip' cannot draw an ffd control net")
        proj = mip(volume, axis=axis, channel=channel)
        return _atomic_write(path, lambda tmp: _write_mip(tmp, proj, data, clim))
    if suffix not in _SCREENSHOT_SUFFIXES:
        raise ValueError(
            f"screenshot output must be one of {_SCREENSHOT_SUFFIXES}, got {path.name!r}"
        )
    w, h = (int(v) for v in window_size)
    if w < 1 or h < 1:
        raise ValueError(f"window_size must be positive, got {window_size}")
    grid = volume_to_imagedata(volume, channel=channel)
    lim = _clim(data, clim)
    require_offscreen()
    return _atomic_write(
        path,
        lambda tmp: _render_plotter(
            tmp, grid, ffd, style, (w, h), cmap, lim, background, net_color, scalar_bar
        ),
    )
