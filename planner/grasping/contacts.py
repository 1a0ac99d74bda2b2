"""Contact pairs on a superquadric: antipodal partners, and where a closing jaw meets the surface.

Both are 1-D roots of the inside-outside function along a line, found the same way for plain, tapered
and bent superquadrics: ``F`` is sampled along the line on a fixed grid (vectorised over every line
at once), the first sign change brackets the crossing, and bisection refines it to a micrometre. The
grid step (``max_length / steps``) is the thinnest wall that is certain to be found; the default (40
steps over the gripper's opening, ~2 mm for the 2F-85) is below every part the gripper can hold
securely anyway.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from planner.errors import InputError
from planner.perception.deformation import circle_fit

__all__ = [
    "ContactPairs", "RingFrame", "RingTest", "antipodal_pairs", "cloud_pairs", "first_exit", "jaw_contacts",
    "point_normals", "rim_pairs", "ring_frame", "ring_pairs",
]  # fmt: skip

#: Bisection steps after bracketing: the grid step / 2^16 (~40 nm at 2.4 mm).
_BISECT = 16
#: The search starts this far inside (m): a surface point's own crossing at t = 0 is not its partner.
_T_START = 2e-4


@dataclass(frozen=True)
class ContactPairs:
    """Two-finger contact pairs on a surface, object frame, metres.

    Attributes:
        p, q: (N, 3) the two contacts; the closing direction is from p to q.
        normal_p, normal_q: (N, 3) unit outward normals at p and q.
    """

    p: np.ndarray
    q: np.ndarray
    normal_p: np.ndarray
    normal_q: np.ndarray

    def __len__(self) -> int:
        return len(self.p)

    @property
    def width(self) -> np.ndarray:
        """(N,) distance between the contacts, m."""
        return np.linalg.norm(self.q - self.p, axis=1)

    @property
    def axis(self) -> np.ndarray:
        """(N, 3) unit closing direction, p -> q."""
        d = self.q - self.p
        return d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)

    @property
    def center(self) -> np.ndarray:
        """(N, 3) midpoints."""
        return 0.5 * (self.p + self.q)

    def cone_angles(self) -> np.ndarray:
        """(N, 2) angle (rad) between each contact's inward normal and the force it receives along
        the contact line: a pair is inside friction cones of coefficient mu when both <= atan(mu)."""
        d = self.axis
        cos_p = np.clip(-np.sum(self.normal_p * d, axis=1), -1.0, 1.0)
        cos_q = np.clip(np.sum(self.normal_q * d, axis=1), -1.0, 1.0)
        return np.arccos(np.column_stack([cos_p, cos_q]))

    def select(self, mask) -> ContactPairs:
        return ContactPairs(self.p[mask], self.q[mask], self.normal_p[mask], self.normal_q[mask])


def inside_solid(sq, points: np.ndarray) -> np.ndarray:
    """(...) bool: the (..., 3) points are inside the superquadric (F < 1)."""
    with np.errstate(over="ignore"):  # far points: F overflows to inf, which is outside
        return sq.inside_outside(points.reshape(-1, 3)).reshape(points.shape[:-1]) < 1.0


def _bisect(sq, origins, directions, lo, hi, inside_at_lo: np.ndarray) -> np.ndarray:
    """Refine crossings bracketed by [lo, hi] (N,) along the rays; ``inside_at_lo`` says which side
    of the surface ``lo`` is on, per ray."""
    for _ in range(_BISECT):
        mid = 0.5 * (lo + hi)
        inside = inside_solid(sq, origins + mid[:, None] * directions)
        same = inside == inside_at_lo
        lo = np.where(same, mid, lo)
        hi = np.where(same, hi, mid)
    return 0.5 * (lo + hi)


def first_exit(
    sq, origins, directions, max_length: float, *, steps: int = 40
) -> tuple[np.ndarray, np.ndarray]:
    """Where rays that start on or inside the surface first leave it.

    Args:
        sq: the ``planner.Superquadric``.
        origins: (N, 3) ray origins (surface points, or points inside), m, object frame.
        directions: (N, 3) unit directions.
        max_length: farthest distance searched, m.
        steps: samples of the grid that brackets the crossing.

    Returns:
        t (N,) distance to the exit (NaN where the ray does not leave within ``max_length``, or is not
        inside at its start), and found (N,) bool.
    """
    o, u = np.asarray(origins, dtype=np.float64), np.asarray(directions, dtype=np.float64)
    t = np.linspace(_T_START, max_length, steps)
    outside = ~inside_solid(sq, o[:, None, :] + t[None, :, None] * u[:, None, :])  # (N, steps)
    starts_inside = ~outside[:, 0]
    k = np.argmax(outside, axis=1)  # first grid sample outside
    found = starts_inside & outside[np.arange(len(o)), k]
    lo = t[np.maximum(k - 1, 0)]
    hi = t[k]
    out = np.full(len(o), np.nan)
    if found.any():
        out[found] = _bisect(sq, o[found], u[found], lo[found], hi[found], np.ones(found.sum(), dtype=bool))
    return out, found


def antipodal_pairs(
    sq,
    n_samples: int,
    rng: np.random.Generator,
    *,
    max_width: float,
    min_width: float = 0.0,
    mu: float = 0.5,
) -> ContactPairs:
    """Antipodal contact pairs on a superquadric.

    Area-uniform surface samples p with analytic normals; each one's partner q is where the line
    from p along its inward normal leaves the surface. A pair is kept when its width lies in
    ``[min_width, max_width]`` and the contact line lies inside both friction cones (at p it is the
    normal itself, at q within ``atan(mu)`` of q's normal). Pairs come once: of (p, q) and (q, p),
    the one closing along +e for a fixed generic direction e (a symmetric gripper does not care).

    Args:
        sq: the ``planner.Superquadric`` (bend and taper included).
        n_samples: surface samples drawn.
        rng: the generator of the samples.
        max_width, min_width: accepted widths, m.
        mu: friction coefficient of the cone test.

    Returns:
        The kept :class:`ContactPairs` (possibly none).
    """
    _check_pair_limits(max_width, min_width, mu)
    p = sq.sample_surface(int(n_samples), rng)
    n_p = sq.normals(p)
    t, found = first_exit(sq, p, -n_p, max_width * 1.05)
    p, n_p, t = p[found], n_p[found], t[found]
    q = p - t[:, None] * n_p
    pairs = ContactPairs(p, q, n_p, sq.normals(q))
    w = pairs.width
    angles = pairs.cone_angles()
    generic = np.array([0.5390, 0.6714, 0.5087])  # no symmetry axis of a fitted shape is likely along it
    keep = (w >= min_width) & (w <= max_width) & (angles.max(axis=1) <= np.arctan(mu))
    keep &= pairs.axis @ generic >= 0.0
    return pairs.select(keep)


def _check_pair_limits(max_width: float, min_width: float, mu: float) -> None:
    if not (np.isfinite(max_width) and max_width > 0 and 0 <= min_width < max_width):
        raise InputError(f"widths must satisfy 0 <= min_width < max_width; got {min_width}, {max_width}")
    if not (np.isfinite(mu) and mu > 0):
        raise InputError(f"mu must be a positive friction coefficient; got {mu}")


def jaw_contacts(sq, centers, axes, max_width: float, *, steps: int = 40) -> tuple[ContactPairs, np.ndarray]:
    """Where two jaws closing along a line meet a superquadric.

    The jaws start ``max_width / 2`` either side of ``centers`` along ``axes`` and close toward each
    other; each stops where the line first enters the surface from its side.

    Args:
        sq: the superquadric.
        centers: (N, 3) points between the jaws, m.
        axes: (N, 3) unit closing directions (the +x jaw closes along -axis).
        max_width: the jaws' opening, m.
        steps: grid samples over the opening.

    Returns:
        (pairs, hit): the contacts (p on the -axis side, q on the +axis side) of the lines that meet the
        surface, and hit (N,) bool, which lines those are.
    """
    c, u = np.asarray(centers, dtype=np.float64), np.asarray(axes, dtype=np.float64)
    half = 0.5 * max_width
    t = np.linspace(-half, half, steps)
    inside = inside_solid(sq, c[:, None, :] + t[None, :, None] * u[:, None, :])  # (N, steps)
    hit = inside.any(axis=1) & ~inside[:, 0] & ~inside[:, -1]
    idx = np.flatnonzero(hit)
    first = np.argmax(inside[idx], axis=1)
    last = steps - 1 - np.argmax(inside[idx, ::-1], axis=1)
    # both jaws' crossings in one bisection (each ray's own: the same as two)
    n = len(idx)
    both = _bisect(
        sq,
        np.concatenate([c[idx], c[idx]]),
        np.concatenate([u[idx], u[idx]]),
        np.concatenate([t[first - 1], t[last]]),
        np.concatenate([t[first], t[last + 1]]),
        np.arange(2 * n) >= n,  # the -axis jaw's bracket starts outside, the +axis jaw's inside
    )
    t_p, t_q = both[:n], both[n:]
    p = c[idx] + t_p[:, None] * u[idx]
    q = c[idx] + t_q[:, None] * u[idx]
    return ContactPairs(p, q, sq.normals(p), sq.normals(q)), hit


def point_normals(points: np.ndarray, k: int = 12, *, at=None, tree=None) -> tuple[np.ndarray, np.ndarray]:
    """(M, 3) unit normals of a cloud, unoriented: the least principal axis of the ``k`` nearest
    neighbours of each point (of the cloud, or of ``at`` (M, 3)); and (M,) their surface variation
    (least eigenvalue over the sum: 0 on a plane, 1/3 for isotropic scatter; high at edges and in
    noise). ``tree``: a ``cKDTree`` of the points, if one is at hand."""
    pts = np.asarray(points, dtype=np.float64)
    k = int(min(k, len(pts)))
    tree = cKDTree(pts) if tree is None else tree
    _, idx = tree.query(pts if at is None else np.asarray(at, dtype=np.float64), k=k)
    nb = pts[idx] - pts[idx].mean(axis=1, keepdims=True)
    vals, vecs = np.linalg.eigh(np.einsum("nki,nkj->nij", nb, nb))
    return vecs[:, :, 0], vals[:, 0] / np.maximum(vals.sum(axis=1), 1e-300)


def _crossings(t: np.ndarray, gap: float) -> np.ndarray:
    """Sorted ray parameters t (M,) grouped into surface crossings: the first t of each group whose
    members are closer than ``gap``."""
    if len(t) == 0:
        return t
    t = np.sort(t)
    return t[np.concatenate([[True], np.diff(t) > gap])]


def cloud_pairs(
    part_points: np.ndarray,
    points: np.ndarray,
    n_samples: int,
    rng: np.random.Generator,
    *,
    max_width: float,
    min_width: float = 0.0,
    mu: float = 0.5,
    tube: float = 0.002,
    max_variation: float = 0.05,
    chunk: int = 64,
) -> ContactPairs:
    """Antipodal contact pairs read off the points, for parts whose superquadric gives none (a ring
    fitted as an ellipsoid, a thin band, a bowl's rim).

    Each sampled point p of the part takes its cloud normal (:func:`point_normals`); the line through
    p along it meets the surface wherever points lie within ``tube`` of it, and each run of such
    points is one crossing. Which way is inward is told by parity: a ray leaving p into the material
    crosses the surface an odd number of times on its way out of the object, one leaving into free
    space an even number (so the cloud must close around the object along that line; where its
    parities disagree, the sample is dropped). The partner q is the first crossing inward; the pair is
    kept when its width is in ``[min_width, max_width]`` and q's normal is within ``atan(mu)`` of the
    line (at p the line is the normal).

    Args:
        part_points: (M, 3) the part's points, m (samples are drawn among them).
        points: (N, 3) the whole object's points, m.
        n_samples: samples drawn (at most M).
        rng: the generator of the samples.
        max_width, min_width: accepted widths, m. mu: friction coefficient of the cone test.
        tube: radius of the line's neighbourhood, m. chunk: samples processed at once.
        max_variation: samples whose neighbourhood's surface variation is above this (edges, corners,
            noise: their normals are not a surface's) are not used.
    """
    _check_pair_limits(max_width, min_width, mu)
    pts = np.asarray(points, dtype=np.float64)
    part = np.asarray(part_points, dtype=np.float64)
    if len(part) == 0 or len(pts) < 3:
        return ContactPairs(*(np.zeros((0, 3)) for _ in range(4)))
    tree = cKDTree(pts)
    picks = rng.choice(len(part), size=min(int(n_samples), len(part)), replace=False)
    p = part[picks]
    n, variation = point_normals(pts, at=p, tree=tree)
    flat = variation <= max_variation  # a pad's contact wants a surface patch, not an edge
    p, n = p[flat], n[flat]
    gap = 2.0 * tube
    sq_norm = np.einsum("ij,ij->i", pts, pts)
    ps, qs, nps = [], [], []
    for s in range(0, len(p), chunk):
        pc, nc = p[s : s + chunk], n[s : s + chunk]
        # along each line t = (x - p) . n, off it |x - p|^2 - t^2: (N, C) by matrix products
        t = pts @ nc.T - np.einsum("ij,ij->i", pc, nc)[None, :]
        d2 = sq_norm[:, None] - 2.0 * (pts @ pc.T) + np.einsum("ij,ij->i", pc, pc)[None, :]
        near = (d2 - t * t <= tube * tube) & (np.abs(t) > gap)
        for i in range(len(pc)):
            ti = t[near[:, i], i]
            ahead, behind = _crossings(ti[ti > 0], gap), _crossings(-ti[ti < 0], gap)
            odd_ahead, odd_behind = len(ahead) % 2 == 1, len(behind) % 2 == 1
            if odd_ahead == odd_behind:
                continue  # both sides odd or both even: the line slips through a gap in the cloud
            d, first = (nc[i], ahead) if odd_ahead else (-nc[i], behind)
            w = float(first[0])
            if not (min_width <= w <= max_width):
                continue
            ps.append(pc[i])
            qs.append(pc[i] + w * d)
            nps.append(-d)
    if not ps:
        return ContactPairs(*(np.zeros((0, 3)) for _ in range(4)))
    p, q, n_p = np.array(ps), np.array(qs), np.array(nps)
    n_q, _ = point_normals(pts, at=q, tree=tree)
    n_q *= np.where(np.einsum("ij,ij->i", n_q, n_p) < 0, 1.0, -1.0)[:, None]  # outward at q: along -n_p
    pairs = ContactPairs(p, q, n_p, n_q)
    return pairs.select(pairs.cone_angles().max(axis=1) <= np.arctan(mu))


def rim_pairs(
    part_points: np.ndarray,
    points: np.ndarray,
    origins: np.ndarray,
    evidence,
    n_samples: int,
    rng: np.random.Generator,
    *,
    wall: float,
    band: tuple[float, float] = (0.005, 0.025),
    max_tilt: float = np.pi / 6,
    min_facing: float = 0.3,
    beyond: tuple[float, ...] = (0.004, 0.008),
    max_variation: float = 0.05,
) -> ContactPairs:
    """Pinches across a thin wall just below an open top rim (a bowl, a cup, a pan), for surfaces
    whose other side no sensor saw: from one view, every wall of an open container shows one side
    only (the near wall its outside, the far wall its inside), so :func:`cloud_pairs` finds no partner.

    Each sampled point p of the part lies ``band`` (m below the object's highest point) under the top,
    where the surface is near vertical (its cloud normal within ``max_tilt`` of horizontal). The
    normal is oriented towards the camera that saw p (what a camera sees faces it) and must face it
    (cosine >= ``min_facing``: at grazing views neither the normal nor its side is sure). The wall is
    assumed ``wall`` thick behind the seen surface: the partner is q = p - wall * n, with the opposite
    normal, and the pair is kept only where a camera saw through the space just past q (at each of
    the ``beyond`` distances, m): the inner jaw's room is seen empty, as over an open rim into the
    cavity, and never inside a solid, whose inside no camera sees.

    Args:
        part_points: (M, 3) the part's points, m. points, origins: (N, 3) the object's points and the
            camera centre that saw each, m. evidence: their ``planner.perception.evidence.Evidence``.
        n_samples: samples drawn (at most the part's points in the band). rng: their generator.
        wall: the assumed wall thickness, m. band: (top, bottom) depths of the rim band, m.
        max_tilt: largest tilt of the wall from vertical, rad. max_variation: as for
            :func:`cloud_pairs`.
    """
    pts = np.asarray(points, dtype=np.float64)
    part = np.asarray(part_points, dtype=np.float64)
    empty = ContactPairs(*(np.zeros((0, 3)) for _ in range(4)))
    if len(part) == 0 or len(pts) < 3 or not wall > 0.0:
        return empty
    depth = float(pts[:, 2].max()) - part[:, 2]
    cands = np.flatnonzero((depth >= band[0]) & (depth <= band[1]))
    if len(cands) == 0:
        return empty
    tree = cKDTree(pts)
    p = part[rng.choice(cands, size=min(int(n_samples), len(cands)), replace=False)]
    n, variation = point_normals(pts, at=p, tree=tree)
    view = np.broadcast_to(np.asarray(origins, dtype=np.float64), pts.shape)[tree.query(p)[1]] - p
    view /= np.maximum(np.linalg.norm(view, axis=1, keepdims=True), 1e-12)
    facing = np.einsum("ij,ij->i", n, view)
    n *= np.where(facing >= 0.0, 1.0, -1.0)[:, None]
    keep = (variation <= max_variation) & (np.abs(n[:, 2]) <= np.sin(max_tilt))
    keep &= np.abs(facing) >= min_facing
    p, n = p[keep], n[keep]
    q = p - wall * n
    for d in beyond:
        free = evidence.violation(q - d * n) > 0.0
        p, n, q = p[free], n[free], q[free]
    return ContactPairs(p, q, n, -n)


@dataclass(frozen=True)
class RingFrame:
    """A ring around a through-hole: a supertoroid (Barr's toroidal superquadric), the tube's centre
    circle swept by a superelliptic section: a torus, a doughnut or an O-ring (round), a washer or a
    flat ring (a wide, squarish section), a roll of tape (a tall one). Object frame, metres.

    Attributes:
        centre: (3,) the ring's centre, at the height of the section's centre.
        axis: (3,) unit axis of the hole.
        basis: (2, 3) unit in-plane axes (with ``axis``, a right-handed frame).
        radius: radius of the tube's centre circle.
        tube: the section's semi-axis across the ring (from the axis outwards): a pinch across the
            tube is ``2 tube`` wide.
        height: the section's semi-axis along the axis (``tube`` for a round tube).
        squareness: the section's exponent, 1 round (an ellipse), towards 0 a rectangle.
    """

    centre: np.ndarray
    axis: np.ndarray
    basis: np.ndarray
    radius: float
    tube: float
    height: float | None = None
    squareness: float = 1.0

    def __post_init__(self):
        if self.height is None:
            object.__setattr__(self, "height", float(self.tube))

    @property
    def lies_flat(self) -> bool:
        """Whether the ring lies flat: its axis within :data:`_LYING_TILT` of vertical (z up)."""
        return _flat(self.axis)

    @property
    def bottom(self) -> float:
        """Height of the lowest point of a flat-lying ring's section: where it rests."""
        return float(self.centre[2] - self.height * abs(self.axis[2]))


#: Angular sectors about a ring's axis that must each hold points (it closes all around).
_RING_SECTORS = 12
#: Most evaluations of the torus fit (the tori took 7-15; a shape far from a ring may wander)
_TORUS_NFEV = 50
#: The quick fit before it: points, evaluations, and how far above the noise its median distance may be.
_QUICK_POINTS, _QUICK_NFEV, _QUICK_SLACK = 300, 15, 1.5


def _torus_residuals(x: np.ndarray, pts: np.ndarray, e1: np.ndarray, e2: np.ndarray) -> np.ndarray:
    """Distance of each point to the surface of the torus x = (centre (3), tilt of the axis towards
    e1 and e2 (2), centre-circle radius, tube radius), signed (+ outside the tube)."""
    axis = np.cross(e1, e2) + x[3] * e1 + x[4] * e2
    axis /= np.linalg.norm(axis)
    rel = pts - x[:3]
    h = rel @ axis
    rho = np.linalg.norm(rel - h[:, None] * axis, axis=1)
    return np.hypot(rho - x[5], h) - x[6]


def _ring_geometry(x: np.ndarray, pts: np.ndarray, e1: np.ndarray, e2: np.ndarray) -> tuple:
    """What a ring x's Jacobian is made of: the norm of its axis before normalising, the axis, and
    each point's offset from the centre, height along the axis, offset from the axis and distance
    from it (at least 1e-12)."""
    raw = np.cross(e1, e2) + x[3] * e1 + x[4] * e2
    norm = np.linalg.norm(raw)
    axis = raw / norm
    rel = pts - x[:3]
    h = rel @ axis
    radial = rel - h[:, None] * axis
    return norm, axis, rel, h, radial, np.maximum(np.linalg.norm(radial, axis=1), 1e-12)


def _pose_columns(geom: tuple, plane, d_rho: np.ndarray, d_h: np.ndarray, jac: np.ndarray) -> None:
    """Columns 0-5 of a ring residual's Jacobian (the centre, the axis's tilt, the centre circle's
    radius) into ``jac`` from its derivatives in the distance from the axis and the height along it
    (``geom``: :func:`_ring_geometry`'s; ``plane``: (e1, e2))."""
    norm, axis, rel, h, radial, rho = geom
    n = len(rho)
    jac[:n, :3] = -(d_rho / rho)[:, None] * radial - d_h[:, None] * axis
    for k, e in ((3, plane[0]), (4, plane[1])):
        dh = rel @ ((e - (e @ axis) * axis) / norm)  # through the axis
        jac[:n, k] = d_rho * (-h * dh / rho) + d_h * dh
    jac[:n, 5] = -d_rho


def _torus_jacobian(x: np.ndarray, pts: np.ndarray, e1: np.ndarray, e2: np.ndarray) -> np.ndarray:
    """(N, 7) derivatives of :func:`_torus_residuals` in x."""
    geom = _ring_geometry(x, pts, e1, e2)
    h, rho = geom[3], geom[5]
    d = np.maximum(np.hypot(rho - x[5], h), 1e-12)
    jac = np.empty((len(pts), 7))
    _pose_columns(geom, (e1, e2), (rho - x[5]) / d, h / d, jac)
    jac[:, 6] = -1.0
    return jac


#: Bounds of the supertoroid's section exponent: from near a rectangle to an ellipse (not pinched).
_SQUARENESS = (0.1, 1.0)
#: Most evaluations of the supertoroid fit that follows the torus's.
_SECTION_NFEV = 30
#: Tilt of a ring's axis from vertical, rad, within which it lies on the table (its section's lowest
#: point on the support plane).
_LYING_TILT = np.deg2rad(20.0)


def _section(x: np.ndarray, pts: np.ndarray, e1: np.ndarray, e2: np.ndarray):
    """The supertoroid x = (centre (3), tilt of the axis towards e1 and e2 (2), centre-circle radius,
    the section's semi-axes across and along the axis, its exponent): its axis, and each point's
    section coordinates (across, along)."""
    _, axis, _, h, radial, _ = _ring_geometry(x, pts, e1, e2)
    return axis, np.linalg.norm(radial, axis=1) - x[5], h


def _flat(axis: np.ndarray) -> bool:
    """Whether a ring with this axis lies flat: within :data:`_LYING_TILT` of vertical (z up)."""
    return bool(abs(axis[2]) >= np.cos(_LYING_TILT))


def _supertorus_residuals(x, pts, e1, e2, support_z=None, weight=0.0):
    """Radial distance of each point to the supertoroid x's section (as a superquadric's radial
    distance: the distance along the ray from the section's centre; the geometric distance on a round
    section), signed (+ outside); with ``support_z``, one more: ``weight`` times the height of the
    section's lowest point above the table (a ring lying on the table rests on it)."""
    axis, u, v = _section(x, pts, e1, e2)
    a, c = max(abs(x[6]), 1e-6), max(abs(x[7]), 1e-6)
    eps = float(np.clip(x[8], *_SQUARENESS))
    f = (np.abs(u / a) ** (2.0 / eps) + np.abs(v / c) ** (2.0 / eps)) ** (eps / 2.0)
    r = np.hypot(u, v) * (1.0 - 1.0 / np.maximum(f, 1e-12))
    if support_z is None:
        return r
    return np.append(r, weight * (x[2] - c * abs(axis[2]) - support_z))


def _supertorus_jacobian(x, pts, e1, e2, support_z=None, weight=0.0):
    """(N (+1), 9) derivatives of :func:`_supertorus_residuals` in x."""
    geom = _ring_geometry(x, pts, e1, e2)
    norm, axis, h, rho = geom[0], geom[1], geom[3], geom[5]
    u, v = rho - x[5], h
    a, c = max(abs(x[6]), 1e-6), max(abs(x[7]), 1e-6)
    eps = float(np.clip(x[8], *_SQUARENESS))
    lu, lv = np.log(np.maximum(np.abs(u) / a, 1e-300)), np.log(np.maximum(np.abs(v) / c, 1e-300))
    g1, g2 = np.exp((2.0 / eps) * lu), np.exp((2.0 / eps) * lv)
    big = np.maximum(g1 + g2, 1e-300)
    f = np.maximum(big ** (eps / 2.0), 1e-12)
    dist = np.maximum(np.hypot(u, v), 1e-12)
    df = big ** (eps / 2.0 - 1.0)  # dF/du = df g1 / u, dF/da = -df g1 / a, ...
    pull = dist / f**2  # dr / dF
    du = (u / dist) * (1.0 - 1.0 / f) + pull * df * g1 / np.where(u == 0.0, np.inf, u)
    dv = (v / dist) * (1.0 - 1.0 / f) + pull * df * g2 / np.where(v == 0.0, np.inf, v)
    n = len(pts)
    jac = np.zeros((n + (support_z is not None), 9))
    _pose_columns(geom, (e1, e2), du, dv, jac)
    jac[:n, 6] = -pull * df * g1 / a * np.sign(x[6] or 1.0)
    jac[:n, 7] = -pull * df * g2 / c * np.sign(x[7] or 1.0)
    if _SQUARENESS[0] < x[8] < _SQUARENESS[1]:
        dbig = -(2.0 / eps**2) * (g1 * lu + g2 * lv)
        jac[:n, 8] = pull * f * (0.5 * np.log(big) + 0.5 * eps * dbig / big)
    if support_z is not None:  # weight (z - c |axis_z| - support): through the centre, c and the axis
        jac[n, 2] = weight
        jac[n, 7] = -weight * abs(axis[2]) * np.sign(x[7] or 1.0)
        for k, e in ((3, e1), (4, e2)):
            jac[n, k] = -weight * c * np.sign(axis[2]) * ((e - (e @ axis) * axis) / norm)[2]
    return jac


@dataclass(frozen=True)
class RingTest:
    """What :func:`ring_frame` asks of points before it calls them a ring (metres; shares of points).

    Attributes:
        min_hole, min_hole_ratio: the hole's least radius, absolute and as a share of the ring's outer
            radius (before the fit: the 2nd percentile of the points' distance from the axis against
            the 98th; after it: the torus's).
        min_sector_share: the least share of the points in each of the 12 sectors about the axis.
        max_residual, noise: the worst sector's median distance to the fitted ring may be at most
            this share of its section's mean semi-axis (the geometric mean of the two; the tube's
            radius for a round one) and at most ``noise``; a ring lying on a known table must rest
            on it to within ``noise``.
        max_edge_shift: the ring's inner and outer edges within this share of the annulus's width of
            the points' 2nd and 98th percentiles, and the points within as much beyond its section's
            half height along the axis.
        max_in_hole: the most points in the inner half of the ring's hole (a share).
        max_points: the most points the torus is fitted to.
    """

    min_hole: float = 0.004
    min_hole_ratio: float = 0.2
    min_sector_share: float = 0.02
    max_residual: float = 0.25
    noise: float = 0.004
    max_edge_shift: float = 0.25
    max_in_hole: float = 0.002
    max_points: int = 1200


def ring_frame(
    points: np.ndarray, *, test: RingTest = RingTest(), rng=None, support_z: float | None = None
) -> RingFrame | None:
    """The ring the points lie on, or None when they do not close around a through-hole (``test``: the
    limits; ``rng``: the subsample's generator, default seed 0; ``support_z``: the table's height,
    when known).

    The hole's axis starts as the points' direction of least spread, and the ring's centre as the
    circle fitted to the points projected on the plane. The points must surround that centre (every
    sector about it holds some) and leave a hole. A torus is then fitted to a subsample of them
    (geometric distance, soft-L1 loss: centre, axis, both radii), and from it a supertoroid (the
    section's two semi-axes and exponent free: a washer, a flat ring, a roll of tape; a ring lying
    on a known table rests its section on it, which one view from above cannot show). The points
    must lie on it all around (in every sector); its hole must be open and empty, and it must be the
    ring they outline (not a larger one through a patch of them: a cylinder's side is part of a huge
    torus). One camera view of a ring shows its top and sides, enough for the fit; the wall of an
    open container is no tube, a bowl or a cup whose inside is seen leaves no hole, a puck's faces
    cover its would-be hole, and the faces of a box seen about a corner fit no torus all around.
    ``python -m benchmarks.bench_rings`` runs it over every built-in and real object (BENCHMARKS.md).
    """
    from scipy.optimize import least_squares

    pts = np.asarray(points, dtype=np.float64)
    start = _ring_start(pts, test) if len(pts) >= 30 else None
    if start is None:
        return None
    x, e1, e2, inner, outer = start
    gen = np.random.default_rng(0) if rng is None else rng
    order = gen.permutation(len(pts))[: test.max_points]
    # a quick fit to a few of the points first: most shapes that get this far fit no torus, and
    # stop here (a cup or a sponge cost 17-68 ms in the full fit)
    for n, nfev in ((_QUICK_POINTS, _QUICK_NFEV), (len(order), _TORUS_NFEV)):
        sub = pts[order[:n]]
        x = least_squares(_torus_residuals, x, jac=_torus_jacobian, args=(sub, e1, e2), loss="soft_l1",
                          f_scale=0.002, max_nfev=nfev).x  # fmt: skip
        quick = n < len(order)
        if quick and (
            np.median(np.abs(_torus_residuals(x, sub, e1, e2))) > _QUICK_SLACK * test.noise
            or x[5] - abs(x[6]) < test.min_hole  # no hole: a spindle torus over a cup
        ):
            return None
    # the torus where it passes (and rests on the table), else the supertoroid from it
    torus = np.concatenate([x[:6], [abs(x[6]), abs(x[6]), 1.0]])
    dist = np.abs(_torus_residuals(x, sub, e1, e2))
    table = support_z if _lying(torus, (e1, e2), support_z) else None
    ring = _accepted_ring(torus, pts, sub, dist, (e1, e2), (inner, outer), test, table)
    if ring is not None:
        return ring
    x = _fit_section(x, sub, (e1, e2), support_z)
    dist = np.abs(_supertorus_residuals(x, sub, e1, e2))
    table = support_z if _lying(x, (e1, e2), support_z) else None
    return _accepted_ring(x, pts, sub, dist, (e1, e2), (inner, outer), test, table)


def _lying(x: np.ndarray, plane, support_z: float | None) -> bool:
    """Whether the ring x lies on a table at ``support_z`` (known, and its axis within
    :data:`_LYING_TILT` of vertical)."""
    return support_z is not None and _flat(_section(x, np.zeros((1, 3)), *plane)[0])


def _fit_section(x: np.ndarray, sub: np.ndarray, plane, support_z: float | None) -> np.ndarray:
    """The supertoroid (:func:`_supertorus_residuals`) fitted to ``sub`` from the torus x; where it
    lies on a known table (:func:`_lying`), its section's lowest point held to the table as strongly
    as the points together (one view from above shows a flat ring's top, not how far down it goes)."""
    from scipy.optimize import least_squares

    # from a round section just inside the exponent's bound (at it, its derivative is cut off)
    x0 = np.concatenate([x[:6], [abs(x[6]), abs(x[6]), 0.95]])
    table = support_z if _lying(x0, plane, support_z) else None
    args = (sub, *plane, table, np.sqrt(len(sub)))
    fit = least_squares(_supertorus_residuals, x0, jac=_supertorus_jacobian, args=args, loss="soft_l1",
                        f_scale=0.002, max_nfev=_SECTION_NFEV)  # fmt: skip
    return fit.x


def _ring_start(pts: np.ndarray, test: RingTest):
    """The torus fit's start (x0 of :func:`_torus_residuals`, e1, e2 and the 2nd and 98th percentiles
    of the points' distance from the axis), or None when the points do not surround a hole."""
    mean = pts.mean(axis=0)
    _, vecs = np.linalg.eigh(np.cov((pts - mean).T))
    axis, e1 = vecs[:, 0], vecs[:, 2]
    e2 = np.cross(axis, e1)
    rel = pts - mean
    u, v, h = rel @ e1, rel @ e2, rel @ axis
    cu, cv, _ = circle_fit(u, v)
    inner, outer = np.quantile(np.hypot(u - cu, v - cv), [0.02, 0.98])
    if inner < test.min_hole or inner < test.min_hole_ratio * outer:
        return None
    counts = np.bincount(_sectors(u - cu, v - cv), minlength=_RING_SECTORS)
    if counts.min() < test.min_sector_share * len(pts):
        return None
    centre = mean + cu * e1 + cv * e2 + float(np.median(h)) * axis
    x0 = np.concatenate([centre, [0.0, 0.0, 0.5 * (inner + outer), 0.25 * (outer - inner)]])
    return x0, e1, e2, float(inner), float(outer)


def _accepted_ring(x, pts, sub, dist, plane, edges, test: RingTest, support_z=None) -> RingFrame | None:
    """The fitted supertoroid x as a :class:`RingFrame` if it passes ``test`` against all the points
    and the fit's subsample (``dist``: their distances to it); ``plane``: the start's (e1, e2),
    ``edges``: its (inner, outer) percentiles; ``support_z``: the table a lying ring rests on, or
    None."""
    (e1, e2), (inner, outer) = plane, edges
    radius, tube, height = float(x[5]), abs(float(x[6])), abs(float(x[7]))
    axis, _, _ = _section(x, sub[:1], e1, e2)
    b1 = e1 - (e1 @ axis) * axis
    b1 /= np.linalg.norm(b1)
    b2 = np.cross(axis, b1)
    # the worst sector's median distance: a torus through a patch of them fits some sectors only
    rel = sub - x[:3]
    sector = _sectors(rel @ b1, rel @ b2)
    residual = max(float(np.median(dist[sector == k])) for k in np.unique(sector))
    # nothing in the inner half of the hole (a puck's faces fit a fat torus but cover it)
    in_hole = np.linalg.norm(np.cross(pts - x[:3], axis), axis=1) < 0.5 * (radius - tube)
    slack = test.max_edge_shift * (outer - inner)
    extent = float(np.quantile(np.abs((pts - x[:3]) @ axis), 0.98))
    ok = (
        min(tube, height) > 0.0
        and residual <= min(test.max_residual * np.sqrt(tube * height), test.noise)
        and radius - tube >= max(test.min_hole, test.min_hole_ratio * (radius + tube))
        and in_hole.sum() <= test.max_in_hole * len(pts)
        and abs(radius + tube - outer) <= slack
        and abs(radius - tube - inner) <= slack
        and extent <= height + slack
        # resting on the table, not through it or above it
        and (support_z is None or abs(x[2] - height * abs(axis[2]) - support_z) <= test.noise)
    )
    eps = float(np.clip(x[8], *_SQUARENESS))
    return RingFrame(x[:3].copy(), axis, np.array([b1, b2]), radius, tube, height, eps) if ok else None


def _sectors(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Index (N,) of the :data:`_RING_SECTORS` angular sectors that each (u, v) lies in."""
    sector = ((np.arctan2(v, u) + np.pi) / (2.0 * np.pi) * _RING_SECTORS).astype(np.int64)
    return np.minimum(sector, _RING_SECTORS - 1)


def ring_pairs(
    part_points: np.ndarray,
    points: np.ndarray,
    n_samples: int,
    rng: np.random.Generator,
    *,
    max_width: float,
    min_width: float = 0.0,
    frame: RingFrame | None = None,
) -> ContactPairs:
    """Pinches of a ring (:func:`ring_frame` of the object's ``points``, or ``frame``) at the azimuths
    about its axis of up to ``n_samples`` of the part's points: across the tube, one jaw in the hole
    (the pair on the tube's widest circle in the plane through the axis, its normals along the line:
    into the hole, and away from the axis); and across the whole ring (the outer circle's points at
    the azimuth and opposite it). For rings whose superquadric is a disc over the hole and whose tube
    one camera saw from one side only (the near side's inner wall is hidden, and the far side's
    outer wall too), so that neither :func:`antipodal_pairs` nor :func:`cloud_pairs` finds the pinch.
    Each kind where its width is within ``[min_width, max_width]``; no pairs where the points are no
    ring."""
    empty = ContactPairs(*(np.zeros((0, 3)) for _ in range(4)))
    ring = ring_frame(points) if frame is None else frame
    part = np.asarray(part_points, dtype=np.float64)
    if ring is None or len(part) == 0:
        return empty
    picks = part[rng.choice(len(part), size=min(int(n_samples), len(part)), replace=False)]
    rel = picks - ring.centre
    phi = np.unique(np.round(np.arctan2(rel @ ring.basis[1], rel @ ring.basis[0]), 3))
    out = np.cos(phi)[:, None] * ring.basis[0] + np.sin(phi)[:, None] * ring.basis[1]  # (A, 3)
    outer = ring.radius + ring.tube
    kinds = []
    if min_width <= 2.0 * ring.tube <= max_width:
        kinds.append((ring.centre + (ring.radius - ring.tube) * out, ring.centre + outer * out, -out, out))
    if min_width <= 2.0 * outer <= max_width:
        half = out[np.unique(np.round(np.mod(phi, np.pi), 3), return_index=True)[1]]  # a line once
        kinds.append((ring.centre - outer * half, ring.centre + outer * half, -half, half))
    if not kinds:
        return empty
    return ContactPairs(*(np.concatenate([k[i] for k in kinds]) for i in range(4)))
