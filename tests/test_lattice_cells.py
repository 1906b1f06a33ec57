"""Lattices of birational cells (MATH.md section 7), checked against independent truths:
each cell solved alone by `solve`, forward maps of neighbouring cells on their shared
faces, round trips through the closed-form inverse, finite differences."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

import birffd_cl as bf
from birffd_cl.core.cells import column_lattice, plane_lattice, solve_lattice
from tests.nets import central_jacobian

LO, HI = np.array([0.0, 0.0, 0.0]), np.array([40.0, 44.0, 48.0])


def bumped_column(seed=0, amount=3.0):
    off = np.zeros((5, 5, 5))
    off[1:4, 1:4, 1:4] = np.random.default_rng(seed).uniform(-amount, amount, (3, 3, 3))
    return column_lattice((LO, HI), (4, 4, 4), offsets=off)


APEX = np.array([15.0, 25.0, -30.0])


def radial_column(seed=0, amount=3.0):
    """Interior vertices slid along their lines through a finite apex below the box."""
    off = np.zeros((5, 5, 5))
    off[1:4, 1:4, 1:4] = np.random.default_rng(seed).uniform(-amount, amount, (3, 3, 3))
    return column_lattice((LO, HI), (4, 4, 4), apex=APEX, offsets=off)


def tilted_planes():
    sp = [(-x0, 1, 0.02 * i, 0) for i, x0 in enumerate([0, 10, 20, 30, 40])]
    tp = [(-y0, 0.01 * i, 1, 0) for i, y0 in enumerate([0, 11, 22, 33, 44])]
    up = [(-z0, 0, 0.015 * i, 1) for i, z0 in enumerate([0, 12, 24, 36, 48])]
    return plane_lattice(sp, tp, up, free_weights=(1, 1.2, 0.9, 1.1))


LATTICES = {"plane": tilted_planes, "column": bumped_column, "apex": radial_column}
KINDS = {"plane": "plane", "column": "column", "apex": "column"}


@pytest.mark.parametrize("kind", LATTICES)
def test_cells_glue_continuously(kind):
    """On every shared face the two cells' forward maps agree (measured 1e-14 of the size;
    stated 1e-11)."""
    lat = LATTICES[kind]()
    assert lat.kind == KINDS[kind] and lat.cells == (4, 4, 4)
    g = np.linspace(0, 1, 7)
    a, b = (v.ravel() for v in np.meshgrid(g, g, indexing="ij"))
    worst = 0.0
    for idx in itertools.product(range(4), repeat=3):
        for axis in range(3):
            nb = list(idx)
            nb[axis] += 1
            if nb[axis] > 3:
                continue
            p = np.empty((a.size, 3))
            rest = [m for m in range(3) if m != axis]
            p[:, rest] = np.stack([a, b], axis=-1)
            p[:, axis] = 1.0
            q = p.copy()
            q[:, axis] = 0.0
            mine = lat.cell(*idx).forward(p)
            theirs = lat.cell(*nb).forward(q)
            worst = max(worst, float(np.abs(mine - theirs).max()))
    assert worst < 1e-11 * np.linalg.norm(HI - LO), worst


@pytest.mark.parametrize("kind", LATTICES)
def test_each_cell_is_the_papers_map(kind):
    """`solve(cell points, its four free weights)` gives the cell's weights: each cell is
    exactly the paper's birational map for its net."""
    lat = LATTICES[kind]()
    for idx in itertools.product(range(4), repeat=3):
        cell = lat.cell(*idx)
        a, b, c = idx
        alone = bf.solve(lat.control_points[a : a + 2, b : b + 2, c : c + 2], cell.free_weights)
        np.testing.assert_allclose(alone.weights, cell.weights, rtol=1e-12)
        assert cell.kind in (("111",) if kind == "plane" else ("111", "112"))
    if kind == "apex":  # and so is each cell of the rest frustum
        for idx in itertools.product(range(4), repeat=3):
            cell = lat.rest_lattice.cell(*idx)
            a, b, c = idx
            net = lat.rest[a : a + 2, b : b + 2, c : c + 2]
            alone = bf.solve(net, cell.free_weights)
            np.testing.assert_allclose(alone.weights, cell.weights, rtol=1e-12)


