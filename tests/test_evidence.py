"""The second side of the fit: surface the sensor saw through, or outside a full scan, is contradicted."""

import numpy as np
import pytest
import trimesh

from planner.perception.evidence import MAX_CONTRADICTED, Evidence, hold_to_evidence
from planner.perception.perceive import perceive
from planner.perception.superquadric import Superquadric

HALF = 0.04  # an 80 mm cube standing on the table (z from 0 to 80 mm)
ORIGIN = np.array([0.45, 0.25, 0.35])  # a camera up and to one side: it sees three faces


def _seen_cube(rng, n=4000, noise=0.001):
    """Points of the faces of the cube that face ORIGIN (a convex box: exactly what a camera sees)."""
    box = trimesh.creation.box(extents=[2 * HALF] * 3)
    box.apply_translation([0.0, 0.0, HALF])
    pts, faces = trimesh.sample.sample_surface(box, 4 * n, seed=int(rng.integers(1 << 31)))
    facing = np.einsum("ij,ij->i", box.face_normals[faces], ORIGIN - pts) > 0
    pts = pts[facing][:n]
    return pts + rng.normal(scale=noise, size=pts.shape)


def _true_cube():
    return Superquadric([HALF] * 3, [0.1, 0.1], np.eye(3), [0.0, 0.0, HALF])


def test_surface_in_front_of_what_a_camera_saw_or_beside_it_is_contradicted_and_behind_it_is_not():
    pts = _seen_cube(np.random.default_rng(0))
    ev = Evidence(pts, np.broadcast_to(ORIGIN, pts.shape))
    top = np.array([0.0, 0.0, 2 * HALF])
    probes = np.array(
        [
            top + [0.0, 0.0, 0.03],  # 30 mm above the seen top face: the camera saw through it
            [0.0, 0.0, HALF],  # the cube's centre: behind the faces, never seen
            [-HALF, -HALF, HALF],  # the hidden back edge: 57 mm from any point, but unseen
            [0.0, -0.12, HALF],  # beside the cube, outside its silhouette
            [0.0, 0.0, -0.03],  # under the table
        ]
    )
    v = ev.violation(probes)
    assert v[0] > 0.0 and v[3] > 0.0 and v[4] > 0.0
    assert v[1] == 0.0 and v[2] == 0.0
    assert ev.shares(_true_cube())[0] <= MAX_CONTRADICTED


def test_a_fit_through_two_seen_faces_is_refitted_to_the_cube():
    rng = np.random.default_rng(1)
    pts = _seen_cube(rng)
    ev = Evidence(pts, np.broadcast_to(ORIGIN, pts.shape))
    # what the one-sided fit made of a seen cube: a box turned 45 degrees (a diamond section) whose
    # corner sits in the seen corner and whose body reaches in front of the seen faces
    turn = np.array(
        [[np.cos(np.pi / 4), -np.sin(np.pi / 4), 0], [np.sin(np.pi / 4), np.cos(np.pi / 4), 0], [0, 0, 1]]
    )
    bad = Superquadric([0.06, 0.06, 0.05], [0.1, 1.0], turn, [0.03, 0.02, 0.05])
    assert ev.shares(bad)[0] > 0.2
    held = hold_to_evidence(bad, pts, ev, np.random.default_rng(0))
    assert ev.shares(held)[0] <= MAX_CONTRADICTED
    s = held.sample_surface(2000, np.random.default_rng(0))
    beyond = np.maximum(np.maximum([-HALF, -HALF, 0.0] - s, s - [HALF, HALF, 2 * HALF]), 0.0)
    assert np.linalg.norm(beyond, axis=1).max() < 0.010  # within 10 mm of the true cube's bounds


