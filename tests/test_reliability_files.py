"""Reliability: hostile files. Truncated, corrupt, wrong-format, zero-byte, huge-header,
unreadable and symlinked volumes, and hostile lattice JSON: every one a clear error
(`VolumeFileError` / `LatticeFileError` / `NotBirationalError`, exit 2 with one line on the
command line), never a traceback, a crash or a partial output."""

from __future__ import annotations

import base64
import gzip
import json
import os
import random
import struct
import subprocess
import sys

import numpy as np
import pytest

import birffd_cl as bf
from birffd_cl.apps.cli import main
from birffd_cl.core.lattice import load_lattice

FORMATS = ("npy", "nii", "nii.gz", "tif", "exr", "vti")
VOLUME = bf.Volume(np.arange(3 * 5 * 6, dtype=np.float32).reshape(3, 5, 6), spacing=(1, 2, 3))


def written(tmp_path, ext, volume=VOLUME, name="v"):
    path = tmp_path / f"{name}.{ext}"
    bf.write_volume(path, volume)
    return path


def expect_clear(path, match=None):
    """`read_volume` fails with a VolumeFileError naming the file (and matching `match`)."""
    with pytest.raises(bf.VolumeFileError) as info:
        bf.read_volume(path)
    assert str(path) in str(info.value)
    if match:
        assert match in str(info.value), str(info.value)
    return str(info.value)


def one_line_exit_2(capsys, *argv):
    rc = main([str(a) for a in argv])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert err.count("\n") == 1 and err.startswith(f"birffd {argv[0]}: error: "), err
    assert "Traceback" not in err
    return err


# ------------------------------------------------------------------------------ byte mutation


@pytest.mark.parametrize("ext", FORMATS)
def test_byte_mutation_loop_never_escapes(tmp_path, ext):
    """Random byte flips, truncations, insertions and digit edits of a valid file: each
    read either succeeds (a mutation inside the voxel data) or is a VolumeFileError."""
    base = written(tmp_path, ext).read_bytes()
    rng = random.Random(f"mutate-{ext}")
    outcomes = {"ok": 0, "refused": 0}
    for i in range(50):
        b = bytearray(base)
        kind = i % 4
        if kind == 0:
            for _ in range(rng.randint(1, 8)):
                b[rng.randrange(len(b))] = rng.randrange(256)
        elif kind == 1:
            b = b[: rng.randrange(len(b))]
        elif kind == 2:
            p = rng.randrange(min(len(b), 400))
            b[p:p] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 16)))
        else:
            b[rng.randrange(min(len(b), 400))] = rng.choice(b"09\xff\x7f\x80\x00")
        path = tmp_path / f"m{i}.{ext}"
        path.write_bytes(bytes(b))
        try:
            vol = bf.read_volume(path)
            assert vol.data.size > 0
            outcomes["ok"] += 1
        except bf.VolumeFileError as exc:
            assert str(path) in str(exc)
            outcomes["refused"] += 1
    assert outcomes["refused"] >= 10, outcomes


