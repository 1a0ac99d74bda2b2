"""Fitting a superquadric to points (§3.3): multi-hypothesis Levenberg-Marquardt with an outlier model.

:func:`fit_superquadric_result` runs the steps of ``_fit_steps`` in normalised units: a coplanar
cloud becomes a flat box (1); 12 start hypotheses are ranked on the radial residual (2); the best
one's switched and permuted twins are told apart by the Euclidean likelihood (3); the winner is
refined on Euclidean distances corrected for the noise's outward bias (4); an axis whose ends the
points do not reach is refitted shorter, and kept if it explains the points about as well (5).
Every LM iteration re-weights the points by the EM step of a Gaussian-uniform mixture (EMS, Liu et
al., CVPR 2022; ``outliers``); the LM is compiled (``_lm``, ``_lm_kernels``). Tapering and bending
are added afterwards (:mod:`planner.perception.deformation`). ``_fit_many`` fits several clouds side
by side (one LM over all their hypotheses, sharing its per-iteration overhead), each as alone.

Figures: ``python -m benchmarks.bench_superquadric``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.spatial.transform import Rotation

from planner.errors import InputError
from planner.perception._fit_steps import _Cloud, _final, _flat_box, _prepare, _rank, _shorter_if_unseen
from planner.perception._lm import _feet
from planner.perception.deformation import _fit_deformation
from planner.perception.outliers import _inliers
from planner.perception.points import as_points
from planner.perception.superquadric import Superquadric, surface_distance
from planner.seeding import generator

__all__ = [
    "FitOptions",
    "SuperquadricFit",
    "fit_superquadric",
    "fit_superquadric_result",
    "fit_error",
    "pack_params",
    "unpack_params",
    "DEFORM_MODES",
]

#: Accepted values of ``deform``.
DEFORM_MODES = ("none", "taper", "bend", "auto")


@dataclass(frozen=True)
class SuperquadricFit:
    """A fitted superquadric and how well it fits.

    Attributes:
        superquadric: the fit.
        median_abs_distance: median distance of the inliers (weight > 0.5) to the surface, metres.
        noise_sigma: standard deviation of the inliers' residuals, metres.
        inlier_fraction: fraction of the points the outlier model takes for inliers (posterior > 0.5),
            in [0, 1]; 1 when it cannot tell (see ``_inliers``).
        deform: the deformation mode that was fitted ("none", "taper" or "bend").
    """

    superquadric: Superquadric
    median_abs_distance: float
    noise_sigma: float
    inlier_fraction: float
    deform: str


def fit_error(points, sq: Superquadric) -> float:
    """Median Euclidean distance of points to a superquadric's surface, metres: a cheap fit quality.

    Uses :func:`surface_distance` started at the radial foot points (about 1 ms for 1000 points).
    """
    return float(np.median(np.abs(surface_distance(points, sq, resolution=None, iterations=3))))


# --------------------------------------------------------------------------------------------------
# The flat parameter vector, used only at the optimiser boundary.


def pack_params(
    sq: Superquadric, deform: str = "none", base_rotation: np.ndarray | None = None
) -> np.ndarray:
    """Superquadric -> flat vector [scale(3), shape(2), rotvec(3), translation(3), taper(2)?, bend(2)?].

    The rotation vector is that of ``base_rotation.T @ sq.rotation`` (base default identity), so the
    optimiser can work near zero rotation. Taper is included for ``deform="taper"``, bend for "bend".
    """
    base = np.eye(3) if base_rotation is None else base_rotation
    parts = [sq.scale, sq.shape, _log_rotation(base.T @ sq.rotation), sq.translation]
    if deform == "taper":
        parts.append(sq.taper)
    elif deform == "bend":
        parts.append(sq.bend)
    return np.concatenate(parts)


def unpack_params(
    x: np.ndarray, deform: str = "none", base_rotation: np.ndarray | None = None
) -> Superquadric:
    """Inverse of :func:`pack_params`."""
    base = np.eye(3) if base_rotation is None else base_rotation
    extra = {}
    if deform == "taper":
        extra["taper"] = x[11:13]
    elif deform == "bend":
        extra["bend"] = x[11:13]
    return Superquadric(
        scale=x[0:3],
        shape=x[3:5],
        rotation=base @ Rotation.from_rotvec(x[5:8]).as_matrix(),
        translation=x[8:11],
        **extra,
    )


def _log_rotation(r: np.ndarray) -> np.ndarray:
    return Rotation.from_matrix(r).as_rotvec()


# --------------------------------------------------------------------------------------------------
# Initial hypotheses


# --------------------------------------------------------------------------------------------------
# Public entry points


def fit_superquadric(points, *, rng: np.random.Generator | int | None = None, **options) -> Superquadric:
    """Fit a superquadric to points; ``options``: :class:`FitOptions`' fields by name, or
    ``options=FitOptions(...)`` (see :func:`fit_superquadric_result`).

    Args:
        points: (N, 3) metres, at least 10 distinct, not collinear.
        rng: generator or seed for the subsample (default seed 0: same input, same fit).

    Returns:
        The fitted :class:`Superquadric`, in the points' frame.

    Raises:
        PointCloudError, UnitsError: bad points.
    """
    return fit_superquadric_result(points, rng=rng, **options).superquadric


@dataclass(frozen=True)
class FitOptions:
    """The options of a superquadric fit, stated once (``fit_superquadric(..., **options)`` takes
    them by name).

    Attributes:
        deform: "none" (default), "taper", "bend", or "auto" (the modes a score test at the
            undeformed fit supports are fitted, and the Bayesian information criterion picks among
            them and "none").
        outliers: use the Gaussian-uniform outlier model (EM weights); off, plain least squares.
        subsample: dense points used to rank the start hypotheses (1.5 times as many, drawn from
            all points, to rank the best one's switched twins).
        search_iterations: LM iterations of the search: a third for all 12 starts, the rest for
            the ``keep`` best.
        keep: hypotheses kept after the first third of the search.
        refine_iterations: LM iterations of the best hypothesis and its twins (radial residual).
        euclidean_iterations: final LM iterations on (near-)Euclidean point-to-surface distances.
        noise_bias: correct the final fit for the outward bias that isotropic noise gives least
            squares on curved surfaces (sigma^2 times the mean curvature).
        max_points: the final fit uses a random subset of this many points when there are more
            (its accuracy no longer improves much, its cost keeps growing); all are scored.
        min_scale: smallest semi-axis, metres.
        trim_unseen: when the points reach neither end of one of the fit's axes (a tube whose caps
            were not seen: nothing in the residuals bounds its length, and the fit tends to drift
            long), refit it with that length cut to the points' reach, and keep that fit if it
            explains the points about as well (see ``_shorter_if_unseen``).

    Raises:
        InputError: an unknown ``deform``, a count below 1 (``keep``, ``subsample``, ``max_points``,
            ``search_iterations``) or below 0 (the other iteration counts), or a ``min_scale`` that
            is not a positive number of metres.
    """

    deform: str = "none"
    outliers: bool = True
    subsample: int = 200
    search_iterations: int = 9
    keep: int = 1
    refine_iterations: int = 6
    euclidean_iterations: int = 3
    noise_bias: bool = True
    max_points: int = 2000
    min_scale: float = 1e-3
    trim_unseen: bool = True

    def __post_init__(self) -> None:
        if self.deform not in DEFORM_MODES:
            raise InputError(f"deform must be one of {DEFORM_MODES}; got {self.deform!r}")
        for name, low in (
            ("subsample", 1),
            ("search_iterations", 1),
            ("keep", 1),
            ("max_points", 1),
            ("refine_iterations", 0),
            ("euclidean_iterations", 0),
        ):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
                raise InputError(f"fit option {name} must be an integer >= {low}; got {value!r}")
        if not (np.isfinite(self.min_scale) and self.min_scale > 0):
            raise InputError(
                f"fit option min_scale must be a positive length in metres; got {self.min_scale!r}"
            )


def _fit_options(options: FitOptions | None, overrides: dict) -> FitOptions:
    """``options`` (default: the defaults) with ``overrides`` by name (TypeError for an unknown one)."""
    base = FitOptions() if options is None else options
    return replace(base, **overrides) if overrides else base


def fit_superquadric_result(
    points, *, rng: np.random.Generator | int | None = None, options: FitOptions | None = None, **overrides
) -> SuperquadricFit:
    """Fit a superquadric to points and report the fit's quality.

    Args:
        points: (N, 3) metres, at least 10 distinct, not collinear. A coplanar cloud fits as a flat
            box whose third semi-axis is ``min_scale``.
        rng: generator or seed for the subsample used to rank hypotheses (None: seed 0,
            :mod:`planner.seeding`).
        options: a :class:`FitOptions` (default: its defaults); ``overrides``: any of its fields by
            name, over ``options``.

    Returns:
        A :class:`SuperquadricFit`.

    Raises:
        PointCloudError, UnitsError: bad points. InputError: a bad option (see :class:`FitOptions`).
        TypeError: an unknown option name.
    """
    return _fit_points(as_points(points), rng=rng, options=_fit_options(options, overrides))


def _fit_points(
    pts: np.ndarray,
    *,
    rng: np.random.Generator | int | None = None,
    options: FitOptions | None = None,
    **overrides,
) -> SuperquadricFit:
    """:func:`fit_superquadric_result` of points (N, 3) float64 that ``as_points`` has already
    accepted, or a part of such a cloud (as in ``perceive``): validating again would cost ~2 ms a fit
    on 5,000 points."""
    return _fit_many([pts], rng=[generator(rng)], options=options, validated=True, **overrides)[0]


def _fit_many(
    clouds: list[np.ndarray],
    *,
    rng: np.random.Generator | int | None | list[np.random.Generator],
    deform: str | list[str] | None = None,
    options: FitOptions | None = None,
    validated: bool = False,
    **overrides,
) -> list[SuperquadricFit | None]:
    """:func:`fit_superquadric_result` of several clouds (each (N, 3) float64), side by side where they
    can be (one LM over all their hypotheses: the search and twins of clouds whose subsamples have the
    same sizes, the final fits of those whose final points do): each result is the one a fit of that
    cloud alone would give, with the same generator (``rng``: one a cloud, or one shared in the clouds'
    order, then with ``deform="none"`` only: a deformation fit draws after every cloud's subsamples) and
    ``deform`` (one, or one a cloud; default the options'). None for a cloud that ``as_points``
    refuses; ``validated``: the clouds are parts of a cloud ``as_points`` accepted and are taken as
    they are (see :func:`_fit_points`)."""
    o = _fit_options(options, overrides)
    n = len(clouds)
    if not isinstance(rng, list):
        rng = generator(rng)
    gens = rng if isinstance(rng, list) else [rng] * n
    modes = deform if isinstance(deform, list) else [o.deform if deform is None else deform] * n
    per_cloud = [replace(o, deform=m) for m in modes]  # each checked
    if not isinstance(rng, list) and any(m != "none" for m in modes):
        raise InputError("deformation fits of several clouds need one generator a cloud")
    out: list = [None] * n
    ready = []  # (index, points, cloud)
    for i, pts in enumerate(clouds):
        if not validated:
            try:
                pts = as_points(pts)
            except ValueError:
                continue
        flat = _flat_box(pts, o.min_scale)
        if flat is not None:
            out[i] = _report(flat, np.ones(len(pts)), surface_distance(pts, flat, resolution=64), "none")
            continue
        ready.append((i, pts, _prepare(pts, gens[i], o)))
    contenders = {}
    for group in _same_sizes(ready, lambda c: (len(c.sub), len(c.mid))):
        ranked = _rank([c for _, _, c in group], o)
        contenders.update({i: b for (i, _, _), b in zip(group, ranked, strict=True)})
    for group in _same_sizes(ready, lambda c: len(c.final)):
        cores = _final([c for _, _, c in group], [contenders[i] for i, _, _ in group], o)
        for (i, pts, cloud), core in zip(group, cores, strict=True):
            out[i] = _finish(pts, cloud, core, gens[i], per_cloud[i])
    return out


def _same_sizes(ready: list, key) -> list[list]:
    """``ready`` (index, points, cloud) grouped by ``key(cloud)``, in order of first appearance."""
    groups: dict = {}
    for item in ready:
        groups.setdefault(key(item[2]), []).append(item)
    return list(groups.values())


def _finish(
    pts: np.ndarray, cloud: _Cloud, core: tuple, gen: np.random.Generator, o: FitOptions
) -> SuperquadricFit:
    """Step 5 of the module docstring, the weights and distances of every point, the deformation, and
    the report, from a cloud's :func:`_final` result, with the cloud's options ``o``."""
    best, w, r, bias, model = core
    p, chosen, final, scale_bounds = cloud.p, cloud.chosen, cloud.final, cloud.bounds
    origin, unit = cloud.origin, cloud.unit
    if o.trim_unseen:
        shorter = _shorter_if_unseen(final, best, w, r + bias, model, scale_bounds, o)
        if shorter is not None:
            best, w, r, bias = shorter
    # Weights and distances of every point, without the noise-bias offset (a distance, whatever the
    # cloud's size): the final fit's own, and the others' where it used a subset.
    if chosen is None:
        r = r + bias
    else:
        rest = np.ones(len(p), dtype=bool)
        rest[chosen] = False
        r_all = np.empty((1, len(p)))
        r_all[:, chosen] = r + bias
        r_all[:, rest] = _feet(p[rest], best)[0]
        r = r_all
    w, _ = model.weights(r, best.sigma, best.w0)

    sq = Superquadric(
        scale=best.scale[0] * unit,
        shape=best.shape[0],
        rotation=best.rotation[0],
        translation=best.centre[0] * unit + origin,
    )
    weights, distances = w[0], r[0] * unit
    fitted = "none"
    if o.deform != "none":
        sq, fitted, known = _fit_deformation(pts, sq, weights, o.deform, o.min_scale, o.outliers, gen)
        if fitted != "none":
            distances = _distances(pts, sq, known)
            # Inliers within three robust standard deviations of the deformed surface.
            weights = (np.abs(distances) <= 3.0 * 1.4826 * np.median(np.abs(distances))).astype(float)
    return _report(sq, weights, distances, fitted)


def _distances(pts: np.ndarray, sq: Superquadric, known: tuple[np.ndarray, np.ndarray] | None) -> np.ndarray:
    """Euclidean distances (N,) of points (N, 3) to a superquadric, metres, with those the deformation
    fit already measured (indices, distances) filled in."""
    if known is None:
        return surface_distance(pts, sq, resolution=None, iterations=3)
    idx, d_known = known
    out = np.empty(len(pts))
    rest = np.ones(len(pts), dtype=bool)
    rest[idx] = False
    out[idx] = d_known
    if rest.any():
        out[rest] = surface_distance(pts[rest], sq, resolution=None, iterations=3)
    return out


def _report(sq: Superquadric, weights: np.ndarray, r: np.ndarray, deform: str) -> SuperquadricFit:
    """The fit and its quality from the points' (N,) distances to the surface, metres."""
    inl = _inliers(weights)
    return SuperquadricFit(
        superquadric=sq,
        median_abs_distance=float(np.median(np.abs(r[inl]))),
        noise_sigma=float(np.sqrt(np.mean(r[inl] ** 2))),
        inlier_fraction=float(inl.mean()),
        deform=deform,
    )
