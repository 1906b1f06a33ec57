"""warp_dask / warp_zarr on a real 2-process LocalCluster: equality with warp(), regions,
per-worker PoCL caches, Zarr geometry, a worker killed mid-run, and resume."""

from __future__ import annotations

import os
import signal
import threading
import time

import dask.array as da
import distributed
import numpy as np
import pytest
import zarr

from birffd_cl import Volume, load_lattice, warp, warp_volume
from birffd_cl.apps.distributed import (
    DONE_DIR,
    block_plans,
    done_blocks,
    geometry_attrs,
    read_geometry,
    warp_dask,
    warp_zarr,
)
from birffd_cl.core.lattice import example_path, parse_lattice
from birffd_cl.engine.warp import PARAM_ERROR_BOUND
from tests.worldcheck import world_truth

NETS = ("figure2", "figure3")
EXACT_CHUNKS = [(16, -1, -1), (13, -1, -1)]  # whole x/y
BLOCK_CHUNKS = [16, (20, 17, 23)]  # split along y/x too


@pytest.fixture(scope="module")
def client():
    with (
        distributed.LocalCluster(
            n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0"
        ) as cluster,
        distributed.Client(cluster) as c,
    ):
        yield c


def placed(name, shape, seed=0, channels=None):
    """Net, a random volume and the geometry that puts its box on the net's bounds."""
    ffd = load_lattice(example_path(name))
    lo, hi = ffd.bounds()
    spacing = (hi - lo) / np.array(shape[::-1])
    origin = lo + spacing / 2
    full = shape + ((channels,) if channels else ())
    vol = (np.random.default_rng(seed).random(full, dtype=np.float32) * 1000).astype(np.float32)
    return ffd, vol, tuple(spacing), tuple(origin)


def check_bitwise(out, ref):
    """Bitwise, every order and chunking: blocks are evaluated in the full output frame,
    and order 3's local prefilter (CUBIC_MARGIN = 32 voxels of context beyond the stencil)
    differs from the whole volume's by |pole|^32 = 0.268^32 = 5e-19 of the coefficients,
    below half an ulp of float64, so both round to the same float64 and float32 values.
    Measured: 0 differences for figures 2 and 3, orders 0, 1, 3, all chunkings here (with
    CUBIC_MARGIN = 0, a few voxels 1 ulp off: the old 1e-5 max|v| tolerance hid that)."""
    assert out.shape == ref.shape and out.dtype == ref.dtype
    np.testing.assert_array_equal(out, ref)


@pytest.mark.parametrize("order", [0, 1, 3])
@pytest.mark.parametrize("name", NETS)
def test_matches_warp(client, name, order):
    ffd, vol, sp, org = placed(name, (48, 52, 56))
    ref = warp(vol, ffd, order=order, spacing=sp, origin=org)
    x = da.from_array(vol, chunks=(20, 24, 28))
    for chunks in EXACT_CHUNKS + BLOCK_CHUNKS:
        out = warp_dask(x, ffd, chunks=chunks, order=order, spacing=sp, origin=org).compute()
        check_bitwise(out, ref)


@pytest.mark.parametrize("mode", ["constant", "nearest"])
def test_chain_and_oblique_match_warp(client, mode):
    """A chain of two maps on an oblique, flipped input: blocks equal `warp` bitwise, and
    each block reads only its own input box (the regions come from the chain's maps)."""
    from birffd_cl.core.chain import compose
    from tests.test_chain import GRID, bends, h
    from tests.test_physical_space import stored

    d1, d2 = bends()
    grid = stored(GRID, "oblique")  # the same box's centre, rotated axes
    vol = Volume(
        h(grid.world_points()).astype(np.float32), grid.spacing, grid.origin, grid.direction
    )
    chain = compose(d1, d2)
    kw = dict(
        spacing=vol.spacing,
        origin=vol.origin,
        direction=vol.direction,
        order=1,
        mode=mode,
        output_shape=(30, 32, 34),
    )
    ref = warp(vol.data, chain, **kw)
    x = da.from_array(vol.data, chunks=(20, 22, 24))
    for chunks in ((10, -1, -1), 12):
        out = warp_dask(x, chain, chunks=chunks, **kw).compute()
        np.testing.assert_array_equal(out, ref)
    assert np.count_nonzero(ref) > 0.2 * ref.size


