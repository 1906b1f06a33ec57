"""`birffd demo`: warp a 3D Shepp–Logan phantom through the paper's two nets.

For each bundled net (`figure2`, `figure3`) the phantom is placed so that its box is the
net's bounding box (the parameter cube is the input box, so the net deforms exactly that
box), then warped (trilinear intensities, nearest-neighbour labels), its Jacobian
determinant mapped, and before/after pictures rendered. Then one local deformation: a
4x4x4 column lattice on the middle of the phantom's box pushes its interior down along z
(a smooth bump, the centre vertex by 20% of the box height) and leaves everything outside
the lattice untouched (`outside="identity"`). Everything lands in one output
directory with an `index.md` listing it; re-running overwrites the demo's own files
atomically and leaves anything else there alone.
"""

from __future__ import annotations

import contextlib
import os
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from ..io.atomic import atomic_write_text
from ..io.volume import Volume

__all__ = ["DEMO_NETS", "run_demo"]

DEMO_NETS = ("figure2", "figure3")
LOCAL = "local_bump"
LOCAL_REST = ((0.25, 0.25, 0.3), (0.75, 0.75, 0.8))  # the lattice's rest box, box fractions
LOCAL_BUMP = 0.20  # the centre vertex moves down by this fraction of the rest box height
WINDOW_SIZE = (640, 480)
_STEPS_PER_NET = 17  # 3 computations, 5 volume files, 7 renders, 2 ray-marched (_demo_net)
_STEPS_LOCAL = 3  # warp, volume file, picture (see _demo_local)


class _Steps:
    """Times named steps and drives an optional tqdm bar."""

    def __init__(self, total: int, show: bool):
        self.timings: dict[str, float] = {}
        self.bar = None
        if show:
            from tqdm.auto import tqdm

            self.bar = tqdm(total=total, unit="step", leave=False, file=sys.stderr)

    @contextlib.contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        if self.bar is not None:
            self.bar.set_description_str(name)
        t0 = time.perf_counter()
        yield
        self.timings[name] = time.perf_counter() - t0
        if self.bar is not None:
            self.bar.update(1)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _demo_net(
    name: str,
    out: Path,
    phantom: np.ndarray,
    labels: np.ndarray,
    *,
    backend: str,
    device,
    steps: _Steps,
) -> tuple[list[tuple[str, str]], dict]:
    from ..core.lattice import example_path, load_lattice
    from ..core.solver import BirationalFFD
    from ..engine.warp import jacobian_volume, warp_volume
    from ..io.volume_io import write_volume
    from .render import RenderUnavailableError, render_volume, require_offscreen

    ffd = load_lattice(example_path(name))
    lo, hi = ffd.bounds()
    spacing = (hi - lo) / np.array(phantom.shape[::-1], dtype=float)
    origin = lo + spacing / 2
    geom = dict(spacing=tuple(spacing), origin=tuple(origin))
    before = Volume(phantom, **geom, metadata={"description": "3D Shepp-Logan phantom"})
    before_labels = Volume(labels, **geom)
    box = BirationalFFD.identity((lo, hi))
    files: list[tuple[str, str]] = []

    with steps(f"{name}: warp (order 1)"):
        after = warp_volume(before, ffd, order=1, backend=backend, device=device)
    with steps(f"{name}: warp labels (order 0)"):
        after_labels = warp_volume(before_labels, ffd, order=0, backend=backend, device=device)
    with steps(f"{name}: jacobian"):
        jac = jacobian_volume(before, ffd, backend=backend, device=device)

    volumes = [
        (f"{name}_input.nii.gz", before, "input: the phantom filling the net's bounding box"),
        (f"{name}_warped.nii.gz", after, "phantom warped through the net (trilinear)"),
        (f"{name}_warped.vti", after, "the same, as VTK image data (ParaView)"),
        (
            f"{name}_labels_warped.nii.gz",
            after_labels,
            "ellipsoid labels 0-10 warped with order 0 (nearest)",
        ),
        (
            f"{name}_jacobian.nii.gz",
            jac,
            "Jacobian determinant of the deformation on the output grid (0 outside)",
        ),
    ]
    for fname, vol, what in volumes:
        with steps(f"{name}: write {fname}"):
            write_volume(out / fname, vol)
        files.append((fname, what))

    renders = [
        ("before_volume", before, box, "volume", "volume rendering of the input in its box"),
        ("after_volume", after, ffd, "volume", "volume rendering of the warped phantom and net"),
        ("before_slices", before, box, "slices", "three orthogonal slices of the input"),
        ("after_slices", after, ffd, "slices", "three orthogonal slices of the warped phantom"),
        ("before_mip", before, None, "mip", f"{SLAB_MIP} along z, input"),
        ("after_mip", after, None, "mip", f"{SLAB_MIP} along z, warped"),
        (
            "jacobian_slices",
            jac,
            ffd,
            "slices",
            "slices of the Jacobian determinant (blue < 0 < red)",
        ),
    ]
    lim = float(np.abs(jac.data).max()) or 1.0
    try:
        require_offscreen()
    except RenderUnavailableError as exc:
        print(f"birffd demo: skipping the pictures: {exc}", file=sys.stderr)
        renders = [r for r in renders if r[3] == "mip"]  # MIPs need no GL
    for tag, vol, net, style, what in renders:
        fname = f"{name}_{tag}.png"
        if tag.startswith("jacobian"):
            extra = {"cmap": "coolwarm", "clim": (-lim, lim), "scalar_bar": "det J"}
        elif style == "slices":
            extra = {"scalar_bar": "intensity"}
        elif style == "mip":
            vol, extra = slab_mip_window(vol)
        else:
            extra = {}
        with steps(f"{name}: render {fname}"):
            render_volume(vol, out / fname, ffd=net, style=style, window_size=WINDOW_SIZE, **extra)
        files.append((fname, what))
    if backend == "opencl":  # the ray marcher: no GL, no intermediate volume
        files += _raycast_pictures(name, out, before, before_labels, box, ffd, device, steps)
    info = {
        "kind": ffd.kind,
        "input_shape": list(before.shape),
        "output_shape": list(after.shape),
        "jacobian_range": [float(jac.data.min()), float(jac.data.max())],
    }
    return files, info


