"""Tests of sim.executor (and sim.render): scripted grasps that must lift and grasps that must fail."""

from __future__ import annotations

import json
import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is imported, for the render test

import mujoco
import numpy as np
import pytest

from benchmarks.bench_trial import OBJECT_SIM, REAL_GRASPS, SCRIPTED, scene_for
from planner.errors import InputError, SimulationError
from sim.executor import TASKS, TrialSettings, grasp_pose, run_trial
from sim.poses import quat_to_mat, relative_poses
from sim.scene import build_scene

pytestmark = pytest.mark.menagerie

GRASP = {g.name: g for g in SCRIPTED + REAL_GRASPS}


@pytest.fixture(scope="module")
def box_scene():
    return scene_for("box")


@pytest.fixture(scope="module")
def cylinder_scene():
    return scene_for("cylinder")


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_box_top_grasp_lifts_in_every_seed(box_scene, seed):
    r = run_trial(None, None, GRASP["box_top"].pose, "lift", seed, scene=box_scene)
    assert r.error is None
    assert r.lifted and r.task_success
    assert r.object_pos[-1, 2] - box_scene.pose_object_rest[2] > 0.10


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_cylinder_side_grasp_lifts_in_every_seed(cylinder_scene, seed):
    r = run_trial(None, None, GRASP["cylinder_side"].pose, "lift", seed, scene=cylinder_scene)
    assert r.lifted and r.task_success


def test_a_hand_preshaped_to_the_grasp_lifts_and_starts_in_that_shape(box_scene):
    """The box is 50 mm across: the hand approaches with its pads 70 mm apart (ctrl ~45, not 0)."""
    seen = {}

    def pads(name, sc):
        if name == "start":
            seen["ctrl"] = sc.data.ctrl[sc.binding.actuator_ids].copy()
            a, b = (sc.data.site_xpos[i] for i in sc.binding.site_ids)
            seen["gap"] = float(np.linalg.norm(a - b))

    r = run_trial(None, None, GRASP["box_top"].pose, "lift", 0, scene=box_scene, on_phase=pads, opening=0.07)
    assert r.lifted and r.task_success and r.error is None
    assert seen["ctrl"][0] == box_scene.hand.preshape(0.07)[0] > 30
    wide = {}
    run_trial(None, None, GRASP["box_top"].pose, "lift", 0, scene=box_scene, on_phase=lambda n, sc: (
        wide.setdefault("gap", float(np.linalg.norm(np.subtract(*sc.data.site_xpos[sc.binding.site_ids]))))
        if n == "start" else None))  # fmt: skip
    assert wide["gap"] - seen["gap"] == pytest.approx(0.085 - 0.07, abs=1.5e-3)  # pad centres' distance


def test_grasp_in_empty_air_fails_early(box_scene):
    ok = run_trial(None, None, GRASP["box_top"].pose, "lift", 0, scene=box_scene)
    r = run_trial(None, None, GRASP["empty_air"].pose, "lift", 0, scene=box_scene)
    assert not r.lifted and not r.task_success and r.error is None
    assert r.max_pad_force_n == 0.0
    assert r.sim_steps < 0.6 * ok.sim_steps  # no hold for a grasp that lifted nothing


def test_grasp_that_misses_the_object_fails(cylinder_scene):
    r = run_trial(None, None, GRASP["miss_beside"].pose, "lift", 0, scene=cylinder_scene)
    assert not r.lifted and not r.task_success
    assert abs(r.object_pos[-1, 2] - cylinder_scene.pose_object_rest[2]) < 0.01


@pytest.mark.parametrize("task", ["pour", "place"])
def test_box_pour_and_place_succeed(box_scene, task):
    r = run_trial(None, None, GRASP["box_top"].pose, task, 0, scene=box_scene)
    assert r.lifted and r.task_success, r.phases


def test_place_off_the_table_fails(box_scene):
    # Carried 60 cm, past the table's edge (40 cm): the object is released in the air and falls.
    off_table = TrialSettings(place_offset=0.6)
    r = run_trial(None, None, GRASP["box_top"].pose, "place", 0, scene=box_scene, settings=off_table)
    assert r.lifted and not r.task_success


