"""The steps of a superquadric fit (:mod:`planner.perception.fitting` gives the pipeline), in
normalised units: the flat box of a coplanar cloud (1), the start hypotheses and their successive
halving on the radial residual (2), the switched and permuted twins told apart by the Euclidean
likelihood (3), the final Euclidean LM with the noise-bias correction (4), and the shorter refit of an
axis whose ends were not seen (5).
"""

from __future__ import annotations

from copy import copy
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np

from planner.perception._batch import EPS_BOUNDS, _Batch, _canonical, _concat, _normalisation
from planner.perception._lm import _Euclidean, _feet, _feet_noise_bias, _lm
from planner.perception._neighbours import kth_neighbour_distance
from planner.perception.outliers import _ellipsoid_area, _OutlierModel
from planner.perception.superquadric import Superquadric

if TYPE_CHECKING:
    from planner.perception.fitting import FitOptions

#: Shape exponents the hypotheses start from: round and boxy.
_EPS_STARTS = ((1.0, 1.0), (0.3, 0.3))
#: Twins whose subsample NLLs differ by less than this (nats, on about 300 points) are told apart again
#: on all points (up to ``max_points``): permuted twins of a shape with eps1 ~ eps2 differ by a few.
_TWIN_MARGIN = 5.0
#: EM rounds that re-estimate the noise sigma of the bias on the first Euclidean distances of the final fit.
_SIGMA_EM_ROUNDS = 3
#: Twins whose all-points NLLs differ by less than this (nats) are a tie, which the smaller one wins
#: (the least volume that explains the points): in a half view the points do not see the hidden side.
_TIE_NATS = 1.0
#: An axis of a fit is "unseen" when the inliers' ``_REACH_QUANTILE`` and 1 - ``_REACH_QUANTILE``
#: quantiles along it stay within ``_UNSEEN`` of its semi-axis on both sides.
_REACH_QUANTILE = 0.01
_UNSEEN = 0.7
#: The shorter refit of an unseen axis: flat ends (eps1; the axis relabelled z), a semi-axis that may
#: grow this far beyond the points' reach, this many radial LM iterations before the Euclidean ones;
#: kept unless it explains the points worse by more than ``_SHORTER_TOLERANCE`` nats a point (for
#: Gaussian residuals, a spread about 5 % larger) ...
_FLAT_ENDS = 0.1
_LENGTH_SLACK = 0.25
_SHORTER_RADIAL_ITERATIONS = 6
_SHORTER_TOLERANCE = 0.05
#: ... or loses more than this share of the long fit's inlier weight (capless tubes lose none; a
#: curved sheet cut along its arc, which this must refuse, 5.5-19 %).
_SHORTER_LOSS = 0.04
#: A turn of 45 degrees about z.
_TURN_45 = np.array([[np.sqrt(0.5), -np.sqrt(0.5), 0.0], [np.sqrt(0.5), np.sqrt(0.5), 0.0], [0.0, 0.0, 1.0]])


