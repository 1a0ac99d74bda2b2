"""The paper's segmentation (§3.2, ``segment(..., mode="gmm")``): a full-covariance Gaussian mixture
fitted by EM on the xyz coordinates for K = 1..k_max (seeded restarts), K chosen by the MDL code
length of :func:`mdl_score`. Isolated points (k-th neighbour far beyond the typical spacing) and
points that no component explains (Mahalanobis distance beyond the 99.9 % chi-square quantile) are
outliers (-1).
"""

from __future__ import annotations

import numpy as np
from scipy.special import chdtri  # chi2's quantile by its complement, without scipy.stats' import

from planner.perception.convexity import _compact, _isolated

__all__ = ["mdl_score", "segment_gmm"]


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


def segment_gmm(
    pts: np.ndarray, k_max: int, gen: np.random.Generator, n_init: int, max_fit_points: int
) -> tuple[np.ndarray, int, dict]:
    """Labels (N,) (-1: outliers), the number of segments and the MDL code length of every K tried
    (``{"mdl": {K: nats}}``) of points (N, 3): EM on a seeded subsample of ``max_fit_points``,
    ``n_init`` restarts per K."""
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
    assigned[d2 > chdtri(3, 0.001)] = -1
    labels[inl] = assigned
    labels, k = _compact(labels)
    return labels, k, {"mdl": scores}
