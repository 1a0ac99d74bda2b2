"""Part mesh builders: watertight, outward, the size asked for."""

import numpy as np
import pytest

from sim.part_meshes import arc, polyline, revolve, rot_y, rounded_box, transformed, tube


def test_revolved_profile_is_a_closed_solid_of_the_right_volume():
    r, h = 0.03, 0.08
    cyl = revolve(np.array([r, r]), np.array([0.0, h]))
    assert cyl.is_watertight and cyl.volume > 0  # outward normals give a positive volume
    assert cyl.volume == pytest.approx(np.pi * r * r * h, rel=0.01)  # 40 segments around


def test_tube_and_rounded_box():
    path = polyline([0.0, 0.0, 0.0], [0.0, 0.0, 0.1])
    t = tube(path, 0.01, 0.005, np.array([0.0, 1.0, 0.0]))
    assert t.is_watertight and t.volume > 0
    assert np.ptp(t.vertices[:, 2]) == pytest.approx(0.1, abs=1e-6)
    box = rounded_box([0.06, 0.04, 0.02], 0.004)
    assert box.is_watertight
    assert np.allclose(np.ptp(box.vertices, axis=0), [0.06, 0.04, 0.02], atol=1e-6)
    assert box.volume < 0.06 * 0.04 * 0.02  # the rounded edges take a little off


def test_arc_polyline_and_placement():
    a = arc(np.zeros(3), 0.05, 0.0, np.pi, 7)
    assert np.allclose(np.linalg.norm(a, axis=1), 0.05) and np.allclose(a[:, 1], 0.0)
    pts = polyline([0.0, 0.0, 0.0], [0.02, 0.0, 0.0])
    assert np.all(np.diff(pts[:, 0]) <= 0.004 + 1e-12) and np.isclose(pts[-1, 0], 0.02)
    assert np.allclose(rot_y(np.pi / 2) @ [0.0, 0.0, 1.0], [1.0, 0.0, 0.0])
    box = rounded_box([0.02, 0.02, 0.02], 0.002)
    moved = transformed(box, rot_y(0.3), translation=(0.1, 0.0, 0.0))
    assert np.allclose(moved.vertices, box.vertices @ rot_y(0.3).T + [0.1, 0.0, 0.0])