def test_options_match_warp(client, tmp_path):
    ffd, vol, sp, org = placed("figure3", (40, 44, 48), seed=1, channels=2)
    kw = dict(spacing=sp, origin=org, order=1, output_shape=(36, 40, 44), output_dtype=np.uint16)
    ref = warp(vol, ffd, **kw)
    out = warp_dask(da.from_array(vol, chunks=(16, 16, 16, 1)), ffd, chunks=(9, -1, -1), **kw)
    np.testing.assert_array_equal(out.compute(), ref)
    vol1 = vol[..., 0]
    for mode, cval in (("nearest", 0.0), ("constant", -5.0)):
        ref = warp(vol1, ffd, mode=mode, cval=cval, spacing=sp, origin=org)
        z = zarr.create_array(
            store=str(tmp_path / f"{mode}.zarr"),
            shape=vol1.shape,
            chunks=(16, 16, 16),
            dtype=vol1.dtype,
        )
        z[...] = vol1
        for chunks in ((10, -1, -1), 15):
            out = warp_dask(
                z, ffd, chunks=chunks, mode=mode, cval=cval, spacing=sp, origin=org
            ).compute()
            check_bitwise(out, ref)


def test_blocks_read_only_their_region(client, tmp_path):
    import cloudpickle

    ffd, vol, sp, org = placed("figure2", (64, 64, 64))
    x = da.from_array(vol, chunks=16)
    out = warp_dask(x, ffd, chunks=16, spacing=sp, origin=org)
    graph = out.__dask_graph__()
    deps = graph.get_all_dependencies()
    n_in = int(np.prod(x.numblocks))
    sizes = [len(deps[k]) for k in _flat(out.__dask_keys__())]
    assert max(sizes) < n_in and np.mean(sizes) < n_in / 4
    # every block's box is well under the whole input, and the graph holds no OpenCL state
    plans = [p for p in block_plans(x, ffd, chunks=16, spacing=sp, origin=org) if p.lo is not None]
    boxes = [np.prod(np.subtract(p.read_hi, p.read_lo)) for p in plans]
    assert max(boxes) < vol.size / 2 and np.mean(boxes) < vol.size / 5
    assert b"pyopencl" not in cloudpickle.dumps(dict(graph))
    check_bitwise(out.compute(), warp(vol, ffd, spacing=sp, origin=org))
    # a Zarr source with a small region budget: blocks computed in z slabs, same result
    z = write_input(tmp_path / "in.zarr", vol, sp, org)
    slabbed = [
        p
        for p in block_plans(
            z, ffd, chunks=(32, -1, -1), spacing=sp, origin=org, max_region_bytes=64 << 10
        )
        if p.parts
    ]
    assert slabbed and all(len(p.parts) > 1 for p in slabbed)
    exact = warp_dask(
        z, ffd, chunks=(32, -1, -1), spacing=sp, origin=org, max_region_bytes=64 << 10
    )
    np.testing.assert_array_equal(exact.compute(), warp(vol, ffd, spacing=sp, origin=org))


def _flat(keys):
    if isinstance(keys, list):
        return [k for sub in keys for k in _flat(sub)]
    return [keys]


def test_per_worker_pocl_cache(client):
    ffd, vol, sp, org = placed("figure3", (32, 32, 32))
    warp_dask(da.from_array(vol, chunks=16), ffd, chunks=8, spacing=sp, origin=org).compute()
    dirs = client.run(lambda: os.environ.get("POCL_CACHE_DIR"))
    assert len(set(dirs.values())) == len(dirs) == 2
    for d in dirs.values():
        assert d and os.path.isdir(d) and d != os.environ.get("POCL_CACHE_DIR")
    assert all(client.run(lambda: "pyopencl" in __import__("sys").modules).values())


