"""Tests of sim.decompose: CoACD hulls, the content-hash cache and the shipped hulls."""

from __future__ import annotations

from dataclasses import replace

import coacd
import manifold3d
import numpy as np
import pytest
import trimesh

from planner.errors import InputError, MeshError, UnitsError
from sim import decompose as dec
from sim.decompose import (
    ASSETS_HULLS_DIR,
    DEFAULT_SETTINGS,
    DecomposeSettings,
    decompose,
    hull_stats,
    mesh_key,
    read_hulls,
    read_meta,
    run_coacd,
    winding_number,
    write_hulls,
)

#: A cheap CoACD run: fine for the small L-shaped test mesh.
TINY = DecomposeSettings(
    max_convex_hull=2, resolution=200, mcts_iterations=10, mcts_nodes=10, preprocess_resolution=20
)


def _l_shape() -> trimesh.Trimesh:
    """A watertight L (a bar and a post, 2 cm thick), 4.8e-5 m^3: not convex."""
    bar = trimesh.creation.box(extents=(0.08, 0.02, 0.02))
    bar.apply_translation((0.03, 0.0, 0.0))
    post = trimesh.creation.box(extents=(0.02, 0.02, 0.06))
    post.apply_translation((0.0, 0.0, 0.02))
    solids = [
        manifold3d.Manifold(
            manifold3d.Mesh(
                vert_properties=np.asarray(m.vertices, dtype=np.float32),
                tri_verts=np.asarray(m.faces, dtype=np.uint32),
            )
        )
        for m in (bar, post)
    ]
    out = (solids[0] + solids[1]).to_mesh()
    return trimesh.Trimesh(np.asarray(out.vert_properties, dtype=np.float64)[:, :3], out.tri_verts)


@pytest.fixture
def no_coacd(monkeypatch):
    """Make any CoACD run fail the test."""

    def fail(*args, **kwargs):
        raise AssertionError("CoACD must not run here")

    monkeypatch.setattr(coacd, "run_coacd", fail)


def _assert_convex(hull: trimesh.Trimesh) -> None:
    assert hull.is_watertight
    assert hull.volume == pytest.approx(trimesh.convex.convex_hull(hull.vertices).volume, rel=1e-9)
    assert hull.volume > 0


def test_settings_are_validated():
    with pytest.raises(InputError):
        DecomposeSettings(threshold=0.0)
    with pytest.raises(InputError):
        DecomposeSettings(max_convex_hull=0)
    with pytest.raises(InputError):
        DecomposeSettings(preprocess_mode="sometimes")
    assert "per_part" not in DEFAULT_SETTINGS.coacd_kwargs()


def test_key_follows_content_not_identity():
    mesh = _l_shape()
    key = mesh_key(mesh)
    assert key == mesh_key(trimesh.Trimesh(mesh.vertices.copy(), mesh.faces.copy(), process=False))
    moved = mesh.vertices.copy()
    moved[0, 0] += 1e-6
    assert mesh_key(trimesh.Trimesh(moved, mesh.faces, process=False)) != key
    assert mesh_key(trimesh.Trimesh(mesh.vertices, mesh.faces[:, [1, 2, 0]], process=False)) != key
    assert mesh_key(mesh, replace(DEFAULT_SETTINGS, seed=1)) != key
    assert len({key, mesh_key(mesh, method="whole"), mesh_key(mesh, method="per_part")}) == 3


def test_coacd_hulls_are_convex_cover_the_mesh_and_are_deterministic():
    mesh = _l_shape()
    hulls = run_coacd(mesh, TINY)
    assert 1 < len(hulls) <= 2
    for h in hulls:
        _assert_convex(h)
    st = hull_stats(mesh, hulls)
    assert st["method"] == "exact"
    assert st["coverage"] > 0.99 and st["excess"] < 0.1
    again = run_coacd(mesh, TINY)
    for a, b in zip(hulls, again, strict=True):
        np.testing.assert_array_equal(a.vertices, b.vertices)


def test_cache_miss_stores_and_hit_returns_identical_hulls_without_coacd(tmp_path, monkeypatch):
    mesh = _l_shape()
    first = decompose(mesh, TINY, cache_dir=tmp_path)
    stored = tmp_path / f"{mesh_key(mesh, TINY, 'whole')}.npz"
    assert stored.is_file()
    assert read_meta(stored)["method"] == "whole"

    def fail(*args, **kwargs):
        raise AssertionError("CoACD must not run on a cache hit")

    monkeypatch.setattr(coacd, "run_coacd", fail)
    second = decompose(
        trimesh.Trimesh(mesh.vertices.copy(), mesh.faces.copy(), process=False), TINY, cache_dir=tmp_path
    )
    assert len(second) == len(first)
    for a, b in zip(first, second, strict=True):
        np.testing.assert_array_equal(a.vertices, b.vertices)
        np.testing.assert_array_equal(a.faces, b.faces)
    # a changed mesh is a miss: CoACD would have to run
    moved = mesh.copy()
    moved.apply_translation((0.001, 0.0, 0.0))
    with pytest.raises(AssertionError, match="must not run"):
        decompose(moved, TINY, cache_dir=tmp_path)


