"""Synthetic test shapes shared by several test modules (``tests/`` is on the import path)."""

import numpy as np


def box_surface_points(rng: np.random.Generator, n: int, half, centre=(0.0, 0.0, 0.0)) -> np.ndarray:
    """(n, 3) area-uniform points on the surface of an axis-aligned box of semi-axes ``half``, metres."""
    half = np.asarray(half, float)
    areas = np.array([half[1] * half[2], half[0] * half[2], half[0] * half[1]] * 2)
    out = []
    for f, m in enumerate(rng.multinomial(n, areas / areas.sum())):
        p = rng.uniform(-1, 1, (m, 3)) * half
        p[:, f % 3] = half[f % 3] * (1 if f < 3 else -1)
        out.append(p)
    return np.vstack(out) + np.asarray(centre, float)
