"""Tapering and bending fitted onto an undeformed superquadric: a cheap test first, then a fast LM.

The model is that of :mod:`planner.perception.superquadric`: ``p = R bend(taper(q)) + t``, deformed
about the canonical z axis. :func:`_fit_deformation`, in normalised units: a score test at the
undeformed fit (one linearised Gauss-Newton step per mode and axis) fits a mode only if its predicted
fall of the residual sum of squares pays its BIC price and is at least ``_MIN_RSS_FALL``; bending is
also tried when the cloud curves and much of the undeformed surface has no points near it (a slab
spanning a C-shaped handle has small residuals). Each start (the linearised step; for a bend also
the circle through the cloud) runs a third of the LM on first-order Euclidean residuals, which keeps
thin tubes in the right basin; the best continues on radial residuals less the noise bias. "auto"
keeps what the BIC prefers among the fits whose surface the points support about as well as the
best-supported one's.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from planner.perception._batch import _Batch, _normalisation
from planner.perception._deformed import _GRAD_BOUNDS, _MAX_BEND, _N_BASE, _lm, _Noise, _residuals, _State
from planner.perception._lm import _feet, _feet_noise_bias
from planner.perception.outliers import _inliers
from planner.perception.superquadric import Superquadric, surface_distance

__all__ = ["DeformationEvidence", "FITTED_MODES", "circle_fit"]

#: Deformation modes that are fitted (``"auto"`` chooses among them and "none").
FITTED_MODES = ("taper", "bend")
#: Fraction of an undeformed fit's surface without points near it above which bending is tried.
_MAX_UNSUPPORTED = 0.2
#: A mode whose unsupported surface fraction exceeds the best mode's by more than this is not chosen.
_SUPPORT_MARGIN = 0.1


@dataclass(frozen=True)
class DeformationEvidence:
    """What the score test predicts for one deformation mode.

    Attributes:
        mode: "taper" or "bend".
        axis: the undeformed fit's axis (0, 1, 2) about which the deformation helps most.
        bic_gain: predicted fall of the BIC (n ln RSS + p ln n) if the mode were fitted; > 0 favours it.
        rss_ratio: predicted RSS with the deformation over RSS without, in (0, 1].
        coefficients: (2,) the linearised step: (kx, ky) for taper; (k cos alpha, k sin alpha) for a
            bend, 1/m.
    """

    mode: str
    axis: int
    bic_gain: float
    rss_ratio: float
    coefficients: np.ndarray


# --------------------------------------------------------------------------------------------------
# The score test and the starts


def _displacements(q: np.ndarray, scale: np.ndarray, mode: str, axis: int) -> np.ndarray:
    """First-order displacement fields (N, 3, 2) of a small deformation about canonical ``axis``:
    bending by (b1, b2) = k (cos alpha, sin alpha), or tapering by (kx, ky)."""
    perm = [(axis + 1) % 3, (axis + 2) % 3, axis]
    x, y, z = q[:, perm[0]], q[:, perm[1]], q[:, perm[2]]
    local = np.zeros((len(q), 3, 2))
    if mode == "bend":
        local[:, 0, 0] = local[:, 1, 1] = 0.5 * z**2
        local[:, 2, 0], local[:, 2, 1] = -x * z, -y * z
    else:
        local[:, 0, 0], local[:, 1, 1] = x * z / scale[axis], y * z / scale[axis]
    out = np.empty_like(local)
    out[:, perm] = local
    return out


def _evidence(p: np.ndarray, w: np.ndarray, st: _State) -> list[DeformationEvidence]:
    """Score test of every mode and axis at an undeformed state; the best axis of each mode."""
    r, jac, gnorm = _residuals(p, replace(st, deform=np.zeros(2)), "taper")
    scale = np.sqrt(w) / np.clip(gnorm, *_GRAD_BOUNDS)
    e, base = r * scale, jac[:, :_N_BASE] * scale[:, None]
    d = (p - st.centre) @ st.rotation
    # A zero taper leaves the points as they are; the centre's columns are -(R grad_q).
    grad_q = -(jac[:, 8:11] @ st.rotation)
    n = float(w.sum())

    # Least squares on the undeformed columns once (an orthonormal basis of their span, columns scaled
    # to unit norm and singular values cut as ``lstsq`` cuts them); each mode's two columns are then
    # regressed on what is left (Frisch-Waugh-Lovell: the same fit and coefficients as the full design).
    unit = base / np.maximum(np.linalg.norm(base, axis=0), 1e-300)
    u, sv, _ = np.linalg.svd(unit, full_matrices=False)
    cut = np.finfo(float).eps * max(unit.shape[0], unit.shape[1] + 2) * sv[0]  # lstsq's default cut
    span = u[:, sv > cut]
    e_rest = e - span @ (span.T @ e)
    rss0 = max(float(e_rest @ e_rest), 1e-30)

    def rss(feat: np.ndarray) -> tuple[float, np.ndarray]:
        norm = np.maximum(np.linalg.norm(feat, axis=0), 1e-300)
        rest = feat / norm
        rest = rest - span @ (span.T @ rest)
        # What the undeformed columns leave of the mode's, with directions they (nearly) span cut at
        # the same threshold as theirs (the whole design's rank cut).
        u2, s2, vt2 = np.linalg.svd(rest, full_matrices=False)
        keep = s2 > cut
        coef = vt2[keep].T @ ((u2[:, keep].T @ e_rest) / s2[keep])
        res = e_rest - rest @ coef
        return max(float(res @ res), 1e-30), coef / norm

    out = []
    for mode in FITTED_MODES:
        best = None
        for axis in range(3):
            feat = np.einsum("ni,nik->nk", grad_q, _displacements(d, st.scale, mode, axis)) * scale[:, None]
            rss1, coef = rss(feat)
            gain = n * np.log(rss0 / rss1) - 2.0 * np.log(max(n, 2.0))
            if best is None or gain > best.bic_gain:
                best = DeformationEvidence(mode, axis, float(gain), rss1 / rss0, coef[-2:])
        out.append(best)
    return out


def _on_axis(st: _State, axis: int) -> _State:
    """The state with its axes cyclically relabelled so that ``axis`` is z (and the exponents swapped
    when that changes which one shapes the z profile): the same shape when eps1 = eps2."""
    if axis == 2:
        return st
    order = [(axis + 1) % 3, (axis + 2) % 3, axis]
    return replace(st, scale=st.scale[order], shape=st.shape[::-1].copy(), rotation=st.rotation[:, order])


def _linear_start(st: _State, ev: DeformationEvidence) -> _State:
    """The start that the score test's Gauss-Newton step points to."""
    st = _on_axis(st, ev.axis)
    if ev.mode == "taper":
        return replace(st, deform=np.clip(ev.coefficients, -0.9, 0.9))
    k = float(np.hypot(*ev.coefficients))
    k = min(k, _MAX_BEND / max(st.scale[0], st.scale[1]))
    return replace(st, deform=np.array([k, float(np.arctan2(ev.coefficients[1], ev.coefficients[0]))]))


