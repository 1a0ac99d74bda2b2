"""``perceive``: from a noisy point cloud to an object model of parts, superquadrics and primitives."""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from functools import partial

import numpy as np

from planner.perception.convexity import _compact, _surface
from planner.perception.evidence import Evidence, hold_to_evidence
from planner.perception.fitting import _fit_many
from planner.perception.model import ObjectModel, Part
from planner.perception.occupancy import OccupancyGrid
from planner.perception.points import as_points
from planner.perception.primitives import classify_primitive, describe_parts
from planner.perception.segmentation import DEFAULT_MODE, _segment
from planner.perception.superquadric import median_distance
from planner.perception.support import supported_cut
from planner.seeding import generator, own_generator

__all__ = ["perceive", "PerceiveOptions", "part_deformation", "MIN_POINTS", "MIN_PART_POINTS"]

#: Fewest distinct points ``perceive`` accepts.
MIN_POINTS = 30
#: A segment with fewer points than this is folded into its nearest neighbour before fitting.
MIN_PART_POINTS = 12


#: A fitted semi-axis may reach this far past the part's farthest point along it (m): noise and the
#: round shoulders between points.
REACH_MARGIN = 0.004


def _within_reach(sq, points: np.ndarray, cameras: np.ndarray | None = None):
    """The superquadric cut to its points' reach: along each of its axes, where the surface reaches
    more than :data:`REACH_MARGIN` past the part's points on either side, the semi-axis becomes half
    the points' span (plus the margin) and the centre moves to the span's middle. A fit may not claim
    surface past its points (an off-centre box over a handle's points reached 130 mm beyond them).
    With ``cameras`` (K, 3), a side facing away from every camera (its axis within 60 degrees of
    each line of sight) is kept, and only the other side brought in to the points (plus the
    margin): the unseen back lies past the points (a one-view ball 60 mm across, cut to them, ended
    11.5 mm behind its centre, where its back is 30 mm behind), and the refit holds it to what the
    cameras saw empty and to the size term (``evidence.hold_to_evidence``). Undeformed
    superquadrics only: a bend or a taper ties the axes together."""
    if sq.is_deformed:
        return sq
    q = sq.to_canonical(points)
    lo, hi = q.min(axis=0), q.max(axis=0)
    scale = np.asarray(sq.scale, dtype=float)
    over = (scale - hi > REACH_MARGIN) | (-scale - lo < -REACH_MARGIN)
    if not over.any():
        return sq
    rot, centre = np.asarray(sq.rotation, dtype=float), np.asarray(sq.translation, dtype=float)
    back_hi = back_lo = np.zeros(3, dtype=bool)
    if cameras is not None and len(cameras):
        sight = centre - np.asarray(cameras, dtype=float)  # (K, 3) from each camera
        sight /= np.maximum(np.linalg.norm(sight, axis=1, keepdims=True), 1e-12)
        along = sight @ rot  # (K, 3): each axis's + side against each line of sight
        back_hi, back_lo = (along > BACK_COS).all(axis=0), (-along > BACK_COS).all(axis=0)
    # both sides seen: the points' span plus the margin, centred on it; one side unseen: that side
    # kept, the other brought in to the points where the surface reaches past them
    half, mid = np.minimum(scale, 0.5 * (hi - lo) + REACH_MARGIN), 0.5 * (lo + hi)
    top, bottom = np.where(over, mid + half, scale), np.where(over, mid - half, -scale)
    top = np.where(back_hi, scale, np.where(back_lo, np.minimum(scale, hi + REACH_MARGIN), top))
    bottom = np.where(back_lo, -scale, np.where(back_hi, np.maximum(-scale, lo - REACH_MARGIN), bottom))
    new_scale, mid = 0.5 * (top - bottom), 0.5 * (top + bottom)
    return replace(sq, scale=new_scale, translation=centre + rot @ mid)


