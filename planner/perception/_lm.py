"""Weighted Levenberg-Marquardt with EM re-weighting, over a batch of undeformed hypotheses."""

from __future__ import annotations

from functools import partial

import numpy as np

from planner.perception._batch import (
    EPS_BOUNDS,
    _Batch,
    _clip,
    _euclidean_residual,
    _fields,
    _residual,
    _step,
)
from planner.perception._kernels import euclidean_residuals, lm, radial_residuals
from planner.perception.outliers import _OutlierModel

#: The LM on the radial and Euclidean residuals, the final fits' foot points and noise bias, and the
#: outlier model's EM rounds run compiled (``_kernels``); False: in numpy (``_batch``, ``outliers``),
#: the reference the tests hold the compiled ones to.
FUSED = True


def _lm(
    p: np.ndarray,
    b: _Batch,
    model: _OutlierModel,
    *,
    iterations: int,
    scale_bounds: tuple,
    residual=_residual,
    tol: float = 1e-8,
    initial: tuple[np.ndarray, np.ndarray] | None = None,
    return_jacobian: bool = False,
    owner: np.ndarray | None = None,
    feet: np.ndarray | None = None,
) -> (
    tuple[_Batch, np.ndarray, np.ndarray, np.ndarray]
    | tuple[_Batch, np.ndarray, np.ndarray, np.ndarray, np.ndarray]
):
    """Weighted LM with EM re-weighting each iteration, all hypotheses at once. ``scale_bounds``: the
    (lower, upper) semi-axes, floats or arrays broadcasting against the scales (H, 3) (per row, per axis).

    The noise model (sigma, w0) starts from the batch's where known (so that a later stage does not
    first take the outliers for inliers), else from the residuals' RMS and w0 = 0.1. ``initial``:
    the residuals (H, N) and Jacobian (H, N, 11) at ``b``, if the caller has them (overwritten).
    ``residual(p, b, jacobian=...)`` must accept ``jacobian="deferred"`` (see ``_batch._residual``):
    the Jacobian is evaluated for accepted steps only, and not after the last one.

    ``owner`` (H,): the cloud of every hypothesis when several clouds are fitted side by side; a
    cloud's hypotheses stop (and stay as they are) at the iteration where they would stop alone, so
    that each cloud's result is the one it would get alone.

    Returns the batch (with its noise model), the mixture NLL (H,), the weights (H, N) and the
    residuals (H, N); with ``return_jacobian`` also the Jacobian (H, N, 11) there (to start a
    continuation on the same points as ``initial``).

    With ``FUSED`` (the default) and the radial residual, or the Euclidean one (possibly a ``partial``
    binding its ``bias``), the LM runs compiled (:func:`_lm_fused`): ``initial`` is not needed there
    and the Jacobian returned is None; ``feet``, the Euclidean residual's foot records at ``b``
    (H, N, 13) from ``fitting._feet``, if the caller has them, spare it finding them again.
    """
    if FUSED and (residual is _residual or _euclidean_bias(residual) is not None):
        bias = None if residual is _residual else _euclidean_bias(residual)
        out = _lm_fused(
            p, b, model, iterations, scale_bounds, tol, owner, bias, None if bias is None else feet
        )
        return out + (None,) if return_jacobian else out
    h = len(b.scale)
    r, jac = residual(p, b, jacobian=True) if initial is None else initial
    sigma = np.where(np.isnan(b.sigma), np.maximum(np.sqrt(np.mean(r**2, axis=1)), model.sigma_min), b.sigma)
    w0 = np.where(np.isnan(b.w0), 0.1, b.w0) if model.enabled else np.zeros(h)
    lam = np.full(h, 1e-3)
    eye = np.eye(11)
    several = owner is not None and owner.any()
    active = np.ones(h, dtype=bool)  # hypotheses of clouds still iterating
    for it in range(iterations):
        w, _ = model.weights(r, sigma, w0, nll=False)
        cost = (w * r**2).sum(axis=1)
        if several and not active.all():
            sigma_new, w0_new = model.update(r, w, cost)
            sigma, w0 = np.where(active, sigma_new, sigma), np.where(active, w0_new, w0)
        else:
            sigma, w0 = model.update(r, w, cost)
        jw = jac * w[..., None]
        jwt = np.swapaxes(jw, 1, 2)
        jtj = jwt @ jac
        jtr = (jwt @ r[..., None])[..., 0]
        diag = np.einsum("hii->hi", jtj)
        lhs = jtj + (lam[:, None] * np.maximum(diag, 1e-12))[:, :, None] * eye
        delta = -np.linalg.solve(lhs, jtr[..., None])[..., 0]
        trial = _step(b, delta, scale_bounds)
        r_t, jac_rows = residual(p, trial, jacobian="deferred")
        cost_t = (w * r_t**2).sum(axis=1)
        ok = (cost_t < cost) & active
        lam = _clip(np.where(ok, lam * 0.3, lam * 10.0), 1e-9, 1e9)
        done = (ok & (cost - cost_t <= tol * cost)) | (cost <= 1e-24 * p.shape[-2]) | (lam >= 1e8)
        if several:  # a cloud stops when all its hypotheses are done, as it would alone
            finished = np.zeros(h, dtype=bool)
            for c in np.unique(owner[active]):
                rows = active & (owner == c)
                if done[rows].all():
                    finished |= rows
            stopping_now = finished
            stop = bool((active & ~finished).sum() == 0) or it == iterations - 1
        else:
            stopping_now = None
            stop = bool(done.all()) or it == iterations - 1
        need_jac = return_jacobian or not stop  # else no step follows that would use it
        if ok.all():
            b, r = trial, r_t
            if need_jac:
                jac = jac_rows()
        elif ok.any():  # in place: the Jacobians are the largest arrays here
            b = b.where(ok, trial)
            r[ok] = r_t[ok]
            if need_jac:
                idx = np.flatnonzero(ok)
                jac[idx] = jac_rows(idx)
        if stop:
            break
        if stopping_now is not None:
            active &= ~stopping_now
    w, nll = model.weights(r, sigma, w0)
    b.sigma, b.w0 = sigma, w0
    return (b, nll, w, r, jac) if return_jacobian else (b, nll, w, r)


