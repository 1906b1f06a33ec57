"""Microscope TIFF geometry through ``tifffile``, beside OpenImageIO (which reads and writes
the pixels): voxel size and unit from ImageJ hyperstacks, OME-TIFF and resolution tags.

Reading, first match wins: the project's own geometry JSON (in ``ImageDescription``, in
the ImageJ description's ``birffd=`` line or in the OME ``Image/Description``); OME-XML
``PhysicalSizeX/Y/Z`` with their units (default µm, as OME says); an ImageJ description's
``spacing`` (z) and ``unit`` with ``XResolution``/``YResolution`` in pixels per unit;
``ResolutionUnit`` inch or cm (x/y spacing in mm, z 1).

Writing (page 0's tags, set on OpenImageIO's spec): ``.ome.tif``/``.ome.tiff`` get OME-XML
made by ``tifffile.OmeXml``; other TIFFs ImageJ's hyperstack description (for the dtypes
and channel counts ImageJ opens: one channel of uint8, uint16 or float32, or RGB uint8)
with ``XResolution`` in pixels per unit, else the JSON description and resolution in
pixels per cm. The JSON geometry (origin, direction, shape, unit) rides along in all three.
"""

from __future__ import annotations

import json
import os
import xml.etree.ElementTree as ET
from typing import Any

import numpy as np

from ..core.units import MM_PER_UNIT, UnitError, canonical_unit, unit_scale
from .errors import PathArg, VolumeFileError
from .volume import Volume

IMAGEJ_DTYPES = ("uint8", "uint16", "float32")
IMAGEJ_UNITS = {"um": "micron"}
OME_UNITS = {"um": "µm"}


def is_ome_tiff(path: PathArg) -> bool:
    return os.fspath(path).lower().endswith((".ome.tif", ".ome.tiff"))


def _unit(name) -> str | None:
    """A file's unit name, canonical; names we do not know read as "unknown"."""
    try:
        return canonical_unit(name)
    except UnitError:
        return None


def _birffd_json(text) -> dict | None:
    if not isinstance(text, str) or not text.lstrip().startswith("{"):
        return None
    try:
        doc = json.loads(text)
    except ValueError:
        return None
    return doc if isinstance(doc, dict) and "birffd:spacing" in doc else None


def _ome_geometry(xml: str) -> tuple[dict | None, dict]:
    """`(birffd JSON or None, {"spacing", "unit"})` from OME-XML."""
    root = ET.fromstring(xml)
    ns = root.tag.split("}")[0] + "}" if root.tag.startswith("{") else ""
    image = root.find(f"{ns}Image")
    pixels = None if image is None else image.find(f"{ns}Pixels")
    if pixels is None:
        return None, {}
    desc = image.find(f"{ns}Description")
    doc = _birffd_json(desc.text if desc is not None else None)
    sizes, units = [], []
    for a in "XYZ":
        sizes.append(float(pixels.get(f"PhysicalSize{a}", 1.0)))
        units.append(_unit(pixels.get(f"PhysicalSize{a}Unit", "µm")))
    if not any(f"PhysicalSize{a}" in pixels.attrib for a in "XYZ"):
        return doc, {}
    unit = units[0]
    if unit is None or None in units:
        return doc, {"spacing": np.array(sizes), "unit": None}
    factors = [unit_scale(u, unit) for u in units]
    return doc, {"spacing": np.array(sizes) * factors, "unit": unit}


def _resolution(page) -> tuple[float, float] | None:
    tags = page.tags
    x, y = tags.get("XResolution"), tags.get("YResolution")
    if x is None or y is None:
        return None
    xr, yr = (v.value[0] / v.value[1] if v.value[1] else 0.0 for v in (x, y))
    return (xr, yr) if xr > 0 and yr > 0 else None


def _imagej_geometry(meta: dict, page) -> tuple[dict | None, dict]:
    doc = _birffd_json(meta.get("birffd"))
    res = _resolution(page)
    if res is None and "spacing" not in meta:
        return doc, {}
    sx, sy = (1.0 / res[0], 1.0 / res[1]) if res else (1.0, 1.0)
    sz = abs(float(meta.get("spacing", 1.0))) or 1.0
    unit = _unit(meta.get("unit"))
    tagged = _tag_geometry(page)
    if unit is None and tagged:  # ImageJ then takes ResolutionUnit's inch or cm
        scale = tagged["spacing"][0] * res[0]
        return doc, {"spacing": np.array([sx, sy, sz]) * scale, "unit": "mm"}
    return doc, {"spacing": np.array([sx, sy, sz]), "unit": unit}


