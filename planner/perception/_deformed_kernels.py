"""Compiled (numba) Levenberg-Marquardt of one tapered or bent superquadric (``_deformed._lm``): radial
residuals of the undeformed superquadric at the untapered or unbent points and their Jacobian in all
13 parameters (``_deformed._residuals``), folded point by point into the damped normal equations.
``tests/oracles.py`` states the same steps in numpy (``deformed_residual``, ``deformed_lm``).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from planner.perception._lm_kernels import _SQRT_2PI, _accumulate, _mirror
from planner.perception._sq_kernels import (
    _consts,
    _point,
    _pose_columns,
    _radial_row,
    _rotation_one,
    _to_canonical,
)
from planner.perception.outliers import _area_of

#: Parameters of the deformed model: scale (3), shape (2), rotation (3), centre (3), deformation (2).
_N_DEFORMED = 13


@njit(cache=True, nogil=True)
def _deformed_point(p, k, scale, shape, rot, centre, deform, bend, consts, row):
    """Radial residual of point k of p (N, 3) of a tapered (``bend`` False: deform = (kx, ky)) or bent
    (deform = (k, alpha)) superquadric, its Jacobian row (13,) into ``row`` and the norm of its
    gradient in space."""
    la1, la2, la3, two_e2, two_e1, e2_e1, half_e1, _e1_e2 = consts
    d0, d1, d2 = _to_canonical(p, k, rot, centre)
    a3 = scale[2]
    kb = deform[0]
    bent = bend and abs(kb) >= 1e-12
    cb = sb = 0.0
    lu = lv = lz = rq = zq = 0.0
    fx = fy = z_a3 = 0.0
    if bent:
        cb, sb = math.cos(deform[1]), math.sin(deform[1])
        lu, lv, lz = cb * d0 + sb * d1, -sb * d0 + cb * d1, d2
        big_d = 1.0 - kb * lu
        h = math.hypot(big_d, kb * lz)
        rq = (2.0 * lu - kb * (lu * lu + lz * lz)) / (1.0 + h)
        zq = math.atan2(kb * lz, big_d) / kb
        q0, q1, q2 = rq * cb + lv * -sb, rq * sb + lv * cb, zq
    elif bend:
        q0, q1, q2 = d0, d1, d2
    else:
        z_a3 = d2 / a3
        fx = max(1.0 + z_a3 * deform[0], 1e-6)
        fy = max(1.0 + z_a3 * deform[1], 1e-6)
        q0, q1, q2 = d0 / fx, d1 / fy, d2
    pt = _point(q0, q1, q2, la1, la2, la3, two_e2, two_e1, e2_e1, half_e1)
    inv_a = (1.0 / scale[0], 1.0 / scale[1], 1.0 / a3)
    g0, g1, g2 = _radial_row(q0, q1, q2, pt, inv_a, 1.0 / shape[0], two_e1, half_e1, row)
    r = pt[0]
    if bent:  # ``oracles._bend_gradients``
        gu, gv, gz = cb * g0 + sb * g1, -sb * g0 + cb * g1, g2
        big_d, kz = 1.0 - kb * lu, kb * lz
        h2 = big_d * big_d + kz * kz
        h = math.sqrt(h2)
        dr_du, dr_dz, dz_du, dz_dz = big_d / h, -kz / h, kz / h2, big_d / h2
        ou = gu * dr_du + gz * dz_du
        oz = gu * dr_dz + gz * dz_dz
        rho2 = lu * lu + lz * lz
        dh = (kb * rho2 - lu) / h
        dr_dk = (-rho2 - rq * dh) / (1.0 + h)
        if abs(kb) < 1e-6:
            dz_dk = lu * lz + 2.0 * kb * (lu * lu * lz - lz**3 / 3.0)
        else:
            dz_dk = (lz / h2 - zq) / kb
        row[11] = gu * dr_dk + gz * dz_dk
        row[12] = gu * lv * (dr_du - 1.0) + gv * (rq - lu) + gz * lv * dz_du
        e0, e1, e2 = ou * cb + gv * -sb, ou * sb + gv * cb, oz
    elif bend:
        row[11] = row[12] = 0.0
        e0, e1, e2 = g0, g1, g2
    else:  # ``oracles._taper_gradients``
        kx, ky = deform[0], deform[1]
        gx, gy = g0 * q0 / fx, g1 * q1 / fy
        e0, e1 = g0 / fx, g1 / fy
        e2 = g2 - (gx * kx + gy * ky) / a3
        row[2] += (gx * kx + gy * ky) * z_a3 / a3
        row[11] = -gx * z_a3
        row[12] = -gy * z_a3
    _pose_columns(e0, e1, e2, d0, d1, d2, rot, row)
    return r, math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)


@njit(cache=True, nogil=True)
def _deformed_eval(p, scale, shape, rot, centre, deform, bend, r, gnorm, jac):
    """Residuals r (N,), gradient norms gnorm (N,) and Jacobian rows jac (N, 13) at every point."""
    consts = _consts(scale, shape)
    for k in range(p.shape[0]):
        r[k], gnorm[k] = _deformed_point(p, k, scale, shape, rot, centre, deform, bend, consts, jac[k])


@njit(cache=True, nogil=True)
def _solve_damped(a, b, out):
    """out = a^-1 b for the damped normal equations a (n, n) (Cholesky; LU if a is not positive
    definite to rounding)."""
    n = a.shape[0]
    low = np.zeros((n, n))
    for j in range(n):
        s = a[j, j]
        for m in range(j):
            s -= low[j, m] * low[j, m]
        if not s > 0.0:
            out[:] = np.linalg.solve(a, b)
            return
        low[j, j] = math.sqrt(s)
        for i in range(j + 1, n):
            t = a[i, j]
            for m in range(j):
                t -= low[i, m] * low[j, m]
            low[i, j] = t / low[j, j]
    y = np.empty(n)
    for i in range(n):
        t = b[i]
        for m in range(i):
            t -= low[i, m] * y[m]
        y[i] = t / low[i, i]
    for i in range(n - 1, -1, -1):
        t = y[i]
        for m in range(i + 1, n):
            t -= low[m, i] * out[m]
        out[i] = t / low[i, i]


@njit(cache=True, nogil=True)
def _bend_named(k, alpha):
    """One name for a bend: curvature k >= 0 and alpha in (-pi, pi] (a negative k is the same arc
    bent the other way)."""
    if k < 0.0:
        k, alpha = -k, alpha + math.pi
    return k, math.atan2(math.sin(alpha), math.cos(alpha))


@njit(cache=True, nogil=True)
def _take(state, trial):
    """An accepted LM step: the trial (scale, shape, rotation, centre, deformation) copied into the
    state's arrays."""
    scale, shape, rotation, centre, deform = state
    t_scale, t_shape, t_rot, t_centre, t_deform = trial
    scale[:] = t_scale
    shape[:] = t_shape
    rotation[:, :] = t_rot
    centre[:] = t_centre
    deform[:] = t_deform


