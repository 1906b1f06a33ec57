"""The OpenCL runtime: device choice, PoCL cache directory, kernels kept, clear failures."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from birffd_cl.engine.opencl import (
    OpenCLUnavailableError,
    default_cache_dir,
    get_runtime,
    list_devices,
)


def run_python(code: str, **env) -> subprocess.CompletedProcess:
    full_env = {k: v for k, v in os.environ.items() if k not in ("POCL_CACHE_DIR", "PYOPENCL_CTX")}
    full_env.update(env)
    return subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=full_env, timeout=300
    )


def test_kernel_objects_are_kept():
    rt = get_runtime()
    a = rt.kernel("copy", "copy_elements")
    b = rt.kernel("copy", "copy_elements")
    assert a is b
    assert get_runtime() is rt


def test_threads_never_share_a_kernel():
    """A kernel's arguments are state: threads warping at once each get their own kernel
    object (one program), so none launches with another's arguments. Measured with the
    kernels shared and a 1 µs switch interval: 3 of 160 concurrent warps wrong."""
    import threading

    from birffd_cl import load_lattice, warp
    from birffd_cl.core.lattice import example_path

    rt = get_runtime()
    mine = rt.kernel("copy", "copy_elements")
    other = []
    t = threading.Thread(target=lambda: other.append(rt.kernel("copy", "copy_elements")))
    t.start()
    t.join()
    assert other[0] is not mine and other[0].program.int_ptr == mine.program.int_ptr
    rng = np.random.default_rng(3)
    vol = rng.random((20, 20, 20), dtype=np.float32)
    ffds = [load_lattice(example_path(n)) for n in ("figure2", "figure3")]
    kw = dict(spacing=(0.1, 0.1, 0.1), origin=(0.05, 0.05, 0.05), output_shape=(20, 20, 20))
    refs = [warp(vol, f, **kw) for f in ffds]
    bad = []

    def work(k):
        for _ in range(60):
            if not np.array_equal(warp(vol, ffds[k], **kw), refs[k]):
                bad.append(k)

    old = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)
    try:
        threads = [threading.Thread(target=work, args=(k % 2,)) for k in range(4)]
        for th in threads:
            th.start()
        for th in threads:
            th.join(120)
    finally:
        sys.setswitchinterval(old)
    assert not bad and any(np.count_nonzero(r) for r in refs)


def test_pocl_cache_dir_chosen_and_respected(tmp_path):
    code = (
        "import os; from birffd_cl.engine.opencl import list_devices; list_devices(); "
        "print(os.environ['POCL_CACHE_DIR'])"
    )
    proc = run_python(code, XDG_CACHE_HOME=str(tmp_path / "xdg"))
    assert proc.returncode == 0, proc.stderr
    chosen = proc.stdout.strip()
    assert chosen.startswith(str(tmp_path / "xdg")) and os.path.isdir(chosen)
    mine = tmp_path / "mine"
    proc = run_python(code, POCL_CACHE_DIR=str(mine))
    assert proc.stdout.strip() == str(mine)
    assert str(default_cache_dir()).endswith(f"pocl-{os.getuid()}")


def test_device_selection():
    devices = list_devices()
    p, d, dev = devices[0]
    assert get_runtime(f"{p}:{d}").device.int_ptr == dev.int_ptr
    assert get_runtime(dev.name[:6]).device.int_ptr == dev.int_ptr
    with pytest.raises(OpenCLUnavailableError, match="birffd devices"):
        get_runtime("no-such-device-name")
    with pytest.raises(OpenCLUnavailableError, match="no OpenCL device '9:9'"):
        get_runtime("9:9")


def test_pyopencl_ctx_respected():
    code = "from birffd_cl.engine.opencl import get_runtime; print(get_runtime().device.name)"
    proc = run_python(code, PYOPENCL_CTX="0:0")
    assert proc.returncode == 0, proc.stderr
    proc_bad = run_python(code, PYOPENCL_CTX="7:3")
    assert proc_bad.returncode != 0 and "no OpenCL device '7:3'" in proc_bad.stderr


def test_no_device_is_a_clear_error_naming_the_fix():
    code = (
        "import numpy as np, birffd_cl as bf\n"
        "ffd = bf.BirationalFFD.identity(((-0.5,) * 3, (3.5,) * 3))\n"
        "try:\n"
        "    bf.warp(np.zeros((4, 4, 4), np.float32), ffd)\n"
        "except bf.opencl.OpenCLUnavailableError as e:\n"
        "    print('ERR', e)\n"
        "out = bf.warp(np.ones((4, 4, 4), np.float32), ffd, backend='numpy')\n"
        "print('NUMPY', float(out.sum()))\n"
    )
    proc = run_python("import birffd_cl.engine.opencl\n" + code, POCL_DEVICES="nosuch")
    assert "ERR no OpenCL device found" in proc.stdout, proc.stdout + proc.stderr
    assert "pip install" in proc.stdout and "backend='numpy'" in proc.stdout
    assert "NUMPY 64.0" in proc.stdout


def test_build_failure_is_reported():
    rt = get_runtime()
    with pytest.raises(OpenCLUnavailableError, match="build of warp failed.*backend='numpy'"):
        rt.kernel("warp", "warp_row", {"SRC_T": "not_a_type", "ORDER": 1})


def test_warp_variants_agree():
    import birffd_cl as bf

    ffd = bf.BirationalFFD.identity(((-0.5,) * 3, (15.5,) * 3))  # the volume's world box
    vol = np.random.default_rng(0).random((16, 16, 16)).astype(np.float32)
    for variant in ("row", "voxel"):
        np.testing.assert_array_equal(bf.warp(vol, ffd, variant=variant), vol)