@pytest.mark.parametrize("ext", FORMATS)
def test_zero_byte_truncated_and_wrong_format(tmp_path, ext):
    good = written(tmp_path, ext).read_bytes()
    (tmp_path / f"zero.{ext}").write_bytes(b"")
    expect_clear(tmp_path / f"zero.{ext}", "0 bytes")
    for cut in (1, 8, 64, len(good) // 2, len(good) - 12):
        (tmp_path / f"cut.{ext}").write_bytes(good[:cut])
        expect_clear(tmp_path / f"cut.{ext}")
    others = [e for e in FORMATS if e != ext and not {e, ext} <= {"nii", "nii.gz"}]
    for other in others:  # another format's bytes under this extension
        (tmp_path / f"wrong.{ext}").write_bytes(written(tmp_path, other, name="o").read_bytes())
        if {ext, other} == {"tif", "exr"}:  # OpenImageIO reads by content: the right data
            vol = bf.read_volume(tmp_path / f"wrong.{ext}")
            np.testing.assert_array_equal(vol.data, VOLUME.data)
            continue
        expect_clear(tmp_path / f"wrong.{ext}")
    (tmp_path / f"text.{ext}").write_text('{"control_points": []}')
    expect_clear(tmp_path / f"text.{ext}")


# ------------------------------------------------------------------------------ huge headers


def test_npy_header_claiming_1e12_voxels(tmp_path):
    for shape, descr in (((10000, 10000, 10000), "<f4"), ((10**6, 10**6, 10**6), "<f8")):
        path = tmp_path / "huge.npy"
        with open(path, "wb") as fh:
            np.lib.format.write_array_header_1_0(
                fh, {"descr": descr, "fortran_order": False, "shape": shape}
            )
            fh.write(b"\0" * 4096)
        expect_clear(path, "truncated file or corrupt header")
    path = tmp_path / "obj.npy"
    with open(path, "wb") as fh:
        np.lib.format.write_array_header_1_0(
            fh, {"descr": "|O", "fortran_order": False, "shape": (2, 2, 2)}
        )
        fh.write(b"\0" * 64)
    expect_clear(path, "not numeric")


@pytest.mark.parametrize("ext", ["nii", "nii.gz"])
@pytest.mark.parametrize(
    "dims", [(10000, 10000, 10000), (32767, 32767, 32767), (-5, 4, 4), (0, 4, 4)]
)
def test_nifti_header_claiming_huge_or_no_dimensions(tmp_path, ext, dims):
    raw = bytearray(written(tmp_path, "nii").read_bytes())
    struct.pack_into("<8h", raw, 40, 3, *dims, 1, 1, 1, 1)
    path = tmp_path / f"huge.{ext}"
    path.write_bytes(gzip.compress(bytes(raw)) if ext.endswith("gz") else bytes(raw))
    expect_clear(path, "corrupt header" if min(dims) > 0 else "no voxels")


def test_tiff_claiming_huge_dimensions(tmp_path):
    raw = bytearray(written(tmp_path, "tif", bf.Volume(np.zeros((2, 4, 4), np.uint8))).read_bytes())
    assert raw[:4] == b"II*\0"
    offset = struct.unpack_from("<I", raw, 4)[0]
    for k in range(struct.unpack_from("<H", raw, offset)[0]):
        entry = offset + 2 + 12 * k
        tag, typ = struct.unpack_from("<HH", raw, entry)
        if tag in (256, 257, 278):  # ImageWidth, ImageLength, RowsPerStrip
            if typ == 3:
                struct.pack_into("<H", raw, entry + 8, 65000)
            else:
                struct.pack_into("<I", raw, entry + 8, 1_000_000)
    (tmp_path / "huge.tif").write_bytes(bytes(raw))
    expect_clear(tmp_path / "huge.tif")


@pytest.mark.parametrize(
    "extent",
    ["0 99999 0 99999 0 99999", "0 2999 0 2999 0 2999", "0 -5 0 3 0 1", "0 3 0 3", "a b c d e f"],
)
def test_vti_extent_claiming_huge_or_negative_size(tmp_path, extent):
    """VTK allocates what the extent says and aborts the process on std::bad_alloc: the
    extent is checked against the file size and the memory before VTK reads it."""
    text = written(tmp_path, "vti", bf.Volume(np.zeros((2, 4, 4), np.float32))).read_bytes()
    text = text.replace(b'Extent="0 3 0 3 0 1"', f'Extent="{extent}"'.encode())
    (tmp_path / "huge.vti").write_bytes(text)
    expect_clear(tmp_path / "huge.vti")


@pytest.mark.parametrize(
    "field,value", [(0, 4_000_000_000), (0, 100_000_000), (2, 4_000_000_000), (1, 1)]
)
def test_vti_compressed_block_header_claiming_huge_sizes(tmp_path, field, value):
    """nblocks = 4e9 in the compression header made VTK throw std::bad_alloc (abort)."""
    path = written(tmp_path, "vti", bf.Volume(np.zeros((2, 4, 4), np.float32)))
    text = path.read_bytes()
    start = text.index(b'format="binary"')
    start = text.index(b">", start) + 1
    while text[start : start + 1].isspace():
        start += 1
    header = list(struct.unpack("<3I", base64.b64decode(text[start : start + 16])))
    header[field] = value
    text = text[:start] + base64.b64encode(struct.pack("<3I", *header)) + text[start + 16 :]
    path.write_bytes(text)
    expect_clear(path, "corrupt file")


def test_vti_written_by_vtk_in_every_encoding_still_reads(tmp_path):
    """The VTI header checks accept what VTK writes: inline / appended / ascii, raw or
    base64, with and without compression, 32/64-bit headers, both byte orders."""
    import itertools

    import vtk
    from vtk.util import numpy_support

    data = np.random.default_rng(0).random((3, 4, 5)).astype(np.float32)
    img = vtk.vtkImageData()
    img.SetDimensions(5, 4, 3)
    arr = numpy_support.numpy_to_vtk(data.ravel(), deep=True)
    arr.SetName("v")
    img.GetPointData().SetScalars(arr)
    for n, (mode, encode, comp, u64, big) in enumerate(
        itertools.product(
            ("Binary", "Appended", "Ascii"), (0, 1), ("None", "ZLib", "LZ4"), (0, 1), (0, 1)
        )
    ):
        w = vtk.vtkXMLImageDataWriter()
        w.SetInputData(img)
        w.SetFileName(str(tmp_path / f"e{n}.vti"))
        getattr(w, f"SetDataModeTo{mode}")()
        w.SetEncodeAppendedData(encode)
        getattr(w, f"SetCompressorTypeTo{comp}")()
        w.SetHeaderTypeToUInt64() if u64 else w.SetHeaderTypeToUInt32()
        w.SetByteOrderToBigEndian() if big else w.SetByteOrderToLittleEndian()
        w.SetBlockSize(64)  # several compressed blocks
        assert w.Write() == 1
        np.testing.assert_array_equal(bf.read_volume(tmp_path / f"e{n}.vti").data, data)


def test_huge_header_cli_is_one_line(tmp_path, capsys):
    path = tmp_path / "huge.npy"
    with open(path, "wb") as fh:
        np.lib.format.write_array_header_1_0(
            fh, {"descr": "<f4", "fortran_order": False, "shape": (10**4, 10**4, 10**4)}
        )
    one_line_exit_2(capsys, "info", path)
    err = one_line_exit_2(capsys, "warp", path, tmp_path / "out.nii.gz", "-l", "figure2")
    assert "corrupt header" in err and not (tmp_path / "out.nii.gz").exists()


# ------------------------------------------------------------------------------ paths


def test_symlinked_inputs(tmp_path, capsys):
    real = written(tmp_path, "nii.gz")
    (tmp_path / "link.nii.gz").symlink_to(real)
    np.testing.assert_array_equal(bf.read_volume(tmp_path / "link.nii.gz").data, VOLUME.data)
    (tmp_path / "dangling.npy").symlink_to(tmp_path / "nowhere.npy")
    expect_clear(tmp_path / "dangling.npy", "does not exist")
    (tmp_path / "loop.npy").symlink_to(tmp_path / "loop.npy")
    expect_clear(tmp_path / "loop.npy")
    (tmp_path / "dir.npy").symlink_to(tmp_path / "empty", target_is_directory=True)
    (tmp_path / "empty").mkdir()
    expect_clear(tmp_path / "dir.npy", "no image files")  # a folder reads as a slice stack
    (tmp_path / "dev.npy").symlink_to("/dev/zero")
    expect_clear(tmp_path / "dev.npy", "not a regular file")
    os.mkfifo(tmp_path / "fifo.nii")  # reading would block forever
    expect_clear(tmp_path / "fifo.nii", "not a regular file")
    # Output through a symlink onto the input: refused, input intact.
    (tmp_path / "out.nii.gz").symlink_to(real)
    before = real.read_bytes()
    one_line_exit_2(capsys, "warp", real, tmp_path / "out.nii.gz", "-l", "figure2")
    assert real.read_bytes() == before


def _read_as_nobody(path, twin) -> subprocess.CompletedProcess:
    code = (
        "import contextlib, io, os, sys\n"
        "from birffd_cl.apps.cli import main\n"
        "with contextlib.redirect_stdout(io.StringIO()), \\\n"
        "        contextlib.redirect_stderr(io.StringIO()):\n"
        "    main(['info', sys.argv[2]]); main(['info', sys.argv[2] + '.missing.npy'])\n"
        "if os.getuid() == 0:\n"  # everything is imported: now drop to nobody
        "    os.setgid(65534); os.setuid(65534)\n"
        "sys.exit(main(['info', sys.argv[1]]))\n"
    )
    return subprocess.run(
        [sys.executable, "-c", code, str(path), str(twin)],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "HOME": "/tmp"},
    )


