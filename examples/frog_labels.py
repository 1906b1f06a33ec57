"""Warp a label volume with nearest-neighbour sampling: no label is blended or invented.

The volume is pyvista's bundled frog tissue segmentation (``frog_tissues.vti``: uint8
labels, 0 = background). The net is of type (1,1,2), built with `from_apex`: the four
side edges of the volume's box become lines through one apex far below it (the Σ and T
faces turn into planes through the apex, the box tapers), and the two points on each line
are moved independently, so the bottom and top faces become quadrics. With ``order=0``
every output voxel copies one input voxel (or is background outside the deformed box),
so the set of labels is preserved. The script prints the label sets (and voxel counts)
before and after, asserts that no label appears that was not there, and that every
tissue of the input survives; it writes the warped labels as ``.vti`` and the counts as
JSON.

    python examples/frog_labels.py --out frog_out
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import numpy as np


def frog_path() -> str:
    from pyvista import examples

    return os.path.join(examples.dir_path, "frog_tissues.vti")


def tapered_net(volume):
    """Type (1,1,2) net on the volume's box: side edges through an apex below the box."""
    from birffd_cl import from_apex
    from birffd_cl.core.grid import Grid

    lo, hi = Grid(volume.shape, volume.spacing, volume.origin).box()
    size = hi - lo
    centre = (lo + hi) / 2
    apex = np.array([centre[0] + 0.1 * size[0], centre[1], lo[2] - 4.0 * size[2]])
    bottom = np.array(
        [
            [[lo[0], lo[1], lo[2]], [lo[0], hi[1], lo[2]]],
            [[hi[0], lo[1], lo[2]], [hi[0], hi[1], lo[2]]],
        ]
    )
    directions = bottom - apex
    start = np.linalg.norm(directions, axis=-1)
    length = start * size[2] / (bottom[..., 2] - apex[2])  # reach the top face z = hi
    distances = np.stack([start, start + length], axis=-1)
    distances[1, 1, 1] += 0.08 * size[2]  # lift one top corner: the top face bends
    distances[0, 1, 0] -= 0.05 * size[2]  # and drop one bottom corner
    return from_apex(apex, directions, distances)


def label_counts(data: np.ndarray) -> dict[int, int]:
    values, counts = np.unique(data, return_counts=True)
    return {int(v): int(c) for v, c in zip(values, counts, strict=True)}


def main(argv=None) -> int:
    import birffd_cl as b

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("frog_out"), help="output directory")
    parser.add_argument(
        "--small", action="store_true", help="use every 4th voxel of the frog (for tests)"
    )
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)

    volume = b.read_volume(frog_path())
    if args.small:
        volume = b.Volume(
            np.ascontiguousarray(volume.data[::4, ::4, ::4]),
            tuple(4 * s for s in volume.spacing),
            volume.origin,
            volume.direction,
            volume.metadata,
        )
    print(
        f"input {frog_path()}: shape (z, y, x) {volume.shape}, {volume.data.dtype}, "
        f"spacing {volume.spacing}"
    )
    ffd = tapered_net(volume)
    print(
        f"net: kind {ffd.kind}, apex {ffd.apex[1:].round(1).tolist()}, "
        f"weights {ffd.weights.ravel().round(4).tolist()}"
    )

    warped = b.warp_volume(volume, ffd, order=0, cval=0)
    out = b.write_volume(args.out / "frog_warped.vti", warped)

    before, after = label_counts(volume.data), label_counts(warped.data)
    print(f"labels before ({len(before)}): {sorted(before)}")
    print(f"labels after  ({len(after)}): {sorted(after)}")
    print(
        "voxels per label (before -> after): "
        + ", ".join(f"{k}: {before[k]} -> {after.get(k, 0)}" for k in sorted(before))
    )
    (args.out / "frog_labels.json").write_text(
        json.dumps({"before": before, "after": after}, indent=1) + "\n"
    )
    new = set(after) - set(before)
    assert not new, f"order=0 invented labels {sorted(new)}"
    lost = set(before) - set(after)
    assert not lost, f"labels {sorted(lost)} vanished"
    assert warped.data.dtype == volume.data.dtype
    print(f"label set preserved ({len(after)} labels); wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
