"""Segmentation of a point cloud into at most ``k_max`` parts (§3.2).

Two modes:

* ``"gmm"`` — the paper's: a full-covariance Gaussian mixture fitted by EM on the xyz coordinates for
  K = 1..k_max (seeded restarts), K chosen by the MDL code length of :func:`mdl_score`; isolated points
  (k-th neighbour far beyond the typical spacing) and points that no component explains (Mahalanobis
  distance beyond the 99.9 % chi-square quantile) are outliers (-1). A Gaussian models a volume, so
  this mode halves big bodies rather than isolating a handle.
* ``"convex"`` (default) — parts as near-convex pieces meeting at concavities (the minima rule) or at
  steps of the cross-section:

  1. surface: about 800 voxel centroids, each projected on the plane of its nearest centroids (its
     normal), isolated ones dropped as outliers; the noise is estimated from the input points' spread
     about those planes, and every threshold below is in units of it (or scale-free);
  2. over-segmentation of the centroids by k-means (``k0`` pieces);
  3. greedy merging of adjacent pieces, cheapest first, while the union stays as convex as its pieces:
     the cost is the share of the pieces' surface that the union's convex hull buries deeper (along
     the surface normal) than their own hulls do, by more than ``_DEEP`` noise sigmas — the wall
     behind a handle is buried, two patches of one convex part are not. Hulls are k-DOPs (support
     functions over a fixed direction set plus the object's normal clusters), so a union's hull is an
     element-wise maximum. Merging continues past the threshold while there are more than ``k_max``;
  4. re-cutting of every segment but the largest into finer pieces and merging again (pieces that
     straddled a junction), then absorption into a larger segment of the representatives of a smaller
     one that lie on the larger one's hull (the wall under a handle's roots);
  5. ``geon_merge``: neighbouring segments that one superquadric explains about as well as two are
     merged (spurious splits of one part: a sponge's strokes, a body cut in two; see
     :mod:`planner.perception.geon_selection`), in units of the larger of the surface noise estimate
     and the noise read off the segments' own fits: in-hand strokes, dense along a stroke and sparse
     between strokes, make the surface estimate low (about half the tracker's 3 mm), and in that unit
     the pieces of an in-hand box looked like different geons. A small segment (under ``MINORITY``
     of the union) is compared with the larger one's fit, and merges when that fit explains it as
     well as it explains the larger one's own points (a fragment's own fit follows its noise);
  6. while fewer than ``k_max`` segments: a cut across a segment's main axis where a cross-section
     profile (radius, or either half-width) steps, against the linear trend of either side (a bottle's
     cap, a knife's handle); a steady taper is no step. A step that is not clearly strong
     (``_STEP_CONFIRM``) is cut only if one superquadric does not explain both sides while one each
     does (``geon_split``): in-hand strokes give single shapes steps as strong as a cap's. While the
     object is still one segment, a weaker step (down to ``STEP_PROPOSE``) is a candidate too: a
     nunchuck's head flows into its body without a concavity or a sharp step, but no single
     superquadric is both; a box or a remote stays whole.
     A tapered segment (a cone, a pyramid) is read along its taper axis (see
     :func:`planner.perception.profiles.taper_axis`), not along a principal direction that cuts it
     at a slant;
  7. ``junctions``: two neighbouring segments stacked on one axis (a surface of revolution or an
     extrusion whose segments occupy disjoint stretches of it, each wrapping around it) are re-cut
     where the cross-section profile near their junction has a *waist*, a step down into a thinner
     stretch and a step back out of it: a bottle's neck between shoulder and cap, or a spray bottle's
     between body and head, which the convexity cue leaves split between its neighbours (see
     :mod:`planner.perception.profiles`). The waist becomes a segment of its own while fewer than
     ``k_max``; otherwise it goes to the segment most of it came from, that segment's remnant beyond
     the waist to its other neighbour;
  8. ``geon_refine``: border representatives move to the neighbouring segment whose superquadric
     passes nearer (a handle's roots, a cap's rim); then the representatives of the largest
     segment's neighbours that lie on its superquadric, their normals along its surface's, go to it
     (the wall between a handle's roots, which the handle's fit spans).

  Steps 5-8 fit a few quick superquadrics (about 3 per cloud, ~7 ms each on one core).
  Labels are given to the centroids and passed to their points.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.stats import chi2

from planner.errors import InputError
from planner.perception._kernels import kdop_tables, lloyd
from planner.perception._kernels import knn as kernel_knn
from planner.perception._kernels import merge_cost as kernel_merge_cost
from planner.perception.geon_selection import TOLERANCE, merge_geons, refine_boundaries, union_excess
from planner.perception.points import as_points
from planner.perception.profiles import STEP_PROPOSE, best_step, waist_cuts
from planner.perception.superquadric import surface_distance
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
            largest segment as its wall).
        superquadrics: ``"convex"``: the quick fit (a :class:`Superquadric`, or None) of every
            segment by label, a start for a final fit (``perceive`` reads it); ``"gmm"``: None.
    """

    labels: np.ndarray
    k: int
    mode: str
    scores: dict = field(default_factory=dict)
    superquadrics: list | None = None


