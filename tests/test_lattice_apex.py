"""Column lattices with a finite apex and lattices on rest positions other than the
regular grid (`D = φ ∘ φ_rest⁻¹`, MATH.md section 7).

Truths: the geometry of the lines through the apex (cross products), `D` at the vertices
(the rest vertex goes to its deformed vertex), round trips `D⁻¹(D(x)) = x`, central
differences, the input's own values outside the lattice, and the numpy reference for the
kernels (itself checked against `h(D⁻¹(X))` by `test_lattice_warp`).
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

import birffd_cl as bf
from birffd_cl.core.cells import column_lattice, plane_lattice, solve_lattice
from birffd_cl.core.chain import _cube_faces
from birffd_cl.core.lattice import lattice_document, parse_lattice
from birffd_cl.engine.warp import PARAM_ERROR_BOUND, jacobian_map, warp
from tests.nets import central_jacobian
from tests.test_lattice_cells import APEX, HI, LO, radial_column
from tests.test_lattice_warp import BIG, GRID, volume


def outside_mask(lat, x):
    """Points off the lattice (cells located by `BirationalLattice.locate`)."""
    p = lat.inverse(x)
    return ~np.all((p >= 0) & (p <= 1), axis=1)


def test_rest_frustum_lines_pass_through_the_apex():
    """Every rest and deformed vertex of a column lies on one line through V; the rest
    lattice is a plane lattice (frusta) whose far face is the box's top face."""
    lat = radial_column()
    assert lat.kind == "column" and lat.rest_lattice.kind == "plane"
    np.testing.assert_allclose(lat.apex, APEX)
    rest, cp = lat.rest, lat.control_points
    for a, b in itertools.product(range(5), range(5)):
        d = rest[a, b, -1] - APEX
        for pts in (rest[a, b], cp[a, b]):
            cross = np.cross(pts - APEX, d) / np.linalg.norm(d)
            assert np.abs(cross).max() < 1e-12
    np.testing.assert_allclose(rest[:, :, -1, 2], HI[2])
    np.testing.assert_allclose(rest[0, 0, -1, :2], LO[:2])
    np.testing.assert_allclose(rest[-1, -1, -1, :2], HI[:2])
    np.testing.assert_allclose(rest[:, :, 0, 2], LO[2])
    assert np.all(rest.reshape(-1, 3) >= LO - 1e-12) and np.all(rest.reshape(-1, 3) <= HI + 1e-12)


def test_deformation_maps_rest_vertices_and_round_trips():
    lat = radial_column()
    np.testing.assert_allclose(
        lat.deform(lat.rest.reshape(-1, 3)), lat.control_points.reshape(-1, 3), atol=1e-11
    )
    x = np.random.default_rng(5).uniform(LO - 5, HI + 5, (4000, 3))
    np.testing.assert_allclose(lat.deform_inverse(lat.deform(x)), x, atol=1e-10)
    np.testing.assert_allclose(lat.deform(lat.deform_inverse(x)), x, atol=1e-10)
    # dD⁻¹/dx by the chain rule (rest lattice's Jacobian times φ⁻¹'s) against differences
    inner = x[~outside_mask(lat, x)]
    p = lat.inverse(inner)
    keep = np.all(np.abs(p * 4 - np.rint(p * 4)) > 0.02, axis=1)  # away from cell faces
    inner, p = inner[keep], p[keep]
    jac = lat.rest_lattice.jacobian(p) @ lat.inverse_jacobian(inner)
    np.testing.assert_allclose(jac, central_jacobian(lat.deform_inverse, inner, 1e-6), atol=1e-7)


def test_outer_faces_at_rest_and_identity_outside():
    """Interior vertices moved along the lines through V: φ equals φ_rest on the outer
    faces (measured 3e-14, stated 1e-11 of the size), so `D` is the identity off the
    frustum (bitwise) and continuous across its faces."""
    lat = radial_column()
    assert lat.outside == "identity"
    p = _cube_faces(11)
    gap = np.abs(lat.forward(p) - lat.rest_lattice.forward(p)).max()
    assert gap < 1e-11 * np.linalg.norm(HI - LO), gap
    x = np.random.default_rng(6).uniform(LO - 10, HI + 10, (6000, 3))
    off = outside_mask(lat, x)
    assert 0.3 < off.mean() < 0.95
    np.testing.assert_array_equal(lat.deform(x)[off], x[off])
    np.testing.assert_array_equal(lat.deform_inverse(x)[off], x[off])
    assert 0.5 < np.abs(lat.deform(x[~off]) - x[~off]).max() < 3.0


