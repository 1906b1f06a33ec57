"""`birffd bench --render`: frames per second of the direct ray marcher against warp + VTK.

Cases: pyvista's frog (`frog_tissues.vti`, uint8 labels, rendered as opaque label
surfaces) and a smooth float32 volume (composite, linear opacity ramp), each under a bend
(one birational map of tilted planes) and a 4x4x4 column lattice. Per frame, end to end:
the direct render is `raycast(volume, deformation)` (binding included; the program is
built in a warm-up frame); the baseline is `warp(volume, deformation)` then a VTK
off-screen render of the warped volume through pyvista (smart volume mapper, Mesa's
software GL here) with the same camera, size, transfer table, opacity unit distance and
sample distance, read back as an image. Shading is off in both (pyvista's default); the
direct render's shaded rate is reported beside. Both run in one process, one after the
other, so a machine loaded by other work slows both alike.
"""

from __future__ import annotations

import os
import time
import tracemalloc
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..core.camera import Camera
from ..core.grid import Grid
from ..core.transfer import Transfer
from ..engine.raycast import RenderStats, raycast
from ..engine.warp import WarpStats, warp
from ..io.volume import Volume

SIZES = ((512, 512), (1024, 1024))
QUICK_SIZES = ((96, 96),)
SMOOTH_EDGE = 256
STEP = 0.5
TARGET = 2.0
"""The direct render should be at least this many times faster per frame at 1024²."""


@dataclass
class Case:
    name: str
    volume: Volume
    mode: str
    transfer: Transfer


def frog_volume() -> Volume:
    from pyvista import examples

    from ..io.volume_io import read_volume

    return read_volume(os.path.join(examples.dir_path, "frog_tissues.vti"))


def smooth_volume(n: int = SMOOTH_EDGE) -> Volume:
    x = np.linspace(-1.0, 1.0, n, dtype=np.float32)
    z, y, xx = np.meshgrid(x, x, x, indexing="ij", sparse=True)
    data = (
        np.sin(4 * xx) * np.cos(3 * y)
        + np.sin(5 * z + 0.5)
        + 2.0 * np.exp(-3 * (xx**2 + y**2 + z**2))
    )
    return Volume(data.astype(np.float32))


def cases(quick: bool = False) -> list[Case]:
    smooth = smooth_volume(32 if quick else SMOOTH_EDGE)
    out = [Case("smooth", smooth, "composite", Transfer.from_cmap("viridis", clim=(0.5, 3.0)))]
    if not quick:
        frog = frog_volume()
        top = int(frog.data.max())
        out.insert(0, Case("frog", frog, "labels", Transfer.categorical(top + 1)))
    return out


def deformations(volume: Volume) -> dict:
    """A bend (tilted planes, uneven free weights) and a column lattice, on the box."""
    from ..core.nets import from_planes
    from .lattices import bumped_column_lattice

    lo, hi = Grid.of(volume).world_box()
    c, ext = (lo + hi) / 2, hi - lo
    t = 0.08 * ext / ext.max()
    planes = [
        (-lo[0] + t[1] * c[1], 1, -t[1], 0),
        (-hi[0], 1, 0, t[2] * 0.75),
        (-lo[1], 0, 1, 0),
        (-hi[1] + 0.6 * t[0] * c[0], -0.6 * t[0], 1, 0),
        (-lo[2], 0.5 * t[0], 0, 1),
        (-hi[2], 0, 0, 1),
    ]
    bend = from_planes(*planes, free_weights=(1.0, 1.4, 0.8, 1.25)).with_rest_box((lo, hi))
    return {"bend": bend, "lattice": bumped_column_lattice((lo, hi))}


def _peak(run: Callable[[], object]) -> tuple[float, int]:
    tracemalloc.start()
    t0 = time.perf_counter()
    run()
    seconds = time.perf_counter() - t0
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return seconds, peak


class VTKFrame:
    """Warp, then render the warped volume with VTK (one plotter kept across frames)."""

    def __init__(self, case: Case, camera: Camera, size):
        import pyvista as pv
        from vtkmodules.vtkCommonDataModel import vtkPiecewiseFunction
        from vtkmodules.vtkRenderingCore import (
            vtkColorTransferFunction,
            vtkVolume,
            vtkVolumeProperty,
        )
        from vtkmodules.vtkRenderingVolumeOpenGL2 import vtkSmartVolumeMapper

        from ..apps.render import vtk_warnings_off

        self.pv = pv
        with vtk_warnings_off():
            self.plotter = pv.Plotter(off_screen=True, window_size=list(size))
        tf = case.transfer
        lo, scale, n = tf.range_args()
        ctf, otf = vtkColorTransferFunction(), vtkPiecewiseFunction()
        for i, (r, g, b, a) in enumerate(tf.table.astype(float)):
            v = lo + i / scale
            ctf.AddRGBPoint(v, r, g, b)
            otf.AddPoint(v, a)
        unit = float(min(case.volume.spacing))
        prop = vtkVolumeProperty()
        prop.SetColor(ctf)
        prop.SetScalarOpacity(otf)
        prop.SetScalarOpacityUnitDistance(unit)
        if tf.labels:
            prop.SetInterpolationTypeToNearest()
        else:
            prop.SetInterpolationTypeToLinear()
        prop.ShadeOff()
        self.mapper = vtkSmartVolumeMapper()
        self.mapper.SetAutoAdjustSampleDistances(0)
        self.mapper.SetSampleDistance(STEP * unit)
        self.actor = vtkVolume()
        self.actor.SetMapper(self.mapper)
        self.actor.SetProperty(prop)
        self.plotter.add_actor(self.actor, reset_camera=False)
        self.plotter.set_background("black")
        cam = self.plotter.camera
        cam.position, cam.focal_point, cam.up = camera.position, camera.focal_point, camera.view_up
        cam.view_angle = camera.view_angle
        self.case = case

    def __call__(self, deformation) -> np.ndarray:
        st = WarpStats()
        data = warp(
            self.case.volume, deformation, order=0 if self.case.transfer.labels else 1, stats=st
        )
        g = st.grid
        img = self.pv.ImageData(dimensions=data.shape[::-1], spacing=g.spacing, origin=g.origin)
        img.point_data["values"] = data.ravel()
        self.mapper.SetInputData(img)
        self.plotter.renderer.ResetCameraClippingRange()
        # pyvista's screenshot renders only the first frame; later ones would read back the
        # previous picture without rendering the new volume.
        self.plotter.render()
        return self.plotter.screenshot(return_img=True)

    def close(self):
        self.plotter.close()


