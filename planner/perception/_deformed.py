"""The deformed superquadric in normalised units: inverse deformations, the radial residual's
Jacobian with respect to all 13 parameters, and a weighted Levenberg-Marquardt on it.

Model (see :mod:`planner.perception.superquadric`): ``p = R bend(taper(q)) + t``, deformed about the
canonical z axis; one mode at a time. Parameters at the optimiser boundary: scale (3), shape (2),
local rotation vector (3), centre (3), deformation (2): (kx, ky) or (k, alpha).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from planner.perception._batch import (
    EPS_BOUNDS,
    _Batch,
    _clip,
    _cross,
    _dlogf_dq,
    _dlogf_dshape,
    _exp_rotation,
    _log_f,
    _sum3,
)
from planner.perception.outliers import _ellipsoid_area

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

    Returns q (N, 3) and, when ``jacobian``, the pull-back of gradients (a function taking dr/dq
    (N, 3) to dr/dd (N, 3)) and d(q)/d(k, alpha) (N, 3, 2) (central differences of the in-plane map
    for k, analytic for alpha)."""
    if abs(k) < 1e-12:
        return d, (lambda g: g), np.zeros((len(d), 3, 2))
    basis = _bend_basis(alpha)
    local = d @ basis.T
    r_b, z_b = local[:, 0], local[:, 2]
    r, z = _unbend_in_plane(r_b, z_b, k)
    q_local = np.column_stack([r, local[:, 1], z])
    q = q_local @ basis
    if not jacobian:
        return q, None, None
    big_d, kz = 1.0 - k * r_b, k * z_b
    h2 = big_d**2 + kz**2
    h = np.sqrt(h2)
    # The in-plane Jacobian d(r, z)/d(r_b, z_b); the across-plane coordinate is unchanged.
    j_rr, j_rz, j_zr, j_zz = big_d / h, -kz / h, kz / h2, big_d / h2

    def pull_back(g: np.ndarray) -> np.ndarray:
        g_local = g @ basis.T
        out = np.column_stack(
            [
                g_local[:, 0] * j_rr + g_local[:, 2] * j_zr,
                g_local[:, 1],
                g_local[:, 0] * j_rz + g_local[:, 2] * j_zz,
            ]
        )
        return out @ basis

    hk = 1e-6 * (1.0 + abs(k))
    r_p, z_p = _unbend_in_plane(r_b, z_b, k + hk)
    r_m, z_m = _unbend_in_plane(r_b, z_b, k - hk)
    d_k = np.column_stack([r_p - r_m, np.zeros_like(r), z_p - z_m]) @ basis / (2 * hk)
    # q = B^T f(B d) with dB/dalpha = T B: dq/dalpha = B^T J_f (T B d) + (T B)^T f.
    turn = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    t_local = d @ (turn @ basis).T
    moved = np.column_stack(
        [
            j_rr * t_local[:, 0] + j_rz * t_local[:, 2],
            t_local[:, 1],
            j_zr * t_local[:, 0] + j_zz * t_local[:, 2],
        ]
    )
    d_alpha = moved @ basis + q_local @ (turn @ basis)
    return q, pull_back, np.stack([d_k, d_alpha], axis=-1)


def _untaper(d: np.ndarray, taper: np.ndarray, a3: float):
    """Untaper (N, 3) points; returns q, d(q)/d(d) (N, 3, 3), d(q)/d(kx, ky) (N, 3, 2), d(q)/d(a3) (N, 3)."""
    f = np.maximum(1.0 + np.outer(d[:, 2] / a3, taper), 1e-6)  # (N, 2)
    q = np.column_stack([d[:, 0] / f[:, 0], d[:, 1] / f[:, 1], d[:, 2]])
    jac = np.zeros((len(d), 3, 3))
    jac[:, 0, 0], jac[:, 1, 1], jac[:, 2, 2] = 1.0 / f[:, 0], 1.0 / f[:, 1], 1.0
    jac[:, 0:2, 2] = -q[:, 0:2] * taper / (a3 * f)
    d_taper = np.zeros((len(d), 3, 2))
    d_taper[:, 0, 0] = -q[:, 0] * d[:, 2] / (a3 * f[:, 0])
    d_taper[:, 1, 1] = -q[:, 1] * d[:, 2] / (a3 * f[:, 1])
    d_a3 = np.zeros((len(d), 3))
    d_a3[:, 0:2] = q[:, 0:2] * taper * d[:, 2:3] / (a3**2 * f)
    return q, jac, d_taper, d_a3


class _Radial:
    """The radial residual (N,) at canonical points q (N, 3) of an undeformed superquadric, with its
    gradient (N, 3) and d/d(scale, shape) (N, 5) evaluated on first use (the LM needs them for
    accepted steps only)."""

    def __init__(self, q: np.ndarray, scale: np.ndarray, shape: np.ndarray):
        self._b = _Batch(
            scale[None],
            shape[None],
            np.eye(3)[None],
            np.zeros((1, 3)),
            np.full(1, np.nan),
            np.full(1, np.nan),
        )
        self._e1 = shape[0]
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


def _residual_value(p: np.ndarray, st: _State, mode: str) -> tuple[np.ndarray, tuple[np.ndarray, _Radial]]:
    """Radial residuals (N,) and what :func:`_residual_jacobian` needs of them (the points in the
    posed frame (N, 3) and the undeformed :class:`_Radial`): the LM asks for the Jacobian of accepted
    steps only."""
    d = (p - st.centre) @ st.rotation
    if mode == "bend":
        q = _unbend(d, *st.deform, jacobian=False)[0]
    else:
        q = _untaper(d, st.deform, st.scale[2])[0]
    rad = _Radial(q, st.scale, st.shape)
    return rad.r, (d, rad)