#: A side of a fit whose axis is within 60 degrees of every camera's line of sight (the cosine) faces
#: away from them all: no camera saw there (:func:`_within_reach`).
BACK_COS = 0.5


#: A shape exponent from which a section is tried round (1 is round, 2 a diamond, whose antipodal
#: pairs close at 45 degrees): a lying flute's in-hand fit came out eps1 = 1.81 where its points fit
#: eps1 = 1 as well, a flat valley of the fit.
ROUND_FROM = 1.5
#: A round section replaces a near-diamond one where the part's points' median distance to the surface
#: grows by at most this factor ...
ROUND_COST = 1.02
#: ... and the surface reaches at most this much (m) farther past the points' box in its own axes (a
#: bunny's body rounded 12.8 mm past its points).
ROUND_REACH = 0.002


def _rounded(sq, points: np.ndarray, evidence: Evidence):
    """``sq`` with each shape exponent of at least :data:`ROUND_FROM` set to 1 (both, else the one or
    the other), the first that explains the points as well (:data:`ROUND_COST`), reaches no farther
    past them (:data:`ROUND_REACH`) and holds to the evidence where ``sq`` did; else ``sq``."""
    near = np.asarray(sq.shape) >= ROUND_FROM
    if not near.any():
        return sq
    trials = [near] + ([np.array([True, False]), np.array([False, True])] if near.all() else [])
    cost, reach = median_distance(points, sq), _reach(points, sq)
    held = evidence.holds(sq)
    for which in trials:
        trial = replace(sq, shape=np.where(which, 1.0, sq.shape))
        if (
            median_distance(points, trial) <= ROUND_COST * cost
            and (_reach(points, trial) <= reach + ROUND_REACH).all()
            and (not held or evidence.holds(trial))
        ):
            return trial
    return sq


def _reach(points: np.ndarray, sq) -> np.ndarray:
    """(6,) how far (m) the surface reaches past the points' box along each of the superquadric's own
    axes, on either side."""
    q = sq.to_canonical(points)
    v = sq._canonical_mesh_vertices(24, 48)
    return np.concatenate([v.max(axis=0) - q.max(axis=0), q.min(axis=0) - v.min(axis=0)])


@dataclass(frozen=True)
class PerceiveOptions:
    """The options of :func:`perceive`, stated once (``perceive(..., **options)`` takes them by name).

    Attributes:
        k_max: most parts to look for (the paper: 3).
        segmentation: segmentation mode (``None`` for the default best mode, ``"gmm"`` for the paper's).
        sigma: sensor noise, metres, for the grid's Gaussian sensor model.
        resolution: grid cell size, metres.
        deform: superquadric deformations to fit on every part ("none", "taper", "bend" or "auto"; see
            ``fit_superquadric_result``). ``None`` (default): "auto" on every part but the largest,
            "none" on the largest, so that handles can come out bent (the paper's bent cylinder)
            while the body's fit stays cheap; a part whose score test warrants a deformation costs
            ~10 ms more.
    """

    k_max: int = 3
    segmentation: str | None = None
    sigma: float = 0.003
    resolution: float = 0.005
    deform: str | None = None


