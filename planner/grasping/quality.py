"""Grasp quality: force closure and Ferrari–Canny epsilon over linearised contact limit sets.

A contact ``i`` at ``p_i`` with outward unit normal ``n_i`` transmits, per unit normal force, a wrench
``(f, lambda * (r_i x f + tau n_i))`` with ``r_i = p_i - center`` and ``lambda`` the torque scale
(default ``1 / max |r_i|``, which makes torques comparable with forces). In the contact's tangent
frame (``t1``, ``t2``) the force is ``f = -n_i + mu (a t1 + b t2)`` and the torsion ``tau = gamma c``
(``gamma`` = ``torsional``, metres). Its limit set, in the local coordinates ``(a, b[, c])``, is:

- ``"hard"`` (point contact with friction): the disc ``a^2 + b^2 <= 1`` (Coulomb's cone), linearised
  by the inscribed regular ``n_edges``-gon, whose vertices are the classic cone edges;
- ``"soft"`` (soft finger): the ball ``a^2 + b^2 + c^2 <= 1``, i.e. ``(f_t / mu)^2 + (tau_n / gamma)^2
  <= f_n^2``: the elliptic limit surface of a soft finger, and exactly MuJoCo's elliptic cone for
  ``condim=4`` (the judge's scene: elliptic cones, pad torsional friction 5 mm). Linearised by the
  inscribed bipyramid: the ``n_edges`` cone edges (c = 0) and the two pure torsions ``c = +-1``
  (``-n_i`` with torque ``+-gamma n_i``). With ``n_edges = 4`` this is MuJoCo's pyramidal condim-4
  cone. Being inscribed, it never claims more than the ellipsoid: across the ellipsoid it keeps
  ``cos(pi/n) / sqrt(1 + cos(pi/n)^2)`` of it at worst (0.68 at 8 edges, where friction and torsion
  mix); along the cone edges and pure torsion it is exact. The decoupled model of Murray, Li and
  Sastry (friction cone times torsion interval) would add the corners ``|f_t| = mu f_n`` and
  ``|tau| = gamma f_n`` at once, which the elliptic contact cannot bear.

The primitive wrenches are those limit sets' vertices at unit normal force. The union hull (the
convex hull of all of them) is the wrench set with ``sum f_n <= 1``; the Minkowski sum of the
contacts' ``conv({0} ∪ W_i)`` is the set with every ``f_n <= 1`` (Ferrari & Canny 1992).

Fast exact enumeration (``epsilon_batch``, the Minkowski figure). Write every wrench set as a linear
image ``M(X)`` of a polytope ``X`` in the stacked local coordinates (``M``: 6 x K(d+1), columns
``-n``-wrench, ``mu`` times the tangent wrenches, ``gamma lambda`` times the torsion wrench). A
halfspace ``u . w <= h`` holds on ``M(X)`` iff ``beta = M^T u`` bounds ``X``; ``beta`` must lie in
the row space of ``M`` (orthogonal to its null space, of dimension ``m = K(d+1) - 6``). Take
``beta`` as a non-negative combination of ``X``'s facet normals (for the union hull plus a free
multiple of ``e``, the vector that is 1 on each contact's homogeneous coordinate and which is
constant on the Cayley polytope ``X``): any such ``beta`` bounds ``X`` by the facets' offsets, and
``m`` + 1 coefficients are fixed up to scale by the ``m`` orthogonality conditions (a generalised
cross product). Every facet of ``M(X)`` arises from some choice of generators (Carathéodory in its
normal cone, then extension to ``m`` + 1 columns), and every other valid choice is a halfspace
containing the set, farther from the origin than the nearest facet. So the minimum over all choices
of ``h / |u|`` is the exact inradius: no hull is built. K = 2 soft contacts: m = 2, 496 pairs at
8 edges. The count grows as ``C(#generators, m)``; beyond ``MAX_SUBSETS`` the per-grasp hull is used.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numba import njit
from scipy.spatial import ConvexHull, QhullError

from planner.errors import InputError

__all__ = [
    "CONTACT_MODELS",
    "EPSILON_TOL",
    "MAX_SUBSETS",
    "GraspQuality",
    "epsilon_batch",
    "epsilon_quality",
    "grasp_quality",
    "primitive_wrenches",
]

#: Contact models accepted by ``contact_model``.
CONTACT_MODELS: tuple[str, ...] = ("soft", "hard")
#: Epsilon at or below this (wrench units: unit normal force) is reported as 0.0, not in force closure.
EPSILON_TOL = 1e-10
#: Candidate halfspaces per grasp above which the enumeration gives way to qhull.
MAX_SUBSETS = 20_000
#: Normals are accepted with a norm in this range and normalised (anything else is a caller's bug).
_NORMAL_NORM_RANGE = (0.5, 2.0)
#: Relative size of the sixth singular value of M below which the wrench set is taken as lower-rank.
_RANK_RTOL = 1e-10
#: Relative residual of e in M's row space below which the union hull is flat.
_FLAT_RTOL = 1e-10
#: A tangent reference vector is used when its projection keeps this fraction of its length.
_TANGENT_RTOL = 1e-6
#: Enumeration: candidate systems whose null vector is this small (relative) are rank-deficient.
_DEGENERATE_RTOL = 1e-11
#: Enumeration: coefficients down to this (relative) below zero count as zero.
_SIGN_RTOL = 1e-6


@dataclass(frozen=True)
class GraspQuality:
    """Ferrari–Canny figures of one grasp (wrenches per unit normal force, torques x torque scale).

    Attributes:
        force_closure: the origin is strictly inside the union hull (``epsilon > EPSILON_TOL``).
        epsilon: radius of the largest origin-centred Euclidean ball in the union hull, the convex
            hull of all primitive wrenches (``sum f_n <= 1``): Ferrari–Canny's Q1 metric (Dex-Net's
            "ferrari_canny_L1"; DESIGN.md's "L2 metric" after the Euclidean ball). 0.0 when not in
            force closure.
        epsilon_minkowski: the same ball in the Minkowski sum of the contacts' ``conv({0} ∪ W_i)``
            (every ``f_n <= 1``): Ferrari–Canny's Q-infinity metric. 0.0 when not in force closure.
        volume: 6-volume of the union hull (the wrench space volume of Li & Sastry / Miller & Allen);
            0.0 when the hull is lower-dimensional.
    """

    force_closure: bool
    epsilon: float
    epsilon_minkowski: float
    volume: float


@dataclass(frozen=True)
class _Grasps:
    """Validated grasps: contacts, unit normals (G, K, 3), center (G, 3), torque scale (G,)."""

    contacts: np.ndarray
    normals: np.ndarray
    center: np.ndarray
    torque_scale: np.ndarray
    mu: float
    n_edges: int
    soft: bool
    torsional: float


# --- validation -----------------------------------------------------------------------------------


def _array(value, name: str, shapes: tuple[str, ...], what: str) -> np.ndarray:
    """A finite float64 array of one of the ``shapes`` ("k3": (K, 3), "gk3", "3", "g3"), else InputError."""
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(
            f"{name} must be {what}; got {type(value).__name__} that is not an array of floats"
        ) from exc
    ndim = {"3": 1, "g3": 2, "k3": 2, "gk3": 3}
    if not any(a.ndim == ndim[s] and a.shape[-1] == 3 and (s not in ("k3", "gk3") or a.shape[-2] >= 1)
               for s in shapes):  # fmt: skip
        raise InputError(f"{name} must be {what}; got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise InputError(f"{name} must be finite (no NaN or inf): {what}")
    return a


def _scalar(value, name: str, what: str, *, zero_ok: bool = False) -> float:
    """A finite float > 0 (>= 0 with ``zero_ok``), else InputError."""
    if isinstance(value, (bool, np.bool_, str, bytes)) or np.ndim(value) != 0:
        raise InputError(f"{name} must be {what}; got {value!r}")
    try:
        v = float(value)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name} must be {what}; got {value!r}") from exc
    if not math.isfinite(v) or v < 0.0 or (v == 0.0 and not zero_ok):
        raise InputError(f"{name} must be {what}; got {value!r}")
    return v


def _validate(
    contacts, normals, mu, n_edges, center, torque_scale, contact_model, torsional, *, batch: bool
) -> _Grasps:
    """Check the public arguments (see :func:`epsilon_quality`) and bring them to batched form."""
    shape = ("gk3",) if batch else ("k3",)
    dims = "(G, K, 3)" if batch else "(K, 3)"
    p = _array(contacts, "contacts", shape, f"a {dims} array of contact points in metres, K >= 1")
    n = _array(normals, "normals", shape, f"a {dims} array of outward unit normals, K >= 1")
    if n.shape != p.shape:
        raise InputError(f"normals must have the shape of contacts {p.shape}; got {n.shape}")
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    lo, hi = _NORMAL_NORM_RANGE
    if np.any((norm < lo) | (norm > hi)):
        raise InputError(
            f"normals must be unit vectors (norms {lo}..{hi} are accepted and normalised); "
            f"got norms from {norm.min():.3g} to {norm.max():.3g}"
        )
    mu = _scalar(mu, "mu", "a finite friction coefficient > 0")
    if isinstance(n_edges, (bool, np.bool_)) or not isinstance(n_edges, (int, np.integer)) or n_edges < 3:
        raise InputError(
            f"n_edges must be an integer >= 3 (edges of the linearised friction cone); got {n_edges!r}"
        )
    if not isinstance(contact_model, str) or contact_model not in CONTACT_MODELS:
        raise InputError(f"contact_model must be one of {CONTACT_MODELS}; got {contact_model!r}")
    torsional = _scalar(torsional, "torsional", "a finite torsional friction >= 0 in metres", zero_ok=True)
    if not batch:
        p, n, norm = p[None], n[None], norm[None]
    g = p.shape[0]
    if center is None:
        c = np.zeros((g, 3))
    else:
        accepted = "(3,) or (G, 3)" if batch else "(3,)"
        c = _array(
            center, "center", ("3", "g3") if batch else ("3",), f"None or a {accepted} point in metres"
        )
        if c.ndim == 2 and c.shape[0] != g:
            raise InputError(f"center must be None, (3,) or ({g}, 3) for {g} grasps; got shape {c.shape}")
        c = np.broadcast_to(c, (g, 3))
    if torque_scale is None:
        reach = np.max(np.linalg.norm(p - c[:, None, :], axis=-1), axis=-1)
        # No lever arm at all (every contact at the centre): r x f vanishes for any scale; take 1.
        scale = 1.0 / np.where(reach > 0.0, reach, 1.0)
    elif batch and np.ndim(torque_scale) == 1:
        what = f"None, a scalar or a ({g},) array of finite torque scales > 0 (1/m)"
        try:
            scale = np.asarray(torque_scale, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise InputError(f"torque_scale must be {what}") from exc
        if scale.shape != (g,) or not np.all(np.isfinite(scale) & (scale > 0.0)):
            raise InputError(f"torque_scale must be {what}; got shape {scale.shape}")
    else:
        scale = np.full(g, _scalar(torque_scale, "torque_scale", "None or a finite torque scale > 0 (1/m)"))
    soft = contact_model == "soft" and torsional > 0.0  # soft without torsion is the hard contact
    return _Grasps(p, n / norm, c, scale, mu, int(n_edges), soft, torsional)


# --- contact limit sets and wrenches ---------------------------------------------------------------


@lru_cache(maxsize=32)
def _limit_set(n_edges: int, soft: bool) -> tuple[np.ndarray, np.ndarray]:
    """The linearised limit set E in local coordinates (a, b[, c]).

    Returns:
        vertices: (V, d) the polygon's n vertices (then the two poles, soft); d = 2 hard, 3 soft.
        facet_normals: (F, d) outward normals nu of E's facets, scaled so that E = {x: nu . x <= 1}.
    """
    theta = 2.0 * np.pi * np.arange(n_edges) / n_edges
    ring = np.column_stack([np.cos(theta), np.sin(theta)])
    mid = np.column_stack([np.cos(theta + np.pi / n_edges), np.sin(theta + np.pi / n_edges)])
    mid /= np.cos(np.pi / n_edges)  # the polygon's edge k (vertices k, k+1): mid . x = 1
    if not soft:
        return ring, mid
    vertices = np.vstack([np.column_stack([ring, np.zeros(n_edges)]), [[0, 0, 1.0], [0, 0, -1.0]]])
    # Facet (k, k+1, pole s): through the ring edge and the pole, hence (mid, s) . x = 1.
    normals = np.vstack([np.column_stack([mid, np.full(n_edges, s)]) for s in (1.0, -1.0)])
    return vertices, normals


def _tangents(contacts: np.ndarray, normals: np.ndarray, center: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(G, K, 3) x2: tangent frames (t1, t2 = n x t1) that move with the grasp.

    t1 is the tangential part of the chord to the next contact (then the one after, ...), else of the
    direction to the centre. Only when all of these vanish (the other contacts and the centre on the
    contact's normal line) does a fixed axis serve: the world axis least aligned with the first
    contact's normal, shared so that such a grasp (symmetric about that line) has its cone edges in
    phase whatever the axis, then the one least aligned with the contact's own normal. So rotating
    or translating a grasp turns its cone edges with it and leaves epsilon unchanged.
    """
    k = contacts.shape[1]
    eye = np.eye(3)
    refs = [np.roll(contacts, -s, axis=1) - contacts for s in range(1, k)]
    refs.append(center[:, None, :] - contacts)
    refs.append(np.broadcast_to(eye[np.argmin(np.abs(normals[:, :1, :]), axis=-1)], contacts.shape))
    refs.append(eye[np.argmin(np.abs(normals), axis=-1)])  # keeps >= sqrt(2/3) of its length
    refs = np.stack(refs, axis=2)  # (G, K, R, 3)
    proj = refs - np.sum(refs * normals[:, :, None, :], axis=-1, keepdims=True) * normals[:, :, None, :]
    size = np.linalg.norm(proj, axis=-1)
    usable = (size > _TANGENT_RTOL * np.linalg.norm(refs, axis=-1)) & (size > 1e-12)
    usable[:, :, -1] = True
    first = np.argmax(usable, axis=2)  # (G, K)
    t1 = np.take_along_axis(proj, first[:, :, None, None], axis=2)[:, :, 0, :]
    t1 /= np.linalg.norm(t1, axis=-1, keepdims=True)
    return t1, np.cross(normals, t1)


