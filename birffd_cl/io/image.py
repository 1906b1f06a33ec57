"""Rendered images to files through OpenImageIO: PNG 8/16-bit, EXR float with alpha.

RGBA images are float `(H, W, 4)` with premultiplied (associated) alpha, as `raycast`
returns them: OpenEXR stores that as it is; OpenImageIO turns it into PNG's unassociated
alpha on writing. Value images `(H, W)` (a MIP) go to EXR as one float channel, NaN kept;
to PNG as grey over `clim` (default their finite range), NaN black.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .atomic import atomic_path

IMAGE_SUFFIXES = (".png", ".exr", ".tif", ".tiff")


def _format(suffix: str, bits: int | None):
    import OpenImageIO as oiio

    if suffix == ".exr":
        if bits not in (None, 16, 32):
            raise ValueError(f"EXR stores 16- or 32-bit floats, got bits={bits}")
        return oiio.HALF if bits == 16 else oiio.FLOAT
    if bits not in (None, 8, 16):
        raise ValueError(f"{suffix} images are 8 or 16 bits per channel, got bits={bits}")
    return oiio.UINT16 if bits == 16 else oiio.UINT8


def grey(values: np.ndarray, clim=None) -> np.ndarray:
    """Values `(H, W)` scaled to [0, 1] over `clim` (default their finite range), NaN 0."""
    v = np.asarray(values, dtype=np.float64)
    finite = v[np.isfinite(v)]
    if clim is None:
        lo, hi = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
    else:
        lo, hi = (float(c) for c in clim)
    hi = hi if hi > lo else lo + 1.0
    with np.errstate(invalid="ignore"):
        out = np.clip((v - lo) / (hi - lo), 0.0, 1.0)
    return np.nan_to_num(out, nan=0.0).astype(np.float32)


def write_image(path, image: np.ndarray, *, bits: int | None = None, clim=None) -> Path:
    """Write a rendered image atomically (a temp file beside `path`, then renamed): PNG or
    TIFF at `bits` 8 (default) or 16, EXR float (32, default, or 16: half). `clim` scales
    a value image for PNG/TIFF."""
    import OpenImageIO as oiio

    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in IMAGE_SUFFIXES:
        raise ValueError(f"{path}: image files are {', '.join(IMAGE_SUFFIXES)}, got {suffix!r}")
    img = np.asarray(image, dtype=np.float32)
    if img.ndim == 2:
        img = img if suffix == ".exr" else grey(img, clim)
        img = img[:, :, None]
    if img.ndim != 3 or img.shape[2] not in (1, 3, 4):
        raise ValueError(f"an image is (H, W), (H, W, 3) or (H, W, 4), got {img.shape}")
    h, w, c = img.shape
    fmt = _format(suffix, bits)
    if suffix != ".exr":
        img = np.clip(np.nan_to_num(img, nan=0.0), 0.0, 1.0)
    spec = oiio.ImageSpec(w, h, c, fmt)
    if c == 4:
        spec.alpha_channel = 3
        spec.channelnames = ("R", "G", "B", "A")
    with atomic_path(path) as tmp:
        out = oiio.ImageOutput.create(str(tmp))
        if out is None:
            raise RuntimeError(f"OpenImageIO cannot write {suffix} files: {oiio.geterror()}")
        if not out.open(str(tmp), spec):
            raise RuntimeError(f"OpenImageIO cannot open {path}: {out.geterror()}")
        try:
            if not out.write_image(np.ascontiguousarray(img)):
                raise RuntimeError(f"OpenImageIO failed writing {path}: {out.geterror()}")
        finally:
            out.close()
    return path


def read_image(path) -> np.ndarray:
    """An image file as float32 `(H, W, C)` (for tests and checks)."""
    import OpenImageIO as oiio

    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise ValueError(f"{path}: cannot read: {oiio.geterror()}")
    try:
        return np.asarray(inp.read_image(oiio.FLOAT), dtype=np.float32)
    finally:
        inp.close()
