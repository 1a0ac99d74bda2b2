"""The gripper spec: the shipped 2F-85 against its Menagerie model, JSON files, tables, mirror symmetry."""

from __future__ import annotations

import dataclasses
import json

import mujoco
import numpy as np
import pytest

from planner.errors import FileFormatError, HandModelError, InputError
from planner.grasping.gripper import SCHEMA, GripperSpec
from sim.hands import GRIPPER_SPECS_DIR

#: Shipped and measured specs agree to this (m): the spec's JSON keeps micrometres, and the physics
#: settles the linkage to well under a tenth of a millimetre.
MEASURE_ATOL = 5e-4
#: The hand's collision vertices lie inside the spec's boxes to this (m), at openings between the
#: table's rows too (the boxes are interpolated there).
COVER_ATOL = 5e-4

SHIPPED = GRIPPER_SPECS_DIR / "robotiq_2f85.json"
#: The two-pad hands whose specs are shipped.
PARALLEL_JAWS = ("robotiq_2f85", "umi_gripper")


@pytest.fixture(scope="module")
def spec() -> GripperSpec:
    return GripperSpec.load(SHIPPED)


def small_spec(**changes) -> GripperSpec:
    """A two-row spec with one finger box and one palm box (m)."""
    fields = dict(
        name="toy",
        openings=[0.0, 0.08],
        pad_z=[0.01, -0.01],
        pad_size=[0.008, 0.02, 0.04],
        finger_boxes=[
            [[[0.0, -0.01, -0.01], [0.008, 0.01, 0.03]]],
            [[[0.04, -0.01, -0.03], [0.048, 0.01, 0.01]]],
        ],
        palm_boxes=[[[-0.05, -0.04, -0.1], [0.05, 0.04, -0.05]]],
        friction=0.8,
        torsional_friction=0.004,
    )
    fields.update(changes)
    return GripperSpec(**fields)


# ------------------------------------------------------------------------------ the 2F-85 itself


@pytest.mark.menagerie
@pytest.mark.parametrize("name", PARALLEL_JAWS)
def test_shipped_spec_equals_the_one_measured_on_the_menagerie_model(name):
    from sim.hands import load_hand

    hand = load_hand(name)
    spec = GripperSpec.load(GRIPPER_SPECS_DIR / f"{name}.json")
    measured = hand.gripper_spec(measure=True)
    shipped = hand.gripper_spec()
    assert shipped.name == measured.name == name
    assert measured.openings.shape == shipped.openings.shape
    assert measured.finger_boxes.shape == shipped.finger_boxes.shape
    assert measured.palm_boxes.shape == shipped.palm_boxes.shape
    for field in ("openings", "pad_z", "pad_size", "finger_boxes", "palm_boxes"):
        np.testing.assert_allclose(
            getattr(measured, field), getattr(shipped, field), rtol=0, atol=MEASURE_ATOL, err_msg=field
        )
        np.testing.assert_array_equal(getattr(shipped, field), getattr(spec, field))  # the file it ships
    assert measured.friction == pytest.approx(shipped.friction, abs=1e-9)
    assert measured.torsional_friction == pytest.approx(shipped.torsional_friction, abs=1e-9)


def test_umi_opening_and_fingers_are_the_model_values():
    # Model (umi_gripper.xml): inner faces at x = +-41.7 mm, each finger travels 0..50 mm of which the
    # spring leaves 41.7; the holder and finger hulls span y 45..201 mm, the body's front is y 67.7 mm.
    spec = GripperSpec.load(GRIPPER_SPECS_DIR / "umi_gripper.json")
    assert spec.max_opening == pytest.approx(0.0834, abs=5e-4)
    assert spec.min_opening == pytest.approx(0.0, abs=5e-4)
    np.testing.assert_allclose(spec.pad_size[1:], [0.038, 0.1563], rtol=0, atol=5e-4)
    np.testing.assert_allclose(spec.pad_z, 0.0, rtol=0, atol=5e-4)  # a rail: the pads do not rise
    assert spec.finger_length == pytest.approx(0.2013 - 0.0677, abs=1e-3)
    assert spec.friction == pytest.approx(1.0) and spec.torsional_friction == pytest.approx(0.005)


