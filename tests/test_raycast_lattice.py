"""A lattice stage 0 along rays: the marcher's line forms (raycast_lattice.cl, LATTICE_HINT
1, the default) against the float64 map at the same sample points.

Truth: `WarpMap.params`, the float64 numpy mirror of the per-sample map (slab counting and
the column search of `stages.Stage`), at each sample's point `o + t_k d` computed in
float64. The kernel (`raycast_probe.cl`) maps the samples chunk by chunk as the marcher's
loop does, with the ray's state, optionally jumping over chunks as empty-space skipping
does. Rays: many cells crossed, along the axes (zero direction components), grazing a
slab plane, entering through a quadric face; plane, column and rest lattices.
"""

from __future__ import annotations

import numpy as np
import pytest

import birffd_cl as bf
from birffd_cl.core.closed_form import PLANE_A0, PLANE_B0, PLANE_P, PLANE_Q, PLANES_PER_AXIS
from birffd_cl.core.grid import Grid
from birffd_cl.engine import launch, opencl
from birffd_cl.engine import raycast as rc
from birffd_cl.engine.stages import COLUMN
from birffd_cl.engine.warp import PARAM_ERROR_BOUND
from tests.test_lattice_cells import HI, LO, bumped_column, radial_column, tilted_planes

GRID = Grid((48, 44, 40), (1, 1, 1), (0.5, 0.5, 0.5))  # its world box is (LO, HI)
WIDTH = 160  # samples per ray
STEP = 0.5


def rest_plane_lattice():
    """A plane lattice whose rest positions are tilted planes too (a rest lattice)."""
    from birffd_cl.bench.lattices import tilted_plane_lattice

    rest = tilted_plane_lattice((LO, HI), tilt=0.01).control_points
    moved = tilted_plane_lattice((LO, HI), tilt=0.05).control_points
    return bf.solve_lattice(moved, rest=rest)


LATTICES = {
    "plane": tilted_planes,
    "column": bumped_column,
    "apex": radial_column,  # a finite apex: a rest lattice of frustum cells
    "rest": rest_plane_lattice,
}


