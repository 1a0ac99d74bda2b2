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
  unseen side for nothing; a round section's depth may grow to its seen width for free). This is
  the free space of the paper's probabilistic map (the cells each ray crossed before its reading),
  read off each camera's own points;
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

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.spatial import ConvexHull

from planner.perception._neighbours import _point_grid, knn
from planner.perception._refit_kernels import _UNSUPPORTED_WEIGHT, BEND, PLAIN, TAPER, refit_lm, violations
from planner.perception.deformation import circle_fit
from planner.perception.superquadric import Superquadric, _grid_faces, _triangle_areas, median_distance

__all__ = ["Evidence", "hold_to_evidence", "TOLERANCE"]

#: How far surface may lie from the points that support it, or in front of what a camera saw, m.
TOLERANCE = 0.006
#: Share of a fit's surface (by area) that may be contradicted before it is refitted.
MAX_CONTRADICTED = 0.04
#: Share that may lie farther than the tolerance from every point of a full scan (a closed fit over
#: an open container leaves its lid unsupported, and that is fine).
MAX_UNSUPPORTED = 0.30


@dataclass(frozen=True)
class _View:
    """What one camera saw, as a range image about its mean viewing direction."""

    origin: np.ndarray  # (3,)
    axes: np.ndarray  # (3, 3) rows u, v, w (w: the mean viewing direction)
    corner: np.ndarray  # (2,) image-plane coordinates of cell (0, 0)'s corner
    cell: float  # image-plane size of a cell: the median spacing of the rays
    ranges: np.ndarray  # (H, W) the range a ray through each cell met first (inf: none within reach)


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
    spacing = float(np.median(knn(np.column_stack([xy, np.zeros(len(xy))]), 2)[0][:, 1]))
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


