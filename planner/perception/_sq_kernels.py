"""Compiled (numba) evaluation of one undeformed superquadric at one point, shared by the kernels of
the fits (``_lm_kernels``, ``_deformed_kernels``) and of ``superquadric``.

In the canonical frame, with ``la = log a`` per axis: log F's parts (:func:`_parts`), the radial
residual (:func:`_point`), the unit normal (:func:`_normal`), the approximate closest surface point
(:func:`_foot`), and Rodrigues' rotation of one vector. Then the two kernels of ``superquadric``:
signed distances by refined radial foot points, and the arc-length tables of its surface sampling.
``tests/oracles.py`` states the same formulas in numpy. Compiled on first use and cached on disk
(``cache=True``) next to this file.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

#: Floor of |coordinate| before its logarithm.
_TINY = 1e-150
#: Below this, log(1 + t) is taken by log1p.
_LOG1P_BELOW = 1e-4


@njit(cache=True, nogil=True)
def _log_sum(x: float, y: float) -> tuple[float, float, float]:
    """log(e^x + e^y) and the shares e^x, e^y of the sum (as ``tests/oracles._log_sum``)."""
    t = math.exp(-abs(x - y))
    inv = 1.0 / (t + 1.0)
    total = math.log1p(t) + max(x, y) if t < _LOG1P_BELOW else math.log(t + 1.0) + max(x, y)
    if x >= y:
        return total, inv, t * inv
    return total, t * inv, inv


@njit(cache=True, nogil=True)
def _parts(q0, q1, q2, la1, la2, la3, two_e2, two_e1, e2_e1):
    """log F's parts at a canonical point: (lx, ly, lz, la, lg, lf, ux, uy, wg, wz)."""
    lx = (math.log(max(abs(q0), _TINY)) - la1) * two_e2
    ly = (math.log(max(abs(q1), _TINY)) - la2) * two_e2
    lz = (math.log(max(abs(q2), _TINY)) - la3) * two_e1
    la, ux, uy = _log_sum(lx, ly)
    lg = e2_e1 * la
    lf, wg, wz = _log_sum(lg, lz)
    return lx, ly, lz, la, lg, lf, ux, uy, wg, wz


@njit(cache=True, nogil=True)
def _point(q0, q1, q2, la1, la2, la3, two_over_e2, two_over_e1, e2_over_e1, half_e1):
    """Radial residual of one canonical point and what its Jacobian needs: (r, norm_q, big_e, lx, ly,
    lz, la, lg, lf, ux, uy, wg, wz)."""
    lx, ly, lz, la, lg, lf, ux, uy, wg, wz = _parts(
        q0, q1, q2, la1, la2, la3, two_over_e2, two_over_e1, e2_over_e1
    )
    norm_q = math.sqrt(q0 * q0 + q1 * q1 + q2 * q2)
    big_e = math.exp(-half_e1 * lf)
    return norm_q * (1.0 - big_e), norm_q, big_e, lx, ly, lz, la, lg, lf, ux, uy, wg, wz


@njit(cache=True, nogil=True)
def _radial_row(q0, q1, q2, pt, inv_a, inv_e1, two_e1, half_e1, row):
    """The radial residual's derivatives at a canonical point from its :func:`_point` tuple ``pt``:
    d/d(a1, a2, a3, e1, e2) into row[0:5] (``inv_a``: the inverse semi-axes), and its gradient with
    respect to the canonical point, returned (g0, g1, g2) (as ``oracles.radial_residual``)."""
    _r, norm_q, big_e, lx, ly, lz, la, lg, lf, ux, uy, wg, wz = pt
    c = norm_q * big_e * half_e1  # dr / d log F
    inv_n = (1.0 - big_e) / max(norm_q, 1e-300)
    s0 = q0 if abs(q0) >= _TINY else _TINY
    s1 = q1 if abs(q1) >= _TINY else _TINY
    s2 = q2 if abs(q2) >= _TINY else _TINY
    row[0] = c * (-two_e1 * wg * ux * inv_a[0])
    row[1] = c * (-two_e1 * wg * uy * inv_a[1])
    row[2] = c * (-two_e1 * wz * inv_a[2])
    row[3] = c * (-(wg * lg + wz * lz) * inv_e1) + 0.5 * norm_q * big_e * lf
    row[4] = c * (wg * (la - ux * lx - uy * ly) * inv_e1)
    g0 = inv_n * q0 + c * (two_e1 * (wg * ux) / s0)
    g1 = inv_n * q1 + c * (two_e1 * (wg * uy) / s1)
    g2 = inv_n * q2 + c * (two_e1 * wz / s2)
    return g0, g1, g2