def test_a_tapered_refit_that_leaves_the_points_is_not_taken(monkeypatch):
    """Where no plain refit holds, a tapered one is taken only while it explains the points about as
    well: a taper shrunk into the cube's unseen inside holds, but lies some 40 mm from the seen
    points, and the plain fit, which does not hold, stays."""
    import planner.perception.evidence as evidence

    rng = np.random.default_rng(1)
    pts = _seen_cube(rng)
    ev = Evidence(pts, np.broadcast_to(ORIGIN, pts.shape))
    plain = Superquadric([HALF, HALF, 1.3 * HALF], [0.1, 0.1], np.eye(3), [0.0, 0.0, 1.3 * HALF])
    shrunk = Superquadric([0.01] * 3, [0.3, 0.3], np.eye(3), [-0.01, -0.01, HALF], taper=[-0.5, -0.5])
    assert ev.holds(shrunk) and not ev.holds(plain)
    monkeypatch.setattr(evidence, "_refit", lambda base, taper, *a: (shrunk if taper else plain, 0.0))
    assert hold_to_evidence(plain, pts, ev, np.random.default_rng(0)) is plain
    # the same refit taken once it explains the points: the rule, not the taper, turned it down
    monkeypatch.setattr(evidence, "_EXPLAINS", (1e3, 1.0))
    assert hold_to_evidence(plain, pts, ev, np.random.default_rng(0)) is shrunk


def test_without_origins_a_fit_leaving_the_hull_of_a_full_scan_is_contradicted():
    rng = np.random.default_rng(2)
    true = Superquadric([0.02, 0.03, 0.05], [0.5, 0.5], np.eye(3), [0.0, 0.0, 0.05])
    pts = true.sample_surface(3000, rng) + rng.normal(scale=0.001, size=(3000, 3))
    ev = Evidence(pts)
    assert ev.shares(true)[0] <= MAX_CONTRADICTED
    long = Superquadric([0.02, 0.03, 0.09], [0.5, 0.5], np.eye(3), [0.0, 0.0, 0.05])
    assert ev.shares(long)[0] > 0.3
    held = hold_to_evidence(long, pts, ev, np.random.default_rng(0))
    assert abs(held.scale[2] - 0.05) < 0.006 and ev.shares(held)[0] <= MAX_CONTRADICTED
    assert hold_to_evidence(true, pts, ev, np.random.default_rng(0)) is true  # nothing to hold


def test_perceive_with_origins_holds_a_one_view_cube_and_is_seeded():
    rng = np.random.default_rng(3)
    pts = _seen_cube(rng)
    a = perceive(pts, rng=0, origins=ORIGIN)
    b = perceive(pts, rng=0, origins=ORIGIN)
    for p, q in zip(a.parts, b.parts, strict=True):
        np.testing.assert_allclose(p.superquadric.scale, q.superquadric.scale, atol=1e-9)
    big = max(a.parts, key=lambda p: len(p.points)).superquadric
    s = big.sample_surface(2000, np.random.default_rng(0))
    beyond = np.maximum(np.maximum([-HALF, -HALF, 0.0] - s, s - [HALF, HALF, 2 * HALF]), 0.0)
    assert np.linalg.norm(beyond, axis=1).max() < 0.010


def test_origins_of_the_wrong_shape_are_refused():
    from planner.errors import PointCloudError

    pts = _seen_cube(np.random.default_rng(4), n=500)
    with pytest.raises(PointCloudError, match="origins"):
        perceive(pts, origins=np.zeros((10, 3)))
    with pytest.raises(PointCloudError, match="NaN"):
        perceive(pts, origins=[np.nan, 0.0, 0.0])


def _kernel_residuals(pts, ev, own, state, mode, ang, weight, round_section=0.0):
    from planner.perception._refit_kernels import _residuals

    m = len(pts) + ang.shape[1] + 1
    r, jac = np.empty(m), np.empty((m, 13))
    _residuals(pts, ang, weight, ev.record(own), state, mode, (3.0, round_section), r, jac)
    return r, jac


def _posed(state, x):
    """The state moved by parameters x (13,): log semi-axes, shape, local rotation vector, centre,
    deformation (the kernel's columns)."""
    from scipy.spatial.transform import Rotation

    scale, shape, rot, centre, deform = state
    return (
        scale * np.exp(x[0:3]),
        shape + x[3:5],
        np.ascontiguousarray(rot @ Rotation.from_rotvec(x[5:8]).as_matrix()),
        centre + x[8:11],
        deform + x[11:13],
    )


