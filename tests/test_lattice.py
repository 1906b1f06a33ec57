"""Lattice JSON files and the `birffd solve` command."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from nets import FIG2_WEIGHTS, FIG3_WEIGHTS, fig3, weight_array

from birffd_cl import LatticeFileError, NotBirationalError, load_lattice, save_lattice, solve
from birffd_cl.apps.cli import main
from birffd_cl.core.lattice import example_path


@pytest.mark.parametrize("name,weights", [("figure2", FIG2_WEIGHTS), ("figure3", FIG3_WEIGHTS)])
def test_bundled_examples(name, weights):
    ffd = load_lattice(example_path(name))
    np.testing.assert_allclose(ffd.weights, weight_array(weights), rtol=1e-12)


def test_save_load_round_trip(tmp_path):
    ffd = solve(fig3(), [1.0, 2.0, 0.5, 1.5])
    path = save_lattice(tmp_path / "net.json", ffd, units="mm", name="test")
    back = load_lattice(path)
    np.testing.assert_array_equal(back.control_points, ffd.control_points)
    np.testing.assert_array_equal(back.weights, ffd.weights)
    assert back.kind == ffd.kind
    doc = json.loads(path.read_text())
    assert doc["units"] == "mm" and doc["kind"] == "112"
    assert list(tmp_path.iterdir()) == [path]


def write(tmp_path, doc, name="bad.json"):
    path = tmp_path / name
    path.write_text(doc if isinstance(doc, str) else json.dumps(doc))
    return path


def good_doc():
    return json.loads(example_path("figure3").read_text())


@pytest.mark.parametrize(
    "mutate,message",
    [
        (lambda d: d.pop("control_points"), "missing field 'control_points'"),
        (lambda d: d.update(extra=1), "unknown field"),
        (lambda d: d.update(control_points=[[0, 0, 0]] * 7), "shape"),
        (lambda d: d.update(free_weights=[1, 1, 1]), "free_weights"),
        (lambda d: d.update(free_weights=[1, "x", 1, 1]), "rational"),
        (lambda d: d.update(free_weights=[1, True, 1, 1]), "number"),
        (lambda d: d.update(kind="111"), "'kind' says 111"),
        (lambda d: d["weights"][1][1].__setitem__(1, "2"), "stored weight w111"),
        (lambda d: d.update(version=7), "unsupported version"),
        (lambda d: d.update(format="other"), "'format'"),
        (lambda d: d.update(units=3), "'units' must be a string"),
    ],
)
def test_invalid_files(tmp_path, mutate, message):
    doc = good_doc()
    mutate(doc)
    path = write(tmp_path, doc)
    with pytest.raises(LatticeFileError, match=message) as err:
        load_lattice(path)
    assert str(path) in str(err.value)


def test_huge_and_nonfinite_numbers(tmp_path):
    doc = good_doc()
    doc["control_points"][0][0][0][0] = "1e400"
    with pytest.raises(LatticeFileError, match="not finite"):
        load_lattice(write(tmp_path, doc))
    text = example_path("figure3").read_text().replace('"1/2"', "NaN", 1)
    with pytest.raises(LatticeFileError, match="not finite"):
        load_lattice(write(tmp_path, text, "nan.json"))


def test_unreadable_files(tmp_path):
    with pytest.raises(LatticeFileError, match="no such lattice file"):
        load_lattice(tmp_path / "missing.json")
    with pytest.raises(LatticeFileError, match="empty"):
        load_lattice(write(tmp_path, ""))
    with pytest.raises(LatticeFileError, match="not valid JSON .line 1"):
        load_lattice(write(tmp_path, '{"control_points": [1, 2'))
    with pytest.raises(LatticeFileError, match="top level"):
        load_lattice(write(tmp_path, "[1, 2, 3]"))


def test_not_birational_file_names_file(tmp_path):
    doc = good_doc()
    doc.pop("weights")
    doc.pop("kind")
    doc["control_points"][1][1][1] = [9, 1, 4]
    path = write(tmp_path, doc)
    with pytest.raises(NotBirationalError, match="bad.json"):
        load_lattice(path)


def test_cli_solve_text(capsys):
    assert main(["solve", "figure3"]) == 0
    out = capsys.readouterr().out
    assert "kind: 112" in out and "V = (-4, 1, 0)" in out
    assert "w110 = 1.05555555556" in out
    assert "u = N/(N+M)" in out


def test_cli_solve_json(capsys):
    assert main(["solve", str(example_path("figure2")), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["kind"] == "111"
    assert report["weights"]["w111"] == pytest.approx(936662 / 837057, rel=1e-12)
    assert len(report["inverse_coefficients"]) == 72
    assert set(report["planes"]) == {"Σ0", "Σ1", "T0", "T1", "Υ0", "Υ1"}


def test_cli_errors_exit_2_without_traceback(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text("{")
    for args in (["solve", str(bad)], ["solve", str(tmp_path / "none.json")]):
        proc = subprocess.run(
            [sys.executable, "-m", "birffd_cl.apps.cli", *args], capture_output=True, text=True
        )
        assert proc.returncode == 2
        assert "Traceback" not in proc.stderr
        assert proc.stderr.count("\n") == 1 and "error:" in proc.stderr
