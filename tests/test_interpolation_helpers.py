"""The cubic row sampler's lane helpers in kernels/interpolation.cl, built on their own:
`floor_int_v` against numpy's floor (negative values, integers and values just below
them included) and `clamp_v` against numpy's clip. In the warp the sampler only keeps
lanes inside the padded cube (coordinates >= 11.5), so these edge cases are checked here."""

from __future__ import annotations

import numpy as np
import pyopencl as cl
import pytest

from birffd_cl.engine.opencl import build_options, get_runtime, kernel_source

TEST_KERNEL = """
kernel void helpers(global const float *f, global int *fl, global const int *i,
                    global int *cl, int hi)
{
    size_t k = get_global_id(0) * 8;
    vstore8(floor_int_v(vload8(0, f + k)), 0, fl + k);
    vstore8(clamp_v(vload8(0, i + k), hi), 0, cl + k);
}
"""


@pytest.fixture(scope="module")
def program():
    rt = get_runtime()
    source = kernel_source("types.cl") + kernel_source("interpolation.cl") + TEST_KERNEL
    opts = build_options({"SRC_T": "float", "SRC_FLOAT32": 1, "ORDER": 3})
    return rt, cl.Program(rt.context, source).build(options=list(opts))


def test_floor_and_clamp_lanes(program):
    rt, prg = program
    rng = np.random.default_rng(0)
    whole = np.arange(-20, 20, dtype=np.float32)
    # just below each integer (below 0: -1e-7, as the kernels flush denormals to zero)
    below = np.where(whole == 0, np.float32(-1e-7), np.nextafter(whole, -np.inf))
    f = np.concatenate([whole, below, whole + 0.5, rng.uniform(-1e6, 1e6, 40)])
    f = f.astype(np.float32)
    i = rng.integers(-50, 50, f.size).astype(np.int32)
    fl, clipped = np.empty_like(i), np.empty_like(i)
    mf = cl.mem_flags
    bufs = [
        cl.Buffer(rt.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=f),
        cl.Buffer(rt.context, mf.WRITE_ONLY, fl.nbytes),
        cl.Buffer(rt.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=i),
        cl.Buffer(rt.context, mf.WRITE_ONLY, clipped.nbytes),
    ]
    helpers = cl.Kernel(prg, "helpers")
    for hi in (17, -3):  # -3: a block thinner than the stencil, every lane to 0
        helpers(rt.queue, (f.size // 8,), None, *bufs, np.int32(hi))
        cl.enqueue_copy(rt.queue, fl, bufs[1])
        cl.enqueue_copy(rt.queue, clipped, bufs[3])
        np.testing.assert_array_equal(fl, np.floor(f).astype(np.int32))
        np.testing.assert_array_equal(clipped, np.clip(i, 0, max(hi, 0)))
