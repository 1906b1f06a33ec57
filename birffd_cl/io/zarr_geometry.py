"""A volume's geometry in Zarr attributes: `spacing` and `origin` `(x, y, z)` and
`direction` (3x3, columns the world directions of the x, y, z index axes), as
`birffd warp` and `warp_zarr` read and write them."""

from __future__ import annotations

import numpy as np

__all__ = ["geometry_attrs", "read_geometry"]


def read_geometry(attrs) -> dict:
    """`spacing`, `origin` `(x, y, z)` and `direction` (3x3, columns = index axes) from
    Zarr attributes (defaults 1, 0, identity)."""
    attrs = dict(attrs)
    direction = np.asarray(attrs.get("direction", np.eye(3).tolist()), float).reshape(3, 3)
    return {
        "spacing": tuple(float(v) for v in attrs.get("spacing", (1.0, 1.0, 1.0))),
        "origin": tuple(float(v) for v in attrs.get("origin", (0.0, 0.0, 0.0))),
        "direction": direction,
    }


def geometry_attrs(spacing, origin, direction=None) -> dict:
    """Zarr attributes for a volume's geometry (the inverse of `read_geometry`)."""
    direction = np.eye(3) if direction is None else np.asarray(direction, float)
    return {
        "spacing": [float(v) for v in spacing],
        "origin": [float(v) for v in origin],
        "direction": direction.tolist(),
    }
