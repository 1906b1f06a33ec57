"""The marcher's stage 0 on per-ray forms (kernels/raycast_forms.cl): one map's planes kept
per ray as (value at the box entry, slope), a sample's parameters from its ray parameter.

Truth: the float64 map φ⁻¹ (`WarpMap.params`) at the float64 sample points `o + t_k d`, and
the float64 numpy marcher. Ramp volumes (value = an input index, which trilinear
interpolation reproduces exactly) make the MIP the largest (or smallest) input index of
a ray's mapped samples, so every axis's parameter is held to float32 rounding; views along
the frame's axes give ray directions with zero components; parallel views nearly in a face
plane give slopes near zero on that plane's form; a quadric axis and a chain of two stages
(only stage 0 on forms) are among the maps.
"""

from __future__ import annotations

import numpy as np
import pytest

import birffd_cl as bf
from birffd_cl.engine import raycast as rc
from birffd_cl.engine import raycast_reference as rr
from tests.test_chain import GRID
from tests.test_raycast import CAMERA, DEFS, SIZE, smooth

MAPS = ("bend", "quadric", "chain")
PLANE_A0, PLANE_A1 = 2, 4  # closed_form.cl's plane indices of the faces N = 0, M = 0


def ramp(axis: int, sign: float) -> bf.Volume:
    """Value = the input index along `axis` (x, y, z), or its mirror `n - 1 - index`."""
    n = GRID.shape[2 - axis]
    idx = np.arange(n, dtype=np.float32)
    if sign < 0:
        idx = n - 1 - idx
    shape = [1, 1, 1]
    shape[2 - axis] = n
    data = np.broadcast_to(idx.reshape(shape), GRID.shape).astype(np.float32)
    return bf.Volume(np.ascontiguousarray(data), GRID.spacing, GRID.origin)


def grazing_camera(name: str, axis: int, plane: int, eps: float) -> bf.Camera:
    """A parallel view whose rays meet stage 0's plane `plane` of `axis` at a slope of
    `eps` (frame-index units per unit of ray length, over the plane's normal length)."""
    setup = rc.build_setup(smooth(), DEFS[name], camera=CAMERA, size=SIZE, mode="mip")
    pl = setup.stage0[4 * (6 * axis + plane) : 4 * (6 * axis + plane) + 4]
    n = pl[1:] / np.linalg.norm(pl[1:])
    along = np.cross(n, [0.3, 0.5, 0.8])
    d = along / np.linalg.norm(along) + eps * n  # frame-index direction
    dw = np.linalg.solve(setup.to_frame, d)
    dw /= np.linalg.norm(dw)
    centre = np.mean(GRID.world_box(), axis=0)
    up = np.cross(dw, [0.0, 0.0, 1.0] if abs(dw[2]) < 0.9 else [1.0, 0.0, 0.0])
    return bf.Camera(
        tuple(centre - 200.0 * dw),
        tuple(centre),
        tuple(up),
        parallel_projection=True,
        parallel_scale=30.0,
    )


def cameras(name: str) -> dict:
    frame = rc.build_setup(smooth(), DEFS[name], camera=CAMERA, size=SIZE, mode="mip").frame
    out = {"orbit": (CAMERA, SIZE)}
    for a in "xyz":
        cam = bf.Camera.along(a, frame)
        out[f"along-{a}"] = (cam, cam.size)
    for axis in range(3):
        out[f"graze-{axis}"] = (grazing_camera(name, axis, PLANE_A0, 1e-4), (24, 24))
    return out


def ramp_mip_truth(setup: rc.RenderSetup, axis: int, sign: float) -> np.ndarray:
    """The MIP of `ramp(axis, sign)` from the float64 map at the float64 samples."""
    o, d = setup.rays()
    u = setup.offsets()
    k0, k1 = rr.ray_samples(setup, o, d, u)
    n = setup.n_box[axis]
    best = np.full(len(o), -np.inf)
    for k in range(int(k0.min()), int(k1.max()) + 1):
        live = np.nonzero((k >= k0) & (k <= k1))[0]
        x = o[live] + ((k + u[live]) * setup.step)[:, None] * d[live]
        _, f, ok = setup.wmap.params(x, "constant")
        v = np.clip(f[:, axis], 0.0, n - 1)  # the sampler clamps to the voxel centres
        v = v if sign > 0 else n - 1 - v
        best[live[ok]] = np.maximum(best[live[ok]], v[ok])
    return np.where(np.isinf(best), np.nan, best).reshape(setup.size[::-1])


