"""Compiled (numba) kernels of perception's hot loops, each point visited once.

The numpy code they stand in for evaluates residuals, Jacobians and distances array by array: an LM
iteration costs some 150 numpy calls, whose fixed overhead, not their arithmetic, bounded the fits on
the few hundred points a hypothesis search uses. Here:

- ``lm``: the weighted LM with EM re-weighting of ``_lm._lm`` on the radial or the (near-)Euclidean
  residual; each iteration folds every point's residual, E-step weight and Jacobian row at once into
  the weighted normal equations (J^T W J, J^T W r): no (H, N, 11) array is built. The points are
  evaluated once an iteration: the trial step's evaluation also builds the next iteration's system,
  used if the step is accepted; the Euclidean LM's first system can come from the foot records of
  ``euclidean_feet``. Formulas: ``tests/oracles.py`` states them in numpy (``radial_residual``,
  ``foot_points``, ``euclidean_residual``, ``batch_lm``);
- ``deformed_lm``: the tapered or bent superquadric's LM (13 parameters);
- ``euclidean_feet``, ``noise_bias``, ``mixture_em``: the final fits' foot points, noise bias and the
  outlier model's EM rounds on fixed residuals;
- ``kth_neighbour_distance`` (the fits' dense subsample), ``surface_distance_radial``
  (``superquadric.surface_distance`` from radial foot points), ``lloyd``
  (k-means iterations), ``merge_cost`` (the convex merging's cost), ``arc_lengths`` (the arc-length
  tables of the surface sampling), ``axis_mass``, ``block_increments`` and ``dense_block_sums``
  (the occupancy grid's Gaussian masses, log-odds increments and their sums per cell).

Tests hold each to numpy code (``tests/oracles.py`` for the fits; numpy, scipy and scikit-learn
elsewhere) with stated tolerances: two computations of one formula may differ by a few ulp on another
CPU (another order of a sum, libm's erf where scipy has its own). Compiled on first use (about 30 s on
this project's machine) and
cached on disk (``cache=True``) next to this file.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

_TINY = 1e-150
#: Below this, log(1 + t) loses digits that log1p keeps (and log1p costs twice as much).
_LOG1P_BELOW = 1e-4
_SQRT_2PI = math.sqrt(2.0 * math.pi)
_SQRT1_2 = math.sqrt(0.5)


@njit(cache=True, nogil=True)
def _log_sum(x: float, y: float) -> tuple[float, float, float]:
    """log(e^x + e^y) and the shares e^x, e^y of the sum (as ``_batch._log_sum``)."""
    t = math.exp(-abs(x - y))
    inv = 1.0 / (t + 1.0)
    total = math.log1p(t) + max(x, y) if t < _LOG1P_BELOW else math.log(t + 1.0) + max(x, y)
    if x >= y:
        return total, inv, t * inv
    return total, t * inv, inv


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
def _to_canonical(p, k, rot, centre):
    """Point k of p (N, 3) in a hypothesis' canonical frame: (p[k] - centre) @ rot."""
    dx, dy, dz = p[k, 0] - centre[0], p[k, 1] - centre[1], p[k, 2] - centre[2]
    return (
        dx * rot[0, 0] + dy * rot[1, 0] + dz * rot[2, 0],
        dx * rot[0, 1] + dy * rot[1, 1] + dz * rot[2, 1],
        dx * rot[0, 2] + dy * rot[1, 2] + dz * rot[2, 2],
    )


@njit(cache=True, nogil=True)
def _weight(r, inv_s, norm_in, p_out, enabled):
    """E-step weight of a residual: the posterior of the Gaussian inlier (1 without the outlier model)."""
    if not enabled:
        return 1.0
    z = r * inv_s
    p_in = norm_in * math.exp(-0.5 * z * z)
    return p_in / (p_in + p_out)


@njit(cache=True, nogil=True)
def _accumulate(w, r, row, jtj, jtr):
    """Add a point's weighted Jacobian row to the normal equations (the upper triangle of jtj)."""
    for i in range(11):
        wi = w * row[i]
        jtr[i] += wi * r
        for j in range(i, 11):
            jtj[i, j] += wi * row[j]


@njit(cache=True, nogil=True)
def _symmetrise(jtj):
    for i in range(11):
        for j in range(i):
            jtj[i, j] = jtj[j, i]


@njit(cache=True, nogil=True)
def _system(
    p, scale, shape, rot, centre, sigma, w0, area, volume, enabled, w_prev, r_out, w_out, jtj, jtr, row
):
    """One hypothesis at its points p (N, 3): radial residuals r_out (N,), E-step weights w_out (N,)
    under (sigma, w0, area, volume; all 1 unless ``enabled``), and the weighted normal equations jtj
    (11, 11), jtr (11,). Returns the cost under the weights w_prev (N,) (what :func:`_cost` returns;
    w_prev may be w_out, read before it is written), the weighted cost and the weights' sum."""
    a1, a2, a3 = scale[0], scale[1], scale[2]
    la1, la2, la3 = math.log(a1), math.log(a2), math.log(a3)
    e1, e2 = shape[0], shape[1]
    two_e1, two_e2, inv_e1 = 2.0 / e1, 2.0 / e2, 1.0 / e1
    e2_e1, half_e1 = e2 / e1, 0.5 * e1
    norm_in = (1.0 - w0) / (_SQRT_2PI * sigma * area)
    p_out = w0 / volume
    inv_a1, inv_a2, inv_a3, inv_s = 1.0 / a1, 1.0 / a2, 1.0 / a3, 1.0 / sigma
    jtj[:, :] = 0.0
    jtr[:] = 0.0
    cost_prev = 0.0
    cost = 0.0
    wsum = 0.0
    for k in range(p.shape[0]):
        q0, q1, q2 = _to_canonical(p, k, rot, centre)
        r, norm_q, big_e, lx, ly, lz, la, lg, lf, ux, uy, wg, wz = _point(
            q0, q1, q2, la1, la2, la3, two_e2, two_e1, e2_e1, half_e1
        )
        cost_prev += w_prev[k] * r * r
        w = _weight(r, inv_s, norm_in, p_out, enabled)
        r_out[k] = r
        w_out[k] = w
        cost += w * r * r
        wsum += w
        # the Jacobian row (as oracles.radial_residual's)
        c = norm_q * big_e * half_e1
        inv_n = (1.0 - big_e) / max(norm_q, 1e-300)
        s0 = q0 if abs(q0) >= _TINY else _TINY
        s1 = q1 if abs(q1) >= _TINY else _TINY
        s2 = q2 if abs(q2) >= _TINY else _TINY
        g0 = inv_n * q0 + c * (two_e1 * (wg * ux) / s0)
        g1 = inv_n * q1 + c * (two_e1 * (wg * uy) / s1)
        g2 = inv_n * q2 + c * (two_e1 * wz / s2)
        row[0] = c * (-two_e1 * wg * ux * inv_a1)
        row[1] = c * (-two_e1 * wg * uy * inv_a2)
        row[2] = c * (-two_e1 * wz * inv_a3)
        row[3] = c * (-(wg * lg + wz * lz) * inv_e1) + 0.5 * norm_q * big_e * lf
        row[4] = c * (wg * (la - ux * lx - uy * ly) * inv_e1)
        row[5] = g1 * q2 - g2 * q1
        row[6] = g2 * q0 - g0 * q2
        row[7] = g0 * q1 - g1 * q0
        row[8] = -(g0 * rot[0, 0] + g1 * rot[0, 1] + g2 * rot[0, 2])
        row[9] = -(g0 * rot[1, 0] + g1 * rot[1, 1] + g2 * rot[1, 2])
        row[10] = -(g0 * rot[2, 0] + g1 * rot[2, 1] + g2 * rot[2, 2])
        _accumulate(w, r, row, jtj, jtr)
    _symmetrise(jtj)
    return cost_prev, cost, wsum