@pytest.mark.parametrize("order", [0, 1])
def test_apex_warp_identity_outside_bitwise(order):
    """On a grid larger than the box: voxels off the frustum (inside the box too) are
    bitwise the input's, device and reference; inside, the device follows the reference."""
    lat = radial_column()
    vol = volume(BIG)
    off = outside_mask(lat, BIG.world_points().reshape(-1, 3)).reshape(BIG.shape)
    inside_box = np.all((BIG.world_points() >= LO) & (BIG.world_points() <= HI), axis=-1)
    assert np.count_nonzero(off & inside_box) > 10000  # the box around the frustum
    ref = warp(vol, lat, like=BIG, order=order, backend="numpy")
    np.testing.assert_array_equal(ref[off], vol.data[off])
    for variant in ("row", "voxel"):
        out = warp(vol, lat, like=BIG, order=order, variant=variant)
        np.testing.assert_array_equal(out[off], vol.data[off])
        assert np.abs(out - ref).max() <= (2e-5 if order else 1.5)
        if order == 0:
            assert np.mean(np.abs(out - ref) > 1e-6) < 2e-3


def test_apex_jacobian_map_and_mass_preserving():
    """The Jacobian map against `1 / det dD⁻¹/dx` by central differences (the truth, not
    the stages), and mass-preserving warps on the device against the reference."""
    lat = radial_column()
    jac = jacobian_map(BIG.shape, lat, spacing=BIG.spacing, origin=BIG.origin, like=BIG)
    ref = jacobian_map(
        BIG.shape, lat, spacing=BIG.spacing, origin=BIG.origin, like=BIG, backend="numpy"
    )
    x = BIG.world_points().reshape(-1, 3)
    p = lat.inverse(x)
    near = np.any(np.abs(p * 4 - np.rint(p * 4)) < 1e-3, axis=1)  # a kink at cell faces
    want = 1.0 / np.linalg.det(central_jacobian(lat.deform_inverse, x[~near], 1e-5))
    assert np.abs(ref.reshape(-1)[~near] - want).max() < 1e-6
    assert np.abs(jac.reshape(-1)[~near] - want).max() < 1e-4
    assert want.min() < 0.9 and want.max() > 1.1
    vol = volume(GRID)
    mref = warp(vol, lat, like=GRID, mass_preserving=True, backend="numpy")
    mcl = warp(vol, lat, like=GRID, mass_preserving=True)
    assert np.quantile(np.abs(mcl - mref), 0.999) <= 6 * PARAM_ERROR_BOUND * 48 * 1.5 * 1.3


def test_apex_lattice_as_a_later_stage():
    """A bend, then the apex lattice (the kernels' later-stage path): device against
    reference."""
    from birffd_cl.core.chain import compose
    from tests.test_chain import bends

    d1, _ = bends()
    chain = compose(d1, radial_column())
    vol = volume()
    ref = warp(vol, chain, backend="numpy", like=BIG)
    cl = warp(vol, chain, like=BIG)
    assert np.count_nonzero(ref) > 0.3 * ref.size
    assert np.quantile(np.abs(cl - ref), 0.999) <= 6 * PARAM_ERROR_BOUND * 48 * 1.5


