"""planner.plan: ranked grasps on the part to grasp, poses in the frame of the points, reproducible,
honest about parts no grasp fits, and the command line around it."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import planner
from benchmarks import OBJECT_SIM
from benchmarks.cli import DEFAULT_KB, main
from planner.errors import InputError, PointCloudError
from planner.grasping.gripper import GripperSpec
from planner.learning.demonstrations import GRASP_TYPES
from sim.hands import GRIPPER_SPECS_DIR
from sim.objects import make_object
from sim.sensors import SENSORS

SPEC = GripperSpec.load(GRIPPER_SPECS_DIR / "robotiq_2f85.json")
#: Positions of two plans of one cloud, computed in two frames, agree to this (m): perception's grid is
#: anchored to the cloud, so a shifted cloud gives the same parts up to rounding.
SHIFT_ATOL = 1e-6


@pytest.fixture(scope="module")
def mug_points() -> np.ndarray:
    return SENSORS["laser"](make_object("mug", 2), 3000, rng=0).points


@pytest.fixture(scope="module")
def mug_plan(mug_points):
    return planner.plan(mug_points, "pour", DEFAULT_KB, SPEC, rng=0)


def test_public_names():
    for name in (
        "plan",
        "GraspPlan",
        "Grasp",
        "GripperSpec",
        "epsilon_quality",
        "SynthesisOptions",
        "RankOptions",
    ):
        assert hasattr(planner, name), name
        assert name in planner.__all__


def test_ranked_grasps_on_the_grasped_part(mug_plan):
    p = mug_plan
    assert p.grasps, p.reason
    assert p.reason is None and p.grasped_part == p.grasps[0].part
    scores = [g.score for g in p.grasps]
    assert scores == sorted(scores, reverse=True)
    for g in p.grasps:
        assert g.part == p.grasped_part and g.grasp_type in GRASP_TYPES
        assert np.linalg.norm(g.pose[3:]) == pytest.approx(1.0, abs=1e-9) and g.pose[3] >= 0.0
        assert 0.0 < g.width <= SPEC.max_opening
        assert np.linalg.norm(g.contacts[1] - g.contacts[0]) == pytest.approx(g.width, abs=1e-9)
        np.testing.assert_allclose(np.linalg.norm(g.normals, axis=1), 1.0, atol=1e-9)
        # +x closes along the contact line; the pads' centre sits on it, +z ahead of the origin
        rot = Rotation.from_quat([*g.pose[4:], g.pose[3]]).as_matrix()
        line = (g.contacts[1] - g.contacts[0]) / g.width
        assert abs(abs(rot[:, 0] @ line) - 1.0) < 1e-6
        mid = g.contacts.mean(axis=0) - g.pose[:3]
        assert np.linalg.norm(np.cross(mid, rot[:, 2])) < 0.25 * SPEC.pad_size[2] + 1e-9
        assert 0.0 <= g.epsilon and 0.0 <= g.robustness
    assert set(p.timings_ms) >= {"perception", "inference", "synthesis", "total"}


def test_same_seed_same_plan_and_json(mug_points, mug_plan):
    again = planner.plan(mug_points, "pour", DEFAULT_KB, SPEC, rng=0)
    a, b = mug_plan.to_dict(), again.to_dict()
    a.pop("timings_ms"), b.pop("timings_ms")
    assert a == b
    doc = json.loads(json.dumps(mug_plan.to_dict()))
    for key in (
        "task",
        "posterior",
        "map_part",
        "grasped_part",
        "grasps",
        "attempts",
        "reason",
        "timings_ms",
    ):
        assert key in doc
    assert len(doc["grasps"][0]["pose"]) == 7


def test_poses_follow_the_points(mug_points, mug_plan):
    shift = np.array([0.31, -0.22, 0.05])
    moved = planner.plan(mug_points + shift, "pour", DEFAULT_KB, SPEC, rng=0)
    assert len(moved.grasps) == len(mug_plan.grasps)
    for g, h in zip(mug_plan.grasps, moved.grasps, strict=True):
        np.testing.assert_allclose(h.pose[:3], g.pose[:3] + shift, atol=SHIFT_ATOL)
        np.testing.assert_allclose(h.pose[3:], g.pose[3:], atol=1e-6)


def test_a_part_wider_than_the_gripper_has_no_grasp_and_says_why():
    rng = np.random.default_rng(1)
    # a 150 x 140 x 100 mm box on the table: no pair fits the 85 mm opening
    from tests.shapes import box_surface_points

    pts = box_surface_points(rng, 3000, [0.075, 0.07, 0.05], centre=(0.0, 0.0, 0.05))
    p = planner.plan(pts, "lift", DEFAULT_KB, SPEC, rng=0)
    assert p.grasps == () and p.grasped_part is None
    assert "opens to" in p.reason and "across at its narrowest" in p.reason
    assert [a.part for a in p.attempts] == sorted(
        range(len(p.model.parts)), key=lambda i: -p.posterior.probabilities[i]
    )


def test_bad_input_is_refused(mug_points):
    with pytest.raises(InputError, match="unknown task"):
        planner.plan(mug_points, "juggle", DEFAULT_KB, SPEC)
    with pytest.raises(InputError, match="GripperSpec"):
        planner.plan(mug_points, "pour", DEFAULT_KB, "robotiq_2f85")
    with pytest.raises(InputError, match="top_k"):
        planner.plan(mug_points, "pour", DEFAULT_KB, SPEC, top_k=0)
    with pytest.raises(InputError, match="knowledge"):
        planner.plan(mug_points, "pour", 42, SPEC)
    bad = mug_points.copy()
    bad[3] = np.nan
    with pytest.raises(PointCloudError):
        planner.plan(bad, "pour", DEFAULT_KB, SPEC)


def run(argv, capsys):
    code = main(argv)
    out, err = capsys.readouterr()
    return code, out, err


def test_cli_validate_needs_a_mesh(tmp_path, mug_points, capsys):
    path = tmp_path / "mug.npy"
    np.save(path, mug_points)
    code, out, err = run(["plan", "--points", str(path), "--task", "pour", "--validate"], capsys)
    assert code == 2 and out == "" and len(err.strip().splitlines()) == 1
    assert "--mesh" in err


@pytest.mark.menagerie
def test_cli_unknown_hand_is_one_line(capsys):
    code, out, err = run(["plan", "--object", "mug", "--task", "pour", "--hand", "claw9000"], capsys)
    assert code == 2 and out == "" and len(err.strip().splitlines()) == 1 and "claw9000" in err


@pytest.mark.menagerie
def test_cli_plan_json_has_the_grasps_in_the_mesh_frame(capsys):
    code, out, err = run(["plan", "--object", "mug_v2", "--task", "pour", "--top", "2", "--json"], capsys)
    assert code == 0, err
    doc = json.loads(out)
    assert doc["hand"] == "robotiq_2f85" and 1 <= len(doc["grasps"]) <= 2
    lo, hi = make_object("mug", 2).mesh.bounds
    for g in doc["grasps"]:
        c = np.array(g["contacts"])
        assert (c > lo - 0.01).all() and (c < hi + 0.01).all()  # on the object, in its own frame


def test_a_ring_lying_flat_is_pinched_across_its_tube():
    # no superquadric has a hole: the ring's fit is a disc whose only pairs fit across its height
    # (through the table); the ring the points form is found, and its pinches across the 24 mm tube
    # from above come first (with rings off, the contacts found on the points do the same)
    from planner.grasping.candidates import SynthesisOptions
    from tests.test_contacts import _torus_points

    major, minor = 0.05, 0.012
    pts = _torus_points(np.random.default_rng(0), 4000, major, minor)
    for rings, surfaces in ((True, ("ring",)), (False, ("superquadric", "points"))):
        p = planner.plan(pts, "lift", DEFAULT_KB, SPEC, rng=0, options=SynthesisOptions(rings=rings))
        assert p.grasps, p.reason
        for g in p.grasps:
            assert g.surface in surfaces
            r = np.linalg.norm(g.contacts[:, :2], axis=1)
            np.testing.assert_allclose(np.hypot(r - major, g.contacts[:, 2] - minor), minor, atol=0.002)
            assert g.width == pytest.approx(2 * minor, abs=0.003)
        notes = [a.note for a in p.attempts if a.note]
        assert any(g.surface != "superquadric" for g in p.grasps) == bool(notes)
        assert p.to_dict()["grasps"][0]["surface"] == p.grasps[0].surface


def test_a_one_type_request_gets_that_type_or_says_none_fits(mug_plan):
    """Grasp-type probabilities with one type at 1 and the others at 0 (the environment's request):
    every grasp is of that type; where no candidate is, the attempt says so."""
    from planner.grasping.plan import synthesize

    model = mug_plan.model
    found = 0
    for part in range(len(model.parts)):
        for t, name in enumerate(GRASP_TYPES):
            only = np.zeros(len(GRASP_TYPES))
            only[t] = 1.0
            grasps, attempt = synthesize(model, part, SPEC, only, np.random.default_rng(0), top_k=3)
            assert all(g.grasp_type == name for g in grasps)
            if grasps:
                found += 1
            else:
                assert attempt.reason
    assert found >= 2  # the body's top and side grasps at least


def test_a_sheet_lying_on_the_table_is_a_degenerate_part_with_a_reason_and_no_grasp():
    """A 100 x 100 mm sheet of points at z = 0: its part is a flat box of the smallest semi-axis (a
    degenerate superquadric), and the plan says why no grasp fits instead of returning one."""
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(-0.05, 0.05, 2000), rng.uniform(-0.05, 0.05, 2000), np.zeros(2000)])
    p = planner.plan(pts, "lift", DEFAULT_KB, SPEC, rng=0)
    assert min(p.model.parts[0].superquadric.scale) <= 0.001 + 1e-9
    assert p.grasps == () and p.grasped_part is None
    assert "table" in p.reason


@pytest.mark.skipif(not OBJECT_SIM.is_dir(), reason="real meshes (../shared/objects/object_sim) absent")
def test_an_open_bowl_seen_by_one_camera_is_pinched_across_its_wall_below_the_rim():
    """One view of an open bowl shows each wall from one side only, and the bowl is wider than the
    2F-85: neither its fit nor its points give a pair. The plan pinches the wall below the rim (its
    unseen side assumed 6 mm behind the seen one) and the pinch lifts the bowl in MuJoCo."""
    import trimesh

    from benchmarks.cli import sense_cloud
    from benchmarks.object_sets import resolve_set
    from sim.executor import run_trial
    from sim.hands import load_hand
    from sim.scene import build_scene

    (bowl,) = [o for o in resolve_set(str(OBJECT_SIM), [2]) if o.name == "bowl"]
    cloud = sense_cloud(bowl.source, "depth", 5000, 0)
    p = planner.plan(cloud.points, "lift", DEFAULT_KB, SPEC, rng=0, origins=cloud.origins,
                     support_z=cloud.support_z, top_k=1)  # fmt: skip
    assert p.grasps, p.reason
    g = p.grasps[0]
    assert g.surface == "rim" and g.width == pytest.approx(0.006)
    (attempt,) = [a for a in p.attempts if a.part == g.part and a.reason is None]
    assert "below the rim" in attempt.note
    surface = trimesh.proximity.ProximityQuery(bowl.mesh)
    # the seen contact on the bowl, the assumed one within the true 4 mm wall's slack, the closing
    # line's middle in the wall
    assert np.abs(surface.signed_distance(g.contacts)).min() <= 0.002
    assert np.abs(surface.signed_distance(g.contacts)).max() <= 0.005
    assert abs(surface.signed_distance(g.contacts.mean(axis=0)[None])[0]) <= 0.002
    trial = run_trial(
        None, None, g.pose, "lift", 0, scene=build_scene(bowl.source, load_hand("robotiq_2f85")),
        opening=g.opening,
    )  # fmt: skip
    assert trial.lifted and trial.task_success, trial.to_dict()
    # without camera origins (a full scan) no wall is assumed
    laser = planner.plan(cloud.points, "lift", DEFAULT_KB, SPEC, rng=0, support_z=cloud.support_z, top_k=1)
    assert all(g.surface != "rim" for g in laser.grasps)


def test_the_hand_is_checked_in_its_preshape_and_the_grasps_carry_it(mug_plan):
    """Points where the fully open pad would be stop a grasp only when the hand approaches fully open;
    the planned grasps carry the opening the hand approaches with (their width + the margin)."""
    from planner.grasping.candidates import Candidates, collision_free, pregrasp_opening

    width = 0.03
    cand = Candidates(
        origin=np.zeros((1, 3)), rotation=np.eye(3)[None], pair=np.zeros(1, int), angle=np.zeros(1, int),
        width=np.array([width]), slide=np.zeros(1), types=np.zeros((1, 3), bool),
    )  # fmt: skip
    shaped = planner.SynthesisOptions()
    lo, hi = SPEC.finger_boxes_at(SPEC.max_opening)[0]  # the +x pad, fully open
    grid = lo + (hi - lo) * np.stack(np.meshgrid(*[np.linspace(0.1, 0.9, 5)] * 3), -1).reshape(-1, 1, 3)
    # the hand at every opening from the grasp's to the preshape's, swept back along the approach
    boxes = SPEC.hand_boxes(np.linspace(width, width + shaped.pregrasp_margin, 21)).reshape(-1, 2, 3)
    boxes[:, 0, 2] -= shaped.backoff
    clear = ~((boxes[:, 0] <= grid) & (grid <= boxes[:, 1])).all(axis=2).any(axis=1)
    points = grid[clear, 0]  # where the open pad is and the preshaped hand never is
    assert len(points) > shaped.max_points_in_hand
    assert not collision_free(cand, SPEC, points, planner.SynthesisOptions(pregrasp_margin=None))[0]
    assert collision_free(cand, SPEC, points, shaped)[0]
    np.testing.assert_allclose(
        pregrasp_opening(SPEC, [0.03, 0.08], shaped), [0.03 + shaped.pregrasp_margin, SPEC.max_opening]
    )
    for g in mug_plan.grasps:
        assert g.opening == pytest.approx(min(g.width + shaped.pregrasp_margin, SPEC.max_opening), abs=1e-12)
        assert g.to_dict()["opening"] == pytest.approx(g.opening, abs=1e-6)
    with pytest.raises(InputError, match="pregrasp_margin"):
        planner.SynthesisOptions(pregrasp_margin=-0.01)


def test_without_a_margin_the_grasps_approach_fully_open(mug_points):
    opts = planner.SynthesisOptions(pregrasp_margin=None)
    p = planner.plan(mug_points, "pour", DEFAULT_KB, SPEC, rng=0, options=opts, top_k=2)
    assert p.grasps and all(g.opening == SPEC.max_opening for g in p.grasps)


def test_one_view_of_a_ring_is_pinched_across_its_tube_with_a_jaw_in_the_hole():
    """A torus the planner has not met (centre circle 35 mm, tube 14 mm), seen by one camera: its
    superquadrics are a disc over the hole and pieces of the tube. The plan pinches across the tube
    from above, the contacts on the true torus (to 2 mm), the closing line radial and level; with
    ``SynthesisOptions(rings=False)`` no grasp is a ring's."""
    from benchmarks.cli import sense_cloud
    from tests.test_contacts import RING_MAJOR, RING_MINOR, _ring_mesh

    for seed in (0, 1):
        cloud = sense_cloud(_ring_mesh(), "depth", 5000, seed)
        p = planner.plan(cloud.points, "lift", DEFAULT_KB, SPEC, rng=seed, origins=cloud.origins,
                         support_z=cloud.support_z, top_k=3)  # fmt: skip
        assert p.grasps, p.reason
        g = p.grasps[0]
        assert g.surface == "ring" and g.grasp_type == "top"
        (attempt,) = [a for a in p.attempts if a.part == g.part and a.reason is None]
        assert "ring" in attempt.note
        rho = np.hypot(g.contacts[:, 0], g.contacts[:, 1])
        dist = np.hypot(rho - RING_MAJOR, g.contacts[:, 2] - RING_MINOR) - RING_MINOR
        assert np.abs(dist).max() <= 0.002
        assert rho.min() < RING_MAJOR < rho.max()  # one contact on the hole's wall, one outside
        axis = (g.contacts[1] - g.contacts[0]) / np.linalg.norm(g.contacts[1] - g.contacts[0])
        radial = g.contacts.mean(axis=0) * [1.0, 1.0, 0.0]
        assert abs(axis @ radial) / np.linalg.norm(radial) >= np.cos(np.deg2rad(10.0))
        off = planner.plan(cloud.points, "lift", DEFAULT_KB, SPEC, rng=seed, origins=cloud.origins,
                           support_z=cloud.support_z, top_k=3,
                           options=planner.SynthesisOptions(rings=False))  # fmt: skip
        assert all(g.surface != "ring" for g in off.grasps)


def test_one_view_of_a_washer_is_pinched_across_its_flat_section():
    """A washer (8 mm thick, its section 20 mm across) seen by one camera: no torus fits it (the one
    that came closest sat 8 mm under the table, its pinches with it), the supertoroid on the table
    does. The plan pinches the ring from above: across the section (one contact on the hole's wall
    and one outside) or across the whole washer (both outside, opposite), the contacts within 2 mm of
    the washer's edges and between its faces."""
    from benchmarks.cli import sense_cloud
    from tests.test_contacts import _annulus

    r_in, r_out, height = 0.02, 0.04, 0.008
    for seed in (0, 1):
        cloud = sense_cloud(_annulus(r_in, r_out, height), "depth", 5000, seed)
        p = planner.plan(cloud.points, "lift", DEFAULT_KB, SPEC, rng=seed, origins=cloud.origins,
                         support_z=cloud.support_z, top_k=3)  # fmt: skip
        assert p.grasps, p.reason
        g = p.grasps[0]
        assert g.surface == "ring"
        rho = np.sort(np.hypot(g.contacts[:, 0], g.contacts[:, 1]))
        across = [r_out, r_out] if rho[0] > 0.5 * (r_in + r_out) else [r_in, r_out]
        np.testing.assert_allclose(rho, across, atol=0.002)
        if across[0] == r_out:  # the whole washer: the contacts on either side of the hole
            assert g.width == pytest.approx(2.0 * r_out, abs=0.004)
        assert np.all((g.contacts[:, 2] > 0.0) & (g.contacts[:, 2] < height))


def test_a_flat_ring_rests_its_grasps_on_its_own_bottom_where_the_table_is_unknown():
    """With no table given, the planner's table is the cloud's lowest point, which laser noise puts
    about 3 mm under the true one (3 mm under a torus: the planned fingers went into the table). For
    a ring lying flat, the ring's pinches take its section's lowest point instead (the true table to
    1 mm), never lower than the cloud's lowest point; a given table is kept."""
    from benchmarks.cli import sense_cloud
    from planner.grasping.contacts import ring_frame
    from planner.grasping.plan import _ring_table
    from tests.test_contacts import _ring_mesh

    cloud = sense_cloud(_ring_mesh(), "laser", 5000, 0)
    ring = ring_frame(cloud.points)
    lowest = float(cloud.points[:, 2].min())
    assert lowest < -0.002  # the noise's tail, under the table at 0
    table = _ring_table(ring, None, lowest)
    assert table == pytest.approx(0.0, abs=0.001) and table >= lowest
    assert _ring_table(ring, 0.004, lowest) == 0.004


def test_the_cloud_noise_is_told_by_the_best_fitted_part_and_a_noisy_cloud_is_smoothed():
    """``cloud_noise``: the sensors' noise (laser 1 mm, in-hand exploration 3 mm) to within a factor of
    1.6 on a built-in object, from the best-fitted part (a poor fit adds its misfit). Where
    ``noise_clearance`` times it is more than ``clearance`` (in-hand), synthesis works on the
    smoothed points, whose noise is under half the cloud's, with the clearance ``noise_clearance``
    times that; otherwise (laser, or ``noise_clearance=0``) on the model and options as given."""
    from benchmarks.cli import sense_cloud
    from planner.grasping.candidates import SynthesisOptions
    from planner.grasping.plan import _noise_handled, _noise_left, cloud_noise, synthesis_points
    from sim.objects import make_object

    obj = make_object("bottle", 2)
    opts, off = SynthesisOptions(), SynthesisOptions(noise_clearance=0.0)
    for sensor, sigma in (("laser", 0.001), ("inhand", 0.003)):
        model = planner.perceive(sense_cloud(obj, sensor, 5000, 0).points, rng=0)
        noise = cloud_noise(model)
        assert sigma / 1.6 <= noise <= sigma * 1.6, (sensor, noise)
        lowest = float(model.points[:, 2].min())
        assert _noise_handled(model, off) == (model, off, lowest)
        handled, cleared, table = _noise_handled(model, opts)
        if opts.noise_clearance * noise <= opts.clearance:
            assert sensor == "laser" and (handled, cleared, table) == (model, opts, lowest)
            assert synthesis_points(model) is model.points
            continue
        assert sensor == "inhand"
        left = _noise_left(handled)
        assert left < 0.5 * noise, (left, noise)
        assert cleared.clearance == pytest.approx(max(opts.clearance, opts.noise_clearance * left))
        # the table: the smoothed points' lowest, no lower than the noisy cloud's
        assert table == float(handled.points[:, 2].min()) and table >= lowest
        assert handled.parts is model.parts and handled.points.shape == model.points.shape
        assert _noise_handled(model, opts)[0] is handled  # remembered for the model
        assert synthesis_points(model) is handled.points
    assert synthesis_points(model, off) is model.points


def test_smoothing_averages_noise_out_and_leaves_noiseless_points_nearly_where_they_are():
    """``smoothed_points`` on a 40 mm sphere: 3 mm of noise, area-uniform, falls to under a third
    (median radial error); points along a few noisy strokes (an in-hand exploration) come to within
    half; noiseless points move less than 1 mm (the sagitta of a neighbourhood); sigma 0 moves none."""
    from planner.grasping.candidates import smoothed_points

    rng = np.random.default_rng(3)
    v = rng.normal(size=(5000, 3))
    sphere = 0.04 * v / np.linalg.norm(v, axis=1)[:, None]

    def err(p):
        return float(np.median(np.abs(np.linalg.norm(p, axis=1) - 0.04)))

    noisy = sphere + rng.normal(0.0, 0.003, sphere.shape)
    assert err(smoothed_points(noisy, 0.003)) < err(noisy) / 3.0
    t = rng.uniform(0.0, 2.0 * np.pi, 5000)  # 5 great circles
    tilt = rng.uniform(0.0, np.pi, 5)[np.arange(5000) % 5]
    strokes = 0.04 * np.stack([np.cos(t), np.sin(t) * np.cos(tilt), np.sin(t) * np.sin(tilt)], axis=1)
    strokes += rng.normal(0.0, 0.003, strokes.shape)
    assert err(smoothed_points(strokes, 0.003)) < err(strokes) / 2.0
    assert np.abs(smoothed_points(sphere, 0.001) - sphere).max() < 0.001
    np.testing.assert_array_equal(smoothed_points(sphere, 0.0), sphere)


def test_an_in_hand_sphere_nearly_as_wide_as_the_open_gripper_gets_a_grasp():
    """An 80 mm sphere on the table, explored in hand (3 mm noise): 2.5 noise widths of clearance on
    each side of an 80 mm pinch leave no room in the 2F-85's 85 mm, and the raw points fill the pads'
    boxes. Synthesis reads the smoothed cloud, with the clearance its smaller noise asks for: a lift
    grasp is planned, its width within the gripper and its contacts on the sphere (to 6 mm)."""
    import trimesh

    from benchmarks.cli import sense_cloud

    mesh = trimesh.creation.icosphere(subdivisions=4, radius=0.04)
    mesh.apply_translation([0.0, 0.0, 0.04])
    cloud = sense_cloud(mesh, "inhand", 5000, 1)
    p = planner.plan(cloud.points, "lift", DEFAULT_KB, SPEC, rng=1)
    assert p.grasps, p.reason
    g = p.grasps[0]
    assert g.width <= 0.085
    np.testing.assert_allclose(np.linalg.norm(g.contacts - [0.0, 0.0, 0.04], axis=1), 0.04, atol=0.006)


UMI = GripperSpec.load(GRIPPER_SPECS_DIR / "umi_gripper.json")


def test_a_long_pad_is_also_tried_with_the_contacts_near_its_tip():
    from planner.grasping.candidates import pad_slides

    opts = planner.SynthesisOptions()
    np.testing.assert_array_equal(pad_slides(SPEC, opts), opts.pad_slides)  # 0.4 is 3.75 mm from the tip
    slides = pad_slides(UMI, opts)
    assert len(slides) == len(opts.pad_slides) + 1
    assert (0.5 - slides[-1]) * UMI.pad_size[2] == pytest.approx(opts.tip_margin, abs=1e-12)
    np.testing.assert_array_equal(pad_slides(UMI, planner.SynthesisOptions(tip_margin=None)), opts.pad_slides)
    for bad in (0.0, -0.01, True, "4 mm"):
        with pytest.raises(InputError, match="tip_margin"):
            planner.SynthesisOptions(tip_margin=bad)


def test_the_umi_plans_a_low_bar_on_its_fingertips_and_finds_nothing_without_them():
    """A 14 mm tall bar: the UMI's pads reach 78 mm past its grasp centre, so only contacts near
    the fingertips keep the fingers above the table."""
    import trimesh

    bar = trimesh.creation.box((0.12, 0.03, 0.014))
    bar.apply_translation([0.0, 0.0, 0.007])
    points = SENSORS["laser"](bar, 3000, rng=0).points
    tips = planner.plan(points, "lift", DEFAULT_KB, UMI, rng=0, top_k=3, support_z=0.0)
    assert tips.grasps, tips.reason
    for g in tips.grasps:  # the contacts' height along the approach, in the grasp frame
        frame = Rotation.from_quat(g.pose[3:], scalar_first=True).as_matrix()
        z = ((np.asarray(g.contacts) - g.pose[:3]) @ frame)[:, 2]
        assert np.all(z > UMI.pad_center_z(g.width) + 0.45 * UMI.pad_size[2])
    none = planner.plan(
        points, "lift", DEFAULT_KB, UMI, rng=0, top_k=3, support_z=0.0,
        options=planner.SynthesisOptions(tip_margin=None, table_tip=0.0),
    )  # fmt: skip
    assert not none.grasps and "table" in none.reason


def test_pads_pressing_on_another_part_are_told_apart():
    """``candidates.pads_touch``: points over a pad's face, just in front of it (another part where
    the pad closes on this one), are pressed on; points beside the pad, or far in front of it between
    the contacts, are not."""
    from planner.grasping.candidates import Candidates, SynthesisOptions, pads_touch

    opts = SynthesisOptions()
    width = 0.03
    pad_z = float(SPEC.pad_center_z(width))
    cand = Candidates(
        origin=np.zeros((1, 3)), rotation=np.eye(3)[None], pair=np.zeros(1, np.int64),
        angle=np.zeros(1, np.int64), width=np.array([width]), slide=np.zeros(1), types=np.zeros((1, 3), bool),
    )  # fmt: skip
    face = np.array([0.5 * width - 0.002, 0.0, pad_z])  # 2 mm in front of the +x pad's face
    cluster = face + np.random.default_rng(0).normal(scale=0.0005, size=(10, 3))
    assert pads_touch(cand, SPEC, cluster, opts, 0.004)[0]
    assert pads_touch(cand, SPEC, cluster * [-1.0, 1.0, 1.0], opts, 0.004)[0]  # the -x pad
    assert not pads_touch(cand, SPEC, cluster + [0.0, 0.05, 0.0], opts, 0.004)[0]  # beside the pad
    assert not pads_touch(cand, SPEC, cluster - [0.01, 0.0, 0.0], opts, 0.004)[0]  # between the contacts
    assert not pads_touch(cand, SPEC, cluster[:2], opts, 0.004)[0]  # no more than the outliers allowed
    assert not pads_touch(cand, SPEC, np.zeros((0, 3)), opts, 0.004)[0]


def test_voxel_thinning_keeps_one_point_a_cell_and_takes_none():
    from planner.grasping.candidates import voxel_thin

    gen = np.random.default_rng(0)
    # 20 points within 1 mm of each of two spots 6 mm apart: two cells of the 4 mm grid
    spots = np.array([[0.0, 0.0, 0.0], [0.006, 0.0, 0.0]])
    pts = (spots[:, None] + gen.uniform(0.0, 0.001, (2, 20, 3))).reshape(-1, 3)
    assert len(voxel_thin(pts, 0.004, gen)) == 2
    assert len(voxel_thin(pts, 0.0, gen)) == len(pts)
    assert voxel_thin(np.zeros((0, 3)), 0.004, gen).shape == (0, 3)  # an unseen surface may be empty


def _mushroom():
    """A mushroom: a stem 24 mm across under a cap 80 mm across, whose underside a camera above the
    table does not see."""
    import trimesh

    stem = trimesh.creation.cylinder(radius=0.012, height=0.05)
    stem.apply_translation([0.0, 0.0, 0.025])
    profile = [(0.0, 0.045), (0.04, 0.045), (0.038, 0.055), (0.03, 0.065), (0.015, 0.071), (0.0, 0.072)]
    cap = trimesh.creation.revolve(np.array(profile), sections=64)
    return trimesh.boolean.union([stem, cap], engine="manifold")


def test_the_unseen_surface_is_the_models_hidden_side_away_from_points_and_free_space():
    """``unseen_surface``: the parts' superquadrics where one camera saw neither points nor through
    them, labelled by part, the same for the same model; nothing without camera origins."""
    from scipy.spatial import cKDTree

    from benchmarks.cli import sense_cloud
    from planner.grasping.plan import _evidence, unseen_surface

    cloud = sense_cloud(_mushroom(), "depth", 5000, 0)
    model = planner.perceive(cloud.points, rng=0, origins=cloud.origins, support_z=cloud.support_z)
    voxel = 0.004
    hidden, of_part = unseen_surface(model, voxel)
    assert len(hidden) == len(of_part) > 100 and set(of_part) <= {p.index for p in model.parts}
    assert cKDTree(model.points).query(hidden)[0].min() > voxel
    np.testing.assert_array_equal(_evidence(model).violation(hidden), 0.0)
    # the camera looks down from above the table: what it did not see lies mostly below what it saw
    assert np.median(hidden[:, 2]) < np.median(model.points[:, 2])
    again = planner.perceive(cloud.points, rng=0, origins=cloud.origins, support_z=cloud.support_z)
    np.testing.assert_allclose(unseen_surface(again, voxel)[0], hidden, atol=1e-9)  # fixed draws
    laser = planner.perceive(SENSORS["laser"](_mushroom(), 3000, rng=0).points, rng=0)
    assert len(unseen_surface(laser, voxel)[0]) == 0


def test_one_view_the_hand_keeps_clear_of_a_caps_hidden_underside():
    """Seen from above, a mushroom's cap hides its underside: without the model's hidden side in the
    collision test, the grasp on the stem puts the fingers up into the cap; with it (the default), no
    grasp's hand holds more of the other parts' unseen surface than the points it tolerates, and the
    grasp lifts the mushroom in MuJoCo."""
    from benchmarks.cli import sense_cloud
    from planner.grasping.candidates import Candidates, collision_free
    from planner.grasping.plan import unseen_surface
    from sim.executor import run_trial
    from sim.hands import load_hand
    from sim.scene import build_scene

    mesh = _mushroom()
    # a view whose blind grasp still rises into the cap: since a one-view fit keeps its unseen back
    # (``perceive._within_reach``), the stem is fitted its true width and most views' blind grasps
    # (6 of 8) keep clear of the cap on their own
    cloud = sense_cloud(mesh, "depth", 5000, 1)
    kw = dict(rng=0, origins=cloud.origins, support_z=cloud.support_z, top_k=1)

    def hidden_in_hand(p, opts):
        g = p.grasps[0]
        hidden, of_part = unseen_surface(p.model, opts.voxel)
        rot = Rotation.from_quat(np.roll(g.pose[3:], -1)).as_matrix()
        cand = Candidates(
            origin=g.pose[None, :3], rotation=rot[None], pair=np.zeros(1, int), angle=np.zeros(1, int),
            width=np.array([g.width]), slide=np.zeros(1), types=np.zeros((1, 3), bool),
        )  # fmt: skip
        return not collision_free(cand, SPEC, hidden[of_part != g.part], opts)[0]

    off = planner.SynthesisOptions(unseen_surface=False)
    blind = planner.plan(cloud.points, "lift", DEFAULT_KB, SPEC, options=off, **kw)
    assert blind.grasps and hidden_in_hand(blind, off)
    on = planner.SynthesisOptions()
    p = planner.plan(cloud.points, "lift", DEFAULT_KB, SPEC, **kw)
    assert p.grasps, p.reason
    assert not hidden_in_hand(p, on)
    g = p.grasps[0]
    trial = run_trial(
        None, None, g.pose, "lift", 0, scene=build_scene(mesh, load_hand("robotiq_2f85")), opening=g.opening
    )  # fmt: skip
    assert trial.lifted and trial.task_success, trial.to_dict()


def test_a_pair_off_the_points_whose_pad_would_sit_inside_the_part_is_dropped():
    """``_jaws_outside`` on a cylinder 100 mm across and 90 mm tall, seen by a camera that saw through
    a hole 50 mm across down its axis: a pinch across the body, and one across a thin wall whose far
    pad sits past the wall, keep their pads outside; a pair that takes the lid's outside for an
    underside (its normal down into the body) puts a pad 12 mm inside where nothing was seen through,
    and is dropped, unless it is no wider than that depth (a thin piece's two faces); a pad inside the
    fit where the camera saw through (a disc's fit over a ring's hole) is outside the object. Without
    camera origins (a full scan), nothing is dropped."""
    from types import SimpleNamespace

    from planner.grasping.contacts import ContactPairs
    from planner.grasping.plan import _jaws_outside
    from planner.perception.superquadric import Superquadric

    body = Superquadric(scale=[0.05, 0.05, 0.045], shape=[0.2, 1.0], translation=[0.0, 0.0, 0.045])
    hole = SimpleNamespace(violation=lambda s: np.where(np.hypot(s[:, 0], s[:, 1]) < 0.025, 0.01, 0.0))
    model = SimpleNamespace(parts=[SimpleNamespace(superquadric=body)], origins=np.array([0.0, 0.0, 1.0]),
                            evidence=hole)  # fmt: skip
    x, z = np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0])
    p = np.array([[0.05, 0, 0.05], [0.05, 0, 0.05], [0.04, 0, 0.09], [0.04, 0, 0.09], [0.05, 0, 0.05]])
    q = np.array([[-0.05, 0, 0.05], [-0.047, 0, 0.05], [0.04, 0, 0.126], [0.04, 0, 0.098], [0.032, 0, 0.05]])
    n_p = np.array([x, x, -z, -z, x])
    n_q = np.array([-x, -x, z, z, -x])
    pairs = ContactPairs(p, q, n_p, n_q)
    np.testing.assert_array_equal(_jaws_outside(model, 0, pairs, 0.012), [True, True, False, True, True])
    # the far contact on the wall's inner side, its normal into the body's inside: that pad is inside
    wall = ContactPairs(p[:1], np.array([[-0.047, 0.0, 0.05]]), n_p[:1], np.array([x]))
    assert not _jaws_outside(model, 0, wall, 0.012)[0]
    full_scan = SimpleNamespace(parts=model.parts, origins=None)
    assert _jaws_outside(full_scan, 0, pairs, 0.012).all()