BASES = [
    # (with views, taper, bend)
    (True, (0.0, 0.0), (0.0, 0.0)),
    (False, (0.0, 0.0), (0.0, 0.0)),
    (True, (0.3, -0.2), (0.0, 0.0)),
    (True, (0.0, 0.0), (6.0, 0.7)),  # a bent base: its bend refitted with the rest
    (False, (0.0, 0.0), (9.0, -2.0)),
]


def _refit_case(with_views, taper, bend):
    from planner.perception.evidence import _refit_inputs

    pts = _seen_cube(np.random.default_rng(5))
    ev = Evidence(pts, np.broadcast_to(ORIGIN, pts.shape) if with_views else None)
    turn = np.array([[np.cos(0.7), -np.sin(0.7), 0], [np.sin(0.7), np.cos(0.7), 0], [0, 0, 1]])
    base = Superquadric([0.06, 0.05, 0.05], [0.4, 0.7], turn, [0.03, 0.02, 0.05], taper=taper, bend=bend)
    mode, ang, weight, state = _refit_inputs(base, taper=False)
    own = None if with_views else pts
    return pts[::10].copy(), ev, own, base, mode, ang, weight, state


@pytest.mark.parametrize("round_section", [0.0, 1.0])
@pytest.mark.parametrize("with_views, taper, bend", BASES)
def test_the_compiled_refit_residuals_are_the_evidence_held_against_the_surface(
    with_views, taper, bend, round_section
):
    """The kernel's residuals, stated again in numpy: the points' radial distances, each mesh
    vertex's :meth:`Evidence.violation` times its weight, the size term (a round section's: the
    profile's semi-axis and twice the section's larger one)."""
    from planner.perception.evidence import _MESH, _UNSUPPORTED_WEIGHT
    from tests.oracles import evidence_violations

    pts, ev, own, base, mode, ang, weight, state = _refit_case(with_views, taper, bend)
    r, _ = _kernel_residuals(pts, ev, own, state, mode, ang, weight, round_section)
    eta, omega = base._mesh_angles(*_MESH)
    hard, soft = evidence_violations(ev, base.surface_points(eta, omega), own)
    v = hard + _UNSUPPORTED_WEIGHT * soft
    a = np.asarray(base.scale)
    size = 2.0 * max(a[0], a[1]) + a[2] if round_section else a.sum()
    expected = np.concatenate([base.radial_distance(pts), weight * v, [3.0 * size]])
    assert v.max() > 0.01  # the base reaches where the data contradict it: the term is exercised
    np.testing.assert_allclose(r, expected, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("round_section", [0.0, 1.0])
@pytest.mark.parametrize("with_views, taper, bend", BASES)
def test_the_compiled_refit_jacobian_matches_finite_differences(with_views, taper, bend, round_section):
    pts, ev, own, base, mode, ang, weight, state = _refit_case(with_views, taper, bend)
    rng = np.random.default_rng(1)
    x = 0.01 * rng.normal(size=13)
    x[11:] = 0.0 if mode == 0 else x[11:]
    at = _posed(state, x)
    _, analytic = _kernel_residuals(pts, ev, own, at, mode, ang, weight, round_section)
    n = 11 if mode == 0 else 13
    numeric = np.empty((len(analytic), n))
    h = 1e-6
    for j in range(n):
        step = np.zeros(13)
        step[j] = h
        plus = _kernel_residuals(pts, ev, own, _posed(at, step), mode, ang, weight, round_section)[0]
        minus = _kernel_residuals(pts, ev, own, _posed(at, -step), mode, ang, weight, round_section)[0]
        numeric[:, j] = (plus - minus) / (2 * h)
    analytic = analytic[:, :n]
    # row by row: the violation is piecewise (nearest point, hull facet, the tolerance's max(., 0)),
    # and central differences straddle a kink on a vertex now and then, so a few rows may differ (a
    # wrong formula differs on every row it touches); to 1 % of the entry or 1e-3 of the column
    floor = 1e-3 * np.abs(numeric).max(axis=0) + 1e-9
    bad = np.any(np.abs(analytic - numeric) > floor + 0.01 * np.abs(numeric), axis=1)
    assert bad.mean() < 0.02, (bad.sum(), len(bad))
    scale = np.maximum(np.linalg.norm(numeric, axis=0), 1e-9)
    assert np.all(np.linalg.norm(analytic - numeric, axis=0) / scale < 0.02)


def test_one_view_of_a_lying_cylinder_is_held_above_the_table():
    """A flute-like cylinder (radius 8.5 mm) lying on the table, seen from one camera: the one-sided
    fit of its upper half may sag through the table; the refit stays within a few millimetres of it
    (the noise and the table's tolerance) and keeps the true radius to 2 mm."""
    rng = np.random.default_rng(6)
    radius, half = 0.0085, 0.1
    tube = trimesh.creation.cylinder(radius=radius, height=2 * half, sections=64)
    tube.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0.0, 1.0, 0.0]))
    tube.apply_translation([0.0, 0.0, radius])
    origin = np.array([0.1, 0.5, 0.3])
    pts, faces = trimesh.sample.sample_surface(tube, 20000, seed=6)
    facing = np.einsum("ij,ij->i", tube.face_normals[faces], origin - pts) > 0
    pts = pts[facing][:2500] + rng.normal(scale=0.0008, size=(2500, 3))
    model = perceive(pts, rng=0, origins=origin, support_z=0.0)
    for part in model.parts:
        s = part.superquadric.sample_surface(3000, np.random.default_rng(0))
        assert s[:, 2].min() > -0.004  # not through the table
    body = model.parts[0].superquadric
    section = np.sort(body.scale)[:2]
    assert np.all(np.abs(section - radius) < 0.002), section


