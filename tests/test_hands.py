"""Tests of sim.hands: Menagerie loading, grasp frames, open/close, touch sensing."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from planner.errors import HandModelError
from sim.hands import HANDS, Robotiq2F85, load_hand
from sim.poses import quat_to_mat

pytestmark = pytest.mark.menagerie


def _free_hand(hand, gravity=False):
    """Compile a hand alone, file frame = world, for geometry checks."""
    spec = mujoco.MjSpec()
    if not gravity:
        spec.option.gravity = [0.0, 0.0, 0.0]
    child = hand.spec()
    for key in ("cone", "impratio"):
        setattr(child.option, key, getattr(spec.option, key))
    spec.attach(child, prefix="hand/", frame=spec.worldbody.add_frame())
    model = spec.compile()
    return model, mujoco.MjData(model)


def _settle(model, data, ctrl, seconds=1.0):
    data.ctrl[:] = ctrl
    for _ in range(int(seconds / model.opt.timestep)):
        mujoco.mj_step(model, data)
    mujoco.mj_forward(model, data)


def _pad_sites(model, data, hand):
    return np.array([data.site_xpos[model.site(f"hand/{b}_touch").id] for b in hand.pad_bodies])


def test_hands_listed_and_unknown_name_is_refused():
    assert {"robotiq_2f85", "wonik_allegro"} <= set(HANDS)
    with pytest.raises(HandModelError, match="accepted"):
        load_hand("hook")


def test_missing_model_names_menagerie_root(monkeypatch, tmp_path):
    monkeypatch.setenv("MENAGERIE_ROOT", str(tmp_path))  # a folder without the models
    with pytest.raises(HandModelError, match="MENAGERIE_ROOT"):
        load_hand("robotiq_2f85")


def test_unset_root_offline_names_menagerie_root(monkeypatch, tmp_path):
    monkeypatch.delenv("MENAGERIE_ROOT", raising=False)
    monkeypatch.setenv("MENAGERIE_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setenv("MENAGERIE_BASE_URL", (tmp_path / "nowhere").as_uri())  # download fails at once
    with pytest.raises(HandModelError, match="MENAGERIE_ROOT is not set"):
        load_hand("robotiq_2f85")


def test_2f85_aperture_axes_and_grasp_centre():
    hand = load_hand("robotiq_2f85")
    model, data = _free_hand(hand)
    _settle(model, data, hand.open())
    pads_open = _pad_sites(model, data, hand)
    # Pad faces: the touch sites sit at the pad box centres, 4 mm behind the faces (box half thickness).
    gap_open = np.linalg.norm(pads_open[0] - pads_open[1]) - 2 * 0.004
    assert gap_open == pytest.approx(hand.max_aperture, abs=0.003)
    closing = (pads_open[1] - pads_open[0]) / np.linalg.norm(pads_open[1] - pads_open[0])
    assert abs(closing @ hand.closing_axis) > 0.99
    assert abs(closing @ hand.approach_axis) < 0.05
    # At a 60 mm aperture the pads' midpoint is the grasp centre (within 5 mm).
    _settle(model, data, np.array([80.0]))
    pads = _pad_sites(model, data, hand)
    assert np.linalg.norm(pads[0] - pads[1]) - 0.008 == pytest.approx(0.06, abs=0.01)
    np.testing.assert_allclose(pads.mean(axis=0), hand.pose_grasp_in_base[:3], atol=0.005)
    # Closing narrows the gap to near zero.
    _settle(model, data, hand.close())
    pads = _pad_sites(model, data, hand)
    assert np.linalg.norm(pads[0] - pads[1]) - 0.008 < 0.005


def test_allegro_synergy_closes_fingertips_towards_grasp_centre():
    hand = load_hand("wonik_allegro")
    model, data = _free_hand(hand)
    assert len(hand.open()) == model.nu == 16
    _settle(model, data, hand.open())
    spread_open = np.linalg.norm(_pad_sites(model, data, hand) - hand.pose_grasp_in_base[:3], axis=1)
    _settle(model, data, hand.close())
    tips = _pad_sites(model, data, hand)
    spread_closed = np.linalg.norm(tips - hand.pose_grasp_in_base[:3], axis=1)
    assert spread_closed.mean() < 0.6 * spread_open.mean()
    # The closed fingertips lie in front of the palm (+z, the approach side).
    assert (tips[:, 2] > 0.02).all()


def test_allegro_grasp_frame_is_between_thumb_and_fingers():
    """Where the closing thumb and fingers meet an object 5-7 cm wide: the grasp centre lies midway
    between the thumb tip and the fingertips' centroid, and +x points from the thumb to the fingers."""
    hand = load_hand("wonik_allegro")
    model, data = _free_hand(hand)
    for closure in (0.8, 0.9):  # thumb-to-fingers gaps of ~70 and ~47 mm
        mujoco.mj_resetData(model, data)
        _settle(model, data, hand._targets(closure), 2.0)
        tips = _pad_sites(model, data, hand)
        fingers, thumb = tips[:3].mean(axis=0), tips[3]
        np.testing.assert_allclose((fingers + thumb) / 2, hand.pose_grasp_in_base[:3], atol=0.006)
        # In the palm plane (the frame's x-y; the thumb also dips toward the palm as it closes).
        direction = (fingers - thumb) - ((fingers - thumb) @ hand.approach_axis) * hand.approach_axis
        direction /= np.linalg.norm(direction)
        assert direction @ hand.closing_axis > np.cos(np.deg2rad(5.0)), (closure, direction)
    assert abs(hand.approach_axis @ hand.closing_axis) < 1e-12


