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
  views leave the back open, and the fit may close it (a size term keeps it from growing into the
  unseen side for nothing). This is the free space of the paper's probabilistic map (the cells each
  ray crossed before its reading), read off each camera's own points;
* without origins (a laser or in-hand scan, all around): when ``s`` is more than ``tolerance``
  outside the convex hull of the object's points (a fit may not leave the object); surface farther
  than ``tolerance`` from every point is *unsupported*, allowed up to :data:`MAX_UNSUPPORTED` of a
  fit and weighted less in a refit.

What a camera saw along the ray through ``s`` is read off its own points: a range image of their rays
in a gnomonic (pinhole) image about the mean viewing direction, cells one median ray spacing wide,
each holding the nearest range among the rays in it and its 8 neighbours (else within three cells;
else none: the ray passed beside the object).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy import ndimage
from scipy.spatial import ConvexHull, cKDTree

from planner.perception._deformed import _residual as _deformed_residual
from planner.perception._deformed import _State
from planner.perception.superquadric import Superquadric

__all__ = ["Evidence", "hold_to_evidence", "TOLERANCE"]

#: How far surface may lie from the points that support it, or in front of what a camera saw, m.
TOLERANCE = 0.006
#: How far below the table (``support_z``) surface may reach, m: the noise, no more (with the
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
    """What one camera saw, as a range image about its mean viewing direction."""

    origin: np.ndarray  # (3,)
    axes: np.ndarray  # (3, 3) rows u, v, w (w: the mean viewing direction)
    corner: np.ndarray  # (2,) image-plane coordinates of cell (0, 0)'s corner
    cell: float  # image-plane size of a cell: the median spacing of the rays
    ranges: np.ndarray  # (H, W) the range a ray through each cell met first (inf: none within reach)

    def project(self, s: np.ndarray):
        d = s - self.origin
        c = d @ self.axes.T
        return c[:, :2] / np.maximum(c[:, 2:3], 1e-9), np.linalg.norm(d, axis=1)

    def sees_through(self, s: np.ndarray, tolerance: float) -> np.ndarray:
        """(N,) bool: this camera's ray through each point met nothing within ``tolerance`` of it
        (or nothing at all: the point is outside the silhouette)."""
        xy, rng = self.project(s)
        h, w = self.ranges.shape
        # clipped before the cast: an optimiser's trial surface can lie far beyond int64's range
        f = np.clip(np.nan_to_num((xy - self.corner) / self.cell, nan=-1.0), -1.0, max(h, w))
        ij = np.floor(f).astype(np.int64)
        inside = (ij[:, 0] >= 0) & (ij[:, 0] < h) & (ij[:, 1] >= 0) & (ij[:, 1] < w)
        met = np.full(len(s), np.inf)
        met[inside] = self.ranges[ij[inside, 0], ij[inside, 1]]
        return rng < met - tolerance


#: The range a camera saw along a query's ray: the nearest of its points' rays in the query's cell and
#: the 8 around it (cells of one median ray spacing), else within :data:`_REACH` spacings (a gap in
#: the image), else none (the ray passed beside the object: the background).
_REACH = 3
#: Most cells of a view's range image along a side (a cloud with far outliers gets coarser cells).
_MAX_CELLS = 1024