def circle_fit(x: np.ndarray, y: np.ndarray) -> tuple[float, float, float]:
    """Least-squares circle through the points (x, y), the algebraic (Kasa) fit, which a partial arc
    is enough for: centre x, centre y, radius (a torus arc's start here; a ring's centre in
    ``planner.grasping.contacts.ring_frame``)."""
    design = np.column_stack([2 * x, 2 * y, np.ones_like(x)])
    (cx, cy, c0), *_ = np.linalg.lstsq(design, x**2 + y**2, rcond=None)
    return float(cx), float(cy), float(np.sqrt(max(c0 + cx**2 + cy**2, 0.0)))


def _circle_start(p: np.ndarray) -> _State | None:
    """A bent tube from the circle through the cloud in its principal plane (a torus arc), or None
    when the cloud does not curve (the circle leaves more spread than the main axis does)."""
    centre = p.mean(axis=0)
    _, vecs = np.linalg.eigh(np.cov((p - centre).T))
    e1, e2, normal = vecs[:, 2], vecs[:, 1], vecs[:, 0]
    u, v, h = (p - centre) @ e1, (p - centre) @ e2, (p - centre) @ normal
    cu, cv, radius = circle_fit(u, v)
    rho = np.hypot(u - cu, v - cv) - radius
    # The circle must explain the cloud better than its main axis does (a rod fits a poor circle).
    if not np.isfinite(radius) or radius <= 0 or np.std(rho) > 0.7 * np.std(v):
        return None
    angle = np.arctan2(v - cv, u - cu)
    mean_dir = np.angle(np.mean(np.exp(1j * angle)))
    dev = np.angle(np.exp(1j * (angle - mean_dir)))
    lo, hi = np.quantile(dev, [0.01, 0.99])
    mid, half = mean_dir + 0.5 * (lo + hi), min(0.5 * (hi - lo), 0.95 * np.pi)
    outward = np.cos(mid) * e1 + np.sin(mid) * e2
    tangent = -np.sin(mid) * e1 + np.cos(mid) * e2
    a_in = max(float(np.sqrt(2.0) * np.std(rho)), 1e-3)
    a_out = max(float(np.sqrt(2.0) * np.std(h)), 1e-3)
    x_axis = -outward  # canonical x points at the arc's centre (alpha = 0)
    rot = np.column_stack([x_axis, np.cross(tangent, x_axis), tangent])
    origin = centre + cu * e1 + cv * e2 + radius * outward + float(np.mean(h)) * normal
    k = min(1.0 / radius, _MAX_BEND / max(a_in, a_out))
    return _State(
        scale=np.array([a_in, a_out, max(radius * half, 1e-3)]),
        shape=np.array([0.3, 1.0]),
        rotation=rot,
        centre=origin,
        deform=np.array([k, 0.0]),
    )