SLAB_MIP = "maximum intensity projection of the central third (a slab)"
MIP_PERCENTILES = (1.0, 99.5)
"""The MIP pictures' window: these percentiles of the projection's pixels."""


def slab_mip_window(vol: Volume) -> tuple[Volume, dict]:
    """The central third of `vol` along z (a full MIP of the phantom is its bright shell
    everywhere) and `render_volume`'s `clim` for it: `MIP_PERCENTILES` of its projection."""
    nz = vol.shape[0]
    cut = nz // 3 if nz >= 3 else 0
    slab = Volume(np.ascontiguousarray(vol.data[cut : nz - cut]), vol.spacing, vol.origin)
    proj = np.fmax.reduce(slab.data, axis=0)
    proj = proj[np.isfinite(proj)]
    lo, hi = (float(v) for v in np.percentile(proj, MIP_PERCENTILES)) if proj.size else (0, 1)
    return slab, {"clim": (lo, hi if hi > lo else lo + 1.0)}


RAYCAST_SIZE = (512, 768)
"""Each half of the ray-marched side-by-side pictures (1024 x 768 in all)."""


def _raycast_pictures(name, out, before, labels, box, ffd, device, steps) -> list:
    """Input and deformed phantom side by side, ray-marched through the closed form with
    the net drawn over (depth-tested), and the deformed labels in colour."""
    from ..core.camera import Camera
    from ..core.transfer import Transfer
    from ..engine.overlay import draw_net
    from ..engine.raycast import RenderStats, raycast
    from ..io.image import write_image

    lo, hi = (
        np.minimum(*[b.bounds()[0] for b in (box, ffd)]),
        np.maximum(*[b.bounds()[1] for b in (box, ffd)]),
    )
    cam = Camera.orbit((lo, hi), 30.0, 20.0, 1.1)
    tf = Transfer.from_cmap(
        "bone", clim=(0.05, 1.0), opacity=((0.0, 0.0), (0.05, 0.02), (0.3, 0.08), (1.0, 0.6))
    )
    kw = dict(camera=cam, size=RAYCAST_SIZE, background=(0, 0, 0, 1), device=device)
    halves = []
    for deformation, net in ((None, box), (ffd, ffd)):
        stats = RenderStats()
        img = raycast(before, deformation, transfer=tf, stats=stats, **kw)
        halves.append(draw_net(img, net, cam, stats.depth))
    fname, lname = f"{name}_raycast.png", f"{name}_labels_raycast.png"
    with steps(f"{name}: render {fname}"):
        write_image(out / fname, np.concatenate(halves, axis=1))
    with steps(f"{name}: render {lname}"):
        write_image(out / lname, raycast(labels, ffd, mode="labels", **kw))
    return [
        (fname, "ray-marched input and deformed phantom side by side, net drawn over"),
        (lname, "the labels deformed, ray-marched, one colour per label"),
    ]


def local_rest_box(size: int) -> tuple[np.ndarray, np.ndarray]:
    """The bump lattice's rest box (mm) in the phantom's box `[0, size]^3` mm."""
    return tuple(np.asarray(v, dtype=float) * size for v in LOCAL_REST)


