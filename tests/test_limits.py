"""The machine-limit benchmarks (birffd_cl.bench.limits): the gather probe against scipy,
the identity and tilted nets, the locality floor in a quick bench, and compute-unit
scaling in child processes."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy import ndimage

from birffd_cl import warp
from birffd_cl.bench import limits, suite
from birffd_cl.bench.runs import Case
from birffd_cl.core.lattice import example_path, load_lattice
from birffd_cl.engine.opencl import get_runtime


@pytest.fixture(scope="module")
def case():
    return Case("figure3", load_lattice(example_path("figure3")), 16, 16)


@pytest.mark.parametrize("pattern", ["identity", "rotated"])
def test_gather_probe_is_trilinear_with_wrap(pattern):
    """The probe's output is trilinear interpolation at its affine positions, wrapped
    (scipy's grid-wrap on the same float32 positions)."""
    n = 16
    out, secs = limits.gather_probe(get_runtime(), pattern, n)()
    assert secs["kernel"] > 0
    m, scatter = limits.probe_map(pattern, n)
    assert not scatter
    z, y, x = np.indices((n,) * 3).astype(np.float32)
    pos = [m[12 + a] + x * m[a] + y * m[4 + a] + z * m[8 + a] for a in range(3)]
    src = np.random.default_rng(n).random((n,) * 3, dtype=np.float32)
    ref = ndimage.map_coordinates(src, pos[::-1], order=1, mode="grid-wrap")
    np.testing.assert_allclose(out, ref, atol=2e-5)


@pytest.mark.parametrize("pattern", ["rotated", "scattered"])
def test_bricked_probe_reads_the_same_values(pattern):
    """The probe on 4³ and 8³ bricks of the input gives the C-order probe's output."""
    rt = get_runtime()
    linear, _ = limits.gather_probe(rt, pattern, 16)()
    linear = linear.copy()
    for brick in (4, 8):
        out, _ = limits.gather_probe(rt, pattern, 16, brick)()
        np.testing.assert_array_equal(out, linear)


def test_scattered_probe_and_bad_patterns():
    out, _ = limits.gather_probe(get_runtime(), "scattered", 8)()
    assert np.all((out >= 0) & (out <= 1))
    with pytest.raises(ValueError, match="pattern"):
        limits.probe_map("spiral", 8)
    with pytest.raises(ValueError, match="power of two"):
        limits.gather_probe(get_runtime(), "identity", 12)()
    with pytest.raises(ValueError, match="bricks"):
        limits.gather_probe(get_runtime(), "identity", 16, 3)()


def test_identity_net_is_the_identity(case):
    vol = case.volume("float32")
    np.testing.assert_array_equal(warp(vol, limits.identity_net(case), **case.warp_kwargs()), vol)


def test_tilted_net_bends_and_fills_the_box(case):
    ffd = limits.tilted_net(case)
    out = warp(case.volume("float32"), ffd, **case.warp_kwargs())
    assert 0.75 < np.count_nonzero(out) / out.size < 0.95
    # not affine: the midpoint of an edge of the cube does not go to the middle
    ends = ffd.forward(np.array([[0.0, 0.5, 0.5], [1.0, 0.5, 0.5], [0.5, 0.5, 0.5]]))
    assert np.abs(ends[2] - ends[:2].mean(axis=0)).max() > 1e-3 * np.ptp(case.hi - case.lo)


def test_quick_bench_reports_limits():
    lines = []
    res = suite.run_bench(
        (12,), (1,), ("float32",), nets=("figure2",), repeats=2, quick=True,
        methods=("copy", "limits"), out=lines.append,
    )  # fmt: skip
    assert [(r["pattern"], r["brick"]) for r in res["gather_probe"]] == list(limits.PROBES)
    probe = res["gather_probe"]
    for r in probe:  # medians against the C-order identity's median
        assert r["x_identity"] == pytest.approx(r["median_mvox_s"] / probe[0]["median_mvox_s"])
    (loc,) = res["locality"]
    assert set(loc["nets"]) == {"identity", "figure2", "tilted"}
    assert loc["nets"]["identity"]["inside"] == 1.0
    assert all(v["e2e"]["x_identity"] > 0 for v in loc["nets"].values())
    assert sum("locality floor" in ln for ln in lines) == 2
    assert sum("gather probe" in ln for ln in lines) == len(limits.PROBES)
    # the layout per net: the identity keeps C order (rows along input rows), figure2 too
    # (26% of its box samples the input), tilted_net's rows cross input rows: bricks
    assert {k: v["input_layout"] for k, v in loc["nets"].items()} == {
        "identity": "c",
        "figure2": "c",
        "tilted": "bricks",
    }
    (ab,) = res["layout_ab"]
    assert ab["nets"]["identity"]["c"]["wall"] == 1.0
    assert {k: v["chosen"] for k, v in ab["nets"].items()} == {
        k: v["input_layout"] for k, v in loc["nets"].items()
    }
    assert sum("input layout 12^3" in ln for ln in lines) == 3
    json.dumps(res["layout_ab"])


def test_quick_bench_reports_order_ratio():
    """With order 3 and limits, each case gets order 3 against order 1 per net (the
    case's, tilted, identity), both clocks, and one printed line per net."""
    lines = []
    res = suite.run_bench(
        (12,), (1, 3), ("float32",), nets=("figure3",), repeats=2, quick=True,
        methods=("limits",), out=lines.append,
    )  # fmt: skip
    (rec,) = res["order_ratio"]
    assert set(rec["nets"]) == {"figure3", "tilted", "identity"}
    for entry in rec["nets"].values():
        sec = entry["seconds"]
        assert entry["x_order1"] == pytest.approx(sec["wall"]["1"] / sec["wall"]["3"])
        assert entry["x_order1_cpu"] == pytest.approx(sec["cpu"]["1"] / sec["cpu"]["3"])
        # each run's prefilter is part of its warp, so the medians keep that order
        assert 0 < entry["prefilter_s"] <= sec["wall"]["3"]
        assert entry["x_order1_free_prefilter"] == pytest.approx(
            sec["wall"]["1"] / (sec["wall"]["3"] - entry["prefilter_s"])
        )
        assert entry["prefilter_budget_s"] == pytest.approx(
            2 * sec["wall"]["1"] - sec["wall"]["3"] + entry["prefilter_s"]
        )
    assert sum("order 3 / order 1" in ln for ln in lines) == 3
    assert sum("order 3 = prefilter" in ln for ln in lines) == 3
    json.dumps(res["order_ratio"])  # goes into the results file


def test_cu_scaling_sets_the_compute_units():
    lines = []
    rec = limits.cu_scaling(12, orders=(1,), repeats=1, rounds=1, out=lines.append)
    assert rec["compute_units"][1] == 1
    assert rec["speedup"]["1"] > 0 and len(lines) == 1