def perceive(
    points,
    *,
    rng: np.random.Generator | int | None = None,
    origins=None,
    support_z: float | None = None,
    options: PerceiveOptions | None = None,
    **overrides,
) -> ObjectModel:
    """Perceive an object: occupancy grid (§3.1), parts (§3.2), a superquadric and primitive per part (§3.3).

    Args:
        points: (N, 3) float, metres, any frame with z up (the part descriptors read heights along z).
        rng: seed or generator for the segmentation restarts and the fits (None: seed 0, the
            package's rule, :mod:`planner.seeding`).
        origins: where the sensor was when it saw the points (a depth camera's centre): (N, 3), one per
            point, or (3,) for all; metres, the frame of ``points``. The space between a sensor and
            each of its points was seen empty, and a fit may not put surface there (see
            :mod:`planner.perception.evidence`). None (laser, in-hand, unknown): no such evidence.
        support_z: height of the table under the object, m, when known (a depth image's plane); by
            default a little below the lowest point. With ``origins``, no fit reaches below it.
        options: a :class:`PerceiveOptions` (default: its defaults); ``overrides``: any of its fields
            by name (``k_max``, ``segmentation``, ``sigma``, ``resolution``, ``deform``), over ``options``.

    Returns:
        The :class:`ObjectModel`, parts ordered by point count, largest first (after the fits: round
        sections the points allow, :func:`_rounded`; a full scan's parts whose fits the points do not
        support, cut, :func:`_cut_unsupported`; parts a larger one explains, merged).

    Raises:
        PointCloudError, UnitsError: the cloud is not usable (``as_points``). TypeError: an unknown option.
    """
    o = replace(PerceiveOptions() if options is None else options, **overrides)
    pts = as_points(points, min_points=MIN_POINTS)
    origins = as_origins(origins, len(pts))
    seg_rng, fit_rng = generator(rng).spawn(2)
    t0 = time.perf_counter()
    # the grid's settings checked now, the points fused on first use (a partial: models pickle)
    grid = partial(_fused, OccupancyGrid(resolution=o.resolution, sigma=o.sigma), pts)
    t1 = time.perf_counter()
    # pts passed as_points above: the stages below take them as they are
    seg = _segmented(pts, o, origins is not None, seg_rng)
    t2 = time.perf_counter()
    relabel, ids = _ordered_parts(pts, seg.labels)
    part_indices = [np.flatnonzero(relabel == new) for new in range(len(ids))]
    part_points = [pts[idx] for idx in part_indices]
    evidence = Evidence(pts, origins, support_z=support_z)
    fits, fit_errors = _fit_parts(part_points, _body_fit(seg, ids), o.deform, fit_rng, evidence)
    cut = _cut_unsupported(pts, relabel, part_indices, fits, fit_errors, evidence, o, own_generator(fit_rng))
    union_fit = partial(_union_fit, o.deform, own_generator(fit_rng), evidence)
    relabel, part_indices, fits, fit_errors = _explained_merged(pts, *cut, union_fit=union_fit)
    t3 = time.perf_counter()
    parts = _parts(pts, part_indices, fits, fit_errors)
    seconds = {"segmentation": t2 - t1, "fit": t3 - t2, "total": time.perf_counter() - t0}
    return ObjectModel(
        parts=parts,
        labels=relabel,
        points=pts,
        _grid=grid,
        segmentation=seg.mode,
        timings_ms={stage: 1000 * t for stage, t in seconds.items()},
        origins=origins,
        evidence=evidence,
    )


#: A part whose final fit leaves more than this of its surface unsupported (a full scan's evidence) is
#: cut into pieces each supported, where there is room (the bench's 40 %) ...
CUT_UNSUPPORTED = 0.4
#: ... each piece at least this share of the cloud's points (a 20-point patch of an in-hand
#: cylinder's small part came out as a piece of its own).
CUT_PIECE = 0.02


