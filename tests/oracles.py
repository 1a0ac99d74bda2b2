"""Numpy references of the compiled fitting kernels: the test oracles they are held to.

Production runs one path per model, compiled (numba: ``_lm_kernels``, ``_deformed_kernels`` and
``_sq_kernels`` in ``planner.perception``). These are the same
models written plainly in numpy, array by array, as the tests' independent statement of what the
kernels compute: the undeformed batch's radial and Euclidean residuals with their analytic Jacobians,
the foot points and the noise bias, the outlier model's EM rounds, and the two Levenberg-Marquardt
loops (undeformed batch; one deformed superquadric). ``tests/`` is on the import path.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from planner.perception._batch import EPS_BOUNDS, _Batch, _canonical
from planner.perception._deformed import _GRAD_BOUNDS, _MAX_BEND, _Noise, _State
from planner.perception.outliers import _OutlierModel


def _sum3(x: np.ndarray) -> np.ndarray:
    return x.sum(axis=-1)


def _exp_rotation(w: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of rotation vectors (..., 3)."""
    return Rotation.from_rotvec(np.reshape(w, (-1, 3))).as_matrix().reshape(np.shape(w)[:-1] + (3, 3))


# --------------------------------------------------------------------------------------------------
# log F in log space (so that far points and small exponents do not overflow) and its derivatives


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


def _dlogf_dshape(t: _LogF, b: _Batch) -> np.ndarray:
    """Derivatives of log F with respect to (a1, a2, a3, e1, e2) at fixed canonical points, (H, N, 5)."""
    a = b.scale[:, None, :]
    e1 = b.shape[:, 0:1]
    wg, wz, ux, uy = t.wg, t.wz, t.ux, t.uy
    minus_two_e1 = -(2.0 / e1)
    minus_two_e1_wg = minus_two_e1 * wg
    out = np.empty(wg.shape + (5,))
    out[..., 0] = minus_two_e1_wg * ux / a[..., 0]
    out[..., 1] = minus_two_e1_wg * uy / a[..., 1]
    out[..., 2] = minus_two_e1 * wz / a[..., 2]
    out[..., 3] = -(wg * t.lg + wz * t.lz) / e1
    out[..., 4] = wg * (t.la - ux * t.lx - uy * t.ly) / e1
    return out


# --------------------------------------------------------------------------------------------------
# Undeformed batch: residuals and Jacobians (H hypotheses at once, normalised units)


def _radial(q: np.ndarray, b: _Batch) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Radial residuals (H, N) at canonical points q (H, N, 3), their gradient (H, N, 3) with respect
    to q and d/d(scale, shape) (H, N, 5)."""
    t = _log_f(q, b)
    e1 = b.shape[:, 0:1]
    norm_q = np.sqrt(_sum3(q * q))
    big_e = np.exp(-0.5 * e1 * t.lf)
    r = norm_q * (1.0 - big_e)
    c = norm_q * big_e * (0.5 * e1)  # dr / d log F
    g = (1.0 - big_e)[..., None] * q / np.maximum(norm_q, 1e-300)[..., None] + c[..., None] * _dlogf_dq(
        q, t, b
    )
    d_shape = _dlogf_dshape(t, b) * c[..., None]
    d_shape[..., 3] += 0.5 * norm_q * big_e * t.lf
    return r, g, d_shape


def radial_residual(p: np.ndarray, b: _Batch, *, jacobian: bool = False):
    """Radial residuals (H, N) of points p (N, 3) (or (H, N, 3)) and, with ``jacobian``, the
    Jacobian (H, N, 11): d/d scale (3), shape (2), local rotation vector (3), centre (3)."""
    q = _canonical(p, b)
    r, g, d_shape = _radial(q, b)
    if not jacobian:
        return r, None
    jac = np.empty(r.shape + (11,))
    jac[..., 0:5] = d_shape
    jac[..., 5:8] = np.cross(g, q)
    jac[..., 8:11] = -(g @ np.swapaxes(b.rotation, 1, 2))
    return r, jac


def _project(x: np.ndarray, b: _Batch) -> tuple[np.ndarray, _LogF]:
    """Radial projection (H, N, 3) of canonical points onto the surface, and log F's parts there."""
    s = x * np.exp(-0.5 * b.shape[:, 0:1] * _log_f(x, b).lf)[..., None]
    return s, _log_f(s, b)


