"""Warp a real MRI volume in its scanner space and save it as NIfTI with its affine kept.

The volume is nibabel's bundled test image ``anatomical.nii`` (an int16 T1 scan, 2 mm
voxels, the x axis flipped in its scanner-space affine). The control net is built around
the volume's box *in scanner coordinates*: six planes close to the box faces, gently tilted
and moved (a bent hexahedron, `from_planes`), so φ is a mild birational deformation of the
volume. `warp_volume` resamples it; the output keeps the input's direction matrix (the
scanner axes) and NIfTI sform/qform codes, and the affine printed for the input and the
output differ only by the new voxel size and origin of the grid that covers the deformed
volume. Also writes the lattice (JSON) and maximum intensity projections before and after.

    python examples/mri_nifti.py --out mri_out
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np

# Parameter-space planes (c, a, b, d): c + a s + b t + d u = 0; near the faces of [0, 1]^3.
BENT_PLANES = (
    (0.0, 1.0, 0.0, -0.06),  # Σ0: s = 0.06 u
    (-1.0, 1.0, -0.08, 0.0),  # Σ1: s = 1 + 0.08 t
    (0.03, 0.0, 1.0, 0.0),  # T0: t = -0.03
    (-1.0, 0.05, 1.0, 0.0),  # T1: t = 1 - 0.05 s
    (0.0, 0.0, -0.04, 1.0),  # Υ0: u = 0.04 t
    (-1.05, -0.1, 0.0, 1.0),  # Υ1: u = 1.05 + 0.1 s
)


def mri_path() -> str:
    import nibabel

    return os.path.join(os.path.dirname(nibabel.__file__), "tests", "data", "anatomical.nii")


def parameter_to_world(volume) -> np.ndarray:
    """Homogeneous 4x4 `H`: `(1, x, y, z) = H @ (1, s, t, u)` for the volume's box.

    Parameter `p` is at continuous voxel index `p * n - 1/2` (voxel centres at
    `(i + 1/2) / n`), placed in world space by the volume's affine.
    """
    n = np.array(volume.shape[::-1], dtype=float)
    lin = volume.affine[:3, :3]
    h = np.eye(4)
    h[1:, 1:] = lin * n[None, :]
    h[1:, 0] = volume.affine[:3, 3] - lin @ np.full(3, 0.5)
    return h


def bent_net(volume):
    """A gently bent hexahedral net on the volume's box, in scanner coordinates."""
    from birffd_cl import from_planes

    h_inv = np.linalg.inv(parameter_to_world(volume))
    # A plane pi in parameter space is h_inv.T @ pi in world space.
    return from_planes(*[h_inv.T @ np.asarray(p) for p in BENT_PLANES])


def main(argv=None) -> int:
    import nibabel as nib

    import birffd_cl as b
    from birffd_cl.apps.render import render_volume

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("mri_out"), help="output directory")
    parser.add_argument("--small", action="store_true", help="coarse 4 mm output grid (for tests)")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)

    volume = b.read_volume(mri_path())
    np.set_printoptions(precision=4, suppress=True)
    print(
        f"input  {mri_path()}: shape (z, y, x) {volume.shape}, {volume.data.dtype}, "
        f"spacing {volume.spacing}"
    )
    print("input affine (scanner space):\n", volume.affine)

    ffd = bent_net(volume)
    lattice = b.save_lattice(
        args.out / "anatomical_net.json",
        ffd,
        name="bent box",
        units="mm",
        description="gently bent hexahedron around anatomical.nii",
    )
    print(f"net: kind {ffd.kind}, weights {ffd.weights.ravel().round(4).tolist()}")
    corners = ffd.control_points.reshape(8, 3)
    print(f"net corners (scanner mm) from {corners.min(axis=0)} to {corners.max(axis=0)}")

    spacing = 4.0 if args.small else 1.0
    warped = b.warp_volume(volume, ffd, order=1, output_spacing=spacing)
    out = b.write_volume(args.out / "anatomical_warped.nii.gz", warped)
    print(
        f"output {out}: shape (z, y, x) {warped.shape}, {warped.data.dtype}, "
        f"spacing {warped.spacing}"
    )
    print("output affine:\n", warped.affine)

    saved = nib.load(str(out))
    original = nib.load(mri_path())
    same_axes = np.allclose(
        saved.affine[:3, :3] / np.asarray(warped.spacing),
        original.affine[:3, :3] / np.asarray(volume.spacing),
        atol=1e-6,
    )
    codes = (int(saved.header["sform_code"]), int(saved.header["qform_code"]))
    codes_in = (int(original.header["sform_code"]), int(original.header["qform_code"]))
    print(
        f"written file's affine matches the output volume: "
        f"{np.allclose(saved.affine, warped.affine, atol=1e-4)}"
    )
    print(
        f"scanner axes (direction matrix) kept: {same_axes}; sform/qform codes "
        f"{codes} (input {codes_in})"
    )
    if not same_axes or codes != codes_in:
        raise SystemExit("the output lost the scanner-space orientation")

    for name, vol in (("before", volume), ("after", warped)):
        render_volume(vol, args.out / f"anatomical_mip_{name}.png", style="mip", axis="z")
    print(f"wrote {lattice}, {out} and MIPs in {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
