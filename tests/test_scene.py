"""Tests of sim.scene: the compiled MjSpec scene, object inertia, the mocap weld, reset."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
import trimesh

from planner.errors import MeshError
from sim.scene import CONTACT, ContactSettings, build_scene, object_hulls

pytestmark = pytest.mark.menagerie

BOX = (0.05, 0.06, 0.08)


@pytest.fixture(scope="module")
def scene():
    box = trimesh.creation.box(BOX)
    return build_scene(box, "robotiq_2f85", hulls=[box])


def _step(scene, seconds):
    for _ in range(int(round(seconds / scene.model.opt.timestep))):
        mujoco.mj_step(scene.model, scene.data)


def test_options_survive_the_attach(scene):
    opt = scene.model.opt
    assert opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC
    assert opt.impratio == CONTACT.impratio
    assert opt.timestep == CONTACT.timestep
    assert opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST


def test_mass_and_inertia_from_volume_and_density(scene):
    a, b, c = BOX
    mass = 500.0 * a * b * c
    assert scene.object_mass == pytest.approx(mass)
    body = scene.object_body
    assert scene.model.body_mass[body] == pytest.approx(mass)
    expected = mass / 12 * np.array([b * b + c * c, a * a + c * c, a * a + b * b])
    np.testing.assert_allclose(np.sort(scene.model.body_inertia[body]), np.sort(expected), rtol=1e-6)


def test_mass_argument_overrides_density():
    box = trimesh.creation.box(BOX)
    sc = build_scene(box, "robotiq_2f85", hulls=[box], mass=0.2)
    assert sc.model.body_mass[sc.object_body] == pytest.approx(0.2)


def test_object_rests_on_the_table_by_its_bounds(scene):
    scene.reset()
    z0 = scene.pose_object[2]
    assert z0 == pytest.approx(BOX[2] / 2, abs=1e-3)
    _step(scene, 0.3)
    pose = scene.pose_object
    assert abs(pose[2] - z0) < 1e-3
    np.testing.assert_allclose(pose[3:], [1, 0, 0, 0], atol=1e-3)


def test_hand_follows_the_mocap_target_through_the_weld(scene):
    scene.reset()
    start = scene.pose_hand_base
    target = start.copy()
    target[:3] += [0.10, -0.05, -0.05]
    target[3:] = [np.cos(0.3), 0.0, np.sin(0.3), 0.0]  # 34 deg about y
    scene.set_hand_pose(target)
    _step(scene, 0.5)
    pose = scene.pose_hand_base
    assert np.linalg.norm(pose[:3] - target[:3]) < 0.002  # the eq.data trap would leave ~1 m
    assert abs(abs(pose[3:] @ target[3:]) - 1.0) < 1e-4


def test_gravity_compensated_hand_holds_still(scene):
    scene.reset()
    start = scene.pose_hand_base
    _step(scene, 1.0)
    assert np.linalg.norm(scene.pose_hand_base[:3] - start[:3]) < 0.001


def test_reset_restores_the_initial_state(scene):
    scene.reset()
    q0 = scene.data.qpos.copy()
    scene.set_hand_pose(np.array([0.1, 0.1, 0.3, 1, 0, 0, 0.0]))
    scene.scale_object_friction(0.5)
    _step(scene, 0.2)
    scene.reset()
    np.testing.assert_array_equal(scene.data.qpos, q0)
    np.testing.assert_array_equal(scene.data.qvel, 0.0)
    assert scene.model.geom_friction[scene.object_geoms][0, 0] == pytest.approx(CONTACT.object_friction[0])


def test_list_of_hulls_and_cameras():
    hulls = [trimesh.creation.box((0.04, 0.04, 0.04)), trimesh.creation.box((0.02, 0.02, 0.08))]
    sc = build_scene(hulls, "robotiq_2f85")
    assert sc.n_hulls == 2
    assert {sc.model.camera(i).name for i in range(sc.model.ncam)} >= {"front", "side", "top"}
    # The taller hull sets the resting height.
    assert sc.pose_object_rest[2] == pytest.approx(0.04, abs=1e-3)


def test_bad_objects_are_refused():
    with pytest.raises(MeshError, match="accepted"):
        object_hulls("mug.stl")
    with pytest.raises(MeshError):
        object_hulls([])
    with pytest.raises(MeshError, match="list of trimesh"):
        build_scene(trimesh.creation.box(BOX), "robotiq_2f85", hulls=trimesh.creation.box(BOX))
    with pytest.raises(MeshError, match="positive"):
        build_scene(trimesh.creation.box(BOX), "robotiq_2f85", hulls=[trimesh.creation.box(BOX)], mass=0.0)


def test_open_or_thin_visual_mesh_does_not_stop_the_scene():
    """The visual mesh carries no mass (the body's inertia is explicit): a sheet is a valid visual."""
    sheet = trimesh.Trimesh([[0, 0, 0], [0.05, 0, 0], [0, 0.05, 0], [0.05, 0.05, 0]], [[0, 1, 2], [1, 3, 2]])
    box = trimesh.creation.box(BOX)
    sc = build_scene(sheet, "robotiq_2f85", hulls=[box], mass=0.1)
    assert sc.n_hulls == 1 and sc.model.body_mass[sc.object_body] == pytest.approx(0.1)


def test_settings_change_the_compiled_model():
    sc = build_scene(
        trimesh.creation.box(BOX),
        "robotiq_2f85",
        hulls=[trimesh.creation.box(BOX)],
        settings=ContactSettings(cone="pyramidal", impratio=1.0, noslip_iterations=3),
    )
    assert sc.model.opt.cone == mujoco.mjtCone.mjCONE_PYRAMIDAL
    assert sc.model.opt.noslip_iterations == 3


def test_touch_sensors_agree_with_decoded_contacts():
    box = trimesh.creation.box((0.04, 0.04, 0.08))
    sc = build_scene(box, "robotiq_2f85", hulls=[box], mass=0.1)
    rest = sc.pose_object_rest
    # Hand base such that the grasp frame sits at the box centre, approach straight down.
    base = np.array([rest[0], rest[1], rest[2] + 0.15, 0.0, 1.0, 0.0, 0.0])
    sc.reset(base)
    np.testing.assert_array_equal(sc.touch_forces(), [0.0, 0.0])
    sc.binding.set_ctrl(sc.data, sc.hand.close())
    _step(sc, 0.6)
    sensed = sc.touch_forces()
    normal = sc.binding.pad_forces(sc.data, sc.object_geoms)
    assert (normal > 1.0).all()
    # The sensors report the net force (normal and friction) of each finger: at least the normal
    # force, and close to it when the box is only squeezed.
    assert (sensed >= normal - 1e-6).all()
    np.testing.assert_allclose(sensed, normal, rtol=0.2)


def test_daily_object_scene(monkeypatch, tmp_path):
    objects = pytest.importorskip("sim.objects")
    monkeypatch.setenv("GEONGRASP_CACHE", str(tmp_path))  # any CoACD run caches under tmp
    mug = objects.make_object("mug")
    sc = build_scene(mug, "robotiq_2f85")
    # the open body's wall sectors and floor, and the handle's CoACD hulls (at most the settings' 16)
    assert len(mug.parts[0].hulls) + 1 <= sc.n_hulls <= len(mug.parts[0].hulls) + 16
    lo = mug.mesh.bounds[0, 2]
    assert sc.pose_object_rest[2] == pytest.approx(-lo, abs=2e-3)  # resting by its bounds
    # the shell is made of its material: a ceramic mug of about a quarter of a kilogram, its own volume
    # times 2,300 kg/m^3 (the scene's default density of 500 would make it a 54 g mug)
    assert mug.material_density == objects.MATERIAL_DENSITY["mug"]
    assert sc.object_mass == pytest.approx(mug.material_density * mug.mesh.volume, rel=0.02)
    assert 0.2 < sc.object_mass < 0.3
    assert objects.make_object("hammer").material_density is None  # a solid standing in for the hollow rest
