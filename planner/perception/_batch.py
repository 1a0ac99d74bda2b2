"""A batch of undeformed superquadric hypotheses in normalised units, and log F's parts and derivatives.

A :class:`_Batch` holds H hypotheses; the fits' LMs run on it compiled (``_lm_kernels``, through
``_lm``). What is here in numpy, log F and its derivatives evaluated in log space (so that far points
and small exponents do not overflow), serves the deformed model's radial Jacobian (``_deformed``).
The numpy statement of the batch's residuals, Jacobians and LM, which the compiled kernels are held
to, is the tests' oracle (``tests/oracles.py``).
"""

from __future__ import annotations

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


def _canonical(p: np.ndarray, b: _Batch) -> np.ndarray:
    """Points (N, 3), or each hypothesis' own (H, N, 3), in each hypothesis' canonical frame, (H, N, 3)."""
    return ((p[None] if p.ndim == 2 else p) - b.centre[:, None, :]) @ b.rotation


def _concat(*batches: _Batch) -> _Batch:
    return _Batch(*(np.concatenate(parts) for parts in zip(*(_fields(x) for x in batches), strict=True)))


def _fields(b: _Batch) -> tuple[np.ndarray, ...]:
    return b.scale, b.shape, b.rotation, b.centre, b.sigma, b.w0
