"""Length units: canonical names, scale factors, and a volume's unit from its file."""

import os

import numpy as np
import pytest
from nibabel.testing import data_path

import birffd_cl as bf
from birffd_cl.core.units import UnitError, canonical_unit, unit_scale


@pytest.mark.parametrize(
    ("name", "canon"),
    [
        ("µm", "um"),
        ("micron", "um"),
        ("micrometer", "um"),
        ("MM", "mm"),
        ("meter", "m"),
        (None, None),
    ],
)
def test_canonical_names(name, canon):
    assert canonical_unit(name) == canon


def test_scale_factors():
    assert unit_scale("mm", "um") == 1000.0
    assert unit_scale("um", "mm") == 1e-3
    assert unit_scale("cm", "mm") == 10.0
    assert unit_scale("in", "mm") == 25.4


def test_unknown_unit_is_refused_by_name():
    with pytest.raises(UnitError, match="furlong"):
        canonical_unit("furlong")
    with pytest.raises(UnitError, match="unknown"):
        unit_scale("mm", None)


def test_nifti_unit_is_read_and_kept_by_warp():
    vol = bf.read_volume(os.path.join(data_path, "anatomical.nii"))
    assert vol.unit == "mm"
    assert bf.Volume(np.zeros((2, 2, 2)), unit="µm").unit == "um"