def _rows(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The distinct rows of ``a`` (N, 3), sorted as ``np.unique(a, axis=0)`` sorts them, and each row's
    index among them (N,): a lexicographic sort, a tenth of ``np.unique``'s cost here (one camera: one
    comparison)."""
    if len(a) and np.all(a == a[0]):
        return a[:1].copy(), np.zeros(len(a), dtype=np.int64)
    order = np.lexsort(a.T[::-1])
    ordered = a[order]
    first = np.concatenate([[True], np.any(ordered[1:] != ordered[:-1], axis=1)])
    inverse = np.empty(len(a), dtype=np.int64)
    inverse[order] = np.cumsum(first) - 1
    return ordered[first], inverse


def _views_record(views: list[_View]) -> tuple:
    """The views stacked for ``_refit_kernels`` (:meth:`Evidence.record`)."""
    shapes = np.array([v.ranges.shape for v in views], dtype=np.int64).reshape(-1, 2)
    sizes = shapes.prod(axis=1)
    return (
        np.array([v.origin for v in views], dtype=float).reshape(-1, 3),
        np.array([v.axes for v in views], dtype=float).reshape(-1, 3, 3),
        np.array([v.corner for v in views], dtype=float).reshape(-1, 2),
        np.array([v.cell for v in views], dtype=float),
        shapes,
        np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64),
        np.concatenate([v.ranges.ravel() for v in views] + [np.empty(0)]),
    )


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
        if support_z is None:
            support_z = float(self.points[:, 2].min())
        self.support_z = float(support_z)
        self.views: list[_View] = []
        if origins is not None:
            keys, inverse = _rows(np.round(np.asarray(origins, dtype=np.float64), 6))
            for k in range(len(keys)):
                own = self.points[inverse == k]
                if len(own) >= 30:
                    self.views.append(_view(own, keys[k]))
        self._hull_record = np.empty((4, 0))
        if not self.views:
            try:
                self._hull_record = np.ascontiguousarray(ConvexHull(self.points).equations.T)
            except Exception:  # flat or degenerate cloud: no hull test
                pass
        self._views_record = _views_record(self.views)
        self._cloud = None
        # id -> (the superquadric, kept alive with its id; its shares, its mesh)
        self._shares: dict = {}
        self._meshes: dict = {}

    def record(self, own: np.ndarray | None = None) -> tuple:
        """The evidence as ``_refit_kernels`` reads it: (views: origins, axes, corners, cells, image
        shapes, offsets into the flat ranges, ranges; the cloud: points and their grid; the hull's
        (4, F) equations, (4, 0) without; the table's height; the tolerance). ``own``: one part's
        points, which then stand for the cloud (as in :meth:`violation`)."""
        if own is not None:
            cloud = (own, _point_grid(own, 2.0))
        else:
            if self._cloud is None:
                self._cloud = (self.points, _point_grid(self.points, 2.0))
            cloud = self._cloud
        return self._views_record, cloud, self._hull_record, self.support_z, self.tolerance

    def violation(self, s: np.ndarray, own: np.ndarray | None = None) -> np.ndarray:
        """(N,) metres: how far surface at each point ``s`` (N, 3) is from being allowed (0: allowed),
        as the refit weighs it (contradicted + :data:`_UNSUPPORTED_WEIGHT` unsupported). ``own``: one
        part's points (M, 3), which alone then support a full scan's surface (a part's refit is not to
        envelop the other parts' points to be "supported")."""
        hard, soft = self._violations(s, own)
        return hard + _UNSUPPORTED_WEIGHT * soft

    def _violations(self, s: np.ndarray, own: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(N,) metres each: contradicted (seen through, under the table, outside a full scan's hull)
        and, for a full scan, merely unsupported (farther than the tolerance from every point, or
        from every point of ``own``), by ``_refit_kernels.violations`` (``tests/oracles.py`` states
        them in numpy)."""
        s = np.ascontiguousarray(s, dtype=np.float64).reshape(-1, 3)
        hard, soft = np.empty(len(s)), np.empty(len(s))
        if own is not None:
            own = np.ascontiguousarray(own, dtype=np.float64)
        violations(self.record(own), s, hard, soft)
        return hard, soft

    def shares(self, sq, n_eta: int = 12, n_omega: int = 24) -> tuple[float, float]:
        """Shares of the surface of ``sq`` (by area) contradicted and (full scans) unsupported
        (remembered for the superquadrics asked about before: a refit asks about each several times)."""
        return _remembered(self._shares, sq, (n_eta, n_omega), lambda: self._measure(sq, n_eta, n_omega))

    def mesh(self, sq, n_eta: int = 12, n_omega: int = 24) -> tuple[np.ndarray, ...]:
        """:func:`_mesh` of ``sq``, remembered like :meth:`shares` (a refit's base was measured)."""
        return _remembered(self._meshes, sq, (n_eta, n_omega), lambda: _mesh(sq, n_eta, n_omega))

    def _measure(self, sq, n_eta: int, n_omega: int) -> tuple[float, float]:
        _, _, s, area = self.mesh(sq, n_eta, n_omega)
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


def _remembered(memo: dict, sq, args: tuple, compute):
    """``compute()`` for ``sq`` and ``args``, remembered in ``memo`` by the superquadric's id, which
    the entry keeps alive; an entry is used only for that very object (after a pickle round trip an
    old id may name another one)."""
    key = (id(sq), *args)
    entry = memo.get(key)
    if entry is None or entry[0] is not sq:
        entry = memo[key] = sq, compute()
    return entry[1]


def _mesh(sq, n_eta: int, n_omega: int) -> tuple[np.ndarray, ...]:
    """The arc-length mesh of ``sq`` (``sq.mesh(n_eta, n_omega)``): its vertices' parameters eta and
    omega (V,), the vertices (V, 3) and each one's share of the area (V,)."""
    eta, omega = sq._mesh_angles(n_eta, n_omega)
    verts = sq.surface_points(eta, omega)
    faces = _grid_faces(n_eta, n_omega)
    area = _triangle_areas(verts, faces)
    return (
        eta,
        omega,
        verts,
        np.bincount(faces.ravel(), weights=np.repeat(area / 3.0, 3), minlength=len(verts)),
    )


#: Weight of the refit's surface term against its point term: what a camera saw through, the table
#: and the outside of a full scan's hull are hard evidence (at 1 the points of one view pulled a lying
#: flute's section 6 mm through the table). Chosen on ``bench_support`` (BENCHMARKS.md).
_VIOLATION_WEIGHT = 10.0
#: Most data points the refit's point term uses.
_DATA_POINTS = 400
#: Scale of the robust (soft L1) loss on the point term, m: the fit's noise.
_DATA_SCALE = 0.003
#: Weight of the refit's size term (the sum of the semi-axes, m; with views only): all there is on a
#: side no camera saw, where a fit otherwise grows to whatever the evidence allows; too strong, it
#: shrinks a one-view sphere. Chosen on ``bench_support`` and ``bench_grasp`` (BENCHMARKS.md).
_SIZE_WEIGHT = 8.0
#: A base whose section exponent (eps2) is at least this is refitted with a round section's size term
#: (``_refit_kernels._size_term``): its depth along the view, which no camera saw, may grow to its seen
#: width for free. With the sum of the semi-axes alone, the real meshes from one depth view lifted
#: 0.876 / 0.857 against 0.914 / 0.895 (``bench_grasp --sensor depth``, BENCHMARKS.md).
_ROUND_SECTION = 0.7
#: A refit that does not hold must bring the worse share down to this fraction of the fit's.
_MIN_GAIN = 0.75
#: Mesh of the refit's surface term (rows in latitude, longitude).
_MESH = (12, 24)
#: Most evaluations of one refit (each with its analytic Jacobian).
_MAX_EVALUATIONS = 40
#: A refit stops when a step takes less than this share off its cost.
_TOLERANCE = 1e-4
#: Shape exponents the refit may use: no pinched (> 1) shapes where the data contradicted a fit.
_SHAPE_BOUNDS = (0.1, 1.0)
#: A refit from another start (the taper freed, the arc's tube) replaces the best one only while it
#: explains the points about as well: its median Euclidean distance to them at most this multiple of
#: the best one's plus this much, m. A refit's cost can settle far from the points: its radial
#: residual undercounts the distance to a taper at its limit (one view of an eyeglasses front: radial
#: median 14 mm, Euclidean 33), and its soft-L1 point term trades points for evidence (a one-view pan:
#: a flat taper 15 mm off its points, which nothing contradicts). Over the real meshes and the built-in
#: objects (laser, in-hand, one and two views, seeds 0 and 1: 98 tapered refits taken) the rule turns
#: down four such tapers (2.5-15x the plain refit's distance) and no other.
_EXPLAINS = (1.5, 0.001)


def hold_to_evidence(sq, part_points: np.ndarray, evidence: Evidence, rng: np.random.Generator):
    """The superquadric of a part held to the evidence: ``sq`` itself when the data contradict at
    most :data:`MAX_CONTRADICTED` of its surface (and, for a full scan, leave at most
    :data:`MAX_UNSUPPORTED` of it unsupported), else a refit.

    With views the refit always runs: a one-sided fit's unseen back is arbitrary. Refits, the best
    by cost kept: from ``sq``; from the table-aligned box of the points (with views, or when the
    first does not hold); with views, from the upright round cylinder whose circle the points'
    footprint follows (:func:`_upright_round`), kept also where it costs at most :data:`_ROUND_COST`
    times as much and the data contradict it less; from a bent tube along the arc the points follow
    (:func:`_arc_tube`), where none holds; with the taper freed, where none holds (a pyramid, a
    flaring bowl).

    The refit's residuals (a compiled Levenberg-Marquardt under the soft-L1 loss at 3 mm,
    ``_refit_kernels``): each of up to
    :data:`_DATA_POINTS` part points' radial distance to the surface; each vertex of a 12 x 24 mesh
    of the surface, its :meth:`Evidence.violation` weighted by the square root of its share of the
    area (the term grows with the contradicted area, not with the mesh) and by
    :data:`_VIOLATION_WEIGHT`; and, with views, the size
    term (:data:`_SIZE_WEIGHT`). Shape exponents are bounded to (0.1, 1): a diamond or pinched section
    only ever came out of data that also fit a box. The refit replaces ``sq`` when the data
    contradict it less (with views) or when it holds or takes a quarter off the worse of the two
    shares (a full scan: not a reshuffle of a fit no superquadric could make hold).
    """
    if not evidence.views and evidence.holds(sq):
        return sq
    before = evidence._badness(sq)
    pts = part_points
    if len(pts) > _DATA_POINTS:
        pts = pts[rng.choice(len(pts), _DATA_POINTS, replace=False)]
    # the size term only where sides went unseen: over a full scan it shrank sparse but seen regions
    # (an in-hand mug's body 18 mm shorter, its open rim's lid the less unsupported)
    size_weight = _SIZE_WEIGHT if evidence.views else 0.0
    own = None if evidence.views else np.ascontiguousarray(part_points, dtype=float)
    record = evidence.record(own)  # once for every start: with ``own``, it grids the part's points

    def refit(base, taper: bool):
        return _refit(base, taper, pts, evidence, record, size_weight)

    best, best_cost = refit(sq, taper=False)
    # from the tight, table-aligned box too: when the fit's own refit does not hold, and with views,
    # whose unseen back the fit's refit may reach far into
    if evidence.views or not evidence.holds(best):
        cand, cost = refit(_aligned_box(part_points), taper=False)
        if cost < best_cost:
            best, best_cost = cand, cost
    # with views, from the upright cylinder round the arc of the footprint: a one-view thermos's fit
    # grew 171 mm deep along the view, 72 mm across, and cost 0.81 of its true section's refit
    # while 3.4 % of it was contradicted, against none of the round one (costs of refits from
    # different starts weigh their surfaces differently)
    round_start = _upright_round(part_points) if evidence.views else None
    if round_start is not None:
        cand, cost = refit(round_start, taper=False)
        if cost < best_cost or (
            cost < _ROUND_COST * best_cost and evidence._badness(cand) < evidence._badness(best)
        ):
            best, best_cost = cand, cost
    # from a bent tube along the circle the points follow, where they follow one: an arched handle's
    # plain fits are a disc whose rim runs along the arch, over the arch's empty middle. Taken when
    # it costs less, or when it holds where the best does not and explains the points about as well
    # (the costs of refits from different starts weigh their surfaces differently)
    if not evidence.holds(best):
        arc = _arc_tube(part_points)
        if arc is not None:
            cand, cost = refit(arc, taper=False)
            if cost < best_cost or (evidence.holds(cand) and _explains(cand, best, pts)):
                best, best_cost = cand, cost
    # and where no plain superquadric holds, a tapered one (a pyramid, a bowl's flaring wall)
    if not evidence.holds(best) and not best.is_deformed:
        cand, _ = refit(best, taper=True)
        if evidence._badness(cand) < evidence._badness(best) and _explains(cand, best, pts):
            best = cand
    # a refit that holds, or at least takes a quarter off the worst of the two shares; not a
    # reshuffle of a fit no superquadric could make hold (a patch of a face is a slab either way)
    after = evidence._badness(best)
    if evidence.views:  # the cameras' evidence is hard: any refit the data contradict less
        return best if after < before else sq
    return best if after <= max(1.0, _MIN_GAIN * before) else sq


def _explains(cand, base, pts: np.ndarray) -> bool:
    """Whether ``cand`` explains ``pts`` about as well as ``base`` does (:data:`_EXPLAINS`)."""
    ratio, extra = _EXPLAINS
    return median_distance(pts, cand) <= ratio * median_distance(pts, base) + extra


def _refit(base, taper: bool, pts, evidence: Evidence, record: tuple, size_weight: float):
    """One refit of :func:`hold_to_evidence` from ``base`` (``_refit_kernels.refit_lm``): ``taper``
    frees the taper (always free on a tapered base); a bent base's bend is refitted too; ``record``:
    ``evidence.record(...)`` for the part. Returns the
    refitted superquadric and its cost without the size term; a base both tapered and bent (no fit
    makes one) is returned as it is, at an infinite cost."""
    inputs = _refit_inputs(base, taper, evidence.mesh(base, *_MESH))
    if inputs is None:
        return base, np.inf
    mode, ang, weight, state = inputs
    round_section = float(state[1][1] >= _ROUND_SECTION)
    run = (size_weight, round_section, _DATA_SCALE, *_SHAPE_BOUNDS, _MAX_EVALUATIONS, _TOLERANCE)
    pts = np.ascontiguousarray(pts, dtype=float)
    cost = refit_lm(pts, ang, weight, record, state, mode, run)
    scale, shape, rotation, centre, deform = state
    sq = Superquadric(
        scale=scale,
        shape=shape,
        rotation=rotation,
        translation=centre,
        taper=deform if mode == TAPER else base.taper,
        bend=deform if mode == BEND else base.bend,
    )
    return sq, float(cost)


def _refit_inputs(base, taper: bool, mesh=None):
    """What ``refit_lm`` starts from at ``base``: (mode, the mesh's angles as the kernel reads them
    (8, V), the vertices' weights (V,), the state: writable copies of the base's scale, shape,
    rotation, centre and deformation); None for a base both tapered and bent. The surface term is
    taken at the base's mesh parameters, each vertex weighted by its share of the base's area: a
    smooth function of the parameters (the mesh's own arc-length angles are not). ``mesh``: the
    base's :func:`_mesh` on :data:`_MESH`, when known."""
    bent = abs(float(base.bend[0])) >= 1e-9
    tapered = taper or bool(np.any(np.asarray(base.taper) != 0))
    if bent and tapered:
        return None
    mode = BEND if bent else TAPER if tapered else PLAIN
    eta, omega, _, area = _mesh(base, *_MESH) if mesh is None else mesh
    weight = np.sqrt(area)
    weight *= _VIOLATION_WEIGHT / np.sqrt(np.mean(weight**2))
    trig = np.array([np.cos(eta), np.sin(eta), np.cos(omega), np.sin(omega)])
    ang = np.ascontiguousarray(np.vstack([trig, np.log(np.maximum(np.abs(trig), 1e-12))]))
    deform = base.bend if bent else np.clip(base.taper, -0.99, 0.99)
    state = tuple(  # writable copies: the kernel updates them in place
        np.array(a, dtype=float)
        for a in (base.scale, np.clip(base.shape, *_SHAPE_BOUNDS), base.rotation, base.translation, deform)
    )
    return mode, ang, weight, state


#: A part's points follow an arc (:func:`_arc_tube`) when at least :data:`_ARC_POINTS` of them lie
#: about a circle of radius R in their best plane: within a tube of radius at most ``_ARC_TUBE`` R (the
#: median distance to the circle), their median distance to it in the plane at most ``_ARC_SPREAD``
#: R, around an arc of ``_ARC_SPAN`` radians (the circle less its largest gap between points; more is
#: a ring).
_ARC_POINTS, _ARC_TUBE, _ARC_SPREAD, _ARC_SPAN = 40, 0.35, 0.2, (np.pi / 2, 5 * np.pi / 3)


def _arc_tube(points: np.ndarray):
    """A bent cylinder along the circle arc ``points`` follow (:data:`_ARC_POINTS`; a start for the refit),
    or None where they follow none. The circle is the least-squares (Kasa) circle of the points in
    their best plane; the tube's radius, their median distance to the circle."""
    if len(points) < _ARC_POINTS:
        return None
    c0 = points.mean(axis=0)
    x = points - c0
    axes = np.linalg.eigh(x.T @ x)[1]
    n, e1 = axes[:, 0], axes[:, 2]
    e2 = np.cross(n, e1)
    u, t = x @ e1, x @ e2
    sol = np.linalg.lstsq(np.column_stack([u, t, np.ones_like(u)]), u * u + t * t, rcond=None)[0]
    cu, ct = 0.5 * sol[0], 0.5 * sol[1]
    big_r = float(np.sqrt(max(sol[2] + cu * cu + ct * ct, 0.0)))
    rho = np.hypot(u - cu, t - ct)
    tube = float(np.median(np.hypot(rho - big_r, x @ n)))
    phi = np.sort(np.arctan2(t - ct, u - cu))
    gaps = np.diff(np.concatenate([phi, [phi[0] + 2.0 * np.pi]]))
    g = int(np.argmax(gaps))
    span = 2.0 * np.pi - float(gaps[g])
    lo, hi = _ARC_SPAN
    if not (big_r > 0.0 and lo <= span <= hi and tube <= _ARC_TUBE * big_r):
        return None
    if np.median(np.abs(rho - big_r)) > _ARC_SPREAD * big_r:
        return None
    mid = phi[(g + 1) % len(phi)] + 0.5 * span
    out = np.cos(mid) * e1 + np.sin(mid) * e2  # from the circle's centre to the arc's middle
    # canonical x toward the centre (the bend's plane), y across the arc's plane, z along the arc
    rotation = np.column_stack([-out, n, np.cross(n, out)])
    centre = c0 + cu * e1 + ct * e2 + big_r * out
    return Superquadric(
        scale=[tube, tube, 0.5 * span * big_r], shape=[0.3, 1.0], rotation=rotation, translation=centre,
        bend=[1.0 / big_r, 0.0],
    )  # fmt: skip


def _aligned_box(points: np.ndarray):
    """A box over ``points`` with z up and the smallest-area rectangle of their footprint (a start)."""
    xy = points[:, :2] - points[:, :2].mean(axis=0)
    angles = np.deg2rad(np.arange(0.0, 90.0, 5.0))
    c, s = np.cos(angles), np.sin(angles)
    qx, qy = xy @ np.stack([c, s]), xy @ np.stack([-s, c])  # (N, angles): the footprint turned
    lo_x, hi_x, lo_y, hi_y = qx.min(axis=0), qx.max(axis=0), qy.min(axis=0), qy.max(axis=0)
    i = int(np.argmin((hi_x - lo_x) * (hi_y - lo_y)))  # the first of equal areas
    a, qlo, qhi = angles[i], np.array([lo_x[i], lo_y[i]]), np.array([hi_x[i], hi_y[i]])
    r2 = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    rot = np.eye(3)
    rot[:2, :2] = r2
    mid = np.zeros(3)
    mid[:2] = points[:, :2].mean(axis=0) + r2 @ (0.5 * (qlo + qhi))
    zlo, zhi = points[:, 2].min(), points[:, 2].max()
    mid[2] = 0.5 * (zlo + zhi)
    half = np.maximum([0.5 * (qhi - qlo)[0], 0.5 * (qhi - qlo)[1], 0.5 * (zhi - zlo)], 0.002)
    return Superquadric(scale=half, shape=[0.3, 0.3], rotation=rot, translation=mid)


#: :func:`_upright_round`: the points' median distance to their footprint's circle, at most this many
#: radii (a cube's two seen faces and their corner leave 0.12).
_ROUND_FIT = 0.05
#: :func:`hold_to_evidence` keeps the upright round refit where it costs at most this many times the
#: best and the data contradict it less (the thermos above: 1.24 times).
_ROUND_COST = 1.5


def _upright_round(points: np.ndarray):
    """An upright round cylinder over ``points`` whose footprint follows a circle's arc (a start), or
    None. The circle is fitted to the points of the middle 80 % of their height (a top face or a base
    would pull it in); it must be no wider than the points, their median distance to it at most
    :data:`_ROUND_FIT` of its radius, around at least a quarter turn."""
    zlo, zhi = float(points[:, 2].min()), float(points[:, 2].max())
    side = np.abs(points[:, 2] - 0.5 * (zlo + zhi)) < 0.4 * (zhi - zlo)  # not its top face or base
    x, y = (points[side] if side.sum() >= 20 else points)[:, :2].T
    cx, cy, radius = circle_fit(x, y)
    if not np.isfinite(radius) or radius <= 0.0:
        return None
    rho = np.abs(np.hypot(x - cx, y - cy) - radius)
    width = float(np.max(np.ptp(points[:, :2], axis=0)))
    if np.median(rho) > _ROUND_FIT * radius or radius > width:
        return None
    angle = np.sort(np.arctan2(y - cy, x - cx))
    gap = max(float(np.max(np.diff(angle), initial=0.0)), float(2 * np.pi - angle[-1] + angle[0]))
    if 2 * np.pi - gap < 0.5 * np.pi:
        return None
    return Superquadric(
        scale=[radius, radius, max(0.5 * (zhi - zlo), 0.002)],
        shape=[0.2, 1.0],
        rotation=np.eye(3),
        translation=[cx, cy, 0.5 * (zlo + zhi)],
    )