def _contact_maps(q: _Grasps) -> np.ndarray:
    """(G, 6, K, d+1): per contact the columns mapping local (1, a, b[, c]) to a wrench."""
    t1, t2 = _tangents(q.contacts, q.normals, q.center)
    r = q.contacts - q.center[:, None, :]
    lam = q.torque_scale[:, None, None]

    def wrench(force: np.ndarray) -> np.ndarray:
        return np.concatenate([force, lam * np.cross(r, force)], axis=-1)

    cols = [wrench(-q.normals), q.mu * wrench(t1), q.mu * wrench(t2)]
    if q.soft:
        cols.append(np.concatenate([np.zeros_like(r), q.torsional * lam * q.normals], axis=-1))
    return np.stack(cols, axis=-1).transpose(0, 2, 1, 3)  # (G, K, 6, d+1) -> (G, 6, K, d+1)


def _wrenches(q: _Grasps, maps: np.ndarray) -> np.ndarray:
    """(G, K, V, 6) primitive wrenches: the limit set's vertices through the contact maps."""
    vertices, _ = _limit_set(q.n_edges, q.soft)
    homogeneous = np.column_stack([np.ones(len(vertices)), vertices])  # (V, d+1)
    return np.einsum("gwkc,vc->gkvw", maps, homogeneous)


