"""Check birffd against ITK: SimpleITK resamples through an exported displacement field.

Uses nibabel's bundled `anatomical.nii` (x flipped, affine diag(-2, 2, 2)) and a bent
hexahedral net on its world box. For two output grids, the input's own and a rotated,
axis-permuted, flipped one, it runs

    birffd warp anatomical.nii out.nii.gz --lattice net.json --like REF --order 1
    birffd export-field net.json field.nii.gz --like REF --input anatomical.nii

then `sitk.Resample(input, REF, sitk.DisplacementFieldTransform(field), sitk.sitkLinear,
0.0)`, and prints the largest difference over the voxels inside the deformed region and
whether both write 0 where no input point maps. Needs SimpleITK (`pip install
SimpleITK`, part of the `test` extra).

    python examples/itk_check.py [--out itk-check]
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np

# Parameter-space planes (c, a, b, d): c + a s + b t + d u = 0, tilted off the cube's faces.
BENT_PLANES = (
    (0.0, 1.0, 0.0, -0.061),
    (-1.0, 1.0, -0.083, 0.0),
    (0.031, 0.0, 1.0, 0.0),
    (-1.0, 0.052, 1.0, 0.0),
    (0.0, 0.0, -0.043, 1.0),
    (-1.053, -0.1, 0.0, 1.0),
)


def mri_path() -> str:
    import nibabel

    return os.path.join(os.path.dirname(nibabel.__file__), "tests", "data", "anatomical.nii")


def bent_net(lo: np.ndarray, hi: np.ndarray):
    """The planes above, carried from the parameter cube onto the world box `(lo, hi)`."""
    from birffd_cl import from_planes

    h = np.eye(4)
    h[1:, 0], h[1:, 1:] = lo, np.diag(hi - lo)
    return from_planes(*[np.linalg.inv(h).T @ np.asarray(p) for p in BENT_PLANES])


def rotated_grid(ffd, spacing=(1.7, 2.3, 1.9)):
    """A grid rotated 25° about (1, 0.5, 0.3), index axes permuted and y flipped, covering
    the deformed region."""
    import birffd_cl as b

    axis = np.array([1.0, 0.5, 0.3]) / np.linalg.norm([1.0, 0.5, 0.3])
    k = np.cross(np.eye(3), axis)
    rot = np.eye(3) + np.sin(0.436) * k + (1 - np.cos(0.436)) * k @ k
    perm = np.array([[0.0, 0, 1], [1, 0, 0], [0, 1, 0]])
    direction = rot @ perm @ np.diag([1.0, -1.0, 1.0])
    return b.Grid.covering(*ffd.bounds(direction), spacing, direction)


def check(ffd, lattice: Path, ref: str, out: Path, eps: float = 2e-6) -> dict:
    """Warp with birffd, resample with SimpleITK through the field; compare on `ref`."""
    import SimpleITK as sitk

    import birffd_cl as b
    from birffd_cl.apps.cli import main as cli

    warped, field = out / f"{Path(ref).stem.split('.')[0]}_warped.nii.gz", out / "field.nii.gz"
    assert (
        cli(
            [
                "-q",
                "warp",
                mri_path(),
                str(warped),
                "--lattice",
                str(lattice),
                "--like",
                ref,
                "--order",
                "1",
                "--dtype",
                "float32",
            ]
        )
        == 0
    )
    assert (
        cli(["-q", "export-field", str(lattice), str(field), "--like", ref, "--input", mri_path()])
        == 0
    )
    image = sitk.ReadImage(mri_path(), sitk.sitkFloat64)
    tx = sitk.DisplacementFieldTransform(sitk.ReadImage(str(field), sitk.sitkVectorFloat64))
    itk = sitk.GetArrayFromImage(
        sitk.Resample(image, sitk.ReadImage(ref), tx, sitk.sitkLinear, 0.0)
    )
    ours = sitk.GetArrayFromImage(sitk.ReadImage(str(warped))).astype(float)
    grid = b.Grid.of(b.read_volume(ref))
    p = ffd.inverse(grid.world_points().reshape(-1, 3)).reshape(grid.shape + (3,))
    with np.errstate(invalid="ignore"):
        inside = np.all((p >= eps) & (p <= 1 - eps), axis=-1)
        outside = np.any((p < -eps) | (p > 1 + eps), axis=-1)
    return {
        "shape": grid.shape,
        "inside": int(inside.sum()),
        "max_diff": float(np.abs(itk - ours)[inside].max()),
        "outside": int(outside.sum()),
        "outside_zero": bool(np.all(itk[outside] == 0) and np.all(ours[outside] == 0)),
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("itk-check"), help="output directory")
    parser.add_argument(
        "--small",
        action="store_true",
        help="accepted for the example tests (the check is small already)",
    )
    args = parser.parse_args(argv)
    try:
        import SimpleITK as sitk
    except ImportError:
        raise SystemExit("this check needs SimpleITK: pip install SimpleITK") from None
    import birffd_cl as b
    from birffd_cl.engine.warp import resolve

    args.out.mkdir(parents=True, exist_ok=True)
    volume = b.read_volume(mri_path())
    lo, hi = b.Grid.of(volume).world_box()
    ffd = resolve(bent_net(lo, hi), b.Grid.of(volume))
    lattice = b.save_lattice(args.out / "net.json", bent_net(lo, hi), name="bent box")
    grid = rotated_grid(ffd)
    ref = b.write_volume(
        args.out / "rotated_ref.nii.gz",
        b.Volume(np.zeros(grid.shape, np.uint8), grid.spacing, grid.origin, grid.direction),
    )
    value_range = float(np.ptp(volume.data))
    print(
        f"{sitk.Version.VersionString()} (ITK {sitk.Version.ITKVersionString()}); "
        f"input {mri_path()} {volume.shape} (z, y, x), values spanning {value_range:g}; "
        f"net kind {ffd.kind}"
    )
    worst = 0.0
    for name, ref_path in (("the input's grid", mri_path()), ("a rotated grid", str(ref))):
        r = check(ffd, lattice, ref_path, args.out)
        worst = max(worst, r["max_diff"])
        print(
            f"REF = {name} {r['shape']}: {r['inside']} voxels inside the deformed region, "
            f"max |SimpleITK - birffd| = {r['max_diff']:.3g} "
            f"({r['max_diff'] / value_range:.1e} of the range); {r['outside']} outside, "
            f"both 0 there: {r['outside_zero']}"
        )
        if not r["outside_zero"]:
            raise SystemExit("SimpleITK and birffd disagree outside the deformed region")
    print(f"max difference {worst:.3g}; files in {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