def local_bump_lattice(size: int):
    """The demo's column lattice: 4x4x4 cells on `local_rest_box(size)`, interior vertices
    moved down along z by a separable smooth bump (outer faces at rest: the identity
    outside)."""
    from ..core.cells import column_lattice

    lo, hi = local_rest_box(size)
    profile = np.array([0.0, 0.5, 1.0, 0.5, 0.0])
    offsets = -LOCAL_BUMP * (hi[2] - lo[2]) * np.einsum("i,j,k->ijk", profile, profile, profile)
    return column_lattice((lo, hi), (4, 4, 4), offsets=offsets)


def _demo_local(
    out: Path, phantom: np.ndarray, *, backend: str, device, steps: _Steps
) -> tuple[list[tuple[str, str]], dict]:
    """The phantom in 1 mm voxels (the box `[0, n]^3` mm), warped onto its own grid through
    `local_bump_lattice`; the picture is the central x-z slice before and after, side by
    side (z up; no GL)."""
    from ..engine.warp import warp_volume
    from ..io.volume_io import write_volume
    from .render import render_volume

    size = phantom.shape[0]
    before = Volume(
        phantom,
        spacing=(1.0, 1.0, 1.0),
        origin=(0.5, 0.5, 0.5),
        metadata={"description": "3D Shepp-Logan phantom"},
    )
    lat = local_bump_lattice(size)
    with steps(f"{LOCAL}: warp (order 1)"):
        after = warp_volume(before, lat, order=1, like=before, backend=backend, device=device)
    warped = f"{LOCAL}_warped.nii.gz"
    with steps(f"{LOCAL}: write {warped}"):
        write_volume(out / warped, after)
    j = phantom.shape[1] // 2
    gap = np.zeros((phantom.shape[0], 1, max(phantom.shape[2] // 16, 1)), np.float32)
    side = np.concatenate([before.data[::-1, j : j + 1], gap, after.data[::-1, j : j + 1]], axis=2)
    picture = f"{LOCAL}_slices.png"
    with steps(f"{LOCAL}: render {picture}"):
        render_volume(
            Volume(np.ascontiguousarray(side)),
            out / picture,
            style="mip",
            axis="y",
            clim=(0.0, 0.35),
        )  # soft tissue visible, skull saturated
    files = [
        (
            warped,
            "phantom pushed down inside a 4x4x4 column lattice (trilinear), on "
            "the input's grid: bitwise unchanged outside the lattice's rest box",
        ),
        (picture, "central x-z slice before (left) and after (right), z up"),
    ]
    # voxel centres per axis (x, y, z); the rest box is axis-aligned, so "inside" separates
    rlo, rhi = local_rest_box(size)
    centres = [0.5 + np.arange(phantom.shape[2 - m]) for m in range(3)]
    ix, iy, iz = ((c >= rlo[m]) & (c <= rhi[m]) for m, c in enumerate(centres))
    inside = iz[:, None, None] & iy[None, :, None] & ix[None, None, :]
    info = {
        "kind": lat.kind,
        "cells": list(lat.cells),
        "rest_box": [np.round(v, 6).tolist() for v in (rlo, rhi)],
        "shape": list(after.shape),
        "changed_fraction": float(np.mean(after.data != before.data)),
        "unchanged_outside": bool(np.array_equal(after.data[~inside], before.data[~inside])),
    }
    return files, info


def _index_text(
    outdir: Path,
    size: int,
    files: dict,
    info: dict,
    seconds: float,
    backend: str,
    local: tuple[list, dict] | None = None,
) -> str:
    lines = [
        "# birffd demo",
        "",
        f"A {size}³ 3D Shepp–Logan phantom warped through the two nets of González-Mazón & "
        f"Busé (2023), bundled as `figure2` and `figure3` (backend: {backend}; "
        f"{seconds:.1f} s in all).",
        "Each input volume fills its net's bounding box, which is the parameter cube the net "
        "deforms; the output grid covers the deformed region at the input spacing.",
        "",
    ]
    for name, entries in files.items():
        meta = info.get(name, {})
        jr = meta.get("jacobian_range", [0, 0])
        lines += [
            f"## {name} (kind {meta.get('kind', '?')})",
            "",
            f"Output shape (z, y, x) {tuple(meta.get('output_shape', ()))}; Jacobian "
            f"determinant from {jr[0]:.3g} to {jr[1]:.3g} (its sign is the orientation).",
            "",
            "| file | contents |",
            "| --- | --- |",
        ]
        lines += [f"| [{f}]({f}) | {what} |" for f, what in entries]
        lines += [
            "",
            f"![before]({name}_before_volume.png) ![after]({name}_after_volume.png)",
            "",
            "Re-run the warp yourself:",
            "",
            f"    birffd warp {name}_input.nii.gz my_{name}.nii.gz --lattice {name} "
            f"--jacobian my_{name}_jacobian.nii.gz",
            "",
        ]
    if local is not None:
        entries, meta = local
        (rlo, rhi), cells = meta["rest_box"], "x".join(map(str, meta["cells"]))
        lines += [
            f"## {LOCAL} (a local deformation: {cells} column lattice)",
            "",
            f"The phantom in 1 mm voxels, on the box [0, {size}]³ mm; the "
            f"lattice rests on {rlo} .. {rhi} mm and moves only its interior vertices, down "
            f"along z (the centre one by {LOCAL_BUMP:.0%} of the box height), so the warp "
            f"is the identity outside it. Onto the input's own grid: "
            f"{meta['changed_fraction']:.1%} of the voxels changed; every voxel outside the "
            f"rest box bitwise unchanged: {meta['unchanged_outside']}.",
            "",
            "| file | contents |",
            "| --- | --- |",
        ]
        lines += [f"| [{f}]({f}) | {what} |" for f, what in entries]
        lines += ["", f"![before and after]({LOCAL}_slices.png)", ""]
    lines += [f"Written to `{outdir}`.", ""]
    return "\n".join(lines)


def run_demo(
    outdir: str | os.PathLike = "birffd-demo",
    *,
    size: int = 128,
    quiet: bool = False,
    backend: str = "opencl",
    device=None,
    progress: bool | None = None,
) -> dict:
    """Build the phantom, warp it through `figure2` and `figure3` and one local column-lattice
    bump, write volumes, Jacobian maps, renders and `index.md` to `outdir`; return
    `{"outdir", "files", "seconds", "timings", "nets", "local"}`. Prints where things are
    unless `quiet`; `progress` (default: not quiet and stderr is a terminal) shows a tqdm
    bar over the steps.
    """
    from .phantom import shepp_logan_3d, shepp_logan_labels

    size = int(size)
    if size < 4:
        raise ValueError(f"demo size must be at least 4, got {size}")
    out = Path(outdir)
    if out.exists() and not out.is_dir():
        raise ValueError(f"{out}: exists and is not a directory")
    out.mkdir(parents=True, exist_ok=True)
    if progress is None:
        progress = not quiet and sys.stderr.isatty()
    t0 = time.perf_counter()
    steps = _Steps(1 + _STEPS_PER_NET * len(DEMO_NETS) + _STEPS_LOCAL + 1, bool(progress))
    files: dict[str, list[tuple[str, str]]] = {}
    info: dict[str, dict] = {}
    try:
        with steps("phantom"):
            shape = (size, size, size)
            phantom = shepp_logan_3d(shape)
            labels = shepp_logan_labels(shape)
        for name in DEMO_NETS:
            files[name], info[name] = _demo_net(
                name, out, phantom, labels, backend=backend, device=device, steps=steps
            )
        local = _demo_local(out, phantom, backend=backend, device=device, steps=steps)
        seconds = time.perf_counter() - t0
        with steps("index.md"):
            text = _index_text(out, size, files, info, seconds, backend, local)
            atomic_write_text(out / "index.md", text)
    finally:
        steps.close()
    seconds = time.perf_counter() - t0
    listed = (
        ["index.md"]
        + [f for entries in files.values() for f, _ in entries]
        + [f for f, _ in local[0]]
    )
    result = {
        "outdir": str(out),
        "files": [str(out / f) for f in listed],
        "seconds": seconds,
        "timings": dict(steps.timings),
        "nets": info,
        "local": local[1],
    }
    if not quiet:
        warp_s = sum(
            v
            for k, v in steps.timings.items()
            if k.endswith(("(order 1)", "(order 0)", ": jacobian"))
        )
        render_s = sum(v for k, v in steps.timings.items() if ": render " in k)
        print(f"birffd demo: {len(listed)} files in {out}/ (see {out / 'index.md'})")
        for name in DEMO_NETS:
            meta = info[name]
            print(
                f"  {name} (kind {meta['kind']}): {name}_warped.nii.gz/.vti "
                f"{'x'.join(map(str, meta['output_shape']))}, {name}_jacobian.nii.gz, "
                f"{name}_*.png"
            )
        meta = local[1]
        print(
            f"  {LOCAL} ({'x'.join(map(str, meta['cells']))} column lattice): "
            f"{LOCAL}_warped.nii.gz, {LOCAL}_slices.png; {meta['changed_fraction']:.1%} "
            f"of the voxels changed, unchanged outside: {meta['unchanged_outside']}"
        )
        print(
            f"  time {seconds:.1f} s: warps + Jacobians {warp_s:.1f} s, renders "
            f"{render_s:.1f} s, size {size}^3, backend {backend}"
        )
    return result
