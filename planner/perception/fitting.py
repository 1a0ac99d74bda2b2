"""Fitting a superquadric to points (§3.3): multi-hypothesis Levenberg-Marquardt with an outlier model.

Pipeline of :func:`fit_superquadric_result` (undeformed model, all in normalised units):

1. A flat, coplanar cloud encloses nothing to fit a closed surface to: it becomes a flat box directly.
2. A subsample of dense points (k-th neighbour distance, which keeps scattered outliers out) gives
   12 start hypotheses: each principal axis as z, each also turned 45 degrees about z, each boxy and
   round. All run a few LM iterations together on the signed radial distance (cheap, analytic
   Jacobian, batched over hypotheses); the best by mixture likelihood runs a few more.
3. Its "switched" twins (after EMS: eps2 -> 2 - eps2 with a 45 degree turn, which maps squares onto
   diamonds, and the two relabellings of the axes) are refined beside it on a larger subsample and
   told apart by the likelihood of their (near-)Euclidean point-to-surface distances.
4. The winner is refined on all points (up to ``max_points``) on those Euclidean distances (closest
   points by tangent-plane steps from the radial foot point, implicit-function Jacobian), corrected
   for the outward bias that isotropic noise gives least squares on curved surfaces.

Every LM iteration re-weights the points by the EM step of a Gaussian-uniform mixture (EMS, Liu et
al., CVPR 2022): an inlier's residual is Gaussian, an outlier is uniform over the cloud's bounding box.
Tapering and bending (``deform``) are added afterwards with a finite-difference LM on the flat
parameter vector of :func:`pack_params` / :func:`unpack_params`.

Figures: ``python -m benchmarks.bench_superquadric`` (see its docstring for the protocol).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import partial

import numpy as np
from scipy.spatial import cKDTree

from planner.errors import InputError
from planner.perception.points import as_points
from planner.perception.superquadric import Superquadric, surface_distance

__all__ = [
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
#: Bounds of the shape exponents while fitting.
EPS_BOUNDS = (0.1, 2.0)
#: Shape exponents the hypotheses start from: round and boxy.
_EPS_STARTS = ((1.0, 1.0), (0.3, 0.3))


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

_N_BASE = 11  # scale (3), shape (2), rotation vector (3), translation (3)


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
        scale=x[0:3], shape=x[3:5], rotation=base @ _exp_rotation(x[5:8]), translation=x[8:11], **extra
    )


def _exp_rotation(w: np.ndarray) -> np.ndarray:
    """Rotation matrices from rotation vectors, (..., 3) -> (..., 3, 3) (Rodrigues)."""
    w = np.asarray(w, dtype=float)
    theta = np.linalg.norm(w, axis=-1)[..., None, None]
    k = np.zeros(w.shape[:-1] + (3, 3))
    k[..., 0, 1], k[..., 0, 2], k[..., 1, 2] = -w[..., 2], w[..., 1], -w[..., 0]
    k = k - np.swapaxes(k, -1, -2)
    small = theta < 1e-8
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0, np.sin(safe) / safe)
    b = np.where(small, 0.5, (1.0 - np.cos(safe)) / safe**2)
    return np.eye(3) + a * k + b * (k @ k)


def _log_rotation(r: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(r).as_rotvec()


# --------------------------------------------------------------------------------------------------
# Batched radial residual and its analytic Jacobian (undeformed model)


@dataclass
class _Batch:
    """H hypotheses in normalised units: scale (H, 3), shape (H, 2), rotation (H, 3, 3), centre (H, 3),
    and each one's noise model: inlier residual sigma (H,) and outlier fraction w0 (H,), NaN if unknown."""

    scale: np.ndarray
    shape: np.ndarray
    rotation: np.ndarray
    centre: np.ndarray
    sigma: np.ndarray
    w0: np.ndarray

    def take(self, idx) -> _Batch:
        return _Batch(*(x[idx] for x in _fields(self)))

    def where(self, mask: np.ndarray, other: _Batch) -> _Batch:
        """Hypotheses of ``other`` where mask (H,) is True, of self elsewhere."""
        return _Batch(
            *(
                np.where(mask.reshape((-1,) + (1,) * (x.ndim - 1)), y, x)
                for x, y in zip(_fields(self), _fields(other), strict=True)
            )
        )