def test_2f85_opening_and_pad_size_are_the_datasheet_and_model_values(spec):
    # Datasheet: 85 mm stroke, closes fully. Model (2f85.xml): pad boxes 2 x (22 x 8 x 18.75) mm stacked.
    assert spec.max_opening == pytest.approx(0.085, abs=5e-4)
    assert spec.min_opening == pytest.approx(0.0, abs=5e-4)
    np.testing.assert_allclose(spec.pad_size, [0.008, 0.022, 0.0375], rtol=0, atol=1e-4)
    pad = spec.finger_boxes[:, 0]  # box 0 is the pad, at every opening
    np.testing.assert_allclose(pad[:, 1, 1:] - pad[:, 0, 1:], np.broadcast_to([0.022, 0.0375], (len(pad), 2)),
                               rtol=0, atol=5e-4)  # fmt: skip
    # the table is consistent: the pad faces are opening / 2 from the centre, pad_z is the pads' centre
    open_rows = spec.openings > 0
    np.testing.assert_allclose(pad[open_rows, 0, 0], 0.5 * spec.openings[open_rows], rtol=0, atol=5e-5)
    np.testing.assert_allclose(0.5 * (pad[:, 0, 2] + pad[:, 1, 2]), spec.pad_z, rtol=0, atol=5e-5)
    # the pads rise as they close (four-bar linkage), and an object can enter 5-7 cm between the fingers
    assert spec.pad_z[0] - spec.pad_z[-1] == pytest.approx(0.0131, abs=1e-3)
    assert 0.05 < spec.finger_length < 0.07
    assert spec.friction == pytest.approx(0.6) and spec.torsional_friction == pytest.approx(0.005)


def _collision_vertices_in_grasp_frame(hand, s: float):
    """(V, 3) collision vertices of the hand at actuator fraction s (0 open, 1 closed), the pad
    vertices of the +x pad, and the opening between the pad faces, grasp frame, metres."""
    from sim.hand_geometry import _geom_vertices, _settle
    from sim.poses import quat_to_mat

    m = hand.spec().compile()
    m.opt.gravity[:] = 0.0
    d = mujoco.MjData(m)
    _settle(m, d, (1.0 - s) * hand.open() + s * hand.close())
    rot, origin = quat_to_mat(hand.pose_grasp_in_base[3:]), hand.pose_grasp_in_base[:3]
    pads = [m.body(name).id for name in hand.pad_bodies]
    verts, pad_verts = [], {p: [] for p in pads}
    for g in range(m.ngeom):
        if not (m.geom_contype[g] or m.geom_conaffinity[g]):
            continue
        v = _geom_vertices(m, d, g)
        if v is None:
            continue
        v = (v - origin) @ rot
        verts.append(v)
        if m.geom_bodyid[g] in pad_verts:
            pad_verts[m.geom_bodyid[g]].append(v)
    left, right = sorted((np.vstack(v) for v in pad_verts.values()), key=lambda v: v[:, 0].mean())
    return np.vstack(verts), right, float(right[:, 0].min() - left[:, 0].max())


@pytest.mark.menagerie
@pytest.mark.parametrize("name", PARALLEL_JAWS)
@pytest.mark.parametrize("s", [0.23, 0.64])  # between the table's rows
def test_spec_boxes_cover_the_hand_model_at_the_opening_it_is_at(name, s):
    from sim.hands import load_hand

    hand = load_hand(name)
    spec = GripperSpec.load(GRIPPER_SPECS_DIR / f"{name}.json")
    verts, right_pad, width = _collision_vertices_in_grasp_frame(hand, s)
    assert 0.01 < width < 0.08
    boxes = spec.hand_boxes(width)
    outside = np.maximum(boxes[None, :, 0] - verts[:, None], 0) + np.maximum(
        verts[:, None] - boxes[None, :, 1], 0
    )
    assert np.linalg.norm(outside, axis=2).min(axis=1).max() < COVER_ATOL
    # and the pad is where the spec says, tightly (its face is where the contacts go)
    pad = boxes[0]
    np.testing.assert_allclose(right_pad.min(axis=0), pad[0], rtol=0, atol=COVER_ATOL)
    np.testing.assert_allclose(right_pad.max(axis=0), pad[1], rtol=0, atol=COVER_ATOL)
    middle = 0.5 * (right_pad[:, 2].min() + right_pad[:, 2].max())
    assert float(spec.pad_center_z(width)) == pytest.approx(middle, abs=COVER_ATOL)


