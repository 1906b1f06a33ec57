"""Every example runs with --small (as a user would, in a subprocess) and writes sensible output."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import OpenImageIO as oiio

import birffd_cl as b
from birffd_cl.engine.warp import PARAM_ERROR_BOUND
from tests.worldcheck import world_truth

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def run_example(name: str, out: Path, *extra: str) -> str:
    proc = subprocess.run(
        [sys.executable, str(EXAMPLES / name), "--small", "--out", str(out), *extra],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, f"{name} failed:\n{proc.stdout}\n{proc.stderr[-3000:]}"
    return proc.stdout


def read_png(path: Path) -> np.ndarray:
    buf = oiio.ImageBuf(str(path))
    assert not buf.has_error, buf.geterror()
    return buf.get_pixels(oiio.UINT8)


def test_examples_have_docstring_and_main():
    scripts = sorted(EXAMPLES.glob("*.py"))
    assert {p.name for p in scripts} >= {
        "paper_figures.py",
        "mri_nifti.py",
        "frog_labels.py",
        "animation.py",
    }
    for path in scripts:
        text = path.read_text(encoding="utf-8")
        assert text.startswith('"""'), path
        assert 'if __name__ == "__main__":' in text and "--small" in text, path


def test_paper_figures(tmp_path):
    out = run_example("paper_figures.py", tmp_path)
    for fraction in (
        "81326/64389",
        "20881/28561",
        "41134/64389",
        "936662/837057",
        "19/18",
        "361/414",
        "361/351",
    ):
        assert fraction in out
    for name in ("figure2", "figure3"):
        img = read_png(tmp_path / f"{name}.png")
        assert img.shape[:2] == (240, 480)
        # Both colours are drawn: orange (unit weights) left, blue (solved weights) right.
        left, right = img[:, :240, :3].astype(int), img[:, 240:, :3].astype(int)
        assert ((left[..., 0] > 200) & (left[..., 2] < 100)).sum() > 100
        assert ((right[..., 2] > 180) & (right[..., 0] < 120)).sum() > 100


def test_mri_nifti(tmp_path):
    import nibabel as nib

    out = run_example("mri_nifti.py", tmp_path)
    assert "scanner axes (direction matrix) kept: True" in out
    src = nib.load(str(Path(nib.__file__).parent / "tests" / "data" / "anatomical.nii"))
    img = nib.load(str(tmp_path / "anatomical_warped.nii.gz"))
    np.testing.assert_allclose(img.affine[:3, :3], src.affine[:3, :3] * 2.0)  # 4 mm voxels
    assert int(img.header["sform_code"]) == int(src.header["sform_code"])
    data = np.asarray(img.dataobj)
    assert data.dtype == np.int16 and data.max() > 0
    ffd = b.load_lattice(tmp_path / "anatomical_net.json")
    assert ffd.kind == "111"
    # Independent world-space truth: each voxel is the input, trilinearly interpolated at
    # D⁻¹(X) through the input's own affine, rounded to int16 (<= 1/2) up to the kernels'
    # parameter error times the largest step between neighbours.
    vol = b.read_volume(Path(nib.__file__).parent / "tests" / "data" / "anatomical.nii")
    warped = b.read_volume(tmp_path / "anatomical_warped.nii.gz")
    want, valid = world_truth(vol, ffd, warped.affine, warped.shape, order=1)
    step = max(float(np.abs(np.diff(vol.data.astype(float), axis=a)).max()) for a in range(3))
    tol = 0.5 + 3 * PARAM_ERROR_BOUND * max(vol.shape) * step
    assert valid.sum() > 0.2 * valid.size
    assert np.abs(warped.data[valid] - want[valid]).max() <= tol
    for name in ("before", "after"):
        assert read_png(tmp_path / f"anatomical_mip_{name}.png").max() > 0