@pytest.mark.parametrize("name", MAPS)
def test_ramp_mips_are_the_float64_map_at_the_samples(name):
    """Each axis's parameter at the ray's extreme sample, to float32 rounding: plane values
    of |v| <= ~64 and the ratio n a0 / (a0 + a1) each round by an ulp or two of their
    magnitude (ulp(48) = 3.8e-6), so the input index errs by a few of them (measured:
    medians <= 1.1e-5, 99th percentiles <= 3.1e-5); a sample within that of a face may flip
    (its ray's extreme moves by up to a step times the ramp's slope): 0.3% of a view's rays
    at most, measured."""
    defines = check_ramp_mips(name, cameras(name))
    # one map at stage 0 and a deformation: the forms' path (raycast_forms.cl's RAY_FORMS)
    assert defines["LATTICE0"] == 0 and defines["NO_DEFORM"] == 0
    assert (defines["CHAIN"], defines["QUADRIC_AXIS"] >= 0) == {
        "bend": (0, False),
        "quadric": (0, True),
        "chain": (1, True),
    }[name]


@pytest.mark.parametrize("name", ["quadric", "chain"])
def test_ramp_mips_with_the_map_left_to_the_inliner(name, monkeypatch):
    """RAY_MAP_INLINE 0 (for A/B timings; the marcher's build never sets it): the ray's
    map through calls, held to the same float64 truth on a view along an axis and a
    grazing one."""
    real = rc.kernel_defines
    monkeypatch.setattr(rc, "kernel_defines", lambda *a: {**real(*a), "RAY_MAP_INLINE": 0})
    views = {k: v for k, v in cameras(name).items() if k in ("orbit", "along-x", "graze-2")}
    assert check_ramp_mips(name, views)["RAY_MAP_INLINE"] == 0


def check_ramp_mips(name: str, views: dict) -> dict:
    """`test_ramp_mips_are_the_float64_map_at_the_samples`'s bounds on these views; the
    marcher's defines."""
    defines = None
    for label, (cam, size) in views.items():
        for axis in range(3):
            for sign in (1.0, -1.0):
                setup = rc.build_setup(
                    ramp(axis, sign), DEFS[name], camera=cam, size=size, mode="mip", step=0.5
                )
                defines = rc.kernel_defines(setup, np.float32)
                got, _, _, _ = rc.run_kernel(setup)
                expect = ramp_mip_truth(setup, axis, sign)
                both = np.isfinite(got) & np.isfinite(expect)
                where = (label, axis, sign)
                assert np.mean(np.isnan(got) != np.isnan(expect)) <= 0.01, where
                assert both.sum() > 0.2 * got.size, where
                err = np.abs(got[both] - expect[both])
                assert np.quantile(err, 0.99) <= 6e-5, (where, np.sort(err)[-5:])
                assert np.median(err) <= 2e-5, (where, np.median(err))
    return defines


@pytest.mark.parametrize("name", MAPS)
@pytest.mark.parametrize("view", ["along-x", "along-z", "graze-0", "graze-2"])
def test_composite_along_axes_and_grazing_faces_matches_the_numpy_marcher(name, view):
    """Every sample of a ray counts in the composite: the kernel against the float64
    marcher (raycast_reference.march) on the views of zero direction components and of
    rays nearly in a face plane, the bounds of test_raycast's comparison, and the depth
    of each ray's hit."""
    cam, size = cameras(name)[view]
    setup = rc.build_setup(
        smooth(),
        DEFS[name],
        camera=cam,
        size=size,
        mode="composite",
        clim=(1.0, 5.0),
        shading=False,
    )
    got, _, depth, _ = rc.run_kernel(setup)
    ref, _, ref_depth = rr.march(setup)
    err = np.abs(got - ref)
    assert ref[..., 3].max() > 0.5  # the rays see the volume
    assert np.mean(err > 1e-4) <= 0.01, np.sort(err.ravel())[-5:]
    assert err.max() <= 1e-3
    # where the opacity reaches 1/2: the sample, so a map shifted along the ray by whole
    # steps (the same set of mapped points, the composite unchanged) is seen here
    hit = np.isfinite(ref_depth)
    assert hit.mean() > 0.2 and np.mean(np.isfinite(depth) != hit) <= 0.01
    both = hit & np.isfinite(depth)
    assert np.mean(np.abs(depth[both] - ref_depth[both]) > 1e-3) <= 0.01