def test_invalid_apex_lattices_are_refused():
    box = (LO, HI)
    with pytest.raises(bf.NotBirationalError, match="inside the lattice's u range"):
        column_lattice(box, (4, 4, 4), apex=(20, 20, 20))
    with pytest.raises(bf.NotBirationalError, match="not both"):
        column_lattice(box, (4, 4, 4), apex=APEX, direction=(0, 0, 1))
    off = np.zeros((5, 5, 5))
    off[2, 2, 2] = 30.0  # past the vertex above it on its line
    with pytest.raises(bf.NotBirationalError, match=r"cell \(2, 2, 2\) turns inside out"):
        column_lattice(box, (4, 4, 4), apex=APEX, offsets=off)
    off = np.zeros((5, 5, 5))
    off[2, 2, 0] = -40.0  # beyond the apex (the first vertex is 30 from it)
    with pytest.raises(bf.NotBirationalError, match=r"vertex \(2, 2, 0\) moves past the apex"):
        column_lattice(box, (4, 4, 4), apex=APEX, offsets=off, outside="none")
    lat = radial_column()
    cp = lat.control_points.copy()
    cp[2, 3, 1, 0] += 0.5  # a vertex off its line through V
    with pytest.raises(bf.NotBirationalError, match=r"vertex \(2, 3, 1\) is off the line"):
        solve_lattice(cp)
    missed = r"s-plane 0 misses the apex \(15, 25, -28\) by 0.378"
    with pytest.raises(bf.NotBirationalError, match=missed):
        solve_lattice(lat.control_points, apex=APEX + (0, 0, 2.0))
    # an hourglass: every line through V = (20, 22, 24), its vertices on both sides of V
    v = np.array([20.0, 22.0, 24.0])
    feet = np.stack(np.meshgrid([-8, 0, 8], [-9, 0, 9], [20], indexing="ij"), axis=-1)
    lam = np.array([-1.0, -0.6, 0.4, 1.0]) + 0.05 * np.arange(3)[:, None, None]  # curved u
    hourglass = v + feet[:, :, :1] * lam[:, :, :, None]
    with pytest.raises(bf.NotBirationalError, match=r"apex \(20, 22, 24\) lies inside"):
        solve_lattice(hourglass)
    with pytest.raises(bf.NotBirationalError, match="outer faces at rest"):
        off = np.zeros((5, 5, 5))
        off[0, 2, 2] = 2.0
        column_lattice(box, (4, 4, 4), apex=APEX, offsets=off, outside="identity")


def tilted_planes(dx=0.0, dy=0.0, dz=0.0):
    """Three families of tilted planes; `dx`, `dy`, `dz` move interior planes."""
    sp = [(-x0, 1, 0.01 * i, 0) for i, x0 in enumerate([0, 9, 20 + dx, 31, 40])]
    tp = [(-y0, 0, 1, 0.01 * i) for i, y0 in enumerate([0, 12 + dy, 22, 32, 44])]
    up = [(-z0, 0.005 * i, 0, 1) for i, z0 in enumerate([0, 13, 24, 35 + dz, 48])]
    return sp, tp, up


def tilted(dx=0.0, dy=0.0, dz=0.0):
    return plane_lattice(*tilted_planes(dx, dy, dz)).control_points


def test_plane_lattice_on_given_rest_positions():
    """`rest=` positions other than the regular grid: `D` takes each rest vertex to its
    vertex, round trips, and the device follows the reference; the refusal of rest
    positions outside the rest box names the vertex."""
    rest = tilted()
    cp = tilted(2.0, -1.5, 2.5)  # interior planes moved
    box = (rest.reshape(-1, 3).min(axis=0), rest.reshape(-1, 3).max(axis=0))
    lat = solve_lattice(cp, rest=rest)
    assert lat.rest_lattice is not None and lat.kind == "plane"
    np.testing.assert_allclose(lat.rest_box[0], box[0])
    inner = (slice(1, 4),) * 3  # (outer vertices round to either side of the boundary)
    np.testing.assert_allclose(
        lat.deform(rest[inner].reshape(-1, 3)), cp[inner].reshape(-1, 3), atol=1e-10
    )
    x = np.random.default_rng(8).uniform(box[0] + 1, box[1] - 1, (3000, 3))
    x = x[~outside_mask(lat.rest_lattice, x)]
    np.testing.assert_allclose(lat.deform_inverse(lat.deform(x)), x, atol=1e-10)
    vol = volume()
    for mode in ("constant", "nearest"):
        ref = warp(vol, lat, like=GRID, mode=mode, backend="numpy")
        out = warp(vol, lat, like=GRID, mode=mode)
        assert np.count_nonzero(ref) > 0.5 * ref.size
        assert np.quantile(np.abs(out - ref), 0.999) <= 6 * PARAM_ERROR_BOUND * 48 * 1.5
    with pytest.raises(bf.NotBirationalError, match=r"rest vertex \(0, 0, 0\).*outside .* by 1"):
        solve_lattice(cp, rest=rest, rest_box=(box[0] + 1, box[1]))
    # the Jacobian map through a rest lattice of rational cells (tilted faces: the
    # weights vary in each cell) against central differences of D⁻¹
    jac = {
        b: jacobian_map(GRID.shape, lat, spacing=GRID.spacing, origin=GRID.origin, backend=b)
        for b in ("numpy", "opencl")
    }
    pts = GRID.world_points().reshape(-1, 3)
    sel = np.random.default_rng(12).choice(len(pts), 3000, replace=False)
    g = lat.inverse(pts[sel])
    ok = np.all((g > 0.01) & (g < 0.99), axis=1) & np.all(
        np.abs(g * 4 - np.rint(g * 4)) > 1e-3, axis=1
    )
    sel = sel[ok]
    want = 1.0 / np.linalg.det(central_jacobian(lat.deform_inverse, pts[sel], 1e-5))
    assert np.abs(want - 1).max() > 0.05
    assert np.abs(jac["numpy"].reshape(-1)[sel] - want).max() < 1e-6
    # float32: measured 1.4e-6 (the rest cells' weights vary by 2e-5 only, so this bound
    # is what catches a wrong weight term in the kernels' rest Jacobian: 6e-5)
    assert np.abs(jac["opencl"].reshape(-1)[sel] - want).max() < 1e-5
    # the same from the planes
    planes = plane_lattice(*tilted_planes(2.0, -1.5, 2.5), rest_planes=tilted_planes())
    np.testing.assert_array_equal(planes.deform_inverse(x), lat.deform_inverse(x))
    # the regular grid given as rest positions is the rest box's map: no rest lattice
    regular = column_lattice((LO, HI), (4, 4, 4)).control_points
    assert solve_lattice(regular, rest=regular).rest_lattice is None