def _cut_unsupported(pts, labels, part_indices, fits, errors, evidence, o: PerceiveOptions, gen):
    """Labels, part indices, fits and fit errors with each part whose final fit the points do not
    support (:data:`CUT_UNSUPPORTED`, full scans only) cut into pieces whose fits they do, while
    fewer than ``o.k_max`` parts: the segmentation's support split (:mod:`planner.perception.support`)
    judged on the final fits, which can bend and taper where its quick fits cannot. A cut is kept
    when every piece's final fit holds to that share; the parts are then renumbered largest first."""
    if evidence.views:
        return labels, part_indices, fits, errors
    parts = list(zip(part_indices, fits, errors, strict=True))
    for i in range(len(parts)):
        idx, sq, _ = parts[i]
        if len(parts) >= o.k_max or evidence.shares(sq)[1] <= CUT_UNSUPPORTED:
            continue
        pieces = _supported_pieces(pts, idx, o.k_max - len(parts) + 1, gen)
        if pieces is None:
            continue
        deform = "auto" if o.deform is None else o.deform
        new_fits, new_errors = _fit_parts([pts[p] for p in pieces], None, deform, gen, evidence)
        if max(evidence.shares(f)[1] for f in new_fits) > CUT_UNSUPPORTED:
            continue
        parts[i] = (pieces[0], new_fits[0], new_errors[0])
        parts += list(zip(pieces[1:], new_fits[1:], new_errors[1:], strict=True))
    if len(parts) == len(part_indices):
        return labels, part_indices, fits, errors
    parts.sort(key=lambda part: -len(part[0]))
    labels = np.full(len(pts), -1, dtype=np.int64)
    for new, (idx, _, _) in enumerate(parts):
        labels[idx] = new
    return labels, [p[0] for p in parts], [p[1] for p in parts], [p[2] for p in parts]


def _supported_pieces(pts: np.ndarray, idx: np.ndarray, most: int, gen: np.random.Generator):
    """The part's points (``idx`` of ``pts``) in 2 to ``most`` pieces each supported
    (:func:`planner.perception.support.supported_cut`), largest first, or None."""
    surface = _surface(pts[idx], None, gen)
    kept = surface.inv >= 0
    cut = supported_cut(pts, pts[idx][kept], surface.inv[kept], surface, most, gen)
    if cut is None:
        return None
    piece = np.zeros(len(idx), dtype=np.int64)  # the part's isolated points go with the first piece
    piece[kept] = cut[surface.inv[kept]]
    out = sorted((idx[piece == j] for j in range(int(piece.max()) + 1)), key=len, reverse=True)
    return out if len(out[-1]) >= max(MIN_PART_POINTS, CUT_PIECE * len(pts)) else None


#: Most points whose distances :func:`_explained_merged` takes the median of (evenly strided).
MERGE_POINTS = 256
#: A part joins a larger one whose superquadric explains its points as well as the larger part's own, to
#: within the sampling error of two medians of :data:`MERGE_POINTS` distances (each's relative standard
#: error about 0.07 for Gaussian noise): the ratio of the medians at most this.
EXPLAINED = 1.15
#: A part that the larger part's superquadric nearly explains (the ratio of :data:`EXPLAINED` at most
#: this) joins it where one fit of the two together explains both as well (a tapered cup's flared rim,
#: or a denser patch of its wall, beside a body fitted untapered).
NEARLY_EXPLAINED = 2.5


