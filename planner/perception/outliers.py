"""The Gaussian-uniform outlier model (EMS, Liu et al., CVPR 2022) used to weight points while fitting.

An inlier's residual is Gaussian; an outlier is uniform over the cloud's bounding box. Each LM
iteration re-weights the points by the E-step (posterior of being an inlier) and re-estimates the
noise (sigma, outlier fraction) by the M-step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit


@dataclass(frozen=True)
class _OutlierModel:
    """Mixture of a Gaussian residual (inliers, spread over the surface) and a uniform box (outliers).

    Attributes:
        box_volume: volume of the cloud's bounding box, normalised units cubed.
        surface_area: area the inliers spread over, normalised units squared; one value for all
            hypotheses of a cloud, so that their likelihoods differ by their residuals only.
        Both are floats, or arrays (H,) when hypotheses of several clouds are fitted side by side.
        sigma_min: floor of the inlier residual's standard deviation, normalised units.
        enabled: if False every point is an inlier.
    """

    box_volume: float | np.ndarray
    surface_area: float | np.ndarray
    sigma_min: float
    enabled: bool

    def weights(self, r: np.ndarray, sigma: np.ndarray, w0: np.ndarray, *, nll: bool = True):
        """E-step: inlier probabilities (H, N) and the mixture's negative log-likelihood (H,) (None
        unless ``nll``: the LM's iterations need the weights only)."""
        s = sigma[:, None]
        area, volume = _column(self.surface_area), _column(self.box_volume)
        p_in = (1.0 - w0[:, None]) * np.exp(-0.5 * (r / s) ** 2) / (np.sqrt(2 * np.pi) * s * area)
        if not self.enabled:
            return np.ones_like(r), -np.log(np.maximum(p_in, 1e-300)).sum(axis=1) if nll else None
        p_out = w0[:, None] / volume
        total = p_in + p_out
        return p_in / total, -np.log(total).sum(axis=1) if nll else None

    def score(self, r: np.ndarray, em_iterations: int = 5) -> np.ndarray:
        """Mixture NLL (H,) of fixed residuals (H, N), after a few EM updates of sigma and w0."""
        h = len(r)
        sigma = np.maximum(np.sqrt(np.mean(r**2, axis=1)), self.sigma_min)
        w0 = np.full(h, 0.1 if self.enabled else 0.0)
        return self._em(r, sigma, w0, em_iterations)[2]

    def em(
        self, r: np.ndarray, sigma: np.ndarray, w0: np.ndarray, iterations: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """The noise model (sigma (H,), w0 (H,)) of fixed residuals (H, N) after ``iterations`` EM
        rounds from (sigma, w0)."""
        return self._em(r, sigma, w0, iterations)[:2]

    def _em(
        self, r: np.ndarray, sigma: np.ndarray, w0: np.ndarray, iterations: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`em` (compiled: :func:`mixture_em`) and the NLL (H,) at its result."""
        h = len(r)
        sigma = np.array(np.broadcast_to(sigma, (h,)), dtype=np.float64)
        w0 = np.array(np.broadcast_to(w0, (h,)), dtype=np.float64)
        nll = np.empty(h)
        mixture_em(
            np.ascontiguousarray(r, dtype=np.float64), sigma, w0, self.kernel_terms(h), int(iterations), nll
        )
        return sigma, w0, nll

    def kernel_terms(self, h: int) -> tuple[np.ndarray, np.ndarray, bool, float]:
        """The model as the compiled kernels take it for H hypotheses: (areas (H,), volumes (H,),
        enabled, sigma_min)."""
        return (
            np.array(np.broadcast_to(np.asarray(self.surface_area, dtype=np.float64), (h,))),
            np.array(np.broadcast_to(np.asarray(self.box_volume, dtype=np.float64), (h,))),
            bool(self.enabled),
            float(self.sigma_min),
        )


def _column(x):
    """A per-hypothesis value (H,) as a column (H, 1) against (H, N) residuals; a scalar as it is."""
    return x if np.ndim(x) == 0 else np.asarray(x)[:, None]


@njit(cache=True, nogil=True)
def _area_of(scale):
    """Surface area of the ellipsoid of semi-axes ``scale`` (3,) (Knud Thomsen's approximation)."""
    pw = 1.6075
    a, b, c = scale[0] ** pw, scale[1] ** pw, scale[2] ** pw
    return 4.0 * math.pi * ((a * b + a * c + b * c) / 3.0) ** (1.0 / pw)


@njit(cache=True, nogil=True)
def _ellipsoid_area(scale):
    """:func:`_area_of` of ellipsoids, (H, 3) -> (H,)."""
    out = np.empty(scale.shape[0])
    for h in range(scale.shape[0]):
        out[h] = _area_of(scale[h])
    return out


def _inliers(weights: np.ndarray) -> np.ndarray:
    """(N,) bool: points more likely inliers than not. If that is under half of them, the outlier
    model could not tell the surface from the clutter (a thin part filling its bounding box at this
    noise), and all points count as inliers."""
    inl = weights > 0.5
    return inl if inl.mean() >= 0.5 else np.ones(len(weights), dtype=bool)


@njit(cache=True, nogil=True)
def mixture_em(r, sigma, w0, model, iterations, nll):
    """``iterations`` EM rounds of the noise model (sigma (H,), w0 (H,), updated in place) on fixed
    residuals r (H, N) under ``model`` (:meth:`_OutlierModel.kernel_terms`); then, into nll (H,), the
    mixture's negative log-likelihood at the result (``_OutlierModel.em`` and ``.weights``, row by row)."""
    area, volume, enabled, sigma_min = model
    h_count, n = r.shape
    c = math.sqrt(2.0 * math.pi)
    for h in range(h_count):
        s, f = sigma[h], w0[h]
        for _ in range(iterations):
            norm_in = (1.0 - f) / (c * s * area[h])
            p_out = f / volume[h]
            sse = 0.0
            wsum = 0.0
            for k in range(n):
                z = r[h, k] / s
                if enabled:
                    p_in = norm_in * math.exp(-0.5 * z * z)
                    w = p_in / (p_in + p_out)
                else:
                    w = 1.0
                sse += w * r[h, k] * r[h, k]
                wsum += w
            s = max(math.sqrt(sse / max(wsum, 1e-12)), sigma_min)
            f = min(max(1.0 - wsum / n, 1e-3), 0.5) if enabled else 0.0
        sigma[h], w0[h] = s, f
        norm_in = (1.0 - f) / (c * s * area[h])
        p_out = f / volume[h]
        total = 0.0
        for k in range(n):
            z = r[h, k] / s
            p_in = norm_in * math.exp(-0.5 * z * z)
            total -= math.log(p_in + p_out) if enabled else math.log(max(p_in, 1e-300))
        nll[h] = total
