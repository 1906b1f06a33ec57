"""Push one region of a real MRI inward with a column lattice; leave the rest untouched.

The volume is nibabel's bundled test image ``anatomical.nii`` (an int16 T1 scan, 2 mm
voxels, x stored flipped). A 4x4x4 column lattice (`birffd_cl.column_lattice`) rests on a
sub-box of the volume's world box; only its interior vertices move, down along z, by a
smooth bump (the centre vertex by 20% of the box height, its neighbours by half that), so
the outer faces stay at rest and the deformation is the identity outside the lattice
(``outside="identity"``). Every cell is birational, so the warp undoes it in closed form per
voxel. The warp is onto the input's own grid (``like=vol``); the script checks that every
voxel outside the lattice's rest box is bitwise the input's, prints the fraction of voxels
that changed and the largest displacement, and writes the warped NIfTI and before / after /
difference slices (x-z and y-z planes through the bump) as PNGs.

    python examples/local_bump.py --out bump_out
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np

CELLS = (4, 4, 4)
BUMP = 0.20  # the centre vertex moves down by this fraction of the rest box's height
PROFILE = np.array([0.0, 0.5, 1.0, 0.5, 0.0])  # per axis, over the 5 vertices of 4 cells


def mri_path() -> str:
    import nibabel

    return os.path.join(os.path.dirname(nibabel.__file__), "tests", "data", "anatomical.nii")


def rest_box(world_lo: np.ndarray, world_hi: np.ndarray, spacing) -> tuple:
    """A sub-box of the volume's world box: the middle ~60% in x and y, the upper ~70% in
    z, with faces on voxel boundaries (half-way between voxel centres)."""
    lo = world_lo + np.array([0.2, 0.2, 0.25]) * (world_hi - world_lo)
    hi = world_hi - np.array([0.2, 0.2, 0.05]) * (world_hi - world_lo)
    step = np.asarray(spacing, dtype=float)
    return tuple(world_lo + np.round((v - world_lo) / step) * step for v in (lo, hi))


def bump_offsets(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """z offsets (L+1, M+1, N+1): a separable smooth bump, 0 on the outer faces."""
    height = float(hi[2] - lo[2])
    return -BUMP * height * np.einsum("i,j,k->ijk", PROFILE, PROFILE, PROFILE)


def save_slices(
    path: Path, images: dict, title: str, *, cmap: str, clim, dpi: int, box: dict
) -> None:
    """Two panels (x-z and y-z planes through the bump centre), z up, the rest box drawn."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    fig, axes = plt.subplots(1, 2, figsize=(8, 3.2), dpi=dpi, layout="constrained")
    for ax, (name, img) in zip(axes, images.items(), strict=True):
        shown = ax.imshow(
            img,
            origin="lower",
            cmap=cmap,
            vmin=clim[0],
            vmax=clim[1],
            interpolation="nearest",
            aspect="equal",
        )
        (c0, c1), (r0, r1) = box[name]
        ax.add_patch(
            Rectangle(
                (c0 - 0.5, r0 - 0.5),
                c1 - c0 + 1,
                r1 - r0 + 1,
                fill=False,
                edgecolor="orange",
                linewidth=1,
            )
        )
        ax.set_title(name, fontsize=9)
        ax.set_xlabel(f"{name[0]} index")
    axes[0].set_ylabel("z index")
    fig.colorbar(shown, ax=list(axes), shrink=0.9)
    fig.suptitle(title, fontsize=10)
    fig.savefig(path)
    plt.close(fig)