def test_remembered_shares_are_only_those_of_the_same_superquadric():
    """Shares are remembered by a superquadric's id: an entry left under the same id by another object
    (after a pickle round trip, old ids name nothing) is not reused."""
    import pickle

    pts = _seen_cube(np.random.default_rng(2))
    ev = Evidence(pts, np.broadcast_to(ORIGIN, pts.shape))
    big = Superquadric([0.08, 0.08, 0.08], [0.3, 0.3], np.eye(3), [0.0, 0.0, HALF])
    true = _true_cube()
    fresh = Evidence(pts, np.broadcast_to(ORIGIN, pts.shape)).shares(true)
    ev._shares[(id(true), 12, 24)] = big, ev.shares(big)  # a stale entry under true's id
    assert ev.shares(true) == fresh != ev.shares(big)
    again = pickle.loads(pickle.dumps(ev))
    assert again.shares(true) == fresh


def test_the_sensor_origins_are_grouped_as_numpy_groups_them():
    """``_rows``: the distinct origins in ``np.unique(axis=0)``'s order and each point's index among
    them (one camera, several, and rows that differ in one coordinate only)."""
    from planner.perception.evidence import _rows

    rng = np.random.default_rng(0)
    for _ in range(200):
        n = int(rng.integers(1, 50))
        a = np.round(rng.integers(0, 3, (n, 3)) * 0.5 + (rng.random((n, 3)) < 0.1) * 1e-6, 6)
        if rng.random() < 0.2:
            a[:] = a[0]
        keys, inverse = np.unique(a, axis=0, return_inverse=True)
        got_keys, got_inverse = _rows(a)
        np.testing.assert_array_equal(got_keys, keys)
        np.testing.assert_array_equal(got_inverse, inverse.ravel())