@njit(cache=True, nogil=True)
def _pose_columns(g0, g1, g2, q0, q1, q2, rot, row):
    """The pose's columns of a residual's Jacobian row, from its gradient g with respect to the
    canonical point q (the local frame the rotation vector acts in): d/d rotation vector = g x q into
    row[5:8], d/d centre = -(rot g) into row[8:11]."""
    row[5] = g1 * q2 - g2 * q1
    row[6] = g2 * q0 - g0 * q2
    row[7] = g0 * q1 - g1 * q0
    row[8] = -(g0 * rot[0, 0] + g1 * rot[0, 1] + g2 * rot[0, 2])
    row[9] = -(g0 * rot[1, 0] + g1 * rot[1, 1] + g2 * rot[1, 2])
    row[10] = -(g0 * rot[2, 0] + g1 * rot[2, 1] + g2 * rot[2, 2])


@njit(cache=True, nogil=True)
def _to_canonical(p, k, rot, centre):
    """Point k of p (N, 3) in a hypothesis' canonical frame: (p[k] - centre) @ rot."""
    dx, dy, dz = p[k, 0] - centre[0], p[k, 1] - centre[1], p[k, 2] - centre[2]
    return (
        dx * rot[0, 0] + dy * rot[1, 0] + dz * rot[2, 0],
        dx * rot[0, 1] + dy * rot[1, 1] + dz * rot[2, 1],
        dx * rot[0, 2] + dy * rot[1, 2] + dz * rot[2, 2],
    )


@njit(cache=True, nogil=True)
def _normal(s0, s1, s2, ux, uy, wg, wz, two_e1):
    """Unit outward normal at a canonical point from log F's shares there, and |grad log F|."""
    g0 = two_e1 * (wg * ux) / (s0 if abs(s0) >= _TINY else _TINY)
    g1 = two_e1 * (wg * uy) / (s1 if abs(s1) >= _TINY else _TINY)
    g2 = two_e1 * wz / (s2 if abs(s2) >= _TINY else _TINY)
    gnorm = max(math.sqrt(g0 * g0 + g1 * g1 + g2 * g2), 1e-300)
    return g0 / gnorm, g1 / gnorm, g2 / gnorm, gnorm


@njit(cache=True, nogil=True)
def _foot(q0, q1, q2, la1, la2, la3, two_e2, two_e1, e2_e1, half_e1, e1_e2):
    """The approximate closest surface point of a canonical point (``oracles.foot_points`` with two
    refinements): (s0, s1, s2, whether the point is outside, and log F's parts at s: lx, ly, lz, la,
    lg, ux, uy, wg, wz)."""
    lx, ly, lz, la, lg, lf, ux, uy, wg, wz = _parts(q0, q1, q2, la1, la2, la3, two_e2, two_e1, e2_e1)
    f = math.exp(-half_e1 * lf)
    s0, s1, s2 = q0 * f, q1 * f, q2 * f
    shift = lf * e1_e2
    lx, ly, lz, la, lg = lx - shift, ly - shift, lz - lf, la - shift, lg - lf
    d0, d1, d2 = q0 - s0, q1 - s1, q2 - s2
    dist = d0 * d0 + d1 * d1 + d2 * d2
    outside = q0 * q0 + q1 * q1 + q2 * q2 > s0 * s0 + s1 * s1 + s2 * s2
    for _ in range(2):
        n0, n1, n2, _g = _normal(s0, s1, s2, ux, uy, wg, wz, two_e1)
        along = (q0 - s0) * n0 + (q1 - s1) * n1 + (q2 - s2) * n2
        x0, x1, x2 = q0 - along * n0, q1 - along * n1, q2 - along * n2
        nlx, nly, nlz, nla, nlg, nlf, nux, nuy, nwg, nwz = _parts(
            x0, x1, x2, la1, la2, la3, two_e2, two_e1, e2_e1
        )
        f = math.exp(-half_e1 * nlf)
        t0, t1, t2 = x0 * f, x1 * f, x2 * f
        d0, d1, d2 = q0 - t0, q1 - t1, q2 - t2
        d_new = d0 * d0 + d1 * d1 + d2 * d2
        if d_new < dist:
            shift = nlf * e1_e2
            s0, s1, s2 = t0, t1, t2
            lx, ly, lz, la, lg = nlx - shift, nly - shift, nlz - nlf, nla - shift, nlg - nlf
            ux, uy, wg, wz = nux, nuy, nwg, nwz
            dist = d_new
    return s0, s1, s2, outside, lx, ly, lz, la, lg, ux, uy, wg, wz


@njit(cache=True, nogil=True)
def _consts(scale, shape):
    e1, e2 = shape[0], shape[1]
    return (
        math.log(scale[0]),
        math.log(scale[1]),
        math.log(scale[2]),
        2.0 / e2,
        2.0 / e1,
        e2 / e1,
        0.5 * e1,
        e1 / e2,
    )


@njit(cache=True, nogil=True)
def _euclid_point(p, k, scale, shape, rot, centre, consts):
    """Canonical point k of p, its foot point and its signed distance (without a bias)."""
    la1, la2, la3, two_e2, two_e1, e2_e1, half_e1, e1_e2 = consts
    q0, q1, q2 = _to_canonical(p, k, rot, centre)
    foot = _foot(q0, q1, q2, la1, la2, la3, two_e2, two_e1, e2_e1, half_e1, e1_e2)
    s0, s1, s2, outside = foot[0], foot[1], foot[2], foot[3]
    d0, d1, d2 = q0 - s0, q1 - s1, q2 - s2
    r = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
    return (r if outside else -r), foot


