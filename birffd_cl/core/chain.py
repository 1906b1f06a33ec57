"""Chains of deformations: several maps of world space applied in order, one interpolation.

`compose(d1, d2, ...)` is `D = dN ∘ … ∘ d1` (`d1` first); each `d_i = φ_i ∘ B_i⁻¹` is a
`BirationalFFD` on its rest box. The inverse `D⁻¹ = d1⁻¹ ∘ … ∘ dN⁻¹` is still closed form,
so the kernels evaluate the whole chain per output voxel and sample the input once.
A chain's parameters are those of `d1`'s cube, as for a single map.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
from numpy.typing import ArrayLike

from .cells import BirationalLattice
from .hints import Box, Points
from .solver import BirationalFFD, as_box

MAP_TYPES = (BirationalFFD, BirationalLattice)
"""What a chain holds: single maps and lattices of cells."""

BOUNDS_FACE_SAMPLES = 129
"""Samples per edge of each cube face used for a chain's `bounds` (a single map's are exact)."""


def _unresolved(m) -> bool:
    """A net that becomes a map on a rest box (`with_rest_box`), such as a `BoxLattice`."""
    return callable(getattr(m, "with_rest_box", None)) and getattr(m, "rest_box", 0) is None


class Chain:
    """Maps applied in order (`maps[0]` first), each with its own rest box."""

    def __init__(self, maps: Iterable[BirationalFFD]):
        flat: list[BirationalFFD] = []
        for m in maps:
            if isinstance(m, Chain):
                flat.extend(m.maps)
            elif isinstance(m, MAP_TYPES) or _unresolved(m):
                flat.append(m)
            else:
                raise TypeError(
                    f"a chain holds BirationalFFD maps, lattices, chains or nets "
                    f"waiting for a rest box (BoxLattice), got {type(m).__name__}"
                )
        if not flat:
            raise ValueError("a chain needs at least one map")
        self.maps: tuple[BirationalFFD, ...] = tuple(flat)

    def __len__(self) -> int:
        return len(self.maps)

    def __repr__(self) -> str:
        return "Chain(" + ", ".join(m.kind for m in self.maps) + ")"

    @property
    def rest_box(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The first map's rest box: the box the chain's parameters rest on."""
        return self.maps[0].rest_box

    @property
    def kind(self) -> str:
        return "chain of " + ", ".join(m.kind for m in self.maps)

    def with_rest_box(self, rest_box: Box) -> Chain:
        """Every map that has no rest box gets `rest_box`."""
        box = as_box(rest_box)
        return Chain(m if m.rest_box is not None else m.with_rest_box(box) for m in self.maps)

    def _boxes(self):
        for m in self.maps:
            m._resolved_box()
        return [m.rest_box for m in self.maps]

    def forward(self, stu: Points, *, backend: str = "numpy") -> np.ndarray:
        """`dN ∘ … ∘ d2 ∘ φ1` of parameters `(n, 3)` of the first map (NaN where a point
        leaves the rest box of the next map); `backend="opencl"` runs each map's φ on the
        device (float32)."""
        self._boxes()
        x = self.maps[0].forward(np.asarray(stu, dtype=float), backend=backend)
        for m in self.maps[1:]:
            x = m.deform(x, backend=backend)
        return x

    def inverse(self, xyz: Points, *, backend: str = "numpy") -> np.ndarray:
        """Parameters `(n, 3)` of the first map at world points: `φ1⁻¹ ∘ d2⁻¹ ∘ … ∘ dN⁻¹`
        (NaN where an intermediate point leaves a deformed region); `backend="opencl"`
        runs each map's closed-form φ⁻¹ on the device (float32)."""
        self._boxes()
        x = np.asarray(xyz, dtype=float)
        for m in self.maps[:0:-1]:
            x = m.deform_inverse(x, backend=backend)
        return self.maps[0].inverse(x, backend=backend)

    def deform(self, xyz: Points) -> np.ndarray:
        """`D(x)` of world points (NaN outside the domain)."""
        x = np.asarray(xyz, dtype=float)
        for m in self.maps:
            x = m.deform(x)
        return x

    def deform_inverse(self, xyz: Points) -> np.ndarray:
        """`D⁻¹(x)` of world points (NaN outside the deformed region)."""
        x = np.asarray(xyz, dtype=float)
        for m in self.maps[::-1]:
            x = m.deform_inverse(x)
        return x

    def jacobian(self, stu: Points) -> np.ndarray:
        """`d forward / d(s, t, u)` `(n, 3, 3)` by the chain rule."""
        stu = np.asarray(stu, dtype=float)
        jac = self.maps[0].jacobian(stu)
        x = self.maps[0].forward(stu)
        for m in self.maps[1:]:
            lo, hi = m.rest_box
            rest = getattr(m, "rest_lattice", None)
            if rest is None:
                p = (x - lo) / (hi - lo)
                step = m.jacobian(p) / (hi - lo)[None, None, :]
            else:  # D = φ ∘ φ_rest⁻¹
                p = rest.inverse(x)
                step = m.jacobian(p) @ rest.inverse_jacobian(x)
            y = m.forward(p)
            x, step = _identity_off(m, p, x, y, step)
            jac = step @ jac
        return jac

    def inverse_jacobian(self, xyz: Points) -> np.ndarray:
        """`d inverse / d(x, y, z)` `(n, 3, 3)` by the chain rule."""
        self._boxes()
        x = np.asarray(xyz, dtype=float)
        jac = np.broadcast_to(np.eye(3), (len(x), 3, 3))
        for m in self.maps[:0:-1]:
            lo, hi = m.rest_box
            p = m.inverse(x)
            rest = getattr(m, "rest_lattice", None)
            if rest is None:
                step = (hi - lo)[None, :, None] * m.inverse_jacobian(x)
                y = lo + p * (hi - lo)
            else:  # D⁻¹ = φ_rest ∘ φ⁻¹
                step = rest.jacobian(p) @ m.inverse_jacobian(x)
                y = rest.forward(p)
            x, step = _identity_off(m, p, x, y, step)
            jac = step @ jac
        return self.maps[0].inverse_jacobian(x) @ jac

    def bounds(self, direction: ArrayLike | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Box `(lo, hi)` of the chain's image (world axes or `direction`'s columns).

        The image's boundary is made of the images of the maps' rest-box faces (where the
        chain is defined there), so each map's faces are sampled at
        `BOUNDS_FACE_SAMPLES²` points, kept where the earlier maps reach them, and carried
        through the later maps. Curved images of faces can bulge between samples by
        `(face size / BOUNDS_FACE_SAMPLES)²` times their curvature.
        """
        self._boxes()
        faces = _cube_faces(BOUNDS_FACE_SAMPLES)
        pts = []
        for i, m in enumerate(self.maps):
            lo, hi = m.rest_box
            y = lo + faces * (hi - lo) if i else None
            if i:
                back = y
                for earlier in self.maps[i - 1 :: -1]:
                    back = earlier.deform_inverse(back)
                y = y[np.all(np.isfinite(back), axis=1)]
                x = m.deform(y)
            else:
                x = m.forward(faces)
            for later in self.maps[i + 1 :]:
                x = later.deform(x)
            pts.append(x[np.all(np.isfinite(x), axis=1)])
        pts = np.concatenate(pts)
        if not len(pts):
            raise ValueError(
                "the chain maps no point through every map: each map's image "
                "must overlap the next map's rest box"
            )
        if direction is not None:
            pts = pts @ np.asarray(direction, dtype=float)
        return pts.min(axis=0), pts.max(axis=0)


def _identity_off(m, p, x, y, step):
    """`(y, step)` with the identity where `m` is the identity outside its cube and `p`
    leaves it (a lattice with `outside="identity"`)."""
    if getattr(m, "outside", "none") != "identity":
        return y, step
    with np.errstate(invalid="ignore"):
        off = ~np.all((p >= 0) & (p <= 1), axis=1)
    y, step = np.array(y), np.array(step)
    y[off] = x[off]
    step[off] = np.eye(3)
    return y, step


def _cube_faces(m: int) -> np.ndarray:
    """`m²` points on each of the 6 faces of the unit cube: `(6 m², 3)`."""
    g = np.linspace(0.0, 1.0, m)
    a, b = (v.ravel() for v in np.meshgrid(g, g, indexing="ij"))
    faces = []
    for axis in range(3):
        for side in (0.0, 1.0):
            p = np.empty((a.size, 3))
            p[:, axis] = side
            p[:, [k for k in range(3) if k != axis]] = np.stack([a, b], axis=-1)
            faces.append(p)
    return np.concatenate(faces)


def compose(*maps: BirationalFFD | BirationalLattice | Chain) -> Chain:
    """The chain `d1`, then `d2`, … (a chain of chains is flattened)."""
    return Chain(maps)


def as_chain(deformation) -> Chain:
    """A `Chain` for a single map or a chain."""
    return deformation if isinstance(deformation, Chain) else Chain([deformation])
