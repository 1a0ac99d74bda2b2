"""Model selection between one and two superquadrics for neighbouring segments (parts = geons, §3.2-3.3).

Two segments are one part when a single superquadric fitted to their union explains the points of
*each* of them about as well as that segment's own superquadric does. A fit's error on a segment is
the ``QUANTILE`` (90 %) of its points' distances to the surface, in units of the sensor noise sigma;
a segment's own error is never credited with less than a perfect fit's (1.645 sigma), since a fit to
few points follows their noise. The union "explains" a pair when its error exceeds the own error by
at most ``TOLERANCE`` sigmas on both segments. Testing each side separately matters: a small part (a
head, a handle) is a minority of the union's points, and the union's overall error would hide it;
the tail quantile sees a part that the superquadric misses over a fraction of its points.

Used by the "convex" segmentation (see :mod:`planner.perception.segmentation`): to merge
neighbouring segments (:func:`merge_geons`), to accept a weak cross-section step as a cut
(:func:`union_excess`), to move the border between segments to the nearer superquadric
(:func:`refine_boundaries`), and to give the largest segment the wall its neighbours took
(:func:`absorb_walls`). Fits use small random subsamples (``FIT_POINTS``) with a short LM
schedule; errors are measured on up to ``EVAL_POINTS`` points of each segment. When one segment has
under ``MINORITY`` of a union's points, the union is modelled by the majority's own fit (no new fit).
"""

from __future__ import annotations

import numpy as np
from scipy.special import ndtri  # the normal quantile (scipy.stats costs 0.75 s to import)

from planner.perception.convexity import _adjacent_pairs, _merged_pairs
from planner.perception.fitting import FitOptions, _fit_many, fit_superquadric_result
from planner.perception.superquadric import Superquadric, surface_distance

__all__ = [
    "merge_geons",
    "union_excess",
    "quick_fit",
    "absorb_walls",
    "refine_boundaries",
    "MINORITY",
    "FIT_POINTS",
    "EVAL_POINTS",
    "TOLERANCE",
]

#: A segment with less than this share of a union's points does not move the union's fit (the
#: robust fit takes it for outliers): the union is modelled by the other segment's fit, unfitted.
MINORITY = 0.2
#: Quantile of a segment's point-to-surface distances that measures a fit: the tail, where a part
#: that a superquadric misses shows first.
QUANTILE = 0.9
#: ... which, for a perfect fit under Gaussian noise, is this many sigmas (1.645 for the 90 % quantile);
#: a segment's own fit is never credited with less (a fit to few points follows their noise).
_PERFECT = float(ndtri(0.5 + QUANTILE / 2))
#: Points a superquadric is fitted to (random subsample).
FIT_POINTS = 150
#: Points of a segment its fit errors are measured on (random subsample).
EVAL_POINTS = 300
#: A union explains a segment "about as well" when its error exceeds the segment's own by at most
#: this many noise sigmas.
TOLERANCE = 0.5
#: Short LM schedule: a ranking fit, not the final one.
_FIT_OPTIONS = FitOptions(
    subsample=100,
    search_iterations=6,
    refine_iterations=3,
    euclidean_iterations=1,
    noise_bias=False,
    trim_unseen=False,
    max_points=FIT_POINTS,
)


