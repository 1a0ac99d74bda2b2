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

from planner.errors import InputError

__all__ = ["ContactPairs", "antipodal_pairs", "jaw_contacts", "first_exit"]

#: Bisection steps after bracketing: the grid step / 2^20 (~2 nm at 2 mm).
_BISECT = 20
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


def _inside(sq, points: np.ndarray) -> np.ndarray:
    """(...) bool: the (..., 3) points are inside the superquadric (F < 1)."""
    with np.errstate(over="ignore"):  # far points: F overflows to inf, which is outside
        return sq.inside_outside(points.reshape(-1, 3)).reshape(points.shape[:-1]) < 1.0


def _bisect(sq, origins, directions, lo, hi, inside_at_lo: np.ndarray) -> np.ndarray:
    """Refine crossings bracketed by [lo, hi] (N,) along the rays; ``inside_at_lo`` says which side
    of the surface ``lo`` is on, per ray."""
    for _ in range(_BISECT):
        mid = 0.5 * (lo + hi)
        inside = _inside(sq, origins + mid[:, None] * directions)
        same = inside == inside_at_lo
        lo = np.where(same, mid, lo)
        hi = np.where(same, hi, mid)
    return 0.5 * (lo + hi)


def first_exit(sq, origins, directions, max_length: float, *, steps: int = 40) -> tuple[np.ndarray, np.ndarray]:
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
    outside = ~_inside(sq, o[:, None, :] + t[None, :, None] * u[:, None, :])  # (N, steps)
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
    if not (np.isfinite(max_width) and max_width > 0 and 0 <= min_width < max_width):
        raise InputError(f"widths must satisfy 0 <= min_width < max_width; got {min_width}, {max_width}")
    if not (np.isfinite(mu) and mu > 0):
        raise InputError(f"mu must be a positive friction coefficient; got {mu}")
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


def jaw_contacts(
    sq, centers, axes, max_width: float, *, steps: int = 40
) -> tuple[ContactPairs, np.ndarray]:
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
    inside = _inside(sq, c[:, None, :] + t[None, :, None] * u[:, None, :])  # (N, steps)
    hit = inside.any(axis=1) & ~inside[:, 0] & ~inside[:, -1]
    idx = np.flatnonzero(hit)
    first = np.argmax(inside[idx], axis=1)
    last = steps - 1 - np.argmax(inside[idx, ::-1], axis=1)
    ones = np.ones(len(idx), dtype=bool)
    t_p = _bisect(sq, c[idx], u[idx], t[first - 1], t[first], ~ones)
    t_q = _bisect(sq, c[idx], u[idx], t[last], t[last + 1], ones)
    p = c[idx] + t_p[:, None] * u[idx]
    q = c[idx] + t_q[:, None] * u[idx]
    return ContactPairs(p, q, sq.normals(p), sq.normals(q)), hit