def test_a_pair_needs_a_contact_on_the_points_or_both_on_them_without_cameras():
    """``_supported`` over a cloud on the plane x = 0 (y, z in 0..50 mm): a pair with both contacts on
    the points is kept; with camera origins, one with a contact 30 mm off them where no camera saw
    through (the unseen back) is kept, and one with both contacts there is dropped (a one-view fit's
    back grown deep: nothing the hand would close on was seen); where a camera saw through a contact,
    or without origins (a full scan), a contact off the points drops its pair."""
    from types import SimpleNamespace

    from planner.grasping.candidates import SynthesisOptions
    from planner.grasping.contacts import ContactPairs
    from planner.grasping.plan import _supported

    grid = np.linspace(0.0, 0.05, 26)
    points = np.array([[0.0, y, z] for y in grid for z in grid])
    nothing_seen_through = SimpleNamespace(violation=lambda s: np.zeros(len(s)))
    model = SimpleNamespace(points=points, origins=np.array([0.5, 0.0, 0.0]), evidence=nothing_seen_through)
    x = np.array([1.0, 0.0, 0.0])
    p = np.array([[0.0, 0.01, 0.02], [0.0, 0.01, 0.02], [-0.03, 0.01, 0.02]])
    q = np.array([[0.0, 0.04, 0.02], [-0.03, 0.04, 0.02], [-0.03, 0.04, 0.02]])
    pairs = ContactPairs(p, q, np.array([x, x, x]), np.array([-x, -x, -x]))
    opts = SynthesisOptions()
    np.testing.assert_array_equal(_supported(model, pairs, opts), [True, True, False])
    seen_through = SimpleNamespace(violation=lambda s: np.where(s[:, 0] < -0.01, 0.01, 0.0))
    with_hole = SimpleNamespace(points=points, origins=model.origins, evidence=seen_through)
    np.testing.assert_array_equal(_supported(with_hole, pairs, opts), [True, False, False])
    full_scan = SimpleNamespace(points=points, origins=None)
    np.testing.assert_array_equal(_supported(full_scan, pairs, opts), [True, False, False])