class _Fits:
    """Cache of superquadric fits and evaluation subsets, keyed by the set of segment labels fitted."""

    def __init__(self, points: np.ndarray, labels: np.ndarray, gen: np.random.Generator) -> None:
        self.points = points
        self.labels = labels
        self.gen = gen
        self.sq: dict[frozenset, Superquadric | None] = {}
        self.eval: dict[int, np.ndarray] = {}
        self.errors: dict[tuple[frozenset, int], float] = {}  # a group's fit is never refitted
        self.own: dict[int, np.ndarray] = {}  # distances (metres) of a segment's points to its own fit

    def members(self, group: frozenset) -> np.ndarray:
        return np.flatnonzero(np.isin(self.labels, list(group)))

    def _subsample(self, group: frozenset) -> np.ndarray:
        idx = self.members(group)
        if len(idx) > FIT_POINTS:
            idx = self.gen.choice(idx, FIT_POINTS, replace=False)
        return self.points[idx]

    def fit(self, group: frozenset) -> Superquadric | None:
        """:func:`quick_fit` of the group's points (the same draw as :meth:`_subsample`); None (no
        merge on this evidence) where the points are too few or degenerate."""
        if group not in self.sq:
            self.sq[group] = quick_fit(self.points[self.members(group)], self.gen)
        return self.sq[group]

    def fit_many(self, groups: list[frozenset], evals: list[int | None] | None = None) -> None:
        """Fit the groups not yet fitted side by side (:func:`fitting._fit_many`), with the same results
        and random draws as :meth:`fit` of each in turn; ``evals``: the segment whose evaluation subset
        :meth:`error` would draw before each group's fit (None: none).

        The draws are the same because a ranking fit of at most ``FIT_POINTS`` points draws nothing of
        its own (``FIT_POINTS`` is at most 1.5 times its ``subsample`` and its ``max_points``; a test
        holds this): all the draws are the groups' subsamples, here drawn first, in turn."""
        todo, clouds = [], []
        for j, group in enumerate(groups):
            if evals is not None and evals[j] is not None:
                self._evaluation(evals[j])
            if group not in self.sq and group not in todo:
                todo.append(group)
                clouds.append(self._subsample(group))
        try:
            fitted = _fit_many(clouds, rng=self.gen, options=_FIT_OPTIONS)
        except ValueError:  # one cloud's fit failed: each alone, as :meth:`fit` would (they draw nothing)
            fitted = []
            for cloud in clouds:
                try:
                    fitted.append(fit_superquadric_result(cloud, rng=self.gen, options=_FIT_OPTIONS))
                except ValueError:
                    fitted.append(None)
        for group, res in zip(todo, fitted, strict=True):
            self.sq[group] = None if res is None else res.superquadric

    def _evaluation(self, seg: int) -> np.ndarray:
        if seg not in self.eval:
            idx = np.flatnonzero(self.labels == seg)
            if len(idx) > EVAL_POINTS:
                idx = self.gen.choice(idx, EVAL_POINTS, replace=False)
            self.eval[seg] = self.points[idx]
        return self.eval[seg]

    def error(self, group: frozenset, seg: int) -> float:
        """``QUANTILE`` of the distances (metres) of segment ``seg``'s points to the fit of ``group``."""
        if (group, seg) in self.errors:
            return self.errors[group, seg]
        self._evaluation(seg)
        sq = self.fit(group)
        if sq is None:
            error = np.inf
        else:
            d = np.abs(surface_distance(self.eval[seg], sq, resolution=None, iterations=3))
            error = float(np.quantile(d, QUANTILE))
            if group == frozenset([seg]):
                self.own[seg] = d
        self.errors[group, seg] = error
        return error

    def residual_noise(self) -> float:
        """Noise (metres) read off every segment's own fit: 1.4826 x the median distance of its points to
        it, pooled over the segments (the sigma of Gaussian noise about a fit that is right)."""
        segs = [int(s) for s in np.unique(self.labels)]
        self.fit_many([frozenset([s]) for s in segs], evals=segs)
        for seg in segs:
            self.error(frozenset([seg]), seg)  # measures the segment's points against its fit
        d = list(self.own.values())
        return 1.4826 * float(np.median(np.concatenate(d))) if d else 0.0


def quick_fit(points: np.ndarray, gen: np.random.Generator) -> Superquadric | None:
    """The ranking fit of the tests here (up to ``FIT_POINTS`` random points), or None where it fails."""
    if len(points) > FIT_POINTS:
        points = points[gen.choice(len(points), FIT_POINTS, replace=False)]
    try:
        return fit_superquadric_result(points, rng=gen, options=_FIT_OPTIONS).superquadric
    except ValueError:
        return None


def union_excess(
    points: np.ndarray, labels: np.ndarray, sigma: float, gen: np.random.Generator
) -> tuple[float, float]:
    """How much worse one superquadric explains two segments than a superquadric each, in sigmas.

    Args:
        points: (N, 3) metres.
        labels: (N,) 0 or 1, the segment of every point.
        sigma: sensor noise, metres.
        gen: random generator for the subsamples and fits.

    Returns:
        (max over the two segments of (error of the union's fit - error of the segment's own fit),
        the larger of the two own errors), both in sigmas, errors as in :func:`merge_geons`.
    """
    fits = _Fits(points, np.asarray(labels), gen)
    union = frozenset([0, 1])
    fits.fit_many([frozenset([0]), frozenset([1]), union], evals=[0, 1, None])
    own = [max(fits.error(frozenset([s]), s), _PERFECT * sigma) for s in (0, 1)]
    excess = max(fits.error(union, s) - own[s] for s in (0, 1))
    return excess / sigma, max(own) / sigma


