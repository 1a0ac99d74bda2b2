"""Demonstration format (round trip, schema errors, CSV export) and contact extraction."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from planner.errors import DemonstrationError
from planner.learning.demonstrations import (
    DEMO_SCHEMA,
    FINGERS,
    SCHEMA,
    Demonstration,
    ObjectRef,
    assign_contacts,
    contact_cells,
    demonstration_to_dict,
    extract_contacts,
    overlay_contacts,
    read_demonstrations,
    read_rig_csv,
    rig_csv_columns,
    write_demonstrations,
    write_rig_csv,
)
from planner.perception.occupancy import OccupancyGrid

_MUG1 = ObjectRef.daily("mug", 1)


def _demo(rng, *, n=8, task="pour", obj=_MUG1, labels=True) -> Demonstration:
    force = np.zeros((n, 5))
    force[n // 2 :] = rng.uniform(1.0, 3.0, (n - n // 2, 5))
    tips = np.concatenate([rng.normal(0, 0.05, (n, 5, 3)), rng.uniform(-np.pi, np.pi, (n, 5, 3))], axis=2)
    return Demonstration(
        task,
        obj,
        "s2",
        3,
        np.arange(n) / 30.0,
        tips,
        force,
        "handle" if labels else None,
        "handle" if labels else None,
    )


def _write_lines(path, records):
    path.write_text("".join(json.dumps(r) + "\n" for r in records))


def test_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    demos = [_demo(rng), _demo(rng, task="lift", obj=ObjectRef(kind="mesh", path="a/b.stl"), labels=False)]
    path = tmp_path / "d.jsonl"
    assert write_demonstrations(path, demos) == 2
    back = read_demonstrations(path)
    assert len(back) == 2
    for a, b in zip(demos, back, strict=True):
        assert (a.task, a.object, a.subject, a.trial, a.grasp_type, a.part) == (
            b.task,
            b.object,
            b.subject,
            b.trial,
            b.grasp_type,
            b.part,
        )
        np.testing.assert_allclose(a.fingertips, b.fingertips, atol=1e-6)
        np.testing.assert_allclose(a.force_n, b.force_n, atol=1e-4)
        np.testing.assert_allclose(a.t_s, b.t_s, atol=1e-6)
    assert "labels" not in demonstration_to_dict(demos[1])
    assert demonstration_to_dict(demos[0])["schema"] == SCHEMA == DEMO_SCHEMA["$id"]


@pytest.mark.parametrize(
    ("edit", "field"),
    [
        (lambda d: d.pop("task"), "task"),
        (lambda d: d.update(schema="geongrasp.demo/0"), "schema"),
        (lambda d: d.update(task="throw"), "task"),
        (lambda d: d.update(trial=-1), "trial"),
        (lambda d: d.update(fingertips=np.zeros((8, 4, 6)).tolist()), "fingertips"),
        (lambda d: d.update(force_n=(-np.ones((8, 5))).tolist()), "force_n"),
        (lambda d: d.update(t_s=d["t_s"][:-1]), "fingertips"),
        (lambda d: d.update(t_s=[0.0] * 8), "t_s"),
        (lambda d: d.update(object={"set": "daily", "category": "mug"}), "object"),
        (lambda d: d.update(frame="world"), "frame"),
        (lambda d: d.update(labels={"grasp_type": "pinch"}), "labels.grasp_type"),
        (lambda d: d["fingertips"][0][0].__setitem__(0, 120.0), "fingertips"),  # millimetres
        (lambda d: d.update(fingers=5), "fingers"),
        (lambda d: d.update(fingers=list(reversed(FINGERS))), "fingers"),
    ],
)
def test_schema_errors_name_line_and_field(tmp_path, edit, field):
    rng = np.random.default_rng(1)
    good = demonstration_to_dict(_demo(rng))
    bad = demonstration_to_dict(_demo(rng))
    edit(bad)
    path = tmp_path / "bad.jsonl"
    _write_lines(path, [good, bad])
    with pytest.raises(DemonstrationError, match=rf"bad\.jsonl:2: field '{field}'"):
        read_demonstrations(path)


def test_not_json_and_empty(tmp_path):
    path = tmp_path / "x.jsonl"
    path.write_text('{"schema": \n')
    with pytest.raises(DemonstrationError, match=r"x\.jsonl:1: not JSON"):
        read_demonstrations(path)
    path.write_text("\n\n")
    with pytest.raises(DemonstrationError, match="no demonstrations"):
        read_demonstrations(path)
    with pytest.raises(DemonstrationError, match="no such"):
        read_demonstrations(tmp_path / "missing.jsonl")
    path.write_bytes(b"\xff\xfe\x00 binary")
    with pytest.raises(DemonstrationError, match="not UTF-8"):
        read_demonstrations(path)


def test_object_refs():
    assert ObjectRef.parse("daily/jug/2") == ObjectRef.daily("jug", 2)
    assert ObjectRef.parse("meshes/cup.obj").kind == "mesh"
    assert ObjectRef.parse("scan.npy").kind == "points"
    assert ObjectRef.daily("jug", 2).key == "daily/jug/2"
    with pytest.raises(DemonstrationError):
        ObjectRef.parse("jug")
    with pytest.raises(DemonstrationError):
        ObjectRef.from_dict({"set": "ycb", "category": "mug", "variant": 0})


def _write_csv(path, demos, *, drop=None, corrupt=None):
    cols = rig_csv_columns()
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow([c for c in cols if c != drop])
        for d in demos:
            for f in range(d.n_frames):
                row = [d.trial, d.subject, d.task, d.object.key, d.t_s[f]]
                for i in range(5):
                    row += list(d.fingertips[f, i]) + [d.force_n[f, i]]
                if corrupt is not None and f == 1:
                    row[cols.index(corrupt)] = "n/a"
                w.writerow([v for c, v in zip(cols, row, strict=True) if c != drop])


def test_rig_csv_reader(tmp_path):
    rng = np.random.default_rng(2)
    demos = [_demo(rng), _demo(rng, task="place")]
    path = tmp_path / "rig.csv"
    _write_csv(path, demos)
    back = read_rig_csv(path)
    assert [d.task for d in back] == ["pour", "place"]
    for a, b in zip(demos, back, strict=True):
        np.testing.assert_allclose(a.fingertips, b.fingertips)
        np.testing.assert_allclose(a.force_n, b.force_n)
        assert b.object == a.object and b.grasp_type is None  # the CSV carries no labels
    assert rig_csv_columns()[5:12] == [f"thumb_{q}" for q in ("x", "y", "z", "yaw", "pitch", "roll", "force")]
    assert len(rig_csv_columns()) == 5 + 7 * len(FINGERS)
    # The library's writer and reader agree bit for bit.
    assert write_rig_csv(tmp_path / "w.csv", demos) == sum(d.n_frames for d in demos)
    again = read_rig_csv(tmp_path / "w.csv")
    for a, b in zip(demos, again, strict=True):
        np.testing.assert_array_equal(a.fingertips, b.fingertips)
        np.testing.assert_array_equal(a.force_n, b.force_n)


def test_rig_csv_errors(tmp_path):
    rng = np.random.default_rng(3)
    path = tmp_path / "rig.csv"
    _write_csv(path, [_demo(rng)], drop="ring_force")
    with pytest.raises(DemonstrationError, match="missing column.*ring_force"):
        read_rig_csv(path)
    _write_csv(path, [_demo(rng)], corrupt="index_y")
    with pytest.raises(DemonstrationError, match=r"rig\.csv:3: column 'index_y'"):
        read_rig_csv(path)
    # A truncated row (the export cut off mid-line) names the first missing column.
    lines = path.read_text().splitlines()
    path.write_text("\n".join([lines[0], lines[1], ",".join(lines[2].split(",")[:12])]) + "\n")
    with pytest.raises(DemonstrationError, match=r"rig\.csv:3: column 'index_x'.*None"):
        read_rig_csv(path)
    path.write_bytes(b"\xff\xfe\x00 not text")
    with pytest.raises(DemonstrationError, match="not UTF-8"):
        read_rig_csv(path)


def test_extract_contacts_uses_only_active_frames():
    rng = np.random.default_rng(4)
    d = _demo(rng, n=10)
    force = d.force_n.copy()
    force[7, 2] = 0.2  # below threshold: middle finger not touching in frame 7
    d = Demonstration(d.task, d.object, d.subject, d.trial, d.t_s, d.fingertips, force)
    c = extract_contacts(d, force_threshold=0.5)
    assert len(c) == 5 * 5 - 1
    assert set(c.frame.tolist()) == set(range(5, 10))
    np.testing.assert_array_equal(c.grasp_frames, np.arange(5, 10))
    assert not np.any((c.frame == 7) & (c.finger == 2))
    k = np.flatnonzero((c.frame == 8) & (c.finger == 4))[0]
    np.testing.assert_array_equal(c.points[k], d.fingertips[8, 4, :3])
    assert c.force_n[k] == force[8, 4]
    assert len(extract_contacts(d, force_threshold=10.0)) == 0


def test_contact_cells_counts_and_mean_force():
    grid = OccupancyGrid(resolution=0.01)
    rng = np.random.default_rng(5)
    n = 6
    d = _demo(rng, n=n)
    tips = d.fingertips.copy()
    tips[:, :3, :3] = [0.005, 0.005, 0.005]  # thumb, index, middle in cell (0, 0, 0)
    tips[:, 3:, :3] = [0.015, 0.005, 0.005]  # ring, little in cell (1, 0, 0)
    force = np.zeros((n, 5))
    force[3:] = [[1.0, 2.0, 3.0, 4.0, 6.0]] * (n - 3)
    c = extract_contacts(Demonstration(d.task, d.object, d.subject, d.trial, d.t_s, tips, force))
    cells = contact_cells(grid, c)
    np.testing.assert_array_equal(cells.cells, [[0, 0, 0], [1, 0, 0]])
    np.testing.assert_array_equal(cells.counts, [9, 6])
    np.testing.assert_allclose(cells.mean_force_n, [2.0, 5.0])
    # The same figures land on the grid itself, and add up over demonstrations.
    overlay_contacts(grid, c)
    overlay_contacts(grid, c)
    centres, counts, mean_force = grid.contact_stats()
    np.testing.assert_allclose(centres, grid.cell_centers(cells.cells))
    np.testing.assert_array_equal(counts, 2 * cells.counts)
    np.testing.assert_allclose(mean_force, cells.mean_force_n)


def test_assign_contacts_nearest_part_and_far_contacts():
    rng = np.random.default_rng(6)
    a = rng.normal([0, 0, 0], 0.005, (100, 3))
    b = rng.normal([0.1, 0, 0], 0.005, (100, 3))
    outlier = np.array([[0.05, 0.0, 0.0]])
    pts = np.vstack([a, b, outlier])
    labels = np.r_[np.zeros(100, int), np.ones(100, int), -1]
    contacts = np.array([[0.01, 0, 0], [0.09, 0.0, 0.0], [0.05, 0.0, 0.0], [0.3, 0.3, 0.3]])
    got = assign_contacts(pts, labels, contacts, max_distance=0.03)
    np.testing.assert_array_equal(got, [0, 1, -1, -1])  # the outlier label is never given out


def test_assign_contacts_by_part_surface_overrides_mislabelled_points():
    """Sphere parts of radius 2 cm at x = 0 and x = 5 cm; the segmentation gave the second sphere's
    left cap to part 0. A contact on that cap belongs to part 1 by its surface, to 0 by nearest point."""
    rng = np.random.default_rng(7)
    d = rng.normal(size=(2000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    centres = np.array([[0.0, 0, 0], [0.05, 0, 0]])
    a, b = 0.02 * d[:1000] + centres[0], 0.02 * d[1000:] + centres[1]
    labels = np.r_[np.zeros(1000, int), np.where(b[:, 0] < 0.037, 0, 1)]
    pts = np.vstack([a, b])
    contact = np.array([[0.031, 0.0, 0.0], [0.0, 0.0, 0.021], [0.05, 0.0, 0.021]])
    spheres = [lambda q, c=c: np.linalg.norm(q - c, axis=1) - 0.02 for c in centres]
    np.testing.assert_array_equal(assign_contacts(pts, labels, contact), [0, 0, 1])
    np.testing.assert_array_equal(assign_contacts(pts, labels, contact, surface_distances=spheres), [1, 0, 1])
    far = np.array([[0.5, 0.5, 0.5]])
    np.testing.assert_array_equal(assign_contacts(pts, labels, far, surface_distances=spheres), [-1])