def _unit_normal(s: np.ndarray, t: _LogF, b: _Batch) -> tuple[np.ndarray, np.ndarray]:
    """Unit outward normals (H, N, 3) at canonical points and |grad log F| (H, N, 1)."""
    grad = _dlogf_dq(s, t, b)
    gnorm = np.maximum(np.sqrt(_sum3(grad * grad))[..., None], 1e-300)
    return grad / gnorm, gnorm


def foot_points(q: np.ndarray, b: _Batch, iterations: int = 2) -> tuple[np.ndarray, _LogF, np.ndarray]:
    """Approximate closest surface points (H, N, 3) to canonical points q, log F's parts there, and
    which points are outside (F > 1): the radial foot point refined by steps to the foot on the
    tangent plane, each re-projected radially (a step that does not bring it closer is not taken)."""
    s, _ = _project(q, b)
    dist = _sum3((q - s) ** 2)
    outside = _sum3(q * q) > _sum3(s * s)
    for _ in range(iterations):
        n, _ = _unit_normal(s, _log_f(s, b), b)
        s_new, _ = _project(q - _sum3((q - s) * n)[..., None] * n, b)
        d_new = _sum3((q - s_new) ** 2)
        better = d_new < dist
        s = np.where(better[..., None], s_new, s)
        dist = np.where(better, d_new, dist)
    return s, _log_f(s, b), outside


def euclidean_residual(p: np.ndarray, b: _Batch, *, jacobian: bool = False, bias=0.0, iterations: int = 2):
    """Signed distances (H, N) of points to their foot points (+ outside, F > 1) less ``bias``, and,
    with ``jacobian``, the implicit-function Jacobian (H, N, 11): d(log F) / |grad log F|."""
    q = _canonical(p, b)
    s, t, outside = foot_points(q, b, iterations)
    n, gnorm = _unit_normal(s, t, b)
    r = np.sqrt(_sum3((q - s) ** 2))
    r = np.where(outside, r, -r) - bias
    if not jacobian:
        return r, None
    jac = np.empty(s.shape[:-1] + (11,))
    jac[..., 0:5] = _dlogf_dshape(t, b) / gnorm
    jac[..., 5:8] = np.cross(n, s)
    jac[..., 8:11] = -(n @ np.swapaxes(b.rotation, 1, 2))
    return r, jac


def noise_bias(s: np.ndarray, b: _Batch, step: float = 1e-5) -> np.ndarray:
    """sigma^2 / 2 times the divergence of the unit normal (finite differences) at canonical foot
    points s (H, N, 3), capped at sigma / 2."""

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


def step(b: _Batch, delta: np.ndarray, scale_bounds) -> _Batch:
    """The batch moved by LM steps delta (H, 11), kept feasible."""
    return _Batch(
        scale=np.clip(b.scale + delta[:, 0:3], *scale_bounds),
        shape=np.clip(b.shape + delta[:, 3:5], *EPS_BOUNDS),
        rotation=b.rotation @ _exp_rotation(delta[:, 5:8]),
        centre=b.centre + delta[:, 8:11],
        sigma=b.sigma,
        w0=b.w0,
    )


# --------------------------------------------------------------------------------------------------
# The outlier model's EM


