"""The deformed superquadric in normalised units: inverse deformations, the radial residual's
Jacobian with respect to all 13 parameters, and a weighted Levenberg-Marquardt on it.

Model (see :mod:`planner.perception.superquadric`): ``p = R bend(taper(q)) + t``, deformed about the
canonical z axis; one mode at a time. Parameters at the optimiser boundary: scale (3), shape (2),
local rotation vector (3), centre (3), deformation (2): (kx, ky) or (k, alpha).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planner.perception._batch import (
    EPS_BOUNDS,
    _Batch,
    _cross,
    _dlogf_dq,
    _dlogf_dshape,
    _log_f,
    _sum3,
)
from planner.perception._deformed_kernels import deformed_lm
from planner.perception._sq_kernels import exp_rotation_one

#: Parameters of the undeformed model; each deformation adds two.
_N_BASE = 11
#: Largest |k| times the in-plane semi-axis: the arc's centre stays outside the cross-section.
_MAX_BEND = 0.9
#: Bounds of the divisor that turns a radial residual into a first-order Euclidean one.
_GRAD_BOUNDS = (0.05, 20.0)


@dataclass(frozen=True)
class _State:
    """One deformed superquadric in normalised units; ``deform`` is (kx, ky) or (k, alpha)."""

    scale: np.ndarray
    shape: np.ndarray
    rotation: np.ndarray
    centre: np.ndarray
    deform: np.ndarray


# --------------------------------------------------------------------------------------------------
# Inverse deformations and the residual's Jacobian


def _bend_basis(alpha: float) -> np.ndarray:
    """(3, 3) rows u, v, z: u points into the bending plane, v across it."""
    c, s = np.cos(alpha), np.sin(alpha)
    return np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])


def _unbend_in_plane(r_b: np.ndarray, z_b: np.ndarray, k: float) -> tuple[np.ndarray, np.ndarray]:
    """Unbent in-plane coordinates (r, z) of bent ones (r_b, z_b), (N,) each."""
    big_d = 1.0 - k * r_b
    h = np.hypot(big_d, k * z_b)
    r = (2.0 * r_b - k * (r_b**2 + z_b**2)) / (1.0 + h)  # (1 - h) / k without cancellation
    return r, np.arctan2(k * z_b, big_d) / k


def _unbend(d: np.ndarray, k: float, alpha: float, *, jacobian: bool = True):
    """Unbend (N, 3) points (bend of curvature k toward angle alpha about z).

    Returns q (N, 3) and, when ``jacobian``, what :func:`_bend_gradients` needs (else None): the
    points in the bending plane's frame (N, 3) (rows u, v, z of ``_bend_basis``), their unbent
    in-plane coordinates and the basis."""
    if abs(k) < 1e-12:
        return d, None
    basis = _bend_basis(alpha)
    local = d @ basis.T
    r_b, z_b = local[:, 0], local[:, 2]
    r, z = _unbend_in_plane(r_b, z_b, k)
    q_local = local.copy()
    q_local[:, 0], q_local[:, 2] = r, z
    return q_local @ basis, ((local, q_local, basis) if jacobian else None)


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


class _Radial:
    """The radial residual (N,) at canonical points q (N, 3) of an undeformed superquadric, with its
    gradient (N, 3) and d/d(scale, shape) (N, 5) evaluated on first use (the LM needs them for
    accepted steps only)."""

    def __init__(self, q: np.ndarray, scale: np.ndarray, shape: np.ndarray):
        # (the kernels read the size and shape of a batch only)
        self._b = _Batch(scale[None], shape[None], _EYE, _ORIGIN, _UNKNOWN, _UNKNOWN)
        self._e1 = shape[0]
        self.q = q
        self._q = q[None]
        self._t = _log_f(self._q, self._b)
        self._norm_q = np.sqrt(_sum3(self._q * self._q))
        self._big_e = np.exp(-0.5 * self._e1 * self._t.lf)
        self.r = (self._norm_q * (1.0 - self._big_e))[0]
        self._derivatives: tuple[np.ndarray, np.ndarray] | None = None

    def derivatives(self) -> tuple[np.ndarray, np.ndarray]:
        """The gradient (N, 3) with respect to q and d/d(scale, shape) (N, 5)."""
        if self._derivatives is None:
            qq, t, b, norm_q, big_e = self._q, self._t, self._b, self._norm_q, self._big_e
            c = norm_q * big_e * (0.5 * self._e1)
            grad = (1.0 - big_e)[..., None] * qq / np.maximum(norm_q, 1e-300)[..., None] + c[
                ..., None
            ] * _dlogf_dq(qq, t, b)
            d_shape = c[..., None] * _dlogf_dshape(t, b)
            d_shape[..., 3] += 0.5 * norm_q * big_e * t.lf
            self._derivatives = grad[0], d_shape[0]
        return self._derivatives


def _residual(p: np.ndarray, st: _State, mode: str, *, jacobian: bool = True):
    """Radial residuals (N,) of normalised points; with ``jacobian`` also d/d parameters (N, 13)
    [scale (3), shape (2), local rotation vector (3), centre (3), deformation (2)] and the norm of
    the residual's gradient in space (N,)."""
    r, radial = _residual_value(p, st, mode)
    if not jacobian:
        return r, None, None
    return (r, *_residual_jacobian(p, st, mode, radial))


