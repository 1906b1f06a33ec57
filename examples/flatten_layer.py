"""Flatten a curved layer of a synthetic OCT-like volume with a column lattice along z.

The volume (64x96x96 (z, y, x) voxels of 1 unit; ``--small``: 32x48x48) holds one bright
layer a few voxels thick whose height is a smooth surface ``z0(x, y) = zc + a sin(...) +
b cos(...)``, over a dim background, all under multiplicative speckle noise. A column
lattice (`birffd_cl.column_lattice`, 8x8x4 cells on the volume's world box) slides its
vertices along z: every vertex of the middle z-planes moves by ``target - z0`` at its own
``(x, y)``, so the columns through the layer are translated by the amount that brings the
layer to the constant height ``target``; the bottom and top faces stay fixed (the cells
between them stretch or squeeze), the side faces move with their columns. The side faces
slide within their own planes, so the deformed region is the box itself and the warp
(``like`` the input) fills every voxel.

The layer's height per column is the argmax along z of the smoothed intensity; the script
prints its standard deviation before and after (``layer height std: A -> B voxels``),
writes both volumes as NIfTI and plots B-scans and height profiles before and after.

    python examples/flatten_layer.py --out flatten_out
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

THICKNESS = 1.5  # the layer's Gaussian half-width, voxels (about 4 voxels bright)


def layer_height(x, y, shape) -> np.ndarray:
    """The layer's height z0(x, y) (world units = voxels) for a volume of `shape`."""
    nz, ny, nx = shape
    return (
        0.5 * nz
        + 0.09 * nz * np.sin(2 * np.pi * x / nx + 0.3)
        + 0.06 * nz * np.cos(2 * np.pi * y / ny - 0.5)
    )


def oct_volume(shape, seed: int = 0) -> np.ndarray:
    """float32 (z, y, x): a bright curved layer over a dim background, with speckle."""
    nz, ny, nx = shape
    z, y, x = np.meshgrid(*(np.arange(n, dtype=float) for n in shape), indexing="ij")
    z0 = layer_height(x, y, shape)
    clean = 0.15 + 0.05 * (z > z0) + np.exp(-0.5 * ((z - z0) / THICKNESS) ** 2)
    speckle = np.random.default_rng(seed).gamma(4.0, 0.25, size=shape)  # mean 1
    return (clean * speckle).astype(np.float32)


def measured_height(data: np.ndarray, smooth: float = 1.5) -> np.ndarray:
    """Per column (y, x): the z of the largest smoothed intensity."""
    from scipy.ndimage import gaussian_filter

    return np.argmax(gaussian_filter(data.astype(np.float64), smooth), axis=0).astype(float)


def flattening_lattice(shape, cells, target: float):
    """Column lattice on the volume's box; middle z-planes moved by target - z0(x, y)."""
    import birffd_cl as b

    lo = np.full(3, -0.5)
    hi = np.array(shape[::-1], dtype=float) - 0.5
    n = np.asarray(cells) + 1
    xv = np.linspace(lo[0], hi[0], n[0])
    yv = np.linspace(lo[1], hi[1], n[1])
    xa, yb = np.meshgrid(xv, yv, indexing="ij")
    offsets = np.zeros(tuple(n))
    offsets[:, :, 1:-1] = (target - layer_height(xa, yb, shape))[:, :, None]
    return b.column_lattice((lo, hi), cells, offsets=offsets), offsets


def plot(path: Path, before, after, h0, h1, target: float, dpi: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    j = before.shape[1] // 2
    x = np.arange(before.shape[2])
    vmax = float(np.percentile(before, 99.5))
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.4), dpi=dpi, layout="constrained")
    for ax, data, h, name in ((axes[0], before, h0, "before"), (axes[1], after, h1, "after")):
        ax.imshow(
            data[:, j, :],
            origin="lower",
            cmap="gray",
            vmin=0,
            vmax=vmax,
            aspect="equal",
            interpolation="nearest",
        )
        ax.plot(x, h[j], color="orange", linewidth=1, label="measured height")
        ax.set_title(f"B-scan y = {j}, {name} (std {h.std():.2f} voxels)", fontsize=9)
        ax.set_xlabel("x")
        ax.set_ylabel("z")
    axes[2].plot(x, h0[j], label=f"before (std {h0.std():.2f})", color="tab:blue")
    axes[2].plot(x, h1[j], label=f"after (std {h1.std():.2f})", color="tab:red")
    axes[2].axhline(target, color="gray", linestyle=":", label=f"target z = {target:g}")
    axes[2].set_xlabel("x")
    axes[2].set_ylabel("layer height z (voxels)")
    axes[2].set_title(f"height profile along x at y = {j}", fontsize=9)
    axes[2].legend(fontsize=8)
    fig.savefig(path)
    plt.close(fig)


def main(argv=None) -> int:
    import birffd_cl as b

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("flatten_out"), help="output directory")
    parser.add_argument(
        "--small", action="store_true", help="a 32x48x48 volume and 6x6x4 cells (for tests)"
    )
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)

    shape = (32, 48, 48) if args.small else (64, 96, 96)
    cells = (6, 6, 4) if args.small else (8, 8, 4)
    vol = b.Volume(
        oct_volume(shape),
        (1.0, 1.0, 1.0),
        (0.0, 0.0, 0.0),
        metadata={"description": "synthetic OCT-like volume, curved layer"},
    )
    target = float(shape[0] // 2)
    lat, offsets = flattening_lattice(shape, cells, target)
    print(
        f"volume (z, y, x) {shape}; lattice {cells[0]}x{cells[1]}x{cells[2]} cells, kind "
        f"{lat.kind}, outside={lat.outside!r}; middle z-planes moved by target - z0 "
        f"({offsets.min():.2f} .. {offsets.max():.2f} voxels), bottom and top faces fixed"
    )

    flat = b.warp_volume(vol, lat, order=1, like=vol)
    b.write_volume(args.out / "oct_input.nii.gz", vol)
    out = b.write_volume(args.out / "oct_flattened.nii.gz", flat)
    holes = int(np.count_nonzero(flat.data == 0))
    print(f"warped onto the input's grid: {flat.shape}, {holes} voxels left at cval")

    h0 = measured_height(vol.data)
    h1 = measured_height(flat.data)
    print(
        f"layer height std: {h0.std():.2f} -> {h1.std():.2f} voxels (mean {h0.mean():.2f} "
        f"-> {h1.mean():.2f}, target {target:g}; max |height - target| "
        f"{np.abs(h0 - target).max():.0f} -> {np.abs(h1 - target).max():.0f})"
    )
    plot(
        args.out / "flatten_layer_profiles.png",
        vol.data,
        flat.data,
        h0,
        h1,
        target,
        dpi=60 if args.small else 110,
    )
    print(
        f"wrote {args.out / 'oct_input.nii.gz'}, {out} and flatten_layer_profiles.png in {args.out}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