def outlier_update(model: _OutlierModel, r: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """M-step: sigma (H,) and the outlier fraction w0 (H,) of residuals (H, N) with weights (H, N)."""
    sigma = np.sqrt((w * r**2).sum(axis=1) / np.maximum(w.sum(axis=1), 1e-12))
    w0 = np.minimum(np.maximum(1.0 - w.mean(axis=1), 1e-3), 0.5) if model.enabled else np.zeros(len(r))
    return np.maximum(sigma, model.sigma_min), w0


def outlier_em(model: _OutlierModel, r, sigma, w0, iterations: int) -> tuple[np.ndarray, np.ndarray]:
    """``iterations`` EM rounds of the noise model of fixed residuals (H, N) from (sigma, w0)."""
    for _ in range(iterations):
        w, _ = model.weights(r, sigma, w0, nll=False)
        sigma, w0 = outlier_update(model, r, w)
    return sigma, w0


def outlier_score(model: _OutlierModel, r: np.ndarray, em_iterations: int = 5) -> np.ndarray:
    """Mixture NLL (H,) of fixed residuals after ``em_iterations`` EM rounds from their RMS."""
    sigma = np.maximum(np.sqrt(np.mean(r**2, axis=1)), model.sigma_min)
    w0 = np.full(len(r), 0.1 if model.enabled else 0.0)
    sigma, w0 = outlier_em(model, r, sigma, w0, em_iterations)
    return model.weights(r, sigma, w0)[1]


# --------------------------------------------------------------------------------------------------
# The undeformed batch's LM


def batch_lm(
    p, b: _Batch, model: _OutlierModel, *, iterations, scale_bounds, tol=1e-8, bias=None, owner=None
):
    """Weighted LM with EM re-weighting each iteration, all hypotheses at once, on the radial residual
    (``bias`` None) or the Euclidean one less ``bias``; a cloud's hypotheses (``owner``) stop where
    they would stop alone. Returns the batch (with its noise model), the NLL (H,), the weights (H, N)
    and the residuals (H, N): what ``planner.perception._lm._lm`` returns."""

    def residual(x, jacobian):
        if bias is None:
            return radial_residual(p, x, jacobian=jacobian)
        return euclidean_residual(p, x, jacobian=jacobian, bias=bias)

    h = len(b.scale)
    r, jac = residual(b, True)
    sigma = np.where(np.isnan(b.sigma), np.maximum(np.sqrt(np.mean(r**2, axis=1)), model.sigma_min), b.sigma)
    w0 = np.where(np.isnan(b.w0), 0.1, b.w0) if model.enabled else np.zeros(h)
    owner = np.zeros(h, dtype=np.int64) if owner is None else np.asarray(owner)
    lam = np.full(h, 1e-3)
    active = np.ones(h, dtype=bool)  # hypotheses of clouds still iterating
    for _ in range(iterations):
        w, _ = model.weights(r, sigma, w0, nll=False)
        cost = (w * r**2).sum(axis=1)
        sigma_new, w0_new = outlier_update(model, r, w)
        sigma, w0 = np.where(active, sigma_new, sigma), np.where(active, w0_new, w0)
        jw = jac * w[..., None]
        jtj = np.swapaxes(jw, 1, 2) @ jac
        jtr = (np.swapaxes(jw, 1, 2) @ r[..., None])[..., 0]
        diag = np.einsum("hii->hi", jtj)
        lhs = jtj + (lam[:, None] * np.maximum(diag, 1e-12))[:, :, None] * np.eye(11)
        trial = step(b, -np.linalg.solve(lhs, jtr[..., None])[..., 0], scale_bounds)
        r_t, jac_t = residual(trial, True)
        cost_t = (w * r_t**2).sum(axis=1)
        ok = (cost_t < cost) & active
        lam = np.clip(np.where(ok, lam * 0.3, lam * 10.0), 1e-9, 1e9)
        done = (ok & (cost - cost_t <= tol * cost)) | (cost <= 1e-24 * p.shape[-2]) | (lam >= 1e8)
        finished = np.zeros(h, dtype=bool)
        for c in np.unique(owner[active]):
            rows = active & (owner == c)
            if done[rows].all():
                finished |= rows
        b = b.where(ok, trial)
        r = np.where(ok[:, None], r_t, r)
        jac = np.where(ok[:, None, None], jac_t, jac)
        if not (active & ~finished).any():
            break
        active &= ~finished
    w, nll = model.weights(r, sigma, w0)
    b.sigma, b.w0 = sigma, w0
    return b, nll, w, r


# --------------------------------------------------------------------------------------------------
# One deformed superquadric: inverse deformations, residuals and Jacobian, LM


def _bend_basis(alpha: float) -> np.ndarray:
    """(3, 3) rows u, v, z: u points into the bending plane, v across it."""
    c, s = np.cos(alpha), np.sin(alpha)
    return np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])


def _unbend(d: np.ndarray, k: float, alpha: float):
    """Unbend (N, 3) points (bend of curvature k toward angle alpha about z). Returns q (N, 3) and
    what :func:`_bend_gradients` needs (None when not bent): the points in the bending plane's frame
    (N, 3) (rows u, v, z of ``_bend_basis``), their unbent local coordinates and the basis."""
    if abs(k) < 1e-12:
        return d, None
    basis = _bend_basis(alpha)
    local = d @ basis.T
    r_b, z_b = local[:, 0], local[:, 2]
    big_d = 1.0 - k * r_b
    h = np.hypot(big_d, k * z_b)
    q_local = local.copy()
    q_local[:, 0] = (2.0 * r_b - k * (r_b**2 + z_b**2)) / (1.0 + h)  # (1 - h) / k without cancellation
    q_local[:, 2] = np.arctan2(k * z_b, big_d) / k
    return q_local @ basis, (local, q_local, basis)


