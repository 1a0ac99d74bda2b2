"""Segments whose superquadric claims surface where there are no points are cut (issue 12, item 1).

The convex merging (:mod:`planner.perception.convexity`) joins pieces while the union's hull buries
none of their surface. Thin walls that meet at an angle pass that test: the front and the temples of
a pair of glasses lie on their union's hull, so the merging makes one segment of them, and its
superquadric is a box most of whose faces are empty (``benchmarks.bench_support`` found 66 to 86 %
of it unsupported). The geon merge, which asks only that the points lie on the surface, keeps it.

Here, a fit is *unsupported* when more than :data:`UNSUPPORTED` of its surface lies farther than
"far" from every point of the cloud. A segment is cut when both its quick fit and the box of its
principal axes (:func:`box_of`; a thin wall's quick fit can drift deep, one face explaining its
points) leave more than :data:`FLAG` of their surface so. Its representatives are over-segmented
(k-means) and merged again, the pair whose union's box is best supported first, down to three
pieces (where ``k_max`` leaves room) and then two: each wall's pieces join first, since a flat box
over one wall is supported, and the walls last. The cut into the fewest pieces each supported is
kept. Where none is, the segment is cut again with its neighbours (the convex merging may have cut a
wall across and given its end to a neighbour); otherwise it stays whole.

For full scans only: where a camera did not see, a surface without points is no claim the points
refute, and ``perceive`` switches the step off for clouds with ``origins``. ``perceive`` also cuts,
with :func:`supported_cut`, a part whose *final* fit (which can bend and taper) the points do not
support: a U of walls whose segment's quick fit looked supported enough.

The step draws from a generator of its own (:func:`planner.seeding.own_generator`): a cloud with no
unsupported segment is segmented as it was without the step.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from planner.perception.convexity import _adjacent_pairs, _kmeans, _merged_pairs, _Surface
from planner.perception.geon_selection import quick_fit
from planner.perception.superquadric import Superquadric
from planner.seeding import own_generator

__all__ = ["UNSUPPORTED", "FAR_EXTENT", "unsupported_share", "box_of", "split_unsupported", "supported_cut"]

#: A fit with more than this share of its surface far from every point is unsupported (the bench's 40 %) ...
UNSUPPORTED = 0.4
#: ... and a segment is cut only where its share is over this. (Open containers and pyramids leave
#: segments up to 0.51 unsupported by the quick fit, which has no taper and no open rim; the U of a
#: pair of glasses 0.65, the tests' frame 0.57 to 0.71.)
FLAG = 0.55
#: "Far": this share of the cloud's largest extent (1 cm on a 130 mm object, the bench's distance) ...
FAR_EXTENT = 1.0 / 13.0
#: ... or this many noise sigmas, where that is more.
FAR_NOISE = 4.0
#: Surface samples of a fit whose support is measured (a fixed seed: a measurement draws nothing).
_SAMPLES = 400
#: ... drawn from a mesh of the surface this fine (the default, 64, costs 5 to 15 ms a fit).
_RESOLUTION = 24
#: Points of the cloud (strided) that support a surface: their spacing stays well under "far".
_TREE_POINTS = 2000
#: Over-segments of a segment that is cut again ...
_PIECES = 24
#: ... each of at least this many representatives on average; no piece of a cut has fewer.
_MIN_REPS = 8


def unsupported_share(sq: Superquadric, tree: cKDTree, far: float) -> float:
    """The share of ``sq``'s surface (area-uniform samples; a box's, eps 0.1 or less, on its faces)
    farther than ``far`` from every point of ``tree``."""
    rng = np.random.default_rng(0)
    if np.all(sq.shape <= 0.1) and not (sq.taper.any() or sq.bend[0]):  # a box: its faces
        half = sq.scale
        areas = np.array([half[1] * half[2], half[0] * half[2], half[0] * half[1]] * 2)
        face = rng.choice(6, _SAMPLES, p=areas / areas.sum())
        q = rng.uniform(-1.0, 1.0, (_SAMPLES, 3)) * half
        q[np.arange(_SAMPLES), face % 3] = np.where(face < 3, 1.0, -1.0) * half[face % 3]
        s = q @ sq.rotation.T + sq.translation
    else:
        s = sq.sample_surface(_SAMPLES, rng, resolution=_RESOLUTION)
    return float(np.mean(tree.query(s, distance_upper_bound=far)[0] > far))


def box_of(points: np.ndarray) -> Superquadric | None:
    """The box (eps 0.1) on the points' principal axes (of at most ``_TREE_POINTS``, strided) that
    spans their 1st to 99th percentiles, or None for fewer than 4 points. A start the final fit
    tries too (``evidence.hold_to_evidence``)."""
    if len(points) < 4:
        return None
    points = points[:: max(1, len(points) // _TREE_POINTS)]
    centre = points.mean(axis=0)
    rot = np.linalg.eigh(np.cov((points - centre).T))[1]
    rot[:, 2] *= np.sign(np.linalg.det(rot))
    lo, hi = np.quantile((points - centre) @ rot, [0.01, 0.99], axis=0)
    half = np.maximum(0.5 * (hi - lo), 1e-4)
    return Superquadric(half, [0.1, 0.1], rot, centre + rot @ (0.5 * (hi + lo)))


class _Support:
    """What the step measures with: the cloud's k-d tree, "far", and the step's own generator."""

    def __init__(self, pts: np.ndarray, surface: _Surface, gen: np.random.Generator) -> None:
        self.tree = cKDTree(pts[:: max(1, len(pts) // _TREE_POINTS)])
        self.far = max(FAR_EXTENT * float(np.max(np.ptp(pts, axis=0))), FAR_NOISE * surface.noise)
        self.gen = gen

    def share(
        self, points: np.ndarray, sq: Superquadric | None = None, quick: bool = True, enough: float = 0.0
    ) -> float:
        """The smaller unsupported share of the points' :func:`box_of` and of their quick fit (``sq``
        if given; none unless ``quick``), 1.0 where neither can be made; the box's alone where it is
        ``enough`` (a share at most that needs no fit)."""
        box = box_of(points)
        share = 1.0 if box is None else unsupported_share(box, self.tree, self.far)
        if share <= enough or not (quick or sq is not None):
            return share
        sq = quick_fit(points, self.gen) if sq is None else sq
        return share if sq is None else min(share, unsupported_share(sq, self.tree, self.far))


def split_unsupported(
    pts: np.ndarray,
    surface: _Surface,
    labels: np.ndarray,
    k_max: int,
    fitted: dict,
    gen: np.random.Generator,
) -> tuple[np.ndarray, list]:
    """Cut the unsupported segments of the representatives' ``labels`` (R,) (module docstring).

    Args:
        pts: (N, 3) the cloud; its points support a surface.
        surface: the representatives (``surface.inv`` maps the points to them).
        labels: (R,) segment of every representative.
        k_max: most segments.
        fitted: the quick fit of a segment by label, where one is known (it is then not refitted).
        gen: the segmentation's generator (the step spawns its own from it).

    Returns:
        (new labels, one record ``(segment, unsupported share, the kept cut's pieces' shares or None)``
        per segment found unsupported).
    """
    labels = labels.copy()
    if len(np.unique(labels)) >= k_max:
        return labels, []
    support = _Support(pts, surface, own_generator(gen))
    found = []
    for seg in [int(s) for s in np.unique(labels)]:
        present = [int(s) for s in np.unique(labels)]
        if seg not in present or len(present) >= k_max:
            continue
        point_labels = np.where(surface.inv >= 0, labels[np.maximum(surface.inv, 0)], -1)
        share = support.share(pts[point_labels == seg], fitted.get(seg), enough=FLAG)
        if share <= FLAG:
            continue
        # the segment alone, then with its neighbours (a wall the convex merging cut across)
        near = sorted(
            {b if a == seg else a for a, b in _adjacent_pairs(labels, surface.neighbours) if seg in (a, b)}
        )
        cut = None
        for members in ([seg], [seg, *near]) if near else ([seg],):
            mine = np.isin(point_labels, members)
            idx = np.flatnonzero(np.isin(labels, members))
            most = k_max - len(present) + len(members)
            cut = _supported_cut(pts[mine], surface.inv[mine], idx, surface, most, support)
            if cut is not None:
                names = members + list(range(int(labels.max()) + 1, int(labels.max()) + 1 + most))
                labels[idx] = np.asarray(names)[cut[0]]
                break
        found.append((seg, round(share, 3), None if cut is None else cut[1]))
    return labels, found


def supported_cut(pts: np.ndarray, own_pts, own_inv, surface: _Surface, most: int, gen: np.random.Generator):
    """The cut of the representatives ``surface`` (of the points ``own_pts``, theirs ``own_inv``) into
    the fewest pieces, 2 to ``most``, each supported by the cloud ``pts``: the piece of each
    representative, or None (:func:`split_unsupported`'s cut, for a part whose final fit is
    unsupported; it draws from a generator of its own)."""
    support = _Support(pts, surface, own_generator(gen))
    cut = _supported_cut(own_pts, own_inv, np.arange(len(surface.reps)), surface, most, support)
    return None if cut is None else cut[0]


def _supported_cut(own_pts, own_inv, idx, surface: _Surface, most: int, support: _Support):
    """The cut of segments (their points ``own_pts``, these points' representatives ``own_inv``, their
    representatives ``idx``) into the fewest pieces, 2 to ``most``, each supported: (the piece of each
    representative, from 0; the pieces' unsupported shares), or None."""
    if len(idx) < 2 * _MIN_REPS:
        return None
    gen = support.gen
    sub = _Surface.build(surface.reps[idx], surface.normals[idx], np.arange(len(idx)), surface.noise, gen)
    piece = _kmeans(sub.reps, min(_PIECES, len(idx) // _MIN_REPS), gen)
    lut = np.full(len(surface.reps), -1, dtype=np.int64)
    lut[idx] = np.arange(len(idx))
    point_piece = piece[lut[own_inv]]
    shares: dict[tuple, float] = {}

    def share(group: frozenset, quick: bool = True) -> float:
        if (group, quick) not in shares:
            shares[group, quick] = support.share(
                own_pts[np.isin(point_piece, list(group))], quick=quick, enough=UNSUPPORTED
            )
        return shares[group, quick]

    def size(group: frozenset) -> int:
        return int(np.isin(piece, list(group)).sum())

    groups = {int(c): frozenset([int(c)]) for c in np.unique(piece)}
    adjacent = _adjacent_pairs(piece, sub.neighbours)
    cuts = {}
    while len(groups) > 2 and adjacent:
        small = [c for c in sorted(groups) if size(groups[c]) < _MIN_REPS]  # fragments join first
        pairs = [pq for pq in sorted(adjacent) if not small or small[0] in pq] or sorted(adjacent)
        _, a, b = min((share(groups[a] | groups[b], quick=False), a, b) for a, b in pairs)
        groups[a] = groups[a] | groups.pop(b)
        adjacent = _merged_pairs(adjacent, a, b)
        if len(groups) <= most and all(size(g) >= _MIN_REPS for g in groups.values()):
            cuts[len(groups)] = list(groups.values())
    for k in sorted(cuts):
        kept = [share(g) for g in cuts[k]]
        if max(kept) <= UNSUPPORTED:
            out = np.empty(len(idx), dtype=np.int64)
            for j, g in enumerate(cuts[k]):
                out[np.isin(piece, list(g))] = j
            return out, [round(x, 3) for x in kept]
    return None