def write_input(path, vol, sp, org, direction=None, chunks=16):
    z = zarr.create_array(
        store=str(path),
        shape=vol.shape,
        chunks=(chunks,) * 3,
        dtype=vol.dtype,
        attributes=geometry_attrs(sp, org, direction),
    )
    z[...] = vol
    return z


@pytest.mark.parametrize("rotated", [False, True])
def test_zarr_round_trip(client, tmp_path, rotated):
    ffd, vol, sp, org = placed("figure2", (40, 40, 40), seed=2)
    c, s = np.cos(0.3), np.sin(0.3)
    direction = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) if rotated else np.eye(3)
    write_input(tmp_path / "in.zarr", vol, sp, org, direction)
    summary = warp_zarr(
        tmp_path / "in.zarr",
        tmp_path / "out.zarr",
        ffd,
        chunks=(16, -1, -1),
        scheduler=client.scheduler.address,
        order=1,
    )
    assert summary["computed"] == summary["blocks"] == 3
    ref = warp_volume(Volume(vol, sp, org, direction), ffd, order=1)
    out = zarr.open_array(str(tmp_path / "out.zarr"), mode="r")
    np.testing.assert_array_equal(out[...], ref.data)
    # and both against an independent world-space truth (tests/worldcheck.py)
    geom = read_geometry(out.attrs)
    affine = Volume(np.zeros((1, 1, 1)), geom["spacing"], geom["origin"], geom["direction"]).affine
    want, valid = world_truth(Volume(vol, sp, org, direction), ffd, affine, out.shape, order=1)
    step = max(float(np.abs(np.diff(vol, axis=a)).max()) for a in range(3))
    assert valid.sum() > 0.1 * valid.size  # figure 2 fills ~16% of its bounding box
    assert np.abs(out[...][valid] - want[valid]).max() <= (
        PARAM_ERROR_BOUND * max(vol.shape) * step + 1e-6
    )
    geom = read_geometry(out.attrs)
    np.testing.assert_allclose(geom["spacing"], ref.spacing)
    np.testing.assert_allclose(geom["origin"], ref.origin, atol=1e-12)
    np.testing.assert_allclose(geom["direction"], direction)
    stored = parse_lattice(dict(out.attrs)["birffd"]["lattice"])
    assert stored.kind == ffd.kind
    np.testing.assert_allclose(stored.control_points, ffd.control_points)
    np.testing.assert_allclose(stored.weights, ffd.weights)
    assert len(done_blocks(tmp_path / "out.zarr")) == 3
    lazy = da.from_zarr(str(tmp_path / "out.zarr"))
    np.testing.assert_array_equal(lazy.compute(), ref.data)
    with pytest.raises(FileExistsError):
        warp_zarr(tmp_path / "in.zarr", tmp_path / "out.zarr", ffd, scheduler="synchronous")


def test_zarr_default_local_cluster(tmp_path):
    ffd, vol, sp, org = placed("figure3", (24, 24, 24), seed=3)
    write_input(tmp_path / "in.zarr", vol, sp, org)
    summary = warp_zarr(
        tmp_path / "in.zarr", tmp_path / "out.zarr", ffd, chunks=8, order=0, memory_limit="1GiB"
    )
    assert len(summary["workers"]) == 2
    out = zarr.open_array(str(tmp_path / "out.zarr"), mode="r")[...]
    check_bitwise(out, warp(vol, ffd, order=0, spacing=sp, origin=org))