def _bend_gradients(
    g: np.ndarray, k: float, parts: tuple[np.ndarray, np.ndarray, np.ndarray] | None
) -> tuple[np.ndarray, np.ndarray]:
    """From dr/dq (N, 3) at unbent points: dr/dd (N, 3) at the bent ones (the pull-back through the
    unbending map) and dr/d(k, alpha) (N, 2), analytic; ``parts`` from :func:`_unbend` (None: no bend).

    In the bending plane's frame (u toward the arc's centre, v across, z along), with D = 1 - k u and
    h = |(D, k z)|, the unbending map is r = (2u - k(u^2 + z^2)) / (1 + h), z' = atan2(k z, D) / k and
    leaves v alone; turning the plane by alpha moves a point's local coordinates by (v, -u, 0)."""
    if parts is None:
        return g, np.zeros((len(g), 2))
    local, q_local, basis = parts
    u, v, z = local[:, 0], local[:, 1], local[:, 2]
    r, zq = q_local[:, 0], q_local[:, 2]
    big_d, kz = 1.0 - k * u, k * z
    h2 = big_d * big_d + kz * kz
    h = np.sqrt(h2)
    g_loc = g @ basis.T
    g0, g1, g2 = g_loc[:, 0], g_loc[:, 1], g_loc[:, 2]
    # d(r, z')/d(u, z): [[D/h, -kz/h], [kz/h^2, D/h^2]]
    dr_du, dr_dz, dz_du, dz_dz = big_d / h, -kz / h, kz / h2, big_d / h2
    out = np.empty_like(g_loc)
    out[:, 0] = g0 * dr_du + g2 * dz_du
    out[:, 1] = g1
    out[:, 2] = g0 * dr_dz + g2 * dz_dz
    # d/dk at fixed (u, z): dh/dk = (k (u^2 + z^2) - u) / h; r = n / (1 + h) with n = 2u - k(u^2 + z^2);
    # z' = phi / k with d phi / dk = z / h^2.
    rho2 = u * u + z * z
    dh = (k * rho2 - u) / h
    dr_dk = (-rho2 - r * dh) / (1.0 + h)
    if abs(k) < 1e-6:  # the difference below cancels: its series, z' = z + k u z + k^2 (u^2 z - z^3 / 3)
        dz_dk = u * z + 2.0 * k * (u * u * z - z**3 / 3.0)
    else:
        dz_dk = (z / h2 - zq) / k
    d_def = np.empty((len(g), 2))
    d_def[:, 0] = g0 * dr_dk + g2 * dz_dk
    # d/dalpha: the local point moves by (v, -u, 0) and the unbent one turns back with the basis.
    d_def[:, 1] = g0 * v * (dr_du - 1.0) + g1 * (r - u) + g2 * v * dz_du
    return out @ basis, d_def


def _untapered(d: np.ndarray, taper: np.ndarray, a3: float) -> np.ndarray:
    """Untapered (N, 3) points: q = (x / fx, y / fy, z) with f = max(1 + k z / a3, 1e-6) per axis."""
    f = np.maximum(1.0 + np.outer(d[:, 2] / a3, taper), 1e-6)  # (N, 2)
    q = d.copy()
    q[:, 0:2] /= f
    return q


