"""The convex mode's surface and pieces (``segmentation``, steps 1-3 and 4's absorption): denoised
surface representatives with their normals and neighbours, k-means over-segmentation, k-DOP hulls
(support functions over a fixed direction set plus the object's normal clusters, so that a union's
hull is an element-wise maximum) and the greedy merging of adjacent pieces while their union stays
about as convex as they are. Its compiled kernels are in ``_convexity_kernels``.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass

import numpy as np

from planner.perception._convexity_kernels import kdop_tables, lloyd, merge_cost
from planner.perception._neighbours import knn


def _compact(labels: np.ndarray) -> tuple[np.ndarray, int]:
    """Renumber labels >= 0 to 0..k-1 in order of first appearance by size (largest first)."""
    ids, counts = np.unique(labels[labels >= 0], return_counts=True)
    order = ids[np.argsort(-counts, kind="stable")]
    lut = np.full(int(labels.max(initial=0)) + 2, -1, dtype=np.int64)
    lut[order] = np.arange(len(order))
    out = np.where(labels >= 0, lut[np.maximum(labels, 0)], -1).astype(np.int64)
    return out, len(order)


#: Neighbours for density and adjacency (k-nearest-neighbour graphs).
_KNN = 8


#: A representative whose k-th neighbour is farther than this many times the median is isolated.
_SPARSE_FACTOR = 5.0


#: Pieces merge while the buried fraction of either stays below this.
_MERGE_FRACTION = 0.3


#: Representatives a piece is probed with for convexity.
_PROBES = 48


#: Representatives a representative's tangent plane is fitted to.
_SURFACE_K = 10


#: Least noise the thresholds assume, in voxels of the representatives' grid: points sampled exactly
#: on a mesh estimate almost none, and thresholds of a few sigmas then fall below the representatives'
#: own placement error at edges (a noiseless box came out in 2-3 parts that changed with a 1.3 mm
#: shift). Chosen on noiseless samples of boxes, cylinders and real meshes (BENCHMARKS.md).
_NOISE_FLOOR = 0.2
#: About this many voxel representatives are segmented (then labels go back to every point).
_TARGET_REPS = 800


def _isolated(pts: np.ndarray, knn: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """(N,) bool: points whose k-th neighbour is over ``_SPARSE_FACTOR`` x the median distance away
    (``knn``: the points' ``_knn`` if already queried)."""
    d, _ = _knn(pts) if knn is None else knn
    return d[:, -1] > _SPARSE_FACTOR * float(np.median(d[:, -1]))


def _knn(pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distances and indices (N, k) of every point's ``_KNN`` nearest neighbours, itself first."""
    return knn(np.ascontiguousarray(pts, dtype=np.float64), min(_KNN + 1, len(pts)))  # compiled


def _voxel_reps(pts: np.ndarray, voxel: float) -> tuple[np.ndarray, np.ndarray]:
    """Voxel centroids (R, 3) and the representative of every point (N,)."""
    cells = np.floor((pts - pts.min(axis=0)) / voxel).astype(np.int64)
    key = (cells[:, 0] * (cells[:, 1].max() + 1) + cells[:, 1]) * (cells[:, 2].max() + 1) + cells[:, 2]
    _, inv, counts = np.unique(key, return_inverse=True, return_counts=True)
    reps = np.stack([np.bincount(inv, weights=pts[:, a]) for a in range(3)], axis=1) / counts[:, None]
    return reps, inv


def _kmeans(x: np.ndarray, k: int, gen: np.random.Generator, iters: int = 25) -> np.ndarray:
    """Lloyd's k-means (compiled: :func:`lloyd`) with k-means++ seeding; returns (R,) labels
    in [0, k)."""
    k = min(k, len(x))
    centres = np.empty((k, x.shape[1]))
    centres[0] = x[gen.integers(len(x))]
    d2 = np.sum((x - centres[0]) ** 2, axis=1)
    for j in range(1, k):
        total = d2.sum()
        if total > 0:  # gen.choice(len(x), p=d2 / total), the same draw without its argument checks
            cdf = np.cumsum(d2 / total)
            cdf /= cdf[-1]
            centres[j] = x[int(np.searchsorted(cdf, gen.random(), side="right"))]
        else:
            centres[j] = x[gen.integers(len(x))]
        d2 = np.minimum(d2, np.sum((x - centres[j]) ** 2, axis=1))
    labels = lloyd(np.ascontiguousarray(x, dtype=np.float64), centres, iters)
    return _compact(labels)[0]


def _sphere_directions(n: int) -> np.ndarray:
    """(n, 3) near-uniform unit vectors (Fibonacci sphere)."""
    k = np.arange(n) + 0.5
    z = 1.0 - 2.0 * k / n
    phi = np.pi * (1.0 + 5.0**0.5) * k
    r = np.sqrt(1.0 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


#: Uniform facet normals of the discrete-orientation polytopes ("k-DOPs") that stand in for convex
#: hulls: the hull of a point set is approximated from outside by {x : u . x <= h(u)} over a set of
#: directions u, with h the support function; the union of two sets is then max(h_p, h_q), without
#: any hull computation. See ``_kdop_directions`` for the object's own directions added to these.
_UNIFORM_DIRECTIONS = _sphere_directions(256)


#: Directions taken from the object's own normals (clusters of them, both signs).
_NORMAL_DIRECTIONS = 16


#: Normals (a random subset) clustered for those directions.
_DIRECTION_SAMPLE = 300


#: Stands in for an infinite ray length (metres) where a direction is not crossed.
_FAR = 1e9


def _kdop_directions(normals: np.ndarray, gen: np.random.Generator) -> np.ndarray:
    """(D, 3) k-DOP facet normals: a uniform set plus the main directions of the object's normals.

    A uniform set leaves gaps of several degrees, and over a flat face 10 cm across a facet tilted by
    such a gap stands millimetres proud of the face; facets along the object's own normal clusters
    (a box's faces, a cylinder's caps) fit them exactly.
    """
    if len(normals) > _DIRECTION_SAMPLE:  # the clusters' centres, not every normal, matter
        normals = normals[gen.choice(len(normals), _DIRECTION_SAMPLE, replace=False)]
    both = np.vstack([normals, -normals])
    labels = _kmeans(both, _NORMAL_DIRECTIONS, gen)
    centres = np.stack([both[labels == j].mean(axis=0) for j in range(labels.max() + 1)])
    centres /= np.maximum(np.linalg.norm(centres, axis=1, keepdims=True), 1e-12)
    return np.vstack([_UNIFORM_DIRECTIONS, centres])


def _adjacent_pairs(labels: np.ndarray, neighbours: np.ndarray) -> set[tuple[int, int]]:
    """Pairs (a, b), a < b, of labels (R,) >= 0 that meet at least twice in the (R, k) neighbour lists."""
    a, b = np.repeat(labels, neighbours.shape[1]), labels[neighbours.ravel()]
    cross = a != b
    lo, hi = np.minimum(a[cross], b[cross]), np.maximum(a[cross], b[cross])
    base = int(labels.max(initial=0)) + 1  # one integer per pair: a 1-D unique is far cheaper than rows'
    codes, counts = np.unique(lo * base + hi, return_counts=True)
    return {(int(c // base), int(c % base)) for c, n in zip(codes, counts, strict=True) if n >= 2}


@dataclass(frozen=True)
class _Surface:
    """Denoised surface representatives and everything about them that merging reuses.

    Attributes:
        reps: (R, 3) positions, metres.
        normals: (R, 3) unit normals, unoriented.
        inv: (N,) representative of every input point kept.
        noise: noise estimated from the data, metres.
        neighbours: (R, k) indices of each representative's nearest representatives (itself first).
        proj: (R, D) projections on the k-DOP directions, metres.
        inv_cos: (R, D) 1 / |cos| between each normal and each direction where the direction is
            crossed going along +n or -n (|cos| > 1e-6), else ``_FAR``.
    """

    reps: np.ndarray
    normals: np.ndarray
    inv: np.ndarray
    noise: float
    neighbours: np.ndarray
    proj: np.ndarray
    inv_cos: np.ndarray

    @classmethod
    def build(
        cls,
        reps: np.ndarray,
        normals: np.ndarray,
        inv: np.ndarray,
        noise: float,
        gen: np.random.Generator,
        neighbours: np.ndarray | None = None,
    ) -> _Surface:
        """Neighbours (``_knn``, unless given), k-DOP projections and ray factors of the given
        representatives."""
        nb = _knn(reps)[1] if neighbours is None else neighbours
        directions = _kdop_directions(normals, gen)
        # Depths need ~0.1 mm on ~0.1 m: single precision halves the cost of merging. Normals are
        # unoriented: the boundary is reached along +n where cos > 0, along -n where cos < 0, so one
        # factor 1 / |cos| per direction serves both ways (compiled: :func:`kdop_tables`).
        proj, crossed = kdop_tables(
            np.ascontiguousarray(reps), np.ascontiguousarray(normals), np.ascontiguousarray(directions), _FAR
        )
        return cls(reps, normals, inv, noise, nb, proj, crossed)

    def probe(self, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The rows of ``proj`` and ``inv_cos`` of representatives ``idx`` (see ``_depth``)."""
        return self.proj[idx], self.inv_cos[idx]


def _depth(probe: tuple[np.ndarray, np.ndarray], h: np.ndarray) -> np.ndarray:
    """(M,) depth of probed representatives inside the k-DOP ``h`` along their normal line, metres.

    The distance to the boundary along +n or -n, whichever is shorter (normals are unoriented): on a
    convex surface it is the noise; on the wall behind a handle, the gap to the handle. ``probe`` is
    :meth:`_Surface.probe` of the representatives; ``h`` (D,) must cover them (their own piece's
    support function or a union's).
    """
    proj, inv_cos = probe
    # h covers the probes (it is their piece's support, or a union's), so the slack is never negative;
    # in place: this runs for every candidate merge.
    slack = np.subtract(h[None, :], proj)
    slack *= inv_cos
    return slack.min(axis=1)


def _merged_pairs(pairs: set[tuple[int, int]], keep: int, gone: int) -> set[tuple[int, int]]:
    """Neighbouring pairs (a, b), a < b, of segments once segment ``gone`` has joined ``keep``."""
    out = set()
    for a, b in pairs:
        a, b = (keep if a == gone else a), (keep if b == gone else b)
        if a != b:
            out.add((min(a, b), max(a, b)))
    return out


class _Pieces:
    """A partition of the representatives into pieces, and their convexity bookkeeping.

    Every piece keeps its support function (its k-DOP) and a fixed random subset of its
    representatives as probes, with the probes' depth inside the piece's own k-DOP. Merging p and q
    costs the probes that the union's k-DOP buries ``deep`` deeper than their own (see
    :meth:`merge_cost`).
    """

    def __init__(self, surface: _Surface, labels: np.ndarray, deep: float, gen: np.random.Generator) -> None:
        self.surface = surface
        self.deep = deep
        self._deep32 = np.float32(deep)  # as numpy compares and divides the float32 depths by it
        self.gen = gen
        self.members = {int(c): np.flatnonzero(labels == c) for c in np.unique(labels)}
        self.version = dict.fromkeys(self.members, 0)
        self.probes, self.support, self.own = {}, {}, {}
        for c in self.members:
            self._describe(c)
        self.adjacent = _adjacent_pairs(labels, surface.neighbours)

    def _describe(self, c: int, support: np.ndarray | None = None) -> None:
        """Probes, support function (``support`` if known) and the probes' own depths of piece c."""
        m = self.members[c]
        idx = m[self.gen.choice(len(m), _PROBES, replace=False)] if len(m) > _PROBES else m
        self.probes[c] = self.surface.probe(idx)
        self.support[c] = self.surface.proj[m].max(axis=0) if support is None else support
        self.own[c] = _depth(self.probes[c], self.support[c])

    def merge_cost(self, p: int, q: int) -> float:
        """Surface the union buries ``deep`` deeper than the pieces' own k-DOPs, over the smaller piece's.

        Counted in representatives (estimated from each piece's probes): about 0 for two pieces of one
        convex part, about 1 or more for a handle and the body wall behind it.
        """
        # compiled (:func:`merge_cost`): the share of each piece's probes that the union's
        # k-DOP buries ``deep`` deeper than their own (``_depth``), with the small tie-breaker
        return merge_cost(self._kernel_piece(p), self._kernel_piece(q), self._deep32)

    def _kernel_piece(self, c: int) -> tuple:
        """Piece c as :func:`merge_cost` takes it."""
        return (*self.probes[c], self.own[c], self.support[c], len(self.members[c]))

    def merge(self, p: int, q: int) -> None:
        """Merge piece q into piece p."""
        self.members[p] = np.concatenate([self.members[p], self.members.pop(q)])
        union = np.maximum(self.support[p], self.support[q])  # the support of a union, exactly
        del self.probes[q], self.own[q], self.support[q], self.version[q]
        self.version[p] += 1
        self._describe(p, union)
        self.adjacent = _merged_pairs(self.adjacent, p, q)

    def neighbours_of(self, c: int) -> list[tuple[int, int]]:
        return [pq for pq in self.adjacent if c in pq]

    def nearest_pair(self) -> tuple[int, int]:
        """The two pieces with the closest centroids (to force a merge between unconnected pieces)."""
        ids = sorted(self.members)
        c = np.array([self.surface.reps[self.members[i]].mean(axis=0) for i in ids])
        d = np.sum((c[:, None] - c[None]) ** 2, axis=2) + np.diag(np.full(len(ids), np.inf))
        i, j = np.unravel_index(np.argmin(d), d.shape)
        return min(ids[i], ids[j]), max(ids[i], ids[j])

    def labels(self) -> np.ndarray:
        """(R,) piece of every representative."""
        out = np.empty(len(self.surface.reps), dtype=np.int64)
        for c, m in self.members.items():
            out[m] = c
        return out


def _merge_convex(pieces: _Pieces, k_max: int, min_size: int) -> list[float]:
    """Greedy merging, cheapest adjacent pair first, while near-convex or more than k_max; returns the costs.

    Lazy: a pair whose pieces changed since its cost was computed is re-costed when it reaches the top
    of the heap (merging rarely makes a union more convex, so its old cost is a fair priority).
    Fragments (fewer than ``min_size`` representatives) always join their cheapest neighbour.
    """
    heap = [(pieces.merge_cost(p, q), p, q, 0, 0) for p, q in sorted(pieces.adjacent)]
    heapq.heapify(heap)
    costs = []
    while len(pieces.members) > 1:
        small = sorted(c for c, m in pieces.members.items() if len(m) < min_size)
        if small:
            pairs = pieces.neighbours_of(small[0])
            if pairs:
                cost, pq = min((pieces.merge_cost(*pq), pq) for pq in sorted(pairs))
            else:
                cost, pq = np.inf, pieces.nearest_pair()
        else:
            cost, pq = _pop_fresh(pieces, heap)
            if pq is None:  # no adjacent pieces left: the closest two, if convex together or too many
                pq = pieces.nearest_pair()
                cost = pieces.merge_cost(*pq)
            if cost > _MERGE_FRACTION and len(pieces.members) <= k_max:
                break
        costs.append(round(float(cost), 3))
        p, q = pq
        pieces.merge(p, q)
        for a, b in pieces.neighbours_of(p):
            heapq.heappush(heap, (cost, a, b, -1, -1))  # stale: re-costed when popped
    return costs


def _pop_fresh(pieces: _Pieces, heap: list) -> tuple[float, tuple[int, int] | None]:
    """Cheapest adjacent pair with an up-to-date cost (re-costing stale entries on the way)."""
    while heap:
        cost, p, q, vp, vq = heapq.heappop(heap)
        if (p, q) not in pieces.adjacent:
            continue
        if vp == pieces.version[p] and vq == pieces.version[q]:
            return cost, (p, q)
        heapq.heappush(heap, (pieces.merge_cost(p, q), p, q, pieces.version[p], pieces.version[q]))
    return np.inf, None


def _surface(pts: np.ndarray, sigma: float | None, gen: np.random.Generator) -> _Surface:
    """Denoised surface representatives of a cloud (N, 3), with outliers marked (``inv`` = -1).

    Voxel centroids (about ``_TARGET_REPS``; voxel never below ``sigma``) average the noise of their
    points; a plane through each centroid's ``_SURFACE_K`` nearest centroids gives its normal, and
    the centroid is projected onto it (one moving-least-squares step). The spread of the input points
    about their centroid's plane (1.4826 x median absolute distance) estimates the noise (at least
    :data:`_NOISE_FLOOR` voxels). Centroids whose k-th neighbour is over ``_SPARSE_FACTOR`` times the
    median distance away are isolated: their points are outliers.
    """
    extent = float(np.max(np.ptp(pts, axis=0)))
    voxel = max(sigma or 0.0, extent / 30.0)
    reps, inv = _voxel_reps(pts, voxel)
    if len(reps) > 1.5 * _TARGET_REPS:
        voxel *= np.sqrt(len(reps) / _TARGET_REPS)
        reps, inv = _voxel_reps(pts, voxel)
    nb = knn(reps, min(_SURFACE_K, len(reps)))[1]
    local = reps[nb]
    centre = local.mean(axis=1)
    q = local - centre[:, None]
    normals = np.linalg.eigh(np.einsum("rki,rkj->rij", q, q))[1][:, :, 0]
    reps = reps - np.sum((reps - centre) * normals, axis=1, keepdims=True) * normals
    off_plane = np.sum((pts - reps[inv]) * normals[inv], axis=1)
    # (floored at a thousandth of the extent and at _NOISE_FLOOR voxels: noiseless clouds)
    noise = max(1.4826 * float(np.median(np.abs(off_plane))), 1e-3 * extent, _NOISE_FLOOR * voxel)
    near = _knn(reps)
    isolated = _isolated(reps, near)
    if not isolated.any():  # the same representatives: their neighbours are known
        return _Surface.build(reps, normals, inv, noise, gen, neighbours=near[1])
    keep = np.flatnonzero(~isolated)
    lut = np.full(len(reps), -1, dtype=np.int64)
    lut[keep] = np.arange(len(keep))
    return _Surface.build(reps[keep], normals[keep], lut[inv], noise, gen)


def _absorb(surface: _Surface, labels: np.ndarray, margin: float) -> np.ndarray:
    """Give the representatives of a smaller segment that lie within ``margin`` of a larger one's k-DOP to it.

    Over-segments straddle part boundaries (a patch of body wall under a handle's roots goes with
    the roots); the body's hull, built without that patch, still covers it, while the rest of the
    handle stands clear of it.
    """
    labels = labels.copy()
    ids, counts = np.unique(labels, return_counts=True)
    ids = ids[np.argsort(-counts, kind="stable")]
    for i, a in enumerate(ids):
        h = surface.proj[labels == a].max(axis=0)
        for b in ids[i + 1 :]:
            idx = np.flatnonzero(labels == b)
            move = (surface.proj[idx] - h).max(axis=1) <= margin
            if 0 < move.sum() < 0.5 * len(idx):  # never swallow a whole segment this way
                labels[idx[move]] = a
    return labels
