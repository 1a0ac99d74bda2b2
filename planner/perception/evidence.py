"""What the sensor saw, held against a fitted superquadric: the second side of the fitting criterion.

A fit is asked that the points lie on its surface; nothing in that asks that its surface lie where
there was something to see. A closed superquadric over an open bowl, a box through the two faces a
camera saw of a cube, a handle's fit grown through the body: each explains its points well and claims
surface that is not there. :class:`Evidence` says, for any point in space, whether the data contradict
surface there, and :func:`hold_to_evidence` refits a superquadric that the data contradict.

Surface at a point ``s`` is *supported* when a point of the cloud lies within ``tolerance`` of it.
Otherwise it is *contradicted*:

* with sensor origins (depth cameras, ``perceive(..., origins=)``): when some camera saw through
  ``s``: the camera's ray through ``s`` met its first surface more than ``tolerance`` behind ``s``,
  or met none (``s`` is outside the object's silhouette in that view: the ray went on to the table or
  the background), or ``s`` is below the support plane (objects rest on a table at their lowest
  point). Surface that no camera saw through (behind what they saw) is not contradicted: partial
  views leave the back open, and the fit may close it. This is the free space of the paper's
  probabilistic map (log-odds along each ray), read off each camera's range image;
* without origins (a laser or in-hand scan, all around): when ``s`` is more than ``tolerance``
  outside the convex hull of the object's points (a fit may not leave the object), or (weighted
  less) farther than ``tolerance`` from every point.

What a camera saw along the ray through ``s`` is read off its own points: their rays in a gnomonic
(pinhole) image about the mean viewing direction; the nearest range among the few rays within three
median ray spacings of the query's (none: the ray passed beside the object).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.spatial import ConvexHull, cKDTree

__all__ = ["Evidence", "hold_to_evidence", "TOLERANCE"]

#: How far surface may lie from the points that support it, or in front of what a camera saw, m.
TOLERANCE = 0.006
#: How far below the lowest point (the table) surface may reach, m: the noise, no more (with the
#: tolerance above, a fit's unseen bottom sagged 4-7 mm through the table, and grasps with it).
_TABLE_TOLERANCE = 0.002
#: Share of a fit's surface (by area) that may be contradicted before it is refitted.
MAX_CONTRADICTED = 0.04
#: Share that may lie farther than the tolerance from every point of a full scan (a closed fit over
#: an open container leaves its lid unsupported, and that is fine).
MAX_UNSUPPORTED = 0.30
#: Weight of surface farther than the tolerance from every point inside the hull of a full scan,
#: against surface outside the hull (1): a closed fit over an open container leaves its lid there.
_UNSUPPORTED_WEIGHT = 0.25


@dataclass(frozen=True)
class _View:
    origin: np.ndarray  # (3,)
    axes: np.ndarray  # (3, 3) rows u, v, w (w: the mean viewing direction)
    tree: cKDTree  # over the points' image-plane coordinates
    ranges: np.ndarray  # (M,) each point's range
    reach: float  # image-plane radius within which a point's ray stands for a query's

    def project(self, s: np.ndarray):
        d = s - self.origin
        c = d @ self.axes.T
        return c[:, :2] / np.maximum(c[:, 2:3], 1e-9), np.linalg.norm(d, axis=1)

    def sees_through(self, s: np.ndarray, tolerance: float) -> np.ndarray:
        """(N,) bool: this camera's ray through each point met nothing within ``tolerance`` of it
        (or nothing at all: the point is outside the silhouette)."""
        xy, rng = self.project(s)
        _, idx = self.tree.query(xy, k=_RAYS, distance_upper_bound=self.reach)
        padded = np.append(self.ranges, np.inf)
        return rng < padded[idx].min(axis=1) - tolerance


#: Nearest rays of a view read for a query, and their reach in median ray spacings: the range a
#: camera saw along a query's ray is the nearest among them (none within reach: the background).
_RAYS, _REACH = 6, 3.0


def _view(points: np.ndarray, origin: np.ndarray) -> _View:
    d = points - origin
    w = d.sum(axis=0)
    w /= np.linalg.norm(w)
    u = np.cross(w, [0.0, 0.0, 1.0] if abs(w[2]) < 0.9 else [1.0, 0.0, 0.0])
    u /= np.linalg.norm(u)
    axes = np.array([u, np.cross(w, u), w])
    c = d @ axes.T
    xy = c[:, :2] / c[:, 2:3]
    tree = cKDTree(xy)
    spacing = float(np.median(tree.query(xy, k=2)[0][:, 1]))
    return _View(origin, axes, tree, np.linalg.norm(d, axis=1), _REACH * max(spacing, 1e-9))


#: Points the hull of a full scan is built from.
_HULL_POINTS = 1500


class Evidence:
    """What the cloud says about where surface may be (module docstring).

    Args:
        points: (N, 3) the whole object's points, metres.
        origins: (N, 3) each point's sensor position, or None (a scan from all around).
        tolerance: metres.
        support_z: height of the table the object rests on (default: the lowest point; a sparse
            view's lowest row of pixels can sit a few millimetres above the table, so pass the
            table's height when a depth image shows it).
    """

    def __init__(
        self,
        points: np.ndarray,
        origins: np.ndarray | None = None,
        tolerance: float = TOLERANCE,
        support_z: float | None = None,
    ):
        self.points = np.asarray(points, dtype=np.float64)
        self.tolerance = float(tolerance)
        self.tree = cKDTree(self.points)
        if support_z is None:
            support_z = float(self.points[:, 2].min())
        self.support_z = float(support_z)
        self.views: list[_View] = []
        self.hull_eq = None
        if origins is not None:
            keys, inverse = np.unique(np.round(np.asarray(origins), 6), axis=0, return_inverse=True)
            for k in range(len(keys)):
                own = self.points[inverse.ravel() == k]
                if len(own) >= 30:
                    self.views.append(_view(own, keys[k]))
        if not self.views:
            try:
                # the hull of at most 1,500 of the points: within a millimetre of the whole cloud's,
                # with a fraction of its facets (each query is tested against every facet)
                pick = np.random.default_rng(0).permutation(len(self.points))[:_HULL_POINTS]
                self.hull_eq = ConvexHull(self.points[pick]).equations
            except Exception:  # flat or degenerate cloud: no hull test
                self.hull_eq = None

    def violation(self, s: np.ndarray) -> np.ndarray:
        """(N,) metres: how far surface at each point ``s`` (N, 3) is from being allowed (0: allowed)."""
        hard, unsupported = self._violations(s)
        return hard + _UNSUPPORTED_WEIGHT * unsupported

    def _violations(self, s: np.ndarray):
        """(N,) metres each: contradicted (seen through, under the table, outside a full scan's hull)
        and, for a full scan, merely unsupported (farther than the tolerance from every point)."""
        near = self.tree.query(s)[0]
        excess = np.maximum(near - self.tolerance, 0.0)
        if self.views:
            seen = np.zeros(len(s), dtype=bool)
            for view in self.views:
                seen |= view.sees_through(s, self.tolerance)
            below = np.maximum(self.support_z - _TABLE_TOLERANCE - s[:, 2], 0.0)
            return np.where(seen, excess, 0.0) + below, np.zeros(len(s))
        if self.hull_eq is None:
            return np.zeros(len(s)), excess
        out = (s @ self.hull_eq[:, :3].T + self.hull_eq[:, 3]).max(axis=1)
        return np.maximum(out - self.tolerance, 0.0), excess

    def contradicted(self, sq, n_eta: int = 16, n_omega: int = 32) -> float:
        """Share of the surface of ``sq`` (by area) the data contradict (the hard violations)."""
        return self.shares(sq, n_eta, n_omega)[0]

    def shares(self, sq, n_eta: int = 16, n_omega: int = 32) -> tuple[float, float]:
        """Shares of the surface of ``sq`` (by area) contradicted and (full scans) unsupported."""
        s, area = _surface(sq, n_eta, n_omega)
        hard, soft = self._violations(s)
        total = max(float(area.sum()), 1e-18)
        return float(np.sum(area * (hard > 0.0)) / total), float(np.sum(area * (soft > 0.0)) / total)

    def holds(self, sq) -> bool:
        """Whether ``sq`` needs no refit: at most :data:`MAX_CONTRADICTED` of it contradicted and at
        most :data:`MAX_UNSUPPORTED` unsupported."""
        hard, soft = self.shares(sq)
        return hard <= MAX_CONTRADICTED and soft <= MAX_UNSUPPORTED

    def _badness(self, sq) -> float:
        hard, soft = self.shares(sq)
        return max(hard / MAX_CONTRADICTED, soft / MAX_UNSUPPORTED)


def _surface(sq, n_eta: int, n_omega: int):
    """Vertices (V, 3) of the arc-length mesh of ``sq`` and each one's share of the area (V,)."""
    verts, faces = sq.mesh(n_eta, n_omega)
    return verts, _vertex_areas(verts, faces)


def _angles(sq, n_eta: int, n_omega: int):
    """The (eta, omega) parameters (V,) of the vertices of ``sq.mesh(n_eta, n_omega)``."""
    a1, a2, a3 = sq.scale
    e1, e2 = sq.shape
    eta = sq._arc_length_angles(n_eta, -np.pi / 2, np.pi / 2, e1, 0.5 * (a1 + a2), a3)
    omega = sq._arc_length_angles(n_omega + 1, -np.pi, np.pi, e2, a1, a2)[:-1]
    ee, oo = np.meshgrid(eta, omega, indexing="ij")
    return ee.ravel(), oo.ravel()


def _vertex_areas(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    tri = verts[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    per_vertex = np.zeros(len(verts))
    for k in range(3):
        np.add.at(per_vertex, faces[:, k], area / 3.0)
    return per_vertex


#: Most data points the refit's point term uses.
_DATA_POINTS = 400
#: Scale of the robust (soft L1) loss on the point term, m: the fit's noise.
_DATA_SCALE = 0.003
#: Weight of the refit's size term (the sum of the semi-axes, m). Under the robust loss it pulls with
#: 25 x 3 mm of cost per metre of semi-axes: little against a face of points (400 of them resist a
#: shift of a millimetre with their residuals), and all there is on a side no camera saw, where a fit
#: otherwise grows to whatever the evidence allows (a visible arc read as part of a fat section, an
#: unseen bottom down to the table). Measured on one-view clouds of real meshes: 1 left most such
#: fits 15-30 mm too deep, 50 began to flatten round objects behind their visible half.
_SIZE_WEIGHT = 25.0
#: A refit that does not hold must bring the worse share down to this fraction of the fit's.
_MIN_GAIN = 0.75
#: Mesh of the refit's surface term (rows in latitude, longitude).
_MESH = (12, 24)
#: Most steps of one refit (each a finite-difference Jacobian, 11 or 15 evaluations).
_MAX_EVALUATIONS = 40
#: Shape exponents the refit may use: no pinched (> 1) shapes where the data contradicted a fit.
_SHAPE_BOUNDS = (0.1, 1.0)


def hold_to_evidence(sq, part_points: np.ndarray, evidence: Evidence, rng: np.random.Generator):
    """The superquadric of a part held to the evidence: ``sq`` itself when the data contradict at
    most :data:`MAX_CONTRADICTED` of its surface (and, for a full scan, leave at most
    :data:`MAX_UNSUPPORTED` of it unsupported), else a refit.

    With views the refit always runs: a one-sided fit's unseen back is arbitrary. Refits, the best
    by cost kept: from ``sq``; from the table-aligned box of the points (with views, or when the
    first does not hold); with the taper freed, where neither holds (a pyramid, a flaring bowl).

    The refit's residuals (``scipy.optimize.least_squares``, soft-L1 at 3 mm): each of up to
    :data:`_DATA_POINTS` part points' radial distance to the surface; each vertex of a 12 x 24 mesh
    of the surface, its :meth:`Evidence.violation` weighted by the square root of its share of the
    area (the term grows with the contradicted area, not with the mesh); and the size term
    (:data:`_SIZE_WEIGHT`). Shape exponents are bounded to (0.1, 1): a diamond or pinched section
    only ever came out of data that also fit a box. The refit replaces ``sq`` when the data
    contradict it less (with views) or when it holds or takes a quarter off the worse of the two
    shares (a full scan: not a reshuffle of a fit no superquadric could make hold).
    """
    from scipy.optimize import least_squares
    from scipy.spatial.transform import Rotation

    if evidence.holds(sq) and not evidence.views:
        return sq
    before = evidence._badness(sq)
    pts = part_points
    if len(pts) > _DATA_POINTS:
        pts = pts[rng.choice(len(pts), _DATA_POINTS, replace=False)]

    def refit(base, taper: bool):
        """The refit from ``base``; ``taper`` frees the taper (always free on a tapered or bent base,
        whose bend is refitted too)."""
        deformed = base.is_deformed
        taper = taper or deformed

        def build(x):
            kw = dict(
                scale=np.exp(x[0:3]),
                shape=x[3:5],
                rotation=Rotation.from_rotvec(x[5:8]).as_matrix() @ base.rotation,
                translation=x[8:11],
            )
            if taper:
                kw["taper"] = x[11:13]
            if deformed:
                kw["bend"] = x[13:15]
            return replace(base, **kw)

        # the surface at the base's mesh parameters, each vertex weighted by its share of the base's
        # area: a smooth function of x (the mesh's own arc-length angles are not, and cost 4x)
        eta, omega = _angles(base, *_MESH)
        weight = np.sqrt(_surface(base, *_MESH)[1])
        weight /= np.sqrt(np.mean(weight**2))

        def residuals(x):
            try:
                s = build(x)
            except Exception:  # a step out of the superquadric's domain
                return np.full(len(pts) + len(eta) + 1, 1.0)
            v = evidence.violation(s.surface_points(eta, omega)) * weight
            return np.concatenate([s.radial_distance(pts), v, [_SIZE_WEIGHT * float(np.sum(s.scale))]])

        x0 = [*np.log(base.scale), *np.clip(base.shape, *_SHAPE_BOUNDS), 0.0, 0.0, 0.0, *base.translation]
        lo = [-np.inf] * 3 + [_SHAPE_BOUNDS[0]] * 2 + [-np.inf] * 6
        hi = [np.inf] * 3 + [_SHAPE_BOUNDS[1]] * 2 + [np.inf] * 6
        if taper:
            x0 += list(np.clip(base.taper, -0.99, 0.99))
            lo, hi = lo + [-1.0, -1.0], hi + [1.0, 1.0]
        if deformed:
            x0 += list(base.bend)
            lo, hi = lo + [-np.inf, -np.inf], hi + [np.inf, np.inf]
        res = least_squares(
            residuals,
            np.asarray(x0, dtype=float),
            bounds=(lo, hi),
            loss="soft_l1",
            f_scale=_DATA_SCALE,
            max_nfev=_MAX_EVALUATIONS,
            ftol=1e-4,
            xtol=1e-4,
        )
        return build(res.x), res.cost

    best, best_cost = refit(sq, taper=False)
    # from the tight, table-aligned box too: when the fit's own refit does not hold, and with views,
    # whose unseen back the fit's refit may reach far into (the box's then costs less)
    if evidence.views or not evidence.holds(best):
        cand, cost = refit(_aligned_box(part_points), taper=False)
        if cost < best_cost:
            best, best_cost = cand, cost
    # and where no plain superquadric holds, a tapered one (a pyramid, a bowl's flaring wall)
    if not evidence.holds(best) and not best.is_deformed:
        cand, _ = refit(best, taper=True)
        if evidence._badness(cand) < evidence._badness(best):
            best = cand
    # a refit that holds, or at least takes a quarter off the worst of the two shares; not a
    # reshuffle of a fit no superquadric could make hold (a patch of a face is a slab either way)
    after = evidence._badness(best)
    if evidence.views:  # the cameras' evidence is hard: any refit the data contradict less
        return best if after < before else sq
    return best if after <= max(1.0, _MIN_GAIN * before) else sq


def _aligned_box(points: np.ndarray):
    """A box over ``points`` with z up and the smallest-area rectangle of their footprint (a start)."""
    from planner.perception.superquadric import Superquadric

    xy = points[:, :2] - points[:, :2].mean(axis=0)
    best = None
    for a in np.deg2rad(np.arange(0.0, 90.0, 5.0)):
        r = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        q = xy @ r
        ext = q.max(axis=0) - q.min(axis=0)
        if best is None or ext.prod() < best[0]:
            best = (ext.prod(), a, q.min(axis=0), q.max(axis=0))
    _, a, qlo, qhi = best
    r2 = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    rot = np.eye(3)
    rot[:2, :2] = r2
    mid = np.zeros(3)
    mid[:2] = points[:, :2].mean(axis=0) + r2 @ (0.5 * (qlo + qhi))
    zlo, zhi = points[:, 2].min(), points[:, 2].max()
    mid[2] = 0.5 * (zlo + zhi)
    half = np.maximum([0.5 * (qhi - qlo)[0], 0.5 * (qhi - qlo)[1], 0.5 * (zhi - zlo)], 0.002)
    return Superquadric(scale=half, shape=[0.3, 0.3], rotation=rot, translation=mid)