def _squeeze_scene(hand_name, obj_size):
    """The hand fixed in the world with a free box at its grasp centre, no gravity."""
    hand = load_hand(hand_name)
    spec = mujoco.MjSpec()
    spec.option.gravity = [0.0, 0.0, 0.0]
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.impratio = 10
    child = hand.spec()
    for key in ("cone", "impratio"):
        setattr(child.option, key, getattr(spec.option, key))
    base = spec.worldbody.add_body(name="hand_base")
    spec.attach(child, prefix="hand/", frame=base.add_frame())
    box = spec.worldbody.add_body(name="box", pos=hand.pose_grasp_in_base[:3])
    box.add_freejoint()
    geom = box.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=np.asarray(obj_size) / 2)
    geom.mass = 0.1
    model = spec.compile()
    return hand, model, mujoco.MjData(model)


def test_2f85_touch_sensing_zero_when_open_positive_when_squeezing():
    hand, model, data = _squeeze_scene("robotiq_2f85", [0.04, 0.03, 0.03])
    binding = hand.bind(model, "hand/", "hand_base")
    box_geoms = model.geom_bodyid == model.body("box").id
    _settle(model, data, hand.open(), 0.2)
    np.testing.assert_array_equal(binding.pad_forces(data, box_geoms), [0.0, 0.0])
    _settle(model, data, hand.close(), 1.0)
    forces = binding.pad_forces(data, box_geoms)
    assert (forces > 1.0).all()
    # Equal and opposite squeeze: the two pads carry the same normal force (within 10 %).
    assert forces[0] == pytest.approx(forces[1], rel=0.1)
    # Only the box is counted when asked: an empty mask gives zero.
    np.testing.assert_array_equal(binding.pad_forces(data, np.zeros(model.ngeom, bool)), [0.0, 0.0])


def test_allegro_reports_fingertip_contacts_on_an_object():
    hand, model, data = _squeeze_scene("wonik_allegro", [0.05, 0.05, 0.05])
    binding = hand.bind(model, "hand/", "hand_base")
    box_geoms = model.geom_bodyid == model.body("box").id
    # Without gravity or support the box is squeezed out in the end: watch the closing itself.
    data.ctrl[:] = hand.close()
    touching = []
    for _ in range(250):
        mujoco.mj_step(model, data)
        touching.append(np.count_nonzero(binding.pad_forces(data, box_geoms) > 0.5))
    assert touching[0] == 0
    assert max(touching) >= 3  # fingers and thumb on the box