@pytest.mark.parametrize("with_views, with_own", [(True, False), (False, False), (False, True)])
def test_the_compiled_violations_are_the_numpy_ones(with_views, with_own):
    """``Evidence._violations`` (compiled) against ``tests/oracles.evidence_violations`` at probes in
    and around a seen cube: the same nearest points, camera verdicts and hull facets (to rounding)."""
    from tests.oracles import evidence_violations

    rng = np.random.default_rng(4)
    pts = _seen_cube(rng)
    ev = Evidence(pts, np.broadcast_to(ORIGIN, pts.shape) if with_views else None)
    own = pts[pts[:, 2] > HALF].copy() if with_own else None
    probes = rng.uniform(-0.1, 0.15, size=(3000, 3))
    hard, soft = ev._violations(probes, own)
    want_hard, want_soft = evidence_violations(ev, probes, own)
    assert (hard > 0).mean() > 0.1 and ((soft > 0).mean() > 0.1 or with_views)  # both terms exercised
    np.testing.assert_allclose(hard, want_hard, rtol=0, atol=1e-12)
    np.testing.assert_allclose(soft, want_soft, rtol=0, atol=1e-12)


def _arch(rng, n=600, big_r=0.035, tube=0.004, span=np.pi, origin=None):
    """Points of a tube bent along a circle arc of ``span`` in the x-z plane over z = 0.09 (a kettle's
    top handle), those facing ``origin`` where given (what one camera sees), 0.5 mm noise."""
    phi = rng.uniform(0.5 * (np.pi - span), 0.5 * (np.pi + span), 8 * n)
    psi = rng.uniform(-np.pi, np.pi, 8 * n)
    axis = np.column_stack([big_r * np.cos(phi), np.zeros_like(phi), 0.09 + big_r * np.sin(phi)])
    normal = np.column_stack([np.cos(psi) * np.cos(phi), np.sin(psi), np.cos(psi) * np.sin(phi)])
    pts = axis + tube * normal
    if origin is not None:
        pts = pts[np.einsum("ij,ij->i", normal, origin - pts) > 0]
    pts = pts[:n]
    return pts + rng.normal(scale=0.0005, size=pts.shape)


def test_points_along_an_arc_start_a_bent_tube_and_others_do_not():
    from planner.perception.evidence import _arc_tube
    from planner.perception.fitting import fit_error

    rng = np.random.default_rng(0)
    pts = _arch(rng)
    tube = _arc_tube(pts)
    assert tube is not None and tube.bend[0] == pytest.approx(1 / 0.035, rel=0.1)
    assert fit_error(pts, tube) < 0.002
    ring = _arch(rng, span=2 * np.pi)  # a whole ring: the ring grasps' business, not a bent tube
    straight = np.column_stack([rng.normal(0, 0.004, (600, 2)), rng.uniform(0, 0.1, 600)])
    plate = np.column_stack([rng.uniform(-0.04, 0.04, (600, 2)), rng.normal(0, 0.001, 600)])
    assert _arc_tube(ring) is None and _arc_tube(straight) is None and _arc_tube(plate) is None


def test_one_view_of_an_arched_handle_is_held_as_a_bent_tube_not_a_disc():
    """Seen from one side, an arch's points lie along the rim of a disc; the camera saw through the
    disc's faces, and the refit from the arc the points follow makes a bent tube of it."""
    from planner.perception.fitting import fit_error

    origin = np.array([0.05, -0.5, 0.3])
    rng = np.random.default_rng(2)
    pts = _arch(rng, origin=origin)
    ev = Evidence(pts, np.broadcast_to(origin, pts.shape))
    upright = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])  # its faces toward -y, +y
    disc = Superquadric([0.039, 0.039, 0.006], [0.1, 1.0], upright, [0.0, 0.0, 0.09])
    assert not ev.holds(disc) and fit_error(pts, disc) < 0.003
    held = hold_to_evidence(disc, pts, ev, np.random.default_rng(0))
    assert held.bend[0] > 10.0  # 1/m: curved like the arch (1/0.035 = 29)
    assert ev.holds(held) and fit_error(pts, held) < 0.003