def _lm_fused(
    p: np.ndarray,
    b: _Batch,
    model: _OutlierModel,
    iterations: int,
    scale_bounds: tuple,
    tol: float,
    owner: np.ndarray | None,
    bias=None,
    feet: np.ndarray | None = None,
) -> tuple[_Batch, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`_lm` compiled (:func:`_kernels.lm`), on the radial residual (``bias`` None) or on the
    Euclidean one less ``bias`` (a float or (H, N)): the same steps, to rounding; ``feet``: the foot
    records (H, N, 13) at ``b``, or None. Returns what ``_lm`` does (no Jacobian)."""
    h = len(b.scale)
    pts, prow = _kernel_points(p, h)
    n = pts.shape[1]
    out = _Batch(*(np.array(x, dtype=np.float64, order="C") for x in _fields(b)))  # updated in place
    r = np.empty((h, n))
    if bias is None:
        offset = np.zeros((h, 0))
    else:
        offset = np.array(np.broadcast_to(np.asarray(bias, dtype=np.float64), (h, n)), order="C")
    # The residuals at the start: for a noise model not yet known (the first iteration evaluates them
    # again, with the Jacobian), or when no iteration follows.
    unknown = np.isnan(out.sigma)
    if unknown.any() or iterations < 1:
        if bias is None:
            radial_residuals(pts, prow, out.scale, out.shape, out.rotation, out.centre, r)
        else:
            euclidean_residuals(pts, prow, offset, out.scale, out.shape, out.rotation, out.centre, r)
        out.sigma = np.where(unknown, np.maximum(np.sqrt(np.mean(r**2, axis=1)), model.sigma_min), out.sigma)
    out.w0 = np.where(np.isnan(out.w0), 0.1, out.w0) if model.enabled else np.zeros(h)
    lo, hi = (np.broadcast_to(np.asarray(x, dtype=np.float64), (h, 3)).copy() for x in scale_bounds)
    lm(
        pts,
        prow,
        bias is not None,
        offset,
        out.scale,
        out.shape,
        out.rotation,
        out.centre,
        out.sigma,
        out.w0,
        np.broadcast_to(np.asarray(model.surface_area, dtype=np.float64), (h,)).copy(),
        np.broadcast_to(np.asarray(model.box_volume, dtype=np.float64), (h,)).copy(),
        bool(model.enabled),
        float(model.sigma_min),
        int(iterations),
        lo,
        hi,
        float(EPS_BOUNDS[0]),
        float(EPS_BOUNDS[1]),
        float(tol),
        np.zeros(h, dtype=np.int64) if owner is None else np.asarray(owner, dtype=np.int64),
        r,
        np.empty((0, 0, 13)) if feet is None else np.ascontiguousarray(feet, dtype=np.float64),
    )
    w, nll = model.weights(r, out.sigma, out.w0)
    return out, nll, w, r


def _euclidean_bias(residual):
    """The noise bias of a residual function that is ``_euclidean_residual`` (itself: 0.0, or a
    ``partial`` of it with only ``bias`` bound), else None (not one the compiled LM knows)."""
    if residual is _euclidean_residual:
        return 0.0
    if (
        isinstance(residual, partial)
        and residual.func is _euclidean_residual
        and not residual.args
        and set(residual.keywords) == {"bias"}
    ):
        return residual.keywords["bias"]
    return None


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