def main(argv=None) -> int:
    import birffd_cl as b

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("bump_out"), help="output directory")
    parser.add_argument(
        "--small", action="store_true", help="smaller pictures (for tests); the warp is the same"
    )
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)

    vol = b.read_volume(mri_path())
    grid = b.Grid.of(vol)
    world_lo, world_hi = grid.world_box()
    lo, hi = rest_box(np.asarray(world_lo), np.asarray(world_hi), vol.spacing)
    print(
        f"input {mri_path()}: shape (z, y, x) {vol.shape}, {vol.data.dtype}, "
        f"world box {np.round(world_lo, 2).tolist()} .. {np.round(world_hi, 2).tolist()}"
    )
    print(f"rest box {lo.tolist()} .. {hi.tolist()} mm, {CELLS[0]}x{CELLS[1]}x{CELLS[2]} cells")

    offsets = bump_offsets(lo, hi)
    lat = b.column_lattice((lo, hi), CELLS, offsets=offsets)
    print(
        f"lattice: kind {lat.kind}, outside={lat.outside!r}, centre vertex moved by "
        f"{offsets.min():.2f} mm along z ({BUMP:.0%} of the box height {hi[2] - lo[2]:g} mm)"
    )

    warped = b.warp_volume(vol, lat, order=1, like=vol)
    out = b.write_volume(args.out / "anatomical_bump.nii.gz", warped)
    assert warped.shape == vol.shape and warped.data.dtype == vol.data.dtype

    x = grid.world_points()  # (z, y, x, 3) world voxel centres
    inside = np.all((x >= lo) & (x <= hi), axis=-1)
    changed = warped.data != vol.data
    unchanged_outside = bool(np.array_equal(warped.data[~inside], vol.data[~inside]))
    print(
        f"voxels changed: {changed.mean():.4f} of {changed.size} "
        f"({changed.sum()} voxels; {inside.mean():.4f} of the voxels lie in the rest box)"
    )
    print(
        f"unchanged outside: {unchanged_outside} (every voxel outside the rest box is "
        "bitwise the input's)"
    )
    if not unchanged_outside:
        raise SystemExit("the lattice changed voxels outside its rest box")

    # The displacement D(x) - x, sampled densely in the rest box (zero outside).
    g = [np.linspace(lo[m], hi[m], 33) for m in range(3)]
    pts = np.stack(np.meshgrid(*g, indexing="ij"), axis=-1).reshape(-1, 3)
    disp = lat.deform(pts) - pts
    mags = np.linalg.norm(disp, axis=1)
    worst = pts[np.argmax(mags)]
    print(
        f"maximum displacement: {mags.max():.2f} mm (at {np.round(worst, 1).tolist()}; "
        f"{mags.max() / vol.spacing[2]:.2f} voxels), in-plane part "
        f"{np.abs(disp[:, :2]).max():.2g} mm"
    )

    # Slices through the voxel nearest the bump's centre.
    centre = (lo + hi) / 2
    k, j, i = np.unravel_index(np.argmin(np.linalg.norm(x - centre, axis=-1)), vol.shape)
    zs, ys, xs = (
        np.flatnonzero(inside.any(axis=tuple(a for a in range(3) if a != ax))) for ax in range(3)
    )
    box = {
        "x-z plane": ((xs[0], xs[-1]), (zs[0], zs[-1])),
        "y-z plane": ((ys[0], ys[-1]), (zs[0], zs[-1])),
    }

    def planes(data):
        return {"x-z plane": data[:, j, :], "y-z plane": data[:, :, i]}

    before = vol.data.astype(np.float32)
    after = warped.data.astype(np.float32)
    diff = after - before
    dpi = 60 if args.small else 120
    vmax = float(np.percentile(before, 99.5))
    lim = float(np.abs(diff).max()) or 1.0
    pictures = [
        ("before", planes(before), "gray", (0.0, vmax)),
        ("after", planes(after), "gray", (0.0, vmax)),
        ("difference", planes(diff), "coolwarm", (-lim, lim)),
    ]
    for tag, images, cmap, clim in pictures:
        save_slices(
            args.out / f"anatomical_bump_{tag}.png",
            images,
            f"anatomical.nii, {tag} (rest box in orange; y index {j}, x index {i})",
            cmap=cmap,
            clim=clim,
            dpi=dpi,
            box=box,
        )
    print(f"wrote {out} and anatomical_bump_{{before,after,difference}}.png in {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
