"""Compiled (numba) nearest-neighbour search on a uniform grid of cells: the fits' dense subsample
(``kth_neighbour_distance``) and the segmentation's neighbour graphs (``knn``). The tests hold both
to scipy's k-d tree.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def _point_grid(p, per_cell):
    """p (N, 3) binned in a uniform grid of about ``per_cell`` points a cell of its bounding box:
    (corner (3,), cell size, cells per axis (3,), the start of every cell's run in ``order``
    (cells + 1,), the point indices by cell (N,), ascending within a cell: a counting sort)."""
    n = p.shape[0]
    lo = np.empty(3)
    hi = np.empty(3)
    for a in range(3):
        lo[a] = p[:, a].min()
        hi[a] = p[:, a].max()
    span = max(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2], 1e-300)
    h = span / max(1.0, (n / per_cell) ** (1.0 / 3.0))
    dims = np.empty(3, dtype=np.int64)
    for a in range(3):
        dims[a] = int((hi[a] - lo[a]) / h) + 1
    cell = np.empty(n, dtype=np.int64)
    for i in range(n):
        cell[i] = _cell_of(p[i, 0], p[i, 1], p[i, 2], lo, h, dims)
    start = np.zeros(dims[0] * dims[1] * dims[2] + 1, dtype=np.int64)
    for i in range(n):
        start[cell[i] + 1] += 1
    for c in range(len(start) - 1):
        start[c + 1] += start[c]
    order = np.empty(n, dtype=np.int64)
    fill = start[:-1].copy()
    for i in range(n):
        order[fill[cell[i]]] = i
        fill[cell[i]] += 1
    return lo, h, dims, start, order


@njit(cache=True, nogil=True)
def _cell_of(x0, x1, x2, lo, h, dims):
    c0 = min(max(int((x0 - lo[0]) / h), 0), dims[0] - 1)
    c1 = min(max(int((x1 - lo[1]) / h), 0), dims[1] - 1)
    c2 = min(max(int((x2 - lo[2]) / h), 0), dims[2] - 1)
    return (c0 * dims[1] + c1) * dims[2] + c2


@njit(cache=True, nogil=True)
def _box_gap(x, corner, h):
    """Distance from x to the interval [corner, corner + h] (0 inside it)."""
    return max(corner - x, x - (corner + h), 0.0)


@njit(cache=True, nogil=True)
def _nearest(p, grid, x0, x1, x2, best_d, best_i, enough):
    """The len(best_d) nearest points of p to (x0, x1, x2) by a search of the ``_point_grid`` grid's
    cells in shells around the point's cell (the nearest cell of the grid for a point outside it),
    until nothing in the cells not searched is nearer than the last of them: squared distances
    ascending into best_d, their indices into best_i (ties: the lower index first; inf and -1 where p
    has fewer points). A cell (a row of cells) farther than the last of them is not read. With
    ``enough`` >= 0 the search stops as soon as the last of them is within sqrt(enough): then they
    are near enough, not necessarily the nearest; -1: never (no default: numba compiled an omitted
    argument to a path three times slower in the refit's residuals)."""
    lo, h, dims, start, order = grid
    k = len(best_d) - 1
    best_d[:] = np.inf
    best_i[:] = -1
    c = _cell_of(x0, x1, x2, lo, h, dims)
    c2 = c % dims[2]
    c1 = (c // dims[2]) % dims[1]
    c0 = c // (dims[1] * dims[2])
    for r in range(max(dims[0], dims[1], dims[2]) + 1):
        lo0, hi0 = max(c0 - r, 0), min(c0 + r, dims[0] - 1)
        lo1, hi1 = max(c1 - r, 0), min(c1 + r, dims[1] - 1)
        lo2, hi2 = max(c2 - r, 0), min(c2 + r, dims[2] - 1)
        for i0 in range(lo0, hi0 + 1):
            edge0 = abs(i0 - c0) == r
            gap0 = _box_gap(x0, lo[0] + i0 * h, h) ** 2
            if gap0 > best_d[k]:  # strictly: a point as near may still win its tie by index
                continue
            for i1 in range(lo1, hi1 + 1):
                edge = edge0 or abs(i1 - c1) == r
                gap1 = gap0 + _box_gap(x1, lo[1] + i1 * h, h) ** 2
                if gap1 > best_d[k]:
                    continue
                # the shell only: every cell of this row on an outer face, else its two ends
                step = 1 if edge else 2 * r
                for i2 in range(c2 - r if not edge else lo2, (c2 + r if not edge else hi2) + 1, max(step, 1)):
                    if i2 < lo2 or i2 > hi2:
                        continue
                    cell = (i0 * dims[1] + i1) * dims[2] + i2
                    first, last = start[cell], start[cell + 1]
                    if first == last or gap1 + _box_gap(x2, lo[2] + i2 * h, h) ** 2 > best_d[k]:
                        continue
                    for t in range(first, last):
                        j = order[t]
                        d0, d1, d2 = p[j, 0] - x0, p[j, 1] - x1, p[j, 2] - x2
                        d = d0 * d0 + d1 * d1 + d2 * d2
                        if d < best_d[k] or (d == best_d[k] and j < best_i[k]):
                            m = k
                            while m > 0 and (best_d[m - 1] > d or (best_d[m - 1] == d and best_i[m - 1] > j)):
                                best_d[m] = best_d[m - 1]
                                best_i[m] = best_i[m - 1]
                                m -= 1
                            best_d[m] = d
                            best_i[m] = j
                            if best_d[k] <= enough:
                                return
        # a point in a cell not searched lies beyond one of the searched block's faces that has grid
        # cells behind it; the nearest such face bounds its distance (none left: all searched)
        gap = np.inf
        if c0 - r > 0:
            gap = min(gap, max(x0 - (lo[0] + (c0 - r) * h), 0.0))
        if c0 + r < dims[0] - 1:
            gap = min(gap, max(lo[0] + (c0 + r + 1) * h - x0, 0.0))
        if c1 - r > 0:
            gap = min(gap, max(x1 - (lo[1] + (c1 - r) * h), 0.0))
        if c1 + r < dims[1] - 1:
            gap = min(gap, max(lo[1] + (c1 + r + 1) * h - x1, 0.0))
        if c2 - r > 0:
            gap = min(gap, max(x2 - (lo[2] + (c2 - r) * h), 0.0))
        if c2 + r < dims[2] - 1:
            gap = min(gap, max(lo[2] + (c2 + r + 1) * h - x2, 0.0))
        if best_d[k] < gap * gap or gap == np.inf:
            return


@njit(cache=True, nogil=True)
def kth_neighbour_distance(pool, p, k):
    """Distance (M,) of every point of ``pool`` (M, 3) to its k-th nearest point of p (N, 3) (the
    (k+1)-th, counting a pool point's own copy in p), by a grid search (``_nearest``): the values of
    ``cKDTree.query(pool, k + 1)[0][:, -1]`` (the same squared distances, summed in the same order;
    inf where p has fewer points), at a fifth of its cost on a few thousand points (no tree to build)."""
    grid = _point_grid(p, 2.0)
    out = np.empty(len(pool))
    best_d = np.empty(k + 1)
    best_i = np.empty(k + 1, dtype=np.int64)
    for q in range(len(pool)):
        _nearest(p, grid, pool[q, 0], pool[q, 1], pool[q, 2], best_d, best_i, -1.0)
        out[q] = math.sqrt(best_d[k])
    return out


@njit(cache=True, nogil=True)
def knn(p, k):
    """Distances and indices (N, k) of every point's k nearest points of p (N, 3), itself first (what
    ``cKDTree(p).query(p, k)`` gives; ties by index), by a grid search (``_nearest``)."""
    grid = _point_grid(p, 0.5)  # smaller cells than for one neighbour: fewer points to sort in
    n = p.shape[0]
    dist = np.empty((n, k))
    idx = np.empty((n, k), dtype=np.int64)
    best_d = np.empty(k)
    best_i = np.empty(k, dtype=np.int64)
    for q in range(n):
        _nearest(p, grid, p[q, 0], p[q, 1], p[q, 2], best_d, best_i, -1.0)
        for m in range(k):
            dist[q, m] = math.sqrt(best_d[m])
            idx[q, m] = best_i[m]
    return dist, idx
