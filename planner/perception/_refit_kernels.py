"""Compiled (numba) refit of one superquadric to the evidence (``evidence.hold_to_evidence``): a
Levenberg-Marquardt under scipy's soft-L1 loss over three kinds of residual, each with its Jacobian
row in the 13 parameters [log semi-axes (3), shape (2), local rotation vector (3), centre (3),
deformation (2): the taper (kx, ky) or the bend (k, alpha)]:

* the radial distance of each data point (``_deformed_kernels._deformed_point``);
* at each vertex of a mesh of the surface (fixed parameter angles), how far surface there is from
  being allowed (:func:`_violation_parts`: seen through by a camera, below the table, outside a full scan's
  hull, unsupported), by its gradient carried through the surface's parametrisation
  (:func:`_surface_point`);
* a size term: the sum of the semi-axes, or, for a round cross-section (``round_section``), the
  profile's semi-axis and twice the section's larger one (the section's smaller semi-axis, the depth
  no camera saw, is then free up to the seen width: a one-view sphere is not flattened).

``tests/oracles.py`` states the residuals and their Jacobian in numpy (``RefitOracle``).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from planner.perception._deformed_kernels import _bend_named, _damped_step, _deformed_point, _take
from planner.perception._lm_kernels import _accumulate
from planner.perception._neighbours import _nearest
from planner.perception._sq_kernels import _consts, _rotation_one

#: Parameters: log semi-axes (3), shape (2), local rotation vector (3), centre (3), deformation (2).
_N = 13
#: Modes of the deformation: none (the taper's columns dropped), a taper, a bend.
PLAIN, TAPER, BEND = 0, 1, 2
#: How far below the table (``support_z``) surface may reach, m: the noise, no more (with the
#: evidence's tolerance, a fit's unseen bottom sagged 4-7 mm through the table, and grasps with it).
_TABLE_TOLERANCE = 0.002
#: Weight of surface farther than the tolerance from every point inside the hull of a full scan,
#: against surface outside the hull (1): a closed fit over an open container leaves its lid there.
_UNSUPPORTED_WEIGHT = 0.25


@njit(cache=True, nogil=True)
def _spow(x, e):
    """sign(x) |x|^e (0 at 0)."""
    if x == 0.0:
        return 0.0
    return math.copysign(abs(x) ** e, x)


@njit(cache=True, nogil=True)
def _bend_terms(t):
    """(1 - cos t) / t and sin t / t, by series near t = 0."""
    if abs(t) < 1e-4:
        return 0.5 * t - t * t * t / 24.0, 1.0 - t * t / 6.0
    return (1.0 - math.cos(t)) / t, math.sin(t) / t


@njit(cache=True, nogil=True)
def _surface_point(ang, v, scale, shape, rot, centre, deform, mode, out, ds, dc, jb, derivatives):
    """The posed surface point at the angles of vertex v into ``out`` (3,) and, if ``derivatives``,
    its derivatives with respect to the 13 parameters into ``ds`` (3, 13) (``ang``: rows cos eta,
    sin eta, cos omega, sin omega, log|cos eta|, log|sin eta|, log|cos omega|, log|sin omega|; ``dc``
    (3, 7) and ``jb`` (3, 3): scratch)."""
    e1, e2 = shape[0], shape[1]
    ce, se, co, so = ang[0, v], ang[1, v], ang[2, v], ang[3, v]
    lce, lse, lco, lso = ang[4, v], ang[5, v], ang[6, v], ang[7, v]
    pe = _spow(ce, e1)
    c0 = scale[0] * pe * _spow(co, e2)
    c1 = scale[1] * pe * _spow(so, e2)
    c2 = scale[2] * _spow(se, e1)
    # dc (3, 7) in the canonical frame before pose: log a (3), e1, e2, deformation (2)
    dc[:, :] = 0.0
    if mode == BEND:
        dc[0, 0], dc[1, 1], dc[2, 2] = c0, c1, c2
        dc[0, 3], dc[1, 3], dc[2, 3] = c0 * lce, c1 * lce, c2 * lse
        dc[0, 4], dc[1, 4] = c0 * lco, c1 * lso
        k, alpha = deform[0], deform[1]
        ca, sa = math.cos(alpha), math.sin(alpha)
        r, s, z = ca * c0 + sa * c1, -sa * c0 + ca * c1, c2
        t = k * z
        cos_t, sin_t = math.cos(t), math.sin(t)
        g, sinc = _bend_terms(t)
        lb0, lb2 = r * cos_t + z * g, z * sinc - r * sin_t
        one_kr = 1.0 - k * r
        # d lb / d (r, s, z), then through the basis: d bent / d c = B^T D B
        d00, d02, d20, d22 = cos_t, sin_t * one_kr, -sin_t, cos_t * one_kr
        # B^T (D B), D B's rows: (d00 ca, d00 sa, d02), (-sa, ca, 0), (d20 ca, d20 sa, d22)
        jb[0, 0], jb[0, 1], jb[0, 2] = ca * d00 * ca + sa * sa, ca * d00 * sa - sa * ca, ca * d02
        jb[1, 0], jb[1, 1], jb[1, 2] = sa * d00 * ca - ca * sa, sa * d00 * sa + ca * ca, sa * d02
        jb[2, 0], jb[2, 1], jb[2, 2] = d20 * ca, d20 * sa, d22
        q0, q1, q2 = ca * lb0 - sa * s, sa * lb0 + ca * s, lb2
        # the deformation's columns: d / dk through t, d / d alpha through the basis
        if abs(t) < 1e-4:
            f, h = 0.5 - t * t / 8.0, -t / 3.0
        else:
            f = sin_t / t - (1.0 - cos_t) / (t * t)
            h = (t * cos_t - sin_t) / (t * t)
        dk0, dk2 = z * z * f - r * z * sin_t, z * z * h - r * z * cos_t
        # d(r, s) / d alpha = (s, -r); then d bent / d alpha = dB^T lb + B^T D (dB c)
        dl0, dl1 = s, -r
        da0, da1, da2 = d00 * dl0, dl1, d20 * dl0
        for j in range(5):
            x0, x1, x2 = dc[0, j], dc[1, j], dc[2, j]
            dc[0, j] = jb[0, 0] * x0 + jb[0, 1] * x1 + jb[0, 2] * x2
            dc[1, j] = jb[1, 0] * x0 + jb[1, 1] * x1 + jb[1, 2] * x2
            dc[2, j] = jb[2, 0] * x0 + jb[2, 1] * x1 + jb[2, 2] * x2
        dc[0, 5], dc[1, 5], dc[2, 5] = ca * dk0, sa * dk0, dk2
        dc[0, 6] = -sa * lb0 - ca * s + ca * da0 - sa * da1
        dc[1, 6] = ca * lb0 - sa * s + sa * da0 + ca * da1
        dc[2, 6] = da2
    else:
        kx, ky = deform[0], deform[1]
        sz = _spow(se, e1)
        fx, fy = 1.0 + kx * sz, 1.0 + ky * sz
        q0, q1, q2 = c0 * fx, c1 * fy, c2
        dc[0, 0], dc[1, 1], dc[2, 2] = q0, q1, q2
        dc[0, 3] = q0 * lce + c0 * kx * sz * lse
        dc[1, 3] = q1 * lce + c1 * ky * sz * lse
        dc[2, 3] = q2 * lse
        dc[0, 4], dc[1, 4] = q0 * lco, q1 * lso
        dc[0, 5], dc[1, 6] = c0 * sz, c1 * sz
    for i in range(3):
        out[i] = rot[i, 0] * q0 + rot[i, 1] * q1 + rot[i, 2] * q2 + centre[i]
    if not derivatives:
        return
    ds[:, :] = 0.0
    for i in range(3):
        for j in range(5):
            ds[i, j] = rot[i, 0] * dc[0, j] + rot[i, 1] * dc[1, j] + rot[i, 2] * dc[2, j]
        for j in range(2):
            ds[i, 11 + j] = rot[i, 0] * dc[0, 5 + j] + rot[i, 1] * dc[1, 5 + j] + rot[i, 2] * dc[2, 5 + j]
        # d / d local rotation vector: R (e_j x q)
        ds[i, 5] = rot[i, 1] * -q2 + rot[i, 2] * q1
        ds[i, 6] = rot[i, 0] * q2 - rot[i, 2] * q0
        ds[i, 7] = -rot[i, 0] * q1 + rot[i, 1] * q0
        ds[i, 8 + i] = 1.0


@njit(cache=True, nogil=True)
def _sees_through(evidence, v, s0, s1, s2):
    """Whether camera v's ray through s met nothing within the tolerance of it (``evidence._View``)."""
    origins, axes, corners, cells, shapes, offsets, ranges = evidence[0]
    tol = evidence[4]
    d0, d1, d2 = s0 - origins[v, 0], s1 - origins[v, 1], s2 - origins[v, 2]
    a = axes[v]
    u = a[0, 0] * d0 + a[0, 1] * d1 + a[0, 2] * d2
    w = a[1, 0] * d0 + a[1, 1] * d1 + a[1, 2] * d2
    depth = max(a[2, 0] * d0 + a[2, 1] * d1 + a[2, 2] * d2, 1e-9)
    h, wd = shapes[v, 0], shapes[v, 1]
    top = float(max(h, wd))
    f0 = (u / depth - corners[v, 0]) / cells[v]
    f1 = (w / depth - corners[v, 1]) / cells[v]
    f0 = -1.0 if f0 != f0 else min(max(f0, -1.0), top)
    f1 = -1.0 if f1 != f1 else min(max(f1, -1.0), top)
    i, j = int(math.floor(f0)), int(math.floor(f1))
    met = np.inf
    if 0 <= i < h and 0 <= j < wd:
        met = ranges[offsets[v] + i * wd + j]
    return math.sqrt(d0 * d0 + d1 * d1 + d2 * d2) < met - tol