def bench_case(case: Case, name: str, deformation, size, repeats: int) -> dict:
    """One row: fps of the direct render (unshaded and shaded) and of warp + VTK."""
    lo, hi = deformation.bounds()
    camera = Camera.orbit((lo, hi), 30.0, 20.0, 1.0)
    kw = dict(camera=camera, size=size, mode=case.mode, transfer=case.transfer, step=STEP)

    def direct(shading, stats=None):
        return raycast(case.volume, deformation, shading=shading, stats=stats, **kw)

    picture = direct(False)  # build the program
    stats = RenderStats()
    times, peak = [], 0
    for _ in range(repeats):
        s, p = _peak(lambda: direct(False, stats))  # noqa: B023
        times.append(s)
        peak = max(peak, p)
    shaded = RenderStats()
    direct(True)
    t_shaded = min(_peak(lambda: direct(True, shaded))[0] for _ in range(max(1, repeats // 2)))
    row = {
        "volume": case.name,
        "shape": list(case.volume.shape),
        "deformation": name,
        "mode": case.mode,
        "size": list(size),
        "direct_fps": 1.0 / min(times),
        "direct_shaded_fps": 1.0 / t_shaded,
        "msamples_per_s": stats.msamples_per_second,
        "samples_per_frame": stats.samples / repeats,
        "early_share": stats.early_share,
        "direct_peak_bytes": peak,
        "input_bytes": case.volume.data.nbytes,
    }
    try:
        vtk = VTKFrame(case, camera, size)
    except Exception as exc:  # no off-screen GL: report the direct figures alone
        row["vtk_error"] = f"{type(exc).__name__}: {exc}"
        return row
    try:
        row["image_difference"] = image_difference(vtk(deformation), picture)  # + shaders
        vt, vpeak = [], 0
        for _ in range(repeats):
            s, p = _peak(lambda: vtk(deformation))  # noqa: B023
            vt.append(s)
            vpeak = max(vpeak, p)
    finally:
        vtk.close()
    row.update(vtk_fps=1.0 / min(vt), vtk_peak_bytes=vpeak)
    row["speedup"] = row["direct_fps"] / row["vtk_fps"]
    return row


def image_difference(vtk_rgb: np.ndarray, direct: np.ndarray) -> float:
    """Mean |VTK - direct| over pixels and colour channels, in [0, 1] (black background).

    It shows both sides drew the same picture: the direct RGBA is premultiplied, so its
    colour is its composite over black, as VTK's is.
    """
    return float(np.abs(vtk_rgb[..., :3] / 255.0 - np.clip(direct[..., :3], 0.0, 1.0)).mean())


def run_render_bench(quick: bool = False, repeats: int = 2, out=None) -> list[dict]:
    """Every case x deformation x size; prints a table (to `out`) and returns the rows."""
    import sys

    from ..engine.opencl import get_runtime

    out = out or sys.stdout
    rt = get_runtime()
    desc = rt.description
    print(
        f"device: {desc['device']} ({desc['platform_version']}), "
        f"{desc['compute_units']} compute units; load average {os.getloadavg()[0]:.1f} "
        "(shared machine: both methods run in this process, one after the other)",
        file=out,
    )
    rows = []
    sizes = QUICK_SIZES if quick else SIZES
    for case in cases(quick):
        for name, d in deformations(case.volume).items():
            for size in sizes:
                row = bench_case(case, name, d, size, repeats)
                rows.append(row)
                print(format_row(row), file=out, flush=True)
    for row in rows:
        if row["size"] == [1024, 1024] and "speedup" in row:
            met = "met" if row["speedup"] >= TARGET else "NOT met"
            print(
                f"target >= {TARGET:g}x at 1024² ({row['volume']}, {row['deformation']}): "
                f"{row['speedup']:.2f}x, {met}",
                file=out,
            )
    return rows


def format_row(r: dict) -> str:
    vtk = (
        f"warp+VTK {r['vtk_fps']:6.2f} fps  x{r['speedup']:.2f}  "
        f"|VTK-direct| {r['image_difference']:.4f}"
        if "vtk_fps" in r
        else f"warp+VTK unavailable ({r.get('vtk_error', '')})"
    )
    mem = r["direct_peak_bytes"] / 2**20
    return (
        f"{r['volume']:7s} {'x'.join(map(str, r['shape'])):>11s} {r['deformation']:8s} "
        f"{r['size'][0]}x{r['size'][1]:<5d} direct {r['direct_fps']:6.2f} fps "
        f"(shaded {r['direct_shaded_fps']:5.2f}) {r['msamples_per_s']:6.1f} Msamples/s "
        f"early {100 * r['early_share']:4.1f}%  extra {mem:5.1f} MiB  {vtk}"
    )