def test_worker_killed_then_resume(client, tmp_path):
    ffd, vol, sp, org = placed("figure3", (64, 64, 64), seed=4)
    write_input(tmp_path / "in.zarr", vol, sp, org)
    ref = warp(vol, ffd, spacing=sp, origin=org)
    out_path = tmp_path / "out.zarr"
    pids = client.run(os.getpid)
    victim = next(iter(pids.values()))
    result, killed_at = {}, []

    def run():
        result["summary"] = warp_zarr(
            tmp_path / "in.zarr", out_path, ffd, chunks=8, scheduler=client
        )

    thread = threading.Thread(target=run)
    thread.start()
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and thread.is_alive():
        n = len(done_blocks(out_path)) if (out_path / DONE_DIR).is_dir() else 0
        if n >= 20:
            os.kill(victim, signal.SIGKILL)
            killed_at.append(n)
            break
        time.sleep(0.005)
    thread.join(120)
    summary = result["summary"]
    total = summary["blocks"]
    assert killed_at and killed_at[0] < total  # killed while blocks were computing
    assert summary["computed"] >= total - summary["skipped"]
    assert victim not in client.run(os.getpid).values()
    out = zarr.open_array(str(out_path), mode="r+")
    check_bitwise(out[...], ref)
    assert len(done_blocks(out_path)) == total

    # lose some blocks (no marker, garbage data): resume redoes exactly those
    lost = sorted(done_blocks(out_path))[::37]
    for idx in lost:
        (out_path / DONE_DIR / ".".join(map(str, idx))).unlink()
        out[tuple(slice(8 * i, 8 * i + 8) for i in idx)] = np.nan
    summary = warp_zarr(
        tmp_path / "in.zarr", out_path, ffd, chunks=8, scheduler=client, resume=True
    )
    assert summary["computed"] == len(lost) and summary["skipped"] == total - len(lost)
    check_bitwise(out[...], ref)
    with pytest.raises(ValueError, match="cannot resume"):
        warp_zarr(
            tmp_path / "in.zarr", out_path, ffd, chunks=8, scheduler=client, resume=True, order=0
        )


def test_client_in_a_thread_outlives_a_newer_client(client, tmp_path):
    """`warp_zarr(scheduler=client)` in a thread while a newer `Client` (another caller's)
    closes mid-run: `default_client()` in that thread is the newer one, and results
    awaited on its loop stopped arriving when it closed (the two-warps hang)."""
    ffd, vol, sp, org = placed("figure3", (24, 24, 24), seed=5)
    write_input(tmp_path / "in.zarr", vol, sp, org)
    go = tmp_path / "go"

    def hold(path=str(go)):  # keeps a worker busy, so the blocks wait for `go`
        deadline = time.monotonic() + 60
        while not os.path.exists(path) and time.monotonic() < deadline:
            time.sleep(0.01)

    holds = [client.submit(hold, workers=[w], pure=False) for w in client.run(os.getpid)]
    other = distributed.Client(client.scheduler.address)
    result = {}

    def run():
        try:
            result["summary"] = warp_zarr(
                tmp_path / "in.zarr", tmp_path / "out.zarr", ffd, chunks=8,
                scheduler=client, order=1,
            )  # fmt: skip
        except BaseException as exc:  # handed to the test
            result["error"] = exc

    def submitted():
        return client.run_on_scheduler(
            lambda dask_scheduler: sum(
                str(k).startswith("birffd-block") for k in dask_scheduler.tasks
            )
        )

    thread = threading.Thread(target=run, daemon=True)
    try:
        thread.start()
        deadline = time.monotonic() + 60
        while submitted() < 27 and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.2)  # the blocks are submitted and awaited: now the other client goes
        other.close()
        go.touch()
        thread.join(30)
        assert not thread.is_alive(), "warp_zarr did not finish after the other client closed"
    finally:
        go.touch()
        other.close()
        distributed.wait(holds)
    assert "error" not in result, result["error"]
    assert result["summary"]["computed"] == result["summary"]["blocks"] == 27
    out = zarr.open_array(str(tmp_path / "out.zarr"), mode="r")[...]
    check_bitwise(out, warp(vol, ffd, order=1, spacing=sp, origin=org))
