"""The paper's Figures 2 and 3: the same control net with unit weights and solved weights.

González-Mazón & Busé (2023) show, for a hexahedral net (Figure 2, type 1,1,1) and a net
with one pair of quadric faces (Figure 3, type 1,1,2), the image of the unit cube under the
plain trilinear map (all weights 1) and under the rational map whose weights make it
birational. This script draws both wireframes (cube edges and iso-parameter lines on the
six faces) side by side, in different colours and with one shared camera, in an off-screen
pyvista render per figure, writes them as PNG, and prints the solved weights (as floats
and as the exact fractions printed in the paper). The cube edges and faces coincide (the
weights change the parametrisation, not the boundary), the iso-lines do not.

    python examples/paper_figures.py --out figures
"""

from __future__ import annotations

import argparse
import itertools
from fractions import Fraction
from pathlib import Path

import numpy as np

UNIT_COLOR = "darkorange"
SOLVED_COLOR = "royalblue"


class UnitWeights:
    """The control net with all weights 1: a plain trilinear map (what the paper compares)."""

    def __init__(self, control_points):
        self.control_points = np.asarray(control_points, dtype=float)

    def forward(self, stu):
        stu = np.asarray(stu, dtype=float)
        out = np.zeros((len(stu), 3))
        for i, j, k in itertools.product(range(2), repeat=3):
            basis = (
                (stu[:, 0] if i else 1 - stu[:, 0])
                * (stu[:, 1] if j else 1 - stu[:, 1])
                * (stu[:, 2] if k else 1 - stu[:, 2])
            )
            out += basis[:, None] * self.control_points[i, j, k]
        return out


def print_weights(name: str, ffd) -> None:
    print(
        f"{name}: kind {ffd.kind}, free weights (w000, w100, w010, w001) = "
        + ", ".join(str(Fraction(w).limit_denominator(1000)) for w in ffd.free_weights)
    )
    for i, j, k in itertools.product(range(2), repeat=3):
        w = float(ffd.weights[i, j, k])
        print(f"  w{i}{j}{k} = {w:.12f}  ~ {Fraction(w).limit_denominator(10**6)}")
    if ffd.apex is not None:
        print(
            f"  apex V = {ffd.apex[1:] / ffd.apex[0]}"
            if ffd.apex[0]
            else f"  apex V at infinity, direction {ffd.apex[1:]}"
        )


def draw(ffd, path: Path, *, window_size, lines: int, title: str) -> Path:
    """Unit-weight (left) and solved-weight (right) wireframes of one net, to a PNG.

    Both panels share one camera; each also shows the other map's cube edges, faintly.
    """
    import pyvista as pv

    from birffd_cl.apps.render import net_polydata

    nets = [
        (UnitWeights(ffd.control_points), UNIT_COLOR, "unit weights (trilinear)"),
        (ffd, SOLVED_COLOR, "solved weights (birational)"),
    ]
    polys = [net_polydata(net, n=lines) for net, _, _ in nets]
    points = pv.PolyData(ffd.control_points.reshape(8, 3))
    size = float(np.ptp(points.points, axis=0).max())
    spheres = points.glyph(geom=pv.Sphere(radius=0.015 * size), scale=False, orient=False)
    plotter = pv.Plotter(off_screen=True, window_size=list(window_size), shape=(1, 2))
    try:
        plotter.set_background("white")
        for col, ((_, color, label), poly) in enumerate(zip(nets, polys, strict=True)):
            plotter.subplot(0, col)
            other_color, other = nets[1 - col][1], polys[1 - col]
            plotter.add_mesh(
                other.extract_cells(other.cell_data["kind"] == 0),
                color=other_color,
                line_width=1,
                opacity=0.5,
                lighting=False,
            )
            plotter.add_mesh(
                poly.extract_cells(poly.cell_data["kind"] == 0),
                color=color,
                line_width=3,
                lighting=False,
            )
            plotter.add_mesh(
                poly.extract_cells(poly.cell_data["kind"] == 1),
                color=color,
                line_width=1,
                lighting=False,
            )
            plotter.add_mesh(spheres, color="black")
            plotter.add_text(f"{title}: {label}", font_size=10, color="black")
            plotter.view_isometric()
            plotter.camera.up = (0.0, 0.0, 1.0)
            plotter.reset_camera()
        plotter.link_views()
        plotter.screenshot(str(path))
    finally:
        plotter.close()
    return path


def main(argv=None) -> int:
    from birffd_cl import load_lattice
    from birffd_cl.core.lattice import example_path

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--out",
        type=Path,
        default=Path("paper_figures_out"),
        help="directory for the PNGs (created)",
    )
    parser.add_argument("--small", action="store_true", help="small images (for tests)")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    size, lines = ((480, 240), 4) if args.small else ((1400, 700), 7)
    for name in ("figure2", "figure3"):
        ffd = load_lattice(example_path(name))
        print_weights(name, ffd)
        path = draw(
            ffd,
            args.out / f"{name}.png",
            window_size=size,
            lines=lines,
            title=name.replace("figure", "Figure "),
        )
        print(f"  wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
