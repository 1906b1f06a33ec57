"""Interpolate between birational nets so that every in-between frame is birational.

Linear interpolation of control points does not keep faces planar (nor the four lines
of a type (1,1,2) net through one point), so it leaves the birational classes. Instead
each class is interpolated through what it is made of (`shared/MATH.md`):

* hexahedral nets (type 1,1,1): the six boundary planes. Each plane, as oriented by
  `BirationalFFD.planes` (opposite face on its positive side), is taken with a unit normal
  in a frame centred on both nets (unit diameter), the 4-vectors are interpolated linearly
  and renormalised, and the vertices are rebuilt as plane intersections (`from_planes`);
* type (1,1,2) nets (and 1,2,1 / 2,1,1, handled in the permuted frame whose quadric axis
  is u): the apex `V` and the four lines through it with two points on each. `V` moves on
  the unit sphere of homogeneous 4-vectors (great-circle interpolation), so a finite apex
  and one at infinity (parallel lines) interpolate continuously; its sign is fixed so that
  every line runs from `p_ij0` to `p_ij1` in the direction of `V - V_0 m_ij` (`m_ij` the
  pair's midpoint). Each line is rebuilt through `V(t)` and the interpolated midpoint, and
  its two points sit at the interpolated half-length on either side (`from_apex`).

Lattices of cells (same cells and `outside`): two plane lattices through their slab
boundaries (each fitted from its vertices, oriented towards the next slab, taken with a unit
normal in the common frame as above, rebuilt with `plane_lattice`); any other pair (a column
lattice, or a column lattice at rest, which is also a plane lattice) through its vertices,
linearly: vertices that slide along common columns stay on them (their offsets along the
lines interpolate linearly). Lattices with a rest lattice (a finite apex's frustum, rest
positions) keep it and the apex (both keyframes must have the same). Multipliers
interpolate geometrically like free weights.

Free weights interpolate geometrically (log-linear) and rest boxes linearly (both keyframes
have one, or neither). Chains interpolate map by map (same length, same kinds), and nets in
box units without a rest box (`BoxLattice`) in box units. Every frame is solved again: a
frame that fails the configuration inequalities raises `KeyframeError` naming its time.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

import numpy as np

from .cells import BirationalLattice, plane_lattice, solve_lattice
from .chain import Chain, compose
from .geometry import fit_plane, homogeneous, normalising_transform
from .lattice import BoxLattice, lattice_multipliers
from .nets import from_apex, from_planes
from .solver import BirationalFFD, NotBirationalError, solve

__all__ = ["KeyframeError", "frame_at", "interpolate", "keyframe_sequence"]

PLANE_ORDER = ("Σ0", "Σ1", "T0", "T1", "Υ0", "Υ1")
INFINITE_APEX = 1e-6
"""An interpolated apex farther than 1/INFINITE_APEX net diameters is rebuilt at infinity."""


class KeyframeError(NotBirationalError):
    """Two keyframes cannot be interpolated, or an interpolated frame is not birational."""


Keyframe = BirationalFFD | BirationalLattice | BoxLattice | Chain


def _check_ffd(ffd, name: str) -> Keyframe:
    if not isinstance(ffd, BirationalFFD | BirationalLattice | BoxLattice | Chain):
        raise TypeError(
            f"{name} must be a BirationalFFD, a BirationalLattice, a BoxLattice or "
            f"a Chain, got {type(ffd).__name__}"
        )
    return ffd


def _mismatch(a: Keyframe, b: Keyframe) -> str | None:
    """Why `a` and `b` cannot be interpolated, or None."""
    if isinstance(a, Chain) or isinstance(b, Chain):
        if not (isinstance(a, Chain) and isinstance(b, Chain)):
            return "one is a chain and the other is not"
        if len(a) != len(b):
            return f"they are chains of different lengths ({len(a)} and {len(b)} maps)"
        for n, (ma, mb) in enumerate(zip(a.maps, b.maps, strict=True)):
            why = _mismatch(ma, mb)
            if why:
                return f"map {n} of the chains: {why}"
        return None
    if isinstance(a, BoxLattice) != isinstance(b, BoxLattice):
        return "one is in box units with no rest box yet, the other is not"
    if isinstance(a, BoxLattice):
        return _mismatch(a.unit, b.unit)
    if isinstance(a, BirationalLattice) != isinstance(b, BirationalLattice):
        return "one is a lattice of cells and the other a single net"
    if isinstance(a, BirationalLattice):
        if a.cells != b.cells:
            return f"they are lattices of different sizes ({a.cells} and {b.cells} cells)"
        if a.outside != b.outside:
            return f'one is outside="{a.outside}" and the other outside="{b.outside}"'
        why = _rest_mismatch(a, b)
        if why:
            return why
    elif a.kind != b.kind:
        return f"they are of different kinds ({a.kind} and {b.kind})"
    if (a.rest_box is None) != (b.rest_box is None):
        return "one has a rest box and the other has none"
    return None


def _rest_mismatch(a: BirationalLattice, b: BirationalLattice) -> str | None:
    """Frames over a rest lattice (a finite apex's frustum, rest positions) slide the
    vertices along its lines: the keyframes' apexes and rest positions must agree. (Other
    lattices' frames are solved on their own; one that is no lattice fails at its time.)"""
    if a.rest_lattice is None and b.rest_lattice is None:
        return None
    if (a.apex is None) != (b.apex is None) or (
        a.apex is not None and not np.allclose(a.apex, b.apex, rtol=1e-12, atol=1e-12)
    ):
        return "their column lattices have different apexes"
    if (a.rest_lattice is None) != (b.rest_lattice is None) or (
        a.rest_lattice is not None and not np.allclose(a.rest, b.rest, rtol=1e-12, atol=1e-9)
    ):
        return "their rest positions differ"
    return None


def _frame(*ffds: BirationalFFD) -> tuple[np.ndarray, np.ndarray]:
    """`S` (world -> centred unit-diameter frame of all nets) and its inverse, 4x4."""
    pts = np.concatenate([f.control_points.reshape(-1, 3) for f in ffds])
    s, s_inv, _ = normalising_transform(pts)
    return s, s_inv


def _free_weights(a: BirationalFFD, b: BirationalFFD, t: float) -> np.ndarray:
    return np.exp((1.0 - t) * np.log(a.free_weights) + t * np.log(b.free_weights))


def _hexahedral(a, b, t, s, s_inv, free) -> BirationalFFD:
    planes = []
    for name in PLANE_ORDER:
        pa, pb = (s_inv.T @ np.asarray(f.planes[name], float) for f in (a, b))
        pa, pb = pa / np.linalg.norm(pa[1:]), pb / np.linalg.norm(pb[1:])
        p = (1.0 - t) * pa + t * pb
        norm = np.linalg.norm(p[1:])
        if norm <= 1e-9:
            raise NotBirationalError(f"face {name} turns by 180 degrees between the keyframes")
        planes.append(s.T @ (p / norm))
    return from_planes(*planes, free_weights=free)


def _permutation(quadric_axis: int) -> tuple[int, int, int]:
    """Axis order putting the quadric axis last (new axis m = old axis perm[m])."""
    rest = [a for a in range(3) if a != quadric_axis]
    return (rest[0], rest[1], quadric_axis)


def _apex_parts(ffd: BirationalFFD, s: np.ndarray):
    """Apex (unit homogeneous 4-vector, oriented), line midpoints, half-lengths, line signs.

    All in the normalised frame `s` and the permuted frame (quadric axis last).
    """
    perm = _permutation(ffd.quadric_axis)
    cp = ffd.control_points.transpose(perm + (3,))
    cpn = (homogeneous(cp) @ s.T)[..., 1:]
    v = s @ np.asarray(ffd.apex, float)
    v = v / np.linalg.norm(v)
    mid = (cpn[:, :, 0] + cpn[:, :, 1]) / 2
    seg = cpn[:, :, 1] - cpn[:, :, 0]
    toward = v[1:] - v[0] * mid
    if np.sum(toward[0, 0] * seg[0, 0]) < 0:
        v = -v
        toward = -toward
    sign = np.where(np.sum(toward * seg, axis=-1) >= 0, 1.0, -1.0)
    half = np.linalg.norm(seg, axis=-1) / 2
    return v, mid, half, sign


def _slerp(a: np.ndarray, b: np.ndarray, t: float) -> np.ndarray:
    cos = float(np.clip(a @ b, -1.0, 1.0))
    angle = math.acos(cos)
    if angle < 1e-9:
        out = (1.0 - t) * a + t * b
    elif angle > math.pi - 1e-6:
        raise NotBirationalError(
            "the apex V of one keyframe is that of the other with the lines reversed "
            "(antipodal homogeneous vectors); no continuous path between them"
        )
    else:
        out = (math.sin((1.0 - t) * angle) * a + math.sin(t * angle) * b) / math.sin(angle)
    return out / np.linalg.norm(out)


def _apex(a, b, t, s, s_inv, free) -> BirationalFFD:
    va, ma, ha, sa = _apex_parts(a, s)
    vb, mb, hb, sb = _apex_parts(b, s)
    if not np.array_equal(sa, sb):
        i, j = (int(x) for x in np.argwhere(sa != sb)[0])
        raise NotBirationalError(
            f"along line {i}{j} the control points run towards the apex V in one keyframe "
            "and away from it in the other"
        )
    v = _slerp(va, vb, t)
    mid = (1.0 - t) * ma + t * mb
    half = (1.0 - t) * ha + t * hb
    toward = v[1:] - v[0] * mid
    length = np.linalg.norm(toward, axis=-1, keepdims=True)
    if np.any(length <= 1e-9):
        raise NotBirationalError("the interpolated apex V meets a line's midpoint")
    e = toward / length * sa[..., None]
    # Back to world units (a uniform scale and a shift: directions are unchanged).
    scale = s_inv[1, 1]
    mid_w = mid * scale + s_inv[1:, 0]
    half_w = half * scale
    offsets = np.stack([-half_w, half_w], axis=-1)  # (2, 2, 2): k = 0, 1
    if abs(v[0]) < INFINITE_APEX:
        d = np.mean(e * sa[..., None], axis=(0, 1))
        d /= np.linalg.norm(d)
        dist = offsets * (sa[..., None])
        canon = from_apex(np.concatenate([[0.0], d]), mid_w, dist)
    else:
        apex = (s_inv @ v)[1:] / (s_inv @ v)[0]
        points = mid_w[:, :, None, :] + offsets[..., None] * e[:, :, None, :]
        dist = np.einsum("ijkc,ijc->ijk", points - apex, e)
        canon = from_apex(apex, e, dist)
    perm = _permutation(a.quadric_axis)
    cp = canon.control_points.transpose(tuple(int(p) for p in np.argsort(perm)) + (3,))
    return solve(cp, free)


def _slab_planes(lat: BirationalLattice, s_inv: np.ndarray) -> list[list[np.ndarray]]:
    """Per axis, each slab boundary's plane fitted from its vertices, oriented towards the
    next boundary, with a unit normal in the frame `s`."""
    cp = lat.control_points
    out = []
    for axis in range(3):
        count = cp.shape[axis]
        centres = [np.take(cp, n, axis=axis).reshape(-1, 3).mean(axis=0) for n in range(count)]
        fam = []
        for n in range(count):
            plane = fit_plane(np.take(cp, n, axis=axis).reshape(-1, 3))[0]
            lo, hi = (n, n + 1) if n + 1 < count else (n - 1, n)
            step = centres[hi] - centres[lo]
            plane = plane if plane[1:] @ step >= 0 else -plane
            p = s_inv.T @ plane
            fam.append(p / np.linalg.norm(p[1:]))
        out.append(fam)
    return out


def _lattice(
    a: BirationalLattice, b: BirationalLattice, t: float, s, s_inv, free
) -> BirationalLattice:
    ma, mb = (np.log(np.concatenate(lattice_multipliers(m))) for m in (a, b))
    flat = np.exp((1.0 - t) * ma + t * mb)
    cuts = np.cumsum(a.cells)[:-1]
    mult = [row.tolist() for row in np.split(flat, cuts)]
    box = (
        None
        if a.rest_box is None
        else tuple((1.0 - t) * pa + t * pb for pa, pb in zip(a.rest_box, b.rest_box, strict=True))
    )
    if a.kind == b.kind == "plane":
        fams = []
        for axis, (fa, fb) in enumerate(
            zip(_slab_planes(a, s_inv), _slab_planes(b, s_inv), strict=True)
        ):
            fam = []
            for n, (pa, pb) in enumerate(zip(fa, fb, strict=True)):
                p = (1.0 - t) * pa + t * pb
                norm = np.linalg.norm(p[1:])
                if norm <= 1e-9:
                    raise NotBirationalError(
                        f"slab boundary {n} of {'stu'[axis]} turns by 180 "
                        "degrees between the keyframes"
                    )
                fam.append(s.T @ (p / norm))
            fams.append(fam)
        planes = plane_lattice(*fams, mult, free_weights=free, rest_box=box, outside=a.outside)
        if a.rest_lattice is None:
            return planes
        cp = planes.control_points
    else:
        cp = (1.0 - t) * a.control_points + t * b.control_points
    rest, apex = (None, None) if a.rest_lattice is None else (a.rest, a.apex)
    return solve_lattice(
        cp, free, rest, rest_box=box, multipliers=mult, outside=a.outside, apex=apex
    )


def _interpolate(a: Keyframe, b: Keyframe, t: float, pair: str, when: str) -> Keyframe:
    why = _mismatch(a, b)
    if why:
        raise KeyframeError(
            f"cannot interpolate {pair}: {why}",
            hint="keyframes to be interpolated must belong to the same class",
        )
    if t == 0.0:
        return a
    if t == 1.0:
        return b
    if isinstance(a, Chain):
        return compose(
            *(
                _interpolate(ma, mb, t, pair, f"map {n} of {when}")
                for n, (ma, mb) in enumerate(zip(a.maps, b.maps, strict=True))
            )
        )
    if isinstance(a, BoxLattice):
        unit = _interpolate(a.unit, b.unit, t, pair, when)
        if isinstance(unit, BirationalLattice):
            return BoxLattice(
                unit.control_points,
                unit.free_weights,
                lattice=True,
                multipliers=lattice_multipliers(unit),
                outside=unit.outside,
                rest=None if unit.rest_lattice is None else unit.rest,
                apex=unit.apex,
            )
        return BoxLattice(unit.control_points, unit.free_weights)
    s, s_inv = _frame(a, b)
    free = _free_weights(a, b, t)
    try:
        if isinstance(a, BirationalLattice):
            return _lattice(a, b, t, s, s_inv, free)
        out = (_hexahedral if a.kind == "111" else _apex)(a, b, t, s, s_inv, free)
    except NotBirationalError as exc:
        raise KeyframeError(f"{when} is not birational: {exc}") from None
    if a.rest_box is None:
        return out
    return out.with_rest_box(
        tuple((1.0 - t) * pa + t * pb for pa, pb in zip(a.rest_box, b.rest_box, strict=True))
    )


def interpolate(ffd_a: Keyframe, ffd_b: Keyframe, t: float) -> Keyframe:
    """The birational net at fraction `t` in [0, 1] from `ffd_a` (t = 0) to `ffd_b` (t = 1)
    (maps, lattices of cells, `BoxLattice` nets or chains of the same length).

    Raises `KeyframeError` (a `NotBirationalError`) when the kinds (or chain lengths, or
    rest boxes being set) differ or the frame is not birational.
    """
    _check_ffd(ffd_a, "ffd_a")
    _check_ffd(ffd_b, "ffd_b")
    t = float(t)
    if not 0.0 <= t <= 1.0:
        raise ValueError(f"t must be in [0, 1], got {t}")
    return _interpolate(ffd_a, ffd_b, t, "keyframes a and b", f"the frame at t = {t:g}")


def _check_keys(keyframes) -> list[tuple[float, Keyframe]]:
    keys = []
    for n, item in enumerate(keyframes):
        try:
            time, ffd = item
        except (TypeError, ValueError):
            raise TypeError(f"keyframe {n} must be a (time, deformation) pair") from None
        time = float(time)
        if not math.isfinite(time):
            raise ValueError(f"keyframe {n} has a non-finite time {time}")
        if keys and time <= keys[-1][0]:
            raise ValueError(
                f"keyframe times must increase strictly: keyframe {n} at {time:g} follows "
                f"keyframe {n - 1} at {keys[-1][0]:g}"
            )
        keys.append((time, _check_ffd(ffd, f"keyframe {n}")))
    if not keys:
        raise ValueError("need at least one keyframe")
    for n in range(1, len(keys)):
        (ta, a), (tb, b) = keys[n - 1], keys[n]
        why = _mismatch(a, b)
        if why:
            raise KeyframeError(
                f"cannot interpolate keyframes {n - 1} (time {ta:g}, kind {a.kind}) and {n} "
                f"(time {tb:g}, kind {b.kind}): {why}"
            )
    return keys


def _at(keys: list[tuple[float, Keyframe]], time: float) -> Keyframe:
    time = float(time)
    if not math.isfinite(time):
        raise ValueError(f"frame time must be finite, got {time}")
    if time <= keys[0][0]:
        return keys[0][1]
    if time >= keys[-1][0]:
        return keys[-1][1]
    n = next(i for i in range(1, len(keys)) if time <= keys[i][0])
    (ta, a), (tb, b) = keys[n - 1], keys[n]
    t = (time - ta) / (tb - ta)
    return _interpolate(
        a,
        b,
        t,
        f"keyframes {n - 1} and {n}",
        f"the frame at time {time:g} (between keyframes {n - 1} at {ta:g} and {n} at {tb:g})",
    )


def frame_at(keyframes: Sequence[tuple[float, Keyframe]], time: float) -> Keyframe:
    """The net at `time`, piecewise between consecutive keyframes (clamped outside)."""
    return _at(_check_keys(keyframes), time)


def keyframe_sequence(
    keyframes: Sequence[tuple[float, Keyframe]], times: Iterable[float]
) -> list[Keyframe]:
    """The nets at `times`: piecewise interpolation between consecutive `(time, ffd)` keys.

    Key times must increase strictly; times outside the keys clamp to the first/last key.
    Raises `KeyframeError` for keyframes of different kinds (naming both) or for a frame
    that is not birational (naming its time).
    """
    keys = _check_keys(keyframes)
    return [_at(keys, time) for time in times]