def merge_geons(
    points: np.ndarray,
    labels: np.ndarray,
    adjacent: set[tuple[int, int]],
    sigma: float,
    gen: np.random.Generator,
    *,
    tolerance: float = TOLERANCE,
    fits_out: dict | None = None,
    noise_from_fits: bool = False,
) -> tuple[dict[int, int], list[float]]:
    """Merge neighbouring segments that one superquadric explains as well as two, best pair first.

    Args:
        points: (N, 3) metres, the points of all segments.
        labels: (N,) int segment of every point (>= 0).
        adjacent: pairs (a, b), a < b, of neighbouring segment labels.
        sigma: sensor noise, metres (the tolerance's unit).
        gen: random generator for the subsamples and fits.
        tolerance: largest excess error of the union's fit on either segment, in sigmas.
        fits_out: if given, filled with the superquadric fitted to every final segment (by new label;
            None where the fit failed), for reuse.
        noise_from_fits: use the larger of ``sigma`` and the noise read off the segments' own fits
            (``_Fits.residual_noise``): a cloud's local-plane estimate is low where the points are
            dense along strokes and sparse between them (in-hand exploration), which makes every
            union look worse than it is.

    A segment's error is measured against its own fit, and never credited with less than a perfect
    fit's (``_PERFECT`` sigmas). A minority segment (see ``MINORITY``) is modelled by the majority's
    fit, and is not credited with less than that fit's error on the majority's own points either: a
    fragment's own fit, to a few hundred points, follows their noise, and the fragments of a box or a
    sphere left by in-hand strokes looked like geons of their own though the box's fit explained them
    as well as it explained the box.

    Returns:
        (the new label of every old one, a merged segment taking the smaller label; the excess, in
        sigmas, of every pair merged, in order).
    """
    labels = np.asarray(labels).copy()
    groups = {int(s): frozenset([int(s)]) for s in np.unique(labels)}
    fits = _Fits(points, labels, gen)
    if noise_from_fits:
        sigma = max(sigma, fits.residual_noise())
    adjacent = {(min(a, b), max(a, b)) for a, b in adjacent if a != b}
    done = []
    while adjacent:
        if noise_from_fits:  # every segment is measured and fitted: a round's new unions are its only draws
            fits.fit_many([u for u in _unions(fits, groups, adjacent) if u not in fits.sq])
        # the first pair of the least excess
        excess, a, b = min((_excess(fits, groups[a], groups[b], sigma), a, b) for a, b in sorted(adjacent))
        if excess > tolerance * sigma:
            break
        done.append(round(float(excess / sigma), 3))
        groups[a] = groups[a] | groups.pop(b)
        adjacent = _merged_pairs(adjacent, a, b)
    if fits_out is not None:
        fits_out.update({g: fits.fit(members) for g, members in groups.items()})
    return {s: g for g, members in groups.items() for s in members}, done


def _unions(fits: _Fits, groups: dict, adjacent: set) -> list[frozenset]:
    """The unions of the neighbouring groups that :func:`_excess` fits (a minority's is not)."""
    pairs = [(groups[a], groups[b]) for a, b in sorted(adjacent)]
    return [a | b for a, b in pairs if not _minority(fits, a, b)]


def _excess(fits: _Fits, a: frozenset, b: frozenset, sigma: float) -> float:
    """The larger excess (metres) of the union's fit error over a segment's own, over the segments of
    groups a and b (own errors floored as :func:`merge_geons` says)."""
    union = a | b
    floor = _PERFECT * sigma
    if _minority(fits, a, b):  # a fragment the majority's fit explains as well as the majority itself
        major = a if len(fits.members(a)) >= len(fits.members(b)) else b
        if union not in fits.sq:
            fits.sq[union] = fits.fit(major)  # the majority's fit
        floor = max(floor, max(fits.error(union, s) for s in major))
    return max(max(fits.error(union, s) - max(fits.error(g, s), floor) for s in g) for g in (a, b))


def _minority(fits: _Fits, a: frozenset, b: frozenset) -> bool:
    """Whether one of two groups has under ``MINORITY`` of their union's points."""
    na, nb = len(fits.members(a)), len(fits.members(b))
    return min(na, nb) < MINORITY * (na + nb)


