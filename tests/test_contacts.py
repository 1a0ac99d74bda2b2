"""Contact pairs on superquadrics: on the surface, inside the friction cones, the right widths, the
partner a dense search finds, jaws that meet a sphere where geometry says."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from planner.errors import InputError
from planner.grasping.contacts import ContactPairs, antipodal_pairs, first_exit, jaw_contacts
from planner.perception.superquadric import Superquadric

ROT = Rotation.from_rotvec([0.3, -1.1, 0.7]).as_matrix()
MAX_WIDTH = 0.081  # the 2F-85's opening less its margins, m
#: Contacts are found by bisection to ~nm: on the surface to this radial distance (m) ...
SURFACE_ATOL = 1e-6
#: ... and to this in F (|F - 1|; the boxy shape's F is steep: exponent 2 / 0.1 = 20).
F_ATOL = 1e-4
#: Cone angles and widths agree with an independent computation to this (rad, m).
ANGLE_ATOL = 1e-9

SHAPES = {
    "sphere": Superquadric([0.02, 0.02, 0.02], [1.0, 1.0], ROT, [0.01, 0.02, 0.03]),
    "box": Superquadric([0.01, 0.02, 0.03], [0.1, 0.1], ROT, [0.0, 0.01, 0.0]),
    "cylinder": Superquadric([0.015, 0.015, 0.05], [0.1, 1.0], ROT, [0.0, 0.0, 0.05]),
    "bent_tube": Superquadric([0.008, 0.01, 0.06], [0.5, 1.0], ROT, [0.02, 0.0, 0.0], bend=[12.0, 0.7]),
    "tapered": Superquadric([0.02, 0.025, 0.04], [0.6, 0.9], ROT, [0.0, 0.0, 0.02], taper=[0.5, -0.4]),
}


def pairs_of(name: str, n: int = 400, seed: int = 0, **kw) -> ContactPairs:
    kw.setdefault("max_width", MAX_WIDTH)
    return antipodal_pairs(SHAPES[name], n, np.random.default_rng(seed), **kw)


@pytest.mark.parametrize("name", list(SHAPES))
def test_pairs_lie_on_the_surface_inside_both_cones_and_within_the_widths(name):
    sq, mu, min_width = SHAPES[name], 0.5, 0.012
    pairs = pairs_of(name, mu=mu, min_width=min_width)
    assert len(pairs) > 50
    for pts in (pairs.p, pairs.q):
        assert np.abs(sq.inside_outside(pts) - 1.0).max() < F_ATOL
        assert np.abs(sq.radial_distance(pts)).max() < SURFACE_ATOL
    np.testing.assert_allclose(pairs.normal_p, sq.normals(pairs.p), rtol=0, atol=1e-12)
    np.testing.assert_allclose(pairs.normal_q, sq.normals(pairs.q), rtol=0, atol=1e-12)
    # the contact line, computed here from the points: the force at p pushes along p -> q, at q back
    line = pairs.q - pairs.p
    width = np.linalg.norm(line, axis=1)
    line /= width[:, None]
    angle_p = np.arccos(np.clip(np.sum(-pairs.normal_p * line, axis=1), -1, 1))
    angle_q = np.arccos(np.clip(np.sum(pairs.normal_q * line, axis=1), -1, 1))
    assert max(angle_p.max(), angle_q.max()) <= np.arctan(mu) + ANGLE_ATOL
    assert angle_p.max() < 1e-6  # p's partner is along p's own inward normal
    np.testing.assert_allclose(pairs.cone_angles(), np.column_stack([angle_p, angle_q]), rtol=0, atol=1e-7)
    assert ((width >= min_width) & (width <= MAX_WIDTH)).all()
    np.testing.assert_allclose(pairs.width, width, rtol=0, atol=1e-15)
    np.testing.assert_allclose(pairs.center, 0.5 * (pairs.p + pairs.q), rtol=0, atol=1e-15)


def test_a_sphere_gives_pairs_across_its_diameter():
    sq = SHAPES["sphere"]
    pairs = pairs_of("sphere")
    np.testing.assert_allclose(pairs.width, 0.04, rtol=0, atol=SURFACE_ATOL)
    np.testing.assert_allclose(
        pairs.center, np.broadcast_to(sq.translation, pairs.p.shape), rtol=0, atol=1e-6
    )
    np.testing.assert_allclose(pairs.normal_q, -pairs.normal_p, rtol=0, atol=1e-6)
    # every sample's partner exists; of (p, q) and (q, p) one is kept: about half the samples
    assert 150 < len(pairs) < 250
    # too wide for the gripper: no pairs, and none below min_width either
    assert len(pairs_of("sphere", max_width=0.039)) == 0
    assert len(pairs_of("sphere", min_width=0.0401)) == 0


def test_a_box_gives_widths_equal_to_its_side_lengths():
    sq = SHAPES["box"]
    pairs = pairs_of("box", n=600)
    axis_in_box = pairs.axis @ sq.rotation
    along = np.argmax(np.abs(axis_in_box), axis=1)
    for k, side in enumerate(2.0 * sq.scale):
        w = pairs.width[along == k]
        assert len(w) > 20, k
        assert np.median(w) == pytest.approx(side, abs=5e-5)
        # the rounded edges (eps 0.1) tilt a few normals: most pairs are square to the faces
        assert np.mean(np.abs(w - side) < 1e-4) > 0.8
        assert (w >= side - 1e-3).all()  # never shorter than the box is thick
        assert (np.abs(np.abs(axis_in_box[along == k, k]) - 1.0) < 1 - np.cos(np.arctan(0.5)) + 1e-9).all()


def test_a_cylinder_longer_than_the_opening_gives_only_diametral_pairs():
    sq = SHAPES["cylinder"]
    pairs = pairs_of("cylinder")
    assert np.abs(pairs.axis @ sq.rotation[:, 2]).max() < 0.5  # none from cap to cap (100 mm > 81)
    assert np.median(pairs.width) == pytest.approx(0.030, abs=5e-5)
    assert (pairs.width <= 0.030 / np.cos(np.arctan(0.5)) + 1e-6).all()


def _dense_first_exit(sq, origins, directions, max_length, steps=4001):
    """Reference: the first of ``steps`` samples along each ray that is outside (F >= 1), m."""
    t = np.linspace(2e-4, max_length, steps)
    pts = origins[:, None] + t[None, :, None] * directions[:, None]
    outside = sq.inside_outside(pts.reshape(-1, 3)).reshape(len(origins), steps) >= 1.0
    k = np.argmax(outside, axis=1)
    found = ~outside[:, 0] & outside[np.arange(len(origins)), k]
    return np.where(found, t[k], np.nan), found, t[1] - t[0]


@pytest.mark.parametrize("name", ["bent_tube", "tapered"])
def test_partner_agrees_with_a_dense_search_along_the_ray(name):
    sq = SHAPES[name]
    pairs = pairs_of(name, n=240, seed=3)
    assert len(pairs) > 20
    t_ref, found, step = _dense_first_exit(sq, pairs.p, -pairs.normal_p, 1.05 * MAX_WIDTH)
    assert found.all()
    # the dense reference is the first sample past the exit: within one of its steps, beyond it
    err = t_ref - pairs.width
    assert (err > -1e-9).all() and (err <= step + 1e-9).all()
    # and the same for every surface sample, through first_exit itself
    p = sq.sample_surface(120, np.random.default_rng(4))
    inward = -sq.normals(p)
    t, got = first_exit(sq, p, inward, 1.05 * MAX_WIDTH)
    t_ref, found, step = _dense_first_exit(sq, p, inward, 1.05 * MAX_WIDTH)
    np.testing.assert_array_equal(got, found)
    assert ((t_ref[got] - t[got] > -1e-9) & (t_ref[got] - t[got] <= step + 1e-9)).all()


def test_first_exit_reports_rays_that_do_not_leave_or_start_outside():
    sq = SHAPES["sphere"]
    c = sq.translation
    origins = np.array([c, c, c + [0.1, 0.0, 0.0]])
    dirs = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]])
    t, found = first_exit(sq, origins, dirs, 0.015)  # r = 20 mm: the centre's rays do not leave by 15 mm
    assert not found.any() and np.isnan(t).all()
    t, found = first_exit(sq, origins, dirs, 0.05)
    np.testing.assert_array_equal(found, [True, True, False])
    np.testing.assert_allclose(t[:2], 0.02, rtol=0, atol=1e-7)


def test_jaws_meet_a_sphere_where_the_line_enters_it_and_miss_lines_outside():
    sq, r = SHAPES["sphere"], 0.02
    rng = np.random.default_rng(5)
    axes = rng.normal(size=(60, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    off = np.cross(axes, rng.normal(size=(60, 3)))
    off /= np.linalg.norm(off, axis=1, keepdims=True)
    d = np.r_[
        rng.uniform(0.0, 0.8 * r, 40), rng.uniform(1.05 * r, 2 * r, 20)
    ]  # line's distance to the centre
    along = rng.uniform(-0.005, 0.005, 60)  # the jaws' centre need not be the chord's midpoint
    foot = sq.translation + d[:, None] * off
    centers = foot + along[:, None] * axes
    pairs, hit = jaw_contacts(sq, centers, axes, 0.08)
    np.testing.assert_array_equal(hit, d < r)
    half = np.sqrt(r**2 - d[:40] ** 2)
    np.testing.assert_allclose(pairs.p, foot[:40] - half[:, None] * axes[:40], rtol=0, atol=1e-7)
    np.testing.assert_allclose(pairs.q, foot[:40] + half[:, None] * axes[:40], rtol=0, atol=1e-7)
    np.testing.assert_allclose(pairs.width, 2 * half, rtol=0, atol=1e-7)
    np.testing.assert_allclose(pairs.normal_p, (pairs.p - sq.translation) / r, rtol=0, atol=1e-6)
    # jaws that start inside the object (opening narrower than it) do not hit, nor does an all-miss batch
    _, hit = jaw_contacts(sq, foot[:40], axes[:40], 0.9 * 2 * half.min())
    assert not hit.any()
    pairs, hit = jaw_contacts(sq, foot[40:], axes[40:], 0.08)
    assert not hit.any() and len(pairs) == 0 and pairs.p.shape == (0, 3)


def test_smaller_friction_keeps_a_subset_of_the_pairs():
    counts = []
    for name in ("box", "tapered", "bent_tube"):
        wide = pairs_of(name, mu=0.8, seed=2)
        narrow = pairs_of(name, mu=0.2, seed=2)
        key = {tuple(p) for p in wide.p}
        assert all(tuple(p) in key for p in narrow.p), name
        assert (narrow.cone_angles() <= np.arctan(0.2) + ANGLE_ATOL).all()
        counts.append((len(narrow), len(wide)))
    assert all(n < w for n, w in counts), counts


def test_same_seed_same_pairs_bit_for_bit():
    a = pairs_of("tapered", seed=11)
    b = pairs_of("tapered", seed=11)
    c = pairs_of("tapered", seed=12)
    for field in ("p", "q", "normal_p", "normal_q"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
    assert len(a) != len(c) or not np.array_equal(a.p, c.p)


@pytest.mark.parametrize(
    "kw",
    [
        dict(max_width=0.0),
        dict(max_width=float("inf")),
        dict(max_width=0.05, min_width=0.05),
        dict(max_width=0.05, min_width=-0.01),
        dict(max_width=0.05, mu=0.0),
        dict(max_width=0.05, mu=float("nan")),
    ],
)
def test_bad_widths_and_friction_are_refused(kw):
    with pytest.raises(InputError, match="min_width < max_width|mu must be a positive"):
        antipodal_pairs(SHAPES["sphere"], 10, np.random.default_rng(0), **kw)
    from planner.grasping.contacts import cloud_pairs

    pts = SHAPES["sphere"].sample_surface(200, np.random.default_rng(0))
    with pytest.raises(InputError, match="min_width < max_width|mu must be a positive"):
        cloud_pairs(pts, pts, 10, np.random.default_rng(0), **kw)


# --- pairs read off the points --------------------------------------------------------------------


def _torus_points(rng, n, major=0.045, minor=0.012):
    """Area-uniform points on a torus lying flat (axis z), resting on z = 0."""
    u, v = rng.uniform(0, 2 * np.pi, (2, 4 * n))
    keep = rng.uniform(0, major + minor, 4 * n) <= major + minor * np.cos(v)  # area element (R + r cos v)
    u, v = u[keep][:n], v[keep][:n]
    ring = major + minor * np.cos(v)
    return np.column_stack([ring * np.cos(u), ring * np.sin(u), minor * np.sin(v) + minor])


def test_cloud_pairs_cross_a_rings_tube_with_outward_normals():
    from planner.grasping.contacts import cloud_pairs

    rng = np.random.default_rng(0)
    major, minor = 0.045, 0.012
    pts = _torus_points(rng, 6000, major, minor)
    pairs = cloud_pairs(pts, pts, 300, np.random.default_rng(1), max_width=MAX_WIDTH, mu=0.5)
    assert len(pairs) >= 50
    # the tube is 24 mm thick: pairs close across it (the sampling leaves ~2 mm of slack), never across
    # the 66 mm hole between two sides of the ring
    np.testing.assert_allclose(pairs.width, 2 * minor, atol=0.004)
    for c, n in ((pairs.p, pairs.normal_p), (pairs.q, pairs.normal_q)):
        radial = np.column_stack([c[:, 0], c[:, 1]])
        centre = np.column_stack([major * radial / np.linalg.norm(radial, axis=1, keepdims=True),
                                  np.full(len(c), minor)])  # fmt: skip
        out = c - np.column_stack([centre[:, :2], centre[:, 2]])
        assert np.all(np.sum(n * out, axis=1) > 0), "normals point out of the tube"
    assert np.all(pairs.cone_angles().max(axis=1) <= np.arctan(0.5) + 1e-12)


def test_cloud_pairs_of_a_box_span_its_faces_and_an_open_sheet_gives_none():
    from planner.grasping.contacts import cloud_pairs
    from tests.shapes import box_surface_points

    rng = np.random.default_rng(2)
    half = np.array([0.02, 0.03, 0.035])
    pts = box_surface_points(rng, 5000, half)
    pairs = cloud_pairs(pts, pts, 200, np.random.default_rng(3), max_width=MAX_WIDTH, mu=0.5)
    assert len(pairs) >= 50
    # each pair joins opposite faces (a line oblique within the cones is a pair too), normals outward
    face = np.argmax(np.abs(pairs.p) / half, axis=1)
    rows = np.arange(len(pairs))
    side = np.sign(pairs.p[rows, face])
    np.testing.assert_allclose(pairs.p[rows, face], side * half[face], atol=0.002)
    np.testing.assert_allclose(pairs.q[rows, face], -side * half[face], atol=0.002)
    assert np.all(np.sum(pairs.normal_p * pairs.p, axis=1) > 0) and np.all(
        np.sum(pairs.normal_q * pairs.q, axis=1) > 0
    )
    # a single sheet of points: no line crosses it an odd number of times both ways
    sheet = np.column_stack([rng.uniform(-0.03, 0.03, (2000, 2)), np.zeros(2000)])
    assert len(cloud_pairs(sheet, sheet, 100, np.random.default_rng(4), max_width=MAX_WIDTH)) == 0


# --- pinches across a wall below an open rim ------------------------------------------------------


def test_rim_pairs_straddle_an_open_cups_wall_and_never_a_solids():
    """From one camera: on the built-in open cup, pairs whose seen contact is on the cup and whose
    inner side a camera saw empty (over the rim, into the cavity); on solid boxes of 30-100 mm and a
    solid cylinder, none (no camera sees inside a solid)."""
    import trimesh

    from benchmarks.cli import sense_cloud
    from planner.grasping.contacts import rim_pairs
    from planner.perception.evidence import Evidence
    from sim.objects import make_object

    def pairs(obj, seed):
        c = sense_cloud(obj, "depth", 5000, seed)
        ev = Evidence(c.points, c.origins, support_z=c.support_z)
        return rim_pairs(c.points, c.points, c.origins, ev, 400, np.random.default_rng(0), wall=0.006)

    cup = make_object("cup", 0)
    surface = trimesh.proximity.ProximityQuery(cup.mesh)
    for seed in (0, 1):
        pr = pairs(cup, seed)
        assert len(pr) >= 5
        np.testing.assert_allclose(pr.width, 0.006, atol=1e-12)
        np.testing.assert_allclose(pr.normal_q, -pr.normal_p, atol=1e-12)
        assert np.abs(surface.signed_distance(pr.p)).max() <= 0.003  # the seen contact is on the cup
        assert np.all(np.abs(pr.normal_p[:, 2]) <= 0.5 + 1e-12)  # across a near-vertical wall
    solids = [trimesh.creation.box((s, s, s)) for s in (0.03, 0.06, 0.1)] + [
        trimesh.creation.cylinder(0.03, 0.08)
    ]
    for solid in solids:
        solid.apply_translation([0.0, 0.0, -solid.bounds[0, 2]])
        for seed in (0, 1, 2):
            assert len(pairs(solid, seed)) == 0


# --- pinches across a ring's tube -----------------------------------------------------------------

#: The test ring: a torus of other radii than the real meshes' (centre circle 35 mm, tube 14 mm),
#: resting on the table.
RING_MAJOR, RING_MINOR = 0.035, 0.014


def _ring_mesh():
    import trimesh

    mesh = trimesh.creation.torus(RING_MAJOR, RING_MINOR, major_sections=96, minor_sections=48)
    mesh.apply_translation([0.0, 0.0, RING_MINOR])
    return mesh


@pytest.mark.parametrize("sensor", ["laser", "inhand", "depth"])
def test_ring_frame_recovers_a_torus_from_a_full_scan_and_from_one_view(sensor):
    """A torus the sensors have not met: its ring from a laser scan, an in-hand exploration and one
    depth view (which shows its top and sides only): the centre circle and the tube to 1.5 mm, the
    axis within 3 deg of the table's normal, the centre at the tube's middle."""
    from benchmarks.cli import sense_cloud
    from planner.grasping.contacts import ring_frame

    mesh = _ring_mesh()
    for seed in (0, 1):
        ring = ring_frame(sense_cloud(mesh, sensor, 5000, seed).points)
        assert ring is not None, (sensor, seed)
        assert ring.radius == pytest.approx(RING_MAJOR, abs=0.0015)
        assert ring.tube == pytest.approx(RING_MINOR, abs=0.0015)
        assert abs(ring.axis[2]) >= np.cos(np.deg2rad(3.0))
        np.testing.assert_allclose(ring.centre, [0.0, 0.0, RING_MINOR], atol=0.0015)
        frame = np.vstack([ring.basis, ring.axis])
        np.testing.assert_allclose(frame @ frame.T, np.eye(3), atol=1e-9)


def test_ring_frame_finds_no_ring_in_solids_containers_or_an_arc():
    """No ring in the built-in containers (open cup, mug, bowl-like pan, jug), in solid boxes,
    cylinders and a sphere, or in half a torus (an arc does not close around its hole), from a laser
    scan or one depth view."""
    import trimesh

    from benchmarks.cli import sense_cloud
    from planner.grasping.contacts import ring_frame
    from sim.objects import make_object

    ring = _ring_mesh()
    half = ring.submesh([np.flatnonzero(ring.triangles_center[:, 0] > 0.0)], append=True)  # open at the cut
    solids = [trimesh.creation.box((0.06, 0.04, 0.03)), trimesh.creation.cylinder(0.03, 0.02),
              trimesh.creation.cylinder(0.04, 0.1), trimesh.creation.icosphere(3, 0.03), half]  # fmt: skip
    for solid in solids:
        solid.apply_translation([0.0, 0.0, -solid.bounds[0, 2]])
    objects = [make_object(name, 0) for name in ("cup", "mug", "pan", "jug")] + solids
    for obj in objects:
        for sensor in ("laser", "depth"):
            for seed in (0, 1):
                cloud = sense_cloud(obj, sensor, 5000, seed)  # one view knows the table, as the planner
                assert ring_frame(cloud.points, support_z=cloud.support_z) is None, (obj, sensor, seed)


def _annulus(r_in: float, r_out: float, height: float):
    """A ring with a rectangular section (a washer, a roll of tape), resting on the table."""
    import trimesh

    mesh = trimesh.creation.annulus(r_min=r_in, r_max=r_out, height=height, sections=96)
    mesh.apply_translation([0.0, 0.0, -mesh.bounds[0, 2]])
    return mesh


@pytest.mark.parametrize(
    ("dims", "sensor"),
    [((0.02, 0.04, 0.008), "laser"), ((0.02, 0.04, 0.008), "depth"), ((0.038, 0.05, 0.048), "depth")],
    ids=["washer-laser", "washer-one-view", "tape-one-view"],
)
def test_ring_frame_fits_a_rectangular_section_a_washer_and_a_roll_of_tape(dims, sensor):
    """Rings whose section is no circle, which no torus fits: a supertoroid does. A washer (8 mm
    thick, 20 mm across its section) and a roll of tape (48 mm tall, 12 mm): the centre circle and
    the height to 1.5 mm, the section squarish, its centre at mid-height to 1.5 mm (one view from
    above shows a washer's top face; the table tells how far down it goes) and on the axis to 3 mm
    (one view hides the far wall's outside), and across the section to 2.5 mm (a rounded corner
    widens it)."""
    from benchmarks.cli import sense_cloud
    from planner.grasping.contacts import ring_frame

    r_in, r_out, height = dims
    mesh = _annulus(r_in, r_out, height)
    for seed in (0, 1):
        cloud = sense_cloud(mesh, sensor, 5000, seed)
        ring = ring_frame(cloud.points, support_z=cloud.support_z)
        assert ring is not None, seed
        assert ring.radius == pytest.approx(0.5 * (r_in + r_out), abs=0.0015)
        assert ring.height == pytest.approx(0.5 * height, abs=0.0015)
        assert ring.tube == pytest.approx(0.5 * (r_out - r_in), abs=0.0025)
        assert ring.squareness < 0.6 and ring.lies_flat
        np.testing.assert_allclose(ring.centre[:2], 0.0, atol=0.003)
        assert ring.centre[2] == pytest.approx(0.5 * height, abs=0.0015)
        assert ring.bottom == pytest.approx(0.0, abs=0.0015)


def test_the_supertoroid_jacobian_is_its_residuals_derivative():
    """The analytic Jacobian of the supertoroid's radial distances (and of the row that rests a lying
    ring on the table) against central differences, for a round and a squarish section."""
    from planner.grasping.contacts import _supertorus_jacobian, _supertorus_residuals

    rng = np.random.default_rng(5)
    pts = rng.normal(size=(300, 3)) * [0.04, 0.04, 0.01]
    e1, e2 = np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])
    for x in (np.array([0.001, -0.002, 0.003, 0.05, -0.03, 0.035, 0.009, 0.006, 0.6]),
              np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.03, 0.01, 0.01, 0.95])):  # fmt: skip
        for support_z in (None, -0.01):
            args = (pts, e1, e2, support_z, 3.0)
            numeric = np.empty((len(pts) + (support_z is not None), 9))
            for k in range(9):
                step = np.zeros(9)
                step[k] = 1e-7
                plus, minus = _supertorus_residuals(x + step, *args), _supertorus_residuals(x - step, *args)
                numeric[:, k] = (plus - minus) / 2e-7
            np.testing.assert_allclose(_supertorus_jacobian(x, *args), numeric, rtol=1e-5, atol=1e-6)


def test_ring_pairs_cross_the_tube_with_one_jaw_in_the_hole():
    """Pairs at the part's azimuths: the inner contact on the hole's wall, the outer on the outside,
    both on the true torus to 1.5 mm at the tube's widest, normals along the closing line (into the
    hole at p, away from the axis at q); none when the tube is wider than the opening."""
    from benchmarks.cli import sense_cloud
    from planner.grasping.contacts import ring_pairs

    pts = sense_cloud(_ring_mesh(), "depth", 5000, 0).points
    part = pts[pts[:, 0] > 0.02]  # a piece of the ring: its azimuths only
    pairs = ring_pairs(part, pts, 100, np.random.default_rng(0), max_width=MAX_WIDTH)
    assert len(pairs) >= 50
    rho_p, rho_q = np.hypot(pairs.p[:, 0], pairs.p[:, 1]), np.hypot(pairs.q[:, 0], pairs.q[:, 1])
    np.testing.assert_allclose(rho_p, RING_MAJOR - RING_MINOR, atol=0.0015)
    np.testing.assert_allclose(rho_q, RING_MAJOR + RING_MINOR, atol=0.0015)
    np.testing.assert_allclose(pairs.p[:, 2], RING_MINOR, atol=0.0015)
    np.testing.assert_allclose(pairs.width, 2 * RING_MINOR, atol=0.003)
    assert np.all(pairs.p[:, 0] > 0.0)  # on the part's side of the ring
    np.testing.assert_allclose(pairs.normal_q, -pairs.normal_p, atol=1e-12)
    np.testing.assert_allclose(pairs.normal_q, pairs.axis, atol=1e-9)  # p -> q points away from the axis
    assert pairs.cone_angles().max() <= 1e-6
    assert len(ring_pairs(part, pts, 100, np.random.default_rng(0), max_width=0.02)) == 0


def test_ring_pairs_take_a_ring_narrower_than_the_opening_across_its_whole_width_too():
    """A torus 66 mm across (centre circle 25 mm, tube 8 mm), narrower than the opening: besides the
    pinches across the tube, pinches across the whole ring (an azimuth and its opposite give one):
    both contacts on the outer circle to 1.5 mm, opposite each other about the axis, normals along
    the line and outward; with the opening under 66 mm, the tube's pinches alone."""
    import trimesh

    from benchmarks.cli import sense_cloud
    from planner.grasping.contacts import ring_pairs

    major, minor = 0.025, 0.008
    mesh = trimesh.creation.torus(major, minor, major_sections=96, minor_sections=48)
    mesh.apply_translation([0.0, 0.0, minor])
    pts = sense_cloud(mesh, "laser", 5000, 0).points
    pairs = ring_pairs(pts, pts, 200, np.random.default_rng(0), max_width=MAX_WIDTH)
    whole = pairs.width > 2.0 * (major - minor) + 0.01
    tube = ~whole
    assert whole.sum() >= 20
    rho = np.hypot(pairs.p[:, 0], pairs.p[:, 1]), np.hypot(pairs.q[:, 0], pairs.q[:, 1])
    for r in rho:
        np.testing.assert_allclose(r[whole], major + minor, atol=0.0015)
    np.testing.assert_allclose(pairs.width[tube], 2 * minor, atol=0.003)
    np.testing.assert_allclose((pairs.p + pairs.q)[whole, :2], 0.0, atol=0.003)  # opposite about the axis
    np.testing.assert_allclose(pairs.normal_q[whole], pairs.axis[whole], atol=1e-9)
    np.testing.assert_allclose(pairs.normal_p[whole], -pairs.axis[whole], atol=1e-9)
    narrow = ring_pairs(pts, pts, 200, np.random.default_rng(0), max_width=0.06)
    assert len(narrow) == tube.sum() and np.all(narrow.width < 0.03)
    # two part points at opposite azimuths: a tube pinch at each, one line across the whole ring
    from planner.grasping.contacts import RingFrame

    frame = RingFrame(centre=np.array([0.0, 0.0, minor]), axis=np.array([0.0, 0.0, 1.0]),
                      basis=np.eye(3)[:2], radius=major, tube=minor)  # fmt: skip
    opposite = np.array([[major, 0.0, minor], [-major, 0.0, minor]])
    two = ring_pairs(opposite, pts, 2, np.random.default_rng(0), max_width=MAX_WIDTH, frame=frame)
    assert np.sum(two.width < 0.03) == 2 and np.sum(two.width > 0.06) == 1
