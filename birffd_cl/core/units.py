"""Length units of world space: one canonical spelling per unit and its size in millimetres.

A volume's ``unit`` (``None``: not stated by its file) and a lattice file's ``"units"`` name
the same thing; readers normalise what files write (``"µm"``, ``"micron"``, ``"micrometer"``)
through :func:`canonical_unit`, and :func:`unit_scale` gives the factor between two units.
"""

from __future__ import annotations

from .errors import HintedError

MM_PER_UNIT: dict[str, float] = {
    "m": 1e3,
    "cm": 10.0,
    "mm": 1.0,
    "um": 1e-3,
    "nm": 1e-6,
    "pm": 1e-9,
    "km": 1e6,
    "in": 25.4,
}

_ALIASES: dict[str, str] = {
    "meter": "m",
    "metre": "m",
    "centimeter": "cm",
    "centimetre": "cm",
    "millimeter": "mm",
    "millimetre": "mm",
    "micrometer": "um",
    "micrometre": "um",
    "micron": "um",
    "microns": "um",
    "µm": "um",
    "μm": "um",
    "\\u00b5m": "um",
    "nanometer": "nm",
    "nanometre": "nm",
    "picometer": "pm",
    "picometre": "pm",
    "kilometer": "km",
    "kilometre": "km",
    "inch": "in",
    "inches": "in",
}


class UnitError(HintedError, ValueError):
    """A length unit that is not known, or two units that cannot be reconciled."""


def canonical_unit(name: str | None) -> str | None:
    """The canonical spelling of a length unit (``None`` and ``""`` stay ``None``)."""
    if name is None:
        return None
    key = str(name).strip()
    if not key or key.lower() in ("unknown", "pixel", "pixels", "none"):
        return None
    low = key.lower()
    unit = low if low in MM_PER_UNIT else _ALIASES.get(low, _ALIASES.get(key))
    if unit is None:
        raise UnitError(
            f"unknown length unit {name!r}",
            hint=f"use one of {', '.join(MM_PER_UNIT)}",
        )
    return unit


def unit_scale(source: str, target: str) -> float:
    """How many ``target`` units one ``source`` unit is (``unit_scale("mm", "um") == 1000``)."""
    src, dst = canonical_unit(source), canonical_unit(target)
    if src is None or dst is None:
        raise UnitError(f"cannot convert between {source!r} and {target!r}: a unit is unknown")
    return MM_PER_UNIT[src] / MM_PER_UNIT[dst]