@njit(cache=True, nogil=True)
def exp_rotation_one(x, y, z):
    """The rotation matrix (3, 3) of one rotation vector (Rodrigues)."""
    theta = math.sqrt(x * x + y * y + z * z)
    if theta < 1e-8:
        a, b = 1.0, 0.5
    else:
        a, b = math.sin(theta) / theta, (1.0 - math.cos(theta)) / (theta * theta)
    xx, yy, zz, xy, xz, yz = x * x, y * y, z * z, x * y, x * z, y * z
    e = np.empty((3, 3))
    e[0, 0], e[0, 1], e[0, 2] = 1.0 - b * (yy + zz), b * xy - a * z, b * xz + a * y
    e[1, 0], e[1, 1], e[1, 2] = b * xy + a * z, 1.0 - b * (xx + zz), b * yz - a * x
    e[2, 0], e[2, 1], e[2, 2] = b * xz - a * y, b * yz + a * x, 1.0 - b * (xx + yy)
    return e


@njit(cache=True, nogil=True)
def _rotation_one(rot, x, y, z, out):
    """out = rot @ exp([x, y, z]) (:func:`exp_rotation_one`)."""
    e = exp_rotation_one(x, y, z)
    for i in range(3):
        for j in range(3):
            out[i, j] = rot[i, 0] * e[0, j] + rot[i, 1] * e[1, j] + rot[i, 2] * e[2, j]


@njit(cache=True, nogil=True)
def surface_distance_radial(q, scale, shape, iterations, out):
    """Signed distances out (N,) of canonical points q (N, 3) to an undeformed superquadric, from each
    point's radial foot point refined as ``superquadric._refined_distance`` does (tangent-plane steps
    re-projected radially, a step that does not bring the point nearer undone and halved): the steps
    of ``surface_distance(..., resolution=None)``, point by point."""
    la1, la2, la3, two_e2, two_e1, e2_e1, half_e1, _ = _consts(scale, shape)
    for k in range(q.shape[0]):
        q0, q1, q2 = q[k, 0], q[k, 1], q[k, 2]
        lf_p = _parts(q0, q1, q2, la1, la2, la3, two_e2, two_e1, e2_e1)[5]
        f = math.exp(-half_e1 * lf_p)
        b0, b1, b2 = q0 * f, q1 * f, q2 * f
        d0, d1, d2 = q0 - b0, q1 - b1, q2 - b2
        best_d = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        step = 1.0
        for _ in range(iterations):
            t = _parts(b0, b1, b2, la1, la2, la3, two_e2, two_e1, e2_e1)
            n0, n1, n2, _g = _normal(b0, b1, b2, t[6], t[7], t[8], t[9], two_e1)
            o0, o1, o2 = q0 - b0, q1 - b1, q2 - b2
            dot = o0 * n0 + o1 * n1 + o2 * n2
            x0 = b0 + step * (o0 - dot * n0)
            x1 = b1 + step * (o1 - dot * n1)
            x2 = b2 + step * (o2 - dot * n2)
            f = math.exp(-half_e1 * _parts(x0, x1, x2, la1, la2, la3, two_e2, two_e1, e2_e1)[5])
            t0, t1, t2 = x0 * f, x1 * f, x2 * f
            d0, d1, d2 = q0 - t0, q1 - t1, q2 - t2
            d_new = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
            if d_new < best_d:
                b0, b1, b2, best_d = t0, t1, t2, d_new
                step = min(1.0, 2.0 * step)
            else:
                step = 0.5 * step
        out[k] = best_d if lf_p > 0 else -best_d


@njit(cache=True, nogil=True)
def arc_lengths(c, s, log_c, log_s, e, ax, ay):
    """Cumulative arc length (M,) of the curve (ax C^e, ay S^e) over a table of polar angles given by
    their cosines, sines and the logarithms of their absolute values (M,) (``Superquadric.
    _arc_length_angles``'s table): the unit superellipse's radius (|c|^(2/e) + |s|^(2/e))^(-e/2) at
    each angle, by exp and log (a third of the cost of three pows; to ~1e-15 relative), then the
    lengths of the chords, summed."""
    m = len(c)
    out = np.empty(m)
    out[0] = 0.0
    p, q = 2.0 / e, -0.5 * e
    prev_x = prev_y = 0.0
    for i in range(m):
        rad = math.exp(q * math.log(math.exp(p * log_c[i]) + math.exp(p * log_s[i])))
        x, y = ax * (c[i] * rad), ay * (s[i] * rad)
        if i > 0:
            out[i] = out[i - 1] + math.hypot(x - prev_x, y - prev_y)
        prev_x, prev_y = x, y
    return out