def _dense_sample(
    p: np.ndarray, n: int, rng: np.random.Generator, k: int = 6, ratio: float = 3.0
) -> np.ndarray:
    """Up to n random points whose k-th neighbour is within ``ratio`` times the median such distance.

    Surface samples are dense and scattered outliers sparse, so this keeps most outliers out of the
    principal axes, the extents and the hypothesis search; the final fits see every point.
    """
    pool = p if len(p) <= int(1.5 * n) else p[rng.choice(len(p), size=int(1.5 * n), replace=False)]
    if len(p) <= 4 * k:
        return pool[:n]
    kth = kth_neighbour_distance(pool, p, k)  # compiled: a grid search, the k-d tree's distances
    keep = pool[kth <= ratio * np.median(kth)]
    return keep[:n] if len(keep) >= min(n, max(10, len(pool) // 4)) else pool[:n]


def _hypotheses(p: np.ndarray, scale_bounds: tuple[float, float]) -> _Batch:
    """Starting points from the principal axes: each axis as z, each also turned 45 degrees about z,
    each with every shape in ``_EPS_STARTS``. Sizes and centre come from robust extents."""
    centred = p - p.mean(axis=0)
    _, vecs = np.linalg.eigh(centred.T @ centred)
    vecs = vecs[:, ::-1]  # largest variance first
    if np.linalg.det(vecs) < 0:
        vecs[:, 2] *= -1
    rotations = []
    for perm in ((1, 2, 0), (2, 0, 1), (0, 1, 2)):  # cyclic: stays right-handed
        r = vecs[:, perm]
        rotations += [r, r @ _TURN_45]
    rotations = np.array(rotations)
    local = np.einsum("nj,hjk->hnk", p, rotations)
    lo, hi = np.quantile(local, [0.02, 0.98], axis=1)
    half = np.clip(0.5 * (hi - lo), *scale_bounds)
    mid = np.einsum("hij,hj->hi", rotations, 0.5 * (hi + lo))
    n_eps = len(_EPS_STARTS)
    return _Batch(
        scale=np.repeat(half, n_eps, axis=0),
        shape=np.tile(np.array(_EPS_STARTS), (len(rotations), 1)),
        rotation=np.repeat(rotations, n_eps, axis=0),
        centre=np.repeat(mid, n_eps, axis=0),
        sigma=np.full(len(rotations) * n_eps, np.nan),
        w0=np.full(len(rotations) * n_eps, np.nan),
    )


def _switched(b: _Batch) -> _Batch:
    """The "switched" twin of each hypothesis (after EMS): the xy cross-section turned 45 degrees about
    z with eps2 -> 2 - eps2, which maps a square onto a diamond and back; sizes rescaled to match."""
    e2 = b.shape[:, 1]
    radius = 0.5 * (b.scale[:, 0] + b.scale[:, 1]) * 2.0 ** (0.5 * (1.0 - e2))
    scale = np.column_stack([radius, radius, b.scale[:, 2]])
    shape = np.column_stack([b.shape[:, 0], np.clip(2.0 - e2, *EPS_BOUNDS)])
    return _Batch(scale, shape, b.rotation @ _TURN_45, b.centre.copy(), b.sigma.copy(), b.w0.copy())


def _search(
    sub: np.ndarray,
    starts: _Batch,
    model: _OutlierModel,
    scale_bounds,
    iterations: int,
    keep: int,
    owner=None,
) -> tuple[_Batch, np.ndarray]:
    """Successive halving over hypotheses on a subsample; returns the best of each cloud (a batch of
    one a cloud) and their owners. ``owner`` (H,): the cloud of every start when several are fitted
    side by side (``sub`` then (H, N, 3), ``model`` and ``scale_bounds`` per row), else None."""
    owner = np.zeros(len(starts.scale), dtype=np.int64) if owner is None else owner
    short = max(1, iterations // 3)
    b, nll, _, _ = _lm(sub, starts, model, iterations=short, scale_bounds=scale_bounds, tol=1e-4, owner=owner)
    kept = _best_of_each(nll, owner, keep)
    b, nll, _, _ = _lm(
        _rows(sub, kept),
        b.take(kept),
        _model_rows(model, kept),
        iterations=iterations - short,
        scale_bounds=_bound_rows(scale_bounds, kept),
        tol=1e-4,
        owner=owner[kept],
    )
    best = _best_of_each(nll, owner[kept], 1)
    return b.take(best), owner[kept][best]


def _best_of_each(values: np.ndarray, owner: np.ndarray, count: int) -> np.ndarray:
    """Indices of the ``count`` smallest values (H,) of every owner, owners in order."""
    if not owner.any():  # one cloud
        return np.argsort(values)[:count]
    out = []
    for c in np.unique(owner):
        idx = np.flatnonzero(owner == c)
        out.append(idx[np.argsort(values[idx])[:count]])
    return np.concatenate(out)


def _rows(p: np.ndarray, idx) -> np.ndarray:
    """Points of the hypotheses ``idx``: shared points (N, 3) as they are, per-row ones (H, N, 3) taken."""
    return p if p.ndim == 2 else p[idx]


def _model_rows(model: _OutlierModel, idx) -> _OutlierModel:
    """The outlier model of the hypotheses ``idx`` (per-row volumes and areas taken)."""
    if np.ndim(model.box_volume) == 0 and np.ndim(model.surface_area) == 0:
        return model
    return replace(
        model,
        box_volume=np.asarray(model.box_volume)[idx] if np.ndim(model.box_volume) else model.box_volume,
        surface_area=np.asarray(model.surface_area)[idx]
        if np.ndim(model.surface_area)
        else model.surface_area,
    )


def _bound_rows(bounds, idx):
    """Scale bounds of the hypotheses ``idx`` (per-row (H, 1) bounds taken)."""
    return tuple(x if np.ndim(x) == 0 else x[idx] for x in bounds)


def _permuted(b: _Batch, shift: int) -> _Batch:
    """Each hypothesis with its axes cyclically relabelled (x, y, z -> y, z, x for shift 1) and the two
    exponents exchanged: the same shape when eps1 = eps2, a nearby start otherwise."""
    order = np.roll(np.arange(3), -shift)
    return _Batch(
        b.scale[:, order],
        b.shape[:, ::-1].copy(),
        b.rotation[:, :, order],
        b.centre.copy(),
        b.sigma.copy(),
        b.w0.copy(),
    )


@dataclass
class _Cloud:
    """One cloud ready for :func:`_rank` and :func:`_final`, in normalised units (centred on its
    centroid, unit RMS radius): the points, the dense subsample that ranks the starts, the larger one
    that tells twins apart, the final fit's points (a random subset of ``max_points`` when there are
    more: ``chosen``), the scale bounds and the bounding box's volume."""

    p: np.ndarray
    origin: np.ndarray
    unit: float
    sub: np.ndarray
    mid: np.ndarray
    chosen: np.ndarray | None
    final: np.ndarray
    bounds: tuple[float, float]
    box_volume: float


def _prepare(pts: np.ndarray, gen: np.random.Generator, o: FitOptions) -> _Cloud:
    origin, unit = _normalisation(pts)
    p = (pts - origin) / unit
    lo, hi = p.min(axis=0), p.max(axis=0)
    bounds = (o.min_scale / unit, 2.0 * float(np.max(hi - lo)))
    sub = _dense_sample(p, o.subsample, gen)
    n_mid = int(1.5 * o.subsample)
    mid = p if len(p) <= n_mid else p[gen.choice(len(p), size=n_mid, replace=False)]
    chosen = None if len(p) <= o.max_points else gen.choice(len(p), size=o.max_points, replace=False)
    final = p if chosen is None else p[chosen]
    box_volume = float(np.prod(np.maximum(hi - lo, bounds[0])))
    return _Cloud(p, origin, unit, sub, mid, chosen, final, bounds, box_volume)


def _setup(
    clouds: list[_Cloud], owner: np.ndarray, area: np.ndarray, outliers: bool
) -> tuple[_OutlierModel, tuple]:
    """Outlier model and scale bounds of hypotheses owned by ``owner`` (H,) (cloud indices), the
    inliers' areas by cloud; scalars for one cloud."""
    if len(clouds) == 1:
        c = clouds[0]
        return _OutlierModel(c.box_volume, float(area[0]), 2e-3, outliers), c.bounds
    volume = np.array([c.box_volume for c in clouds])
    lo, hi = (np.array([c.bounds[i] for c in clouds]) for i in (0, 1))
    return _OutlierModel(volume[owner], area[owner], 2e-3, outliers), (lo[owner, None], hi[owner, None])


def _points(clouds: list[_Cloud], name: str, owner: np.ndarray) -> np.ndarray:
    """The clouds' ``name`` points of every hypothesis (H, N, 3), or one cloud's (N, 3)."""
    return (
        getattr(clouds[0], name) if len(clouds) == 1 else np.stack([getattr(c, name) for c in clouds])[owner]
    )


def _rank(clouds: list[_Cloud], o: FitOptions) -> list[_Batch]:
    """Steps 2-3: the search, and the twins refined and ranked; returns every cloud's contenders
    (one or two, best first). The clouds' ``sub`` and ``mid`` must have the same sizes."""
    n = len(clouds)
    starts = [_hypotheses(c.sub, c.bounds) for c in clouds]
    owner = np.repeat(np.arange(n), [len(s.scale) for s in starts])
    area = np.array([float(_ellipsoid_area(s.scale[:1])[0]) for s in starts])
    model, bounds = _setup(clouds, owner, area, o.outliers)
    best, own = _search(
        _points(clouds, "sub", owner),
        starts[0] if n == 1 else _concat(*starts),
        model,
        bounds,
        o.search_iterations,
        o.keep,
        owner if n > 1 else None,
    )
    # The best hypothesis and its switched and permuted twins are refined side by side, and told apart
    # by the (near-)Euclidean likelihood: the radial one can prefer the wrong twin of a boxy shape.
    cands = _concat(best, _switched(best), _permuted(best, 1), _permuted(best, 2))
    own = np.tile(own, 4)
    model, bounds = _setup(clouds, own, _ellipsoid_area(best.scale), o.outliers)
    mid = _points(clouds, "mid", own)
    cands, _, _, _ = _lm(
        mid, cands, model, iterations=o.refine_iterations, scale_bounds=bounds, tol=1e-6, owner=own
    )
    r_mid = _feet(mid, cands)[0]
    picked = _contenders(model.score(r_mid), own)
    best, own = cands.take(picked), own[picked]
    return [best.take(np.flatnonzero(own == c)) for c in range(n)]


def _final(
    clouds: list[_Cloud], contenders: list[_Batch], o: FitOptions
) -> list[tuple[_Batch, np.ndarray, np.ndarray, np.ndarray | float, _OutlierModel]]:
    """Step 4 from every cloud's contenders: close twins told apart on the final points, then the
    Euclidean fit. The clouds' ``final`` must have the same sizes.

    Returns, per cloud: the fit (a batch of one), the weights (1, N) and residuals (1, N) of its
    final points (less the noise bias), the noise bias, and its outlier model.
    """
    n = len(clouds)
    best = contenders[0] if n == 1 else _concat(*contenders)
    own = np.repeat(np.arange(n), [len(c.scale) for c in contenders])
    first = np.flatnonzero(np.r_[True, own[1:] != own[:-1]])  # each cloud's likelier contender
    model, bounds = _setup(clouds, own, _ellipsoid_area(best.scale[first]), o.outliers)
    final = _points(clouds, "final", own)
    feet = _feet(final, best, records=True)
    if len(best.scale) > n:  # close twins, told apart by the likelihood of all points
        nll = model.score(feet[0])
        pick = []
        for c in range(n):
            idx = np.flatnonzero(own == c)
            pick.append(
                int(idx[_likelier_or_smaller(nll[idx], best.scale[idx])]) if len(idx) > 1 else int(idx[0])
            )
        best, own = best.take(pick), own[pick]
        feet = tuple(None if x is None else x[pick] for x in feet)
        model, bounds = _setup(clouds, own, _ellipsoid_area(best.scale), o.outliers)
        final = _points(clouds, "final", own)
    area = _ellipsoid_area(best.scale) if n > 1 else np.array([model.surface_area])
    best, w, r, bias = _euclidean_fit(
        final, best, model, bounds, o.euclidean_iterations, o.noise_bias, feet, owner=own
    )
    return [
        (
            best.take([c]),
            w[c : c + 1],
            r[c : c + 1],
            bias if np.ndim(bias) == 0 else bias[c : c + 1],
            _OutlierModel(clouds[c].box_volume, float(area[c]), 2e-3, o.outliers),
        )
        for c in range(n)
    ]


def _contenders(nll: np.ndarray, owner: np.ndarray | None = None) -> np.ndarray:
    """Indices of the twins still in the running, best first: the best by the NLL (H,) of the
    subsample, and the runner-up too if it is within ``_TWIN_MARGIN`` nats of it; of every owner
    (H,) in turn, if given."""
    if owner is None or not owner.any():
        order = np.argsort(nll)
        close = len(order) > 1 and nll[order[1]] - nll[order[0]] < _TWIN_MARGIN
        return order[: 2 if close else 1]
    return np.concatenate(
        [idx[_contenders(nll[idx])] for idx in (np.flatnonzero(owner == c) for c in np.unique(owner))]
    )


def _likelier_or_smaller(nll: np.ndarray, scale: np.ndarray) -> int:
    """Index of the likelier of two twins by their NLLs (2,), or, in a tie (``_TIE_NATS``), of the
    one whose semi-axes (2, 3) enclose the smaller box."""
    if abs(float(nll[1] - nll[0])) < _TIE_NATS:
        return int(np.argmin(np.prod(scale, axis=1)))
    return int(np.argmin(nll))


def _euclidean_fit(
    p: np.ndarray,
    b: _Batch,
    model: _OutlierModel,
    scale_bounds,
    iterations: int,
    noise_bias: bool,
    feet: tuple[np.ndarray, np.ndarray],
    owner: np.ndarray | None = None,
) -> tuple[_Batch, np.ndarray, np.ndarray, np.ndarray | float]:
    """The final LM of a batch of one (or of one a cloud, ``owner`` as in ``_lm``; the (1, N) shapes
    below are then (H, N)) on (near-)Euclidean distances to points p (N, 3) (or (H, N, 3)), from its foot
    points ``feet`` (:func:`_feet` of p and b); returns it with the weights (1, N) and
    residuals (1, N) there, and the noise bias (1, N) (or 0.0) that these residuals have had taken off.
    ``feet`` may carry the foot records too (``_feet(..., records=True)``), for the compiled LM.

    The noise bias grows with sigma squared, so its sigma is re-estimated (EM) on these distances:
    the radial stage's is inflated by the radial residual's distortion and the fit's remaining error.
    (The LM's own noise model is left to its E-steps.)
    """
    r, s = feet[0], feet[1]
    records = feet[2] if len(feet) > 2 else None
    bias = 0.0
    if noise_bias:  # the bias shares the first residuals' foot points
        noise = copy(b)
        noise.sigma, noise.w0 = model.em(r, b.sigma, b.w0, _SIGMA_EM_ROUNDS)
        bias = _feet_noise_bias(s, noise)
    residual = _Euclidean(bias, records)
    b, _, w, r = _lm(
        p, b, model, iterations=iterations, scale_bounds=scale_bounds, euclidean=residual, owner=owner
    )
    return b, w, r, bias


def _shorter_if_unseen(p, b, w, r, model, scale_bounds, o: FitOptions):
    """The fit refitted with its length along an axis cut to the points' reach there, when neither end
    of that axis is anywhere near the points (a tube whose caps were not seen: nothing in the residuals
    bounds its length, and the fit drifts long) and the shorter one explains the points about as well
    (mixture likelihood within ``_SHORTER_TOLERANCE`` nats a point, inlier weight within
    ``_SHORTER_LOSS``); None otherwise. When several axes are unseen (a curved sheet), only the one
    the fit overshoots most is cut, once. ``r``: the fit's residuals (1, N) without the noise-bias
    offset. Returns what ``_euclidean_fit`` returns."""
    inl = w[0] > 0.5
    if inl.sum() < 10:
        return None
    q = _canonical(p[inl], b)[0]
    lo, hi = np.quantile(q, [_REACH_QUANTILE, 1.0 - _REACH_QUANTILE], axis=0)
    a = b.scale[0]
    unseen = (hi < _UNSEEN * a) & (lo > -_UNSEEN * a)
    if not unseen.any():
        return None
    k = int(np.argmax(np.where(unseen, a / np.maximum(hi - lo, 1e-12), 0.0)))
    half = max(0.5 * float(hi[k] - lo[k]), scale_bounds[0])
    order = [(k + 1) % 3, (k + 2) % 3, k]  # the unseen axis becomes z, the one eps1 shapes the ends of
    rot = b.rotation[0][:, order]
    centre = b.centre[0] + b.rotation[0][:, k] * 0.5 * float(hi[k] + lo[k])
    across = b.shape[0, 1] if k == 2 else b.shape[0, 0]
    start = _Batch(
        scale=np.array([[a[order[0]], a[order[1]], half]]),
        shape=np.array([[_FLAT_ENDS, across]]),
        rotation=rot[None],
        centre=centre[None],
        sigma=b.sigma.copy(),
        w0=b.w0.copy(),
    )
    bounds = (scale_bounds[0], np.array([[scale_bounds[1], scale_bounds[1], half * (1.0 + _LENGTH_SLACK)]]))
    start, _, _, _ = _lm(
        p, start, model, iterations=_SHORTER_RADIAL_ITERATIONS, scale_bounds=bounds, tol=1e-6
    )
    feet = _feet(p, start, records=True)
    out = _euclidean_fit(p, start, model, bounds, o.euclidean_iterations, o.noise_bias, feet)
    both = np.vstack([r, out[2] + out[3]])  # both without their noise-bias offsets
    nll_old, nll_new = model.score(both)
    # The score re-estimates the outlier share too: a shorter fit of a curved sheet could stay within
    # the tolerance by calling points outliers. It must keep the points the long one explains.
    sigma, w0 = model.em(
        both, np.maximum(np.sqrt(np.mean(both**2, axis=1)), model.sigma_min), b.w0.repeat(2), 5
    )
    inl_old, inl_new = model.weights(both, sigma, w0, nll=False)[0].sum(axis=1)
    kept = nll_new <= nll_old + _SHORTER_TOLERANCE * len(p) and inl_new >= (1.0 - _SHORTER_LOSS) * inl_old
    return out if kept else None


def _flat_box(pts: np.ndarray, min_scale: float) -> Superquadric | None:
    """The flat box of a (near-)coplanar cloud, or None if the cloud has thickness.

    A cloud whose spread off its best plane is under 1.5 ``min_scale`` (standard deviation) encloses
    no volume, so a closed surface cannot be fitted to it by distances: the box spans the points'
    in-plane extent (the smallest bounding rectangle), is ``max(min_scale, spread)`` thick, has flat
    faces (eps1 = 0.1) and, as outline, the superellipse (eps2, size) of least area that holds 99 %
    of the points.
    """
    from scipy.spatial import ConvexHull, QhullError
    from scipy.special import gamma

    centre = pts.mean(axis=0)
    centred = pts - centre
    # The scatter matrix's smallest eigenvalue (sv[2]^2, to rounding far below the threshold) rules
    # out most clouds for the price of a 3 x 3 problem; the SVD decides the rest.
    if np.linalg.eigvalsh(centred.T @ centred)[0] > len(pts) * (3.0 * min_scale) ** 2:
        return None
    _, sv, vt = np.linalg.svd(centred, full_matrices=False)
    spread = float(sv[2] / np.sqrt(len(pts)))
    if spread > 1.5 * min_scale:
        return None
    rot = vt.T.copy()
    if np.linalg.det(rot) < 0:
        rot[:, 2] *= -1
    local = (pts - centre) @ rot
    try:
        hull = ConvexHull(local[:, :2])
    except QhullError:
        hull = None
    if hull is not None:
        # The smallest bounding rectangle has a side along a hull edge (rotating calipers).
        corners = local[hull.vertices, :2]
        edges = np.roll(corners, -1, axis=0) - corners
        angles = np.arctan2(edges[:, 1], edges[:, 0])
        c, s = np.cos(angles), np.sin(angles)
        u = corners[None, :, 0] * c[:, None] + corners[None, :, 1] * s[:, None]
        v = -corners[None, :, 0] * s[:, None] + corners[None, :, 1] * c[:, None]
        best = int(np.argmin(np.ptp(u, axis=1) * np.ptp(v, axis=1)))
        turn = np.array([[c[best], -s[best], 0.0], [s[best], c[best], 0.0], [0.0, 0.0, 1.0]])
        rot, local = rot @ turn, local @ turn
    lo, hi = local.min(axis=0), local.max(axis=0)
    half = np.maximum(0.5 * (hi[:2] - lo[:2]), min_scale)
    mid_local = 0.5 * (lo + hi)
    # The outline: the superellipse of least area that holds 99 % of the points.
    u = np.maximum(np.abs(local[:, :2] - mid_local[:2]) / half, 1e-12)
    eps = np.linspace(EPS_BOUNDS[0], EPS_BOUNDS[1], 39)[:, None]
    radius = np.quantile(np.sum(u[None] ** (2.0 / eps[..., None]), axis=2) ** (eps / 2), 0.99, axis=1)
    area = radius**2 * gamma(1 + eps[:, 0] / 2) ** 2 / gamma(1 + eps[:, 0])
    best_e = int(np.argmin(area))
    e2, half = float(eps[best_e, 0]), half * radius[best_e]
    mid = centre + rot @ np.array([mid_local[0], mid_local[1], 0.0])
    return Superquadric([half[0], half[1], max(min_scale, spread)], [EPS_BOUNDS[0], e2], rot, mid)
