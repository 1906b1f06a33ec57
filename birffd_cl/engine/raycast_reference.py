"""The numpy float64 reference of the ray marcher, mirroring `kernels/raycast.cl`.

Same names and steps as the kernel: rays from `RenderSetup`, `ray_samples` (the box,
then stage 0's faces, widened by one step), samples `t_k = (k + u) * step` (`u` the
pixel's jitter, `RenderSetup.offsets`) mapped by the warp's
float64 mirror (`WarpMap.params`), interpolated by `reference`'s samplers, read through
the transfer table, shaded and composited front to back. All rays advance together, one
sample index `k` at a time, so it is for small images.
"""

from __future__ import annotations

import numpy as np

from ..core import closed_form
from ..core.transfer import table_lookup
from . import reference
from .raycast import EARLY_BIT, ISO_REFINE, RenderSetup

AMBIENT, DIFFUSE, SPECULAR, SHININESS = 0.25, 0.75, 0.3, 24
"""Headlight Phong terms (raycast.cl's AMBIENT, DIFFUSE, SPECULAR, SHININESS)."""
MAP_STEP = 0.5
"""Frame voxels of the central differences of the map (the Jacobian `J` of `f(x)`)."""


def to_input(setup: RenderSetup, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Continuous input indices of frame points `(n, 3)` and where they sample the input."""
    if setup.wmap is None:
        hi = setup.n_box - 0.5
        return x, np.all((x >= -0.5) & (x <= hi), axis=1)
    _, f, ok = setup.wmap.params(x, "constant")
    return f, ok


def value_at(setup: RenderSetup, f: np.ndarray) -> np.ndarray:
    src = setup.data[..., None]
    full = src.shape[2::-1]
    with np.errstate(invalid="ignore"):
        return reference.SAMPLERS[setup.order](src, (0, 0, 0), full, f + setup.pad)[:, 0]


def lookup(setup: RenderSetup, values: np.ndarray) -> np.ndarray:
    return table_lookup(setup.table, setup.transfer.range_args(), values, setup.transfer.labels)


def field_at(setup: RenderSetup, f: np.ndarray) -> np.ndarray:
    """The scalar whose gradient is the normal: the value, or a label's opacity (0/1)."""
    v = value_at(setup, f)
    if setup.mode == "labels":
        return (lookup(setup, v)[:, 3] > 0).astype(float)
    return v


def frame_gradient(setup: RenderSetup, x: np.ndarray, f: np.ndarray) -> np.ndarray:
    """`Jᵀ ∇f` in frame-index coordinates, as raycast.cl's `frame_gradient`."""
    eye = np.eye(3)
    gf = np.stack(
        [(field_at(setup, f + eye[a]) - field_at(setup, f - eye[a])) / 2 for a in range(3)], 1
    )
    if setup.wmap is None:
        return gf
    h = MAP_STEP
    g = np.zeros_like(gf)
    for j in range(3):
        fp, okp = to_input(setup, x + h * eye[j])
        fm, okm = to_input(setup, x - h * eye[j])
        col = np.zeros_like(f)
        both, only_p, only_m = okp & okm, okp & ~okm, okm & ~okp
        col[both] = (fp[both] - fm[both]) / (2 * h)
        col[only_p] = (fp[only_p] - f[only_p]) / h
        col[only_m] = (f[only_m] - fm[only_m]) / h
        g[:, j] = np.einsum("nk,nk->n", col, gf)
    return g


def shade(setup, x, f, rgb, light) -> np.ndarray:
    """Headlight Phong, two-sided (raycast.cl's `shade`)."""
    gw = frame_gradient(setup, x, f) @ setup.to_frame  # Rᵀ g, row vectors
    length = np.linalg.norm(gw, axis=1)
    lit = length > 0
    c = np.abs(np.einsum("nk,nk->n", gw[lit], light[lit])) / length[lit]
    out = rgb.copy()
    out[lit] = np.minimum(
        rgb[lit] * (AMBIENT + DIFFUSE * c)[:, None] + (SPECULAR * c**SHININESS)[:, None], 1.0
    )
    return out


def clip_form(c, s, t0, t1):
    """Shrink `[t0, t1]` to where `c + s t >= 0` (warp.cl's `clip_form`)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        root = -c / s
    t0 = np.where(s > 0, np.fmax(t0, root), t0)
    t1 = np.where(s < 0, np.fmin(t1, root), t1)
    return np.where((s == 0) & (c < 0), np.inf, t0), t1


def clip_quadratic(a, b, c, t0, t1):
    """Shrink `[t0, t1]` to the hull of where `a t² + b t + c >= 0` (raycast.cl's)."""
    scale = np.abs(b) + np.abs(c) + 1e-30
    flat = np.abs(a) * (1 + np.abs(t0) + np.abs(np.where(np.isfinite(t1), t1, 0))) <= 1e-6 * scale
    lt0, lt1 = clip_form(c, b, t0, t1)
    disc = b * b - 4 * a * c
    sq = np.sqrt(np.maximum(disc, 0.0))
    qq = -0.5 * (b + np.copysign(sq, b))
    with np.errstate(divide="ignore", invalid="ignore"):
        r0 = qq / a
        r1 = np.where(qq != 0, c / qq, r0)
    lo_r, hi_r = np.fmin(r0, r1), np.fmax(r0, r1)
    concave = a < 0
    q0 = np.where(concave, np.fmax(t0, lo_r), t0)
    q1 = np.where(concave, np.fmin(t1, hi_r), t1)
    inside_lo = ~concave & (t0 > lo_r) & (t0 < hi_r)
    inside_hi = ~concave & ~inside_lo & (t1 > lo_r) & (t1 < hi_r)
    q0 = np.where(inside_lo, np.where(t1 <= hi_r, np.inf, hi_r), q0)
    q1 = np.where(inside_hi, lo_r, q1)
    none = disc < 0
    q0 = np.where(none, np.where(concave, np.inf, t0), q0)
    q1 = np.where(none, t1, q1)
    return np.where(flat, lt0, q0), np.where(flat, lt1, q1)


def clip_box(o, d, lo, hi):
    """`[t0, t1]` of rays `o + t d` (t >= 0) inside the box `[lo, hi]`."""
    t0, t1 = np.zeros(len(o)), np.full(len(o), np.inf)
    for a in range(3):
        moving = d[:, a] != 0
        with np.errstate(divide="ignore", invalid="ignore"):
            ta, tb = (lo[a] - o[:, a]) / d[:, a], (hi[a] - o[:, a]) / d[:, a]
        t0 = np.where(moving, np.fmax(t0, np.fmin(ta, tb)), t0)
        t1 = np.where(moving, np.fmin(t1, np.fmax(ta, tb)), t1)
        still_out = ~moving & ((o[:, a] < lo[a]) | (o[:, a] > hi[a]))
        t0 = np.where(still_out, np.inf, t0)
    return t0, t1


def _along(plane, o, d):
    return plane[0] + o @ plane[1:], d @ plane[1:]


def clip_faces(setup: RenderSetup, o, d, t0, t1):
    """Clip to stage 0's region: `sign * N_a >= 0`, `sign * M_a >= 0` per axis."""
    planes = closed_form.as_planes(setup.stage0)
    q_axis = setup.wmap.quadric_axis
    for axis in range(3):
        pl, sg = planes[axis], setup.face_sign[axis]
        a0 = [v * sg for v in _along(pl[2], o, d)]
        a1 = [v * sg for v in _along(pl[4], o, d)]
        if axis != q_axis:
            t0, t1 = clip_form(*a0, t0, t1)
            t0, t1 = clip_form(*a1, t0, t1)
            continue
        p, q = _along(pl[0], o, d), _along(pl[1], o, d)
        for a, b in (
            (a0, [v * sg for v in _along(pl[3], o, d)]),
            (a1, [v * sg for v in _along(pl[5], o, d)]),
        ):
            t0, t1 = clip_quadratic(
                p[1] * a[1] + q[1] * b[1],
                p[0] * a[1] + p[1] * a[0] + q[0] * b[1] + q[1] * b[0],
                p[0] * a[0] + q[0] * b[0],
                t0,
                t1,
            )
    return t0, t1


def clip_interval(setup: RenderSetup, o, d) -> tuple[np.ndarray, np.ndarray]:
    """The clip interval `[t0, t1]` of rays (empty: `t0 > t1`), before widening."""
    t0, t1 = clip_box(o, d, *setup.box)
    if setup.face_sign is not None:
        hit = t0 <= t1
        o2 = o + np.where(hit, t0, 0)[:, None] * d
        s0, s1 = clip_faces(setup, o2, d, np.zeros(len(o)), np.where(hit, t1 - t0, -1.0))
        t0, t1 = np.where(hit, t0 + s0, np.inf), np.where(hit, t0 + s1, -np.inf)
    return t0, t1


def ray_samples(setup: RenderSetup, o, d, u=None) -> tuple[np.ndarray, np.ndarray]:
    """Sample indices `k0 .. k1` per ray (`k0 > k1`: misses), as the kernel's; `u` the
    rays' offsets (default `setup.offsets()`, rays of `setup.rays()`)."""
    u = setup.offsets() if u is None else u
    t0, t1 = clip_interval(setup, o, d)
    hit = t0 <= t1
    with np.errstate(invalid="ignore"):
        k0 = np.where(hit, np.ceil(np.fmax(t0 / setup.step - u - 1, 0)), 1).astype(np.int64)
        k1 = np.where(hit, np.floor(t1 / setup.step - u + 1), 0).astype(np.int64)
    return k0, k1


def _iso_refine(setup, o, d, t_lo, t_hi):
    lo, hi = t_lo.copy(), t_hi.copy()
    for _ in range(ISO_REFINE):
        mid = 0.5 * (lo + hi)
        fm, ok = to_input(setup, o + mid[:, None] * d)
        above = np.zeros(len(mid), bool)
        if ok.any():
            above[ok] = value_at(setup, fm[ok]) >= setup.transfer.iso_value
        hi, lo = np.where(above, mid, hi), np.where(above, lo, mid)
    return hi


def _hit_colour(setup, o, d, light, x, f, rgb):
    return shade(setup, x, f, rgb, light) if setup.shading and len(x) else rgb


def march(setup: RenderSetup) -> tuple[np.ndarray, np.ndarray]:
    """`(image, counts, depth)`: the float32 image (`raycast`'s layout), the per-pixel sample
    counts `| EARLY_BIT` (uint32) and depths (`run_kernel`'s)."""
    o, d = setup.rays()
    n = len(o)
    dw = d @ np.linalg.inv(setup.to_frame).T
    light = -dw / np.linalg.norm(dw, axis=1, keepdims=True)
    u = setup.offsets()
    k0, k1 = ray_samples(setup, o, d, u)
    counts = np.zeros(n, np.int64)
    early = np.zeros(n, bool)
    best = np.full(n, np.nan)
    acc = np.zeros((n, 4))
    t_prev = np.full(n, np.nan)
    hit_t = np.full(n, np.inf)
    hit = k0 <= k1
    ks = range(int(k0[hit].min()), int(k1[hit].max()) + 1) if hit.any() else range(0)
    iso = setup.transfer.iso_value
    for k in ks:
        idx = np.nonzero((k >= k0) & (k <= k1) & ~early)[0]
        if not len(idx):
            continue
        t = (k + u[idx]) * setup.step
        x = o[idx] + t[:, None] * d[idx]
        counts[idx] += 1
        f, ok = to_input(setup, x)
        if setup.mode == "iso":
            t_prev[idx[~ok]] = np.nan
        idx, x, f, t = idx[ok], x[ok], f[ok], t[ok]
        if not len(idx):
            continue
        val = value_at(setup, f)
        if setup.mode == "mip":
            best[idx] = np.fmax(best[idx], val)
            continue
        if setup.mode == "iso":
            above = val >= iso
            t_prev[idx[~above]] = t[~above]
            idx, x, f, t = idx[above], x[above], f[above], t[above]
            refine = ~np.isnan(t_prev[idx])
            if refine.any():
                r = idx[refine]
                th = _iso_refine(setup, o[r], d[r], t_prev[r], t[refine])
                xr = o[r] + th[:, None] * d[r]
                fr, okr = to_input(setup, xr)
                x[refine] = xr
                f[refine] = np.where(okr[:, None], fr, f[refine])
            rgb = np.repeat(lookup(setup, np.array([iso]))[:, :3], len(idx), 0)
            acc[idx] = np.c_[
                _hit_colour(setup, o[idx], d[idx], light[idx], x, f, rgb), np.ones(len(idx))
            ]
            early[idx] = True
            hit_t[idx] = t
            continue
        c = lookup(setup, val)
        keep = c[:, 3] > 0
        idx, x, f, c, t = idx[keep], x[keep], f[keep], c[keep], t[keep]
        rgb = _hit_colour(setup, o[idx], d[idx], light[idx], x, f, c[:, :3])
        if setup.mode == "labels":
            acc[idx] = np.c_[rgb, np.ones(len(idx))]
            early[idx] = True
            hit_t[idx] = t
            continue
        a = (1 - acc[idx, 3]) * c[:, 3]
        acc[idx, :3] += a[:, None] * rgb
        acc[idx, 3] += a
        early[idx] = acc[idx, 3] >= setup.ert_alpha
        half = np.isinf(hit_t[idx]) & ((acc[idx, 3] >= 0.5) | early[idx])
        hit_t[idx[half]] = t[half]
    w, h = setup.size
    depth = (hit_t * np.linalg.norm(dw, axis=1)).reshape(h, w).astype(np.float32)
    packed = counts.astype(np.uint32) | np.where(early, EARLY_BIT, 0).astype(np.uint32)
    if setup.mode == "mip":
        return best.reshape(h, w).astype(np.float32), packed.reshape(h, w), depth
    out = acc + (1 - acc[:, 3:]) * setup.background
    return out.reshape(h, w, 4).astype(np.float32), packed.reshape(h, w), depth
