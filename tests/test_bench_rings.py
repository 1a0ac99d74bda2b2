"""The ring benchmark: a ring found with its radii, other shapes not, a missing folder in one line."""

from __future__ import annotations

import json

import pytest
import trimesh

from benchmarks import bench_rings, run_script
from tests.test_contacts import RING_MAJOR, RING_MINOR, _ring_mesh


def test_the_ring_is_found_with_its_radii_and_a_box_is_not(tmp_path, capsys):
    _ring_mesh().export(tmp_path / "torustest.stl")
    box = trimesh.creation.box((0.06, 0.04, 0.03))
    box.apply_translation([0.0, 0.0, 0.015])
    box.export(tmp_path / "box.stl")
    assert (
        bench_rings.main(["--objects", str(tmp_path), "--sensors", "laser,depth", "--seeds", "1", "--json"])
        == 0
    )
    doc = json.loads(capsys.readouterr().out)
    assert doc["summary"]["laser"] == {"rings": 1, "found": 1, "others": 1, "false": 0}
    assert doc["summary"]["depth"] == {"rings": 1, "found": 1, "others": 1, "false": 0}
    for r in doc["rows"]:
        if r["ring"]:  # the mesh's radii, read off its vertices, against the fit's (1.5 mm)
            assert abs(r["radius_err_mm"]) <= 1.5 and abs(r["tube_err_mm"]) <= 1.5
    major, across, half_height = bench_rings._true_ring(_ring_mesh())
    assert major == pytest.approx(RING_MAJOR, abs=1e-4)
    assert across == pytest.approx(RING_MINOR, abs=1e-4)
    assert half_height == pytest.approx(RING_MINOR, abs=1e-4)


def test_the_made_rings_rest_on_the_table_with_the_sections_they_are_named_for():
    """The ``rings`` set: every ring on the table at z = 0, its section's half width and half height
    read off its vertices as made (a torus: its tube both ways)."""
    from benchmarks.object_sets import RING_ANNULI, RING_TORI, resolve_set

    rings = {o.name: o for o in resolve_set("rings")}
    assert set(rings) == set(RING_TORI) | set(RING_ANNULI)
    for name, obj in rings.items():
        assert obj.mesh.bounds[0, 2] == pytest.approx(0.0, abs=1e-12) and obj.mesh.is_watertight
        major, across, half_height = bench_rings._true_ring(obj.mesh)
        if name in RING_TORI:
            want = (RING_TORI[name][0], RING_TORI[name][1], RING_TORI[name][1])
        else:
            r_in, r_out, height = RING_ANNULI[name]
            want = (0.5 * (r_in + r_out), 0.5 * (r_out - r_in), 0.5 * height)
        # a torus mesh's polygons sit inside its circles by up to 1 - cos(pi / 48) of the tube
        assert (major, across, half_height) == pytest.approx(want, abs=2e-4), name


def test_a_missing_folder_is_one_line(tmp_path, capsys):
    assert run_script(bench_rings.main, ["--objects", str(tmp_path / "missing")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("bench_rings: error: ") and err.count("\n") == 1