def test_slip_of_a_firm_100g_grasp_stays_under_2mm(box_scene):
    r = run_trial(None, None, GRASP["box_top"].pose, "lift", 3, scene=box_scene)
    assert r.task_success
    assert r.slip_mm < 2.0


def test_same_seed_same_result_other_seed_other_result(box_scene):
    a = run_trial(None, None, GRASP["box_top"].pose, "lift", 7, scene=box_scene)
    b = run_trial(None, None, GRASP["box_top"].pose, "lift", 7, scene=box_scene)
    c = run_trial(None, None, GRASP["box_top"].pose, "lift", 8, scene=box_scene)
    da, db = a.to_dict(), b.to_dict()
    da.pop("wall_ms"), db.pop("wall_ms")
    assert da == db
    np.testing.assert_array_equal(a.object_pos, b.object_pos)
    np.testing.assert_array_equal(a.pad_forces, b.pad_forces)
    assert not np.array_equal(a.object_pos, c.object_pos)


def test_to_dict_has_the_design_names_and_is_json(box_scene):
    r = run_trial(None, None, GRASP["box_top"].pose, "lift", 0, scene=box_scene)
    d = json.loads(json.dumps(r.to_dict(series=True)))
    for key in ("lifted", "task_success", "slip_mm", "penetration_mm", "sim_steps", "wall_ms", "error"):
        assert key in d
    assert [p["name"] for p in d["phases"]] == ["pregrasp", "approach", "close", "lift", "hold_shake"]
    assert len(d["series"]["t_s"]) == len(d["series"]["pad_forces"]) == len(r.times_s)
    assert r.sim_steps == r.phases[-1].end_step


def test_penetration_of_a_pose_inside_the_object(box_scene):
    # A 120 mm wide box is wider than the 85 mm aperture: the open pads start inside it.
    import trimesh

    mesh = trimesh.creation.box([0.12, 0.05, 0.08])
    wide = build_scene(mesh, "robotiq_2f85", hulls=[mesh], mass=0.1)
    r = run_trial(None, None, GRASP["box_top"].pose, "lift", 0, scene=wide)
    assert r.penetration_mm > 5.0
    assert not r.lifted
    clean = run_trial(None, None, GRASP["box_top"].pose, "lift", 0, scene=box_scene)
    assert clean.penetration_mm == 0.0


def test_unstable_simulation_is_recorded_not_raised(box_scene, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo writes its warning log, MUJOCO_LOG.TXT, to the working directory

    def poison(name, scene):
        if name == "start":
            scene.data.qvel[scene.object_dof] = np.nan

    r = run_trial(None, None, GRASP["box_top"].pose, "lift", 0, scene=box_scene, on_phase=poison)
    assert r.error is not None and "unstable" in r.error
    assert not r.lifted and not r.task_success


def test_a_fast_spin_of_a_small_object_is_not_an_unstable_simulation(box_scene, tmp_path, monkeypatch):
    """A spin of 60 rad/s (the joint velocity vector's norm over 50) moves the box's points at a few m/s:
    a light object turning out of the pads, judged by what it does, not an instability. (The box is
    dropped from 30 cm with the spin: on the table, friction stops a spin within a step.)"""
    monkeypatch.chdir(tmp_path)

    def spin(name, scene):
        if name == "start":
            scene.data.qpos[scene.object_qpos + 2] += 0.3
            scene.data.qvel[scene.object_dof + 3 : scene.object_dof + 6] = [0.0, 0.0, 60.0]

    r = run_trial(None, None, GRASP["box_top"].pose, "lift", 0, scene=box_scene, on_phase=spin)
    assert r.error is None


def test_bad_inputs_are_refused(box_scene):
    with pytest.raises(InputError, match="accepted"):
        run_trial(None, None, GRASP["box_top"].pose, "throw", scene=box_scene)
    with pytest.raises(InputError, match="7 finite"):
        run_trial(None, None, [0, 0, 0], "lift", scene=box_scene)
    with pytest.raises(InputError, match="unit length"):
        run_trial(None, None, [0, 0, 0, 0, 0, 0, 0], "lift", scene=box_scene)
    with pytest.raises(InputError, match="unit length"):  # an unnormalised quaternion is a mistake
        run_trial(None, None, [0, 0, 0.1, 0.7, 0, 0, 0], "lift", scene=box_scene)
    with pytest.raises(InputError, match="metres"):
        run_trial(None, None, [0, 0, 50.0, 1, 0, 0, 0], "lift", scene=box_scene)
    with pytest.raises(InputError, match="parallel"):
        grasp_pose([0, 0, 0], [0, 0, 1], [0, 0, 2])
    with pytest.raises(InputError, match="7 numbers"):
        run_trial(None, None, "0 0 0.1 1 0 0 0", "lift", scene=box_scene)
    for bad in (
        {"control_steps": 0},
        {"lift_speed": 0.0},
        {"hold_s": float("nan")},
        {"friction_jitter": 1.0},
    ):
        with pytest.raises(InputError, match="TrialSettings: bad " + next(iter(bad))):
            TrialSettings(**bad)
    for seed in (-1, None, 1.5):
        with pytest.raises(InputError, match="seed"):
            run_trial(None, None, GRASP["box_top"].pose, "lift", seed, scene=box_scene)
    for opening in (0.0, -0.01, float("nan"), True, "0.05"):
        with pytest.raises(InputError, match="opening"):
            run_trial(None, None, GRASP["box_top"].pose, "lift", 0, scene=box_scene, opening=opening)


def test_grasp_pose_axes():
    p = grasp_pose([0.1, 0.2, 0.3], [0, 0, -1], [0, 1, 0.5])
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, p[3:])
    mat = mat.reshape(3, 3)
    np.testing.assert_allclose(mat[:, 2], [0, 0, -1], atol=1e-12)
    np.testing.assert_allclose(mat[:, 0], [0, 1, 0], atol=1e-12)  # made orthogonal to the approach
    np.testing.assert_allclose(p[:3], [0.1, 0.2, 0.3])