def test_millimetres_and_empty_meshes_are_refused(no_coacd, tmp_path):
    with pytest.raises(UnitsError, match="millimetres"):
        decompose(trimesh.creation.box(extents=(100.0, 50.0, 20.0)), cache_dir=tmp_path)
    with pytest.raises(MeshError):
        decompose(trimesh.Trimesh(), cache_dir=tmp_path)
    with pytest.raises(MeshError):
        decompose("mug.stl", cache_dir=tmp_path)
    broken = trimesh.creation.box(extents=(0.1, 0.05, 0.02))
    broken.vertices[0] = np.nan
    with pytest.raises(MeshError, match="NaN"):  # not a units problem
        decompose(broken, cache_dir=tmp_path)


def test_convex_mesh_is_its_own_hull(no_coacd, tmp_path):
    box = trimesh.creation.box(extents=(0.05, 0.04, 0.03))
    hulls = decompose(box, cache_dir=tmp_path)
    assert len(hulls) == 1
    assert hulls[0].volume == pytest.approx(box.volume, rel=1e-9)


def test_corrupt_cache_file_is_ignored_with_a_warning(tmp_path, monkeypatch):
    mesh = _l_shape()
    (tmp_path / f"{mesh_key(mesh, TINY, 'whole')}.npz").write_bytes(b"not an npz")
    monkeypatch.setattr(dec, "compute_hulls", lambda source, settings: [source.convex_hull])
    with pytest.warns(UserWarning, match="unreadable hull cache"):
        hulls = decompose(mesh, TINY, cache_dir=tmp_path)
    assert len(hulls) == 1
    assert len(read_hulls(tmp_path / f"{mesh_key(mesh, TINY, 'whole')}.npz")) == 1, "the bad file is replaced"


def test_write_read_round_trip(tmp_path):
    hulls = [trimesh.creation.box(extents=(0.01, 0.02, 0.03)), trimesh.creation.icosphere(radius=0.02)]
    path = write_hulls(tmp_path / "h.npz", hulls, {"note": "x"})
    back = read_hulls(path)
    for a, b in zip(hulls, back, strict=True):
        np.testing.assert_array_equal(a.vertices, b.vertices)
        np.testing.assert_array_equal(a.faces, b.faces)
    assert read_meta(path) == {"note": "x"}


def test_hull_stats_measure_missing_and_extra_volume():
    mesh = _l_shape()
    bar_only = [trimesh.creation.box(extents=(0.08, 0.02, 0.02)).apply_translation((0.03, 0.0, 0.0))]
    st = hull_stats(mesh, bar_only)
    # the bar is 3.2e-5 of the 4.8e-5 m^3 L
    assert st["coverage"] == pytest.approx(3.2 / 4.8, abs=1e-4)
    assert st["excess"] == pytest.approx(0.0, abs=1e-4)
    st = hull_stats(mesh, [mesh.convex_hull])
    assert st["coverage"] == pytest.approx(1.0, abs=1e-4)
    assert st["excess"] > 0.5
    assert st["iou"] == pytest.approx(1.0 / (1.0 + st["excess"]), rel=1e-3)


def test_surface_outside_finds_a_filled_corner():
    mesh = _l_shape()
    # the L's own hull bridges its inner corner with a slanted face from (0.07, 0.01) to (0.01, 0.05)
    # in x-z; a point u past the post's face (x = 0.01 + u) lies min(u, 0.04 - 2u/3) from the L, at
    # most 24 mm (u = 24 mm); sampled, a little less
    out = dec.surface_outside(mesh, [mesh.convex_hull], seed=0)
    assert 0.0225 < out.max() <= 0.0241
    # a bar that is part of the L lies on or inside it: within the surface samples' spacing
    bar_only = [trimesh.creation.box(extents=(0.08, 0.02, 0.02)).apply_translation((0.03, 0.0, 0.0))]
    assert np.percentile(dec.surface_outside(mesh, bar_only, seed=0), 95) < 0.0015


def test_sampled_overlap_agrees_with_exact():
    mesh = _l_shape()
    hulls = [mesh.convex_hull]
    exact = dec._exact_overlap(mesh, hulls)
    sampled = dec._sampled_overlap(mesh, hulls, 20000, seed=0)
    # binomial error of a 20000-sample estimate: a few per cent of each volume
    np.testing.assert_allclose(sampled, exact, rtol=0.05)


def test_winding_number_separates_inside_from_outside():
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.05)
    points = np.array([[0.0, 0.0, 0.0], [0.03, 0.01, -0.02], [0.06, 0.0, 0.0], [0.0, 0.2, 0.0]])
    np.testing.assert_allclose(winding_number(sphere, points), [1.0, 1.0, 0.0, 0.0], atol=1e-6)