@njit(cache=True, nogil=True)
def _damped_step(a, b, lam, out):
    """out = the Levenberg-Marquardt step of the normal equations whose upper triangle ``a`` (n, n)
    holds: ``a`` mirrored, its diagonal damped by ``lam`` times itself (floored at 1e-9 of its largest)
    in place, then :func:`_solve_damped` with ``b``."""
    n = a.shape[0]
    _mirror(a)
    top = 0.0
    for i in range(n):
        top = max(top, a[i, i])
    floor = 1e-9 * max(top, 1e-30)
    for i in range(n):
        a[i, i] += lam * max(a[i, i], floor)
    _solve_damped(a, b, out)


@njit(cache=True, nogil=True)
def deformed_lm(p, state, noise_model, bounds, run, out_r):
    """``_deformed._lm`` compiled, from small records (tuples):

    - ``state`` (scale (3,), shape (2,), rotation (3, 3), centre (3,), deform (2,), bend): updated in
      place (``bend``: the deformation is a bend (k, alpha), else a taper (kx, ky));
    - ``noise_model`` (noise (2,): sigma and w0, updated in place; box_volume; enabled);
    - ``bounds`` (scale_lo, scale_hi, eps_lo, eps_hi, max_bend);
    - ``run`` (iterations, tol, bias (N,), grad_lo, grad_hi, first_order): ``bias`` is subtracted from
      the scaled residuals; ``grad_lo``, ``grad_hi`` bound the first-order divisor (1, 1: radial).

    The final residuals (first-order or radial) are written into out_r (N,)."""
    scale, shape, rotation, centre, deform, bend = state
    noise, box_volume, enabled = noise_model
    scale_lo, scale_hi, eps_lo, eps_hi, max_bend = bounds
    iterations, tol, bias, grad_lo, grad_hi, first_order = run
    n = p.shape[0]
    r, gnorm, jac = np.empty(n), np.empty(n), np.empty((n, _N_DEFORMED))
    r_t, gnorm_t, jac_t = np.empty(n), np.empty(n), np.empty((n, _N_DEFORMED))
    _deformed_eval(p, scale, shape, rotation, centre, deform, bend, r, gnorm, jac)
    sc, e, w = np.empty(n), np.empty(n), np.empty(n)
    jtj = np.empty((_N_DEFORMED, _N_DEFORMED))
    jtr = np.empty(_N_DEFORMED)
    delta = np.empty(_N_DEFORMED)
    je = np.empty(_N_DEFORMED)
    t_scale, t_shape, t_deform = np.empty(3), np.empty(2), np.empty(2)
    t_rot, t_centre = np.empty((3, 3)), np.empty(3)
    lam = 1e-3
    for _ in range(iterations):
        sigma, w0 = noise[0], noise[1]
        area = _area_of(scale)
        norm_in = (1.0 - w0) / (_SQRT_2PI * sigma * area)
        p_out = w0 / box_volume
        sse = 0.0
        total = 0.0
        jtj[:, :] = 0.0
        jtr[:] = 0.0
        for k in range(n):
            sc[k] = 1.0 / min(max(gnorm[k], grad_lo), grad_hi)
            e[k] = r[k] * sc[k] - bias[k]
            if enabled:
                z = e[k] / sigma
                p_in = math.exp(-0.5 * z * z) * norm_in
                w[k] = p_in / (p_in + p_out)
            else:
                w[k] = 1.0
            sse += w[k] * (e[k] * e[k])
            total += w[k]
            for i in range(_N_DEFORMED):
                je[i] = jac[k, i] * sc[k]
            _accumulate(w[k], e[k], je, jtj, jtr, _N_DEFORMED)
        noise[0] = max(math.sqrt(sse / max(total, 1e-12)), 1e-4)
        noise[1] = min(max(1.0 - total / n, 1e-3), 0.5) if enabled else 0.0
        cost = sse
        _damped_step(jtj, jtr, lam, delta)
        # the step (``oracles.apply_step``), kept feasible
        for i in range(3):
            t_scale[i] = min(max(scale[i] - delta[i], scale_lo), scale_hi)
            t_centre[i] = centre[i] - delta[8 + i]
        for i in range(2):
            t_shape[i] = min(max(shape[i] - delta[3 + i], eps_lo), eps_hi)
        d0, d1 = deform[0] - delta[11], deform[1] - delta[12]
        if bend:
            d0, d1 = _bend_named(d0, d1)
            d0 = min(d0, max_bend / max(t_scale[0], t_scale[1]))
        else:
            d0, d1 = min(max(d0, -1.0), 1.0), min(max(d1, -1.0), 1.0)
        t_deform[0], t_deform[1] = d0, d1
        _rotation_one(rotation, -delta[5], -delta[6], -delta[7], t_rot)
        _deformed_eval(p, t_scale, t_shape, t_rot, t_centre, t_deform, bend, r_t, gnorm_t, jac_t)
        cost_t = 0.0
        for k in range(n):
            et = r_t[k] * sc[k] - bias[k]
            cost_t += w[k] * et * et
        if cost_t < cost:
            _take((scale, shape, rotation, centre, deform), (t_scale, t_shape, t_rot, t_centre, t_deform))
            r, r_t = r_t, r
            gnorm, gnorm_t = gnorm_t, gnorm
            jac, jac_t = jac_t, jac
            lam = max(lam * 0.3, 1e-9)
            if cost - cost_t <= tol * cost:
                break
        else:
            lam *= 10.0
            if lam > 1e8:
                break
    for k in range(n):
        out_r[k] = r[k] / min(max(gnorm[k], grad_lo), grad_hi) if first_order else r[k]