def test_relative_poses_match_mujoco():
    rng = np.random.default_rng(0)

    def rand_pose():
        q = rng.normal(size=4)
        return np.concatenate([rng.normal(size=3), q / np.linalg.norm(q)])

    frames = np.array([rand_pose() for _ in range(5)])
    bodies = np.array([rand_pose() for _ in range(5)])
    pos, quat = relative_poses(frames, bodies)
    for f, b, p, q in zip(frames, bodies, pos, quat, strict=True):
        fp, fq = np.zeros(3), np.zeros(4)
        mujoco.mju_negPose(fp, fq, f[:3], f[3:])
        rp, rq = np.zeros(3), np.zeros(4)
        mujoco.mju_mulPose(rp, rq, fp, fq, b[:3], b[3:])
        np.testing.assert_allclose(p, rp, atol=1e-12)
        assert abs(abs(q @ rq) - 1.0) < 1e-12


def test_render_trial_writes_three_frames(box_scene, tmp_path):
    from sim.render import render_trial

    try:
        r, path = render_trial(
            None, None, GRASP["box_top"].pose, "lift", tmp_path / "t.png", scene=box_scene, size=(160, 120)
        )
    except SimulationError as err:  # no OpenGL on this machine; any other error is a failure
        pytest.skip(f"offscreen rendering unavailable: {err}")
    from PIL import Image

    img = np.asarray(Image.open(path))
    assert img.shape == (120, 3 * 160 + 8, 3)
    start, grasp, end = img[:, :160], img[:, 164:324], img[:, 328:]
    assert np.abs(start.astype(int) - end.astype(int)).mean() > 1.0  # the object moved
    assert np.abs(start.astype(int) - grasp.astype(int)).mean() > 0.1
    assert r.task_success


@pytest.mark.skipif(not OBJECT_SIM.is_dir(), reason="real meshes (../shared/objects/object_sim) absent")
def test_hammer_by_its_handle_lifts():
    sc = scene_for("hammer")
    r = run_trial(None, None, GRASP["hammer_handle"].pose, "lift", 0, scene=sc)
    assert r.lifted and r.task_success and r.slip_mm < 5.0


