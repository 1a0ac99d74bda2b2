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

__all__ = [
    "ContactPairs", "antipodal_pairs", "cloud_pairs", "first_exit", "jaw_contacts", "point_normals",
    "rim_pairs",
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
