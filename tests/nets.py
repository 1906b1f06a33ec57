"""Control nets shared by the tests: the paper's examples and random valid nets."""

from __future__ import annotations

import itertools
from fractions import Fraction as F

import numpy as np

FIG2_POINTS = {
    "000": ("-208/157", "-424/157", "0"),
    "100": ("-16/169", "-268/169", "0"),
    "010": ("-304/127", "200/127", "0"),
    "110": ("272/259", "380/259", "0"),
    "001": ("-244/169", "-376/169", "526/507"),
    "101": ("92/133", "68/133", "982/399"),
    "011": ("-316/131", "216/131", "154/393"),
    "111": ("308/247", "492/247", "2098/741"),
}
FIG2_FREE = (F(1), F(1), F(2, 3), F(1))
FIG2_WEIGHTS = {
    "000": F(1),
    "100": F(1),
    "010": F(2, 3),
    "001": F(1),
    "110": F(81326, 64389),
    "101": F(20881, 28561),
    "011": F(41134, 64389),
    "111": F(936662, 837057),
}
FIG3_POINTS = {
    "000": ("1/2", "-5/4", "0"),
    "100": ("-1", "-1/2", "3"),
    "010": ("3/4", "23/4", "0"),
    "110": ("-1", "4", "3"),
    "001": ("11/2", "-15/4", "0"),
    "101": ("11/2", "-15/4", "19/2"),
    "011": ("15/2", "25/2", "0"),
    "111": ("5/2", "15/2", "13/2"),
}
FIG3_WEIGHTS = {
    "000": F(1),
    "100": F(1),
    "010": F(1),
    "001": F(1),
    "110": F(19, 18),
    "101": F(2, 3),
    "011": F(361, 414),
    "111": F(361, 351),
}
FIG3_V = (-4.0, 1.0, 0.0)
PERMUTATIONS = list(itertools.permutations(range(3)))


def net(points: dict) -> np.ndarray:
    cp = np.zeros((2, 2, 2, 3))
    for key, xyz in points.items():
        cp[int(key[0]), int(key[1]), int(key[2])] = [float(F(c)) for c in xyz]
    return cp


def weight_array(weights: dict) -> np.ndarray:
    w = np.zeros((2, 2, 2))
    for key, value in weights.items():
        w[int(key[0]), int(key[1]), int(key[2])] = float(value)
    return w


def fig2() -> np.ndarray:
    return net(FIG2_POINTS)


def fig3() -> np.ndarray:
    return net(FIG3_POINTS)


def permute_net(cp: np.ndarray, perm) -> np.ndarray:
    """Net with its parameter axes relabelled: new axis m is old axis perm[m]."""
    return cp.transpose(tuple(perm) + (3,))


def permute_free(free, perm):
    """(w000, w100, w010, w001) for the permuted net."""
    free = list(free)
    return [free[0]] + [free[1 + perm[m]] for m in range(3)]


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def random_hexahedral_planes(rng: np.random.Generator, tilt=0.1, shift=0.1, scale=1.0):
    """Six planes near those of a box, in a random rigid position: always Configuration 1.

    Each face normal tilts at most `tilt` rad and moves at most `shift` of the box size,
    so every vertex stays well inside the three faces not containing it.
    """
    sizes = scale * rng.uniform(0.8, 1.5, size=3)
    rot = random_rotation(rng)
    offset = rng.uniform(-3, 3, size=3) * scale
    planes = []
    for axis in range(3):
        for side in range(2):
            normal = np.zeros(3)
            normal[axis] = 1.0 if side == 0 else -1.0
            normal = normal + rng.uniform(-tilt, tilt, size=3) * np.array(
                [a != axis for a in range(3)]
            )
            normal /= np.linalg.norm(normal)
            point = np.zeros(3)
            point[axis] = sizes[axis] * side + rng.uniform(-shift, shift) * sizes[axis]
            point += sizes / 2 * np.array([a != axis for a in range(3)])
            n_world = rot @ normal
            p_world = rot @ point + offset
            planes.append(np.concatenate([[-n_world @ p_world], n_world]))
    return planes


def random_apex_net(rng: np.random.Generator, at_infinity: bool = False, scale=1.0):
    """A type (1,1,2) net: four lines through an apex V, two points on each.

    The lines go from V towards the corners of a square; the distances are
    perturbed independently so the two Υ faces are quadrics.
    """
    half = rng.uniform(0.5, 1.5)
    corners = np.array([[[-half, -half], [-half, half]], [[half, -half], [half, half]]])
    corners = corners + rng.uniform(-0.15, 0.15, size=corners.shape) * half
    height = rng.uniform(1.0, 3.0)
    cp = np.zeros((2, 2, 2, 3))
    if at_infinity:
        for i, j in itertools.product(range(2), repeat=2):
            base = np.array([*corners[i, j], 0.0])
            for k in range(2):
                cp[i, j, k] = base + [0, 0, k * height + rng.uniform(-0.3, 0.3)]
    else:
        apex_dist = rng.uniform(2.0, 6.0)
        v = np.array([0.0, 0.0, -apex_dist]) + rng.uniform(-0.3, 0.3, size=3)
        for i, j in itertools.product(range(2), repeat=2):
            target = np.array([*corners[i, j], 0.0])
            d = (target - v) / np.linalg.norm(target - v)
            base = np.linalg.norm(target - v)
            for k in range(2):
                dist = base + k * height + rng.uniform(-0.25, 0.25)
                cp[i, j, k] = v + dist * d
    rot = random_rotation(rng)
    return (cp @ rot.T + rng.uniform(-3, 3, size=3)) * scale


def parallelepiped(rng: np.random.Generator) -> np.ndarray:
    origin = rng.uniform(-5, 5, size=3)
    edges = random_rotation(rng) @ np.diag(rng.uniform(0.5, 3, size=3))
    edges = edges + rng.uniform(-0.3, 0.3, size=(3, 3))
    cp = np.zeros((2, 2, 2, 3))
    for i, j, k in itertools.product(range(2), repeat=3):
        cp[i, j, k] = origin + edges @ np.array([i, j, k], dtype=float)
    return cp


def central_jacobian(f, p: np.ndarray, e: float) -> np.ndarray:
    """Central differences `(f(p + e) - f(p - e)) / 2e` per axis: `(n, 3, 3)`, column = axis."""
    return np.stack(
        [(f(p + e * np.eye(3)[a]) - f(p - e * np.eye(3)[a])) / (2 * e) for a in range(3)], axis=-1
    )
