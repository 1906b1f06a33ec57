"""The control net (or a lattice's cell edges) drawn over a ray-marched image, with depth.

Net edges are straight in world space (along one parameter the map is rational linear:
the image of a cube edge is the segment between its two control points), so each is a
segment between neighbouring vertices. A segment is sampled every half pixel, projected
through the camera, and each sample compared with the render's depth at its pixel
(`RenderStats.depth`: where the ray's opacity first reached 1/2): in front it is drawn
opaque, behind the volume it shows through at `behind` opacity.
"""

from __future__ import annotations

import numpy as np

from ..core.camera import Camera, check_size
from ..core.hints import Colour, Deformation


def net_segments(deformation) -> np.ndarray:
    """World segments `(n, 2, 3)` of a map's, a lattice's or a chain's nets."""
    maps = getattr(deformation, "maps", None) or [deformation]
    out = []
    for m in maps:
        cp = np.asarray(m.control_points, dtype=float)
        for axis in range(3):
            a = np.moveaxis(cp, axis, 0)
            out.append(np.stack([a[:-1], a[1:]], axis=-2).reshape(-1, 2, 3))
    return np.concatenate(out)


def project(camera: Camera, size, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates `(n, 2)` (column j, row i; pixel centres at integers) and depth
    (world distance along the pixel's ray from its start, as the marcher's) of points."""
    eye, p00, du, dv = camera.pixel_grid(check_size(size))
    fwd, right, up = camera.basis()
    su, sv = np.linalg.norm(du), np.linalg.norm(dv)
    if camera.parallel_projection:
        rel = points - p00
        depth = (points - eye) @ fwd
        return np.stack([rel @ right / su, -(rel @ up) / sv], axis=1), depth
    v = points - eye
    z = v @ fwd
    with np.errstate(divide="ignore", invalid="ignore"):
        x, y = (v @ right) / z, (v @ up) / z
    base = p00 - eye
    j = (x - base @ right) / su
    i = -(y - base @ up) / sv
    depth = np.where(z > 0, np.linalg.norm(v, axis=1), np.nan)
    return np.stack([j, i], axis=1), depth


def draw_net(
    image: np.ndarray,
    deformation: Deformation,
    camera: Camera,
    depth: np.ndarray,
    *,
    color: Colour = (1.0, 0.8, 0.2),
    behind: float = 0.3,
) -> np.ndarray:
    """A copy of `image` (`raycast`'s premultiplied RGBA) with the nets of `deformation`
    drawn over it, one pixel wide; `depth` is the render's (`RenderStats.depth`)."""
    img = np.array(image, dtype=np.float32, copy=True)
    if img.ndim != 3 or img.shape[2] != 4 or depth.shape != img.shape[:2]:
        raise ValueError(f"need an (H, W, 4) image and its (H, W) depth, got {img.shape}")
    h, w = img.shape[:2]
    seg = net_segments(deformation)
    ends, _ = project(camera, (w, h), seg.reshape(-1, 3))
    ends = ends.reshape(-1, 2, 2)
    lengths = np.nan_to_num(np.linalg.norm(ends[:, 1] - ends[:, 0], axis=1), nan=0.0)
    colour = np.array([*color, 1.0], np.float32)
    counts = np.minimum(np.ceil(2 * lengths).astype(int) + 1, 8 * (w + h))
    for s, n in zip(seg, counts, strict=True):
        u = np.linspace(0.0, 1.0, max(int(n), 2))[:, None]
        pts = s[0] + u * (s[1] - s[0])
        px, d = project(camera, (w, h), pts)
        j, i = np.rint(px[:, 0]), np.rint(px[:, 1])
        ok = np.isfinite(d) & (j >= 0) & (j < w) & (i >= 0) & (i < h)
        j, i, d = j[ok].astype(int), i[ok].astype(int), d[ok]
        _, first = np.unique(i * w + j, return_index=True)  # each pixel once per segment
        j, i, d = j[first], i[first], d[first]
        a = np.where(d <= depth[i, j], 1.0, behind)[:, None].astype(np.float32)
        img[i, j] = a * colour + (1 - a) * img[i, j]
    return img