@njit(cache=True, nogil=True)
def _cost(p, scale, shape, rot, centre, w, r_out):
    """Radial residuals r_out (N,) of one hypothesis at its points p (N, 3), and their cost sum(w r^2)
    under fixed weights w (N,)."""
    la1, la2, la3 = math.log(scale[0]), math.log(scale[1]), math.log(scale[2])
    e1, e2 = shape[0], shape[1]
    two_e1, two_e2, e2_e1, half_e1 = 2.0 / e1, 2.0 / e2, e2 / e1, 0.5 * e1
    cost = 0.0
    for k in range(p.shape[0]):
        q0, q1, q2 = _to_canonical(p, k, rot, centre)
        r = _point(q0, q1, q2, la1, la2, la3, two_e2, two_e1, e2_e1, half_e1)[0]
        r_out[k] = r
        cost += w[k] * r * r
    return cost


@njit(cache=True, nogil=True)
def _rotation_step(rot, w, out):
    """out = rot @ exp(w) (Rodrigues), rot (3, 3), w (3,), as ``_batch._exp_rotation``."""
    theta = math.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2])
    if theta < 1e-8:
        a, b = 1.0, 0.5
    else:
        a, b = math.sin(theta) / theta, (1.0 - math.cos(theta)) / (theta * theta)
    k = np.zeros((3, 3))
    k[0, 1], k[0, 2], k[1, 2] = -w[2], w[1], -w[0]
    k[1, 0], k[2, 0], k[2, 1] = w[2], -w[1], w[0]
    e = np.eye(3) + a * k + b * (k @ k)
    out[:, :] = rot @ e


@njit(cache=True, nogil=True)
def _evaluate(
    euclidean,
    p,
    bias,
    scale,
    shape,
    rot,
    centre,
    sigma,
    w0,
    area,
    volume,
    enabled,
    w_prev,
    r_out,
    w_out,
    jtj,
    jtr,
    row,
    feet,
):
    """:func:`_euclid_system` (``bias`` (N,), ``feet`` (N, 13) or empty) or :func:`_system` (``bias``
    and ``feet`` not read)."""
    if euclidean:
        return _euclid_system(
            p,
            bias,
            scale,
            shape,
            rot,
            centre,
            sigma,
            w0,
            area,
            volume,
            enabled,
            w_prev,
            r_out,
            w_out,
            jtj,
            jtr,
            row,
            feet,
        )
    return _system(
        p, scale, shape, rot, centre, sigma, w0, area, volume, enabled, w_prev, r_out, w_out, jtj, jtr, row
    )