@pytest.mark.parametrize("kind", LATTICES)
def test_round_trip_and_jacobians(kind):
    lat = LATTICES[kind]()
    p = np.random.default_rng(1).random((3000, 3))
    x = lat.forward(p)
    np.testing.assert_allclose(lat.inverse(x), p, atol=1e-12)
    q = np.random.default_rng(2).uniform(0.02, 0.98, (200, 3))
    q = q[np.all(np.abs(q * 4 - np.rint(q * 4)) > 0.02, axis=1)]  # away from cell faces
    e = 1e-7
    fd = central_jacobian(lat.forward, q, e)
    np.testing.assert_allclose(lat.jacobian(q), fd, rtol=1e-6, atol=1e-6)
    xq = lat.forward(q)
    fd_inv = central_jacobian(lat.inverse, xq, e)
    np.testing.assert_allclose(lat.inverse_jacobian(xq), fd_inv, rtol=1e-5, atol=1e-8)


def test_one_cell_lattice_is_solves_map():
    cp = tilted_planes().control_points[[0, -1]][:, [0, -1]][:, :, [0, -1]]
    lat = solve_lattice(cp, (1, 1.2, 0.9, 1.1))
    ffd = bf.solve(cp, (1, 1.2, 0.9, 1.1))
    assert lat.cells == (1, 1, 1)
    np.testing.assert_allclose(lat.cell(0, 0, 0).weights, ffd.weights, rtol=1e-14)
    p = np.random.default_rng(3).random((100, 3))
    np.testing.assert_allclose(lat.forward(p), ffd.forward(p), atol=1e-12)


def test_column_lattice_is_the_identity_outside():
    """Interior vertices moved along their columns: the outer faces stay at rest pointwise
    (measured 1e-15; `outside="identity"` checks it), and `deform` is the identity outside
    the rest box and continuous across its faces."""
    lat = bumped_column()
    assert lat.outside == "identity"
    lat = lat.with_rest_box((LO, HI))
    g = np.linspace(0, 1, 11)
    a, b = (v.ravel() for v in np.meshgrid(g, g, indexing="ij"))
    for axis, side in itertools.product(range(3), (0.0, 1.0)):
        p = np.empty((a.size, 3))
        p[:, [m for m in range(3) if m != axis]] = np.stack([a, b], axis=-1)
        p[:, axis] = side
        np.testing.assert_allclose(lat.forward(p), LO + p * (HI - LO), atol=1e-12)
    x = np.random.default_rng(4).uniform(LO - 10, HI + 10, (5000, 3))
    inside = np.all((x >= LO) & (x <= HI), axis=1)
    np.testing.assert_array_equal(lat.deform(x)[~inside], x[~inside])
    np.testing.assert_array_equal(lat.deform_inverse(x)[~inside], x[~inside])
    moved = np.abs(lat.deform(x[inside]) - x[inside]).max()
    assert 0.5 < moved < 3.0


def test_invalid_lattices_are_refused_with_the_cell():
    off = np.zeros((5, 5, 5))
    off[2, 2, 2] = 30.0  # past the vertex above: the cells cross
    with pytest.raises(bf.NotBirationalError, match=r"cell \([12], [12], [12]\).*inside"):
        column_lattice((LO, HI), (4, 4, 4), offsets=off)
    lat = bumped_column()
    cp = lat.control_points.copy()
    cp[2, 2, 2, 0] += 1.0  # a vertex off its column line
    with pytest.raises(bf.NotBirationalError, match=r"vertex \(2, 2, 2\) is off the line"):
        solve_lattice(cp)
    with pytest.raises(bf.NotBirationalError, match="outer faces at rest"):
        off = np.zeros((5, 5, 5))
        off[0, 2, 2] = 2.0
        column_lattice((LO, HI), (4, 4, 4), offsets=off, outside="identity")
    with pytest.raises(bf.NotBirationalError, match="direction must be"):
        column_lattice((LO, HI), (4, 4, 4), direction=(1, 0, 0))
    with pytest.raises(bf.NotBirationalError, match="shape"):
        solve_lattice(np.zeros((1, 2, 2, 3)))
    sp = [(-x0, 1, 0, 0) for x0 in (0, 10, 30, 20, 40)]  # σ2 and σ3 swapped: cell 2 flipped
    tp = [(-y0, 0, 1, 0) for y0 in (0, 11, 22, 33, 44)]
    up = [(-z0, 0, 0, 1) for z0 in (0, 12, 24, 36, 48)]
    with pytest.raises(bf.NotBirationalError, match=r"cell \(2, 0, 0\) is flipped"):
        plane_lattice(sp, tp, up)
    # the same planes in order: a valid (regular) lattice
    assert plane_lattice(sorted(sp, key=lambda q: -q[0]), tp, up).kind == "plane"