def _residual_jacobian(p: np.ndarray, st: _State, mode: str, radial: tuple) -> tuple[np.ndarray, np.ndarray]:
    """The Jacobian (N, 13) and the gradient norms (N,) of :func:`_residual`, from the ``radial``
    parts that :func:`_residual_value` returned for the same points and state."""
    d, rad = radial
    grad_q, d_shape = rad.derivatives()
    if mode == "bend":
        _, pull_back, d_def = _unbend(d, *st.deform, jacobian=True)
    else:
        _, jac_d, d_def, d_a3 = _untaper(d, st.deform, st.scale[2])

        def pull_back(g: np.ndarray) -> np.ndarray:
            return np.einsum("ni,nij->nj", g, jac_d)

    grad_d = pull_back(grad_q)
    jac = np.empty((len(p), _N_BASE + 2))
    jac[:, 0:5] = d_shape
    if mode == "taper":
        jac[:, 2] += (grad_q * d_a3).sum(axis=1)
    _cross(grad_d, d, out=jac[:, 5:8])
    jac[:, 8:11] = -(grad_d @ st.rotation.T)
    jac[:, 11:13] = np.einsum("ni,nik->nk", grad_q, d_def)
    return jac, np.sqrt(_sum3(grad_d * grad_d))


def _apply(st: _State, delta: np.ndarray, mode: str, scale_bounds: tuple[float, float]) -> _State:
    """The state moved by an LM step (13,), kept feasible."""
    scale = _clip(st.scale + delta[0:3], *scale_bounds)
    deform = st.deform + delta[11:13]
    if mode == "bend":
        k, alpha = deform
        if k < 0:  # the same arc, described with a positive curvature
            k, alpha = -k, alpha + np.pi
        k = min(k, _MAX_BEND / max(scale[0], scale[1]))
        deform = np.array([k, np.angle(np.exp(1j * alpha))])
    else:
        deform = np.clip(deform, -1.0, 1.0)
    return _State(
        scale=scale,
        shape=_clip(st.shape + delta[3:5], *EPS_BOUNDS),
        rotation=st.rotation @ _exp_rotation(delta[5:8]),
        centre=st.centre + delta[8:11],
        deform=deform,
    )


# --------------------------------------------------------------------------------------------------
# Levenberg-Marquardt


@dataclass(frozen=True)
class _Noise:
    """Gaussian-uniform mixture for one fit: sigma (normalised units), outlier fraction, box volume."""

    sigma: float
    w0: float
    box_volume: float
    enabled: bool

    def weights(self, e: np.ndarray, area: float) -> np.ndarray:
        if not self.enabled:
            return np.ones_like(e)
        p_in = (
            (1.0 - self.w0) * np.exp(-0.5 * (e / self.sigma) ** 2) / (np.sqrt(2 * np.pi) * self.sigma * area)
        )
        return p_in / (p_in + self.w0 / self.box_volume)

    def update(self, e: np.ndarray, w: np.ndarray, weighted_sse: float | None = None) -> _Noise:
        """M-step; ``weighted_sse`` is ``np.sum(w * e**2)`` if the caller has it."""
        sse = np.sum(w * e**2) if weighted_sse is None else weighted_sse
        sigma = max(float(np.sqrt(sse / max(w.sum(), 1e-12))), 1e-4)
        w0 = float(np.clip(1.0 - w.mean(), 1e-3, 0.5)) if self.enabled else 0.0
        return replace(self, sigma=sigma, w0=w0)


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
    initial: tuple[np.ndarray, tuple] | None = None,
) -> tuple[_State, _Noise, np.ndarray]:
    """Weighted LM with EM re-weighting; returns the state, the noise model and the final residuals (N,).

    Residuals: first-order Euclidean distances (radial ones over their gradient's norm) if
    ``first_order``, else radial distances; less ``bias`` (N,), normalised units. ``initial``:
    :func:`_residual_value` of ``p`` at ``st``, if the caller has it."""
    grad_bounds = _GRAD_BOUNDS if first_order else (1.0, 1.0)
    r, radial = _residual_value(p, st, mode) if initial is None else initial
    jac, gnorm = _residual_jacobian(p, st, mode, radial)
    lam = 1e-3
    for it in range(iterations):
        scale = 1.0 / _clip(gnorm, *grad_bounds)
        e, je = r * scale - bias, jac * scale[:, None]
        area = float(_ellipsoid_area(st.scale[None])[0])
        w = noise.weights(e, area)
        sse = np.sum(w * e**2)
        noise = noise.update(e, w, sse)
        cost = float(sse)
        jw = je * w[:, None]
        jtj = jw.T @ je
        diag = np.maximum(np.diag(jtj), 1e-9 * max(float(np.max(np.diag(jtj))), 1e-30))
        delta = -np.linalg.solve(jtj + lam * np.diag(diag), jw.T @ e)
        trial = _apply(st, delta, mode, scale_bounds)
        r_t, radial_t = _residual_value(p, trial, mode)
        cost_t = float(np.sum(w * (r_t * scale - bias) ** 2))
        if cost_t < cost:
            st, r = trial, r_t
            converged = cost - cost_t <= tol * cost
            # Radial residuals do not need the gradient norm: no Jacobian after the last step.
            if first_order or not (converged or it == iterations - 1):
                jac, gnorm = _residual_jacobian(p, trial, mode, radial_t)
            lam = max(lam * 0.3, 1e-9)
            if converged:
                break
        else:
            lam *= 10.0
            if lam > 1e8:
                break
    return st, noise, (r / np.clip(gnorm, *grad_bounds) if first_order else r)