def test_unreadable_file(tmp_path):
    """chmod 000 does not stop root: as root the read runs in a child that drops to
    uid/gid 65534 (nobody) first, so the permission check is real."""
    target_dir = tmp_path / "d"
    target_dir.mkdir()
    os.chmod(tmp_path, 0o755)
    os.chmod(target_dir, 0o755)
    path = written(target_dir, "npy")
    twin = written(target_dir, "npy", name="twin")
    os.chmod(path, 0)
    proc = _read_as_nobody(path, twin)
    if proc.returncode != 2 and "Permission" not in proc.stderr and os.getuid() == 0:
        pytest.skip(f"cannot drop privileges here: {proc.stderr[-200:]}")
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.count("\n") == 1 and "Permission denied" in proc.stderr
    assert "Traceback" not in proc.stderr


# ------------------------------------------------------------------------------ lattices


FIG2 = json.loads(open(bf.lattice.example_path("figure2")).read())
CP = json.dumps(FIG2["control_points"])


def with_cp(fields: str) -> str:
    """Figure 2's control points plus `fields` (JSON object members as text)."""
    return '{"control_points": ' + CP + ", " + fields + "}"


CUBE = "[[[[0,0,0],[0,0,1]],[[0,1,0],[0,1,1]]],[[[%s,0,0],[1,0,1]],[[1,1,0],[1,1,1]]]]"
HOSTILE_LATTICES = {
    "missing control_points": '{"format": "birffd-lattice", "version": 1}',
    "control_points null": '{"control_points": null}',
    "control_points dict": '{"control_points": {"a": 1}}',
    "control_points string": '{"control_points": "abc"}',
    "control_points bool": '{"control_points": ' + CUBE % "true" + "}",
    "ragged": '{"control_points": [[1, 2], [3]]}',
    "wrong shape": '{"control_points": [[1, 2, 3]]}',
    "extra field": with_cp('"colour": "red"'),
    "wrong version": with_cp('"version": 2'),
    "version list": with_cp('"version": [1]'),
    "wrong format": with_cp('"format": "other"'),
    "kind int": with_cp('"kind": 111'),
    "kind wrong": with_cp('"kind": "112"'),
    "metadata list": with_cp('"metadata": [1]'),
    "name number": with_cp('"name": 3'),
    "free weights negative": with_cp('"free_weights": [1, -1, 1, 1]'),
    "free weights 3": with_cp('"free_weights": [1, 1, 1]'),
    "free weights string": with_cp('"free_weights": "x"'),
    "stored weights wrong": with_cp('"weights": [[[1,1],[1,1]],[[1,1],[1,9]]]'),
    "huge float": '{"control_points": ' + CUBE % "1e400" + "}",
    "huge int": '{"control_points": ' + CUBE % ("1" + "0" * 400) + "}",
    "5000-digit int": '{"control_points": ' + CUBE % ("1" + "0" * 5000) + "}",
    "huge exponent string": '{"control_points": ' + CUBE % '"1e999999999"' + "}",
    "huge rational": '{"control_points": ' + CUBE % ('"1/' + "7" * 5000 + '"') + "}",
    "zero denominator": '{"control_points": ' + CUBE % '"1/0"' + "}",
    "NaN": '{"control_points": ' + CUBE % "NaN" + "}",
    "Infinity": '{"control_points": ' + CUBE % "-Infinity" + "}",
    # p100 off the T0 and Υ0 planes: only one planar face pair is left
    "not birational": '{"control_points": ' + CUBE.replace("[%s,0,0]", "[3,0.5,0.5]") + "}",
    "top-level list": "[1, 2]",
    "truncated": CP[:40],
    "deep nesting": "[" * 100000 + "]" * 100000,
    "empty": "",
    "whitespace": "  \n ",
}