def test_one_view_of_a_ball_keeps_its_unseen_back():
    """A 60 mm ball seen from one camera: its points reach only part-way back (the camera sees the
    front and the top), and the fit keeps the ball's depth along the view all the same (a fit cut to
    its points' reach, or held small by a size term that shrinks a round section, came out flattened
    toward the camera, and a grasp across it started its far pad inside the ball)."""
    rng = np.random.default_rng(3)
    radius = 0.03
    ball = trimesh.creation.icosphere(subdivisions=4, radius=radius)
    ball.apply_translation([0.0, 0.0, radius])
    origin = np.array([0.0, -0.5, 0.35])
    pts, faces = trimesh.sample.sample_surface(ball, 12000, seed=3)
    facing = np.einsum("ij,ij->i", ball.face_normals[faces], origin - pts) > 0
    pts = pts[facing][:2000] + rng.normal(scale=0.0008, size=(2000, 3))
    assert pts[:, 1].max() < 0.6 * radius  # the points stop short of the ball's back
    model = perceive(pts, rng=0, origins=origin, support_z=0.0)
    ball_fit = model.parts[0].superquadric
    s = ball_fit.sample_surface(4000, np.random.default_rng(0))
    assert s[:, 1].max() > 0.85 * radius, s[:, 1].max()  # its back, within 4.5 mm of the true one
    np.testing.assert_allclose(ball_fit.scale, radius, atol=0.004)


def _seen_upright_cylinder(origin, radius, height, rng, n=3000):
    tube = trimesh.creation.cylinder(radius=radius, height=height, sections=96)
    tube.apply_translation([0.0, 0.0, height / 2])
    pts, faces = trimesh.sample.sample_surface(tube, 30000, seed=int(rng.integers(1 << 31)))
    facing = np.einsum("ij,ij->i", tube.face_normals[faces], origin - pts) > 0
    return pts[facing][:n] + rng.normal(scale=0.0008, size=(n, 3))


def test_an_upright_round_start_follows_a_seen_arc_and_no_corner_or_wall():
    from planner.perception.evidence import _upright_round

    rng = np.random.default_rng(1)
    origin = np.array([0.4, -0.3, 0.35])
    arc = _seen_upright_cylinder(origin, 0.035, 0.2, rng)
    start = _upright_round(arc)
    assert start is not None
    np.testing.assert_allclose(start.scale[:2], 0.035, atol=0.002)
    np.testing.assert_allclose(start.translation[:2], 0.0, atol=0.002)
    corner = _seen_cube(rng)  # two vertical faces of a cube meeting at a corner, and its top
    wall = np.column_stack(
        [rng.uniform(-0.05, 0.05, 800), rng.normal(0.0, 0.0008, 800), rng.uniform(0, 0.1, 800)]
    )
    assert _upright_round(corner) is None and _upright_round(wall) is None


def test_one_view_of_a_capped_upright_cylinder_keeps_its_round_section():
    """A thermos (a 70 mm cylinder 200 mm tall under a 78 mm cap), one simulated depth view each from
    16 cameras: the lowest part's fit stays round about the true axis. A one-sided fit can come out
    deep along the view (camera 15's was 94 x 210 mm across, centred 13 mm off the axis; in a
    benchmark trial, a grasp planned across such a fit's back closed on nothing); the refit from the
    upright circle that the points' footprint follows (``evidence._upright_round``) holds it."""
    from benchmarks.cli import sense_cloud

    body = trimesh.creation.cylinder(radius=0.035, height=0.2, sections=64)
    body.apply_translation([0.0, 0.0, 0.1])
    cap = trimesh.creation.cylinder(radius=0.039, height=0.06, sections=64)
    cap.apply_translation([0.0, 0.0, 0.225])
    thermos = trimesh.boolean.union([body, cap], engine="manifold")
    for seed in range(16):
        cloud = sense_cloud(thermos, "depth", 5000, seed, 1)
        model = perceive(cloud.points, rng=0, origins=cloud.origins, support_z=cloud.support_z)
        fit = min(model.parts, key=lambda p: p.superquadric.translation[2]).superquadric
        s = fit.sample_surface(3000, np.random.default_rng(0))
        reach = np.quantile(np.hypot(s[:, 0], s[:, 1]), 0.95)
        assert reach < 0.041, (seed, reach)  # within 2 mm of the cap's radius (the fit may hold both)
        assert np.hypot(*fit.translation[:2]) < 0.004, (seed, fit.translation)