def test_a_pair_off_the_points_across_a_cavity_the_camera_looked_into_is_told():
    """``_spans_free_space``: a camera saw through a pitcher's cavity (x in -40..40 mm; its walls
    beyond); a pair from the near wall's outer face to the far wall's inner face closes across the
    cavity; one across solid, and one no wider than the depth given, do not; nothing without
    origins."""
    from types import SimpleNamespace

    from planner.grasping.contacts import ContactPairs
    from planner.grasping.plan import _spans_free_space

    cavity = SimpleNamespace(violation=lambda s: np.where(np.abs(s[:, 0]) < 0.04, 0.005, 0.0))
    model = SimpleNamespace(origins=np.array([0.0, 0.0, 1.0]), evidence=cavity)
    x = np.array([1.0, 0.0, 0.0])
    p = np.array([[-0.045, 0.0, 0.05], [0.041, 0.0, 0.05], [0.0, 0.0, 0.05]])
    q = np.array([[0.041, 0.0, 0.05], [0.09, 0.0, 0.05], [0.01, 0.0, 0.05]])
    pairs = ContactPairs(p, q, np.array([-x, -x, -x]), np.array([x, x, x]))
    # the third: 10 mm wide, in the cavity, but no wider than the depth given
    np.testing.assert_array_equal(_spans_free_space(model, pairs, 0.012), [True, False, False])
    np.testing.assert_array_equal(_spans_free_space(model, pairs, 0.005), [True, False, True])
    full_scan = SimpleNamespace(origins=None)
    assert not _spans_free_space(full_scan, pairs, 0.012).any()


