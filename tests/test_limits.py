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
from birffd_cl.bench.report import json_default
from birffd_cl.bench.runs import Case
from birffd_cl.core.lattice import example_path, load_lattice
from birffd_cl.engine import launch
from birffd_cl.engine.opencl import get_runtime
from tests.test_bench import _readme_table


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
    assert res["prefilter_floors"] == [] and not any("# prefilter" in ln for ln in lines)
    json.dumps(res["layout_ab"])


def test_quick_bench_reports_order_ratio():
    """With order 3 and limits, each case gets order 3 against order 1 per net (the
    case's, tilted, identity), both clocks, and two printed lines per net; each size the
    prefilter's passes against their floors, both clocks, two lines."""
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
    # the prefilter's passes against their floors, once per size
    (fl,) = res["prefilter_floors"]
    assert fl["size"] == 12 and fl["padded_shape"] == [36, 36, 36, 1]
    keys = {"z", "yx", "z_floor", "z_floor_back", "yx_floor_0", "yx_floor_1", "yx_floor_2"}
    for clock in ("event", "cpu"):
        t, r = fl[f"{clock}_s"], fl[f"{clock}_ratios"]
        assert set(t) == keys and all(v > 0 for v in t.values())
        assert r["z_x_floor"] == pytest.approx(t["z"] / t["z_floor"])
        assert r["z_x_floor_back"] == pytest.approx(t["z"] / t["z_floor_back"])
        assert r["yx_x_floor_1"] == pytest.approx(t["yx"] / t["yx_floor_1"])
        assert r["yx_x_floor_2"] == pytest.approx(t["yx"] / t["yx_floor_2"])
        assert r["floors_s"] == pytest.approx(t["z_floor_back"] + t["yx_floor_2"])
        assert r["x_floors"] == pytest.approx((t["z"] + t["yx"]) / r["floors_s"])
    assert set(fl["wall_s"]) == keys
    (line,) = [ln for ln in lines if ln.startswith("# prefilter 12^3 (event time): z pass")]
    for part in ("anticausal round trip", "conversion", "+ y round trip", "+ x transposes"):
        assert part in line
    assert sum("process CPU time: z pass" in ln for ln in lines) == 1
    doc = json.loads(json.dumps(res, default=json_default))  # the results file's
    fl = doc["prefilter_floors"][0]
    fl["event_s"] = {k: (i + 1) * 1.25e-3 for i, k in enumerate(fl["event_s"])}  # distinct
    table = _readme_table().limits(doc).splitlines()
    head = table.index(next(ln for ln in table if ln.startswith("| size | z pass ms")))
    row = table[head + 2].split(" | ")
    ms = {k: f"{v * 1e3:.1f}" for k, v in fl["event_s"].items()}
    assert row[:8] == ["| 12³", ms["z"], ms["z_floor"], ms["z_floor_back"], ms["yx"]] + [
        ms[f"yx_floor_{s}"] for s in range(3)
    ]
    assert row[8] == f"{fl['event_ratios']['x_floors']:.2f} ({fl['cpu_ratios']['x_floors']:.2f})"


def test_order_ratio_takes_the_timed_runs_prefilter(case, monkeypatch):
    """The prefilter figure is the median of the timed runs' own prefilter times, not the
    warm-up's (stand-in runs report known times: a warm-up of 100 s, then 1, 2, 9 s)."""
    from types import SimpleNamespace

    from birffd_cl.engine.warp import WarpStats

    def fake_run(case, order, dtype, variant, deformation=None, cached=False):
        times = iter([100.0, 1.0, 2.0, 9.0])

        def run(first=False):
            run.stats = WarpStats()
            if order == 3:
                run.stats.details["prefilter_seconds"] = next(times)
            return None, {}

        return run

    monkeypatch.setattr(limits, "run_opencl", fake_run)
    monkeypatch.setattr(limits, "ORDER_ROUNDS", 3)
    run = SimpleNamespace(quick=False, out=lambda line: None)
    rec = limits.order_ratio(run, case)
    assert {e["prefilter_s"] for e in rec["nets"].values()} == {2.0}
    assert limits.timed_median([50.0, 3.0, 1.0]) == 2.0


def test_cu_scaling_sets_the_compute_units():
    lines = []
    rec = limits.cu_scaling(12, orders=(1,), repeats=1, rounds=1, out=lines.append)
    assert rec["compute_units"][1] == 1
    assert rec["speedup"]["1"] > 0 and len(lines) == 1


# --- the prefilter's floors (kernels/probe.cl) ------------------------------------------------

FLOOR_SHAPE = (5, 20, 140, 1)
"""With `FLOOR_PADS`: z-pass runs of 128 columns and a partial one; 164 columns, the x
pass's last tile partial; with reach 2, 24 needed rows (one 16-row group and 8 rows
beside it), 44 without."""
FLOOR_PADS = ((3, 2), (12, 10), (11, 13))


def floor_grid(shape=FLOOR_SHAPE, reach=2):
    return launch.prefilter_grid(shape, FLOOR_PADS, reach)


def test_prefilter_grid_by_hand():
    """The padded shape, the z pass's columns and the needed box, counted by hand."""
    g = floor_grid()
    assert (g.shape, g.cols, g.need) == ((10, 42, 164, 1), (11, 151, 12, 32), (10, 34, 1, 10))
    g = floor_grid(reach=None)
    assert (g.shape, g.cols, g.need) == ((10, 42, 164, 1), (0, 164, 0, 42), (0, 42, 0, 10))


