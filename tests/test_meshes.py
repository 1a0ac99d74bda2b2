"""Tests of sim.meshes: loading, repair and refusal of meshes."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import trimesh

from benchmarks import OBJECT_SIM
from planner.errors import FileFormatError, InputError, MeshError, UnitsError
from sim.meshes import MeshRepairWarning, check_mesh, fill_holes, load_mesh

REAL = OBJECT_SIM


def _sphere() -> trimesh.Trimesh:
    return trimesh.creation.icosphere(subdivisions=3, radius=0.05)


def _load_quietly(path) -> trimesh.Trimesh:
    with warnings.catch_warnings():
        warnings.simplefilter("error", MeshRepairWarning)
        return load_mesh(path)


@pytest.mark.parametrize("suffix", [".stl", ".obj", ".ply", ".glb"])
def test_clean_mesh_loads_without_warning_in_every_format(tmp_path, suffix):
    box = trimesh.creation.box(extents=(0.1, 0.06, 0.04))
    path = tmp_path / f"box{suffix}"
    box.export(path)
    mesh = _load_quietly(path)
    assert mesh.is_watertight
    assert mesh.volume == pytest.approx(0.1 * 0.06 * 0.04, rel=1e-6)
    np.testing.assert_allclose(mesh.bounds, box.bounds, atol=1e-7)


def test_scene_is_concatenated(tmp_path):
    a = trimesh.creation.box(extents=(0.05, 0.05, 0.05))
    b = trimesh.creation.box(extents=(0.02, 0.02, 0.02))
    b.apply_translation((0.2, 0.0, 0.0))
    path = tmp_path / "two.glb"
    trimesh.Scene([a, b]).export(path)
    mesh = _load_quietly(path)
    assert mesh.volume == pytest.approx(0.05**3 + 0.02**3, rel=1e-5)
    assert mesh.bounds[1, 0] == pytest.approx(0.21, abs=1e-6)


def test_mesh_with_holes_is_filled_with_a_warning(tmp_path):
    sphere = _sphere()
    # faces 0-3 form one hole and face 4 another that shares a vertex with it (a pinched boundary)
    holed = trimesh.Trimesh(sphere.vertices, sphere.faces[5:], process=False)
    assert not holed.is_watertight
    path = tmp_path / "holed.ply"
    holed.export(path)
    with pytest.warns(MeshRepairWarning, match="filled holes"):
        mesh = load_mesh(path)
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert mesh.volume == pytest.approx(sphere.volume, rel=1e-3)


def test_fill_holes_closes_many_holes_with_outward_faces():
    sphere = _sphere()
    rng = np.random.default_rng(3)
    keep = np.ones(len(sphere.faces), dtype=bool)
    keep[rng.choice(len(sphere.faces), 60, replace=False)] = False
    holed = trimesh.Trimesh(sphere.vertices, sphere.faces[keep], process=False)
    added = fill_holes(holed)
    assert added > 0
    holed = trimesh.Trimesh(holed.vertices, holed.faces, process=False)
    assert holed.is_watertight and holed.is_winding_consistent
    assert holed.volume > 0.98 * sphere.volume
    assert fill_holes(_sphere()) == 0


def test_duplicate_vertices_and_degenerate_faces_are_repaired():
    sphere = _sphere()
    # split every face into its own three vertices (a triangle soup) and add a zero-area face
    soup_v = sphere.vertices[sphere.faces.ravel()]
    soup_f = np.arange(len(soup_v)).reshape(-1, 3)
    soup_f = np.vstack([soup_f, [[0, 0, 1]]])
    messy = trimesh.Trimesh(soup_v, soup_f, process=False)
    with pytest.warns(MeshRepairWarning) as record:
        mesh = check_mesh(messy)
    message = str(record[0].message)
    assert "duplicate vertices" in message and "degenerate" in message
    assert len(mesh.vertices) == len(sphere.vertices)
    assert mesh.is_watertight
    assert len(messy.vertices) == len(soup_v), "the input must not be modified"


def test_inverted_winding_is_fixed():
    sphere = _sphere()
    inverted = trimesh.Trimesh(sphere.vertices, sphere.faces[:, ::-1], process=False)
    assert inverted.volume < 0
    with pytest.warns(MeshRepairWarning, match="winding"):
        mesh = check_mesh(inverted)
    assert mesh.volume == pytest.approx(sphere.volume, rel=1e-9)


def test_millimetres_are_refused(tmp_path):
    box = trimesh.creation.box(extents=(100.0, 60.0, 40.0))
    path = tmp_path / "box_mm.stl"
    box.export(path)
    with pytest.raises(UnitsError, match="millimetres"):
        load_mesh(path)


def test_missing_and_unreadable_files_are_refused(tmp_path):
    with pytest.raises(FileFormatError, match="no such"):
        load_mesh(tmp_path / "absent.stl")
    junk = tmp_path / "junk.stl"
    junk.write_bytes(np.random.default_rng(0).bytes(333))
    with pytest.raises(FileFormatError):
        load_mesh(junk)
    unknown = tmp_path / "mesh.xyzzy"
    unknown.write_text("not a mesh")
    with pytest.raises(FileFormatError):
        load_mesh(unknown)


def test_meshes_without_volume_are_refused(tmp_path):
    with pytest.raises(MeshError, match="empty"):
        check_mesh(trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=int)))
    sheet = trimesh.Trimesh(
        [[0, 0, 0], [0.1, 0, 0], [0.1, 0.1, 0], [0, 0.1, 0], [0.05, 0.05, 0]],
        [[0, 1, 2], [0, 2, 3], [0, 1, 4], [1, 2, 4]],
        process=False,
    )
    with pytest.raises(MeshError, match="no volume"):
        check_mesh(sheet)
    nan = _sphere()
    nan = trimesh.Trimesh(
        np.where(np.arange(len(nan.vertices))[:, None] == 3, np.nan, nan.vertices), nan.faces, process=False
    )
    with pytest.raises(MeshError, match="NaN"):
        check_mesh(nan)
    points_only = tmp_path / "points.ply"
    trimesh.PointCloud(_sphere().vertices).export(points_only)
    with pytest.raises(InputError):
        load_mesh(points_only)


@pytest.mark.skipif(not REAL.is_dir(), reason="../shared/objects/object_sim is absent")
def test_real_meshes_load_in_metres():
    for name in ("mug", "waterbottle", "hammer"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", MeshRepairWarning)
            mesh = load_mesh(REAL / name / f"{name}.stl")
        assert 0.05 < max(mesh.extents) < 0.3
        assert mesh.is_watertight, name
        assert mesh.volume > 1e-5