def _view(points: np.ndarray, origin: np.ndarray) -> _View:
    d = points - origin
    w = d.sum(axis=0)
    w /= np.linalg.norm(w)
    u = np.cross(w, [0.0, 0.0, 1.0] if abs(w[2]) < 0.9 else [1.0, 0.0, 0.0])
    u /= np.linalg.norm(u)
    axes = np.array([u, np.cross(w, u), w])
    c = d @ axes.T
    xy = c[:, :2] / c[:, 2:3]
    spacing = float(np.median(cKDTree(xy).query(xy, k=2)[0][:, 1]))
    extent = float(np.max(xy.max(axis=0) - xy.min(axis=0)))
    cell = max(spacing, extent / (_MAX_CELLS - 2 * _REACH - 2), 1e-9)
    corner = xy.min(axis=0) - (_REACH + 1) * cell
    ij = np.floor((xy - corner) / cell).astype(np.int64)
    image = np.full(tuple(ij.max(axis=0) + _REACH + 2), np.inf)
    np.minimum.at(image, (ij[:, 0], ij[:, 1]), np.linalg.norm(d, axis=1))
    near = ndimage.minimum_filter(image, size=3, mode="constant", cval=np.inf)
    di, dj = np.mgrid[-_REACH : _REACH + 1, -_REACH : _REACH + 1]
    disk = di**2 + dj**2 <= _REACH**2
    far = ndimage.minimum_filter(image, footprint=disk, mode="constant", cval=np.inf)
    return _View(origin, axes, corner, cell, np.where(np.isfinite(near), near, far))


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
                self.hull_eq = ConvexHull(self.points).equations
                self._hull_t = np.ascontiguousarray(self.hull_eq.T)
            except Exception:  # flat or degenerate cloud: no hull test
                self.hull_eq = None

    def violation(self, s: np.ndarray, own: cKDTree | None = None) -> np.ndarray:
        """(N,) metres: how far surface at each point ``s`` (N, 3) is from being allowed (0: allowed).
        ``own``: a tree of one part's points, which alone then support a full scan's surface (a part's
        refit is not to envelop the other parts' points to be "supported")."""
        return self.violation_gradient(s, own)[0]

    def violation_gradient(self, s: np.ndarray, own: cKDTree | None = None):
        """:meth:`violation` (N,) and its gradient with respect to ``s`` (N, 3) (the nearest point,
        the camera's verdict and the hull's facet held fixed: piecewise, as the violation is)."""
        (hard, g_hard), (soft, g_soft) = self._violations(s, own, gradient=True)
        return hard + _UNSUPPORTED_WEIGHT * soft, g_hard + _UNSUPPORTED_WEIGHT * g_soft

    def _violations(self, s: np.ndarray, own: cKDTree | None = None, gradient: bool = False):
        """(N,) metres each: contradicted (seen through, under the table, outside a full scan's hull)
        and, for a full scan, merely unsupported (farther than the tolerance from every point, or
        from every point of ``own``); with ``gradient``, each as (value, d value / d s (N, 3))."""
        zeros = np.zeros(len(s))

        def distance_term(tree, points, at=None):
            """Excess over the tolerance of the distance to the nearest point (of ``at``'s rows only,
            0 elsewhere: a camera's verdict leaves most surface out of the question)."""
            q = s if at is None else s[at]
            near, idx = tree.query(q)
            excess_at = np.maximum(near - self.tolerance, 0.0)
            excess = excess_at if at is None else np.zeros(len(s))
            if at is not None:
                excess[at] = excess_at
            if not gradient:
                return excess, None
            d = q - points[np.minimum(idx, len(points) - 1)]
            g_at = np.where((excess_at > 0.0)[:, None], d / np.maximum(near, 1e-12)[:, None], 0.0)
            if at is None:
                return excess, g_at
            g = np.zeros_like(s)
            g[at] = g_at
            return excess, g

        def out(value, grad):
            return (value, grad) if gradient else value

        if self.views:
            seen = np.zeros(len(s), dtype=bool)
            for view in self.views:
                seen |= view.sees_through(s, self.tolerance)
            hard, g = distance_term(self.tree, self.points, np.flatnonzero(seen))
            below = np.maximum(self.support_z - _TABLE_TOLERANCE - s[:, 2], 0.0)
            hard = hard + below
            if gradient:
                g[:, 2] -= below > 0.0
            return out(hard, g), out(zeros, np.zeros_like(s) if gradient else None)
        excess, g_excess = (
            distance_term(self.tree, self.points) if own is None else distance_term(own, own.data)
        )
        if self.hull_eq is None:
            return out(zeros, np.zeros_like(s) if gradient else None), out(excess, g_excess)
        # one homogeneous product: ``s @ n.T + d`` broadcast the add 13x slower than the product
        dist = np.column_stack([s, np.ones(len(s))]) @ self._hull_t
        facet = dist.argmax(axis=1)
        hard = np.maximum(dist[np.arange(len(s)), facet] - self.tolerance, 0.0)
        g = np.where((hard > 0.0)[:, None], self.hull_eq[facet, :3], 0.0) if gradient else None
        return out(hard, g), out(excess, g_excess)

    def contradicted(self, sq, n_eta: int = 12, n_omega: int = 24) -> float:
        """Share of the surface of ``sq`` (by area) the data contradict (the hard violations)."""
        return self.shares(sq, n_eta, n_omega)[0]

    def shares(self, sq, n_eta: int = 12, n_omega: int = 24) -> tuple[float, float]:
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