def expected_z_floor(src, grid, work, back):
    """The work volume after the z floor: the edge-padded input in the z pass's columns
    (negated from plane zlo up with `back`), `work` elsewhere."""
    padded = np.pad(src, grid.pads + ((0, 0),), mode="edge").astype(np.float64)
    x0, x1, y0, y1 = grid.cols
    out = work.copy()
    out[:, y0:y1, x0:x1] = padded[:, y0:y1, x0:x1]
    if back:
        out[grid.need[2] :, y0:y1, x0:x1] *= -1
    return out


@pytest.mark.parametrize(
    "shape, reach, back",
    [(FLOOR_SHAPE, None, False), (FLOOR_SHAPE, 2, True), ((4, 6, 30, 3), None, True)],
)
def test_z_floor_writes_the_padded_input(shape, reach, back):
    """prefilter_z_floor fills the z pass's columns of the work volume with the
    edge-padded input (with channels, the x padding's clamped reads), negated from plane
    zlo up with the anticausal round trip, and leaves the other columns alone."""
    rt = get_runtime()
    src = np.random.default_rng(1).random(shape, dtype=np.float32)
    grid = floor_grid(shape, reach)
    work = np.full(grid.shape, 7.0)
    before = work.copy()
    wbuf = launch.scratch_buffer(rt, work)
    defines = launch.prefilter_defines(rt, src.dtype)
    launch.launch_prefilter_z_floor(
        rt, defines, grid, launch.host_buffer(rt, src, False), wbuf, back
    ).wait()
    launch.sync_to_host(rt, wbuf, work)
    np.testing.assert_array_equal(work, expected_z_floor(src, grid, before, back))


def expected_yx_floor(work, grid, stage):
    """The output and the work volume after the yx floor at `stage`, by numpy."""
    w = work.copy()
    out = np.zeros(grid.shape, np.float32)
    x0, x1, y0, y1 = grid.cols
    ylo, yhi, zlo, zhi = grid.need
    p = w[zlo:zhi]  # a view: the needed planes
    p[:, :y0, x0:x1] = p[:, y0 : y0 + 1, x0:x1]
    p[:, y1:, x0:x1] = p[:, y1 - 1 : y1, x0:x1]
    if stage >= 1:
        p[:, :, x0:x1] *= -1
        p[:, ylo:, x0:x1] *= 0.5
    p[:, ylo:yhi, :x0] = p[:, ylo:yhi, x0 : x0 + 1]
    p[:, ylo:yhi, x1:] = p[:, ylo:yhi, x1 - 1 : x1]
    out[zlo:zhi, ylo:yhi] = p[:, ylo:yhi]
    nyp, nxp, nc = grid.shape[1:]
    if stage >= 2 and nc == 1:  # full 16-row groups: tiles but the last stored transposed
        for g in range(ylo, yhi - 15, 16):
            for t in range(0, (nxp - 1) // 8 * 8, 8):
                for h in (g, g + 8):
                    p[:, h : h + 8, t : t + 8] = p[:, h : h + 8, t : t + 8].swapaxes(1, 2)
    return out, w


@pytest.mark.parametrize("stage", [0, 1, 2])
@pytest.mark.parametrize("shape, reach", [(FLOOR_SHAPE, 2), (FLOOR_SHAPE, None), ((4, 5, 9, 2), 2)])
def test_yx_floor_outputs_the_plane(stage, shape, reach):
    """prefilter_yx_floor writes the needed rows of the work volume (after the edge copies
    and, from stage 1, the y round trip) as float32, zeros elsewhere; stage 2's transposes
    leave the output the same and the work volume's tiles transposed in place."""
    rt = get_runtime()
    grid = floor_grid(shape, reach)
    work = np.random.default_rng(2).standard_normal(grid.shape)
    want_out, want_work = expected_yx_floor(work, grid, stage)
    out = np.full(grid.shape, 5.0, np.float32)
    status = np.zeros(1, np.int32)
    bufs = [launch.scratch_buffer(rt, a) for a in (work, out, status)]
    defines = launch.prefilter_defines(rt, np.float32)
    launch.launch_prefilter_yx_floor(rt, defines, grid, *bufs, stage).wait()
    for buf, a in zip(bufs, (work, out, status), strict=True):
        launch.sync_to_host(rt, buf, a)
    np.testing.assert_array_equal(out, want_out)
    np.testing.assert_array_equal(work, want_work)
    assert status[0] == 0


@pytest.mark.parametrize("stage", [0, 1, 2])
@pytest.mark.parametrize("reach, row, col", [(2, 3, 30), (None, -1, -1)])
def test_yx_floor_flags_non_finite_values(stage, reach, row, col):
    """An inf in a 16-row group (vectors, or stage 2's transposes) or in the last needed
    value (the conversion's scalar tail: 10 rows of 164) sets the status."""
    rt = get_runtime()
    grid = floor_grid(reach=reach)
    defines = launch.prefilter_defines(rt, np.float32)
    work = np.ones(grid.shape)
    work[grid.need[2], grid.need[0] + row if row >= 0 else grid.need[1] - 1, col] = np.inf
    out, status = np.zeros(grid.shape, np.float32), np.zeros(1, np.int32)
    bufs = [launch.scratch_buffer(rt, a) for a in (work, out, status)]
    launch.launch_prefilter_yx_floor(rt, defines, grid, *bufs, stage).wait()
    launch.sync_to_host(rt, bufs[2], status)
    assert status[0] == 1


def test_yx_floor_refuses_bad_stages():
    rt = get_runtime()
    grid, a = floor_grid(), np.zeros(1, np.int32)
    bufs = [launch.scratch_buffer(rt, a)] * 3
    with pytest.raises(ValueError, match="stage is 0 to 2, got 3"):
        launch.launch_prefilter_yx_floor(rt, {}, grid, *bufs, 3)
