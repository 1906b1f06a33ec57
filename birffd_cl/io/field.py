"""Displacement fields of deformations, for ITK and other field-based tools.

`displacement_field(D, grid)` holds, at every voxel centre `X` of `grid`, the world vector
`D⁻¹(X) - X` from the output point to the input point the warp samples there, so that
resampling the input at `X + field(X)` is `warp_volume(..., like=grid)`.
`write_displacement_field` stores it as ITK reads displacement fields: NIfTI, intent
`NIFTI_INTENT_DISPVECT` (1006), 5D `(x, y, z, 1, 3)`, the grid's affine.

Frames: birffd's world frame is the NIfTI file's (RAS for nibabel), and the components
are written in it. ITK's NIfTI reader (ITK >= 5.4; SimpleITK 2.5) negates the x and y
components of a 3-component intent 1006 image on reading, RAS to LPS
(`NiftiImageIO::ConvertRASDisplacementVectors`, on by default), exactly as it negates
the x and y rows of the affine: `sitk.ReadImage(path, sitk.sitkVectorFloat64)` gives the
same displacement in ITK's LPS frame, `(-dx, -dy, dz)`. (Intent 1007, VECTOR, is not
converted by default; an ITK older than 5.4 does not convert either.)

Grids: ITK takes voxel sizes from the qform's `pixdim`, nibabel (and birffd) from the
sform. A field file whose `pixdim` differs from the reference file's in the last float32
bit is, to ITK, on another grid (1e-7 apart), and ITK's field interpolation then blends the
outside displacement into the voxels next to the deformed region's edge; so the field is
written with its reference file's qform and sform copied bit for bit.
"""

from __future__ import annotations

import os

import numpy as np
from numpy.typing import DTypeLike

from ..core.grid import Grid
from ..core.hints import Deformation
from ..core.lattice_units import in_unit
from ..engine import memory
from ..engine.warp import resolve
from .atomic import atomic_path
from .volume import Volume

NIFTI_INTENT_DISPVECT = 1006
CHUNK_POINTS = 1 << 18
"""Voxels evaluated at a time (the closed form's temporaries are about 600 bytes each)."""
OUTSIDE_FACTOR = 3.0
"""Outside the deformed region every voxel holds the displacement `(s, s, s)` with
`s = OUTSIDE_FACTOR * (1 + R)`, `R` the largest |world coordinate| of the grid's, the rest
boxes' and the input's corners: every coordinate of `X + (s, s, s)` (or of its LPS
mirror) then exceeds `2R`, outside all of them, yet stays small beside the float64 and
float32 precision of ITK's field interpolation."""
_GEOMETRY_FIELDS = (
    "quatern_b",
    "quatern_c",
    "quatern_d",
    "qoffset_x",
    "qoffset_y",
    "qoffset_z",
    "srow_x",
    "srow_y",
    "srow_z",
    "qform_code",
    "sform_code",
)


def _corners(lo, hi) -> np.ndarray:
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    return np.array([np.where(c, hi, lo) for c in np.ndindex(2, 2, 2)])


def outside_displacement(deformation, grid: Grid, input_grid: Grid | None = None) -> float:
    """The component `s` of the displacement `(s, s, s)` outside the deformed region."""
    pts = [grid.corners()] + [_corners(*m.rest_box) for m in deformation.maps]
    if input_grid is not None:
        pts.append(input_grid.corners())
    return OUTSIDE_FACTOR * (1.0 + float(np.abs(np.concatenate(pts)).max()))