def test_every_builtin_object_has_shipped_hulls(no_coacd, tmp_path):
    objects = pytest.importorskip("sim.objects")
    missing = []
    for obj in objects.object_set("daily"):
        if not (ASSETS_HULLS_DIR / f"{mesh_key(obj.mesh)}.npz").is_file():
            missing.append(obj.name)
    assert not missing, (
        f"no shipped hulls for {missing}: the object meshes changed; "
        "regenerate with `python -m benchmarks.bench_decompose --write-assets`"
    )
    for obj in objects.object_set("daily"):
        hulls = decompose(obj, cache_dir=tmp_path)  # an object and its plain mesh share the key
        same = decompose(obj.mesh, cache_dir=tmp_path)
        # CoACD's budget, plus the convex pieces an open container's body brings
        pieces = sum(len(p.hulls) for p in obj.parts if p.hulls is not None)
        assert len(hulls) == len(same) <= DEFAULT_SETTINGS.max_convex_hull + pieces
        for h in hulls:
            _assert_convex(h)
        st = hull_stats(obj.mesh, hulls)
        assert st["coverage"] > 0.99, obj.name
        # a thin shell's pieces overfill its small volume more (each reaches up to 2 x 2 mm into the
        # cavity; test_objects checks that the cavity stays open)
        assert st["excess"] < (0.4 if pieces else 0.2), obj.name
    assert not any(tmp_path.iterdir()), "shipped hulls must be used, not recomputed into the user cache"


def _two_part_object():
    a = trimesh.creation.box(extents=(0.05, 0.05, 0.05))
    b = trimesh.creation.cylinder(radius=0.01, height=0.1)
    b.apply_translation((0.0, 0.0, 0.07))

    class Part:
        def __init__(self, mesh):
            self.mesh = mesh

    class Obj:
        parts = (Part(a), Part(b))
        mesh = trimesh.util.concatenate([a, b])

    return Obj()


def test_per_part_decomposition_uses_one_hull_per_convex_part(no_coacd):
    obj = _two_part_object()
    hulls = dec.compute_hulls(obj, DEFAULT_SETTINGS)
    assert len(hulls) == 2
    assert sum(h.volume for h in hulls) == pytest.approx(sum(p.mesh.volume for p in obj.parts), rel=1e-9)


def test_a_part_that_brings_its_convex_pieces_is_not_decomposed(no_coacd):
    """A part with ``hulls`` (an open container's wall sectors) brings them as they are; a convex part
    beside it is its own hull; CoACD is not run (``no_coacd`` fails any call)."""
    obj = _two_part_object()
    a = trimesh.creation.box(extents=(0.05, 0.05, 0.05))
    halves = [trimesh.creation.box(extents=(0.025, 0.05, 0.05)) for _ in range(2)]
    halves[0].apply_translation((-0.0125, 0.0, 0.0))
    halves[1].apply_translation((0.0125, 0.0, 0.0))

    class Part:
        def __init__(self, mesh, hulls=None):
            self.mesh, self.hulls = mesh, hulls

    obj.parts = (Part(a, tuple(halves)), obj.parts[1])
    hulls = dec.compute_hulls(obj, DEFAULT_SETTINGS)
    assert len(hulls) == 3
    assert hulls[0] is halves[0] and hulls[1] is halves[1]


def test_object_and_its_plain_mesh_are_cached_apart(no_coacd, tmp_path):
    obj = _two_part_object()
    assert len(decompose(obj, cache_dir=tmp_path)) == 2
    assert (tmp_path / f"{mesh_key(obj.mesh, DEFAULT_SETTINGS, 'per_part')}.npz").is_file()
    # the plain mesh is not served the per-part entry: it would need CoACD (which fails here)
    with pytest.raises(AssertionError, match="must not run"):
        decompose(obj.mesh, cache_dir=tmp_path)


def test_a_mesh_decomposed_whole_is_cut_finer_than_an_object_by_parts(monkeypatch, tmp_path):
    seen = []

    def record(mesh, settings):
        seen.append(settings)
        return [mesh.convex_hull]

    monkeypatch.setattr(dec, "run_coacd", record)
    mesh = _l_shape()
    decompose(mesh, cache_dir=tmp_path)
    assert seen == [dec.WHOLE_MESH_SETTINGS]
    assert (tmp_path / f"{mesh_key(mesh, dec.WHOLE_MESH_SETTINGS, 'whole')}.npz").is_file()
    assert dec.WHOLE_MESH_SETTINGS.threshold < DEFAULT_SETTINGS.threshold
    assert dec.WHOLE_MESH_SETTINGS.max_convex_hull > DEFAULT_SETTINGS.max_convex_hull
    decompose(mesh, DEFAULT_SETTINGS, cache_dir=tmp_path)  # settings given: those
    assert seen[-1] == DEFAULT_SETTINGS