#: Weight of the refit's surface term against its point term. What a camera saw through, the table
#: and the outside of a full scan's hull are hard evidence; at 1 the points of one view pulled a lying
#: flute's section 6 mm through the table, and every grasp with it. Chosen on ``bench_support``: with
#: views (``--sensors depth1,depth2 --against truth``) 1, 3, 10 and 30 held 0.853 / 0.915,
#: 0.884 / 0.954, 0.930 / 0.961 and 0.830 / 0.891 of the one- and two-view clouds; full scans
#: (laser, in-hand, against the points) 1, 3 and 10 held 0.938 / 0.954, 0.954 / 0.961 and
#: 0.954 / 0.977.
_VIOLATION_WEIGHT = 10.0
#: Most data points the refit's point term uses.
_DATA_POINTS = 400
#: Scale of the robust (soft L1) loss on the point term, m: the fit's noise.
_DATA_SCALE = 0.003
#: Weight of the refit's size term (the sum of the semi-axes, m; with views only). Under the robust
#: loss it pulls with 8 x 3 mm of cost per metre of semi-axes: all there is on a side no camera saw,
#: where a fit otherwise grows to whatever the evidence allows (a visible arc read as part of a fat
#: section, an unseen bottom down to the table), and enough to shrink a one-view sphere, whose visible
#: half a boxier, smaller superquadric also fits, when too strong. Chosen on two benchmarks, one view
#: (``bench_support --against truth`` as first seeded, ``bench_grasp --sensor depth``): 25 held 0.907 of
#: the clouds and lifted 0.600 (starts then compared with the size term); 8 held 0.899 and lifted
#: 0.705; 3 lifted 0.695.
_SIZE_WEIGHT = 8.0
#: A refit that does not hold must bring the worse share down to this fraction of the fit's.
_MIN_GAIN = 0.75
#: Mesh of the refit's surface term (rows in latitude, longitude).
_MESH = (12, 24)
#: Most evaluations of one refit (a plain or tapered superquadric's Jacobian is analytic).
_MAX_EVALUATIONS = 40
#: The same for a bent one: its Jacobian is by finite differences, 15 evaluations a step.
_MAX_BENT_EVALUATIONS = 15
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
    area (the term grows with the contradicted area, not with the mesh) and by
    :data:`_VIOLATION_WEIGHT`; and, with views, the size
    term (:data:`_SIZE_WEIGHT`). Shape exponents are bounded to (0.1, 1): a diamond or pinched section
    only ever came out of data that also fit a box. The refit replaces ``sq`` when the data
    contradict it less (with views) or when it holds or takes a quarter off the worse of the two
    shares (a full scan: not a reshuffle of a fit no superquadric could make hold).
    """
    if evidence.holds(sq) and not evidence.views:
        return sq
    before = evidence._badness(sq)
    pts = part_points
    if len(pts) > _DATA_POINTS:
        pts = pts[rng.choice(len(pts), _DATA_POINTS, replace=False)]
    # the size term only where sides went unseen: over a full scan it shrank sparse but seen regions
    # (an in-hand mug's body 18 mm shorter, its open rim's lid the less unsupported)
    size_weight = _SIZE_WEIGHT if evidence.views else 0.0
    own = None if evidence.views else cKDTree(part_points)

    def refit(base, taper: bool):
        return _Refit(base, taper, pts, evidence, own, size_weight).run()

    best, best_cost = refit(sq, taper=False)
    # from the tight, table-aligned box too: when the fit's own refit does not hold, and with views,
    # whose unseen back the fit's refit may reach far into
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


class _Refit:
    """One refit of :func:`hold_to_evidence` from ``base``: ``taper`` frees the taper (always free on a
    tapered base); a bent base's bend is refitted too. Parameters x: log semi-axes (3), shape (2), a
    rotation vector applied before the base's rotation (3), centre (3), then the taper (2) and the
    bend (2) where free."""

    def __init__(self, base, taper: bool, pts, evidence: Evidence, own, size_weight: float) -> None:
        self.base, self.pts, self.evidence, self.own, self.size_weight = base, pts, evidence, own, size_weight
        self.bent = abs(float(base.bend[0])) >= 1e-9
        self.taper = taper or bool(np.any(np.asarray(base.taper) != 0))
        # analytic Jacobians for a plain, a tapered or a bent superquadric; one both tapered and bent
        # (no fit makes one) by finite differences
        self.analytic = not (self.taper and self.bent)
        # the surface at the base's mesh parameters, each vertex weighted by its share of the base's
        # area: a smooth function of x (the mesh's own arc-length angles are not, and cost 4x)
        self.eta, self.omega = _angles(base, *_MESH)
        weight = np.sqrt(_surface(base, *_MESH)[1])
        self.weight = weight / np.sqrt(np.mean(weight**2))
        self.log_cos_eta = np.log(np.maximum(np.abs(np.cos(self.eta)), 1e-12))
        self.log_sin_eta = np.log(np.maximum(np.abs(np.sin(self.eta)), 1e-12))
        self.log_cos_omega = np.log(np.maximum(np.abs(np.cos(self.omega)), 1e-12))
        self.log_sin_omega = np.log(np.maximum(np.abs(np.sin(self.omega)), 1e-12))

    def build(self, x):
        """The superquadric of parameters x (unchecked: the bounds keep it valid)."""
        from scipy.spatial.transform import Rotation

        base = self.base
        i = 13 if self.taper else 11
        return Superquadric._unchecked(
            np.exp(x[0:3]),
            x[3:5],
            Rotation.from_rotvec(x[5:8]).as_matrix() @ base.rotation,
            x[8:11],
            x[11:13] if self.taper else base.taper,
            x[i : i + 2] if self.bent else base.bend,
        )

    def residuals(self, x):
        # a trial step far off (a semi-axis e^40) overflows to inf: least_squares then shrinks its trust
        # region and tries again, which is all an overflow needs (not a warning to the user)
        with np.errstate(over="ignore", invalid="ignore"):
            return self._residuals(x)

    def _residuals(self, x):
        s = self.build(x)
        v = self.evidence.violation(s.surface_points(self.eta, self.omega), self.own)
        v = v * self.weight * _VIOLATION_WEIGHT
        return np.concatenate([s.radial_distance(self.pts), v, [self.size_weight * float(np.sum(s.scale))]])

    def jacobian(self, x):
        """Analytic, for a plain, tapered or bent superquadric (rows: the points' radial distances by
        ``_deformed``'s Jacobian, the vertices' violations through their gradient, the size)."""
        if self.bent:
            return self._bent_jacobian(x)
        s = self.build(x)
        rot, scale = s.rotation, s.scale
        st = _State(scale, s.shape, rot, s.translation, s.taper)
        _, jd, _ = _deformed_residual(self.pts, st, "taper")
        jd[:, 0:3] *= scale  # log scale
        jd[:, 5:8] = jd[:, 5:8] @ rot.T  # the local rotation vector -> the global one of x
        kx, ky = s.taper
        c = s._canonical_surface(self.eta, self.omega)
        sz = c[:, 2] / scale[2]  # spow(sin eta, e1): the taper's factor, free of a3
        fx, fy = 1.0 + kx * sz, 1.0 + ky * sz
        ct = np.column_stack([c[:, 0] * fx, c[:, 1] * fy, c[:, 2]])  # tapered
        y = ct @ rot.T
        _, g = self.evidence.violation_gradient(y + s.translation, self.own)
        g *= (self.weight * _VIOLATION_WEIGHT)[:, None]
        gr = g @ rot  # the gradient in the superquadric's axes
        jv = np.empty((len(self.eta), 13))
        jv[:, 0:3] = gr * ct  # d / d log a: each axis scales its own coordinate (a3's: z only)
        jv[:, 3] = (
            gr[:, 0] * (ct[:, 0] * self.log_cos_eta + c[:, 0] * kx * sz * self.log_sin_eta)
            + gr[:, 1] * (ct[:, 1] * self.log_cos_eta + c[:, 1] * ky * sz * self.log_sin_eta)
            + gr[:, 2] * ct[:, 2] * self.log_sin_eta
        )
        jv[:, 4] = gr[:, 0] * ct[:, 0] * self.log_cos_omega + gr[:, 1] * ct[:, 1] * self.log_sin_omega
        jv[:, 5:8] = np.cross(y, g)
        jv[:, 8:11] = g
        jv[:, 11] = gr[:, 0] * c[:, 0] * sz
        jv[:, 12] = gr[:, 1] * c[:, 1] * sz
        js = np.zeros((1, 13))
        js[0, 0:3] = self.size_weight * scale
        n = len(x)
        return np.vstack([jd[:, :n], jv[:, :n], js[:, :n]])

    def _bent_jacobian(self, x):
        """:meth:`jacobian` of a bent superquadric (no taper). The surface: canonical points c, in the
        bending plane's axes l = (r, s, z), bent to r_b = r cos t + (1 - cos t) / k, z_b = sin t / k
        - r sin t with t = k z, then posed; the violations' gradient is carried back through it."""
        s = self.build(x)
        rot, scale = s.rotation, s.scale
        k, _ = s.bend
        _, jd, _ = _deformed_residual(self.pts, _State(scale, s.shape, rot, s.translation, s.bend), "bend")
        jd[:, 0:3] *= scale  # log scale
        jd[:, 5:8] = jd[:, 5:8] @ rot.T  # the local rotation vector -> the global one of x
        c = s._canonical_surface(self.eta, self.omega)
        basis = s._bend_basis()  # rows u, v, z
        lc = c @ basis.T
        r, z = lc[:, 0], lc[:, 2]
        t = k * z
        cos_t, sin_t = np.cos(t), np.sin(t)
        one_kr = 1.0 - k * r
        lb = np.column_stack([r * cos_t + 2.0 * np.sin(0.5 * t) ** 2 / k, lc[:, 1], sin_t / k - r * sin_t])
        y = (lb @ basis) @ rot.T
        _, g = self.evidence.violation_gradient(y + s.translation, self.own)
        g *= (self.weight * _VIOLATION_WEIGHT)[:, None]
        gb = (g @ rot) @ basis.T  # the gradient in the bent plane's axes (r_b, s, z_b)
        # ... and through the bend, in the unbent ones (r, s, z), then in the canonical axes
        gl = np.column_stack(
            [gb[:, 0] * cos_t - gb[:, 2] * sin_t, gb[:, 1], (gb[:, 0] * sin_t + gb[:, 2] * cos_t) * one_kr]
        )
        gc = gl @ basis
        jv = np.empty((len(self.eta), 13))
        jv[:, 0:3] = gc * c  # d / d log a
        jv[:, 3] = (gc[:, 0] * c[:, 0] + gc[:, 1] * c[:, 1]) * self.log_cos_eta + gc[:, 2] * c[
            :, 2
        ] * self.log_sin_eta
        jv[:, 4] = gc[:, 0] * c[:, 0] * self.log_cos_omega + gc[:, 1] * c[:, 1] * self.log_sin_omega
        jv[:, 5:8] = np.cross(y, g)
        jv[:, 8:11] = g
        # d / dk: t's share (z^2 times smooth functions of t, by series near t = 0) and r's
        small = np.abs(t) < 1e-4
        safe = np.where(small, 1.0, t)
        f = np.where(small, 0.5 - t * t / 8.0, np.sin(safe) / safe - (1.0 - np.cos(safe)) / safe**2)
        h = np.where(small, -t / 3.0, (safe * np.cos(safe) - np.sin(safe)) / safe**2)
        jv[:, 11] = gb[:, 0] * (z * z * f - r * z * sin_t) + gb[:, 2] * (z * z * h - r * z * cos_t)
        # d / d alpha: the bending plane turns about z (the basis and, through it, the unbent axes)
        ca, sa = basis[0, 0], basis[0, 1]
        d_basis = np.array([[-sa, ca, 0.0], [-ca, -sa, 0.0], [0.0, 0.0, 0.0]])
        dl = c @ d_basis.T
        dlb = np.column_stack(
            [
                cos_t * dl[:, 0] + sin_t * one_kr * dl[:, 2],
                dl[:, 1],
                -sin_t * dl[:, 0] + cos_t * one_kr * dl[:, 2],
            ]
        )
        jv[:, 12] = np.sum(gb * dlb, axis=1) + np.sum((g @ rot) * (lb @ d_basis), axis=1)
        js = np.zeros((1, 13))
        js[0, 0:3] = self.size_weight * scale
        return np.vstack([jd, jv, js])

    def run(self) -> tuple[Superquadric, float]:
        """The refitted superquadric and its cost without the size term."""
        from scipy.optimize import least_squares

        base = self.base
        x0 = [*np.log(base.scale), *np.clip(base.shape, *_SHAPE_BOUNDS), 0.0, 0.0, 0.0, *base.translation]
        lo = [-np.inf] * 3 + [_SHAPE_BOUNDS[0]] * 2 + [-np.inf] * 6
        hi = [np.inf] * 3 + [_SHAPE_BOUNDS[1]] * 2 + [np.inf] * 6
        if self.taper:
            x0 += list(np.clip(base.taper, -0.99, 0.99))
            lo, hi = lo + [-1.0, -1.0], hi + [1.0, 1.0]
        if self.bent:
            x0 += list(base.bend)
            lo, hi = lo + [-np.inf, -np.inf], hi + [np.inf, np.inf]
        res = least_squares(
            self.residuals,
            np.asarray(x0, dtype=float),
            jac=self.jacobian if self.analytic else "2-point",
            bounds=(lo, hi),
            loss="soft_l1",
            f_scale=_DATA_SCALE,
            max_nfev=_MAX_EVALUATIONS if self.analytic else _MAX_BENT_EVALUATIONS,
            ftol=1e-4,
            xtol=1e-4,
        )
        # compared across starts without the size term: it is a prior for the unseen side, not a
        # judge between fits (a one-view sphere's refit from the half-deep box of its points came
        # out a third smaller, and won on size alone)
        z = (res.fun[:-1] / _DATA_SCALE) ** 2
        return replace(self.build(res.x)), float(_DATA_SCALE**2 * np.sum(np.sqrt(1.0 + z) - 1.0))


def _aligned_box(points: np.ndarray):
    """A box over ``points`` with z up and the smallest-area rectangle of their footprint (a start)."""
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
