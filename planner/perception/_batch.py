"""Batched residuals of undeformed superquadrics and their analytic Jacobians, in normalised units.

A :class:`_Batch` holds H hypotheses; every kernel here works on all of them at once. Two residuals:
the signed radial distance (cheap) and the signed distance to the tangent plane at the approximate
closest surface point (near-Euclidean), each with its (H, N, 11) Jacobian: d/d scale (3), d/d shape
(2), d/d local rotation vector (3), d/d centre (3). Everything is evaluated in log space so that far
points and small exponents do not overflow.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

#: Bounds of the shape exponents while fitting.
EPS_BOUNDS = (0.1, 2.0)


def _exp_rotation(w: np.ndarray) -> np.ndarray:
    """Rotation matrices from rotation vectors, (..., 3) -> (..., 3, 3) (Rodrigues)."""
    w = np.asarray(w, dtype=float)
    theta = np.sqrt(_sum3(w * w))[..., None, None]
    k = np.zeros(w.shape[:-1] + (3, 3))
    k[..., 0, 1], k[..., 0, 2], k[..., 1, 2] = -w[..., 2], w[..., 1], -w[..., 0]
    k = k - np.swapaxes(k, -1, -2)
    small = theta < 1e-8
    if small.any():
        safe = np.where(small, 1.0, theta)
        a = np.where(small, 1.0, np.sin(safe) / safe)
        b = np.where(small, 0.5, (1.0 - np.cos(safe)) / safe**2)
    else:  # the usual case: the same values without the selections
        a, b = np.sin(theta) / theta, (1.0 - np.cos(theta)) / theta**2
    return np.eye(3) + a * k + b * (k @ k)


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
    t = np.subtract(x, y)  # exp(-|x - y|), in place
    np.abs(t, out=t)
    np.negative(t, out=t)
    np.exp(t, out=t)
    inv = t + 1.0
    np.divide(1.0, inv, out=inv)
    t_inv = t * inv
    x_big = x >= y
    total = np.log1p(t)
    total += np.maximum(x, y)
    return total, np.where(x_big, inv, t_inv), np.where(x_big, t_inv, inv)


def _log_f(q: np.ndarray, b: _Batch) -> _LogF:
    e1, e2 = b.shape[:, 0:1], b.shape[:, 1:2]
    lsq = np.abs(q)  # 2 (log |q| - log a), in place: the largest arrays of the kernels
    np.maximum(lsq, 1e-150, out=lsq)
    np.log(lsq, out=lsq)
    lsq -= np.log(b.scale)[:, None, :]
    lsq *= 2.0
    lx, ly, lz = lsq[..., 0] / e2, lsq[..., 1] / e2, lsq[..., 2] / e1
    la, ux, uy = _log_sum(lx, ly)
    lg = (e2 / e1) * la
    lf, wg, wz = _log_sum(lg, lz)
    return _LogF(lx, ly, lz, la, lg, lf, ux, uy, wg, wz)


def _dlogf_dq(q: np.ndarray, t: _LogF, b: _Batch) -> np.ndarray:
    """Gradient of log F with respect to canonical points, (H, N, 3)."""
    two_e1 = 2.0 / b.shape[:, 0:1]
    safe = np.where(np.abs(q) < 1e-150, 1e-150, q)
    share = np.empty(q.shape)
    np.multiply(t.wg, t.ux, out=share[..., 0])
    np.multiply(t.wg, t.uy, out=share[..., 1])
    share[..., 2] = t.wz
    np.multiply(two_e1[..., None], share, out=share)
    return np.divide(share, safe, out=share)


def _dlogf_dshape(t: _LogF, b: _Batch, out: np.ndarray | None = None) -> np.ndarray:
    """Derivatives of log F with respect to (a1, a2, a3, e1, e2) at fixed canonical points, (H, N, 5),
    written into ``out`` (H, N, 5) if given (a Jacobian's columns, without a temporary)."""
    a = b.scale[:, None, :]
    e1 = b.shape[:, 0:1]
    wg, wz, ux, uy = t.wg, t.wz, t.ux, t.uy
    minus_two_e1 = -(2.0 / e1)
    minus_two_e1_wg = minus_two_e1 * wg
    if out is None:
        out = np.empty(wg.shape + (5,))
    out[..., 0] = minus_two_e1_wg * ux / a[..., 0]
    out[..., 1] = minus_two_e1_wg * uy / a[..., 1]
    out[..., 2] = minus_two_e1 * wz / a[..., 2]
    out[..., 3] = -(wg * t.lg + wz * t.lz) / e1
    out[..., 4] = wg * (t.la - ux * t.lx - uy * t.ly) / e1
    return out


def _clip(x: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """``np.clip(x, lo, hi)`` (same values, NaN included) without its argument handling, which costs
    more than the clipping on the optimisers' small arrays."""
    return np.minimum(np.maximum(x, lo), hi)


def _sum3(x: np.ndarray) -> np.ndarray:
    """x[..., 0] + x[..., 1] + x[..., 2] of (..., 3): ``x.sum(axis=-1)`` in the same order, without
    the overhead of a reduction over a short axis."""
    return x[..., 0] + x[..., 1] + x[..., 2]


def _cross(u: np.ndarray, v: np.ndarray, out: np.ndarray) -> np.ndarray:
    """Cross products u x v of (..., 3) arrays into ``out`` (..., 3) (``np.cross`` without its copies)."""
    u0, u1, u2 = u[..., 0], u[..., 1], u[..., 2]
    v0, v1, v2 = v[..., 0], v[..., 1], v[..., 2]
    np.subtract(u1 * v2, u2 * v1, out=out[..., 0])
    np.subtract(u2 * v0, u0 * v2, out=out[..., 1])
    np.subtract(u0 * v1, u1 * v0, out=out[..., 2])
    return out


def _residual(
    p: np.ndarray, b: _Batch, *, jacobian: bool | str
) -> tuple[np.ndarray, np.ndarray | Callable[..., np.ndarray] | None]:
    """Radial residuals (H, N) of points p (N, 3) (or (H, N, 3), each hypothesis its own) and,
    optionally, the Jacobian (H, N, 11).

    Jacobian columns: d/d scale (3), d/d shape (2), d/d local rotation vector (3), d/d centre (3).
    ``jacobian="deferred"`` returns, instead of the Jacobian, a function of hypothesis indices (or a
    slice) that gives their rows of it: the LM needs those of accepted steps only.
    """
    q = _canonical(p, b)
    t = _log_f(q, b)
    e1 = b.shape[:, 0:1]
    norm_q = np.sqrt(_sum3(q * q))
    big_e = np.exp(-0.5 * e1 * t.lf)
    r = norm_q * (1.0 - big_e)
    if not jacobian:
        return r, None

    def rows(idx=slice(None)) -> np.ndarray:
        return _radial_jacobian(q[idx], _take_log(t, idx), norm_q[idx], big_e[idx], b.take(idx))

    return r, (rows if jacobian == "deferred" else rows())


def _radial_jacobian(q: np.ndarray, t: _LogF, norm_q: np.ndarray, big_e: np.ndarray, b: _Batch) -> np.ndarray:
    """The Jacobian (H, N, 11) of :func:`_residual` from its canonical points q (H, N, 3), log F's
    parts there, |q| (H, N) and F^(-e1/2) (H, N)."""
    e1 = b.shape[:, 0:1]
    c = norm_q * big_e * (0.5 * e1)  # dr / d log F
    g = (1.0 - big_e)[..., None] * q / np.maximum(norm_q, 1e-300)[..., None] + c[..., None] * _dlogf_dq(
        q, t, b
    )
    jac = np.empty(norm_q.shape + (11,))
    _dlogf_dshape(t, b, out=jac[..., 0:5])
    jac[..., 0:5] *= c[..., None]
    jac[..., 3] += 0.5 * norm_q * big_e * t.lf
    _cross(g, q, out=jac[..., 5:8])
    np.matmul(g, np.swapaxes(b.rotation, 1, 2), out=jac[..., 8:11])
    np.negative(jac[..., 8:11], out=jac[..., 8:11])
    return jac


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
    gnorm = np.maximum(np.sqrt(_sum3(grad * grad))[..., None], 1e-300)
    return grad / gnorm, gnorm


def _foot_points(q: np.ndarray, b: _Batch, iterations: int) -> tuple[np.ndarray, _LogF, np.ndarray]:
    """Approximate closest surface points (H, N, 3) to canonical points q, log F's parts there, and
    which points are outside (H, N) bool (F > 1: farther out than their radial foot point).

    The radial foot point is refined by steps to the foot on the tangent plane, each re-projected
    radially onto the surface (a step that does not bring the point closer is not taken)."""
    s, t = _project(q, b)
    dist = _sum3((q - s) ** 2)
    outside = _sum3(q * q) > _sum3(s * s)
    for _ in range(iterations):
        n, _ = _unit_normal(s, t, b)
        s_new, t_new = _project(q - _sum3((q - s) * n)[..., None] * n, b)
        d_new = _sum3((q - s_new) ** 2)
        better = d_new < dist
        s = np.where(better[..., None], s_new, s)
        # (lf is 0 at every projection: the one field not to select)
        t = _LogF(
            *(
                u if u is t_new.lf else np.where(better, u, v)
                for u, v in zip(_log_fields(t_new), _log_fields(t), strict=True)
            )
        )
        dist = np.where(better, d_new, dist)
    return s, t, outside


def _log_fields(t: _LogF) -> tuple[np.ndarray, ...]:
    return t.lx, t.ly, t.lz, t.la, t.lg, t.lf, t.ux, t.uy, t.wg, t.wz


def _take_log(t: _LogF, idx) -> _LogF:
    """The hypotheses ``idx`` (indices or a slice) of log F's parts."""
    return _LogF(*(x[idx] for x in _log_fields(t)))


def _canonical(p: np.ndarray, b: _Batch) -> np.ndarray:
    """Points (N, 3), or each hypothesis' own (H, N, 3), in each hypothesis' canonical frame, (H, N, 3)."""
    return ((p[None] if p.ndim == 2 else p) - b.centre[:, None, :]) @ b.rotation


def _euclidean_residual(
    p: np.ndarray,
    b: _Batch,
    *,
    jacobian: bool | str,
    iterations: int = 2,
    bias: np.ndarray | float = 0.0,
    feet: tuple[np.ndarray, _LogF, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray | Callable[..., np.ndarray] | None]:
    """Distances (H, N) of points to their approximate closest surface point, + outside (F > 1), less
    ``bias`` (H, N), and, optionally, the Jacobian (H, N, 11) (the implicit-function derivative
    d(log F) / |grad log F|, exact where the foot point is the closest point). ``feet``:
    ``_foot_points(_canonical(p, b), b, iterations)`` if already computed. ``jacobian="deferred"``:
    as in :func:`_residual`.

    The distance to a surface point never undershoots the true distance; the distance to the tangent
    plane there does where the foot point has not converged (near sharp edges: by centimetres for far
    points), and would let a far outlier pass for an inlier. Where it has converged the two agree.
    The side comes from F, not from the normal at an unconverged foot point."""
    q = _canonical(p, b)
    s, t, outside = _foot_points(q, b, iterations) if feet is None else feet
    n, gnorm = _unit_normal(s, t, b)
    off = q - s
    r = np.sqrt(_sum3(off * off))
    np.negative(r, out=r, where=~outside)
    r -= bias
    if not jacobian:
        return r, None

    def rows(idx=slice(None)) -> np.ndarray:
        return _euclidean_jacobian(s[idx], _take_log(t, idx), n[idx], gnorm[idx], b.take(idx))

    return r, (rows if jacobian == "deferred" else rows())


def _euclidean_jacobian(s: np.ndarray, t: _LogF, n: np.ndarray, gnorm: np.ndarray, b: _Batch) -> np.ndarray:
    """The Jacobian (H, N, 11) of :func:`_euclidean_residual` from the foot points s (H, N, 3), log F's
    parts there, the unit normals n (H, N, 3) and |grad log F| (H, N, 1)."""
    jac = np.empty(s.shape[:-1] + (11,))
    _dlogf_dshape(t, b, out=jac[..., 0:5])
    jac[..., 0:5] /= gnorm
    _cross(n, s, out=jac[..., 5:8])
    np.matmul(n, np.swapaxes(b.rotation, 1, 2), out=jac[..., 8:11])
    np.negative(jac[..., 8:11], out=jac[..., 8:11])
    return jac


def _step(b: _Batch, delta: np.ndarray, scale_bounds: tuple[float, float]) -> _Batch:
    return _Batch(
        scale=_clip(b.scale + delta[:, 0:3], *scale_bounds),
        shape=_clip(b.shape + delta[:, 3:5], *EPS_BOUNDS),
        rotation=b.rotation @ _exp_rotation(delta[:, 5:8]),
        centre=b.centre + delta[:, 8:11],
        sigma=b.sigma,
        w0=b.w0,
    )


def _noise_bias(
    p: np.ndarray, b: _Batch, step: float = 1e-5, feet: tuple[np.ndarray, _LogF, np.ndarray] | None = None
) -> np.ndarray:
    """Expected signed distance (H, N) of noisy points to the true surface: sigma^2 times the mean
    curvature at their foot points (isotropic noise pushes points out of convex surfaces on average,
    so plain least squares inflates them). Capped at sigma / 2 where the surface curves on the scale
    of the noise (sharp edges), which the second-order expansion does not describe. ``feet``:
    ``_foot_points(_canonical(p, b), b, 2)`` if already computed."""
    s = (_foot_points(_canonical(p, b), b, 2) if feet is None else feet)[0]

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


def _concat(*batches: _Batch) -> _Batch:
    return _Batch(*(np.concatenate(parts) for parts in zip(*(_fields(x) for x in batches), strict=True)))


def _fields(b: _Batch) -> tuple[np.ndarray, ...]:
    return b.scale, b.shape, b.rotation, b.centre, b.sigma, b.w0
