"""φ and φ⁻¹ on large `(n, 3)` point arrays through the OpenCL point kernels, of one map
or of a lattice of cells (one launch for all its cells: `lattice_inverse_points` finds each
point's cell as the warp kernels do, lattice.cl).

Points travel in the net's (lattice's) normalised frame (centred, unit diameter) so that
float32 keeps its relative precision whatever the world coordinates are.
"""

from __future__ import annotations

import numpy as np

from ..core import closed_form
from ..core.geometry import normalising_transform


def _frame(ffd):
    s, s_inv, _ = normalising_transform(ffd.control_points)
    return s, s_inv


def _check_points(points, name):
    arr = np.asarray(points, dtype=float)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name} must have shape (n, 3), got {arr.shape}")
    return arr


def _prepared(m, points, name: str, backend: str):
    """`(points (n, 3), S, S⁻¹)`: the checked points and `m`'s normalised frame."""
    if backend == "numpy":  # the callers' float64 path (ffd.forward/.inverse) is not here
        raise ValueError("engine.points maps on the device: backend must be 'opencl'")
    if backend != "opencl":
        raise ValueError(f"backend must be 'numpy' or 'opencl', got {backend!r}")
    s, s_inv = _frame(m)
    return _check_points(points, name), s, s_inv


def inverse_points(ffd, xyz, *, backend: str = "opencl", device=None) -> np.ndarray:
    """φ⁻¹ of world points `(n, 3)` (float32 on the device, returned as float64)."""
    from . import launch
    from .opencl import get_runtime, reported

    xyz, s, s_inv = _prepared(ffd, xyz, "xyz", backend)
    local = (xyz - s_inv[1:, 0]) * s[1, 1]
    block = closed_form.compose_affine(ffd.inverse_coefficients(), s_inv)
    rt = get_runtime(device)
    with reported(rt, "mapping points through φ⁻¹"):
        return launch.launch_points(rt, "inverse_points", ffd.quadric_axis, local, block).astype(
            np.float64
        )


def forward_points(ffd, stu, *, backend: str = "opencl", device=None) -> np.ndarray:
    """φ of parameters `(n, 3)` (float32 on the device, returned as float64)."""
    from . import launch
    from .opencl import get_runtime, reported

    stu, s, s_inv = _prepared(ffd, stu, "stu", backend)
    cp_local = (ffd.control_points - s_inv[1:, 0]) * s[1, 1]
    w = ffd.weights[..., None]
    coeffs = np.concatenate([w * cp_local, w], axis=-1).reshape(32)
    rt = get_runtime(device)
    with reported(rt, "mapping points through φ"):
        local = launch.launch_points(rt, "forward_points", -1, stu, coeffs).astype(np.float64)
    return local * s_inv[1, 1] + s_inv[1:, 0]


def lattice_inverse_points(lat, xyz, *, backend: str = "opencl", device=None) -> np.ndarray:
    """A lattice's global parameters of world points `(n, 3)` (float32 on the device)."""
    from . import launch
    from .opencl import get_runtime, reported
    from .stages import KIND_CODES

    xyz, s, s_inv = _prepared(lat, xyz, "xyz", backend)
    local = (xyz - s_inv[1:, 0]) * s[1, 1]
    blocks = np.concatenate(
        [
            closed_form.fit_float32(closed_form.compose_affine(c.inverse_coefficients(), s_inv))
            for c in lat.cell_maps
        ]
    )
    rt = get_runtime(device)
    with reported(rt, "mapping points through the lattice's φ⁻¹"):
        out = launch.launch_lattice_points(
            rt, "lattice_inverse_points", local, blocks, lat.cells, KIND_CODES[lat.kind]
        )
    return out.astype(np.float64)


def lattice_forward_points(lat, stu, *, backend: str = "opencl", device=None) -> np.ndarray:
    """A lattice's φ of global parameters `(n, 3)` (float32 on the device)."""
    from . import launch
    from .opencl import get_runtime, reported
    from .stages import rest_blocks

    stu, s, s_inv = _prepared(lat, stu, "stu", backend)
    centre = s_inv[1:, 0]
    fwd = rest_blocks(lat, (centre, centre + s_inv[1, 1])).reshape(-1)
    rt = get_runtime(device)
    with reported(rt, "mapping points through the lattice's φ"):
        local = launch.launch_lattice_points(rt, "lattice_forward_points", stu, fwd, lat.cells)
    return local.astype(np.float64) * s_inv[1, 1] + centre