def test_spec_is_fresh_and_gravity_compensated():
    hand = Robotiq2F85()
    a, b = hand.spec(), hand.spec()
    assert a is not b
    assert all(body.gravcomp == 1.0 for body in a.bodies if body.name)
    model, _ = _free_hand(hand, gravity=True)
    hand_bodies = [i for i in range(model.nbody) if model.body(i).name.startswith("hand/")]
    np.testing.assert_array_equal(model.body_gravcomp[hand_bodies], 1.0)


@pytest.mark.parametrize("name", ["robotiq_2f85", "umi_gripper"])
@pytest.mark.parametrize("opening", [0.075, 0.045, 0.012])
def test_preshape_opens_the_pads_as_far_as_asked(name, opening):
    """``preshape`` maps an opening to ctrl through a measured table; ``joint_state`` is the shape the
    fingers rest in. The pads' faces, measured on the model in that shape, are the opening apart (the
    2F-85's ctrl is rounded towards open: at most 0.37 mm wider; the UMI's joints' friction loss leaves
    its fingers within 0.2 mm of the table)."""
    from sim.hand_geometry import _geom_vertices

    hand = load_hand(name)
    m = hand.spec().compile()
    d = mujoco.MjData(m)
    for joint, qpos in hand.joint_state(hand.preshape(opening)):
        adr = m.jnt_qposadr[m.joint(joint).id]
        d.qpos[adr : adr + len(qpos)] = qpos
    mujoco.mj_forward(m, d)
    closing = quat_to_mat(hand.pose_grasp_in_base[3:])[:, 0]
    faces = []
    for body in hand.pad_bodies:
        x = np.vstack([
            _geom_vertices(m, d, g) for g in range(m.ngeom)
            if m.geom_bodyid[g] == m.body(body).id and (m.geom_contype[g] or m.geom_conaffinity[g])
        ]) @ closing  # fmt: skip
        faces.append(x)
    left, right = sorted(faces, key=np.mean)
    gap = float(right.min() - left.max())
    assert opening - 2e-4 <= gap <= opening + 6e-4


def test_a_scene_reset_in_a_preshape_holds_it_and_a_dexterous_hand_opens_fully():
    import trimesh

    from sim.scene import build_scene

    scene = build_scene(trimesh.creation.box([0.04, 0.04, 0.04]), "robotiq_2f85")
    scene.reset(None, scene.hand.preshape(0.03))
    sites = scene.binding.site_ids
    before = np.linalg.norm(np.subtract(*scene.data.site_xpos[sites]))
    for _ in range(150):
        mujoco.mj_step(scene.model, scene.data)
    after = np.linalg.norm(np.subtract(*scene.data.site_xpos[sites]))
    assert after == pytest.approx(before, abs=3e-4)
    scene.reset()
    assert np.linalg.norm(np.subtract(*scene.data.site_xpos[sites])) - before == pytest.approx(
        0.055, abs=1.5e-3
    )
    allegro = load_hand("wonik_allegro")
    np.testing.assert_array_equal(allegro.preshape(0.03), allegro.open())


def test_the_planned_hands_are_those_with_a_gripper_spec():
    """``PLANNED_HANDS`` (named in the error a four-finger hand gets from ``plan`` and ``bench``) are
    exactly the hands whose pads make a ``GripperSpec``."""
    from planner.errors import HandModelError
    from sim.hands import HANDS, PLANNED_HANDS, load_hand

    planned = []
    for name in HANDS:
        try:
            load_hand(name).gripper_spec()
        except HandModelError as exc:
            assert "the planner plans for" in str(exc)
        else:
            planned.append(name)
    assert tuple(planned) == PLANNED_HANDS
