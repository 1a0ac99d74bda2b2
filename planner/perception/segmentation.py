"""Segmentation of a point cloud into at most ``k_max`` parts (§3.2).

Two modes:

* ``"gmm"`` — the paper's: a full-covariance Gaussian mixture by EM on the xyz coordinates for
  K = 1..k_max, K chosen by the MDL code length (:func:`mdl_score`); isolated points and points no
  component explains are outliers (-1). A Gaussian models a volume, so this mode halves big bodies
  rather than isolating a handle.
* ``"convex"`` (default) — parts as near-convex pieces meeting at concavities (the minima rule) or at
  steps of the cross-section:

  1. surface: about 800 voxel centroids projected on their local planes (normals); the noise is
     estimated from the points' spread about those planes, and every threshold is in units of it;
  2. over-segmentation of the centroids by k-means (``k0`` pieces);
  3. greedy merging of adjacent pieces, cheapest first, while the union stays as convex as its
     pieces: the cost is the share of their surface that the union's hull (a k-DOP) buries deeper
     than their own hulls do by more than ``_DEEP`` sigmas (the wall behind a handle is buried);
  4. re-cutting of every segment but the largest and merging again, then absorption of a smaller
     segment's representatives that lie on a larger one's hull;
  5. ``geon_merge``: neighbours that one superquadric explains about as well as two are merged
     (:mod:`planner.perception.geon_selection`);
  6. while fewer than ``k_max`` segments: a cut across a segment's main axis where a cross-section
     profile steps (:mod:`planner.perception.profiles`; a weak step only if ``geon_split`` finds one
     superquadric does not explain both sides);
  7. ``junctions``: a waist between two segments stacked on one axis (a bottle's neck) is re-cut;
  8. ``geon_refine``: border representatives move to the neighbour whose superquadric passes nearer,
     and those of the largest segment's neighbours that lie on its superquadric go to it;
  9. ``support_split``: while fewer than ``k_max`` segments, a segment whose superquadric leaves most
     of its surface far from every point (thin walls meeting at angles: a pair of glasses) is cut
     into pieces each supported (:mod:`planner.perception.support`).

  Labels are given to the centroids and passed to their points.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from planner.errors import InputError
from planner.perception.convexity import (
    _absorb,
    _adjacent_pairs,
    _compact,
    _kmeans,
    _merge_convex,
    _Pieces,
    _Surface,
    _surface,
)
from planner.perception.geon_selection import (
    TOLERANCE,
    absorb_walls,
    merge_geons,
    refine_boundaries,
    union_excess,
)
from planner.perception.gmm import mdl_score, segment_gmm
from planner.perception.junctions import waist_cuts
from planner.perception.points import as_points
from planner.perception.profiles import STEP_PROPOSE, best_step
from planner.perception.support import split_unsupported
from planner.seeding import generator

__all__ = ["Segmentation", "SegmentationOptions", "segment", "mdl_score", "MODES", "DEFAULT_MODE"]

MODES = ("convex", "gmm")
DEFAULT_MODE = "convex"


@dataclass(frozen=True)
class Segmentation:
    """Result of :func:`segment`.

    Attributes:
        labels: (N,) int64, segment of every input point in [0, k), -1 for outliers.
        k: number of segments (labels 0..k-1 all occur).
        mode: segmentation mode used.
        scores: diagnostics. ``"gmm"``: ``{"mdl": {K: code length in nats}}``. ``"convex"``: the cost
            of every merge (``merge_costs``, then ``refine_costs`` per re-cutting round), the score of
            every step cut made (``steps``), the two step scores of every waist cut (``junctions``),
            the noise used (``noise_m``, metres) and ``k0``; the
            superquadric tests (see :mod:`planner.perception.geon_selection`): ``geon_splits`` (excess,
            own error) of every step tested, ``geon_merges`` (excess) of every merge,
            ``border_moves`` (representatives moved) and ``wall_moves`` (representatives given to the
            largest segment as its wall); ``unsupported``: (segment, unsupported share, the cut's
            pieces' shares or None) of every unsupported segment found.
        superquadrics: ``"convex"``: the quick fit (a :class:`Superquadric`, or None) of every
            segment by label, a start for a final fit (``perceive`` reads it); ``"gmm"``: None.
    """

    labels: np.ndarray
    k: int
    mode: str
    scores: dict = field(default_factory=dict)
    superquadrics: list | None = None


def segment(
    points,
    *,
    k_max: int = 3,
    mode: str = DEFAULT_MODE,
    rng: np.random.Generator | int | None = None,
    sigma: float | None = None,
    **options,
) -> Segmentation:
    """Split a point cloud into at most ``k_max`` parts.

    Args:
        points: (N, 3) float, metres.
        k_max: most segments returned (>= 1).
        mode: ``"convex"`` (default, see module docstring) or ``"gmm"`` (the paper's).
        rng: seed or generator (EM restarts, k-means seeding; None: seed 0, :mod:`planner.seeding`).
            Same seed, same labels.
        sigma: sensor noise standard deviation, metres, for the convex mode's thresholds (and its
            smallest voxel); ``None`` (default) estimates it from the cloud (robust spread of the points
            about local planes), which keeps the mode scale-free.
        **options: the mode's fields of :class:`SegmentationOptions` by name (``n_init``,
            ``max_fit_points`` for gmm; ``k0``, ``steps``, ``junctions``, ``geon_merge``, ``geon_split``,
            ``geon_refine``, ``support_split`` for convex), or ``options=SegmentationOptions(...)``.

    Raises:
        PointCloudError, UnitsError: unusable cloud.
        InputError: bad ``k_max``, ``mode``, ``sigma`` or an unknown option.
    """
    return _segment(as_points(points), k_max=k_max, mode=mode, rng=rng, sigma=sigma, **options)


def _segment(
    pts: np.ndarray,
    *,
    k_max: int,
    mode: str,
    rng: np.random.Generator | int | None,
    sigma: float | None,
    **options,
) -> Segmentation:
    """:func:`segment` of points (N, 3) that ``as_points`` has already accepted (``perceive`` has)."""
    if not isinstance(k_max, (int, np.integer)) or k_max < 1:
        raise InputError(f"k_max must be an integer >= 1; got {k_max!r}")
    if mode not in MODES:
        raise InputError(f"unknown segmentation mode {mode!r}; accepted: {', '.join(MODES)}")
    if sigma is not None and not (np.isfinite(sigma) and sigma > 0):
        raise InputError(f"sigma must be a positive noise level in metres; got {sigma!r}")
    gen = generator(rng)
    o = _segmentation_options(options, mode)
    if mode == "gmm":
        labels, k, scores = segment_gmm(pts, int(k_max), gen, o.n_init, o.max_fit_points)
        return Segmentation(labels=labels, k=k, mode="gmm", scores=scores)
    return _segment_convex(pts, int(k_max), gen, None if sigma is None else float(sigma), o)


@dataclass(frozen=True)
class SegmentationOptions:
    """The options of :func:`segment`, stated once (``segment(..., **options)`` takes them by name).

    Attributes:
        n_init: ``"gmm"``: EM restarts per K.
        max_fit_points: ``"gmm"``: EM on a seeded subsample of this many points.
        k0: ``"convex"``: over-segments.
        steps: ``"convex"``: apply the cross-section step cue.
        junctions: ``"convex"``: re-cut stacked neighbours at a waist.
        geon_merge, geon_split, geon_refine: ``"convex"``: the superquadric tests.
        support_split: ``"convex"``: cut segments whose superquadric is unsupported.

    Raises:
        InputError: a count below its least (``n_init`` 1, ``max_fit_points`` 10, ``k0`` 1) or a switch
            that is not True or False.
    """

    n_init: int = 3
    max_fit_points: int = 2000
    k0: int = 18
    steps: bool = True
    junctions: bool = True
    geon_merge: bool = True
    geon_split: bool = True
    geon_refine: bool = True
    support_split: bool = True

    def __post_init__(self) -> None:
        for name in ("steps", "junctions", "geon_merge", "geon_split", "geon_refine", "support_split"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise InputError(f"option {name} must be True or False; got {getattr(self, name)!r}")
        for name, low in (("n_init", 1), ("max_fit_points", 10), ("k0", 1)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
                raise InputError(f"option {name} must be an integer >= {low}; got {value!r}")


#: The options each mode reads.
_MODE_OPTIONS = {
    "gmm": {"n_init", "max_fit_points"},
    "convex": {"k0", "steps", "junctions", "geon_merge", "geon_split", "geon_refine", "support_split"},
}


def _segmentation_options(options: dict, mode: str) -> SegmentationOptions:
    """``options`` by name (or ``options=SegmentationOptions(...)``) for ``mode``: an option of the other
    mode, or an unknown one, is refused (InputError) rather than silently ignored."""
    given = dict(options)
    whole = given.pop("options", None)
    allowed = _MODE_OPTIONS[mode]
    unknown = set(given) - allowed
    if unknown:
        raise InputError(
            f"unknown option(s) {sorted(unknown)} for mode {mode!r}; accepted: {sorted(allowed)}"
        )
    if whole is not None and not isinstance(whole, SegmentationOptions):
        raise InputError(f"options must be a SegmentationOptions; got {type(whole).__name__}")
    base = SegmentationOptions() if whole is None else whole
    default = SegmentationOptions()
    foreign = sorted(
        name
        for other, names in _MODE_OPTIONS.items()
        if other != mode
        for name in names
        if getattr(base, name) != getattr(default, name)
    )
    if foreign:
        raise InputError(f"option(s) {foreign} do not apply to mode {mode!r}; it reads {sorted(allowed)}")
    return replace(base, **given) if given else base


# ------------------------------------------------------------------------------------------- convex
#: A representative buried this many sigma deeper in a union's hull than in its piece's counts as concave.
_DEEP = 2.5
#: A cross-section step scored up to this (see ``best_step``; > 1 is a step) is cut only if the
#: superquadric test confirms it: in-hand strokes give single boxes, cylinders and spheres steps scored
#: up to ~1.4 (their uneven density shifts the profile's medians), as strong as real caps' (1.1-1.7).
_STEP_CONFIRM = 1.5
#: Pieces with fewer than this fraction of the representatives are fragments: they always merge.
_MIN_PIECE = 0.01
#: Representatives of a smaller segment within this many sigma of a larger one's k-DOP join it.
_ABSORB = 1.0
#: Representatives per finer piece when a segment is re-cut (see ``_refine``).
_REFINE_SIZE = 20
#: A junction re-cut at a waist keeps at least this share of either segment's representatives on its side.
_JUNCTION_KEEP = 0.5


def _split_steps(
    pts: np.ndarray,
    surface: _Surface,
    labels: np.ndarray,
    k_max: int,
    sigma: float,
    gen: np.random.Generator | None = None,
) -> tuple[np.ndarray, list, list]:
    """Cut segments at cross-section steps (strongest first) while fewer than k_max segments.

    The profile is read from the input points (N, 3) of each segment (with their representative's
    normal), which are several times denser than the representatives; the cut is applied to the
    representatives (R,) ``labels``. With a generator (``geon_split``), a step scored up to
    ``_STEP_CONFIRM`` is cut only if one superquadric does not explain both sides while one each
    does (:func:`union_excess`, in units of ``sigma``); a segment whose step fails keeps it uncut.
    (In the geon merge's larger noise unit the test grew lenient where neither side fits well: an
    in-hand ladle stayed whole; on 90 in-hand clouds of the multi-part objects, 4 collapsed against
    2 in this unit.)
    """
    labels = labels.copy()
    kept = surface.inv >= 0
    p_pts, p_rep = pts[kept], surface.inv[kept]
    found, tested = [], []
    steps_of = {}  # the best step of every segment not cut since it was found
    while len(np.unique(labels)) < k_max:
        # A weak step is a candidate only in a segmentation that is still one segment (see docstring).
        weak = gen is not None and len(np.unique(labels)) == 1
        best = (STEP_PROPOSE if weak else 1.0, None, None)
        point_labels = labels[p_rep]
        for seg in np.unique(labels):
            if seg not in steps_of:
                sel = point_labels == seg
                steps_of[seg] = best_step(p_pts[sel], surface.normals[p_rep[sel]], sigma)
            step, plane = steps_of[seg]
            if step > best[0]:
                best = (step, seg, plane)
        step, seg, plane = best
        if seg is None:
            break
        c, axis, t_cut, _ = plane
        idx = np.flatnonzero(labels == seg)
        if step <= _STEP_CONFIRM and gen is not None:  # cut only where two superquadrics explain the
            sel = point_labels == seg  # sides and one does not
            side = ((p_pts[sel] - c) @ axis >= t_cut).astype(np.int64)
            excess = -np.inf
            if min(side.sum(), len(side) - side.sum()) >= 20:
                excess, own = union_excess(p_pts[sel], side, sigma, gen)
                tested.append((round(excess, 2), round(own, 2)))
            if excess <= TOLERANCE:  # this segment keeps its step uncut until it changes
                steps_of[seg] = (0.0, None)
                continue
        labels[idx[(surface.reps[idx] - c) @ axis >= t_cut]] = labels.max() + 1
        del steps_of[seg]
        found.append(round(float(step), 2))
    return labels, found, tested


def _recut_junctions(
    pts: np.ndarray, surface: _Surface, labels: np.ndarray, k_max: int, sigma: float
) -> tuple[np.ndarray, list]:
    """Re-cut stacked neighbours where their profile has a waist (a neck split between its neighbours).

    See :func:`planner.perception.junctions.waist_cuts`. While fewer than ``k_max`` segments, the two
    segments' representatives below the waist go to the first, those above it to the second, and the
    waist becomes a segment of its own. Otherwise the waist goes to the segment most of it comes from
    (a ring of shoulder and lower neck, the upper neck being with the cap), whose remnant beyond the
    waist (the shoulder's top) goes to that segment's other neighbour (the body), if it has one. The
    profile is read from the input points (N, 3); the cuts are applied to the representatives (R,)
    ``labels``.

    Returns:
        (new labels, the step scores of the two cuts of every waist cut).
    """
    labels = labels.copy()
    kept = surface.inv >= 0
    p_pts, p_rep = pts[kept], surface.inv[kept]
    found = []
    for a, b in sorted(_adjacent_pairs(labels, surface.neighbours)):
        if (a, b) not in _adjacent_pairs(labels, surface.neighbours):  # an earlier cut parted them
            continue
        present = np.unique(labels)
        point_labels = labels[p_rep]
        sel = (point_labels == a) | (point_labels == b)
        free = len(present) < k_max
        ctx = None
        if not free:  # the points of the other segments: a waist may reach the next junction
            other = ~sel
            ctx = (p_pts[other], surface.normals[p_rep[other]])
        cuts = waist_cuts(p_pts[sel], surface.normals[p_rep[sel]], point_labels[sel] == b, sigma, ctx)
        if cuts is None:
            continue
        idx = np.flatnonzero((labels == a) | (labels == b))
        t = (surface.reps[idx] - cuts.centre) @ cuts.axis
        side = np.where(t < cuts.cuts[0], 0, np.where(t < cuts.cuts[1], 1, 2))  # before, in, after the waist
        new = _waist_labels(labels, idx, side, a, b, surface.neighbours, free=free)
        if new is None:
            continue
        labels[idx] = new
        found.append(cuts.scores)
    return labels, found


def _waist_labels(
    labels: np.ndarray,
    idx: np.ndarray,
    side: np.ndarray,
    a: int,
    b: int,
    neighbours: np.ndarray,
    free: bool,
) -> np.ndarray | None:
    """New labels of the representatives ``idx`` of segments a (first) and b, by their ``side`` of a waist
    (0 before, 1 in, 2 after), or None if the cut would not re-cut this junction (see _recut_junctions)."""
    own = labels[idx]
    if free:
        new = np.choose(side, [a, int(labels.max()) + 1, b])
    else:
        host = a if np.sum((side == 1) & (own == a)) >= np.sum((side == 1) & (own == b)) else b
        remnant = side == (0 if host == a else 2)
        new = np.where(side == 1, host, np.where(side == 0, a, b))
        if remnant.any():
            around = labels[neighbours[idx[remnant]]].ravel()
            around = around[(around != a) & (around != b)]
            if len(around) == 0:
                return None  # the remnant has nowhere to go
            new[remnant] = np.bincount(around).argmax()
    for seg in (a, b):  # each keeps most of its own, so that this junction, not a part beyond it, is re-cut
        if np.mean(new[own == seg] == seg) < _JUNCTION_KEEP:
            return None
    if min(np.count_nonzero(new == v) for v in np.unique(new)) < 5:
        return None
    return new


def _merge_geons(
    pts: np.ndarray,
    surface: _Surface,
    labels: np.ndarray,
    sigma: float,
    gen: np.random.Generator,
    fits_out: dict | None = None,
) -> tuple[np.ndarray, list[float]]:
    """Merge neighbouring segments of the representatives (R,) ``labels`` that one superquadric explains
    (see :mod:`planner.perception.geon_selection`), testing on the input points (N, 3), with the noise
    read off the segments' own fits where that is larger than ``sigma`` (in-hand strokes make the
    surface estimate low)."""
    if len(np.unique(labels)) < 2:
        return labels, []
    adjacent = _adjacent_pairs(labels, surface.neighbours)
    kept = surface.inv >= 0
    mapping, excess = merge_geons(
        pts[kept],
        labels[surface.inv[kept]],
        adjacent,
        sigma,
        gen,
        fits_out=fits_out,
        noise_from_fits=True,
    )
    lut = np.arange(int(labels.max()) + 1)
    for old, new in mapping.items():
        lut[old] = new
    return lut[labels], excess


def _refine(pieces: _Pieces, k_max: int, min_size: int) -> tuple[_Pieces, list[float]]:
    """Split every segment but the largest into a few finer pieces and merge again.

    An over-segment that straddles a junction (the wall under a handle's roots with the roots) can
    join neither side convexly and so survives the first merging as a segment of its own; cut finer,
    its wall pieces join the wall and its root pieces the handle.
    """
    labels = pieces.labels()
    ids, counts = np.unique(labels, return_counts=True)
    if len(ids) < 2:
        return pieces, []
    nxt = int(labels.max()) + 1
    for seg in ids[np.argsort(-counts, kind="stable")][1:]:
        idx = np.flatnonzero(labels == seg)
        m = int(np.clip(len(idx) // _REFINE_SIZE, 2, 6))
        if len(idx) < 4 * m:
            continue
        labels[idx] = nxt + _kmeans(pieces.surface.reps[idx], m, pieces.gen)
        nxt += m
    finer = _Pieces(pieces.surface, labels, pieces.deep, pieces.gen)
    return finer, _merge_convex(finer, k_max, min_size)


def _segment_convex(
    pts: np.ndarray, k_max: int, gen: np.random.Generator, sigma: float | None, o: SegmentationOptions
) -> Segmentation:
    """The convex mode (module docstring): steps 1-4 (:func:`_convex_pieces`), then the superquadric
    tests and the profile cues the options switch on (:func:`_geon_steps`)."""
    surface = _surface(pts, sigma, gen)
    sigma = surface.noise if sigma is None else sigma
    rep_labels, scores = _convex_pieces(surface, k_max, sigma, gen, o.k0)
    rep_labels, fitted = _geon_steps(pts, surface, rep_labels, k_max, sigma, gen, o, scores)
    labels = np.where(surface.inv >= 0, rep_labels[np.maximum(surface.inv, 0)], -1)
    compact, k = _compact(labels)
    # the superquadric fitted to each final segment, where one was (for reuse as a fit's start)
    superquadrics = [None] * k
    for c, sq in fitted.items():
        idx = np.flatnonzero(labels == c)
        if len(idx) and np.count_nonzero(rep_labels == c) > 0:
            superquadrics[int(compact[idx[0]])] = sq
    scores.update(noise_m=sigma, k0=o.k0)
    return Segmentation(labels=compact, k=k, mode="convex", scores=scores, superquadrics=superquadrics)


def _convex_pieces(surface, k_max: int, sigma: float, gen: np.random.Generator, k0: int):
    """Steps 2-4: k-means over-segmentation of the representatives, convex merging, re-cutting and
    merging again, absorption. Returns the representatives' labels and the merges' costs."""
    pieces = _Pieces(surface, _kmeans(surface.reps, k0, gen), _DEEP * sigma, gen)
    min_size = max(5, int(_MIN_PIECE * len(surface.reps)))
    merges = _merge_convex(pieces, k_max, min_size)
    pieces, refined = _refine(pieces, k_max, min_size)
    rep_labels = _absorb(surface, pieces.labels(), _ABSORB * sigma)
    return rep_labels, {"merge_costs": merges, "refine_costs": [refined]}


def _geon_steps(pts, surface, rep_labels, k_max, sigma, gen, o: SegmentationOptions, scores: dict):
    """Steps 5-8 as ``o`` switches them on; their diagnostics go into ``scores``. Returns the
    representatives' labels and the superquadric fitted to each segment that kept its points since."""
    geons, fitted = [], {}
    if o.geon_merge:
        rep_labels, geons = _merge_geons(pts, surface, rep_labels, sigma, gen, fits_out=fitted)
    found, tested = [], []
    before = rep_labels.copy()
    if o.steps:
        rep_labels, found, tested = _split_steps(
            pts, surface, rep_labels, k_max, sigma, gen if o.geon_split else None
        )
    recut = []
    if o.junctions:
        rep_labels, recut = _recut_junctions(pts, surface, rep_labels, k_max, sigma)
    if o.steps or o.junctions:  # a segment that lost or gained a point is refitted
        moved = before != rep_labels
        changed = set(np.unique(np.concatenate([before[moved], rep_labels[moved]])).tolist())
        fitted = {c: sq for c, sq in fitted.items() if c not in changed}
    moves = walls = 0
    if o.geon_refine:
        rep_labels, moves = refine_boundaries(
            surface.reps, rep_labels, surface.neighbours, sigma, gen, fitted=fitted
        )
        rep_labels, walls = absorb_walls(surface, rep_labels, fitted, sigma)
    unsupported = []
    if o.support_split:
        before = rep_labels.copy()
        rep_labels, unsupported = split_unsupported(pts, surface, rep_labels, k_max, fitted, gen)
        cut = {int(s) for s in np.unique(before[before != rep_labels])}
        fitted = {c: sq for c, sq in fitted.items() if c not in cut}
    scores.update(
        unsupported=unsupported,
        steps=found,
        junctions=recut,
        border_moves=moves,
        wall_moves=walls,
        geon_splits=tested,
        geon_merges=geons,
    )
    return rep_labels, fitted