@njit(cache=True, nogil=True)
def lm(
    p,
    prow,
    euclidean,
    bias,
    scale,
    shape,
    rotation,
    centre,
    sigma,
    w0,
    area,
    volume,
    enabled,
    sigma_min,
    iterations,
    lo,
    hi,
    eps_lo,
    eps_hi,
    tol,
    owner,
    r,
    feet,
):
    """The weighted LM with EM re-weighting of ``_lm._lm``, compiled, on the radial residual or (if
    ``euclidean``) on the Euclidean one less ``bias`` (H, N) (not read otherwise): the batch
    (scale (H, 3), shape (H, 2), rotation (H, 3, 3), centre (H, 3), noise sigma (H,), w0 (H,)) is
    updated in place; hypothesis h sees the points p[prow[h]] (p: (M, N, 3)); ``lo``, ``hi`` (H, 3)
    bound the scales; ``owner`` (H,) is the cloud of every hypothesis (all 0: one cloud); ``feet``
    (H, N, 13): the Euclidean residual's foot records at the start (:func:`euclidean_feet`), which
    spare the first iteration finding the foot points again, or empty (H = 0).
    Writes the residuals at the result into r (H, N)."""
    h_count, n = len(prow), p.shape[1]
    lam = np.full(h_count, 1e-3)
    active = np.ones(h_count, dtype=np.bool_)
    done = np.zeros(h_count, dtype=np.bool_)
    ok = np.zeros(h_count, dtype=np.bool_)
    w = np.empty((h_count, n))
    r_t = np.empty(n)
    jtj = np.empty((11, 11))
    jtr = np.empty(11)
    row = np.empty(11)
    t_scale = np.empty(3)
    t_shape = np.empty(2)
    t_rot = np.empty((3, 3))
    t_centre = np.empty(3)
    # The system at an accepted trial point, built with the trial's evaluation: it is the next
    # iteration's (that iteration's noise model is known by then), so that iteration reads it.
    ready = np.zeros(h_count, dtype=np.bool_)
    jtj_next = np.empty((h_count, 11, 11))
    jtr_next = np.empty((h_count, 11))
    w_next = np.empty((h_count, n))
    cost_next = np.empty(h_count)
    wsum_next = np.empty(h_count)
    no_feet = np.empty((0, 13))
    for it in range(iterations):
        last = it == iterations - 1
        for h in range(h_count):
            if not active[h]:
                continue
            pts = p[prow[h]]
            if ready[h]:
                jtj[:, :] = jtj_next[h]
                jtr[:] = jtr_next[h]
                w[h] = w_next[h]
                cost, wsum = cost_next[h], wsum_next[h]
            else:
                cost, wsum = _evaluate(
                    euclidean,
                    pts,
                    bias[h],
                    scale[h],
                    shape[h],
                    rotation[h],
                    centre[h],
                    sigma[h],
                    w0[h],
                    area[h],
                    volume[h],
                    enabled,
                    w[h],
                    r[h],
                    w[h],
                    jtj,
                    jtr,
                    row,
                    feet[h] if it == 0 and feet.shape[0] > 0 else no_feet,
                )[1:]
            sigma[h] = max(math.sqrt(cost / max(wsum, 1e-12)), sigma_min)
            w0[h] = min(max(1.0 - wsum / n, 1e-3), 0.5) if enabled else 0.0
            for i in range(11):
                jtj[i, i] += lam[h] * max(jtj[i, i], 1e-12)
            delta = -np.linalg.solve(jtj, jtr)
            for i in range(3):
                t_scale[i] = min(max(scale[h, i] + delta[i], lo[h, i]), hi[h, i])
                t_centre[i] = centre[h, i] + delta[8 + i]
            for i in range(2):
                t_shape[i] = min(max(shape[h, i] + delta[3 + i], eps_lo), eps_hi)
            _rotation_step(rotation[h], delta[5:8], t_rot)
            if last:  # no iteration follows: the trial's cost alone
                if euclidean:
                    cost_t = _euclid_cost(pts, bias[h], t_scale, t_shape, t_rot, t_centre, w[h], r_t)
                else:
                    cost_t = _cost(pts, t_scale, t_shape, t_rot, t_centre, w[h], r_t)
            else:
                cost_t, cost_next[h], wsum_next[h] = _evaluate(
                    euclidean,
                    pts,
                    bias[h],
                    t_scale,
                    t_shape,
                    t_rot,
                    t_centre,
                    sigma[h],
                    w0[h],
                    area[h],
                    volume[h],
                    enabled,
                    w[h],
                    r_t,
                    w_next[h],
                    jtj_next[h],
                    jtr_next[h],
                    row,
                    no_feet,
                )
            ok[h] = cost_t < cost
            ready[h] = ok[h] and not last
            lam[h] = min(max(lam[h] * 0.3 if ok[h] else lam[h] * 10.0, 1e-9), 1e9)
            done[h] = (ok[h] and cost - cost_t <= tol * cost) or cost <= 1e-24 * n or lam[h] >= 1e8
            if ok[h]:
                scale[h] = t_scale
                shape[h] = t_shape
                rotation[h] = t_rot
                centre[h] = t_centre
                r[h] = r_t
        # a cloud stops when all its (active) hypotheses are done, as it would alone; all stop together
        # when every cloud has (one cloud: when all its hypotheses are done)
        finished = np.zeros(h_count, dtype=np.bool_)
        for h in range(h_count):
            if active[h]:
                finished[h] = True
                for g in range(h_count):
                    if active[g] and owner[g] == owner[h] and not done[g]:
                        finished[h] = False
                        break
        all_stopped = True
        for h in range(h_count):
            if active[h] and not finished[h]:
                all_stopped = False
        if not all_stopped:
            active &= ~finished
        if all_stopped:
            break


@njit(cache=True, nogil=True)
def radial_residuals(p, prow, scale, shape, rotation, centre, r):
    """Radial residuals r (H, N) of a batch, hypothesis h at the points p[prow[h]]."""
    ones = np.ones(p.shape[1])
    for h in range(len(prow)):
        _cost(p[prow[h]], scale[h], shape[h], rotation[h], centre[h], ones, r[h])


# --------------------------------------------------------------------------------------------------
# The (near-)Euclidean residual: distances to approximate closest surface points (``_batch``'s
# ``foot_points`` and ``euclidean_residual`` in ``tests/oracles.py``, point by point).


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
def _normal(s0, s1, s2, ux, uy, wg, wz, two_e1):
    """Unit outward normal at a canonical point from log F's shares there, and |grad log F|."""
    g0 = two_e1 * (wg * ux) / (s0 if abs(s0) >= _TINY else _TINY)
    g1 = two_e1 * (wg * uy) / (s1 if abs(s1) >= _TINY else _TINY)
    g2 = two_e1 * wz / (s2 if abs(s2) >= _TINY else _TINY)
    gnorm = max(math.sqrt(g0 * g0 + g1 * g1 + g2 * g2), 1e-300)
    return g0 / gnorm, g1 / gnorm, g2 / gnorm, gnorm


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
def _euclid_system(
    p,
    bias,
    scale,
    shape,
    rot,
    centre,
    sigma,
    w0,
    area,
    volume,
    enabled,
    w_prev,
    r_out,
    w_out,
    jtj,
    jtr,
    row,
    feet,
):
    """:func:`_system` on the Euclidean residual less ``bias`` (N,); from the points' foot records
    ``feet`` (N, 13) (:func:`euclidean_feet`'s, at this hypothesis) instead of finding the foot
    points again, if they are given (else ``feet`` is empty)."""
    consts = _consts(scale, shape)
    two_e1 = consts[4]
    inv_e1 = 1.0 / shape[0]
    inv_a1, inv_a2, inv_a3 = 1.0 / scale[0], 1.0 / scale[1], 1.0 / scale[2]
    norm_in = (1.0 - w0) / (_SQRT_2PI * sigma * area)
    p_out = w0 / volume
    inv_s = 1.0 / sigma
    jtj[:, :] = 0.0
    jtr[:] = 0.0
    cost_prev = 0.0
    cost = 0.0
    wsum = 0.0
    known = feet.shape[0] > 0
    for k in range(p.shape[0]):
        if known:
            f = feet[k]
            r = f[0] - bias[k]
            s0, s1, s2, lx, ly, lz, la, lg = f[1], f[2], f[3], f[4], f[5], f[6], f[7], f[8]
            ux, uy, wg, wz = f[9], f[10], f[11], f[12]
        else:
            r, foot = _euclid_point(p, k, scale, shape, rot, centre, consts)
            r -= bias[k]
            s0, s1, s2, _o, lx, ly, lz, la, lg, ux, uy, wg, wz = foot
        cost_prev += w_prev[k] * r * r
        w = _weight(r, inv_s, norm_in, p_out, enabled)
        r_out[k] = r
        w_out[k] = w
        cost += w * r * r
        wsum += w
        n0, n1, n2, gnorm = _normal(s0, s1, s2, ux, uy, wg, wz, two_e1)
        inv_g = 1.0 / gnorm
        row[0] = (-two_e1 * wg * ux * inv_a1) * inv_g
        row[1] = (-two_e1 * wg * uy * inv_a2) * inv_g
        row[2] = (-two_e1 * wz * inv_a3) * inv_g
        row[3] = (-(wg * lg + wz * lz) * inv_e1) * inv_g
        row[4] = (wg * (la - ux * lx - uy * ly) * inv_e1) * inv_g
        row[5] = n1 * s2 - n2 * s1
        row[6] = n2 * s0 - n0 * s2
        row[7] = n0 * s1 - n1 * s0
        row[8] = -(n0 * rot[0, 0] + n1 * rot[0, 1] + n2 * rot[0, 2])
        row[9] = -(n0 * rot[1, 0] + n1 * rot[1, 1] + n2 * rot[1, 2])
        row[10] = -(n0 * rot[2, 0] + n1 * rot[2, 1] + n2 * rot[2, 2])
        _accumulate(w, r, row, jtj, jtr)
    _symmetrise(jtj)
    return cost_prev, cost, wsum