@dataclass
class _LogF:
    """log F and its parts at canonical points (H, N): lx, ly = log (x/a1)^(2/e2), log (y/a2)^(2/e2);
    lz = log (z/a3)^(2/e1); la = log(e^lx + e^ly); lg = (e2/e1) la; lf = log F = log(e^lg + e^lz);
    the shares ux = e^(lx - la), uy = e^(ly - la), wg = e^(lg - lf), wz = e^(lz - lf)."""

    lx: np.ndarray
    ly: np.ndarray
    lz: np.ndarray
    la: np.ndarray
    lg: np.ndarray
    lf: np.ndarray
    ux: np.ndarray
    uy: np.ndarray
    wg: np.ndarray
    wz: np.ndarray


def _log_sum(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """log(e^x + e^y) and the shares e^x, e^y of the sum, with one exp and one log1p."""
    t = np.exp(-np.abs(x - y))
    inv = 1.0 / (1.0 + t)
    x_big = x >= y
    return np.maximum(x, y) + np.log1p(t), np.where(x_big, inv, t * inv), np.where(x_big, t * inv, inv)


def _log_f(q: np.ndarray, b: _Batch) -> _LogF:
    e1, e2 = b.shape[:, 0:1], b.shape[:, 1:2]
    lsq = 2.0 * (np.log(np.maximum(np.abs(q), 1e-150)) - np.log(b.scale)[:, None, :])
    lx, ly, lz = lsq[..., 0] / e2, lsq[..., 1] / e2, lsq[..., 2] / e1
    la, ux, uy = _log_sum(lx, ly)
    lg = (e2 / e1) * la
    lf, wg, wz = _log_sum(lg, lz)
    return _LogF(lx, ly, lz, la, lg, lf, ux, uy, wg, wz)


def _dlogf_dq(q: np.ndarray, t: _LogF, b: _Batch) -> np.ndarray:
    """Gradient of log F with respect to canonical points, (H, N, 3)."""
    two_e1 = 2.0 / b.shape[:, 0:1]
    safe = np.where(np.abs(q) < 1e-150, 1e-150, q)
    share = np.stack([t.wg * t.ux, t.wg * t.uy, t.wz], -1)
    return two_e1[..., None] * share / safe


def _dlogf_dshape(t: _LogF, b: _Batch) -> np.ndarray:
    """Derivatives of log F with respect to (a1, a2, a3, e1, e2) at fixed canonical points, (H, N, 5)."""
    a = b.scale[:, None, :]
    e1 = b.shape[:, 0:1]
    wg, wz, ux, uy = t.wg, t.wz, t.ux, t.uy
    two_e1 = 2.0 / e1
    return np.stack(
        [
            -two_e1 * wg * ux / a[..., 0],
            -two_e1 * wg * uy / a[..., 1],
            -two_e1 * wz / a[..., 2],
            -(wg * t.lg + wz * t.lz) / e1,
            wg * (t.la - ux * t.lx - uy * t.ly) / e1,
        ],
        -1,
    )


def _residual(p: np.ndarray, b: _Batch, *, jacobian: bool) -> tuple[np.ndarray, np.ndarray | None]:
    """Radial residuals (H, N) of points p (N, 3) and, optionally, the Jacobian (H, N, 11).

    Jacobian columns: d/d scale (3), d/d shape (2), d/d local rotation vector (3), d/d centre (3).
    """
    q = (p[None] - b.centre[:, None, :]) @ b.rotation
    t = _log_f(q, b)
    e1 = b.shape[:, 0:1]
    norm_q = np.sqrt((q * q).sum(axis=-1))
    big_e = np.exp(-0.5 * e1 * t.lf)
    r = norm_q * (1.0 - big_e)
    if not jacobian:
        return r, None
    c = norm_q * big_e * (0.5 * e1)  # dr / d log F
    g = (1.0 - big_e)[..., None] * q / np.maximum(norm_q, 1e-300)[..., None] + c[..., None] * _dlogf_dq(
        q, t, b
    )
    jac = np.empty(r.shape + (11,))
    jac[..., 0:5] = c[..., None] * _dlogf_dshape(t, b)
    jac[..., 3] += 0.5 * norm_q * big_e * t.lf
    jac[..., 5:8] = np.cross(g, q)
    jac[..., 8:11] = -(g @ np.swapaxes(b.rotation, 1, 2))
    return r, jac


def _project(x: np.ndarray, b: _Batch) -> tuple[np.ndarray, _LogF]:
    """Radial projection (H, N, 3) of canonical points onto the surface, and log F's parts there.

    Scaling a point by lambda shifts lx, ly by (2/e2) log lambda and lz, lg, lf by (2/e1) log lambda
    and leaves the shares alone, so the parts at the projection come without another evaluation.
    """
    t = _log_f(x, b)
    e1, e2 = b.shape[:, 0:1], b.shape[:, 1:2]
    s = x * np.exp(-0.5 * e1 * t.lf)[..., None]
    shift = t.lf * (e1 / e2)
    return s, _LogF(
        t.lx - shift,
        t.ly - shift,
        t.lz - t.lf,
        t.la - shift,
        t.lg - t.lf,
        np.zeros_like(t.lf),
        t.ux,
        t.uy,
        t.wg,
        t.wz,
    )


def _unit_normal(s: np.ndarray, t: _LogF, b: _Batch) -> tuple[np.ndarray, np.ndarray]:
    """Unit outward normals (H, N, 3) at canonical points and |grad log F| (H, N, 1)."""
    grad = _dlogf_dq(s, t, b)
    gnorm = np.maximum(np.linalg.norm(grad, axis=-1, keepdims=True), 1e-300)
    return grad / gnorm, gnorm


def _foot_points(q: np.ndarray, b: _Batch, iterations: int) -> tuple[np.ndarray, _LogF]:
    """Approximate closest surface points (H, N, 3) to canonical points q, and log F's parts there:
    the radial foot point, refined by steps to the foot on the tangent plane, each re-projected
    radially onto the surface (a step that does not bring the point closer is not taken)."""
    s, t = _project(q, b)
    dist = ((q - s) ** 2).sum(axis=-1)
    for _ in range(iterations):
        n, _ = _unit_normal(s, t, b)
        s_new, t_new = _project(q - ((q - s) * n).sum(axis=-1, keepdims=True) * n, b)
        d_new = ((q - s_new) ** 2).sum(axis=-1)
        better = d_new < dist
        s = np.where(better[..., None], s_new, s)
        t = _LogF(*(np.where(better, u, v) for u, v in zip(_log_fields(t_new), _log_fields(t), strict=True)))
        dist = np.where(better, d_new, dist)
    return s, t


def _log_fields(t: _LogF) -> tuple[np.ndarray, ...]:
    return t.lx, t.ly, t.lz, t.la, t.lg, t.lf, t.ux, t.uy, t.wg, t.wz


def _euclidean_residual(
    p: np.ndarray, b: _Batch, *, jacobian: bool, iterations: int = 2, bias: np.ndarray | float = 0.0
) -> tuple[np.ndarray, np.ndarray | None]:
    """Signed distances (H, N) of points to the tangent plane at their approximate closest surface
    point, less ``bias`` (H, N), and, optionally, the Jacobian (H, N, 11) (the implicit-function
    derivative d(log F) / |grad log F|)."""
    q = (p[None] - b.centre[:, None, :]) @ b.rotation
    s, t = _foot_points(q, b, iterations)
    n, gnorm = _unit_normal(s, t, b)
    r = ((q - s) * n).sum(axis=-1) - bias
    if not jacobian:
        return r, None
    jac = np.empty(r.shape + (11,))
    jac[..., 0:5] = _dlogf_dshape(t, b) / gnorm
    jac[..., 5:8] = np.cross(n, s)
    jac[..., 8:11] = -(n @ np.swapaxes(b.rotation, 1, 2))
    return r, jac


def _step(b: _Batch, delta: np.ndarray, scale_bounds: tuple[float, float]) -> _Batch:
    return _Batch(
        scale=np.clip(b.scale + delta[:, 0:3], *scale_bounds),
        shape=np.clip(b.shape + delta[:, 3:5], *EPS_BOUNDS),
        rotation=b.rotation @ _exp_rotation(delta[:, 5:8]),
        centre=b.centre + delta[:, 8:11],
        sigma=b.sigma,
        w0=b.w0,
    )


def _noise_bias(p: np.ndarray, b: _Batch, step: float = 1e-5) -> np.ndarray:
    """Expected signed distance (H, N) of noisy points to the true surface: sigma^2 times the mean
    curvature at their foot points (isotropic noise pushes points out of convex surfaces on average,
    so plain least squares inflates them). Capped at sigma / 2 where the surface curves on the scale
    of the noise (sharp edges), which the second-order expansion does not describe."""
    q = (p[None] - b.centre[:, None, :]) @ b.rotation
    s, _ = _foot_points(q, b, 2)

    def unit_normal(x):
        g = _dlogf_dq(x, _log_f(x, b), b)
        return g / np.maximum(np.linalg.norm(g, axis=-1, keepdims=True), 1e-300)

    n0 = unit_normal(s)
    div = np.zeros(s.shape[:-1])
    for k in range(3):
        dq = np.zeros(3)
        dq[k] = step
        div += (unit_normal(s + dq)[..., k] - n0[..., k]) / step
    sigma = b.sigma[:, None]
    return np.clip(0.5 * sigma**2 * div, -0.5 * sigma, 0.5 * sigma)


# --------------------------------------------------------------------------------------------------
# The Gaussian-uniform outlier model


@dataclass(frozen=True)
class _OutlierModel:
    """Mixture of a Gaussian residual (inliers, spread over the surface) and a uniform box (outliers).

    Attributes:
        box_volume: volume of the cloud's bounding box, normalised units cubed.
        surface_area: area the inliers spread over, normalised units squared; one value for all
            hypotheses, so that their likelihoods differ by their residuals only.
        sigma_min: floor of the inlier residual's standard deviation, normalised units.
        enabled: if False every point is an inlier.
    """

    box_volume: float
    surface_area: float
    sigma_min: float
    enabled: bool

    def weights(self, r: np.ndarray, sigma: np.ndarray, w0: np.ndarray):
        """E-step: inlier probabilities (H, N) and the mixture's negative log-likelihood (H,)."""
        s = sigma[:, None]
        p_in = (
            (1.0 - w0[:, None]) * np.exp(-0.5 * (r / s) ** 2) / (np.sqrt(2 * np.pi) * s * self.surface_area)
        )
        if not self.enabled:
            return np.ones_like(r), -np.log(np.maximum(p_in, 1e-300)).sum(axis=1)
        p_out = w0[:, None] / self.box_volume
        total = p_in + p_out
        return p_in / total, -np.log(total).sum(axis=1)

    def score(self, r: np.ndarray, em_iterations: int = 5) -> np.ndarray:
        """Mixture NLL (H,) of fixed residuals (H, N), after a few EM updates of sigma and w0."""
        h = len(r)
        sigma = np.maximum(np.sqrt(np.mean(r**2, axis=1)), self.sigma_min)
        w0 = np.full(h, 0.1 if self.enabled else 0.0)
        for _ in range(em_iterations):
            w, nll = self.weights(r, sigma, w0)
            sigma, w0 = self.update(r, w)
        return self.weights(r, sigma, w0)[1]

    def update(self, r: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """M-step for the noise: sigma (H,) and outlier fraction w0 (H,)."""
        sigma = np.sqrt((w * r**2).sum(axis=1) / np.maximum(w.sum(axis=1), 1e-12))
        w0 = np.clip(1.0 - w.mean(axis=1), 1e-3, 0.5) if self.enabled else np.zeros(len(r))
        return np.maximum(sigma, self.sigma_min), w0


def _ellipsoid_area(scale: np.ndarray) -> np.ndarray:
    """Surface area of ellipsoids (Knud Thomsen's approximation), (H, 3) -> (H,)."""
    p = 1.6075
    ap = scale**p
    return 4 * np.pi * ((ap[:, 0] * ap[:, 1] + ap[:, 0] * ap[:, 2] + ap[:, 1] * ap[:, 2]) / 3) ** (1 / p)


def _lm(
    p: np.ndarray,
    b: _Batch,
    model: _OutlierModel,
    *,
    iterations: int,
    scale_bounds: tuple[float, float],
    residual=_residual,
    tol: float = 1e-8,
) -> tuple[_Batch, np.ndarray, np.ndarray, np.ndarray]:
    """Weighted LM with EM re-weighting each iteration, all hypotheses at once.

    The noise model (sigma, w0) starts from the batch's where known (so that a later stage does not
    first take the outliers for inliers), else from the residuals' RMS and w0 = 0.1.

    Returns the batch (with its noise model), the mixture NLL (H,), the weights (H, N) and the
    residuals (H, N).
    """
    h = len(b.scale)
    r, jac = residual(p, b, jacobian=True)
    sigma = np.where(np.isnan(b.sigma), np.maximum(np.sqrt(np.mean(r**2, axis=1)), model.sigma_min), b.sigma)
    w0 = np.where(np.isnan(b.w0), 0.1, b.w0) if model.enabled else np.zeros(h)
    lam = np.full(h, 1e-3)
    eye = np.eye(11)
    for _ in range(iterations):
        w, _ = model.weights(r, sigma, w0)
        sigma, w0 = model.update(r, w)
        cost = (w * r**2).sum(axis=1)
        jw = jac * w[..., None]
        jwt = np.swapaxes(jw, 1, 2)
        jtj = jwt @ jac
        jtr = (jwt @ r[..., None])[..., 0]
        diag = np.einsum("hii->hi", jtj)
        lhs = jtj + (lam[:, None] * np.maximum(diag, 1e-12))[:, :, None] * eye
        delta = -np.linalg.solve(lhs, jtr[..., None])[..., 0]
        trial = _step(b, delta, scale_bounds)
        r_t, jac_t = residual(p, trial, jacobian=True)
        cost_t = (w * r_t**2).sum(axis=1)
        ok = cost_t < cost
        b = b.where(ok, trial)
        r = np.where(ok[:, None], r_t, r)
        jac = np.where(ok[:, None, None], jac_t, jac)
        lam = np.clip(np.where(ok, lam * 0.3, lam * 10.0), 1e-9, 1e9)
        done = (ok & (cost - cost_t <= tol * cost)) | (cost <= 1e-24 * p.shape[0]) | (lam >= 1e8)
        if done.all():
            break
    w, nll = model.weights(r, sigma, w0)
    b.sigma, b.w0 = sigma, w0
    return b, nll, w, r


# --------------------------------------------------------------------------------------------------
# Initial hypotheses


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
    dist, _ = cKDTree(p, balanced_tree=False, compact_nodes=False).query(pool, k=k + 1)
    kth = dist[:, -1]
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
    c45 = np.sqrt(0.5)
    turn = np.array([[c45, -c45, 0.0], [c45, c45, 0.0], [0.0, 0.0, 1.0]])
    rotations = []
    for perm in ((1, 2, 0), (2, 0, 1), (0, 1, 2)):  # cyclic: stays right-handed
        r = vecs[:, perm]
        rotations += [r, r @ turn]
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
    c45 = np.sqrt(0.5)
    turn = np.array([[c45, -c45, 0.0], [c45, c45, 0.0], [0.0, 0.0, 1.0]])
    e2 = b.shape[:, 1]
    radius = 0.5 * (b.scale[:, 0] + b.scale[:, 1]) * 2.0 ** (0.5 * (1.0 - e2))
    scale = np.column_stack([radius, radius, b.scale[:, 2]])
    shape = np.column_stack([b.shape[:, 0], np.clip(2.0 - e2, *EPS_BOUNDS)])
    return _Batch(scale, shape, b.rotation @ turn, b.centre.copy(), b.sigma.copy(), b.w0.copy())


def _search(
    sub: np.ndarray, starts: _Batch, model: _OutlierModel, scale_bounds, iterations: int, keep: int
) -> _Batch:
    """Successive halving over hypotheses on a subsample; returns the best (a batch of one)."""
    short = max(1, iterations // 3)
    b, nll, _, _ = _lm(sub, starts, model, iterations=short, scale_bounds=scale_bounds, tol=1e-4)
    b = b.take(np.argsort(nll)[:keep])
    b, nll, _, _ = _lm(sub, b, model, iterations=iterations - short, scale_bounds=scale_bounds, tol=1e-4)
    best = b.take([int(np.argmin(nll))])
    return best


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


def _concat(*batches: _Batch) -> _Batch:
    return _Batch(*(np.concatenate(parts) for parts in zip(*(_fields(x) for x in batches), strict=True)))


def _fields(b: _Batch) -> tuple[np.ndarray, ...]:
    return b.scale, b.shape, b.rotation, b.centre, b.sigma, b.w0


# --------------------------------------------------------------------------------------------------
# Public entry points


def fit_superquadric(points, *, rng: np.random.Generator | int | None = None, **options) -> Superquadric:
    """Fit a superquadric to points; see :func:`fit_superquadric_result` for the options.

    Args:
        points: (N, 3) metres, at least 10 distinct, not collinear.
        rng: generator or seed for the subsample (default seed 0: same input, same fit).

    Returns:
        The fitted :class:`Superquadric`, in the points' frame.

    Raises:
        PointCloudError, UnitsError: bad points.
    """
    return fit_superquadric_result(points, rng=rng, **options).superquadric


def fit_superquadric_result(
    points,
    *,
    rng: np.random.Generator | int | None = None,
    deform: str = "none",
    outliers: bool = True,
    subsample: int = 200,
    search_iterations: int = 9,
    keep: int = 1,
    refine_iterations: int = 6,
    euclidean_iterations: int = 3,
    noise_bias: bool = True,
    max_points: int = 2000,
    min_scale: float = 1e-3,
) -> SuperquadricFit:
    """Fit a superquadric to points and report the fit's quality.

    Args:
        points: (N, 3) metres, at least 10 distinct, not collinear. A coplanar cloud fits as a flat
            box whose third semi-axis is ``min_scale``.
        rng: generator or seed for the subsample used to rank hypotheses (default seed 0).
        deform: "none" (default), "taper", "bend", or "auto" (whichever of the three the
            Bayesian information criterion prefers).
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

    Returns:
        A :class:`SuperquadricFit`.

    Raises:
        PointCloudError, UnitsError: bad points. InputError: unknown ``deform``.
    """
    pts = as_points(points)
    if deform not in DEFORM_MODES:
        raise InputError(f"deform must be one of {DEFORM_MODES}; got {deform!r}")
    gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(0 if rng is None else rng)
    flat = _flat_box(pts, min_scale)
    if flat is not None:
        return _report(flat, np.ones(len(pts)), surface_distance(pts, flat, resolution=64), "none")

    # Work in normalised units: centred on the centroid, unit RMS radius.
    origin = pts.mean(axis=0)
    unit = float(np.sqrt(np.mean(np.sum((pts - origin) ** 2, axis=1))))
    p = (pts - origin) / unit
    lo, hi = p.min(axis=0), p.max(axis=0)
    scale_bounds = (min_scale / unit, 2.0 * float(np.max(hi - lo)))
    sub = _dense_sample(p, subsample, gen)
    starts = _hypotheses(sub, scale_bounds)
    model = _OutlierModel(
        box_volume=float(np.prod(np.maximum(hi - lo, scale_bounds[0]))),
        surface_area=float(_ellipsoid_area(starts.scale[:1])[0]),
        sigma_min=2e-3,
        enabled=outliers,
    )

    n_mid = int(1.5 * subsample)
    mid = p if len(p) <= n_mid else p[gen.choice(len(p), size=n_mid, replace=False)]
    best = _search(sub, starts, model, scale_bounds, search_iterations, keep)
    model = replace(model, surface_area=float(_ellipsoid_area(best.scale)[0]))
    # The best hypothesis and its switched and permuted twins are refined side by side, and told apart
    # by the (near-)Euclidean likelihood: the radial one can prefer the wrong twin of a boxy shape.
    cands = _concat(best, _switched(best), _permuted(best, 1), _permuted(best, 2))
    cands, _, _, _ = _lm(mid, cands, model, iterations=refine_iterations, scale_bounds=scale_bounds, tol=1e-6)
    r_mid, _ = _euclidean_residual(mid, cands, jacobian=False)
    best = cands.take([int(np.argmin(model.score(r_mid)))])
    model = replace(model, surface_area=float(_ellipsoid_area(best.scale)[0]))
    final = p if len(p) <= max_points else p[gen.choice(len(p), size=max_points, replace=False)]
    residual = _euclidean_residual
    if noise_bias:
        residual = partial(_euclidean_residual, bias=_noise_bias(final, best))
    best, _, w, r = _lm(
        final, best, model, iterations=euclidean_iterations, scale_bounds=scale_bounds, residual=residual
    )
    if len(final) < len(p):  # weights and distances of every point
        r, _ = _euclidean_residual(p, best, jacobian=False)
        w, _ = model.weights(r, best.sigma, best.w0)

    sq = Superquadric(
        scale=best.scale[0] * unit,
        shape=best.shape[0],
        rotation=best.rotation[0],
        translation=best.centre[0] * unit + origin,
    )
    weights, distances = w[0], r[0] * unit
    fitted = "none"
    if deform != "none":
        sq, fitted = _fit_deformation(pts, sq, weights, deform, min_scale, outliers, gen)
        if fitted != "none":
            distances = surface_distance(pts, sq, resolution=None, iterations=3)
            # Inliers within three robust standard deviations of the deformed surface.
            weights = (np.abs(distances) <= 3.0 * 1.4826 * np.median(np.abs(distances))).astype(float)
    return _report(sq, weights, distances, fitted)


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
    _, sv, vt = np.linalg.svd(pts - centre, full_matrices=False)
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


# --------------------------------------------------------------------------------------------------
# Tapering and bending: a finite-difference LM on the flat parameter vector, started from the
# undeformed fit (and, for bending, from the cloud's principal axes).


def _fit_deformation(
    pts: np.ndarray,
    sq0: Superquadric,
    w0: np.ndarray,
    deform: str,
    min_scale: float,
    outliers: bool,
    rng: np.random.Generator,
    max_points: int = 1000,
) -> tuple[Superquadric, str]:
    """Add tapering and/or bending to an undeformed fit; "auto" keeps what the BIC prefers.

    The finite-difference LM sees at most ``max_points`` of the points (a random subset)."""
    if len(pts) > max_points:
        pick = rng.choice(len(pts), size=max_points, replace=False)
        pts, w0 = pts[pick], w0[pick]
    modes = ("taper", "bend") if deform == "auto" else (deform,)
    fits = {"none": sq0}
    for mode in modes:
        starts = [sq0, _bend_start(pts)] if mode == "bend" else [sq0]
        # Told apart by a robust, weight-free measure: each run has its own outlier weights.
        fits[mode] = min(
            (_lm_deformed(pts, s, w0, mode, min_scale, outliers) for s in starts),
            key=lambda sq: fit_error(pts, sq),
        )
    inl = _inliers(w0)
    n = int(inl.sum())

    def bic(mode: str) -> float:
        r = surface_distance(pts[inl], fits[mode], resolution=None, iterations=3)
        n_params = _N_BASE + (0 if mode == "none" else 2)
        return n * np.log(max(float(np.mean(r**2)), 1e-30)) + n_params * np.log(n)

    choice = min(fits, key=bic) if deform == "auto" else deform
    return fits[choice], choice


def _bend_start(pts: np.ndarray) -> Superquadric:
    """A bent-tube start from the principal axes: z along the chord (largest spread), x in the plane
    of the arc; the centre line x(z), y(z) fitted by parabolas gives the curvature and its plane."""
    centre = pts.mean(axis=0)
    _, vecs = np.linalg.eigh(np.cov((pts - centre).T))
    rot = np.column_stack([vecs[:, 1], np.cross(vecs[:, 2], vecs[:, 1]), vecs[:, 2]])
    local = (pts - centre) @ rot
    z = local[:, 2]
    design = np.column_stack([np.ones_like(z), z**2])
    coef, *_ = np.linalg.lstsq(design, local[:, :2], rcond=None)
    c2 = coef[1]  # the centre line bends as k z^2 / 2 toward (cos alpha, sin alpha)
    k = 2.0 * float(np.hypot(*c2))
    alpha = float(np.arctan2(c2[1], c2[0]))
    offsets = local[:, :2] - design @ coef
    radius = max(float(np.median(np.linalg.norm(offsets, axis=1))), 1e-3)
    half = max(float(np.quantile(np.abs(z), 0.98)), 1e-3)
    k = min(k, 0.9 / radius)
    origin = centre + rot @ np.array([coef[0, 0], coef[0, 1], 0.0])
    return Superquadric([radius, radius, half], [0.3, 1.0], rot, origin, bend=[k, alpha])


def _lm_deformed(
    pts: np.ndarray,
    start: Superquadric,
    weights: np.ndarray,
    mode: str,
    min_scale: float,
    outliers: bool,
    iterations: int = 30,
) -> Superquadric:
    """LM with a forward-difference Jacobian on the radial residual; weights re-estimated each
    iteration from a Gaussian-uniform mixture when ``outliers``."""
    base = start.rotation
    x = pack_params(start, mode, base)
    size = np.maximum(pts.max(axis=0) - pts.min(axis=0), min_scale)
    limit = 1.0 if mode == "taper" else np.inf  # taper in [-1, 1]; bending unbounded but see below
    lo = np.r_[[min_scale] * 3, [EPS_BOUNDS[0]] * 2, [-np.inf] * 6, -limit, -limit]
    hi = np.r_[[2.0 * size.max()] * 3, [EPS_BOUNDS[1]] * 2, [np.inf] * 6, limit, limit]
    box = float(np.prod(size))

    def feasible(v: np.ndarray) -> np.ndarray:
        v = np.clip(v, lo, hi)
        if mode == "bend":  # keep the arc's centre outside the cross-section
            v[11] = np.clip(v[11], -0.9 / max(v[0], v[1]), 0.9 / max(v[0], v[1]))
        return v

    def residual(v: np.ndarray) -> np.ndarray:
        return unpack_params(feasible(v), mode, base).radial_distance(pts)

    r = residual(x)
    w = weights.copy()
    lam = 1e-3
    for _ in range(iterations):
        if outliers:
            sigma = max(float(np.sqrt(np.sum(w * r**2) / max(w.sum(), 1e-12))), 1e-5)
            out = np.clip(1.0 - w.mean(), 1e-3, 0.5)
            area = float(_ellipsoid_area(np.asarray(x[None, :3]))[0])
            p_in = (1 - out) * np.exp(-0.5 * (r / sigma) ** 2) / (np.sqrt(2 * np.pi) * sigma * area)
            w = p_in / (p_in + out / box)
        steps = 1e-6 * np.maximum(np.abs(x), 1e-2)
        jac = np.column_stack(
            [(residual(x + h * e) - r) / h for h, e in zip(steps, np.eye(len(x)), strict=True)]
        )
        jw = jac * w[:, None]
        jtj = jw.T @ jac
        g = jw.T @ r
        cost = float(np.sum(w * r**2))
        improved = False
        for _ in range(8):
            delta = -np.linalg.solve(jtj + lam * np.diag(np.maximum(np.diag(jtj), 1e-12)), g)
            x_t = np.clip(x + delta, lo, hi)
            r_t = residual(x_t)
            if np.sum(w * r_t**2) < cost:
                x, r, lam, improved = x_t, r_t, max(lam * 0.3, 1e-9), True
                break
            lam *= 10.0
        if not improved or cost - np.sum(w * r**2) < 1e-10 * cost:
            break
    return unpack_params(feasible(x), mode, base)


def _inliers(weights: np.ndarray) -> np.ndarray:
    """(N,) bool: points more likely inliers than not. If that is under half of them, the outlier
    model could not tell the surface from the clutter (a thin part filling its bounding box at this
    noise), and all points count as inliers."""
    inl = weights > 0.5
    return inl if inl.mean() >= 0.5 else np.ones(len(weights), dtype=bool)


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
