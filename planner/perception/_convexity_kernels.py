"""Compiled (numba) kernels of the convex mode's pieces (``convexity``): Lloyd's k-means, the k-DOP
tables of the representatives and the merge cost of two pieces. ``tests/test_segmentation.py`` holds
them to numpy's and scikit-learn's results.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def lloyd(x, centres, iters):
    """Lloyd's iterations of k-means on points x (R, D) from ``centres`` (k, D) (updated in place):
    each point to its nearest centre (|c|^2 - 2 x.c, the |x|^2 term left out), each occupied centre to
    its points' mean, until no label changes or ``iters`` rounds. Returns the labels (R,)."""
    r_count, dim = x.shape
    k = centres.shape[0]
    labels = np.zeros(r_count, dtype=np.int64)
    sums = np.empty((k, dim))
    counts = np.empty(k, dtype=np.int64)
    cc = np.empty(k)
    for it in range(iters):
        for j in range(k):
            s = 0.0
            for a in range(dim):
                s += centres[j, a] * centres[j, a]
            cc[j] = s
        changed = False
        for i in range(r_count):
            best, best_j = np.inf, 0
            for j in range(k):
                d = 0.0
                for a in range(dim):
                    d += 2.0 * x[i, a] * centres[j, a]
                d = cc[j] - d
                if d < best:
                    best, best_j = d, j
            if best_j != labels[i]:
                changed = True
            labels[i] = best_j
        if it and not changed:
            break
        sums[:, :] = 0.0
        counts[:] = 0
        for i in range(r_count):
            counts[labels[i]] += 1
            for a in range(dim):
                sums[labels[i], a] += x[i, a]
        for j in range(k):
            if counts[j] > 0:
                for a in range(dim):
                    centres[j, a] = sums[j, a] / counts[j]
    return labels


@njit(cache=True, nogil=True)
def _pairwise_sum32(a, n):
    """numpy's sum of a float32 array of at most 128 values (its pairwise scheme, bit for bit)."""
    if n < 8:
        res = np.float32(0.0)
        for i in range(n):
            res += a[i]
        return res
    r = a[:8].copy()
    i = 8
    while i < n - (n % 8):
        for j in range(8):
            r[j] += a[i + j]
        i += 8
    res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]))
    while i < n:
        res += a[i]
        i += 1
    return res


@njit(cache=True, nogil=True)
def _buried(proj, inv_cos, own, h, deep, buf):
    """Fraction of probes that the k-DOP h buries deeper than ``deep`` (metres) below their own depth,
    plus a small tie-breaker for shallower ones (at most 0.05: it orders otherwise free merges so that
    a wall patch joins the wall it continues rather than the root of a handle it touches). Depths as
    :func:`_depth`; float32 arithmetic and numpy's summation, so the value is the one numpy
    gives for ``count(excess > deep) / m + 0.05 * clip(excess / deep, 0, 1).sum() / m``."""
    m, d = proj.shape
    if m == 0:
        return 0.0
    deeper = 0
    for i in range(m):
        best = np.float32(np.inf)
        for j in range(d):
            v = (h[j] - proj[i, j]) * inv_cos[i, j]
            if v < best:
                best = v
        excess = best - own[i]
        if excess > deep:
            deeper += 1
        s = excess / deep
        buf[i] = min(max(s, np.float32(0.0)), np.float32(1.0))
    tie = np.float32(0.05) * _pairwise_sum32(buf, m) / np.float32(m)
    return deeper / m + np.float64(tie)  # numpy: a float64 count share plus the float32 tie-breaker


@njit(cache=True, nogil=True)
def merge_cost(piece_p, piece_q, deep):
    """:meth:`_Pieces.merge_cost` of two pieces, each (its probes' projections, ray factors and own
    depths, float32; its support (D,) float32; its size), and ``deep`` (float32), in one pass."""
    proj_p, inv_p, own_p, support_p, n_p = piece_p
    proj_q, inv_q, own_q, support_q, n_q = piece_q
    h = np.maximum(support_p, support_q)
    buf = np.empty(max(proj_p.shape[0], proj_q.shape[0]), dtype=np.float32)
    buried_p = _buried(proj_p, inv_p, own_p, h, deep, buf) * n_p
    buried_q = _buried(proj_q, inv_q, own_q, h, deep, buf) * n_q
    return (buried_p + buried_q) / min(n_p, n_q)


@njit(cache=True, nogil=True)
def kdop_tables(reps, normals, directions, far):
    """The convex merging's k-DOP tables of representatives (R, 3) with unit normals (R, 3) against
    directions (D, 3): projections (R, D) and ray factors 1 / |cos| (R, D, ``far`` where |cos| <= 1e-6),
    float32 (:meth:`_Surface.build`; its float64 dot products in another order than BLAS's,
    rounded to float32)."""
    r, d = reps.shape[0], directions.shape[0]
    proj = np.empty((r, d), dtype=np.float32)
    inv_cos = np.empty((r, d), dtype=np.float32)
    one, tiny, far32 = np.float32(1.0), np.float32(1e-6), np.float32(far)
    for i in range(r):
        for j in range(d):
            c = abs(
                np.float32(
                    normals[i, 0] * directions[j, 0]
                    + normals[i, 1] * directions[j, 1]
                    + normals[i, 2] * directions[j, 2]
                )
            )
            inv_cos[i, j] = far32 if c <= tiny else one / c
            proj[i, j] = np.float32(
                reps[i, 0] * directions[j, 0] + reps[i, 1] * directions[j, 1] + reps[i, 2] * directions[j, 2]
            )
    return proj, inv_cos