def _tag_geometry(page) -> dict:
    unit_tag = page.tags.get("ResolutionUnit")
    res = _resolution(page)
    per = {2: MM_PER_UNIT["in"], 3: MM_PER_UNIT["cm"]}.get(int(unit_tag.value) if unit_tag else 1)
    if res is None or per is None:
        return {}
    return {"spacing": np.array([per / res[0], per / res[1], 1.0]), "unit": "mm"}


def read_tiff_geometry(path: PathArg) -> tuple[dict | None, dict]:
    """`(birffd geometry JSON or None, {"spacing" (x, y, z), "unit"})` of a TIFF."""
    import tifffile

    try:
        with tifffile.TiffFile(os.fspath(path)) as tf:
            page = tf.pages.first
            doc = _birffd_json(page.description)
            if doc is not None:
                return doc, {}
            if tf.is_ome and tf.ome_metadata:
                doc, geom = _ome_geometry(tf.ome_metadata)
                if doc is not None or geom:
                    return doc, geom
            if tf.is_imagej and tf.imagej_metadata is not None:
                return _imagej_geometry(tf.imagej_metadata, page)
            return None, _tag_geometry(page)
    except (ET.ParseError, ValueError, TypeError, KeyError) as exc:
        raise VolumeFileError(path, f"unreadable TIFF geometry tags ({exc})") from None


# --------------------------------------------------------------------------- writing


def _geometry_doc(volume: Volume) -> dict[str, Any]:
    return {
        "birffd:spacing": list(volume.spacing),
        "birffd:origin": list(volume.origin),
        "birffd:direction": np.asarray(volume.direction).tolist(),
        "birffd:shape": [int(s) for s in volume.data.shape],
        "birffd:unit": volume.unit,
    }


def _ome_xml(volume: Volume, dtype: str, doc: str) -> str:
    import tifffile

    nz, ny, nx = volume.shape
    nc = volume.channels
    unit = volume.unit or "um"  # OME's default unit; an unknown unit is written as µm
    name = OME_UNITS.get(unit, unit)
    meta = {"axes": "ZYXS" if nc > 1 else "ZYX", "Description": doc}
    for a, s in zip("XYZ", volume.spacing, strict=True):
        meta[f"PhysicalSize{a}"] = float(s)
        meta[f"PhysicalSize{a}Unit"] = name
    ome = tifffile.OmeXml()
    shape = (nz, ny, nx, nc) if nc > 1 else (nz, ny, nx)
    ome.addimage(np.dtype(dtype), shape, (nz, 1, 1, ny, nx, nc), **meta)
    return ome.tostring()


def tiff_tags(volume: Volume, target: PathArg, dtype: str) -> dict[str, Any]:
    """OpenImageIO attributes of page 0 (and the resolution of every page) for `volume`."""
    import tifffile

    doc = _geometry_doc(volume)
    sx, sy, sz = volume.spacing
    nc = volume.channels
    tags: dict[str, Any] = {}
    if is_ome_tiff(target):
        tags["ImageDescription"] = _ome_xml(volume, dtype, json.dumps(doc))
    elif (nc == 1 and dtype in IMAGEJ_DTYPES) or (nc == 3 and dtype == "uint8"):
        meta = {"spacing": float(sz), "birffd": json.dumps(doc)}
        if volume.unit:
            meta["unit"] = IMAGEJ_UNITS.get(volume.unit, volume.unit)
        shape = volume.data.shape
        axes = "ZYXS" if nc == 3 else "ZYX"
        tags["ImageDescription"] = tifffile.imagej_description(
            shape, axes=axes, rgb=nc == 3, **meta
        )
        if volume.unit:  # ImageJ: pixels per `unit`
            tags["res"] = (1.0 / sx, 1.0 / sy, "none")
            return tags
    else:
        tags["ImageDescription"] = json.dumps(doc)
    to_cm = MM_PER_UNIT[volume.unit] / 10.0 if volume.unit else 0.1
    if volume.unit or max(sx, sy) <= 10.0:  # unknown units are taken as mm
        tags["res"] = (1.0 / (sx * to_cm), 1.0 / (sy * to_cm), "cm")
    return tags