@pytest.mark.slow
@pytest.mark.skipif(not OBJECT_SIM.is_dir(), reason="real meshes (../shared/objects/object_sim) absent")
@pytest.mark.parametrize("grasp", REAL_GRASPS, ids=lambda g: g.name)
def test_hand_picked_real_grasps(grasp):
    # Each expected outcome must come out in at least two of three seeds: some of these grasps sit at
    # the edge of a task (the curved banana, held across its middle, pivots 40-55 deg in the hand while
    # carried under every contact setting of bench_trial's slip table, and whether one seed's placed
    # banana comes to rest within the 0.3 s settle flips with the solver's noslip iterations).
    sc = scene_for(grasp.obj)
    for task in TASKS:
        results = [run_trial(None, None, grasp.pose, task, seed, scene=sc) for seed in range(3)]
        assert all(r.error is None for r in results)
        if grasp.expect[task] is not None:
            hits = sum(r.task_success == grasp.expect[task] for r in results)
            assert hits >= 2, (task, [r.phases for r in results if r.task_success != grasp.expect[task]])


def test_allegro_top_grasp_of_the_box_lifts_with_fingertip_contacts():
    sc = scene_for("box", hand="wonik_allegro")
    r = run_trial(None, None, grasp_pose([0, 0, 0.0], [0, 0, -1], [1, 0, 0]), "lift", 0, scene=sc)
    assert r.lifted and r.task_success
    held = r.pad_forces[-1] > 0.2
    assert held.sum() >= 2 and held[3]  # the thumb and at least one finger


@pytest.mark.parametrize("task", TASKS)
def test_umi_top_grasp_of_the_box_does_every_task_with_both_fingers(task):
    """The UMI's fingers reach 78 mm past its grasp centre: a top grasp 42 mm above the box's base
    (2F-85 grasps sit lower) keeps them off the table; both finger holders carry the box."""
    sc = scene_for("box", hand="umi_gripper")
    r = run_trial(None, None, grasp_pose([0, 0, 0.042], [0, 0, -1], [1, 0, 0]), task, 0, scene=sc)
    assert r.error is None
    assert r.lifted and r.task_success, r.phases
    if task != "place":  # a placed box is released
        assert (r.pad_forces[-1] > 0.2).all()


@pytest.mark.skipif(not OBJECT_SIM.is_dir(), reason="real meshes (../shared/objects/object_sim) absent")
def test_the_umi_lifts_the_real_knife_on_its_fingertips():
    """The knife lies 20 mm high: the UMI's plan pinches it with the contacts near the fingertips
    (``SynthesisOptions.tip_margin``; without them, and without ``table_tip``, it has no grasp at
    all), and the grasp lifts it."""
    import planner
    from benchmarks.bench_trial import real_mesh
    from benchmarks.cli import DEFAULT_KB
    from sim.hands import load_hand
    from sim.sensors import SENSORS

    hand = load_hand("umi_gripper")
    spec = hand.gripper_spec()
    points = SENSORS["laser"](real_mesh("knife"), 5000, rng=0).points
    plan = planner.plan(points, "lift", DEFAULT_KB, spec, rng=0, top_k=1)
    assert plan.grasps, plan.reason
    g = plan.grasps[0]
    frame = quat_to_mat(g.pose[3:])
    z = ((np.asarray(g.contacts) - g.pose[:3]) @ frame)[:, 2]
    assert np.all(z > spec.pad_center_z(g.width) + 0.45 * spec.pad_size[2])  # past the 0.4 slide
    bare = planner.SynthesisOptions(tip_margin=None, table_tip=0.0)
    without = planner.plan(points, "lift", DEFAULT_KB, spec, rng=0, top_k=1, options=bare)
    assert not without.grasps and "through the table" in without.reason
    sc = scene_for("knife", hand="umi_gripper")
    results = [run_trial(None, None, g.pose, "lift", seed, scene=sc, opening=g.opening) for seed in range(2)]
    assert all(r.lifted and r.task_success for r in results), [r.phases for r in results]


def test_validate_pose_renormalises_rounded_quaternions_only():
    from sim.executor import validate_pose

    pose = validate_pose([0.0, 0.0, 0.1, 0.707, 0.0, 0.707, 0.0])  # printed with 3 decimals
    assert np.isclose(np.linalg.norm(pose[3:]), 1.0)
    with pytest.raises(InputError, match="unit length"):
        validate_pose([0.0, 0.0, 0.1, 1.0, 0.0, 0.0, 0.2])