@pytest.mark.parametrize("case", sorted(HOSTILE_LATTICES))
def test_hostile_lattice_json(tmp_path, capsys, case):
    path = tmp_path / "net.json"
    path.write_text(HOSTILE_LATTICES[case], encoding="utf-8")
    with pytest.raises((bf.LatticeFileError, bf.NotBirationalError)) as info:
        load_lattice(path)
    assert str(path) in str(info.value)
    one_line_exit_2(capsys, "solve", path)


def test_binary_and_huge_lattice_files(tmp_path, capsys):
    (tmp_path / "bin.json").write_bytes(b"\xff\xfe\x00\x93NUMPY garbage")
    with pytest.raises(bf.LatticeFileError, match="cannot read"):
        load_lattice(tmp_path / "bin.json")
    with open(tmp_path / "big.json", "wb") as fh:
        fh.truncate(17 << 20)  # sparse, 17 MiB of zeros
    with pytest.raises(bf.LatticeFileError, match="too large"):
        load_lattice(tmp_path / "big.json")
    one_line_exit_2(
        capsys, "warp", written(tmp_path, "npy"), tmp_path / "o.npy", "-l", tmp_path / "big.json"
    )
    assert not (tmp_path / "o.npy").exists()


# ------------------------------------------------------------------------------ batch paths