@njit(cache=True, nogil=True)
def _euclid_cost(p, bias, scale, shape, rot, centre, w, r_out):
    """:func:`_cost` on the Euclidean residual less ``bias`` (N,)."""
    consts = _consts(scale, shape)
    cost = 0.0
    for k in range(p.shape[0]):
        r = _euclid_point(p, k, scale, shape, rot, centre, consts)[0] - bias[k]
        r_out[k] = r
        cost += w[k] * r * r
    return cost


@njit(cache=True, nogil=True)
def euclidean_residuals(p, prow, bias, scale, shape, rotation, centre, r):
    """Euclidean residuals r (H, N) less ``bias`` (H, N) of a batch, hypothesis h at p[prow[h]]."""
    ones = np.ones(p.shape[1])
    for h in range(len(prow)):
        _euclid_cost(p[prow[h]], bias[h], scale[h], shape[h], rotation[h], centre[h], ones, r[h])


# --------------------------------------------------------------------------------------------------
# Segmentation


@njit(cache=True, nogil=True)
def lloyd(x, centres, iters):
    """Lloyd's iterations of k-means on points x (R, D) from ``centres`` (k, D) (updated in place):
    each point to its nearest centre (|c|^2 - 2 x.c, the |x|^2 term left out), each occupied centre to
    its points' mean, until no label changes or ``iters`` rounds. Returns the labels (R,)."""
    r_count, dim = x.shape
    k = centres.shape[0]
    labels = np.zeros(r_count, dtype=np.int64)
    sums = np.empty((k, dim))
    counts = np.empty(k, dtype=np.int64)
    cc = np.empty(k)
    for it in range(iters):
        for j in range(k):
            s = 0.0
            for a in range(dim):
                s += centres[j, a] * centres[j, a]
            cc[j] = s
        changed = False
        for i in range(r_count):
            best, best_j = np.inf, 0
            for j in range(k):
                d = 0.0
                for a in range(dim):
                    d += 2.0 * x[i, a] * centres[j, a]
                d = cc[j] - d
                if d < best:
                    best, best_j = d, j
            if best_j != labels[i]:
                changed = True
            labels[i] = best_j
        if it and not changed:
            break
        sums[:, :] = 0.0
        counts[:] = 0
        for i in range(r_count):
            counts[labels[i]] += 1
            for a in range(dim):
                sums[labels[i], a] += x[i, a]
        for j in range(k):
            if counts[j] > 0:
                for a in range(dim):
                    centres[j, a] = sums[j, a] / counts[j]
    return labels


@njit(cache=True, nogil=True)
def _pairwise_sum32(a, n):
    """numpy's sum of a float32 array of at most 128 values (its pairwise scheme, bit for bit)."""
    if n < 8:
        res = np.float32(0.0)
        for i in range(n):
            res += a[i]
        return res
    r = a[:8].copy()
    i = 8
    while i < n - (n % 8):
        for j in range(8):
            r[j] += a[i + j]
        i += 8
    res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]))
    while i < n:
        res += a[i]
        i += 1
    return res


@njit(cache=True, nogil=True)
def _buried(proj, inv_cos, own, h, deep, buf):
    """Fraction of probes that the k-DOP h buries deeper than ``deep`` (metres) below their own depth,
    plus a small tie-breaker for shallower ones (at most 0.05: it orders otherwise free merges so that
    a wall patch joins the wall it continues rather than the root of a handle it touches). Depths as
    ``segmentation._depth``; float32 arithmetic and numpy's summation, so the value is the one numpy
    gives for ``count(excess > deep) / m + 0.05 * clip(excess / deep, 0, 1).sum() / m``."""
    m, d = proj.shape
    if m == 0:
        return 0.0
    deeper = 0
    for i in range(m):
        best = np.float32(np.inf)
        for j in range(d):
            v = (h[j] - proj[i, j]) * inv_cos[i, j]
            if v < best:
                best = v
        excess = best - own[i]
        if excess > deep:
            deeper += 1
        s = excess / deep
        buf[i] = min(max(s, np.float32(0.0)), np.float32(1.0))
    tie = np.float32(0.05) * _pairwise_sum32(buf, m) / np.float32(m)
    return deeper / m + np.float64(tie)  # numpy: a float64 count share plus the float32 tie-breaker


@njit(cache=True, nogil=True)
def merge_cost(proj_p, inv_p, own_p, support_p, n_p, proj_q, inv_q, own_q, support_q, n_q, deep):
    """``segmentation._Pieces.merge_cost`` of two pieces from their probes (projections, ray factors and
    own depths, float32), supports (D,) float32, sizes and ``deep`` (float32), in one pass."""
    h = np.maximum(support_p, support_q)
    buf = np.empty(max(proj_p.shape[0], proj_q.shape[0]), dtype=np.float32)
    buried_p = _buried(proj_p, inv_p, own_p, h, deep, buf) * n_p
    buried_q = _buried(proj_q, inv_q, own_q, h, deep, buf) * n_q
    return (buried_p + buried_q) / min(n_p, n_q)


# --------------------------------------------------------------------------------------------------
# Distances to an undeformed superquadric (``superquadric.surface_distance``, radial start)

_LOGE2 = 0.693147180559945309417232121458176568