def primitive_wrenches(
    contacts,
    normals,
    *,
    mu: float = 0.5,
    n_edges: int = 8,
    center=None,
    torque_scale=None,
    contact_model: str = "soft",
    torsional: float = 0.005,
) -> np.ndarray:
    """The primitive contact wrenches whose hull the epsilon metrics measure.

    Args: as :func:`epsilon_quality`.

    Returns:
        (K, V, 6) float64: per contact the ``n_edges`` cone edges (forces with unit normal component,
        then torques x torque scale), followed for soft contacts by the two pure torsions
        (force ``-n``, torque ``lambda (r x -n +- torsional n)``).

    Raises:
        InputError: see :func:`epsilon_quality`.
    """
    q = _validate(contacts, normals, mu, n_edges, center, torque_scale, contact_model, torsional, batch=False)
    return _wrenches(q, _contact_maps(q))[0]


# --- the qhull reference ----------------------------------------------------------------------------


def _structure(maps: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """SVD of each grasp's M (6 x J, J = K(d+1)).

    Returns:
        full: (G,) M has rank 6 (the wrench set spans wrench space).
        flat: (G,) the primitive wrenches lie in a hyperplane off the origin (e in M's row space), so
            the union hull is lower-dimensional.
        rows: (G, J, J) rows 0..5: S^-1 V^T (u = U S^-1 V^T beta, so |u| is the norm of this times
            beta); rows 6..: an orthonormal basis of M's null space.
    """
    g, _, k, d1 = maps.shape
    m = maps.reshape(g, 6, k * d1)
    _, s, vt = np.linalg.svd(m, full_matrices=True)
    if k * d1 < 6:
        return np.zeros(g, bool), np.ones(g, bool), vt
    full = s[:, 5] > _RANK_RTOL * s[:, 0]
    e = np.zeros(k * d1)
    e[::d1] = 1.0  # 1 on each contact's homogeneous coordinate
    flat = np.linalg.norm(vt[:, 6:, :] @ e, axis=1) <= _FLAT_RTOL * np.linalg.norm(e)
    rows = vt.copy()
    rows[:, :6, :] /= np.where(full[:, None], s, 1.0)[:, :, None]
    return full, flat, rows


def _hull_epsilon(points: np.ndarray) -> tuple[float, float]:
    """(epsilon, volume) of the convex hull of (N, 6) points containing the origin or not."""
    try:
        hull = ConvexHull(points)
    except QhullError:
        # Our rank tests passed, so qhull found the points flat within its own precision: the ball
        # it could hold is below that precision too.
        return 0.0, 0.0
    eps = float(-np.max(hull.equations[:, -1]))
    return (eps if eps > EPSILON_TOL else 0.0), float(hull.volume)


def _minkowski_points(wrenches: np.ndarray) -> np.ndarray:
    """(prod (V_i + 1), 6): sums of one vertex of each conv({0} ∪ W_i)."""
    total = np.zeros((1, 6))
    for w in wrenches:
        with_zero = np.vstack([np.zeros((1, 6)), w])
        total = (total[:, None, :] + with_zero[None, :, :]).reshape(-1, 6)
    return total


# --- the enumeration --------------------------------------------------------------------------------


@lru_cache(maxsize=64)
def _subsets(n: int, size: int, first_fixed: bool) -> np.ndarray:
    """(S, size) column subsets: all ``size``-subsets of range(n), or 0 plus (size-1)-subsets of 1..n-1."""
    if first_fixed:
        rest = itertools.combinations(range(1, n), size - 1)
        rows = [(0, *c) for c in rest]
    else:
        rows = list(itertools.combinations(range(n), size))
    return np.array(rows, dtype=np.intp).reshape(-1, size)


def _n_subsets(n: int, size: int, first_fixed: bool) -> int:
    if size < 0 or n < size:
        return 0
    return math.comb(n - 1, size - 1) if first_fixed else math.comb(n, size)


@njit(cache=True, nogil=True)
def _det(a: np.ndarray, n: int) -> float:
    """Determinant of the leading (n, n) block of ``a`` (overwritten), LU with partial pivoting."""
    if n == 1:
        return a[0, 0]
    if n == 2:
        return a[0, 0] * a[1, 1] - a[0, 1] * a[1, 0]
    if n == 3:
        return (
            a[0, 0] * (a[1, 1] * a[2, 2] - a[1, 2] * a[2, 1])
            - a[0, 1] * (a[1, 0] * a[2, 2] - a[1, 2] * a[2, 0])
            + a[0, 2] * (a[1, 0] * a[2, 1] - a[1, 1] * a[2, 0])
        )
    det = 1.0
    for c in range(n):
        piv = c
        for r in range(c + 1, n):
            if abs(a[r, c]) > abs(a[piv, c]):
                piv = r
        if a[piv, c] == 0.0:
            return 0.0
        if piv != c:
            for k in range(n):
                a[c, k], a[piv, k] = a[piv, k], a[c, k]
            det = -det
        det *= a[c, c]
        for r in range(c + 1, n):
            f = a[r, c] / a[c, c]
            for k in range(c + 1, n):
                a[r, k] -= f * a[c, k]
    return det


@njit(cache=True, nogil=True)
def _nearest_halfspace(
    lifted: np.ndarray,
    ucoords: np.ndarray,
    offsets: np.ndarray,
    free: np.ndarray,
    subsets: np.ndarray,
    degenerate_rtol: float,
    sign_rtol: float,
) -> np.ndarray:
    """Min over candidate halfspaces of their signed distance from the origin (compiled).

    For each generator subset the (m, m+1) system ``lifted[g][:, subset]`` fixes the coefficients x
    up to scale: x_k = (-1)^k det(the system without column k). The candidate is kept when x is not
    degenerate (``max |x| > degenerate_rtol * scale^m``) and its constrained coefficients share one
    sign (down to ``-sign_rtol * max``); then ``beta = sum x_k gen_k`` bounds the lifted polytope
    by ``h = sum x_k offset_k`` and the halfspace ``u . w <= h`` lies at ``h / |u|`` from the origin.

    Args:
        lifted: (G, m, P) the generators' components along M's null space.
        ucoords: (G, 6, P) the generators in u-coordinates (S^-1 V^T gen: |u| is a norm there).
        offsets: (P,) each generator's offset (its facet's right-hand side).
        free: (P,) True where the coefficient may take either sign (the union hull's e).
        subsets: (S, m+1) generator index sets.

    Returns:
        (G,) the smallest h/|u| over valid candidates (+inf when none is valid).
    """
    n_grasps, m, p = lifted.shape
    n_sets, width = subsets.shape
    out = np.full(n_grasps, np.inf)
    x = np.empty(width)
    minor = np.empty((max(m, 1), max(m, 1)))
    gram = np.empty((p, p))
    pair = np.empty((p, p))  # m = 2: the 2 x 2 determinants of all column pairs
    for g in range(n_grasps):
        scale = 0.0
        for j in range(p):
            s2 = 0.0
            for r in range(m):
                s2 += lifted[g, r, j] ** 2
            scale = max(scale, math.sqrt(s2))
        threshold = degenerate_rtol * scale ** max(m, 1)
        for i in range(p):
            for j in range(i, p):
                acc = 0.0
                for w in range(6):
                    acc += ucoords[g, w, i] * ucoords[g, w, j]
                gram[i, j] = acc
                gram[j, i] = acc
                if m == 2:
                    pair[i, j] = lifted[g, 0, i] * lifted[g, 1, j] - lifted[g, 1, i] * lifted[g, 0, j]
                    pair[j, i] = -pair[i, j]
        best = np.inf
        for s in range(n_sets):
            big = 0.0
            if m == 2:
                x[0] = pair[subsets[s, 1], subsets[s, 2]]
                x[1] = -pair[subsets[s, 0], subsets[s, 2]]
                x[2] = pair[subsets[s, 0], subsets[s, 1]]
                big = max(abs(x[0]), abs(x[1]), abs(x[2]))
            else:
                for k in range(width):
                    if m == 0:
                        x[k] = 1.0
                    else:
                        col = 0
                        for kk in range(width):
                            if kk != k:
                                for r in range(m):
                                    minor[r, col] = lifted[g, r, subsets[s, kk]]
                                col += 1
                        d = _det(minor, m)
                        x[k] = d if k % 2 == 0 else -d
                    big = max(big, abs(x[k]))
            if big <= threshold:
                continue
            total = 0.0
            for k in range(width):
                if not free[subsets[s, k]]:
                    total += x[k]
            sign = 1.0 if total >= 0.0 else -1.0
            cmax = 0.0
            for k in range(width):
                if not free[subsets[s, k]]:
                    cmax = max(cmax, sign * x[k])
            if cmax <= 0.0:
                continue
            ok = True
            for k in range(width):
                if not free[subsets[s, k]] and sign * x[k] < -sign_rtol * cmax:
                    ok = False
            if not ok:
                continue
            h = 0.0
            norm2 = 0.0
            for k in range(width):
                h += x[k] * offsets[subsets[s, k]]
                for kk in range(width):
                    norm2 += x[k] * x[kk] * gram[subsets[s, k], subsets[s, kk]]
            if norm2 > 0.0:
                best = min(best, sign * h / math.sqrt(norm2))
        out[g] = best
    return out


def _generators(n_edges: int, soft: bool, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Facet normals of the lifted limit sets, block by block.

    Returns:
        sides: (J, K F) block_i(-1, nu_f): the cone over facet f of contact i's E (offset 0).
        bases: (J, K) block_i(1, 0): the unit-normal-force base of contact i (offset 1).
    """
    _, nu = _limit_set(n_edges, soft)
    f, d = nu.shape
    block = np.column_stack([-np.ones(f), nu]).T  # (d+1, F)
    sides = np.zeros((k, d + 1, k, f))
    bases = np.zeros((k, d + 1, k))
    for i in range(k):
        sides[i, :, i, :] = block
        bases[i, 0, i] = 1.0
    return sides.reshape(k * (d + 1), k * f), bases.reshape(k * (d + 1), k)


def _enumerated(q: _Grasps, maps: np.ndarray, minkowski: bool) -> np.ndarray:
    """(G,) epsilon of the union hull (or the Minkowski sum) by the enumeration; NaN where it does
    not apply (a full-rank M with more candidates than MAX_SUBSETS)."""
    g, _, k, d1 = maps.shape
    full, flat, rows = _structure(maps)
    out = np.zeros(g)
    sides, bases = _generators(q.n_edges, q.soft, k)
    m = k * d1 - 6
    if minkowski:
        gens = np.hstack([bases, sides])
        offsets = np.concatenate([np.ones(k), np.zeros(sides.shape[1])])
        free = np.zeros(gens.shape[1], bool)
        ok = full
    else:
        gens = np.hstack([bases.sum(axis=1, keepdims=True), sides])  # e first
        offsets = np.concatenate([[1.0], np.zeros(sides.shape[1])])
        free = np.zeros(gens.shape[1], bool)
        free[0] = True
        ok = full & ~flat
    if m < 0 or not np.any(ok):
        return out
    if _n_subsets(gens.shape[1], m + 1, not minkowski) > MAX_SUBSETS:
        out[ok] = np.nan
        return out
    subsets = _subsets(gens.shape[1], m + 1, not minkowski)
    lifted = rows[ok, 6:, :] @ gens  # (G', m, P)
    ucoords = rows[ok, :6, :] @ gens  # (G', 6, P)
    eps = _nearest_halfspace(
        np.ascontiguousarray(lifted), np.ascontiguousarray(ucoords), offsets, free, subsets,
        _DEGENERATE_RTOL, _SIGN_RTOL,
    )  # fmt: skip
    # No valid candidate at all can only be a numerical failure: let the hull decide.
    out[ok] = np.where(np.isfinite(eps), np.where(eps > EPSILON_TOL, eps, 0.0), np.nan)
    return out


# --- public functions -------------------------------------------------------------------------------


def _reference(q: _Grasps, maps: np.ndarray, wrenches: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(G,) epsilon and volume of the union hulls by qhull, one grasp at a time."""
    full, flat, _ = _structure(maps)
    eps = np.zeros(len(full))
    vol = np.zeros(len(full))
    for i in np.flatnonzero(full & ~flat):
        eps[i], vol[i] = _hull_epsilon(wrenches[i].reshape(-1, 6))
    return eps, vol


def epsilon_quality(
    contacts,
    normals,
    *,
    mu: float = 0.5,
    n_edges: int = 8,
    center=None,
    torque_scale=None,
    contact_model: str = "soft",
    torsional: float = 0.005,
) -> float:
    """Ferrari–Canny epsilon (Q1, Euclidean ball) of one grasp, by qhull (the reference).

    Args:
        contacts: (K, 3) contact points, metres.
        normals: (K, 3) outward unit normals (norms 0.5..2 accepted and normalised); forces push
            along -normal inside the friction cone.
        mu: Coulomb friction coefficient (> 0).
        n_edges: edges of the linearised friction cone (>= 3).
        center: (3,) point the torques are taken about, metres; default the frame origin.
        torque_scale: 1/m factor on torques; default 1 / the largest contact distance from ``center``.
        contact_model: "soft" (soft finger: also a torsion about the normal up to ``torsional`` x
            the normal force; see the module doc for its linearisation) or "hard" (point contact).
        torsional: torsional friction of soft contacts, metres (MuJoCo's pads: 0.005). 0 makes the
            soft contact a hard one.

    Returns:
        The radius of the largest origin-centred ball in the convex hull of the primitive wrenches
        (sum of normal forces <= 1); 0.0 when not in force closure, including every degenerate
        case (coincident or collinear contacts, a wrench set of rank below 6).

    Raises:
        InputError: shapes other than (K, 3), non-finite values, normals far from unit length,
            mu <= 0, n_edges < 3, an unknown contact model, torsional < 0, a bad centre or scale.
    """
    q = _validate(contacts, normals, mu, n_edges, center, torque_scale, contact_model, torsional, batch=False)
    maps = _contact_maps(q)
    return float(_reference(q, maps, _wrenches(q, maps))[0][0])


def grasp_quality(
    contacts,
    normals,
    *,
    mu: float = 0.5,
    n_edges: int = 8,
    center=None,
    torque_scale=None,
    contact_model: str = "soft",
    torsional: float = 0.005,
) -> GraspQuality:
    """Force closure, both Ferrari–Canny epsilons and the wrench space volume of one grasp.

    Args: as :func:`epsilon_quality`.

    Returns:
        :class:`GraspQuality`. The union hull (epsilon, volume) by qhull; the Minkowski sum by the
        enumeration where it has at most ``MAX_SUBSETS`` candidates (K = 2 soft, K <= 3 hard at 8
        edges), else by qhull on its ``prod(V_i + 1)`` vertex sums, which takes seconds from
        K = 4 hard contacts at 8 edges on.

    Raises:
        InputError: see :func:`epsilon_quality`.
    """
    q = _validate(contacts, normals, mu, n_edges, center, torque_scale, contact_model, torsional, batch=False)
    maps = _contact_maps(q)
    wrenches = _wrenches(q, maps)
    eps, vol = _reference(q, maps, wrenches)
    if eps[0] == 0.0:
        return GraspQuality(False, 0.0, 0.0, float(vol[0]))
    mink = _enumerated(q, maps, minkowski=True)[0]
    if np.isnan(mink):
        mink, _ = _hull_epsilon(_minkowski_points(wrenches[0]))
    return GraspQuality(True, float(eps[0]), float(mink), float(vol[0]))


def epsilon_batch(
    contacts,
    normals,
    *,
    mu: float = 0.5,
    n_edges: int = 8,
    center=None,
    torque_scale=None,
    contact_model: str = "soft",
    torsional: float = 0.005,
) -> np.ndarray:
    """:func:`epsilon_quality` of many grasps with the same number of contacts, without hulls.

    Exact: the enumeration of the module doc (equal to the qhull reference within 1e-9 on the
    tests' random grasps); grasps whose enumeration exceeds ``MAX_SUBSETS`` candidates (K = 4 hard
    contacts at 8 edges, K >= 3 soft) go through qhull one by one.

    Args:
        contacts: (G, K, 3) contact points, metres.
        normals: (G, K, 3) outward unit normals.
        center: None, (3,) or (G, 3) torque reference points, metres.
        torque_scale: None, a scalar or (G,) factors on torques, 1/m.
        mu, n_edges, contact_model, torsional: as :func:`epsilon_quality`, shared by all grasps.

    Returns:
        (G,) float64 epsilon per grasp (0.0 where not in force closure).

    Raises:
        InputError: as :func:`epsilon_quality`, for the batched shapes.
    """
    q = _validate(contacts, normals, mu, n_edges, center, torque_scale, contact_model, torsional, batch=True)
    maps = _contact_maps(q)
    eps = _enumerated(q, maps, minkowski=False)
    todo = np.flatnonzero(np.isnan(eps))
    if len(todo):
        sub = _Grasps(
            q.contacts[todo], q.normals[todo], q.center[todo], q.torque_scale[todo],
            q.mu, q.n_edges, q.soft, q.torsional,
        )  # fmt: skip
        eps[todo] = _reference(sub, maps[todo], _wrenches(sub, maps[todo]))[0]
    return eps