def test_one_view_of_a_kettle_pairs_no_lid_with_its_handle_top():
    """A kettle (a body 100 mm across, a handle arching over its lid) from one camera: the body's
    points give pairs that parity reads as material from the lid up to the handle's top (the cloud
    does not close below the lid), with the lid's normal pointing down into the body. None of them
    keeps its pads outside the body's fit."""
    import trimesh

    from benchmarks.cli import sense_cloud
    from planner.grasping.contacts import cloud_pairs
    from planner.grasping.plan import _jaws_outside

    body = trimesh.creation.cylinder(radius=0.05, height=0.09)
    body.apply_translation([0.0, 0.0, 0.045])
    arch = trimesh.creation.torus(major_radius=0.035, minor_radius=0.006)
    arch.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    arch.apply_translation([0.0, 0.0, 0.09])
    mesh = trimesh.boolean.union([body, arch], engine="manifold")
    flipped = 0
    for seed in range(2):
        cloud = sense_cloud(mesh, "depth", 5000, seed)
        model = planner.perceive(cloud.points, rng=0, origins=cloud.origins, support_z=cloud.support_z)
        part = max(model.parts, key=lambda p: len(p.points))
        pairs = cloud_pairs(part.points, model.points, 400, np.random.default_rng(0), max_width=0.081, mu=0.5)
        lid = (np.abs(pairs.p[:, 2] - 0.09) < 0.005) & (pairs.normal_p[:, 2] < -0.9) & (pairs.width > 0.012)
        flipped += int(lid.sum())
        assert not (_jaws_outside(model, part.index, pairs, 0.012) & lid).any()
    assert flipped > 0  # the failure the check is for happens on these views