def _taper_gradients(
    g: np.ndarray, d: np.ndarray, q: np.ndarray, taper: np.ndarray, a3: float, out: np.ndarray
) -> np.ndarray:
    """From dr/dq (N, 3) at untapered points q (N, 3) of tapered ones d (N, 3): dr/dd (N, 3), returned,
    and, added into the Jacobian rows ``out`` (N, 13), the taper's share of dr/d a3 (column 2) and
    dr/d(kx, ky) (columns 11, 12). With f = 1 + k z / a3: q = (x / fx, y / fy, z)."""
    kx, ky = float(taper[0]), float(taper[1])
    z_a3 = d[:, 2] / a3
    fx = np.maximum(1.0 + kx * z_a3, 1e-6)
    fy = np.maximum(1.0 + ky * z_a3, 1e-6)
    gx, gy = g[:, 0] * q[:, 0] / fx, g[:, 1] * q[:, 1] / fy  # dr/dq times q / f, the common factor
    grad_d = np.empty_like(g)
    grad_d[:, 0] = g[:, 0] / fx
    grad_d[:, 1] = g[:, 1] / fy
    grad_d[:, 2] = g[:, 2] - (gx * kx + gy * ky) / a3
    out[:, 2] += (gx * kx + gy * ky) * z_a3 / a3
    out[:, 11] = -gx * z_a3
    out[:, 12] = -gy * z_a3
    return grad_d


_EYE, _ORIGIN, _UNKNOWN = np.eye(3)[None], np.zeros((1, 3)), np.full(1, np.nan)