@pytest.mark.menagerie
def test_a_four_fingered_hand_is_refused_by_measure_gripper_spec():
    from sim.hand_geometry import measure_gripper_spec
    from sim.hands import load_hand

    allegro = load_hand("wonik_allegro")
    with pytest.raises(HandModelError, match="two-pad .* 4 fingertips"):
        measure_gripper_spec(allegro)
    with pytest.raises(HandModelError, match="4 fingertips"):
        allegro.gripper_spec()  # nothing shipped for it: it measures, and refuses


# ------------------------------------------------------------------------------ tables and symmetry


def test_interpolation_at_the_table_openings_returns_the_table_rows(spec):
    np.testing.assert_allclose(spec.finger_boxes_at(spec.openings), spec.finger_boxes, rtol=0, atol=1e-12)
    np.testing.assert_allclose(spec.pad_center_z(spec.openings), spec.pad_z, rtol=0, atol=1e-12)
    for k in range(len(spec.openings)):
        np.testing.assert_allclose(spec.finger_boxes_at(float(spec.openings[k])), spec.finger_boxes[k],
                                   rtol=0, atol=1e-12)  # fmt: skip
    mid = 0.5 * (spec.openings[:-1] + spec.openings[1:])
    halfway = 0.5 * (spec.finger_boxes[:-1] + spec.finger_boxes[1:])
    np.testing.assert_allclose(spec.finger_boxes_at(mid), halfway, rtol=0, atol=1e-12)
    np.testing.assert_allclose(
        spec.pad_center_z(mid), 0.5 * (spec.pad_z[:-1] + spec.pad_z[1:]), rtol=0, atol=1e-12
    )
    # outside the table: the end rows (the hand cannot open wider or close further)
    np.testing.assert_allclose(spec.finger_boxes_at(0.2), spec.finger_boxes[-1], rtol=0, atol=1e-12)
    np.testing.assert_allclose(spec.finger_boxes_at(-0.01), spec.finger_boxes[0], rtol=0, atol=1e-12)
    assert spec.finger_boxes_at(np.zeros((4, 3))).shape == (4, 3) + spec.finger_boxes.shape[1:]


def test_hand_boxes_mirror_the_plus_x_finger_in_x(spec):
    rng = np.random.default_rng(0)
    widths = rng.uniform(0.0, spec.max_opening, 7)
    boxes = spec.hand_boxes(widths)
    b, p = spec.finger_boxes.shape[1], len(spec.palm_boxes)
    assert boxes.shape == (7, 2 * b + p, 2, 3)
    right, left, palm = boxes[:, :b], boxes[:, b : 2 * b], boxes[:, 2 * b :]
    np.testing.assert_array_equal(right, spec.finger_boxes_at(widths))
    np.testing.assert_array_equal(left[..., 0, 0], -right[..., 1, 0])
    np.testing.assert_array_equal(left[..., 1, 0], -right[..., 0, 0])
    np.testing.assert_array_equal(left[..., 1:], right[..., 1:])
    np.testing.assert_array_equal(palm, np.broadcast_to(spec.palm_boxes, palm.shape))
    assert (boxes[..., 1, :] >= boxes[..., 0, :]).all()
    # a point inside a +x box, mirrored in x, is inside the matching -x box (and the +x box is at +x)
    centre = 0.5 * (right[..., 0, :] + right[..., 1, :])
    mirrored = centre * [-1.0, 1.0, 1.0]
    assert ((left[..., 0, :] <= mirrored) & (mirrored <= left[..., 1, :])).all()
    assert (centre[..., 0] > 0).all()
    one = spec.hand_boxes(0.05)
    assert one.shape == (2 * b + p, 2, 3)
    np.testing.assert_array_equal(one, spec.hand_boxes(np.array([0.05]))[0])