def test_batch_jacobian_and_animation_outputs_cannot_escape(tmp_path):
    """Outputs, Jacobians, animation frames and renders must all stay in the jobs file's
    directory unless allowed."""
    from birffd_cl.apps.batch import run_batch

    root = tmp_path / "project"
    root.mkdir()
    bf.write_volume(
        root / "in.npy", bf.Volume(np.random.default_rng(0).random((5, 6, 7)).astype(np.float32))
    )
    bf.save_lattice(root / "id.json", bf.BirationalFFD.identity(([-0.5] * 3, [6.5, 5.5, 4.5])))
    doc = {
        "jobs": [
            {"input": "in.npy", "lattice": "id.json", "output": "ok.npy", "jacobian": "../jac.npy"}
        ],
        "animation": {
            "input": "in.npy",
            "frames": 2,
            "output": "../frames/f_%02d.npy",
            "keyframes": [{"time": 0, "lattice": "id.json"}, {"time": 1, "lattice": "id.json"}],
        },
    }
    (root / "jobs.json").write_text(json.dumps(doc))
    summary = run_batch(root / "jobs.json", quiet=True)
    assert len(summary.failed) == 3 and not summary.ok
    assert all("outside the jobs file's directory" in msg for _, msg in summary.failed)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["project"]
    assert not (root / "ok.npy").exists()  # the job's own output is not half-done either


@pytest.mark.parametrize("ext", ["npy", "nii", "nii.gz", "tif", "exr", "vti", "slices"])
def test_valid_file_too_big_for_memory_is_refused_before_reading(tmp_path, monkeypatch, ext):
    from birffd_cl import memory

    if ext == "slices":
        bf.write_volume(tmp_path / "s" / "%03d.tif", VOLUME)
        path = tmp_path / "s" / "%03d.tif"
    else:
        path = written(tmp_path, ext)
    monkeypatch.setattr(memory, "available_memory", lambda: 64)  # 64 bytes "available"
    msg = (
        expect_clear(path)
        if ext != "slices"
        else str(pytest.raises(bf.VolumeFileError, bf.read_volume, path).value)
    )
    assert "memory available" in msg
    monkeypatch.setattr(memory, "available_memory", lambda: None)
    np.testing.assert_array_equal(bf.read_volume(path).data, VOLUME.data)
