"""The benchmark's baselines (Newton, VTK, scipy) and a quick end-to-end run."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest
from nets import PERMUTATIONS, fig2, fig3, parallelepiped, permute_net, random_apex_net

from birffd_cl import solve
from birffd_cl.bench import baselines, measure, runs, suite
from birffd_cl.bench.newton import FusedEvaluator, affine_guess, newton_inverse, solve3
from birffd_cl.core.grid import Grid
from birffd_cl.core.lattice import example_path, load_lattice
from birffd_cl.engine.warp import PARAM_ERROR_BOUND, warp


@pytest.fixture(scope="module", params=["figure2", "figure3"])
def paper_ffd(request):
    return load_lattice(example_path(request.param))


def cube_points(n, seed=0):
    return np.random.default_rng(seed).random((n, 3))


# --- Newton -----------------------------------------------------------------------------------


def test_fused_evaluator_matches_ffd(paper_ffd):
    stu = cube_points(500) * 1.4 - 0.2
    value, jac = FusedEvaluator(paper_ffd).value_and_jacobian(stu)
    np.testing.assert_allclose(value, paper_ffd.forward(stu), rtol=0, atol=1e-12)
    np.testing.assert_allclose(jac, paper_ffd.jacobian(stu), rtol=0, atol=1e-11)
    np.testing.assert_allclose(FusedEvaluator(paper_ffd).value(stu), value, atol=1e-13)


@pytest.mark.parametrize("evaluator", ["fused", "ffd"])
def test_newton_matches_closed_form(paper_ffd, evaluator):
    stu = cube_points(3000, seed=1)
    xyz = paper_ffd.forward(stu)
    found, iters, conv = newton_inverse(paper_ffd, xyz, evaluator=evaluator)
    assert conv.all()
    # The step that falls below tol leaves a quadratically smaller error.
    assert np.abs(found - stu).max() < 1e-3 * PARAM_ERROR_BOUND
    assert np.abs(found - paper_ffd.inverse(xyz)).max() < 1e-3 * PARAM_ERROR_BOUND
    assert iters.min() >= 1 and iters.max() <= 12
    assert 2 <= iters.mean() <= 8


def test_newton_on_other_classes():
    rng = np.random.default_rng(5)
    nets = [solve(permute_net(fig2(), p)) for p in PERMUTATIONS[:3]]
    nets += [solve(permute_net(fig3(), p)) for p in PERMUTATIONS[3:]]
    nets += [solve(random_apex_net(rng)), solve(parallelepiped(rng))]
    for ffd in nets:
        stu = cube_points(400, seed=2)
        found, _, conv = newton_inverse(ffd, ffd.forward(stu))
        assert conv.all(), ffd.kind
        np.testing.assert_allclose(found, stu, atol=1e-8)


def test_newton_iteration_reporting(paper_ffd):
    # An affine net: the affine start is exact, the first step is ~0: one iteration.
    box = solve(parallelepiped(np.random.default_rng(3)))
    stu = cube_points(200)
    found, iters, conv = newton_inverse(box, box.forward(stu))
    assert conv.all() and (iters == 1).all()
    np.testing.assert_allclose(found, stu, atol=1e-10)
    # One iteration is not enough for a curved net: counted, flagged, not converged.
    xyz = paper_ffd.forward(cube_points(500, seed=4))
    _, iters, conv = newton_inverse(paper_ffd, xyz, max_iter=1)
    assert (iters == 1).all() and not conv.any()
    # A looser tolerance needs no more iterations than a tighter one.
    _, loose, _ = newton_inverse(paper_ffd, xyz, tol=1e-3)
    _, tight, _ = newton_inverse(paper_ffd, xyz, tol=1e-12)
    assert (loose <= tight).all() and loose.sum() < tight.sum()


def test_newton_points_outside(paper_ffd):
    lo, hi = paper_ffd.bounds()
    far = np.array([lo - 50 * (hi - lo), hi + 50 * (hi - lo)])
    stu, iters, conv = newton_inverse(paper_ffd, far)
    assert not conv.any() and (iters >= 1).all()
    with np.errstate(invalid="ignore"):
        assert not np.all((stu >= 0) & (stu <= 1), axis=1).any()


def test_newton_arguments():
    ffd = load_lattice(example_path("figure2"))
    with pytest.raises(ValueError, match="evaluator"):
        newton_inverse(ffd, np.zeros((1, 3)), evaluator="nope")
    with pytest.raises(ValueError, match="tol"):
        newton_inverse(ffd, np.zeros((1, 3)), tol=0)


def test_solve3_and_affine_guess():
    rng = np.random.default_rng(0)
    jac = rng.normal(size=(50, 3, 3)) + 3 * np.eye(3)
    rhs = rng.normal(size=(50, 3))
    np.testing.assert_allclose(
        solve3(jac, rhs), np.linalg.solve(jac, rhs[..., None])[..., 0], atol=1e-12
    )
    cp = parallelepiped(rng)
    a, b = affine_guess(solve(cp))
    np.testing.assert_allclose(b, cp[0, 0, 0], atol=1e-12)
    np.testing.assert_allclose(a[:, 0], cp[1, 0, 0] - cp[0, 0, 0], atol=1e-12)


# --- sampling convention, scipy, VTK ----------------------------------------------------------


def test_sample_at_params_index_convention():
    vol = np.random.default_rng(0).random((5, 6, 7), dtype=np.float32)
    iz, iy, ix = np.meshgrid(*(np.arange(n) for n in vol.shape), indexing="ij")
    n = np.array(vol.shape[::-1], float)
    stu = (np.stack([ix, iy, iz], axis=-1) + 0.5) / n  # voxel centres
    np.testing.assert_allclose(baselines.sample_at_params(vol, stu), vol, atol=1e-6)
    assert baselines.sample_at_params(vol, np.full((2, 3), 1.5)).tolist() == [0.0, 0.0]


@pytest.fixture(scope="module")
def small_case():
    return runs.Case("figure3", load_lattice(example_path("figure3")), 14, 14)


def test_scipy_baseline_and_newton_match_reference(small_case):
    ref, _ = runs.run_numpy_reference(small_case)(False)
    band = runs.face_band(small_case)
    assert band.mean() < 0.05
    for run in (baselines.run_scipy(small_case), baselines.run_newton(small_case)):
        out, secs = run(True)
        assert secs["e2e"] > 0
        err = runs.image_error(out, ref.astype(np.float64), band)
        assert err["max_abs_error"] < 1e-4 and err["fraction_off"] == 0


def test_newton_run_reports(small_case):
    info = {}
    out, _ = baselines.run_newton(small_case, info=info, planes=3)(True)
    assert out.shape == small_case.out_grid.shape
    assert info["inside_voxels"] > 0
    assert info["nonconverged_inside_fraction"] == 0
    assert 1 <= info["iterations_inside_mean"] <= info["iterations_inside_max"] <= 20
    assert info["param_error_max_inside"] < 1e-3 * PARAM_ERROR_BOUND


def test_vtk_reslice_error_is_reported(small_case):
    cfg = baselines.VtkConfig(32, "cubic", 2.0, 1e-6, 50)
    out, secs = baselines.run_vtk(small_case, cfg)(False)
    assert out.shape == small_case.out_grid.shape and out.dtype == np.float32
    assert secs["e2e"] > secs["reslice"] > 0
    ref, _ = runs.run_numpy_reference(small_case)(False)
    err = runs.image_error(out, ref.astype(np.float64), runs.face_band(small_case))
    assert np.isfinite(err["max_abs_error"]) and 0 <= err["fraction_off"] < 0.05
    # VTK's inverse maps output points to input points: compare with the closed form.
    ffd = small_case.ffd
    stu = cube_points(300, seed=7) * 0.9 + 0.05
    _, inverse = baselines.vtk_grid_transform(small_case, cfg)
    got = baselines.vtk_map_points(inverse, ffd.forward(stu))
    ext = small_case.hi - small_case.lo
    assert np.median(np.abs((got - small_case.lo) / ext - stu)) < 1e-4


def test_vtk_calibration_table(small_case):
    cfg, table, reached = baselines.vtk_calibrate(small_case, quick=True, n_points=300)
    assert sum(bool(r.get("chosen")) for r in table) == 1
    assert all(np.isfinite(r["param_error_median"]) and r["all_mpts_s"] > 0 for r in table)
    assert isinstance(reached, bool) and cfg.nodes in (16, 32)


# --- timing helpers, OpenCL pieces ------------------------------------------------------------


def test_timed_slow_rule_and_memory():
    calls = []

    def run(first):
        calls.append(first)
        big = np.ones(6 << 20) if first else None  # 48 MiB
        return big, {"e2e": 11.0 if first else 0.1}

    t = measure.timed(run, repeats=5, slow_repeats=2, warmup=lambda: None)
    assert t.slow and t.runs == 2 and calls == [True, False]
    assert t.traced_peak >= 6 << 23
    fast = measure.timed(
        lambda first: (None, {"e2e": 0.01}), repeats=5, slow_repeats=1, min_seconds=0.0
    )
    assert not fast.slow and fast.runs == 5
    more = measure.timed(lambda first: (None, {"e2e": 0.01}), repeats=5, slow_repeats=1)
    assert more.runs == measure.MAX_REPEATS  # 40 x 0.01 s < MIN_TIMED_SECONDS
    enough = measure.timed(lambda first: (None, {"e2e": 0.2}), repeats=5, slow_repeats=1)
    assert enough.runs == 5
    assert fast.figures("e2e", 10**6)["best_mvox_s"] == pytest.approx(100.0)


def test_memory_probe_sees_rss():
    with measure.MemoryProbe() as probe:
        a = np.ones(8 << 20)  # 64 MiB, touched
        a[::512] = 2
        del a
    assert probe.traced_peak >= 8 << 23
    assert probe.rss_peak is not None and probe.rss_peak >= 32 << 20


@pytest.mark.parametrize(("order", "dtype"), [(1, "float32"), (0, "uint8"), (3, "float32")])
def test_kernel_launcher_matches_warp(small_case, order, dtype):
    from birffd_cl.engine.opencl import get_runtime

    rt = get_runtime()
    for variant in ("row", "voxel"):
        run, output = runs.kernel_launcher(rt, small_case, variant, order, dtype)
        assert run(measure.DEFAULT_LOCAL[variant]) > 0
        expected = warp(
            small_case.volume(dtype),
            small_case.ffd,
            order=order,
            variant=variant,
            **small_case.warp_kwargs(),
        )
        np.testing.assert_array_equal(output(), expected)
        assert run(2) > 0  # another work-group size, same kernel
        np.testing.assert_array_equal(output(), expected)


def test_case_spec_and_grid_params(small_case):
    spec = small_case.spec(3, "uint8")
    assert spec.in_grid == small_case.in_grid and spec.out_grid == small_case.out_grid
    assert (spec.order, spec.out_dtype, spec.channels) == (3, np.uint8, 1)
    # the stage blocks' parameters are the closed form's at the output voxel centres
    grid = small_case.out_grid
    got = runs.grid_params(spec.map, (2, 5))
    want = small_case.ffd.inverse(grid.world_points((2, 5)).reshape(-1, 3))
    np.testing.assert_allclose(got.reshape(-1, 3), want, atol=1e-9)
    # a chain: the first map's parameters of D^-1 (NaN where a later map is left)
    from birffd_cl import compose
    from birffd_cl.engine.spec import WarpSpec

    d1 = load_lattice(example_path("figure2"))
    d1 = d1.with_rest_box(d1.bounds())
    chain = compose(d1, load_lattice(example_path("figure3")).with_rest_box(d1.bounds()))
    lo, hi = d1.bounds()
    spec = WarpSpec.build(
        chain,
        Grid((8,) * 3, tuple((hi - lo) / 8), tuple(lo + (hi - lo) / 16)),
        output_shape=(6, 7, 8),
    )
    got = runs.grid_params(spec.map, (0, 6)).reshape(-1, 3)
    want = chain.inverse(spec.out_grid.world_points((0, 6)).reshape(-1, 3))
    with np.errstate(invalid="ignore"):
        inside = np.all((want > 1e-6) & (want < 1 - 1e-6), axis=1)
    assert inside.sum() > 20
    np.testing.assert_allclose(got[inside], want[inside], atol=1e-8)


def test_environment_fields():
    from birffd_cl.engine.opencl import get_runtime

    env = measure.environment(get_runtime())
    for key in ("cpu", "pocl", "llvm", "compute_units", "env", "work_group", "vtk"):
        assert key in env
    assert env["compute_units"] >= 1


# --- the whole run ----------------------------------------------------------------------------


def test_run_bench_quick(tmp_path):
    lines = []
    json_path, png = tmp_path / "bench.json", tmp_path / "bench.png"
    res = suite.run_bench(
        None,
        (0, 1),
        ("uint8", "float32"),
        repeats=2,
        slow_repeats=1,
        quick=True,
        json_path=str(json_path),
        plot_path=str(png),
        out=lines.append,
    )
    methods = {r["method"] for r in res["rows"]}
    for expected in (
        "numpy reference",
        "numpy closed form + map_coordinates",
        "newton + map_coordinates",
        "newton (ffd.forward/.jacobian)",
        "vtk reslice (inverse grid transform)",
        "vtk reslice, Update() only",
        "opencl row kernel only",
        "opencl row end to end",
        "opencl voxel kernel only",
        "opencl voxel end to end",
    ):
        assert expected in methods
    assert all(r["best_mvox_s"] > 0 and r["median_mvox_s"] > 0 for r in res["rows"])
    assert all(r["runs"] == 2 for r in res["rows"])
    assert {r["size"] for r in res["rows"]} == set(suite.QUICK_SIZES)
    assert res["floors"] and all(f["copy_kernel"]["best_mvox_s"] > 0 for f in res["floors"])
    assert res["newton"] and res["vtk_calibration"] and res["workgroup_sweep"]
    assert res["scaling"] and res["targets"]
    assert res["lattices"] and len(res["lattice_targets"]) == 2 * 2 * len(suite.QUICK_SIZES)
    e2e = [r for r in res["rows"] if r["clock"] == "e2e"]
    assert all(r["rss_mib"] is not None for r in e2e)
    f32 = [
        r
        for r in res["rows"]
        if r["method"].startswith("opencl row") and r["order"] == 1 and r["dtype"] == "float32"
    ]
    # a speed ratio, not a target: at the quick sizes a loaded machine can reverse it
    # (targets live in the benchmark's own report); it must be a measured, positive ratio
    assert all(r["x_newton"] > 0 and np.isfinite(r["x_newton"]) for r in f32)
    assert all(r["max_abs_error"] < 1e-3 for r in f32)
    text = "\n".join(lines)
    assert "PoCL" in text and "LLVM" in text and "slow repeats" in text
    loaded = json.loads(json_path.read_text())
    assert loaded["settings"]["slow_repeats"] == 1 and len(loaded["rows"]) == len(res["rows"])
    import matplotlib.image

    img = matplotlib.image.imread(str(png))
    assert img.shape[0] > 200 and img.shape[1] > 400
    rgb = img[..., :3]
    assert rgb.std() > 0.05 and (rgb < 0.5).mean() > 0.001  # lines drawn, not blank
    # the README's tables come from this JSON
    table = _readme_table()
    lines = table.tables(loaded).splitlines()
    assert "work-groups: row kernel (4, 8)" in lines[0]
    assert len([ln for ln in lines if ln.startswith("| figure")]) == len(loaded["rows"])
    targets = table.targets(loaded).splitlines()
    assert len(targets) == 2 + len(loaded["targets"]) and "met" in targets[2]
    scaling = table.scaling(loaded).splitlines()
    cells = 6 + len(suite.QUICK_SIZES)
    assert len(scaling) > 2 and all(ln.count("|") == cells for ln in scaling[2:])


def _readme_table():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "readme_table.py"
    spec = importlib.util.spec_from_file_location("readme_table", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_cli_entry(tmp_path):
    parser = suite.add_bench_arguments(argparse.ArgumentParser())
    args = parser.parse_args(
        [
            "--quick",
            "--sizes",
            "10",
            "--methods",
            "opencl,copy",
            "--orders",
            "1",
            "--dtypes",
            "float32",
            "--repeats",
            "1",
            "--nets",
            "figure2",
            "--json",
            str(tmp_path / "b.json"),
        ]
    )
    assert suite.bench_main(args) == 0
    data = json.loads((tmp_path / "b.json").read_text())
    assert {r["method"] for r in data["rows"]} == {
        f"opencl {v} {c}" for v in ("row", "voxel") for c in ("kernel only", "end to end")
    }
    with pytest.raises(ValueError, match="unknown methods"):
        suite.run_bench((10,), (1,), ("float32",), methods=("magic",), out=lambda s: None)
    assert suite.bench_main(parser.parse_args(["--methods", "magic"])) == 2


def test_grid_and_case_placement():
    case = runs.Case("figure2", load_lattice(example_path("figure2")), 10, 12)
    lo, hi = case.ffd.bounds()
    in_box = Grid((10,) * 3, tuple(case.spacing), tuple(case.origin)).box()
    np.testing.assert_allclose(in_box[0], lo)
    np.testing.assert_allclose(in_box[1], hi)
    np.testing.assert_allclose(case.out_grid.box()[0], lo)
    assert case.out_grid.shape == (12, 12, 12)
    assert case.volume("uint8").dtype == np.uint8


def test_slow_methods_skipped_when_predicted_too_slow():
    res = suite.run_bench(
        (8, 10),
        (1,),
        ("float32",),
        repeats=1,
        methods=("numpy", "newton"),
        nets=("figure2",),
        slow_max_seconds=1e-9,
        out=lambda s: None,
    )
    sizes = {r["size"] for r in res["rows"] if r["method"].startswith("newton")}
    assert sizes == {8} and len(res["skipped"]) == 1 and "predicted" in res["skipped"][0]


# --- lattices ---------------------------------------------------------------------------------


def test_bench_lattices_on_the_case_box(small_case):
    """The bench's lattices lie on the case's box (outer faces at rest for the column
    lattice), and numpy + scipy on them is the numpy reference's warp."""
    from birffd_cl.bench import lattices

    lats = lattices.build_lattices(small_case)
    assert [lats[k].kind for k in ("plane", "column")] == ["plane", "column"]
    assert all(lat.cells == lattices.CELLS for lat in lats.values())
    assert lats["column"].outside == "identity"
    for lat in lats.values():
        lo, hi = lat.bounds()
        np.testing.assert_allclose(lo, small_case.lo, atol=1e-12)
        np.testing.assert_allclose(hi, small_case.hi, atol=1e-12)
    dz = np.abs(lats["column"].control_points - lats["plane"].control_points)
    assert 0.05 < dz[..., 2].max() / (small_case.hi - small_case.lo)[2] <= lattices.COLUMN_BUMP
    vol = small_case.volume("float32")
    for lat in lats.values():
        out, secs = lattices.run_lattice_scipy(small_case, lat)(True)
        ref = warp(vol, lat, order=1, backend="numpy", **small_case.warp_kwargs())
        assert secs["e2e"] > 0 and np.count_nonzero(ref) == ref.size
        np.testing.assert_allclose(out, ref, atol=1e-5)