def test_spec_is_frozen_and_its_tables_read_only(spec):
    with pytest.raises(dataclasses.FrozenInstanceError):
        spec.friction = 1.0  # type: ignore[misc]
    with pytest.raises(ValueError):
        spec.finger_boxes[0, 0, 0, 0] = 1.0


# ------------------------------------------------------------------------------ files


def test_json_round_trip_is_exact(spec, tmp_path):
    path = spec.save(tmp_path / "hand.json")
    back = GripperSpec.load(path)
    assert json.loads(path.read_text())["schema"] == SCHEMA
    assert back.name == spec.name
    for field in ("openings", "pad_z", "pad_size", "finger_boxes", "palm_boxes"):
        np.testing.assert_array_equal(getattr(back, field), getattr(spec, field), err_msg=field)
    assert (back.friction, back.torsional_friction) == (spec.friction, spec.torsional_friction)
    toy = small_spec()
    again = GripperSpec.from_dict(json.loads(json.dumps(toy.to_dict())))
    np.testing.assert_array_equal(again.finger_boxes, toy.finger_boxes)
    assert repr(again) == "GripperSpec('toy', opening 0.0-80.0 mm, pad [8.0, 20.0, 40.0] mm)"


def test_bad_files_raise_file_format_error_saying_why(spec, tmp_path):
    with pytest.raises(FileFormatError, match="cannot read gripper spec .*missing.json"):
        GripperSpec.load(tmp_path / "missing.json")
    (tmp_path / "junk.json").write_text("{not json")
    with pytest.raises(FileFormatError, match="cannot read gripper spec"):
        GripperSpec.load(tmp_path / "junk.json")
    (tmp_path / "list.json").write_text("[1, 2]")
    with pytest.raises(FileFormatError, match="not a gripper spec .*got 'list'"):
        GripperSpec.load(tmp_path / "list.json")
    other = dict(spec.to_dict(), schema="geongrasp.knowledge/1")
    with pytest.raises(FileFormatError, match="geongrasp.gripper/1"):
        GripperSpec.from_dict(other)
    missing = spec.to_dict()
    del missing["pad_z"]
    with pytest.raises(FileFormatError, match="missing field 'pad_z'"):
        GripperSpec.from_dict(missing)


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("openings", "wide", "openings must be a .*list of numbers"),
        ("openings", [0.08, 0.0], "openings must be >= 2 ascending"),
        ("openings", [-0.01, 0.08], "non-negative"),
        ("pad_z", [0.0], "pad_z must be finite numbers of shape \\(2,\\)"),
        ("pad_z", [0.0, float("nan")], "pad_z must be finite"),
        ("pad_size", [0.008, 0.0, 0.04], "pad_size must be positive"),
        ("finger_boxes", [[[[0, 0, 0], [1, 1]]]], "finger_boxes must be a .*list of numbers"),
        ("finger_boxes", [[[[0.0] * 3, [0.01] * 3]]], "finger_boxes must be \\(n, B, 2, 3\\) with n = 2"),
        ("finger_boxes", [[[[0.01] * 3, [0.0] * 3]]] * 2, "finger_boxes: every box needs .*lower <= upper"),
        ("palm_boxes", [], "palm_boxes must be \\(P, 2, 3\\)"),
        ("friction", -0.1, "friction must be a finite number >= 0"),
        ("friction", "0.5", "friction must be a finite number"),
        ("torsional_friction", True, "torsional_friction must be a finite number"),
        ("name", "", "name must be a non-empty string"),
    ],
)
def test_bad_fields_raise_input_error_and_file_format_error_from_a_file(field, value, message):
    with pytest.raises(InputError, match=message) as err:
        small_spec(**{field: value})
    assert not isinstance(err.value, FileFormatError)  # a caller's value, not a file
    d = small_spec().to_dict()
    d[field] = value
    with pytest.raises(FileFormatError, match="gripper spec: .*" + message):
        GripperSpec.from_dict(d)