def test_frog_labels(tmp_path):
    out = run_example("frog_labels.py", tmp_path)
    assert "label set preserved" in out
    counts = json.loads((tmp_path / "frog_labels.json").read_text())
    assert set(counts["before"]) == set(counts["after"]) and len(counts["after"]) > 10
    warped = b.read_volume(tmp_path / "frog_warped.vti")
    assert warped.data.dtype == np.uint8
    assert {str(v) for v in np.unique(warped.data)} == set(counts["before"])


def test_animation(tmp_path):
    out = run_example("animation.py", tmp_path, "--quiet")
    assert "4 ok, 0 skipped, 0 failed" in out
    frames = tmp_path / "frames"
    vols = [b.read_volume(frames / f"frame_{n:04d}.nii.gz") for n in range(4)]
    pngs = [read_png(frames / f"frame_{n:04d}.png") for n in range(4)]
    assert all(v.shape == vols[0].shape for v in vols)
    assert all(p.shape[:2] == (150, 200) and p.max() > 0 for p in pngs)
    assert not np.array_equal(vols[1].data, vols[0].data)
    assert not np.array_equal(pngs[1], pngs[0])
    # Running it again rewrites the same jobs and lattices: every frame is skipped.
    assert "0 ok, 4 skipped" in run_example("animation.py", tmp_path, "--quiet")


def test_itk_check(tmp_path):
    """The README's SimpleITK check: ITK resampling through the exported field equals
    birffd's warp within a few 1e-6 of the value range on the input's and a rotated grid."""
    out = run_example("itk_check.py", tmp_path)
    ratios = [float(v) for v in __import__("re").findall(r"\(([0-9.e+-]+) of the range\)", out)]
    assert len(ratios) == 2 and max(ratios) < 1e-5, out
    assert out.count("both 0 there: True") == 2, out


def test_local_bump(tmp_path):
    """A column lattice bump of anatomical.nii: every voxel outside its rest box is bitwise
    the input's, some inside changed, and the pictures are real images."""
    import re

    out = run_example("local_bump.py", tmp_path)
    assert "unchanged outside: True" in out, out
    changed = float(re.search(r"voxels changed: ([0-9.]+) of", out).group(1))
    assert 0.05 < changed < 0.5, out
    moved = float(re.search(r"maximum displacement: ([0-9.]+) mm", out).group(1))
    assert moved > 2.0, out  # 20% of the rest box's 36 mm height: 7.2 mm
    vol = b.read_volume(
        Path(__import__("nibabel").__file__).parent / "tests" / "data" / "anatomical.nii"
    )
    warped = b.read_volume(tmp_path / "anatomical_bump.nii.gz")
    assert warped.shape == vol.shape and warped.data.dtype == vol.data.dtype
    np.testing.assert_allclose(warped.affine, vol.affine, atol=1e-5)
    assert not np.array_equal(warped.data, vol.data)
    for tag in ("before", "after", "difference"):
        img = read_png(tmp_path / f"anatomical_bump_{tag}.png")
        assert img.shape[0] > 50 and img.shape[1] > 100 and img.std() > 5, tag


def test_flatten_layer(tmp_path):
    """The column lattice flattens the curved layer: its height's standard deviation shrinks
    by at least a factor 3 (measured 2.44 -> 0.21 voxels with --small)."""
    import re

    out = run_example("flatten_layer.py", tmp_path)
    before, after = (
        float(v)
        for v in re.search(r"layer height std: ([0-9.]+) -> ([0-9.]+) voxels", out).groups()
    )
    assert before > 1.5 and after * 3 <= before, out
    assert "0 voxels left at cval" in out, out
    vol = b.read_volume(tmp_path / "oct_input.nii.gz")
    flat = b.read_volume(tmp_path / "oct_flattened.nii.gz")
    assert flat.shape == vol.shape == (32, 48, 48)
    img = read_png(tmp_path / "flatten_layer_profiles.png")
    assert img.shape[0] > 100 and img.shape[1] > 300 and img.std() > 5