def displacement_field(
    deformation: Deformation, grid: Grid | Volume, *, input: Grid | Volume | None = None
) -> Volume:
    """The displacement `D⁻¹(X) - X` at every voxel centre `X` of `grid` (a `Grid`, or a
    `Volume`'s whole grid, direction included): a float64 `Volume` `(z, y, x, 3)`,
    components `(x, y, z)` in birffd's world frame, on that grid.

    `deformation` is a `BirationalFFD` or a chain; a missing rest box is the world box of
    `input` (a `Volume` or `Grid`, the volume to be warped), as in `warp`. Outside the
    deformed region there is no input point: the field is `(s, s, s)`, `s` from
    `outside_displacement` (3 times the scene's extent), never NaN: ITK 5.4's NIfTI reader
    turns NaN into 0, the identity, and would sample the input there. Sent that far, the
    point is outside the input, and ITK's resampler (measured with SimpleITK 2.5:
    `sitk.Resample(input, grid, sitk.DisplacementFieldTransform(field), sitk.sitkLinear,
    cval)`) writes its default value `cval`, as `warp` writes `cval`. Resample on the
    field's own grid: between grid points ITK interpolates the field linearly, so next to
    the region's edge it would blend in the outside displacement. A `grid` read from
    NIfTI is remembered (`metadata["grid_source"]`) for `write_displacement_field`.
    Evaluated in float64 in chunks of planes (`CHUNK_POINTS` voxels at a time).
    """
    g = Grid.of(grid)
    in_grid = None if input is None else Grid.of(input)
    deformation = in_unit(deformation, getattr(input if input is not None else grid, "unit", None))
    if in_grid is None and any(m.rest_box is None for m in getattr(deformation, "maps", ())):
        raise ValueError(
            "the deformation has no rest box: give input= (the volume to be "
            "warped, whose world box it rests on)"
        )
    deformation = resolve(deformation, g if in_grid is None else in_grid)  # fills missing boxes
    far = outside_displacement(deformation, g, in_grid)
    nz, ny, nx = g.shape
    memory.check_allocation(nz * ny * nx * 24, f"the displacement field on {g.shape} (z, y, x)")
    out = np.empty((nz, ny, nx, 3))
    per = max(1, CHUNK_POINTS // (ny * nx))
    for z0 in range(0, nz, per):
        z1 = min(nz, z0 + per)
        x = g.world_points((z0, z1)).reshape(-1, 3)
        d = deformation.deform_inverse(x) - x
        d[~np.all(np.isfinite(d), axis=1)] = far
        out[z0:z1] = d.reshape(z1 - z0, ny, nx, 3)
    meta = getattr(grid, "metadata", None) or {}
    source = meta.get("source") if meta.get("format") == "nifti" else None
    return Volume(out, g.spacing, g.origin, g.direction, {"grid_source": source} if source else {})


def _like_header(like, field: Volume, explicit: bool):
    """The header of NIfTI file `like` if it holds the field's grid (else None, or an error
    for an explicit `like`)."""
    import nibabel as nib

    try:
        img = nib.load(os.fspath(like))
        same = tuple(img.shape[:3]) == field.shape[::-1] and np.allclose(
            img.affine, field.affine, rtol=0, atol=1e-6 * (1 + np.abs(field.affine).max())
        )
    except Exception:
        if explicit:
            raise
        return None
    if not same and explicit:
        raise ValueError(f"like={os.fspath(like)!r} is not on the field's grid")
    return img.header if same else None


def write_displacement_field(
    path: str | os.PathLike,
    field: Volume,
    *,
    dtype: DTypeLike = np.float64,
    like: str | os.PathLike | None = None,
    overwrite: bool = True,
) -> str:
    """Write `field` (`displacement_field`'s `Volume`) as an ITK displacement field: NIfTI
    (`.nii`, `.nii.gz`), intent 1006, shape `(x, y, z, 1, 3)`, `dtype` float64 or float32,
    components as they are (birffd's = the file's RAS frame; ITK reads them as LPS, see
    the module docstring). The grid is that of NIfTI file `like` (default: the file the
    field's grid was read from, if any, and if it still holds that grid), its qform and
    sform copied bit for bit so that ITK sees the same grid; else the field's affine as
    sform and qform (scanner). Atomic; returns the path written."""
    import nibabel as nib

    from .volume_io import VolumeFileError

    name = os.fspath(path)
    if not name.lower().endswith((".nii", ".nii.gz")):
        raise VolumeFileError(name, "a displacement field is written as NIfTI (.nii, .nii.gz)")
    dtype = np.dtype(dtype)
    if dtype not in (np.float64, np.float32):
        raise ValueError(f"dtype must be float64 or float32, got {dtype}")
    data = np.asarray(field.data)
    if data.ndim != 4 or data.shape[3] != 3:
        raise ValueError(f"a displacement field is (z, y, x, 3), got shape {data.shape}")
    if not np.all(np.isfinite(data)):
        raise ValueError("the displacement field has non-finite vectors (ITK reads NaN as 0)")
    auto = like is None
    like = field.metadata.get("grid_source") if auto else like
    ref = None if like is None else _like_header(like, field, explicit=not auto)
    img = nib.Nifti1Image(
        data.astype(dtype, copy=False).transpose(2, 1, 0, 3)[:, :, :, None], field.affine
    )
    hdr = img.header
    hdr.set_intent(NIFTI_INTENT_DISPVECT, (), "DISPVECT")
    hdr.set_xyzt_units("mm", "sec")
    img.set_sform(field.affine, code=1)
    img.set_qform(field.affine, code=1)
    if ref is not None:
        for key in _GEOMETRY_FIELDS:
            hdr[key] = ref[key]
        hdr["pixdim"][:4] = ref["pixdim"][:4]
        hdr.set_xyzt_units(ref.get_xyzt_units()[0], "sec")
    with atomic_path(name, overwrite=overwrite) as tmp:
        nib.save(img, str(tmp))
    return name