@njit(cache=True, nogil=True)
def _excess(cloud, s0, s1, s2, tol, best_d, best_i, g, weight):
    """Excess over ``tol`` of the distance from s to the nearest point of ``cloud`` (points, grid);
    its gradient times ``weight`` added into g (3,). The search stops at any point within the
    tolerance (a hair inside it, so that the excess is exactly 0 as for the nearest)."""
    p, grid = cloud
    _nearest(p, grid, s0, s1, s2, best_d, best_i, (tol * (1.0 - 1e-9)) ** 2)
    near = math.sqrt(best_d[0])
    excess = max(near - tol, 0.0)
    if excess > 0.0:
        j = best_i[0]
        inv = weight / max(near, 1e-12)
        g[0] += (s0 - p[j, 0]) * inv
        g[1] += (s1 - p[j, 1]) * inv
        g[2] += (s2 - p[j, 2]) * inv
    return excess


@njit(cache=True, nogil=True)
def _violation_parts(evidence, s, g, best_d, best_i):
    """Surface at s (3,): how far it is contradicted (seen through, below the table, outside a full
    scan's hull) and merely unsupported (a full scan's: farther than the tolerance from every point),
    m each; the gradient of their sum as the refit weighs it (hard + ``_UNSUPPORTED_WEIGHT`` soft)
    into g (3,). ``evidence`` is (views, cloud, hull (4, F) or (4, 0), support_z, tolerance)."""
    views, cloud, hull, support_z, tol = evidence
    g[:] = 0.0
    s0, s1, s2 = s[0], s[1], s[2]
    n_views = views[0].shape[0]
    if n_views > 0:
        seen = False
        for v in range(n_views):
            if _sees_through(evidence, v, s0, s1, s2):
                seen = True
                break
        hard = _excess(cloud, s0, s1, s2, tol, best_d, best_i, g, 1.0) if seen else 0.0
        below = max(support_z - _TABLE_TOLERANCE - s2, 0.0)
        if below > 0.0:
            g[2] -= 1.0
        return hard + below, 0.0
    soft = _excess(cloud, s0, s1, s2, tol, best_d, best_i, g, _UNSUPPORTED_WEIGHT)
    if hull.shape[1] == 0:
        return 0.0, soft
    best, facet = -np.inf, 0
    for f in range(hull.shape[1]):
        dist = s0 * hull[0, f] + s1 * hull[1, f] + s2 * hull[2, f] + hull[3, f]
        if dist > best:
            best, facet = dist, f
    hard = max(best - tol, 0.0)
    if hard > 0.0:
        for i in range(3):
            g[i] += hull[i, facet]
    return hard, soft


