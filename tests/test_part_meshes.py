"""Part mesh builders: watertight, outward, the size asked for; open shells and their convex pieces."""

import numpy as np
import pytest
import trimesh

from sim.part_meshes import (
    N_AROUND,
    arc,
    cavity,
    difference,
    inner_radius,
    polyline,
    revolve,
    revolve_shell,
    rot_y,
    rounded_box,
    shell_hulls,
    transformed,
    tube,
)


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


def _winding(mesh, points):
    from sim.decompose import winding_number

    return winding_number(mesh, np.asarray(points, dtype=float))


def test_a_shell_is_a_closed_solid_with_an_open_cavity_of_the_wall_asked_for():
    r, h, wall, floor = 0.04, 0.09, 0.0035, 0.005
    radius, z = np.array([r, r]), np.array([0.0, h])
    shell = revolve_shell(radius, z, wall=wall, floor=floor)
    assert shell.is_watertight and shell.is_volume
    # volume: outer cylinder less the cavity, the rim's half round (pi/8 wall^2 less per unit length)
    ring = 2.0 * np.pi * (r - wall / 2.0)
    expected = (
        np.pi * r * r * h - np.pi * (r - wall) ** 2 * (h - floor) - ring * (1 - np.pi / 4) * wall**2 / 2
    )
    assert shell.volume == pytest.approx(expected, rel=0.01)  # 40 segments around
    # inside the cavity and above the opening: outside the solid; in the wall and the floor: inside
    w = _winding(
        shell,
        [
            [0.0, 0.0, h / 2],  # cavity centre
            [r - wall - 0.001, 0.0, h / 2],  # just inside the inner wall
            [0.0, 0.0, h + 0.005],  # above the opening
            [r - wall / 2, 0.0, h / 2],  # mid-wall
            [0.0, 0.0, floor / 2],  # in the floor
        ],
    )
    np.testing.assert_allclose(w, [0.0, 0.0, 0.0, 1.0, 1.0], atol=1e-6)


def test_a_sloped_wall_is_offset_along_its_normal():
    # a cone widening by 1 per 2 in height: the horizontal offset is wall * sqrt(1 + 0.5^2)
    radius, z = np.array([0.03, 0.07]), np.array([0.0, 0.08])
    got = inner_radius(radius, z, 0.004, np.array([0.02, 0.04]))
    np.testing.assert_allclose(got, [0.04, 0.05] - 0.004 * np.sqrt(1.25), atol=1e-12)


@pytest.mark.parametrize("bulge", [0.0, 0.15])
def test_shell_hulls_cover_the_shell_and_leave_the_cavity_open(bulge):
    from sim.decompose import _inside_convex, hull_stats

    s = np.linspace(0.0, 1.0, 12)
    radius = 0.05 * (1.0 + bulge * np.sin(np.pi * s) - 0.1 * s)
    z = 0.19 * s
    wall, floor, tol = 0.004, 0.006, 0.0015
    shell = revolve_shell(radius, z, wall=wall, floor=floor)
    hulls = shell_hulls(radius, z, wall=wall, floor=floor, tolerance=tol)
    for hull in hulls:
        assert hull.is_watertight and hull.is_convex
    st = hull_stats(shell, hulls)
    assert st["method"] == "exact" and st["coverage"] > 0.999
    # cavity points farther than the tolerance (twice it for a bulging wall, and the facets' own chord)
    # from the inner wall are in no hull; nor are points above the opening
    reach = tol if bulge == 0 else 2 * tol
    rng = np.random.default_rng(0)
    hz = rng.uniform(floor + reach + 1e-4, z[-1] - wall, 3000)
    facet = 1.0 - np.cos(np.pi / N_AROUND)
    r_in = inner_radius(radius, z, wall, hz) * (1.0 - facet)
    rho = np.sqrt(rng.random(3000)) * (r_in - reach - 1e-4)
    t = rng.uniform(0.0, 2.0 * np.pi, 3000)
    cavity_pts = np.column_stack([rho * np.cos(t), rho * np.sin(t), hz])
    above = cavity_pts * [0.5, 0.5, 0.0] + [0.0, 0.0, z[-1] + 0.002]
    for hull in hulls:
        assert not _inside_convex(hull, np.vstack([cavity_pts, above])).any()
    # a straight wall is one band of sectors above the floor; a bulging one needs more bands
    bands = {round(float(h.bounds[0, 2]), 6) for h in hulls[1:]}
    assert len(bands) == (1 if bulge == 0 else 3)
    assert (len(hulls) - 1) % len(bands) == 0


def test_a_part_cut_back_to_the_middle_of_the_wall_stays_out_of_the_cavity():
    radius, z = np.array([0.04, 0.04]), np.array([0.0, 0.09])
    wall, floor = 0.0035, 0.005
    bar = trimesh.creation.box(extents=[0.04, 0.01, 0.01])
    bar.apply_translation([0.045, 0.0, 0.045])  # from x = 0.025 (in the cavity) to 0.065 (outside)
    cut = difference(bar, cavity(radius, z, depth=wall / 2, floor=floor))
    assert cut.is_watertight and cut.is_volume
    rho, x = np.linalg.norm(cut.vertices[:, :2], axis=1), cut.vertices[:, 0]
    assert rho.min() >= (0.04 - wall / 2) * np.cos(np.pi / N_AROUND) - 1e-9  # on a facet's chord
    assert rho.min() <= 0.04 - wall / 2 + 1e-9 and x.max() == pytest.approx(0.065)
    # still overlapping the wall, so that a union holds it
    shell = revolve_shell(radius, z, wall=wall, floor=floor)
    assert _winding(shell, [[x.min() + 1e-4, 0.0, 0.045]])[0] == pytest.approx(1.0, abs=1e-6)