# --------------------------------------------------------------------------------------------------
# Public entry points


#: Points the deformed LM sees (a random subsample), and its iterations per fit (a third for each
#: start, the rest for the best).
_SUBSAMPLE = 500
_ITERATIONS = 15
_FIRST_ITERATIONS = max(1, _ITERATIONS // 3)
#: Inliers (a random subset) scored by the score test, the support and the BIC.
_BIC_POINTS = 1000
#: For "auto", the least predicted relative fall of the residual sum of squares (besides a BIC gain)
#: for which a mode is fitted: a statistically real but small gain is not worth a fit's time.
_MIN_RSS_FALL = 0.1


@dataclass(frozen=True)
class _Problem:
    """A deformed fit's data in normalised units (``_normalisation`` of the cloud): the points the LM
    sees (a random subsample, shuffled: its head seeds the starts), the noise model it starts from
    and the semi-axes' bounds; ``origin`` (3,) m and ``unit`` m turn its units back into metres."""

    points: np.ndarray
    noise: _Noise
    scale_bounds: tuple[float, float]
    origin: np.ndarray
    unit: float


def _fit_deformation(
    pts: np.ndarray,
    sq0: Superquadric,
    weights: np.ndarray,
    deform: str,
    min_scale: float,
    outliers: bool,
    rng: np.random.Generator,
) -> tuple[Superquadric, str, tuple[np.ndarray, np.ndarray] | None]:
    """Add tapering or bending to an undeformed fit; "auto" keeps what the BIC prefers among the fits
    whose surface the points support about as well as the best one's (of the warranted modes, only
    the one whose starts went best is fitted to the end).

    Args:
        pts: (N, 3) metres, the cloud of the undeformed fit.
        sq0: the undeformed fit.
        weights: (N,) its inlier probabilities.
        deform: "taper", "bend" or "auto" ("auto" fits only the modes the score test supports, see
            :data:`_MIN_RSS_FALL`).
        min_scale: smallest semi-axis, metres.
        outliers: use the Gaussian-uniform outlier model.
        rng: generator for the subsamples.

    Returns:
        The chosen superquadric (metres), its mode ("none", "taper" or "bend") and the Euclidean
        distances (``surface_distance``, 3 iterations) to the chosen surface of the points it scored,
        when it measured them: (indices (M,), distances (M,) m; those of the points after normalising
        and back, the same to rounding), else None.
    """
    origin, unit = _normalisation(pts)
    p = (pts - origin) / unit
    size = np.maximum(np.ptp(p, axis=0), min_scale / unit)
    problem = _Problem(
        points=p[rng.permutation(len(p))[:_SUBSAMPLE]],
        noise=_Noise(np.nan, 0.1 if outliers else 0.0, box_volume=float(np.prod(size)), enabled=outliers),
        scale_bounds=(min_scale / unit, 2.0 * float(size.max())),
        origin=origin,
        unit=unit,
    )
    inl_idx = np.flatnonzero(_inliers(weights))
    if len(inl_idx) > _BIC_POINTS:
        inl_idx = inl_idx[rng.choice(len(inl_idx), size=_BIC_POINTS, replace=False)]
    score, st0 = p[inl_idx], _to_state(sq0, origin, unit)
    scored_m = score * unit + origin  # pts[inl_idx] to rounding
    evidence = {ev.mode: ev for ev in _evidence(score, np.ones(len(score)), st0)}
    support = _Support(scored_m, rng) if deform == "auto" else None
    circle = _circle_start(score) if deform in ("bend", "auto") else None
    modes, unsupported = _modes(deform, evidence, support, circle, sq0)
    circles = {"bend": [circle]} if circle is not None else {}  # a bend's second start
    starts = {m: [_linear_start(st0, evidence[m]), *circles.get(m, [])] for m in modes}
    fits = {"none": sq0, **_fitted(problem, starts, deform == "auto")}
    if deform != "auto":
        return fits[deform], deform, None
    if len(fits) == 1:
        return sq0, "none", None
    return _choose(fits, support, unsupported, scored_m, inl_idx)


def _modes(
    deform: str, evidence: dict, support, circle: _State | None, sq0: Superquadric
) -> tuple[list, dict]:
    """The modes to fit: ``deform``, or for "auto" those the score test warrants, and "bend" too when
    the cloud curves (``circle`` is its bent start) and much of the undeformed fit's surface has no
    points near it; and the unsupported surface fractions measured on the way (mode -> fraction)."""
    modes = [m for m in FITTED_MODES if deform == m or (deform == "auto" and _warranted(evidence[m]))]
    unsupported = {}
    if support is not None and "bend" not in modes and circle is not None:
        unsupported["none"] = support.unsupported(sq0)
        if unsupported["none"] > _MAX_UNSUPPORTED:
            modes.append("bend")  # a curved part the undeformed fit spans with surface where there is none
    return modes, unsupported


def _fitted(problem: _Problem, starts: dict, auto: bool) -> dict:
    """The fit (metres) of every mode from its starts (mode -> list of ``_State``); with ``auto``, of
    the mode whose starts went best only."""
    runs = {mode: _start_runs(problem, states, mode) for mode, states in starts.items()}
    if auto and len(runs) > 1:
        keep = min(runs, key=lambda m: _spread(runs[m]))
        runs = {keep: runs[keep]}
    return {
        mode: _to_superquadric(_finish(problem, run, mode), mode, problem.origin, problem.unit)
        for mode, run in runs.items()
    }


def _choose(fits: dict, support: _Support, unsupported: dict, score: np.ndarray, score_idx: np.ndarray):
    """The fit "auto" keeps: the BIC's choice (of the points' Euclidean distances) among the fits whose
    surface the points support about as well as the best one's (``_SUPPORT_MARGIN``); a surface where
    there are no points (a slab spanning a C-shaped handle) is ruled out by its support, which the BIC
    cannot see. Returns what :func:`_fit_deformation` does."""
    n = len(score)
    distances = {}

    def bic(mode: str) -> float:
        distances[mode] = r = surface_distance(score, fits[mode], resolution=None, iterations=3)
        return n * np.log(max(float(np.mean(r**2)), 1e-30)) + (_N_BASE + (mode != "none") * 2) * np.log(n)

    for mode, sq in fits.items():
        if mode not in unsupported:
            unsupported[mode] = support.unsupported(sq)
    best = min(unsupported.values())
    eligible = [mode for mode in fits if unsupported[mode] <= best + _SUPPORT_MARGIN]
    choice = eligible[0] if len(eligible) == 1 else min(eligible, key=bic)
    known = (score_idx, distances[choice]) if choice in distances else None
    return fits[choice], choice, known


def _warranted(ev: DeformationEvidence) -> bool:
    return ev.bic_gain > 0 and ev.rss_ratio < 1.0 - _MIN_RSS_FALL


class _Support:
    """How much of a fitted surface has data near it: surface samples farther than ``radius`` (three
    times the points' spacing, the median distance to the nearest neighbour) from every point are
    unsupported. The tree and radius are built on first use (most parts never ask)."""

    def __init__(self, pts: np.ndarray, rng: np.random.Generator, n_samples: int = 300):
        self.pts = pts
        self.rng = rng
        self.n_samples = n_samples
        self._tree = None

    def _built(self):
        if self._tree is None:
            from scipy.spatial import cKDTree

            self._tree = cKDTree(self.pts)
            nn, _ = self._tree.query(self.pts, k=2)
            self.radius = 3.0 * float(np.median(nn[:, 1]))
        return self._tree

    def unsupported(self, sq: Superquadric) -> float:
        """Fraction (0..1) of the surface (by area) farther than ``radius`` from the points, from
        ``n_samples`` fresh random surface samples."""
        tree = self._built()
        d, _ = tree.query(sq.sample_surface(self.n_samples, self.rng, resolution=24))
        return float(np.mean(d > self.radius))


def _start_runs(problem: _Problem, starts: list, mode: str, start_points: int = 250) -> tuple:
    """Each start for a third of the iterations on the first ``start_points`` of the (random)
    subsample, first-order residuals; returns the best run (state, noise, residuals) by
    :func:`_spread`."""
    p = problem.points[:start_points]
    runs = []
    for st in starts:
        r0 = _residuals(p, st, mode)[0]
        noise = replace(problem.noise, sigma=max(float(np.sqrt(np.median(r0**2))) * 1.4826, 1e-3))
        runs.append(_lm(p, st, noise, mode, problem.scale_bounds, _FIRST_ITERATIONS))
    return min(runs, key=_spread)


def _spread(run: tuple) -> float:
    """Median |first-order residual| of a start's run: how starts (and modes) are compared."""
    return float(np.median(np.abs(run[2])))


def _finish(problem: _Problem, run: tuple, mode: str) -> _State:
    """A start's run (of :func:`_start_runs`) continued for the rest of the iterations on all the
    problem's points, radial residuals less the noise bias."""
    st, nz, _ = run
    p, rest = problem.points, _ITERATIONS - _FIRST_ITERATIONS
    bias = _noise_bias_of(p, st, mode, nz.sigma)
    return _lm(p, st, nz, mode, problem.scale_bounds, rest, bias=bias, first_order=False)[0]


def _noise_bias_of(p: np.ndarray, st: _State, mode: str, sigma: float) -> np.ndarray:
    """Expected signed distance (N,) of noisy points to the true surface, sigma^2 times the mean
    curvature of the undeformed cross-section at their foot points (isotropic noise pushes points out
    of convex surfaces, which plain least squares follows); the bend's own curvature is left out."""
    q = Superquadric(st.scale, st.shape, st.rotation, st.centre, **{mode: st.deform}).to_canonical(p)
    b = _Batch(
        st.scale[None], st.shape[None], np.eye(3)[None], np.zeros((1, 3)), np.full(1, sigma), np.zeros(1)
    )
    return _feet_noise_bias(_feet(q, b)[1], b)[0]


def _to_state(sq: Superquadric, origin: np.ndarray, unit: float) -> _State:
    return _State(
        scale=sq.scale / unit,
        shape=sq.shape.copy(),
        rotation=sq.rotation.copy(),
        centre=(sq.translation - origin) / unit,
        deform=np.zeros(2),
    )


def _to_superquadric(st: _State, mode: str, origin: np.ndarray, unit: float) -> Superquadric:
    extra = {"bend": [st.deform[0] / unit, st.deform[1]]} if mode == "bend" else {"taper": st.deform}
    return Superquadric(
        scale=st.scale * unit,
        shape=st.shape,
        rotation=st.rotation,
        translation=st.centre * unit + origin,
        **extra,
    )