def test_run_bench_lattices_only(tmp_path):
    lines = []
    res = suite.run_bench(
        (10,),
        None,
        None,
        repeats=1,
        slow_repeats=1,
        quick=True,
        nets=("figure2",),
        methods=("lattices",),
        out=lines.append,
        json_path=str(tmp_path / "lat.json"),
    )
    assert res["rows"] == []
    rows = res["lattices"]
    assert {r["lattice"] for r in rows} == {"single", "single-fill", "plane", "column"}
    refs = ("single", "single-fill")
    timed_rows = [r for r in rows if r["lattice"] not in refs and r["method"].startswith("opencl")]
    assert {(r["lattice"], r["method"]) for r in timed_rows} == {
        (k, f"opencl {v} {c}")
        for k in ("plane", "column")
        for v in ("row", "voxel")
        for c in ("kernel only", "end to end")
    }
    for r in timed_rows:
        assert np.isfinite(r["x_single"]) and r["x_single"] > 0
        assert np.isfinite(r["x_fill"]) and r["x_fill"] > 0
        assert r["single_ok"] == (r["x_fill"] >= 0.5)
        assert np.isfinite(r["x_numpy_scipy"]) and r["x_numpy_scipy"] > 0
        assert isinstance(r["single_ok"], bool) and isinstance(r["scipy_ok"], bool)
        assert r["inside_fraction"] == 1.0 and r["max_abs_error"] < 1e-4
    targets = res["lattice_targets"]
    assert [t["lattice"] for t in targets] == ["plane", "column"]
    assert all(np.isfinite(t["x_single"]) and np.isfinite(t["x_numpy_scipy"]) for t in targets)
    assert all(np.isfinite(t["x_fill"]) and t["fill_variant"] in ("row", "voxel") for t in targets)
    text = "\n".join(lines)
    assert "x single" in text and "lattice targets" in text and "numpy+scipy" in text
    loaded = json.loads((tmp_path / "lat.json").read_text())
    assert len(loaded["lattices"]) == len(rows) and len(loaded["lattice_targets"]) == 2
    args = suite.add_bench_arguments(argparse.ArgumentParser()).parse_args(
        [
            "--methods",
            "lattices",
            "--sizes",
            "8",
            "--nets",
            "figure3",
            "--repeats",
            "1",
            "--quick",
            "--json",
            str(tmp_path / "cli.json"),
        ]
    )
    assert suite.bench_main(args) == 0
    assert json.loads((tmp_path / "cli.json").read_text())["lattice_targets"]
