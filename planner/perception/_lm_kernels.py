"""Compiled (numba) Levenberg-Marquardt of a batch of undeformed superquadrics (``_lm``), each point
visited once an iteration.

``lm`` is the weighted LM with EM re-weighting on the radial or the (near-)Euclidean residual: each
iteration folds every point's residual, E-step weight and Jacobian row at once into the weighted
normal equations (J^T W J, J^T W r), so no (H, N, 11) array is built; the trial step's evaluation also
builds the next iteration's system, used if the step is accepted; the Euclidean LM's first system
can come from the foot records of ``euclidean_feet``. Also the residuals alone, and the final fits'
foot points and noise bias. ``tests/oracles.py`` states the same steps in numpy (``batch_lm``,
``radial_residual``, ``euclidean_residual``, ``foot_points``, ``noise_bias``); the tests hold these
to it.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from planner.perception._sq_kernels import (
    _consts,
    _euclid_point,
    _normal,
    _parts,
    _point,
    _pose_columns,
    _radial_row,
    _rotation_one,
    _to_canonical,
)

_SQRT_2PI = math.sqrt(2.0 * math.pi)


@njit(cache=True, nogil=True)
def _weight(r, inv_s, norm_in, p_out, enabled):
    """E-step weight of a residual: the posterior of the Gaussian inlier (1 without the outlier model)."""
    if not enabled:
        return 1.0
    z = r * inv_s
    p_in = norm_in * math.exp(-0.5 * z * z)
    return p_in / (p_in + p_out)


@njit(cache=True, nogil=True)
def _accumulate(w, r, row, jtj, jtr, n):
    """Add a point's Jacobian row (its first n entries), weighted by w, and residual r to the normal
    equations jtj (n, n) (the upper triangle), jtr (n,). Callers with a fixed size pass it as a
    constant: inlined, the loops unroll (a general ``jtr.shape[0]`` cost the batch fit 12 %)."""
    for i in range(n):
        wi = w * row[i]
        jtr[i] += wi * r
        for j in range(i, n):
            jtj[i, j] += wi * row[j]


@njit(cache=True, nogil=True)
def _mirror(a):
    """The upper triangle of a (n, n) mirrored into its lower one, in place."""
    for i in range(a.shape[0]):
        for j in range(i):
            a[i, j] = a[j, i]


@njit(cache=True, nogil=True)
def _residual_row(euclidean, p, k, bias, scale, shape, rot, centre, consts, inv, feet, row):
    """Point k of p (N, 3): its radial residual, or (``euclidean``) its Euclidean one less ``bias[k]``
    (from its foot record ``feet[k]`` (:func:`euclidean_feet`'s) when ``feet`` is not empty), with its
    Jacobian row (11,) into ``row``; ``consts``: ``_consts(scale, shape)``, ``inv``: 1 / (a1, a2, a3,
    e1)."""
    la1, la2, la3, two_e2, two_e1, e2_e1, half_e1, _e1_e2 = consts
    inv_a1, inv_a2, inv_a3, inv_e1 = inv
    if not euclidean:
        q0, q1, q2 = _to_canonical(p, k, rot, centre)
        pt = _point(q0, q1, q2, la1, la2, la3, two_e2, two_e1, e2_e1, half_e1)
        g0, g1, g2 = _radial_row(q0, q1, q2, pt, (inv_a1, inv_a2, inv_a3), inv_e1, two_e1, half_e1, row)
        _pose_columns(g0, g1, g2, q0, q1, q2, rot, row)
        return pt[0]
    if feet.shape[0] > 0:
        f = feet[k]
        r = f[0] - bias[k]
        s0, s1, s2, lx, ly, lz, la, lg = f[1], f[2], f[3], f[4], f[5], f[6], f[7], f[8]
        ux, uy, wg, wz = f[9], f[10], f[11], f[12]
    else:
        r, foot = _euclid_point(p, k, scale, shape, rot, centre, consts)
        r -= bias[k]
        s0, s1, s2, _o, lx, ly, lz, la, lg, ux, uy, wg, wz = foot
    n0, n1, n2, gnorm = _normal(s0, s1, s2, ux, uy, wg, wz, two_e1)
    inv_g = 1.0 / gnorm
    row[0] = (-two_e1 * wg * ux * inv_a1) * inv_g
    row[1] = (-two_e1 * wg * uy * inv_a2) * inv_g
    row[2] = (-two_e1 * wz * inv_a3) * inv_g
    row[3] = (-(wg * lg + wz * lz) * inv_e1) * inv_g
    row[4] = (wg * (la - ux * lx - uy * ly) * inv_e1) * inv_g
    _pose_columns(n0, n1, n2, s0, s1, s2, rot, row)
    return r


@njit(cache=True, nogil=True)
def _system(euclidean, p, bias, hyp, noise, w_prev, r_out, w_out, jtj, jtr, row, feet):
    """One hypothesis ``hyp`` (scale, shape, rotation, centre) at its points p (N, 3): residuals
    r_out (N,) (radial, or ``euclidean`` less ``bias`` (N,), see :func:`_residual_row`), E-step
    weights w_out (N,) under ``noise`` (sigma, w0, area, volume, enabled; all 1 unless enabled), and
    the weighted normal equations jtj (11, 11), jtr (11,). Returns the cost under the weights w_prev
    (N,) (what :func:`_cost` returns; w_prev may be w_out, read before it is written), the weighted
    cost and the weights' sum."""
    scale, shape, rot, centre = hyp
    sigma, w0, area, volume, enabled = noise
    consts = _consts(scale, shape)
    inv = (1.0 / scale[0], 1.0 / scale[1], 1.0 / scale[2], 1.0 / shape[0])
    norm_in = (1.0 - w0) / (_SQRT_2PI * sigma * area)
    p_out = w0 / volume
    inv_s = 1.0 / sigma
    jtj[:, :] = 0.0
    jtr[:] = 0.0
    cost_prev = 0.0
    cost = 0.0
    wsum = 0.0
    for k in range(p.shape[0]):
        r = _residual_row(euclidean, p, k, bias, scale, shape, rot, centre, consts, inv, feet, row)
        cost_prev += w_prev[k] * r * r
        w = _weight(r, inv_s, norm_in, p_out, enabled)
        r_out[k] = r
        w_out[k] = w
        cost += w * r * r
        wsum += w
        _accumulate(w, r, row, jtj, jtr, 11)
    _mirror(jtj)
    return cost_prev, cost, wsum


@njit(cache=True, nogil=True)
def _cost(euclidean, p, bias, scale, shape, rot, centre, w, r_out):
    """Residuals r_out (N,) of one hypothesis at its points p (N, 3), radial or (``euclidean``)
    Euclidean less ``bias`` (N,), and their cost sum(w r^2) under fixed weights w (N,)."""
    consts = _consts(scale, shape)
    la1, la2, la3, two_e2, two_e1, e2_e1, half_e1, _e1_e2 = consts
    cost = 0.0
    for k in range(p.shape[0]):
        if euclidean:
            r = _euclid_point(p, k, scale, shape, rot, centre, consts)[0] - bias[k]
        else:
            q0, q1, q2 = _to_canonical(p, k, rot, centre)
            r = _point(q0, q1, q2, la1, la2, la3, two_e2, two_e1, e2_e1, half_e1)[0]
        r_out[k] = r
        cost += w[k] * r * r
    return cost


@njit(cache=True, nogil=True)
def lm(points, batch, model, bounds, run, r, feet):
    """The weighted LM with EM re-weighting of ``_lm._lm``, compiled, from small records (tuples):

    - ``points`` (p, prow): hypothesis h sees the points p[prow[h]] (p: (M, N, 3));
    - ``batch`` (scale (H, 3), shape (H, 2), rotation (H, 3, 3), centre (H, 3), noise sigma (H,),
      w0 (H,)): updated in place;
    - ``model`` (area (H,), volume (H,), enabled, sigma_min): the outlier model;
    - ``bounds`` (lo (H, 3), hi (H, 3), eps_lo, eps_hi): of the scales and the shape exponents;
    - ``run`` (euclidean, bias (H, N), iterations, tol, owner (H,)): on the radial residual or (if
      ``euclidean``) on the Euclidean one less ``bias`` (not read otherwise); ``owner`` is the cloud
      of every hypothesis (all 0: one cloud).

    ``feet`` (H, N, 13): the Euclidean residual's foot records at the start (:func:`euclidean_feet`),
    which spare the first iteration finding the foot points again, or empty (H = 0). Writes the
    residuals at the result into r (H, N)."""
    p, prow = points
    scale, shape, rotation, centre, sigma, w0 = batch
    area, volume, enabled, sigma_min = model
    lo, hi, eps_lo, eps_hi = bounds
    euclidean, bias, iterations, tol, owner = run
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
                cost, wsum = _system(
                    euclidean,
                    pts,
                    bias[h],
                    (scale[h], shape[h], rotation[h], centre[h]),
                    (sigma[h], w0[h], area[h], volume[h], enabled),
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
            _rotation_one(rotation[h], delta[5], delta[6], delta[7], t_rot)
            if last:  # no iteration follows: the trial's cost alone
                cost_t = _cost(euclidean, pts, bias[h], t_scale, t_shape, t_rot, t_centre, w[h], r_t)
            else:
                cost_t, cost_next[h], wsum_next[h] = _system(
                    euclidean,
                    pts,
                    bias[h],
                    (t_scale, t_shape, t_rot, t_centre),
                    (sigma[h], w0[h], area[h], volume[h], enabled),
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
def residuals(euclidean, p, prow, bias, scale, shape, rotation, centre, r):
    """Residuals r (H, N) of a batch, hypothesis h at the points p[prow[h]]: radial, or (``euclidean``)
    Euclidean less ``bias`` (H, N) (not read otherwise)."""
    ones = np.ones(p.shape[1])
    for h in range(len(prow)):
        _cost(euclidean, p[prow[h]], bias[h], scale[h], shape[h], rotation[h], centre[h], ones, r[h])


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