def refine_boundaries(
    reps: np.ndarray,
    labels: np.ndarray,
    neighbours: np.ndarray,
    sigma: float,
    gen: np.random.Generator,
    *,
    margin: float = 1.0,
    rounds: int = 2,
    fitted: dict | None = None,
) -> tuple[np.ndarray, int]:
    """Give boundary representatives to the neighbouring segment whose superquadric passes nearer.

    One superquadric is fitted per segment; a representative with a neighbour in another segment moves
    to the segment (among its own and its neighbours') whose superquadric surface is nearest, if nearer
    than its own segment's by more than ``margin`` sigmas. Repeated ``rounds`` times with the same fits
    (the border moves by about one representative per round).

    Args:
        reps: (R, 3) surface representatives, metres.
        labels: (R,) int segment of every representative (>= 0).
        neighbours: (R, k) indices of each representative's nearest representatives.
        sigma: noise, metres.
        gen: random generator for the fits' subsamples.
        margin: required improvement, in sigmas.
        rounds: passes over the border.
        fitted: if given, the fits already made of some segments (by label), reused instead of refitted,
            and filled with the superquadric of every segment (fitted before the border moved).

    Returns:
        (new labels, number of moves).
    """
    labels = np.asarray(labels).copy()
    ids = np.unique(labels)
    if len(ids) < 2:
        return labels, 0
    fitted = {} if fitted is None else fitted
    fits = _Fits(reps, labels, gen)
    fits.fit_many([frozenset([int(s)]) for s in ids if int(s) not in fitted])
    sqs = [fitted[int(s)] if int(s) in fitted else fits.fit(frozenset([int(s)])) for s in ids]
    fitted.update(zip(ids.tolist(), sqs, strict=True))
    lut = np.full(int(ids.max()) + 1, -1, dtype=np.int64)
    lut[ids] = np.arange(len(ids))
    dist = np.full((len(reps), len(ids)), np.nan)  # distance of a representative to each segment's fit
    moved = 0
    for _ in range(rounds):
        nb = lut[labels[neighbours]]  # (R, k) segment index of every neighbour
        own = lut[labels]
        border = np.flatnonzero(np.any(nb != own[:, None], axis=1))
        if len(border) == 0:
            break
        _measure(dist, reps, border, sqs)
        best, move = _nearer(dist[border], nb[border], own[border], margin * sigma)
        if not move.any():
            break
        labels[border[move]] = ids[best[move]]
        moved += int(move.sum())
    return labels, moved


def _measure(dist: np.ndarray, reps: np.ndarray, rows: np.ndarray, sqs: list) -> None:
    """Fill in the distances (R, S) of the representatives ``rows`` to every segment's fit ``sqs``
    (inf where a fit failed) where not measured yet (NaN)."""
    for j, sq in enumerate(sqs):
        todo = rows[np.isnan(dist[rows, j])]
        if len(todo):
            dist[todo, j] = (
                np.inf
                if sq is None
                else np.abs(surface_distance(reps[todo], sq, resolution=None, iterations=3))
            )


def _nearer(dist: np.ndarray, nb: np.ndarray, own: np.ndarray, slack: float) -> tuple[np.ndarray, np.ndarray]:
    """For border representatives with distances (B, S) to the segments' fits, neighbours' segments
    (B, k) and own segments (B,): the nearest of the neighbours' segments (B,), and whether it is
    nearer than the own one by more than ``slack`` metres (B,)."""
    present = np.zeros(dist.shape, dtype=bool)
    present[np.repeat(np.arange(len(nb)), nb.shape[1]), nb.ravel()] = True
    d = np.where(present, dist, np.inf)
    best = np.argmin(d, axis=1)
    rows = np.arange(len(nb))
    return best, (best != own) & (d[rows, best] < dist[rows, own] - slack)


#: A neighbour's representative this near the largest segment's fit (sigmas), with its normal within
#: ``_WALL_ANGLE`` (radians) of that surface's, is the largest segment's wall (see :func:`absorb_walls`).
_WALL_DISTANCE = 1.5
_WALL_ANGLE = np.radians(25.0)


def absorb_walls(surface, labels: np.ndarray, fitted: dict, sigma: float) -> tuple[np.ndarray, int]:
    """Give the largest segment the representatives of its neighbours that lie on its superquadric
    (``surface``: the segmentation's representatives, ``convexity._Surface``; segmentation step 8).

    The wall between a handle's roots often goes with the handle: its hull-based absorption
    (``convexity._absorb``) misses it, since the body's hull, built without the wall, falls short of it,
    and the handle's own fit then spans the D that handle and wall make (a slab, not a bent tube), so
    the border refinement keeps it there too. A representative of a neighbouring segment within
    ``_WALL_DISTANCE`` sigmas of the largest segment's fit (``fitted``, by label), whose normal is
    within ``_WALL_ANGLE`` of that surface's, is wall; at most half of a segment moves, as in
    :func:`convexity._absorb`. Returns the new labels (R,) and the number moved.
    """
    labels = labels.copy()
    ids, counts = np.unique(labels, return_counts=True)
    big = int(ids[np.argmax(counts)])
    sq = fitted.get(big)
    if len(ids) < 2 or sq is None:
        return labels, 0
    adjacent = _adjacent_pairs(labels, surface.neighbours)
    moved = 0
    for small in (int(i) for i in ids if i != big):
        if (min(small, big), max(small, big)) not in adjacent:
            continue
        idx = np.flatnonzero(labels == small)
        x = surface.reps[idx]
        near = np.abs(surface_distance(x, sq, resolution=None, iterations=3)) < _WALL_DISTANCE * sigma
        along = np.abs(np.sum(sq.normals(x) * surface.normals[idx], axis=1)) > np.cos(_WALL_ANGLE)
        wall = near & along
        if 0 < wall.sum() < 0.5 * len(idx):
            labels[idx[wall]] = big
            moved += int(wall.sum())
    return labels, moved