@njit(cache=True, nogil=True)
def violations(evidence, s, hard, soft):
    """:func:`_violation_parts` of every point of s (N, 3) into hard (N,) and soft (N,)."""
    g = np.empty(3)
    best_d, best_i = np.empty(1), np.empty(1, dtype=np.int64)
    for i in range(s.shape[0]):
        hard[i], soft[i] = _violation_parts(evidence, s[i], g, best_d, best_i)


@njit(cache=True, nogil=True)
def _residuals(pts, ang, weight, evidence, state, mode, size, r, jac):
    """Residuals r (P + V + 1,) and their Jacobian jac (P + V + 1, 13) at ``state`` (scale, shape,
    rotation, centre, deformation): the points' radial distances, the vertices' weighted violations,
    the size term (``size``: its weight, and 1.0 for a round section's, :func:`_size_term`)."""
    scale, shape, rot, centre, deform = state
    n = pts.shape[0]
    consts = _consts(scale, shape)
    for k in range(n):
        r[k], _ = _deformed_point(pts, k, scale, shape, rot, centre, deform, mode == BEND, consts, jac[k])
        for i in range(3):
            jac[k, i] *= scale[i]  # d / d log a
    s, ds, g = np.empty(3), np.empty((3, _N)), np.empty(3)
    dc, jb = np.empty((3, 7)), np.empty((3, 3))
    best_d, best_i = np.empty(1), np.empty(1, dtype=np.int64)
    for v in range(ang.shape[1]):
        _surface_point(ang, v, scale, shape, rot, centre, deform, mode, s, ds, dc, jb, False)
        row = n + v
        hard, soft = _violation_parts(evidence, s, g, best_d, best_i)
        r[row] = weight[v] * (hard + _UNSUPPORTED_WEIGHT * soft)
        if g[0] == 0.0 and g[1] == 0.0 and g[2] == 0.0:  # allowed surface: a zero row
            jac[row, :] = 0.0
            continue
        _surface_point(ang, v, scale, shape, rot, centre, deform, mode, s, ds, dc, jb, True)
        for j in range(_N):
            jac[row, j] = weight[v] * (g[0] * ds[0, j] + g[1] * ds[1, j] + g[2] * ds[2, j])
    last = n + ang.shape[1]
    jac[last, :] = 0.0
    r[last] = _size_term(scale, size[0], size[1] > 0.0, jac[last])