def mdl_score(log_likelihood: float, weights, n: int, dim: int = 3) -> float:
    """MDL code length (nats) of ``n`` points under a fitted full-covariance Gaussian mixture.

    The two-part code of Figueiredo & Jain (2002, "Unsupervised learning of finite mixture models"),
    with every component's parameters quantised to the precision its own points support:

        L = -log p(X | theta) + (T / 2) sum_k log(n w_k / 12) + (K / 2) log(n / 12) + K (T + 1) / 2,

    where ``T = dim + dim (dim + 1) / 2`` are the parameters of one component (mean and full
    covariance; 9 in 3-D), ``w_k`` the mixing weights and ``K`` their number. The first term codes the
    data given the model, the others code the model: the mean and covariance of component k are
    estimated from ``n w_k`` points, so they need ``(T/2) log(n w_k)`` nats, and the weights from all
    ``n``. BIC / 2 = ``-log p + ((K T + K - 1) / 2) log n`` charges every component
    ``(1/2) log n`` per parameter however few points it explains; this MDL charges a small
    component less, and so does not reject a small part (a handle) only for being small. A component
    with fewer than ``T + 1`` points cannot be coded (its parameters are not determined): +inf.

    Args:
        log_likelihood: total log-likelihood of the points, nats.
        weights: (K,) mixing weights, summing to 1.
        n: number of points.
        dim: dimension of the points.
    """
    w = np.asarray(weights, dtype=np.float64)
    k = len(w)
    t = dim + dim * (dim + 1) / 2
    n_k = n * w
    if np.any(n_k < t + 1):  # fewer points than parameters: the component cannot be coded
        return float("inf")
    return float(
        -log_likelihood
        + 0.5 * t * np.sum(np.log(n_k / 12.0))
        + 0.5 * k * np.log(n / 12.0)
        + 0.5 * k * (t + 1)
    )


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
            ``geon_refine`` for convex), or ``options=SegmentationOptions(...)``.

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
        return _segment_gmm(pts, int(k_max), gen, o.n_init, o.max_fit_points)
    return _segment_convex(
        pts,
        int(k_max),
        gen,
        None if sigma is None else float(sigma),
        k0=o.k0,
        steps=o.steps,
        junctions=o.junctions,
        geon_merge=o.geon_merge,
        geon_split=o.geon_split,
        geon_refine=o.geon_refine,
    )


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

    def __post_init__(self) -> None:
        for name in ("steps", "junctions", "geon_merge", "geon_split", "geon_refine"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise InputError(f"option {name} must be True or False; got {getattr(self, name)!r}")
        for name, low in (("n_init", 1), ("max_fit_points", 10), ("k0", 1)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
                raise InputError(f"option {name} must be an integer >= {low}; got {value!r}")


#: The options each mode reads.
_MODE_OPTIONS = {
    "gmm": {"n_init", "max_fit_points"},
    "convex": {"k0", "steps", "junctions", "geon_merge", "geon_split", "geon_refine"},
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


# ---------------------------------------------------------------------------------------------- gmm
def _segment_gmm(
    pts: np.ndarray, k_max: int, gen: np.random.Generator, n_init: int, max_fit_points: int
) -> Segmentation:
    from sklearn.mixture import GaussianMixture

    labels = np.full(len(pts), -1, dtype=np.int64)
    inl = np.flatnonzero(~_isolated(pts))
    pts = pts[inl]
    n = len(pts)
    fit_idx = gen.choice(n, max_fit_points, replace=False) if n > max_fit_points else np.arange(n)
    fit_pts = pts[fit_idx]
    scale = float(np.sqrt(np.mean(np.var(pts, axis=0))))
    best = None
    scores = {}
    for k in range(1, min(k_max, len(fit_pts) // 10) + 1 if len(fit_pts) >= 10 else 2):
        gm = GaussianMixture(
            n_components=k,
            covariance_type="full",
            n_init=n_init,
            reg_covar=(1e-3 * scale) ** 2,
            random_state=int(gen.integers(2**31 - 1)),
        ).fit(fit_pts)
        loglik = float(gm.score_samples(pts).sum())
        resp = gm.predict_proba(pts)
        score = mdl_score(loglik, resp.mean(axis=0), n)
        scores[k] = score
        if best is None or score < best[0]:
            best = (score, k, gm, resp)
    _, k, gm, resp = best
    assigned = np.argmax(resp, axis=1).astype(np.int64)
    # Outliers: farther from their component than 99.9 % of its own points would be.
    diff = pts - gm.means_[assigned]
    d2 = np.einsum("ni,nij,nj->n", diff, gm.precisions_[assigned], diff)
    assigned[d2 > chi2.ppf(0.999, 3)] = -1
    labels[inl] = assigned
    labels, k = _compact(labels)
    return Segmentation(labels=labels, k=k, mode="gmm", scores={"mdl": scores})


def _compact(labels: np.ndarray) -> tuple[np.ndarray, int]:
    """Renumber labels >= 0 to 0..k-1 in order of first appearance by size (largest first)."""
    ids, counts = np.unique(labels[labels >= 0], return_counts=True)
    order = ids[np.argsort(-counts, kind="stable")]
    lut = np.full(int(labels.max(initial=0)) + 2, -1, dtype=np.int64)
    lut[order] = np.arange(len(order))
    out = np.where(labels >= 0, lut[np.maximum(labels, 0)], -1).astype(np.int64)
    return out, len(order)


# ------------------------------------------------------------------------------------------- convex
#: Neighbours for density and adjacency (k-nearest-neighbour graphs).
_KNN = 8
#: A representative whose k-th neighbour is farther than this many times the median is isolated.
_SPARSE_FACTOR = 5.0
#: A representative buried this many sigma deeper in a union's hull than in its piece's counts as concave.
_DEEP = 2.5
#: A cross-section step scored up to this (see ``best_step``; > 1 is a step) is cut only if the
#: superquadric test confirms it: in-hand strokes give single boxes, cylinders and spheres steps scored
#: up to ~1.4 (their uneven density shifts the profile's medians), as strong as real caps' (1.1-1.7).
_STEP_CONFIRM = 1.5
#: A neighbour's representative this near the largest segment's fit (sigmas), with its normal within
#: ``_WALL_ANGLE`` (radians) of that surface's, is the largest segment's wall (see ``_absorb_walls``).
_WALL_DISTANCE = 1.5
_WALL_ANGLE = np.radians(25.0)
#: Pieces merge while the buried fraction of either stays below this.
_MERGE_FRACTION = 0.3
#: Representatives a piece is probed with for convexity.
_PROBES = 48
#: Pieces with fewer than this fraction of the representatives are fragments: they always merge.
_MIN_PIECE = 0.01
#: Representatives of a smaller segment within this many sigma of a larger one's k-DOP join it.
_ABSORB = 1.0
#: Representatives per finer piece when a segment is re-cut, and rounds of re-cutting (see ``_refine``).
_REFINE_SIZE = 20
_REFINE_ROUNDS = 1
#: A junction re-cut at a waist keeps at least this share of either segment's representatives on its side.
_JUNCTION_KEEP = 0.5
#: Representatives a representative's tangent plane is fitted to.
_SURFACE_K = 10
#: About this many voxel representatives are segmented (then labels go back to every point).
_TARGET_REPS = 800


def _isolated(pts: np.ndarray, knn: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """(N,) bool: points whose k-th neighbour is over ``_SPARSE_FACTOR`` x the median distance away
    (``knn``: the points' ``_knn`` if already queried)."""
    d, _ = _knn(pts) if knn is None else knn
    return d[:, -1] > _SPARSE_FACTOR * float(np.median(d[:, -1]))


def _knn(pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distances and indices (N, k) of every point's ``_KNN`` nearest neighbours, itself first."""
    return kernel_knn(np.ascontiguousarray(pts, dtype=np.float64), min(_KNN + 1, len(pts)))  # compiled


def _voxel_reps(pts: np.ndarray, voxel: float) -> tuple[np.ndarray, np.ndarray]:
    """Voxel centroids (R, 3) and the representative of every point (N,)."""
    cells = np.floor((pts - pts.min(axis=0)) / voxel).astype(np.int64)
    key = (cells[:, 0] * (cells[:, 1].max() + 1) + cells[:, 1]) * (cells[:, 2].max() + 1) + cells[:, 2]
    _, inv, counts = np.unique(key, return_inverse=True, return_counts=True)
    reps = np.stack([np.bincount(inv, weights=pts[:, a]) for a in range(3)], axis=1) / counts[:, None]
    return reps, inv


def _kmeans(x: np.ndarray, k: int, gen: np.random.Generator, iters: int = 25) -> np.ndarray:
    """Lloyd's k-means (compiled: :func:`_kernels.lloyd`) with k-means++ seeding; returns (R,) labels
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
    if _NORMAL_DIRECTIONS == 0:
        return _UNIFORM_DIRECTIONS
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
        # factor 1 / |cos| per direction serves both ways (compiled: ``_kernels.kdop_tables``).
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
        # compiled (:func:`_kernels.merge_cost`): the share of each piece's probes that the union's
        # k-DOP buries ``deep`` deeper than their own (``_depth``), with the small tie-breaker
        (proj_p, inv_p), (proj_q, inv_q) = self.probes[p], self.probes[q]
        return kernel_merge_cost(
            proj_p, inv_p, self.own[p], self.support[p], len(self.members[p]),
            proj_q, inv_q, self.own[q], self.support[q], len(self.members[q]), self._deep32,
        )  # fmt: skip

    def merge(self, p: int, q: int) -> None:
        """Merge piece q into piece p."""
        self.members[p] = np.concatenate([self.members[p], self.members.pop(q)])
        union = np.maximum(self.support[p], self.support[q])  # the support of a union, exactly
        del self.probes[q], self.own[q], self.support[q], self.version[q]
        self.version[p] += 1
        self._describe(p, union)
        adj = set()
        for a, b in self.adjacent:
            a, b = (p if a == q else a), (p if b == q else b)
            if a != b:
                adj.add((min(a, b), max(a, b)))
        self.adjacent = adj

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
    about their centroid's plane (1.4826 x median absolute distance) estimates the noise. Centroids
    whose k-th neighbour is over ``_SPARSE_FACTOR`` times the median distance away are isolated: their
    points are outliers.
    """
    extent = float(np.max(np.ptp(pts, axis=0)))
    voxel = max(sigma or 0.0, extent / 30.0)
    reps, inv = _voxel_reps(pts, voxel)
    if len(reps) > 1.5 * _TARGET_REPS:
        reps, inv = _voxel_reps(pts, voxel * np.sqrt(len(reps) / _TARGET_REPS))
    nb = kernel_knn(reps, min(_SURFACE_K, len(reps)))[1]
    local = reps[nb]
    centre = local.mean(axis=1)
    q = local - centre[:, None]
    normals = np.linalg.eigh(np.einsum("rki,rkj->rij", q, q))[1][:, :, 0]
    reps = reps - np.sum((reps - centre) * normals, axis=1, keepdims=True) * normals
    off_plane = np.sum((pts - reps[inv]) * normals[inv], axis=1)
    # (floored at a thousandth of the extent, so that noiseless synthetic clouds keep finite thresholds)
    noise = max(1.4826 * float(np.median(np.abs(off_plane))), 1e-3 * extent)
    knn = _knn(reps)
    isolated = _isolated(reps, knn)
    if not isolated.any():  # the same representatives: their neighbours are known
        return _Surface.build(reps, normals, inv, noise, gen, neighbours=knn[1])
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


def _absorb_walls(
    surface: _Surface, labels: np.ndarray, fitted: dict, sigma: float
) -> tuple[np.ndarray, int]:
    """Give the largest segment the representatives of its neighbours that lie on its superquadric.

    The wall between a handle's roots often goes with the handle: its hull-based absorption
    (:func:`_absorb`) misses it, since the body's hull, built without the wall, falls short of it,
    and the handle's own fit then spans the D that handle and wall make (a slab, not a bent tube), so
    the border refinement keeps it there too. A representative of a neighbouring segment within
    ``_WALL_DISTANCE`` sigmas of the largest segment's fit (``fitted``, by label), whose normal is
    within ``_WALL_ANGLE`` of that surface's, is wall; at most half of a segment moves, as in
    :func:`_absorb`. Returns the new labels (R,) and the number moved.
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

    See :func:`planner.perception.profiles.waist_cuts`. While fewer than ``k_max`` segments, the two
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
    pts: np.ndarray,
    k_max: int,
    gen: np.random.Generator,
    sigma: float | None,
    *,
    k0: int,
    steps: bool,
    junctions: bool,
    geon_merge: bool,
    geon_split: bool,
    geon_refine: bool,
) -> Segmentation:
    surface = _surface(pts, sigma, gen)
    sigma = surface.noise if sigma is None else sigma
    pieces = _Pieces(surface, _kmeans(surface.reps, k0, gen), _DEEP * sigma, gen)
    min_size = max(5, int(_MIN_PIECE * len(surface.reps)))
    merges = _merge_convex(pieces, k_max, min_size)
    refined = []
    for _ in range(_REFINE_ROUNDS):
        pieces, costs = _refine(pieces, k_max, min_size)
        refined.append(costs)
    rep_labels = _absorb(surface, pieces.labels(), _ABSORB * sigma)
    geons, fitted = [], {}
    if geon_merge:
        rep_labels, geons = _merge_geons(pts, surface, rep_labels, sigma, gen, fits_out=fitted)
    found, tested = [], []
    before = rep_labels.copy()
    if steps:
        rep_labels, found, tested = _split_steps(
            pts, surface, rep_labels, k_max, sigma, gen if geon_split else None
        )
    recut = []
    if junctions:
        rep_labels, recut = _recut_junctions(pts, surface, rep_labels, k_max, sigma)
    if steps or junctions:  # a segment that lost or gained a point is refitted
        moved = before != rep_labels
        changed = set(np.unique(np.concatenate([before[moved], rep_labels[moved]])).tolist())
        fitted = {c: sq for c, sq in fitted.items() if c not in changed}
    moves = walls = 0
    if geon_refine:
        rep_labels, moves = refine_boundaries(
            surface.reps, rep_labels, surface.neighbours, sigma, gen, superquadrics=fitted, fits_out=fitted
        )
        rep_labels, walls = _absorb_walls(surface, rep_labels, fitted, sigma)
    labels = np.where(surface.inv >= 0, rep_labels[np.maximum(surface.inv, 0)], -1)
    compact, k = _compact(labels)
    # the superquadric fitted to each final segment, where one was (for reuse as a fit's start)
    superquadrics = [None] * k
    for c, sq in fitted.items():
        idx = np.flatnonzero(labels == c)
        if len(idx) and np.count_nonzero(rep_labels == c) > 0:
            superquadrics[int(compact[idx[0]])] = sq
    labels = compact
    return Segmentation(
        labels=labels,
        k=k,
        mode="convex",
        scores={
            "merge_costs": merges,
            "refine_costs": refined,
            "steps": found,
            "junctions": recut,
            "border_moves": moves,
            "wall_moves": walls,
            "geon_splits": tested,
            "geon_merges": geons,
            "noise_m": sigma,
            "k0": k0,
        },
        superquadrics=superquadrics,
    )