@njit(cache=True, nogil=True)
def _logaddexp(x, y):
    """numpy's ``logaddexp``, the same steps."""
    if x == y:
        return x + _LOGE2
    tmp = x - y
    if tmp > 0:
        return x + math.log1p(math.exp(-tmp))
    if tmp <= 0:
        return y + math.log1p(math.exp(tmp))
    return tmp


@njit(cache=True, nogil=True)
def _sq_log_f(q0, q1, q2, a1, a2, a3, e1, e2):
    """``Superquadric._log_f``'s parts at one canonical point: (lx, ly, lz, la, lg, lf)."""
    t = q0 / a1
    lx = math.log(max(t * t, 1e-300)) / e2
    t = q1 / a2
    ly = math.log(max(t * t, 1e-300)) / e2
    t = q2 / a3
    lz = math.log(max(t * t, 1e-300)) / e1
    la = _logaddexp(lx, ly)
    lg = (e2 / e1) * la
    return lx, ly, lz, la, lg, _logaddexp(lg, lz)


@njit(cache=True, nogil=True)
def _sq_project(x0, x1, x2, a1, a2, a3, e1, e2):
    lf = _sq_log_f(x0, x1, x2, a1, a2, a3, e1, e2)[5]
    f = math.exp(-0.5 * e1 * lf)
    return x0 * f, x1 * f, x2 * f


@njit(cache=True, nogil=True)
def _sq_normal(s0, s1, s2, a1, a2, a3, e1, e2):
    lx, ly, lz, la, lg, lf = _sq_log_f(s0, s1, s2, a1, a2, a3, e1, e2)
    wg = math.exp(lg - lf)
    c = 2.0 / e1
    g0 = c * wg * math.exp(lx - la) / (_TINY if abs(s0) < _TINY else s0)
    g1 = c * wg * math.exp(ly - la) / (_TINY if abs(s1) < _TINY else s1)
    g2 = c * math.exp(lz - lf) / (_TINY if abs(s2) < _TINY else s2)
    norm = max(math.sqrt(g0 * g0 + g1 * g1 + g2 * g2), 1e-300)
    return g0 / norm, g1 / norm, g2 / norm


@njit(cache=True, nogil=True)
def surface_distance_radial(q, scale, shape, iterations, out):
    """Signed distances out (N,) of canonical points q (N, 3) to an undeformed superquadric, from each
    point's radial foot point refined as ``superquadric._refined_distance`` does (tangent-plane steps
    re-projected radially, a step that does not bring the point nearer undone and halved): the steps
    of ``surface_distance(..., resolution=None)``, point by point, to the same values."""
    a1, a2, a3 = scale[0], scale[1], scale[2]
    e1, e2 = shape[0], shape[1]
    for k in range(q.shape[0]):
        q0, q1, q2 = q[k, 0], q[k, 1], q[k, 2]
        lf_p = _sq_log_f(q0, q1, q2, a1, a2, a3, e1, e2)[5]
        f = math.exp(-0.5 * e1 * lf_p)
        b0, b1, b2 = q0 * f, q1 * f, q2 * f
        d0, d1, d2 = q0 - b0, q1 - b1, q2 - b2
        best_d = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        step = 1.0
        for _ in range(iterations):
            n0, n1, n2 = _sq_normal(b0, b1, b2, a1, a2, a3, e1, e2)
            o0, o1, o2 = q0 - b0, q1 - b1, q2 - b2
            dot = o0 * n0 + o1 * n1 + o2 * n2
            x0 = b0 + step * (o0 - dot * n0)
            x1 = b1 + step * (o1 - dot * n1)
            x2 = b2 + step * (o2 - dot * n2)
            t0, t1, t2 = _sq_project(x0, x1, x2, a1, a2, a3, e1, e2)
            d0, d1, d2 = q0 - t0, q1 - t1, q2 - t2
            d_new = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
            if d_new < best_d:
                b0, b1, b2, best_d = t0, t1, t2, d_new
                step = min(1.0, 2.0 * step)
            else:
                step = 0.5 * step
        out[k] = best_d if lf_p > 0 else -best_d


# --------------------------------------------------------------------------------------------------
# Occupancy grid


@njit(cache=True, nogil=True)
def kdop_tables(reps, normals, directions, far):
    """The convex merging's k-DOP tables of representatives (R, 3) with unit normals (R, 3) against
    directions (D, 3): projections (R, D) and ray factors 1 / |cos| (R, D, ``far`` where |cos| <= 1e-6),
    float32 (``segmentation._Surface.build``; its float64 dot products in another order than BLAS's,
    rounded to float32)."""
    r, d = reps.shape[0], directions.shape[0]
    proj = np.empty((r, d), dtype=np.float32)
    inv_cos = np.empty((r, d), dtype=np.float32)
    one, tiny, far32 = np.float32(1.0), np.float32(1e-6), np.float32(far)
    for i in range(r):
        for j in range(d):
            c = abs(
                np.float32(
                    normals[i, 0] * directions[j, 0]
                    + normals[i, 1] * directions[j, 1]
                    + normals[i, 2] * directions[j, 2]
                )
            )
            inv_cos[i, j] = far32 if c <= tiny else one / c
            proj[i, j] = np.float32(
                reps[i, 0] * directions[j, 0] + reps[i, 1] * directions[j, 1] + reps[i, 2] * directions[j, 2]
            )
    return proj, inv_cos


@njit(cache=True, nogil=True)
def _point_grid(p, per_cell):
    """p (N, 3) binned in a uniform grid of about ``per_cell`` points a cell of its bounding box:
    (corner (3,), cell size, cells per axis (3,), the start of every cell's run in ``order``
    (cells + 1,), the point indices by cell (N,), ascending within a cell: a counting sort)."""
    n = p.shape[0]
    lo = np.empty(3)
    hi = np.empty(3)
    for a in range(3):
        lo[a] = p[:, a].min()
        hi[a] = p[:, a].max()
    span = max(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2], 1e-300)
    h = span / max(1.0, (n / per_cell) ** (1.0 / 3.0))
    dims = np.empty(3, dtype=np.int64)
    for a in range(3):
        dims[a] = int((hi[a] - lo[a]) / h) + 1
    cell = np.empty(n, dtype=np.int64)
    for i in range(n):
        cell[i] = _cell_of(p[i, 0], p[i, 1], p[i, 2], lo, h, dims)
    start = np.zeros(dims[0] * dims[1] * dims[2] + 1, dtype=np.int64)
    for i in range(n):
        start[cell[i] + 1] += 1
    for c in range(len(start) - 1):
        start[c + 1] += start[c]
    order = np.empty(n, dtype=np.int64)
    fill = start[:-1].copy()
    for i in range(n):
        order[fill[cell[i]]] = i
        fill[cell[i]] += 1
    return lo, h, dims, start, order