def test_apex_lattice_files_round_trip(tmp_path):
    """`"apex"` and `"rest"` in a lattice file: written, read back to the same deformation,
    and checked (a wrong apex is refused)."""
    lat = radial_column()
    doc = lattice_document(lat)
    assert np.allclose(doc["apex"], APEX) and np.array(doc["rest"]).shape == (5, 5, 5, 3)
    back = parse_lattice(doc)
    x = np.random.default_rng(9).uniform(LO, HI, (500, 3))
    np.testing.assert_array_equal(back.deform_inverse(x), lat.deform_inverse(x))
    # in box units, without a rest box: apex and rest positions are fractions of the box
    frac = lattice_document(lat, units="box")
    frac.pop("rest_box")
    unresolved = parse_lattice(frac)
    assert isinstance(unresolved, bf.BoxLattice)
    on_box = unresolved.on_box((LO, HI))
    np.testing.assert_allclose(on_box.apex, APEX, atol=1e-12)
    np.testing.assert_allclose(on_box.deform_inverse(x), lat.deform_inverse(x), atol=1e-10)
    bad = dict(doc, apex=(APEX + (0, 0, 3.0)).tolist())
    with pytest.raises(bf.NotBirationalError, match="misses the apex"):
        parse_lattice(bad)


def test_apex_keyframes_slide_along_the_lines():
    """Frames between two apex lattices on the same frustum: the offsets along the lines
    interpolate linearly (the vertex at time t is the linear mix, still on its line), the
    apex and rest lattice are kept; another apex is refused."""
    from birffd_cl.core.keyframes import KeyframeError, interpolate

    a, b = radial_column(seed=0), radial_column(seed=1)
    mid = interpolate(a, b, 0.25)
    np.testing.assert_allclose(
        mid.control_points, 0.75 * a.control_points + 0.25 * b.control_points, atol=1e-12
    )
    np.testing.assert_allclose(mid.apex, APEX)
    np.testing.assert_array_equal(mid.rest, a.rest)
    assert mid.outside == "identity" and mid.rest_lattice is not None
    other = column_lattice((LO, HI), (4, 4, 4), apex=APEX + (1.0, 0, 0))
    with pytest.raises(KeyframeError, match="different apexes"):
        interpolate(a, other, 0.5)


