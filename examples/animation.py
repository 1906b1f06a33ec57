"""A keyframed deformation rendered as a PNG sequence through a batch jobs file.

The script makes a small phantom volume (a ball inside a 3D checkerboard), three
hexahedral keyframe nets around its box (at rest, leaning one way with a bulging side,
leaning the other way), saves them as lattice files, writes a TOML jobs file with an
``[animation]`` table and runs it with `birffd_cl.apps.batch.run_batch` (the same as
``birffd batch jobs.toml``). Frames between keyframes interpolate the nets' boundary planes
(`birffd_cl.core.keyframes`), so every frame is birational; all frames share one output grid.
Output: ``frames/frame_%04d.nii.gz`` and ``frames/frame_%04d.png``. Running it again skips
the frames already done (the batch manifest).

    python examples/animation.py --out animation_out
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

# Keyframes as parameter-space planes (c, a, b, d): c + a s + b t + d u = 0, per face
# Σ0, Σ1, T0, T1, Υ0, Υ1 (each near its face of the unit cube).
REST = ((0, 1, 0, 0), (-1, 1, 0, 0), (0, 0, 1, 0), (-1, 0, 1, 0), (0, 0, 0, 1), (-1, 0, 0, 1))
LEAN_RIGHT = (
    (0, 1, 0, -0.25),
    (-1.15, 1, -0.1, -0.25),
    (0, 0, 1, 0),
    (-1, 0, 1, 0.1),
    (0, 0, 0, 1),
    (-1.1, -0.15, 0, 1),
)
LEAN_LEFT = (
    (0.15, 1, 0, 0.2),
    (-0.95, 1, 0.08, 0.2),
    (0.05, 0, 1, -0.05),
    (-1, 0, 1, -0.1),
    (0, 0.05, 0, 1),
    (-0.9, 0.1, 0, 1),
)
KEYFRAMES = ((0.0, "rest", REST), (1.0, "lean_right", LEAN_RIGHT), (2.0, "lean_left", LEAN_LEFT))


def phantom(n: int):
    """A ball in a 3D checkerboard, `n`^3 float32 voxels of 1 mm."""
    from birffd_cl import Volume

    idx = np.indices((n, n, n), dtype=float)
    r = np.sqrt(sum((c - (n - 1) / 2) ** 2 for c in idx)) / n
    checker = ((idx // max(n // 4, 1)).sum(axis=0) % 2).astype(np.float32)
    data = 0.3 + 0.4 * checker + 0.6 * (r < 0.3)
    return Volume(data.astype(np.float32), spacing=(1.0, 1.0, 1.0), origin=(0.0, 0.0, 0.0))


def net_from_parameter_planes(volume, planes):
    """The hexahedral net whose faces are `planes` (parameter space) on the volume's box."""
    from birffd_cl import from_planes
    from birffd_cl.core.grid import Grid

    lo, hi = Grid(volume.shape, volume.spacing, volume.origin).box()
    h = np.eye(4)  # (1, x, y, z) = h @ (1, s, t, u)
    h[1:, 0] = lo
    h[1:, 1:] = np.diag(hi - lo)
    h_inv = np.linalg.inv(h)
    return from_planes(*[h_inv.T @ np.asarray(p, dtype=float) for p in planes])


def write_if_changed(path: Path, volume=None, ffd=None, text=None, **meta) -> None:
    """Write an input only when its content changes, so a rerun can skip finished frames
    (the batch manifest treats a rewritten input as changed)."""
    import birffd_cl as b

    if path.exists():
        try:
            if text is not None and path.read_text(encoding="utf-8") == text:
                return
            if volume is not None:
                old = b.read_volume(path)
                if (
                    np.array_equal(old.data, volume.data)
                    and old.spacing == volume.spacing
                    and old.origin == volume.origin
                ):
                    return
            if ffd is not None:
                old = b.load_lattice(path)
                if np.array_equal(old.control_points, ffd.control_points) and np.array_equal(
                    old.free_weights, ffd.free_weights
                ):
                    return
        except (b.VolumeFileError, b.LatticeFileError, b.NotBirationalError):
            pass
    if text is not None:
        path.write_text(text, encoding="utf-8")
    elif volume is not None:
        b.write_volume(path, volume)
    else:
        b.save_lattice(path, ffd, **meta)


JOBS = """\
# Written by examples/animation.py
[animation]
input = "phantom.nii.gz"
frames = {frames}
output = "frames/frame_%04d.nii.gz"
render = "frames/frame_%04d.png"
render_style = "volume"
render_size = [{width}, {height}]
order = 1
keyframes = [
{keys}
]
"""


def main(argv=None) -> int:
    from birffd_cl.apps.batch import run_batch

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--out",
        type=Path,
        default=Path("animation_out"),
        help="directory for the jobs file, lattices and frames",
    )
    parser.add_argument(
        "--small", action="store_true", help="16^3 phantom, 4 frames, small renders (for tests)"
    )
    parser.add_argument("--frames", type=int, help="number of frames (default 4 / 24)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    n, frames, size = (16, 4, (200, 150)) if args.small else (48, 24, (640, 480))
    frames = args.frames or frames

    volume = phantom(n)
    write_if_changed(args.out / "phantom.nii.gz", volume=volume)
    keys = []
    for time, name, planes in KEYFRAMES:
        ffd = net_from_parameter_planes(volume, planes)
        write_if_changed(args.out / f"key_{name}.json", ffd=ffd, name=name)
        keys.append(f'  {{time = {time}, lattice = "key_{name}.json"}},')
        print(f"keyframe t={time}: {name}, kind {ffd.kind}")
    jobs = args.out / "jobs.toml"
    write_if_changed(
        jobs, text=JOBS.format(frames=frames, width=size[0], height=size[1], keys="\n".join(keys))
    )
    print(f"wrote {jobs}")

    summary = run_batch(jobs, quiet=args.quiet)
    print(summary)
    return 0 if summary.success else 1


if __name__ == "__main__":
    raise SystemExit(main())
