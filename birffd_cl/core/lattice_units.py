"""A lattice file's ``"units"`` against the length unit of the volume it deforms.

Rule: when both units are known and differ, the lattice is converted (control points and
rest box scaled by the factor between the units, the weights solved again: a uniform scale
keeps the map birational with the same weights); when the volume's unit is unknown the
lattice's numbers are taken as the volume's world units, as they always were; a lattice
unit that names no known length is refused with :class:`~.units.UnitError` (never
applied silently). ``"box"`` (fractions of the rest box) and the dimensionless ``"1"`` of
the bundled examples need no conversion.
"""

from __future__ import annotations

import numpy as np

from .chain import Chain, compose
from .units import UnitError, canonical_unit, unit_scale

UNITLESS = ("", "1", "box", "world", "unitless", "arbitrary", "none")


def lattice_unit(ffd) -> str | None:
    """The canonical length unit of a single map's file (None: unitless or not said).

    Raises :class:`UnitError` for a ``"units"`` that names no known length."""
    units = getattr(ffd, "details", {}).get("file", {}).get("units")
    if units is None or str(units).strip().lower() in UNITLESS:
        return None
    try:
        return canonical_unit(units)
    except UnitError as exc:
        raise UnitError(
            f"the lattice's units {units!r} are not a length unit",
            hint=f"{exc.hint}, 'box' (fractions of the rest box) or '1' (the volume's units)",
        ) from None


def _scaled(ffd, factor: float, unit: str):
    from .lattice import lattice_document, parse_lattice

    doc = lattice_document(ffd)
    doc["control_points"] = (np.asarray(doc["control_points"], float) * factor).tolist()
    if "rest_box" in doc:
        doc["rest_box"] = (np.asarray(doc["rest_box"], float) * factor).tolist()
    doc.pop("weights", None)  # solved again on the scaled net (they do not change)
    doc["units"] = unit
    return parse_lattice(doc, f"<lattice converted to {unit}>")


def in_unit(ffd, unit: str | None):
    """`ffd` with its control points and rest box in `unit` (see the module docstring).

    A chain is converted member by member; `unit` None returns `ffd` unchanged."""
    if unit is None:
        return ffd
    unit = canonical_unit(unit)
    if isinstance(ffd, Chain):
        maps = [in_unit(m, unit) for m in ffd.maps]
        return ffd if all(a is b for a, b in zip(maps, ffd.maps, strict=True)) else compose(*maps)
    own = lattice_unit(ffd)
    if own is None or own == unit:
        return ffd
    return _scaled(ffd, unit_scale(own, unit), unit)