@njit(cache=True, nogil=True)
def _cell_of(x0, x1, x2, lo, h, dims):
    c0 = min(max(int((x0 - lo[0]) / h), 0), dims[0] - 1)
    c1 = min(max(int((x1 - lo[1]) / h), 0), dims[1] - 1)
    c2 = min(max(int((x2 - lo[2]) / h), 0), dims[2] - 1)
    return (c0 * dims[1] + c1) * dims[2] + c2


@njit(cache=True, nogil=True)
def _nearest(p, grid, x0, x1, x2, best_d, best_i):
    """The len(best_d) nearest points of p to (x0, x1, x2) by a search of the ``_point_grid`` grid's
    cells in shells around the point's cell, until nothing outside is nearer than the last of them:
    squared distances ascending into best_d, their indices into best_i (ties: the lower index first;
    inf and -1 where p has fewer points)."""
    lo, h, dims, start, order = grid
    k = len(best_d) - 1
    best_d[:] = np.inf
    best_i[:] = -1
    c = _cell_of(x0, x1, x2, lo, h, dims)
    c2 = c % dims[2]
    c1 = (c // dims[2]) % dims[1]
    c0 = c // (dims[1] * dims[2])
    for r in range(max(dims[0], dims[1], dims[2]) + 1):
        for i0 in range(max(c0 - r, 0), min(c0 + r, dims[0] - 1) + 1):
            for i1 in range(max(c1 - r, 0), min(c1 + r, dims[1] - 1) + 1):
                for i2 in range(max(c2 - r, 0), min(c2 + r, dims[2] - 1) + 1):
                    if max(abs(i0 - c0), abs(i1 - c1), abs(i2 - c2)) != r:
                        continue  # an inner cell, searched already
                    cell = (i0 * dims[1] + i1) * dims[2] + i2
                    for t in range(start[cell], start[cell + 1]):
                        j = order[t]
                        d0, d1, d2 = p[j, 0] - x0, p[j, 1] - x1, p[j, 2] - x2
                        d = d0 * d0 + d1 * d1 + d2 * d2
                        if d < best_d[k] or (d == best_d[k] and j < best_i[k]):
                            m = k
                            while m > 0 and (best_d[m - 1] > d or (best_d[m - 1] == d and best_i[m - 1] > j)):
                                best_d[m] = best_d[m - 1]
                                best_i[m] = best_i[m - 1]
                                m -= 1
                            best_d[m] = d
                            best_i[m] = j
        # every point outside the searched cube is farther than its faces
        gap = min(
            x0 - (lo[0] + (c0 - r) * h),
            lo[0] + (c0 + r + 1) * h - x0,
            x1 - (lo[1] + (c1 - r) * h),
            lo[1] + (c1 + r + 1) * h - x1,
            x2 - (lo[2] + (c2 - r) * h),
            lo[2] + (c2 + r + 1) * h - x2,
        )
        if gap > 0.0 and best_d[k] < gap * gap:
            return


@njit(cache=True, nogil=True)
def kth_neighbour_distance(pool, p, k):
    """Distance (M,) of every point of ``pool`` (M, 3) to its k-th nearest point of p (N, 3) (the
    (k+1)-th, counting a pool point's own copy in p), by a grid search (``_nearest``): the values of
    ``cKDTree.query(pool, k + 1)[0][:, -1]`` (the same squared distances, summed in the same order;
    inf where p has fewer points), at a fifth of its cost on a few thousand points (no tree to build)."""
    grid = _point_grid(p, 2.0)
    out = np.empty(len(pool))
    best_d = np.empty(k + 1)
    best_i = np.empty(k + 1, dtype=np.int64)
    for q in range(len(pool)):
        _nearest(p, grid, pool[q, 0], pool[q, 1], pool[q, 2], best_d, best_i)
        out[q] = math.sqrt(best_d[k])
    return out


@njit(cache=True, nogil=True)
def knn(p, k):
    """Distances and indices (N, k) of every point's k nearest points of p (N, 3), itself first (what
    ``cKDTree(p).query(p, k)`` gives; ties by index), by a grid search (``_nearest``)."""
    grid = _point_grid(p, 0.5)  # smaller cells than for one neighbour: fewer points to sort in
    n = p.shape[0]
    dist = np.empty((n, k))
    idx = np.empty((n, k), dtype=np.int64)
    best_d = np.empty(k)
    best_i = np.empty(k, dtype=np.int64)
    for q in range(n):
        _nearest(p, grid, p[q, 0], p[q, 1], p[q, 2], best_d, best_i)
        for m in range(k):
            dist[q, m] = math.sqrt(best_d[m])
            idx[q, m] = best_i[m]
    return dist, idx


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


@njit(cache=True, nogil=True)
def _ndtr(x):
    """The standard normal CDF, as scipy's ``ndtr`` computes it (erf near 0, erfc in the tails)."""
    t = x * _SQRT1_2
    z = abs(t)
    if z < _SQRT1_2:
        return 0.5 + 0.5 * math.erf(t)
    y = 0.5 * math.erfc(z)
    return 1.0 - y if t > 0.0 else y


@njit(cache=True, nogil=True)
def axis_mass(frac, radius, cells_per_sigma):
    """Gaussian mass per axis over a block of 2 radius + 1 cells: (N, 3, W) from the measurements'
    offsets ``frac`` (N, 3) in [0, 1) within their home cells, ``cells_per_sigma`` = resolution /
    sigma; the mass of cell o is CDF(o + 1 - frac) - CDF(o - frac) (the grid's ``_axis_mass``)."""
    w = 2 * radius + 1
    out = np.empty((frac.shape[0], 3, w))
    for i in range(frac.shape[0]):
        for a in range(3):
            f = frac[i, a]
            lower = _ndtr((-radius - f) * cells_per_sigma)
            for o in range(w):
                upper = _ndtr((o - radius + 1 - f) * cells_per_sigma)
                out[i, a, o] = upper - lower
                lower = upper
    return out


@njit(cache=True, nogil=True)
def block_increments(m_axis, inv, n_home, a, b, min_mass):
    """Log-odds increments of every measurement's block of cells, summed per home cell: m_axis (N, 3,
    W) the Gaussian mass per axis, inv (N,) each measurement's home cell (of ``n_home``); a cell's
    mass m = m_x m_y m_z (z fastest) adds log((1 + a m) / (1 + b m)) (0 below ``min_mass``). Returns
    (n_home * W^3,) sums. The measurements of a home cell multiply their factors (1 + a m),
    (1 + b m) into one ratio per cell, whose single log is the sum of theirs to rounding (folded into
    the sum before the products could overflow)."""
    w = m_axis.shape[2]
    nb = w * w * w
    num = np.ones(n_home * nb)
    den = np.ones(n_home * nb)
    out = np.zeros(n_home * nb)
    for i in range(m_axis.shape[0]):
        base = inv[i] * nb
        j = 0
        for x in range(w):
            mx = m_axis[i, 0, x]
            for y in range(w):
                mxy = mx * m_axis[i, 1, y]
                for z in range(w):
                    m = mxy * m_axis[i, 2, z]
                    if m >= min_mass:
                        c = base + j
                        num[c] *= a * m + 1.0
                        den[c] *= b * m + 1.0
                        if not (1e-150 < num[c] < 1e150 and 1e-150 < den[c] < 1e150):
                            out[c] += math.log(num[c] / den[c])
                            num[c] = den[c] = 1.0
                    j += 1
    for c in range(n_home * nb):
        if num[c] != den[c]:
            out[c] += math.log(num[c] / den[c])
    return out


@njit(cache=True, nogil=True)
def dense_block_sums(rel, size, radius, flat):
    """The grid's per-cell sums over a dense index of the blocks' bounding box: rel (H, 3) the home
    cells relative to the box's corner, size (3,) its cells per axis, ``flat`` (H * W^3,) the blocks'
    increments (``block_increments``; a cell counts where its increment is > 0). Adds them in input
    order, as ``np.bincount`` does: returns the sums (prod(size),) and which cells were touched."""
    s0, s1 = size[1] * size[2], size[2]
    w = 2 * radius + 1
    nb = w * w * w
    sums = np.zeros(size[0] * size[1] * size[2])
    hit = np.zeros(size[0] * size[1] * size[2], dtype=np.bool_)
    for h in range(rel.shape[0]):
        origin = rel[h, 0] * s0 + rel[h, 1] * s1 + rel[h, 2]
        j = 0
        for x in range(-radius, radius + 1):
            for y in range(-radius, radius + 1):
                for z in range(-radius, radius + 1):
                    v = flat[h * nb + j]
                    if v > 0.0:
                        c = origin + x * s0 + y * s1 + z
                        sums[c] += v
                        hit[c] = True
                    j += 1
    return sums, hit


@njit(cache=True, nogil=True)
def euclidean_feet(p, prow, scale, shape, rotation, centre, r, s, records):
    """Euclidean residuals r (H, N) of a batch (no bias), hypothesis h at p[prow[h]], and the foot
    points s (H, N, 3) they are measured to, canonical (``oracles.foot_points``, two refinements);
    unless ``records`` is empty, also every point's foot record (H, N, 13): the residual, the foot
    point and log F's parts there, what the Euclidean LM's first system needs (see ``lm``)."""
    keep = records.shape[0] > 0
    for h in range(len(prow)):
        pts = p[prow[h]]
        consts = _consts(scale[h], shape[h])
        for k in range(pts.shape[0]):
            d, foot = _euclid_point(pts, k, scale[h], shape[h], rotation[h], centre[h], consts)
            r[h, k] = d
            s[h, k, 0], s[h, k, 1], s[h, k, 2] = foot[0], foot[1], foot[2]
            if keep:
                rec = records[h, k]
                rec[0], rec[1], rec[2], rec[3] = d, foot[0], foot[1], foot[2]
                rec[4], rec[5], rec[6], rec[7], rec[8] = foot[4], foot[5], foot[6], foot[7], foot[8]
                rec[9], rec[10], rec[11], rec[12] = foot[9], foot[10], foot[11], foot[12]


@njit(cache=True, nogil=True)
def noise_bias(s, scale, shape, sigma, step, out):
    """``oracles.noise_bias`` at canonical foot points s (H, N, 3): sigma^2 / 2 times the divergence of
    the unit normal (forward differences of ``step``), capped at sigma / 2, into out (H, N)."""
    for h in range(s.shape[0]):
        la1, la2, la3, two_e2, two_e1, e2_e1, _half, _e1_e2 = _consts(scale[h], shape[h])
        sg = sigma[h]
        for k in range(s.shape[1]):
            x = s[h, k]
            t = _parts(x[0], x[1], x[2], la1, la2, la3, two_e2, two_e1, e2_e1)
            n0 = _normal(x[0], x[1], x[2], t[6], t[7], t[8], t[9], two_e1)
            div = 0.0
            for a in range(3):
                y0, y1, y2 = x[0], x[1], x[2]
                if a == 0:
                    y0 = y0 + step
                elif a == 1:
                    y1 = y1 + step
                else:
                    y2 = y2 + step
                u = _parts(y0, y1, y2, la1, la2, la3, two_e2, two_e1, e2_e1)
                na = _normal(y0, y1, y2, u[6], u[7], u[8], u[9], two_e1)
                div += (na[a] - n0[a]) / step
            out[h, k] = min(max((0.5 * (sg * sg)) * div, -0.5 * sg), 0.5 * sg)


# --------------------------------------------------------------------------------------------------
# The Gaussian-uniform outlier model's EM on fixed residuals (``outliers._OutlierModel``)


@njit(cache=True, nogil=True)
def mixture_em(r, sigma, w0, area, volume, enabled, sigma_min, iterations, nll):
    """``iterations`` EM rounds of the noise model (sigma (H,), w0 (H,), updated in place) on fixed
    residuals r (H, N), areas and volumes (H,); then, into nll (H,), the mixture's negative
    log-likelihood at the result (``_OutlierModel.em`` and ``.weights``, row by row)."""
    h_count, n = r.shape
    c = math.sqrt(2.0 * math.pi)
    for h in range(h_count):
        s, f = sigma[h], w0[h]
        for _ in range(iterations):
            norm_in = (1.0 - f) / (c * s * area[h])
            p_out = f / volume[h]
            sse = 0.0
            wsum = 0.0
            for k in range(n):
                z = r[h, k] / s
                if enabled:
                    p_in = norm_in * math.exp(-0.5 * z * z)
                    w = p_in / (p_in + p_out)
                else:
                    w = 1.0
                sse += w * r[h, k] * r[h, k]
                wsum += w
            s = max(math.sqrt(sse / max(wsum, 1e-12)), sigma_min)
            f = min(max(1.0 - wsum / n, 1e-3), 0.5) if enabled else 0.0
        sigma[h], w0[h] = s, f
        norm_in = (1.0 - f) / (c * s * area[h])
        p_out = f / volume[h]
        total = 0.0
        for k in range(n):
            z = r[h, k] / s
            p_in = norm_in * math.exp(-0.5 * z * z)
            total -= math.log(p_in + p_out) if enabled else math.log(max(p_in, 1e-300))
        nll[h] = total


# --------------------------------------------------------------------------------------------------
# The deformed superquadric's LM (``_deformed._lm``): radial residuals of the undeformed superquadric
# at the untapered or unbent points, their Jacobian in all 13 parameters (``_deformed._residual``).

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
    r, norm_q, big_e, lx, ly, lzz, la, lg, lf, ux, uy, wg, wz = _point(
        q0, q1, q2, la1, la2, la3, two_e2, two_e1, e2_e1, half_e1
    )
    c = norm_q * big_e * half_e1
    inv_n = (1.0 - big_e) / max(norm_q, 1e-300)
    inv_e1 = 1.0 / shape[0]
    s0 = q0 if abs(q0) >= _TINY else _TINY
    s1 = q1 if abs(q1) >= _TINY else _TINY
    s2 = q2 if abs(q2) >= _TINY else _TINY
    g0 = inv_n * q0 + c * (two_e1 * (wg * ux) / s0)
    g1 = inv_n * q1 + c * (two_e1 * (wg * uy) / s1)
    g2 = inv_n * q2 + c * (two_e1 * wz / s2)
    row[0] = c * (-two_e1 * wg * ux / scale[0])
    row[1] = c * (-two_e1 * wg * uy / scale[1])
    row[2] = c * (-two_e1 * wz / a3)
    row[3] = c * (-(wg * lg + wz * lzz) * inv_e1) + 0.5 * norm_q * big_e * lf
    row[4] = c * (wg * (la - ux * lx - uy * ly) * inv_e1)
    if bent:  # ``_deformed._bend_gradients``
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
    else:  # ``_deformed._taper_gradients``
        kx, ky = deform[0], deform[1]
        gx, gy = g0 * q0 / fx, g1 * q1 / fy
        e0, e1 = g0 / fx, g1 / fy
        e2 = g2 - (gx * kx + gy * ky) / a3
        row[2] += (gx * kx + gy * ky) * z_a3 / a3
        row[11] = -gx * z_a3
        row[12] = -gy * z_a3
    row[5] = e1 * d2 - e2 * d1
    row[6] = e2 * d0 - e0 * d2
    row[7] = e0 * d1 - e1 * d0
    row[8] = -(e0 * rot[0, 0] + e1 * rot[0, 1] + e2 * rot[0, 2])
    row[9] = -(e0 * rot[1, 0] + e1 * rot[1, 1] + e2 * rot[1, 2])
    row[10] = -(e0 * rot[2, 0] + e1 * rot[2, 1] + e2 * rot[2, 2])
    return r, math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)


