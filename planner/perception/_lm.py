"""Weighted Levenberg-Marquardt with EM re-weighting over a batch of undeformed hypotheses, and the
final fits' foot points and noise bias: compiled (``_lm_kernels``); ``tests/oracles.py`` holds the numpy
statement of the same steps that the tests hold these to."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from planner.perception._batch import EPS_BOUNDS, _Batch, _fields
from planner.perception._lm_kernels import euclidean_feet, lm, residuals
from planner.perception._lm_kernels import noise_bias as kernel_noise_bias
from planner.perception.outliers import _OutlierModel


class _Euclidean(NamedTuple):
    """The Euclidean residual less ``bias`` (a float or (H, N)), for an LM starting at a batch whose
    foot records ``feet`` (H, N, 13) the caller may already have (from :func:`_feet`; None: the
    kernel finds them)."""

    bias: np.ndarray | float = 0.0
    feet: np.ndarray | None = None


def _lm(
    p: np.ndarray,
    b: _Batch,
    model: _OutlierModel,
    *,
    iterations: int,
    scale_bounds: tuple,
    tol: float = 1e-8,
    euclidean: _Euclidean | None = None,
    owner: np.ndarray | None = None,
) -> tuple[_Batch, np.ndarray, np.ndarray, np.ndarray]:
    """Weighted LM with EM re-weighting each iteration, all hypotheses at once (``_lm_kernels.lm``), on
    the radial residual (``euclidean`` None) or on the Euclidean one.

    ``scale_bounds``: the (lower, upper) semi-axes, floats or arrays broadcasting against the scales
    (H, 3) (per row, per axis). The noise model (sigma, w0) starts from the batch's where known (so
    that a later stage does not first take the outliers for inliers), else from the residuals' RMS
    and w0 = 0.1. ``owner`` (H,): the cloud of every hypothesis when several clouds are fitted side by
    side; a cloud's hypotheses stop (and stay as they are) at the iteration where they would stop
    alone, so that each cloud's result is the one it would get alone.

    Returns the batch (with its noise model), the mixture NLL (H,), the weights (H, N) and the
    residuals (H, N).
    """
    h = len(b.scale)
    pts, prow = _kernel_points(p, h)
    n = pts.shape[1]
    out = _Batch(*(np.array(x, dtype=np.float64, order="C") for x in _fields(b)))  # updated in place
    r = np.empty((h, n))
    if euclidean is None:
        offset = np.zeros((h, 0))
    else:
        offset = np.array(np.broadcast_to(np.asarray(euclidean.bias, dtype=np.float64), (h, n)), order="C")
    # The residuals at the start: for a noise model not yet known (the first iteration evaluates them
    # again, with the Jacobian), or when no iteration follows.
    unknown = np.isnan(out.sigma)
    if unknown.any() or iterations < 1:
        residuals(euclidean is not None, pts, prow, offset, out.scale, out.shape, out.rotation, out.centre, r)
        out.sigma = np.where(unknown, np.maximum(np.sqrt(np.mean(r**2, axis=1)), model.sigma_min), out.sigma)
    out.w0 = np.where(np.isnan(out.w0), 0.1, out.w0) if model.enabled else np.zeros(h)
    lo, hi = (np.broadcast_to(np.asarray(x, dtype=np.float64), (h, 3)).copy() for x in scale_bounds)
    owner = np.zeros(h, dtype=np.int64) if owner is None else np.asarray(owner, dtype=np.int64)
    feet = None if euclidean is None else euclidean.feet
    lm(
        (pts, prow),
        (out.scale, out.shape, out.rotation, out.centre, out.sigma, out.w0),
        model.kernel_terms(h),
        (lo, hi, float(EPS_BOUNDS[0]), float(EPS_BOUNDS[1])),
        (euclidean is not None, offset, int(iterations), float(tol), owner),
        r,
        np.empty((0, 0, 13)) if feet is None else np.ascontiguousarray(feet, np.float64),
    )
    w, nll = model.weights(r, out.sigma, out.w0)
    return out, nll, w, r


def _kernel_points(p: np.ndarray, h: int) -> tuple[np.ndarray, np.ndarray]:
    """Points shared by H hypotheses (N, 3), or one set each (H, N, 3), as the kernels take them: a
    C-contiguous (M, N, 3) array and the row of it every hypothesis sees (H,)."""
    if p.ndim == 2:
        return np.ascontiguousarray(p[None], dtype=np.float64), np.zeros(h, dtype=np.int64)
    return np.ascontiguousarray(p, dtype=np.float64), np.arange(h, dtype=np.int64)


def _contiguous(b: _Batch) -> _Batch:
    """The batch with C-contiguous float64 fields (what the compiled kernels take); copies only
    where a field is not."""
    return _Batch(*(np.ascontiguousarray(x, dtype=np.float64) for x in _fields(b)))


def _feet(p: np.ndarray, b: _Batch, records: bool = False) -> tuple[np.ndarray, ...]:
    """Euclidean residuals (H, N) of points p (N, 3) (or (H, N, 3)) to a batch, no bias, and the foot
    points (H, N, 3, canonical) they are measured to (the radial foot point with two refinements
    along the tangent plane). With ``records`` also the foot records (H, N, 13) for an LM starting
    at ``b`` (its ``feet``)."""
    h = len(b.scale)
    pts, prow = _kernel_points(p, h)
    r, s = np.empty((h, pts.shape[1])), np.empty((h, pts.shape[1], 3))
    rec = np.empty((h, pts.shape[1], 13) if records else (0, 0, 13))
    c = _contiguous(b)
    euclidean_feet(pts, prow, c.scale, c.shape, c.rotation, c.centre, r, s, rec)
    return (r, s, rec) if records else (r, s)


def _feet_noise_bias(s: np.ndarray, b: _Batch) -> np.ndarray:
    """Expected signed distance (H, N) of noisy points to the true surface at their foot points s
    (H, N, 3, canonical): sigma^2 times the mean curvature there (isotropic noise pushes points out of
    convex surfaces on average, so plain least squares inflates them), capped at sigma / 2 where the
    surface curves on the scale of the noise (sharp edges)."""
    out = np.empty(s.shape[:2])
    c = _contiguous(b)
    kernel_noise_bias(np.ascontiguousarray(s), c.scale, c.shape, c.sigma, 1e-5, out)
    return out