def _explained_merged(pts: np.ndarray, labels: np.ndarray, part_indices: list, fits: list, errors: list,
                      union_fit=None):  # fmt: skip
    """Labels, part indices, fits and fit errors with each part whose points a larger part's
    superquadric explains (:data:`EXPLAINED`) joined to the part that explains them best, the larger
    part's fit kept, parts renumbered largest first. Such a part is a piece of the same surface the
    segmentation cut off (a denser stroke of an in-hand exploration over a sphere came out its own
    part, and a grasp planned on it closed on the sphere's flank). With ``union_fit`` (points ->
    (superquadric, fit error)), a part the larger one nearly explains (:data:`NEARLY_EXPLAINED`) joins
    it where the fit of the two together explains both parts' points as well as the larger part's own
    fit explains its own; that fit is then the larger part's."""
    k = len(fits)
    if k < 2:
        return labels, part_indices, fits, errors
    fits, errors = list(fits), list(errors)
    # the larger parts' own medians (the smallest part explains none)
    own = [median_distance(pts[part_indices[j]], fits[j], MERGE_POINTS) for j in range(k - 1)]
    root = np.arange(k)
    for i in range(1, k):
        theirs = pts[part_indices[i]]
        ratio = [median_distance(theirs, fits[j], MERGE_POINTS) / max(own[j], 1e-6) for j in range(i)]
        j = int(np.argmin(ratio))
        if ratio[j] <= EXPLAINED:
            root[i] = root[j]  # j < i was settled first: a chain ends at its largest part
        elif union_fit is not None and ratio[j] <= NEARLY_EXPLAINED and root[j] == j:
            mine = pts[part_indices[j]]
            sq, error = union_fit(np.concatenate([mine, theirs]))
            bound = EXPLAINED * own[j]
            if (
                median_distance(mine, sq, MERGE_POINTS) <= bound
                and median_distance(theirs, sq, MERGE_POINTS) <= bound
            ):
                root[i] = j
                fits[j], errors[j] = sq, error
    if (root == np.arange(k)).all():
        return labels, part_indices, fits, errors
    merged, k = _compact(np.where(labels >= 0, root[np.maximum(labels, 0)], -1))
    first = [root[labels[np.argmax(merged == n)]] for n in range(k)]  # each new part's largest old one
    indices = [np.flatnonzero(merged == n) for n in range(k)]
    return merged, indices, [fits[j] for j in first], [errors[j] for j in first]


def _union_fit(deform: str | None, gen: np.random.Generator, evidence: Evidence, points: np.ndarray):
    """The final fit of the points of two parts together, as the largest part's is fitted
    (:func:`_fit_parts`), and its fit error."""
    fits, errors = _fit_parts([points], None, deform, own_generator(gen), evidence)
    return fits[0], errors[0]


def _body_fit(seg, ids: list[int]):
    """The segmentation's quick superquadric of the largest part (segmentation label ``ids[0]``), or
    None where it made none."""
    quick = seg.superquadrics or []
    return quick[ids[0]] if ids and len(quick) > ids[0] else None


def _parts(pts: np.ndarray, part_indices: list, fits: list, fit_errors: list) -> list[Part]:
    """The model's parts: each one's points (of ``pts``), superquadric, primitive and descriptor."""
    part_points = [pts[idx] for idx in part_indices]
    primitives = [classify_primitive(sq) for sq in fits]
    descriptors = describe_parts(fits, primitives, part_points)
    return [
        Part(
            index=i,
            points=part_points[i],
            point_indices=part_indices[i],
            superquadric=fits[i],
            primitive=primitives[i],
            descriptor=descriptors[i],
            fit_residual=fit_errors[i],
        )
        for i in range(len(fits))
    ]


def _ordered_parts(pts: np.ndarray, labels) -> tuple[np.ndarray, list[int]]:
    """Labels (N,) renumbered by point count, largest part 0 (-1 kept), after folding segments too
    small to fit into their nearest neighbour; and the segmentation's label of each part."""
    labels = _fold_small_segments(pts, np.asarray(labels).copy())
    relabel, k = _compact(labels)
    return relabel, [int(labels[np.argmax(relabel == new)]) for new in range(k)]  # at its first point


def _fit_parts(part_points: list, body, deform: str | None, gen: np.random.Generator, evidence: Evidence):
    """The superquadrics (each cut to its points' reach and held to the evidence) and fit errors of
    the parts, largest first. They are fitted side by side, each with its own generator (the same
    fits as one by one), the smaller ones without their points inside the body's quick fit ``body``
    (see :func:`_outside`)."""
    fit_points = [part_points[0]] + [_outside(p, body) for p in part_points[1:]]
    results = _fit_many(
        fit_points,
        rng=gen.spawn(len(part_points)),
        deform=[part_deformation(new, deform) for new in range(len(part_points))],
        validated=True,
    )
    cameras = np.array([v.origin for v in evidence.views]) if evidence.views else None
    fits = [_within_reach(res.superquadric, p, cameras) for res, p in zip(results, fit_points, strict=True)]
    fits = [
        _rounded(hold_to_evidence(sq, p, evidence, r), p, evidence)
        for sq, p, r in zip(fits, fit_points, gen.spawn(len(fits)), strict=True)
    ]
    return fits, [res.median_abs_distance for res in results]