def _unit(v) -> np.ndarray:
    v = np.asarray(v, float)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def rays(setup, rng) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Ray families (origins, unit directions) in frame-index coordinates."""
    n = np.asarray(setup.n_in, float)  # the frame is the lattice's box: n voxels per axis
    centre = n / 2 - 0.5
    out = {}
    d = _unit(rng.normal(size=(48, 3)))  # through the box, from outside: many cells
    out["many"] = (centre - 0.7 * n.max() * d + rng.uniform(-8, 8, (48, 3)), d)
    axes = np.repeat(np.eye(3), 12, axis=0) * np.repeat([1, -1], 18)[:, None]
    o = rng.uniform(0.1, 0.9, (36, 3)) * n
    out["axes"] = (o - axes * n.max(), axes)  # two direction components exactly 0
    # grazing: directions within 1e-4 rad of a slab boundary plane (the A0 plane of the
    # slab beyond it), started within 1e-3 voxels of it, through the box's middle
    go, gd = [], []
    for plane in boundary_planes(setup):
        normal = plane[1:] / np.linalg.norm(plane[1:])
        for _ in range(4):
            tang = _unit(np.cross(normal, rng.normal(size=3)))
            dd = _unit(tang + rng.uniform(-1e-4, 1e-4) * normal)
            x0 = centre + rng.uniform(-0.2, 0.2, 3) * n
            x0 -= (plane[0] + plane[1:] @ x0) / np.linalg.norm(plane[1:]) * normal
            go.append(x0 + rng.uniform(-1e-3, 1e-3) * normal - 0.7 * n.max() * dd)
            gd.append(dd)
    out["grazing"] = (np.array(go), np.array(gd))
    # steep in z from below and above, started inside: the first samples past or on a
    # (bumped) quadric u face, the ray's first cell not the rest-box guess
    zd = _unit(np.c_[rng.normal(0, 0.3, (24, 2)), np.repeat([1.0, -1.0], 12)])
    zo = rng.uniform(0.15, 0.85, (24, 3)) * n
    out["quadric"] = (zo, zd)
    return out


def boundary_planes(setup) -> list[np.ndarray]:
    """(c, n) of every inner slab boundary plane c + n . x = 0 of stage 0 (frame-index
    coordinates): the A0 plane of the slab beyond it (a column lattice's s and t only)."""
    st = setup.wmap.stage_list[0]
    planes = []
    for axis in range(2 if st.kind == COLUMN else 3):
        for a in range(1, st.cells[axis]):
            idx = [0, 0, 0]
            idx[axis] = a
            blk = st.blocks[int(st.cell_index(*idx))].reshape(3, PLANES_PER_AXIS, 4)
            planes.append(blk[axis, PLANE_A0])
    return planes


def probe(setup, o, d, skip: int = 0, u=None, toggles=None, jump: int = 8):
    """(f, ok) of the kernel at every sample k = 0 .. WIDTH - 1 of the rays (o, d) (NaN
    where the loop's step j jumps `jump` samples, bit j of `skip`), built with the marcher's
    defines and `toggles` over them."""
    rt = opencl.get_runtime()
    defines = {**rc.kernel_defines(setup, np.float32), **(toggles or {})}
    kernel = rt.kernel("raycast_probe", "ray_probe", defines)
    n = len(o)
    u = np.zeros(n) if u is None else u
    ray_buf = np.zeros((n, 2, 4), np.float32)
    ray_buf[:, 0, :3], ray_buf[:, 0, 3] = o, STEP
    ray_buf[:, 1, :3], ray_buf[:, 1, 3] = d, u
    ks = np.zeros((n, 2), np.int32)
    ks[:, 1] = WIDTH - 1
    out = np.empty((4, n, WIDTH), np.float32)
    blk = launch.constant_buffer(rt, setup.kblock.astype(np.float32))
    bufs = [launch.host_buffer(rt, a, write=False) for a in (ray_buf, ks)]
    out_buf = launch.host_buffer(rt, out, write=True)
    full = np.array([*setup.data.shape[::-1], 0], np.int32)
    n_in = np.array([*setup.n_in, 0], np.float32)
    kernel(
        rt.queue, (n,), None, blk, full, n_in, *bufs, np.uint32(skip), np.int32(jump),
        np.int32(WIDTH), out_buf,
    )  # fmt: skip
    launch.sync_to_host(rt, out_buf, out)
    return np.moveaxis(out[:3], 0, -1), out[3]


def reference(setup, o, d, u=None):
    """float64 (f, ok) at the same samples: o + (k + u) STEP d."""
    u = np.zeros(len(o)) if u is None else u
    t = (np.arange(WIDTH)[None, :] + u[:, None]) * STEP
    x = (o[:, None, :] + t[..., None] * d[:, None, :]).reshape(-1, 3)
    _, f, ok = setup.wmap.params(x, "constant")
    return f.reshape(len(o), WIDTH, 3), ok.reshape(len(o), WIDTH)


def make_setup(name):
    vol = bf.Volume(np.zeros(GRID.shape, np.float32), GRID.spacing, GRID.origin)
    lat = LATTICES[name]()
    cam = bf.Camera.orbit(GRID, 30.0, 20.0, 1.0)
    return rc.build_setup(vol, lat, camera=cam, size=(8, 8), mode="mip")


SETUPS: dict = {}


def setup_of(name):
    if name not in SETUPS:
        SETUPS[name] = make_setup(name)
    return SETUPS[name]


# the parameters' float32 error bound (PARAM_ERROR_BOUND, relative) in input voxels (measured
# 1.3e-5: 7x below)
TOL = PARAM_ERROR_BOUND * max(GRID.shape)


def check(setup, o, d, skip=0, u=None, toggles=None, jump=8):
    f, ok = probe(setup, o, d, skip, u, toggles, jump)
    rf, rok = reference(setup, o, d, u)
    mapped = ~np.isnan(ok)
    got = ok[mapped] > 0
    # a sample within float32 rounding of the region's faces may fall either side
    assert np.mean(got != rok[mapped]) <= 2e-3, np.mean(got != rok[mapped])
    both = got & rok[mapped]
    assert both.sum() > 0.2 * mapped.sum()
    err = np.abs(f[mapped][both] - rf[mapped][both]).max(axis=1)
    assert err.max() <= TOL, (err.max(), TOL)
    return err


@pytest.mark.parametrize("name", LATTICES)
@pytest.mark.parametrize("family", ["many", "axes", "grazing", "quadric"])
def test_ray_forms_match_the_float64_map(name, family):
    setup = setup_of(name)
    o, d = rays(setup, np.random.default_rng(1))[family]
    check(setup, o, d)


@pytest.mark.parametrize("name", ["column", "plane", "rest"])
def test_ray_forms_over_skipped_chunks(name):
    """Chunks jumped over (as empty-space skipping does) leave the state right: the next
    chunk's slabs and cells come from the crossings past the jump, jittered starts too."""
    setup = setup_of(name)
    rng = np.random.default_rng(2)
    fam = rays(setup, rng)
    o = np.concatenate([fam["many"][0], fam["quadric"][0]])
    d = np.concatenate([fam["many"][1], fam["quadric"][1]])
    u = rng.uniform(0.0, 1.0, len(o))
    for skip in (0b0110110, 0b1011, 0x55555555):
        check(setup, o, d, skip, u)
    # jumps of any length, as the marcher's to a block's exit: the chunks after one start
    # off the multiples of 8 from the ray's first sample, the next crossing mid-chunk
    for jump in (1, 5, 13, 27):
        mapped = ~np.isnan(probe(setup, o, d, 0b0110, u, jump=jump)[1])  # steps 1, 2 jump
        assert np.all(mapped[:, :8]) and not np.any(mapped[:, 8 : 8 + 2 * jump])
        assert np.all(mapped[:, 8 + 2 * jump :])
        check(setup, o, d, 0b0110110, u, jump=jump)
        check(setup, o, d, 0x55555555, u, jump=jump)


def sample_cells(setup, o, d) -> np.ndarray:
    """Stage 0's cell (float64) of each sample k STEP of the rays (o, d); -1 off its cube."""
    st = setup.wmap.stage_list[0]
    t = np.arange(WIDTH) * STEP
    x = (o[:, None, :] + t[None, :, None] * d[:, None, :]).reshape(-1, 3)
    p = st.inverse(x)
    inside = np.all((p >= 0) & (p <= 1), axis=1)
    return np.where(inside, st.locate_cells(x), -1).reshape(len(o), WIDTH)


def test_rays_cross_many_cells_and_take_their_parameters():
    """The 'many' family of the column lattice visits most cells, each ray several; and the
    kernel's parameters step across every cell face with the map (no stale cell)."""
    setup = setup_of("column")
    o, d = rays(setup, np.random.default_rng(1))["many"]
    cells = sample_cells(setup, o, d)
    visited = [len(np.unique(c[c >= 0])) for c in cells]
    assert len(np.unique(cells[cells >= 0])) >= 40 and np.median(visited) >= 4, visited
    check(setup, o, d)


def u_face_rays(setup, rng, tilt: float, per_face: int = 3):
    """Rays at the column lattice's inner quadric u faces (the bottom face P A0 + Q B0 = 0
    of cells c >= 1), in float64: a face point found by Newton along z from the rest
    height, the ray along a tangent there, tilted by `tilt` rad out of the tangent plane
    (0: tangent, the face touched or crossed twice nearby; small: grazing), started within
    1e-3 voxels of the face, the point of contact in the middle of the ray."""
    st = setup.wmap.stage_list[0]
    n = np.asarray(setup.n_in, float)
    go, gd = [], []
    for a in range(st.cells[0]):
        for b in range(st.cells[1]):
            for c in range(1, st.cells[2]):
                blk = st.blocks[int(st.cell_index(a, b, c))].reshape(3, PLANES_PER_AXIS, 4)[2]
                forms = [blk[k] for k in (PLANE_P, PLANE_Q, PLANE_A0, PLANE_B0)]

                def nn_grad(x, forms=forms):
                    p, q, a0, b0 = (f[0] + f[1:] @ x for f in forms)
                    g = p * forms[2][1:] + a0 * forms[0][1:] + q * forms[3][1:] + b0 * forms[1][1:]
                    return p * a0 + q * b0, g

                for _ in range(per_face):
                    x = (
                        np.array(
                            [
                                (a + rng.uniform(0.25, 0.75)) / st.cells[0],
                                (b + rng.uniform(0.25, 0.75)) / st.cells[1],
                                c / st.cells[2],
                            ]
                        )
                        * n
                        - 0.5
                    )
                    for _ in range(30):  # Newton along z onto the face
                        v, g = nn_grad(x)
                        x[2] -= v / g[2]
                    v, g = nn_grad(x)
                    assert abs(v) <= 1e-9 * np.abs(g).max() * n.max()
                    normal = _unit(g)
                    tang = _unit(np.cross(normal, rng.normal(size=3)))
                    dd = _unit(tang + tilt * rng.choice([-1.0, 1.0]) * normal)
                    x0 = x + rng.uniform(-1e-3, 1e-3) * normal
                    go.append(x0 - 0.5 * WIDTH * STEP * dd)
                    gd.append(dd)
    return np.array(go), np.array(gd)


@pytest.mark.parametrize("tilt", [0.0, 1e-4, 3e-2])
def test_rays_along_the_quadric_u_faces(tilt):
    """Rays tangent to, grazing and shallowly crossing the column lattice's curved u faces
    (many samples within rounding of a face, the cell changing in mid-chunk, back and
    forth): the kernel's u cells and parameters are the float64 map's."""
    setup = setup_of("column")
    rng = np.random.default_rng(3)
    o, d = u_face_rays(setup, rng, tilt)
    cells = sample_cells(setup, o, d)
    changes = np.count_nonzero(np.diff(cells, axis=1) != 0, axis=1)
    assert np.median(changes) >= 1, changes  # the rays do cross cells
    err = check(setup, o, d)
    u = rng.uniform(0.0, 1.0, len(o))
    check(setup, o, d, 0b0110110, u)  # jittered, chunks skipped
    assert err.size > 0


@pytest.mark.parametrize(
    "name, toggles",
    [
        ("plane", {"LATTICE_HINT": 0}),
        ("column", {"LATTICE_HINT": 0}),
        ("column", {"LAT_U_QUADRATIC": 0}),
        ("apex", {"LAT_U_QUADRATIC": 0}),
        ("column", {"RAY_MAP_INLINE": 0}),
    ],
    ids=lambda v: v if isinstance(v, str) else ",".join(f"{k}={x}" for k, x in v.items()),
)
def test_the_ablation_builds_match_the_float64_map(name, toggles):
    """The toggles the marcher's build never sets (A/B timings): each chunk searched
    (LATTICE_HINT 0), a column cell's u from its six forms per chunk (LAT_U_QUADRATIC 0),
    the map left to the compiler's inliner (RAY_MAP_INLINE 0) map the samples as the float64
    map does, jittered and across skipped chunks too, to the same bound."""
    setup = setup_of(name)
    rng = np.random.default_rng(4)
    fam = rays(setup, rng)
    o = np.concatenate([fam["many"][0], fam["quadric"][0], fam["grazing"][0]])
    d = np.concatenate([fam["many"][1], fam["quadric"][1], fam["grazing"][1]])
    check(setup, o, d, toggles=toggles)
    check(setup, o, d, 0b0110110, rng.uniform(0.0, 1.0, len(o)), toggles)