@njit(cache=True, nogil=True)
def _size_term(scale, weight, round_section, row):
    """The size residual and its derivatives by the log semi-axes into ``row[:3]``: ``weight`` times
    the sum of the semi-axes, or, with ``round_section``, times a3 + 2 max(a1, a2): the section's
    smaller semi-axis costs nothing up to the larger one's length."""
    if not round_section:
        for i in range(3):
            row[i] = weight * scale[i]
        return weight * (scale[0] + scale[1] + scale[2])
    big = 0 if scale[0] >= scale[1] else 1
    row[big] = 2.0 * weight * scale[big]
    row[1 - big] = 0.0
    row[2] = weight * scale[2]
    return weight * (2.0 * scale[big] + scale[2])


@njit(cache=True, nogil=True)
def _robust_cost(r, f_scale):
    """scipy's soft-L1 cost of r, without the last residual (the size term) and with it."""
    total = 0.0
    for k in range(len(r) - 1):
        z = r[k] / f_scale
        total += math.sqrt(1.0 + z * z) - 1.0
    z = r[-1] / f_scale
    return f_scale * f_scale * total, f_scale * f_scale * (total + math.sqrt(1.0 + z * z) - 1.0)


@njit(cache=True, nogil=True)
def refit_lm(pts, ang, weight, evidence, state, mode, run):
    """The refit's Levenberg-Marquardt from ``state`` (scale (3,), shape (2,), rotation (3, 3), centre
    (3,), deformation (2,); updated in place) in ``mode`` (:data:`PLAIN`, :data:`TAPER`, :data:`BEND`).
    ``run``: (size_weight, round_section (1.0 or 0.0, :func:`_size_term`), f_scale, shape_lo,
    shape_hi, max_evaluations, tol). The loss is scipy's
    soft-L1 at f_scale, minimised by reweighted Gauss-Newton steps (weights 1 / sqrt(1 + (r / f)^2));
    the shape is kept in bounds, a taper in [-1, 1]. Returns the soft-L1 cost without the size term."""
    size_weight, round_section, f_scale, shape_lo, shape_hi, max_evaluations, tol = run
    size = (size_weight, round_section)
    scale, shape, rot, centre, deform = state
    n_points = pts.shape[0]
    m = n_points + ang.shape[1] + 1
    n_free = 11 if mode == PLAIN else _N
    r, jac = np.empty(m), np.empty((m, _N))
    r_t, jac_t = np.empty(m), np.empty((m, _N))
    _residuals(pts, ang, weight, evidence, state, mode, size, r, jac)
    _, cost = _robust_cost(r, f_scale)
    t_scale, t_shape, t_rot = np.empty(3), np.empty(2), np.empty((3, 3))
    t_centre, t_deform = np.empty(3), np.empty(2)
    trial = (t_scale, t_shape, t_rot, t_centre, t_deform)
    a, b, delta = np.empty((n_free, n_free)), np.empty(n_free), np.empty(n_free)
    normal = np.empty((n_free, n_free))  # the undamped normal equations at ``state``
    lam = 1e-3
    evaluations = 1
    fresh = True
    while evaluations < max_evaluations:
        if fresh:  # a rejected step leaves r and jac, and so the normal equations, as they were
            normal[:, :] = 0.0
            b[:] = 0.0
            for k in range(m):
                if r[k] == 0.0 and n_points <= k < m - 1:
                    continue  # a vertex on allowed surface: a zero row
                z = r[k] / f_scale
                w = 1.0 / math.sqrt(1.0 + z * z)
                if n_free == _N:  # sizes the compiler knows: the loops unroll
                    _accumulate(w, r[k], jac[k], normal, b, _N)
                else:
                    _accumulate(w, r[k], jac[k], normal, b, 11)
        a[:, :] = normal
        _damped_step(a, b, lam, delta)
        for i in range(3):
            t_scale[i] = scale[i] * math.exp(min(max(-delta[i], -2.0), 2.0))
            t_centre[i] = centre[i] - delta[8 + i]
        for i in range(2):
            t_shape[i] = min(max(shape[i] - delta[3 + i], shape_lo), shape_hi)
        if mode == TAPER:
            for i in range(2):
                t_deform[i] = min(max(deform[i] - delta[11 + i], -1.0), 1.0)
        elif mode == BEND:
            t_deform[0], t_deform[1] = _bend_named(deform[0] - delta[11], deform[1] - delta[12])
        else:
            t_deform[:] = deform
        _rotation_one(rot, -delta[5], -delta[6], -delta[7], t_rot)
        _residuals(pts, ang, weight, evidence, trial, mode, size, r_t, jac_t)
        evaluations += 1
        _, cost_t = _robust_cost(r_t, f_scale)
        fresh = cost_t < cost
        if fresh:
            _take(state, trial)
            r, r_t = r_t, r
            jac, jac_t = jac_t, jac
            lam = max(lam * 0.3, 1e-9)
            if cost - cost_t <= tol * cost:
                break
            cost = cost_t
        else:
            lam *= 10.0
            if lam > 1e8:
                break
    return _robust_cost(r, f_scale)[0]