def deformed_residual(p: np.ndarray, st: _State, mode: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Radial residuals (N,) of normalised points, d/d parameters (N, 13) [scale (3), shape (2), local
    rotation vector (3), centre (3), deformation (2)] and the norm of the residual's gradient in
    space (N,): what ``planner.perception._deformed._residuals`` returns."""
    d = (p - st.centre) @ st.rotation
    bent = None
    if mode == "bend":
        q, bent = _unbend(d, *st.deform)
    else:
        q = _untapered(d, st.deform, st.scale[2])
    b = _Batch(st.scale[None], st.shape[None], _EYE, _ORIGIN, _UNKNOWN, _UNKNOWN)
    r, grad_q, d_shape = (x[0] for x in _radial(q[None], b))
    jac = np.empty((len(p), 13))
    jac[:, 0:5] = d_shape
    if mode == "bend":
        grad_d, jac[:, 11:13] = _bend_gradients(grad_q, float(st.deform[0]), bent)
    else:
        grad_d = _taper_gradients(grad_q, d, q, st.deform, float(st.scale[2]), out=jac)
    jac[:, 5:8] = np.cross(grad_d, d)
    jac[:, 8:11] = -(grad_d @ st.rotation.T)
    return r, jac, np.sqrt(_sum3(grad_d * grad_d))


def apply_step(st: _State, delta: np.ndarray, mode: str, scale_bounds) -> _State:
    """The state moved by an LM step (13,), kept feasible."""
    scale = np.clip(st.scale + delta[0:3], *scale_bounds)
    deform = st.deform + delta[11:13]
    if mode == "bend":
        k, alpha = deform
        if k < 0:  # the same arc, described with a positive curvature
            k, alpha = -k, alpha + np.pi
        k = min(k, _MAX_BEND / max(scale[0], scale[1]))
        deform = np.array([k, math.atan2(math.sin(alpha), math.cos(alpha))])
    else:
        deform = np.clip(deform, -1.0, 1.0)
    return _State(
        scale=scale,
        shape=np.clip(st.shape + delta[3:5], *EPS_BOUNDS),
        rotation=st.rotation @ _exp_rotation(delta[5:8]),
        centre=st.centre + delta[8:11],
        deform=deform,
    )


def _noise_weights(noise: _Noise, e: np.ndarray, area: float) -> np.ndarray:
    if not noise.enabled:
        return np.ones_like(e)
    p_in = (
        np.exp(-0.5 * (e / noise.sigma) ** 2)
        * (1.0 - noise.w0)
        / (math.sqrt(2.0 * math.pi) * noise.sigma * area)
    )
    return p_in / (p_in + noise.w0 / noise.box_volume)


def _noise_update(noise: _Noise, e: np.ndarray, w: np.ndarray) -> _Noise:
    total = float(w.sum())
    sigma = max(math.sqrt(float(np.sum(w * e**2)) / max(total, 1e-12)), 1e-4)
    w0 = min(max(1.0 - total / len(w), 1e-3), 0.5) if noise.enabled else 0.0
    return _Noise(sigma, w0, noise.box_volume, noise.enabled)


def _ellipsoid_area(scale: np.ndarray) -> float:
    a, b, c = (float(s) ** 1.6075 for s in scale)
    return 4.0 * math.pi * ((a * b + a * c + b * c) / 3.0) ** (1.0 / 1.6075)


def deformed_lm(
    p, st: _State, noise: _Noise, mode, scale_bounds, iterations, tol=1e-4, bias=0.0, first_order=True
):
    """Weighted LM with EM re-weighting of one deformed superquadric (``mode`` "bend" or "taper") on
    first-order Euclidean residuals (radial ones over their gradient's norm) or radial ones, less
    ``bias``. Returns the state, the noise model and the final residuals (N,): what
    ``planner.perception._deformed._lm`` returns."""
    grad_bounds = _GRAD_BOUNDS if first_order else (1.0, 1.0)
    r, jac, gnorm = deformed_residual(p, st, mode)
    lam = 1e-3
    for _ in range(iterations):
        scale = 1.0 / np.clip(gnorm, *grad_bounds)
        e, je = r * scale - bias, jac * scale[:, None]
        w = _noise_weights(noise, e, _ellipsoid_area(st.scale))
        cost = float(np.dot(w, e * e))
        noise = _noise_update(noise, e, w)
        jtj = (je * w[:, None]).T @ je
        diag = np.maximum(jtj.diagonal(), 1e-9 * max(float(jtj.diagonal().max()), 1e-30))
        delta = -np.linalg.solve(jtj + np.diag(lam * diag), (je * w[:, None]).T @ e)
        trial = apply_step(st, delta, mode, scale_bounds)
        r_t, jac_t, gnorm_t = deformed_residual(p, trial, mode)
        cost_t = float(np.dot(w, (r_t * scale - bias) ** 2))
        if cost_t < cost:
            st, r = trial, r_t
            jac, gnorm = jac_t, gnorm_t
            lam = max(lam * 0.3, 1e-9)
            if cost - cost_t <= tol * cost:
                break
        else:
            lam *= 10.0
            if lam > 1e8:
                break
    return st, noise, (r / np.clip(gnorm, *grad_bounds) if first_order else r)


# --- the evidence's violations (``planner.perception.evidence``), in numpy ---------------------------


def sees_through(view, s: np.ndarray, tolerance: float) -> np.ndarray:
    """(N,) bool: the camera ``view``'s ray through each point met nothing within ``tolerance`` of it
    (or nothing at all: the point is outside the silhouette)."""
    d = s - view.origin
    c = d @ view.axes.T
    xy, rng = c[:, :2] / np.maximum(c[:, 2:3], 1e-9), np.linalg.norm(d, axis=1)
    h, w = view.ranges.shape
    f = np.clip(np.nan_to_num((xy - view.corner) / view.cell, nan=-1.0), -1.0, max(h, w))
    ij = np.floor(f).astype(np.int64)
    inside = (ij[:, 0] >= 0) & (ij[:, 0] < h) & (ij[:, 1] >= 0) & (ij[:, 1] < w)
    met = np.full(len(s), np.inf)
    met[inside] = view.ranges[ij[inside, 0], ij[inside, 1]]
    return rng < met - tolerance


def evidence_violations(ev, s: np.ndarray, own: np.ndarray | None = None):
    """(hard, soft) (N,) of ``Evidence._violations``: with views, the excess over the tolerance of the
    distance to the nearest point where some camera saw through, plus the depth below the table;
    without, the excess outside the hull (hard) and the excess over the tolerance of the distance to
    the nearest point (of ``own``, when given) (soft)."""
    from scipy.spatial import ConvexHull, cKDTree

    from planner.perception._refit_kernels import _TABLE_TOLERANCE

    tol = ev.tolerance
    if ev.views:
        seen = np.zeros(len(s), dtype=bool)
        for view in ev.views:
            seen |= sees_through(view, s, tol)
        hard = np.zeros(len(s))
        if seen.any():
            hard[seen] = np.maximum(cKDTree(ev.points).query(s[seen])[0] - tol, 0.0)
        return hard + np.maximum(ev.support_z - _TABLE_TOLERANCE - s[:, 2], 0.0), np.zeros(len(s))
    soft = np.maximum(cKDTree(ev.points if own is None else own).query(s)[0] - tol, 0.0)
    try:
        hull_eq = ConvexHull(ev.points).equations
    except Exception:  # flat or degenerate cloud: no hull test
        return np.zeros(len(s)), soft
    dist = s @ hull_eq[:, :3].T + hull_eq[:, 3]
    return np.maximum(dist.max(axis=1) - tol, 0.0), soft