@pytest.mark.parametrize("kind", ["plane", "column", "apex"])
def test_lattice_points_on_the_device(kind):
    """φ and φ⁻¹ of a lattice on the device (one launch, lattice.cl's cell search) against
    the float64 reference: inside within PARAM_ERROR_BOUND (measured 1.1e-7 of the
    parameters, 1e-7 of the diameter for φ); points off the lattice off its cube there
    too, and `deform_inverse` the identity on them."""
    from tests.test_lattice_cells import LATTICES

    lat = LATTICES[kind]()
    p = np.random.default_rng(1).random((20001, 3))
    x = lat.forward(p)
    diameter = float(np.linalg.norm(HI - LO))
    assert np.abs(lat.forward(p, backend="opencl") - x).max() < PARAM_ERROR_BOUND * diameter
    assert np.abs(lat.inverse(x, backend="opencl") - p).max() < PARAM_ERROR_BOUND
    y = np.random.default_rng(2).uniform(LO - 5, HI + 5, (5000, 3))
    off = outside_mask(lat, y)
    q = lat.inverse(y[off], backend="opencl")
    assert not np.all((q > 1e-5) & (q < 1 - 1e-5), axis=1).any()
    if lat.outside == "identity":
        np.testing.assert_array_equal(lat.deform_inverse(y[off], backend="opencl"), y[off])
    assert len(lat.inverse(np.zeros((0, 3)), backend="opencl")) == 0
    with pytest.raises(ValueError, match="backend"):
        lat.inverse(x, backend="cuda")


def test_column_lattice_on_rest_offsets():
    """`rest_offsets`: rest vertices off the regular grid along the same columns; `D`
    takes each to its vertex, is the identity outside (outer vertices kept), and the
    device follows the reference."""
    rng = np.random.default_rng(10)
    rest_off, off = np.zeros((5, 5, 5)), np.zeros((5, 5, 5))
    rest_off[1:4, 1:4, 1:4] = rng.uniform(-2, 2, (3, 3, 3))
    off[1:4, 1:4, 1:4] = rng.uniform(-2, 2, (3, 3, 3))
    lat = column_lattice((LO, HI), (4, 4, 4), offsets=off, rest_offsets=rest_off)
    assert lat.outside == "identity" and lat.rest_lattice is not None
    inner = (slice(1, 4),) * 3
    np.testing.assert_allclose(
        lat.deform(lat.rest[inner].reshape(-1, 3)),
        lat.control_points[inner].reshape(-1, 3),
        atol=1e-10,
    )
    np.testing.assert_allclose(lat.rest[..., 2] - lat.control_points[..., 2], rest_off - off)
    vol = volume(BIG)
    ref = warp(vol, lat, like=BIG, backend="numpy")
    out = warp(vol, lat, like=BIG)
    x = BIG.world_points()
    outside = ~np.all((x >= LO) & (x <= HI), axis=-1)
    np.testing.assert_array_equal(out[outside], vol.data[outside])
    assert np.abs(out - ref).max() <= 2e-5


def test_chain_jacobians_through_a_rest_lattice():
    """A chain whose later map has a rest lattice: `Chain.jacobian` and
    `Chain.inverse_jacobian` against central differences of `forward` and `inverse`."""
    from birffd_cl.core.chain import compose
    from tests.test_chain import bends

    d1, _ = bends()
    chain = compose(d1.with_rest_box((LO, HI)), radial_column())
    p = np.random.default_rng(11).uniform(0.2, 0.8, (300, 3))
    x = chain.forward(p)
    keep = np.all(np.isfinite(x), axis=1)
    p, x = p[keep], x[keep]
    q = radial_column().inverse(x)
    keep = np.all(np.abs(q * 4 - np.rint(q * 4)) > 0.02, axis=1)  # away from cell faces
    p, x = p[keep], x[keep]
    assert len(p) > 50
    np.testing.assert_allclose(
        chain.jacobian(p), central_jacobian(chain.forward, p, 1e-6), atol=1e-5
    )
    np.testing.assert_allclose(
        chain.inverse_jacobian(x), central_jacobian(chain.inverse, x, 1e-6), atol=1e-7
    )


def test_apex_lattice_cli_info(tmp_path):
    """`birffd info` of an apex lattice file names its apex and its rest lattice."""
    import subprocess
    import sys

    from birffd_cl.core.lattice import save_lattice

    path = save_lattice(tmp_path / "apex.json", radial_column())
    out = subprocess.run(
        [sys.executable, "-m", "birffd_cl", "info", str(path)], capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    assert "apex (x, y, z): (15, 25, -30)" in out.stdout and "rest lattice" in out.stdout