def _fused(grid: OccupancyGrid, points: np.ndarray) -> OccupancyGrid:
    """``grid`` with ``points`` fused into it (``ObjectModel.grid``, on first use)."""
    grid.update(points)
    return grid


def _segmented(pts: np.ndarray, o: PerceiveOptions, views: bool, rng: np.random.Generator):
    """The cloud's segmentation in the options' mode. Surface a camera did not see is no surface the
    points fail to support: with ``views``, the support split (``segmentation``, step 9) is off."""
    mode = DEFAULT_MODE if o.segmentation is None else o.segmentation
    off = {"support_split": False} if views and mode == "convex" else {}
    return _segment(pts, k_max=o.k_max, mode=mode, rng=rng, sigma=None, **off)


def as_origins(origins, n: int) -> np.ndarray | None:
    """``origins`` (None, (3,) or (n, 3)) as an (n, 3) float64 array, or None.

    Raises:
        PointCloudError: another shape, or NaN/inf.
    """
    if origins is None:
        return None
    from planner.errors import PointCloudError

    try:
        arr = np.asarray(origins, dtype=np.float64)
    except (TypeError, ValueError):
        raise PointCloudError("origins must be numeric: (3,) or (N, 3) sensor positions, metres") from None
    if arr.shape == (3,):
        arr = np.broadcast_to(arr, (n, 3))
    if arr.shape != (n, 3):
        raise PointCloudError(f"origins must have shape (3,) or ({n}, 3), one per point; got {arr.shape}")
    if not np.isfinite(arr).all():
        raise PointCloudError("origins has NaN or inf coordinates")
    return np.ascontiguousarray(arr)


def _outside(points: np.ndarray, body) -> np.ndarray:
    """The points (N, 3) of a smaller part that its fit is given: those outside the largest part's
    quick superquadric ``body`` (None: all), unless more than ``_MAX_INSIDE`` of them are inside.

    A handle's segment keeps a few of the body's points at its roots (inside the body's surface,
    within the noise); a few percent of them were enough to turn a handle's fit into a large shell
    through the curved strip of its points (the held-out jug's handle: a 60 mm "sphere"; without its
    5 body points of 158, a bent cylinder 5.6 x 8.8 x 53 mm). A part mostly inside the body's fit
    (the fit is poor, or the part is recessed) keeps all its points.
    """
    if body is None:
        return points
    inside = body.radial_distance(points) < 0.0
    if 0 < inside.sum() <= _MAX_INSIDE * len(points) and len(points) - inside.sum() >= MIN_PART_POINTS:
        return points[~inside]
    return points


#: Largest share of a smaller part's points inside the largest part's fit that its fit leaves out.
_MAX_INSIDE = 0.2


def part_deformation(index: int, deform: str | None = None) -> str:
    """The deformation mode ``perceive`` fits to its part ``index`` (0 = largest): ``deform`` if given,
    else "none" for the largest part and "auto" for the others."""
    if deform is not None:
        return deform
    return "none" if index == 0 else "auto"


def _fold_small_segments(points: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """Give the points of segments too small to fit to the segment of their nearest kept point."""
    ids, counts = np.unique(labels[labels >= 0], return_counts=True)
    small = ids[counts < MIN_PART_POINTS]
    kept = ids[counts >= MIN_PART_POINTS]
    if len(small) == 0 or len(kept) == 0:
        return labels
    from scipy.spatial import cKDTree

    keep_mask = np.isin(labels, kept)
    tree = cKDTree(points[keep_mask])
    move = np.isin(labels, small)
    _, nearest = tree.query(points[move])
    labels[move] = labels[keep_mask][nearest]
    return labels