def test_a_flat_bar_is_pinched_with_the_fingertips_on_the_table():
    """Pairs across a 20 mm bar 2 mm above the table (a 4 mm flat thing seen by a depth camera, whose
    table is the true one): every pad placement would put a fingertip through the table, so with
    ``table_tip`` off there is no candidate; with it, candidates from above whose hand's lowest box
    rests on the table and whose contacts lie at least ``table_tip`` from the pads' tips."""
    from dataclasses import replace

    from planner.grasping.candidates import SynthesisOptions, _hand_box_sets, approach_candidates
    from planner.grasping.contacts import ContactPairs

    xs = np.linspace(-0.05, 0.05, 6)
    p = np.column_stack([xs, np.full(6, -0.01), np.full(6, 0.002)])
    q = p + [0.0, 0.02, 0.0]
    pairs = ContactPairs(p, q, np.tile([0.0, -1.0, 0.0], (6, 1)), np.tile([0.0, 1.0, 0.0], (6, 1)))
    off = SynthesisOptions(table_tip=0.0)
    kw = {"handle_like": False, "part_diameter": 0.02}
    assert len(approach_candidates(pairs, SPEC, 0.0, opts=off, **kw)) == 0
    on = replace(off, table_tip=0.0015)
    cand = approach_candidates(pairs, SPEC, 0.0, opts=on, **kw)
    assert len(cand) >= 6
    approach = cand.rotation[:, :, 2]
    assert np.all(approach[:, 2] < 0.0)  # from above
    boxes = _hand_box_sets(SPEC, cand.width, on)  # (G, M, 2, 3), grasp frame
    corners = np.stack(np.meshgrid([0, 1], [0, 1], [0, 1], indexing="ij"), -1).reshape(-1, 3)
    pts = np.where(corners == 0, boxes[:, :, None, 0, :], boxes[:, :, None, 1, :])  # (G, M, 8, 3)
    heights = cand.origin[:, None, None, 2] + np.einsum("gj,gmkj->gmk", cand.rotation[:, 2, :], pts)
    np.testing.assert_allclose(heights.min(axis=(1, 2)), 0.0, atol=1e-6)  # resting on the table
    from_tip = (0.5 - cand.slide) * SPEC.pad_size[2]  # the contacts' distance from the pads' tips
    assert np.all(from_tip >= 0.0015 - 1e-9) and np.all(from_tip < on.tip_margin)