def _residual_value(p: np.ndarray, st: _State, mode: str) -> tuple[np.ndarray, tuple]:
    """Radial residuals (N,) and what :func:`_residual_jacobian` needs of them: the points in the
    posed frame (N, 3), the undeformed :class:`_Radial` and, for a bend, what :func:`_unbend` keeps
    for :func:`_bend_gradients` (else None). The LM asks for the Jacobian of accepted steps only."""
    d = (p - st.centre) @ st.rotation
    bent = None
    if mode == "bend":
        q, bent = _unbend(d, *st.deform)
    else:
        q = _untapered(d, st.deform, st.scale[2])
    rad = _Radial(q, st.scale, st.shape)
    return rad.r, (d, rad, bent)


def _residual_jacobian(p: np.ndarray, st: _State, mode: str, radial: tuple) -> tuple[np.ndarray, np.ndarray]:
    """The Jacobian (N, 13) and the gradient norms (N,) of :func:`_residual`, from the ``radial``
    parts that :func:`_residual_value` returned for the same points and state."""
    d, rad, bent = radial
    grad_q, d_shape = rad.derivatives()
    jac = np.empty((len(p), _N_BASE + 2))
    jac[:, 0:5] = d_shape
    if mode == "bend":
        grad_d, jac[:, 11:13] = _bend_gradients(grad_q, float(st.deform[0]), bent)
    else:
        grad_d = _taper_gradients(grad_q, d, rad.q, st.deform, float(st.scale[2]), out=jac)
    _cross(grad_d, d, out=jac[:, 5:8])
    jac[:, 8:11] = -(grad_d @ st.rotation.T)
    return jac, np.sqrt(_sum3(grad_d * grad_d))


#: The rotation matrix (3, 3) of one rotation vector (Rodrigues; ``_batch._exp_rotation`` without the
#: array machinery, which costs more than the arithmetic for a single vector): compiled, shared with
#: the compiled LM.
_exp_rotation_one = exp_rotation_one


# --------------------------------------------------------------------------------------------------
# Levenberg-Marquardt


@dataclass(frozen=True)
class _Noise:
    """Gaussian-uniform mixture for one fit: sigma (normalised units), outlier fraction, box volume."""

    sigma: float
    w0: float
    box_volume: float
    enabled: bool


def _lm(
    p: np.ndarray,
    st: _State,
    noise: _Noise,
    mode: str,
    scale_bounds: tuple[float, float],
    iterations: int,
    tol: float = 1e-4,
    bias: np.ndarray | float = 0.0,
    first_order: bool = True,
) -> tuple[_State, _Noise, np.ndarray]:
    """Weighted LM with EM re-weighting (compiled: ``_deformed_kernels.deformed_lm``); returns the
    state, the noise model and the final residuals (N,).

    Residuals: first-order Euclidean distances (radial ones over their gradient's norm) if
    ``first_order``, else radial distances; less ``bias`` (N,), normalised units. The step is kept
    feasible (scale and shape within bounds, a bend's curvature positive and below ``_MAX_BEND`` over
    the cross-section, a taper within [-1, 1]). ``tests/oracles.py`` holds the numpy statement of the
    same steps."""
    n = len(p)
    fields = [np.array(x, dtype=np.float64, order="C") for x in (st.scale, st.shape, st.rotation, st.centre)]
    deform = np.array(st.deform, dtype=np.float64)
    model = np.array([noise.sigma, noise.w0], dtype=np.float64)
    grad_lo, grad_hi = _GRAD_BOUNDS if first_order else (1.0, 1.0)
    out = np.empty(n)
    deformed_lm(
        np.ascontiguousarray(p, dtype=np.float64),
        (*fields, deform, mode == "bend"),
        (model, float(noise.box_volume), bool(noise.enabled)),
        (
            float(scale_bounds[0]),
            float(scale_bounds[1]),
            float(EPS_BOUNDS[0]),
            float(EPS_BOUNDS[1]),
            _MAX_BEND,
        ),
        (
            int(iterations),
            float(tol),
            np.ascontiguousarray(np.broadcast_to(np.asarray(bias, dtype=np.float64), (n,))),
            float(grad_lo),
            float(grad_hi),
            bool(first_order),
        ),
        out,
    )
    state = _State(scale=fields[0], shape=fields[1], rotation=fields[2], centre=fields[3], deform=deform)
    return state, _Noise(float(model[0]), float(model[1]), noise.box_volume, noise.enabled), out