@njit(cache=True, nogil=True)
def _deformed_eval(p, scale, shape, rot, centre, deform, bend, r, gnorm, jac):
    """Residuals r (N,), gradient norms gnorm (N,) and Jacobian rows jac (N, 13) at every point."""
    consts = _consts(scale, shape)
    for k in range(p.shape[0]):
        r[k], gnorm[k] = _deformed_point(p, k, scale, shape, rot, centre, deform, bend, consts, jac[k])


@njit(cache=True, nogil=True)
def _area_of(scale):
    """The ellipsoid's surface area (Thomsen's approximation)."""
    pw = 1.6075
    a, b, c = scale[0] ** pw, scale[1] ** pw, scale[2] ** pw
    return 4.0 * math.pi * ((a * b + a * c + b * c) / 3.0) ** (1.0 / pw)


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
def exp_rotation_one(x, y, z):
    """The rotation matrix (3, 3) of one rotation vector (Rodrigues); ``_deformed``'s too."""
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
def deformed_lm(
    p,
    scale,
    shape,
    rotation,
    centre,
    deform,
    bend,
    noise,
    box_volume,
    enabled,
    scale_lo,
    scale_hi,
    eps_lo,
    eps_hi,
    max_bend,
    iterations,
    tol,
    bias,
    grad_lo,
    grad_hi,
    first_order,
    out_r,
):
    """``_deformed._lm`` compiled: the state (scale (3,), shape (2,), rotation (3, 3), centre (3,),
    deform (2,)) and the noise model ``noise`` (sigma, w0) are updated in place; the final residuals
    (first-order or radial, as there) are written into out_r (N,). ``bias`` (N,) is subtracted from
    the scaled residuals; ``grad_lo``, ``grad_hi`` bound the first-order divisor (1, 1: radial)."""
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
            for i in range(_N_DEFORMED):
                wi = je[i] * w[k]
                jtr[i] += wi * e[k]
                for j in range(i, _N_DEFORMED):
                    jtj[i, j] += wi * je[j]
        noise[0] = max(math.sqrt(sse / max(total, 1e-12)), 1e-4)
        noise[1] = min(max(1.0 - total / n, 1e-3), 0.5) if enabled else 0.0
        cost = sse
        top = 0.0
        for i in range(_N_DEFORMED):
            for j in range(i):
                jtj[i, j] = jtj[j, i]
            top = max(top, jtj[i, i])
        floor = 1e-9 * max(top, 1e-30)
        for i in range(_N_DEFORMED):
            jtj[i, i] += lam * max(jtj[i, i], floor)
        _solve_damped(jtj, jtr, delta)
        # the step (``oracles.apply_step``), kept feasible
        for i in range(3):
            t_scale[i] = min(max(scale[i] - delta[i], scale_lo), scale_hi)
            t_centre[i] = centre[i] - delta[8 + i]
        for i in range(2):
            t_shape[i] = min(max(shape[i] - delta[3 + i], eps_lo), eps_hi)
        d0, d1 = deform[0] - delta[11], deform[1] - delta[12]
        if bend:
            if d0 < 0:
                d0, d1 = -d0, d1 + math.pi
            d0 = min(d0, max_bend / max(t_scale[0], t_scale[1]))
            d1 = math.atan2(math.sin(d1), math.cos(d1))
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
            scale[:] = t_scale
            shape[:] = t_shape
            rotation[:, :] = t_rot
            centre[:] = t_centre
            deform[:] = t_deform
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
