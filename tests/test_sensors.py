"""Tests of the laser and in-hand sensor models."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from planner.errors import InputError, MeshError, UnitsError
from sim.objects import make_object
from sim.sensors import SENSORS, PointCloud, inhand, laser


def brute_surface_distance(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    """(N,) exact distance from each point to the mesh surface, over every triangle."""
    tri = np.repeat(mesh.triangles[None], len(points), axis=0).reshape(-1, 3, 3)
    pts = np.repeat(points, len(mesh.faces), axis=0)
    d = np.linalg.norm(trimesh.triangles.closest_point(tri, pts) - pts, axis=1)
    return d.reshape(len(points), -1).min(axis=1)


def coverage_stats(points: np.ndarray, reference: np.ndarray, radius: float = 0.005) -> tuple[float, float]:
    """Fraction of the reference surface samples with no point within radius, and the coefficient of
    variation of the number of points within radius of the reference samples."""
    tree = cKDTree(points)
    nearest, _ = tree.query(reference)
    counts = tree.query_ball_point(reference, radius, return_length=True)
    return float((nearest > radius).mean()), float(counts.std() / counts.mean())


@pytest.fixture(scope="module")
def mug():
    return make_object("mug", 0)


@pytest.mark.parametrize("sensor", [laser, inhand])
def test_shapes_dtypes_and_labels(sensor, mug):
    pc = sensor(mug, 1234, rng=0)
    assert isinstance(pc, PointCloud) and len(pc) == 1234
    assert pc.points.shape == (1234, 3) and pc.points.dtype == np.float64
    assert pc.labels.shape == (1234,) and pc.labels.dtype.kind == "i"
    assert set(np.unique(pc.labels)) == {0, 1}, "both the body and the handle are seen"
    assert pc.sensor == sensor.__name__
    plain = sensor(mug.mesh, 100, rng=0)
    assert plain.points.shape == (100, 3) and plain.labels is None


@pytest.mark.parametrize("sensor", [laser, inhand])
def test_same_seed_same_cloud(sensor, mug):
    a = sensor(mug, 500, rng=7)
    b = sensor(mug, 500, rng=np.random.default_rng(7))
    c = sensor(mug, 500, rng=8)
    assert np.array_equal(a.points, b.points) and np.array_equal(a.labels, b.labels)
    assert not np.allclose(a.points, c.points)


@pytest.mark.parametrize(
    ("sensor", "sigma", "category"),
    [(laser, 0.001, "sponge"), (laser, 0.001, "mug"), (inhand, 0.003, "bottle"), (inhand, 0.003, "sponge")],
)
def test_noise_level_matches_sigma(sensor, sigma, category):
    obj = make_object(category, 1)
    pts = sensor(obj, 400, sigma=sigma, rng=5).points
    d = brute_surface_distance(obj.mesh, pts)
    # isotropic noise seen along the surface normal: |N(0, sigma)|, median 0.674 sigma, rms sigma
    # (curvature pulls both down a little)
    assert 0.58 < np.median(d) / sigma < 0.76
    assert 0.88 < np.sqrt(np.mean(d**2)) / sigma < 1.10
    clean = sensor(obj, 200, sigma=0.0, rng=5).points
    assert brute_surface_distance(obj.mesh, clean).max() < 1e-9


@pytest.mark.parametrize("sensor", [laser, inhand])
@pytest.mark.parametrize("category", ["mug", "bottle", "jug", "spray_bottle", "hammer"])
def test_labels_name_the_part_the_point_came_from(sensor, category):
    obj = make_object(category, 2)
    pc = sensor(obj, 2000, sigma=0.0, rng=11)
    agree = np.mean(pc.labels == obj.part_labels(pc.points))
    assert agree > 0.998  # only exact seams between two parts may differ
    assert set(np.unique(pc.labels)) == set(range(len(obj.parts)))


def test_laser_is_area_uniform():
    obj = make_object("bottle", 0)
    n = 20000
    pc = laser(obj, n, rng=3)
    area = np.bincount(obj.face_labels, weights=obj.mesh.area_faces, minlength=3)
    expected = area / area.sum()
    observed = np.bincount(pc.labels, minlength=3) / n
    tol = 4.0 * np.sqrt(expected * (1 - expected) / n)
    assert np.all(np.abs(observed - expected) < tol), (observed, expected)


@pytest.mark.parametrize("category", ["mug", "bottle", "pan"])
def test_inhand_density_is_uneven_and_laser_is_not(category):
    obj = make_object(category, 0)
    reference = laser(obj, 20000, sigma=0.0, rng=99).points
    gaps_laser, cv_laser = coverage_stats(laser(obj, 5000, sigma=0.0, rng=1).points, reference)
    gaps_hand, cv_hand = coverage_stats(inhand(obj, 5000, sigma=0.0, rng=1).points, reference)
    assert gaps_laser < 0.01
    assert gaps_hand > 0.15, "strokes leave gaps between them"
    assert cv_hand > 2.5 * cv_laser, "dense along strokes, sparse elsewhere"


@pytest.mark.parametrize(("sensor", "minimum", "maximum"), [(inhand, 0.5, 1.0), (laser, 0.0, 0.05)])
def test_inhand_follows_contours_in_strokes(sensor, minimum, maximum):
    # clean in-hand points on a sponge's vertical sides come from horizontal loops (a few heights
    # shared by many points) or from vertical sweeps; a laser's heights are all distinct
    obj = make_object("sponge", 0)
    pts = sensor(obj, 3000, sigma=0.0, rng=2).points
    side = np.abs(pts[:, 2]) < obj.mesh.extents[2] / 2.0 - 1e-4
    _, counts = np.unique(np.round(pts[side, 2], 7), return_counts=True)
    on_ten_levels = np.sort(counts)[::-1][:10].sum() / side.sum()
    assert minimum <= on_ten_levels <= maximum


def test_inhand_strokes_differ_between_seeds(mug):
    a = inhand(mug, 3000, sigma=0.0, rng=1).points
    b = inhand(mug, 3000, sigma=0.0, rng=2).points
    da, _ = cKDTree(b).query(a)
    assert np.mean(da > 0.004) > 0.1


def test_sensor_registry():
    assert SENSORS["laser"] is laser and SENSORS["inhand"] is inhand


@pytest.mark.parametrize("sensor", [laser, inhand])
@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"n_points": 0}, InputError, "n_points"),
        ({"n_points": -5}, InputError, "n_points"),
        ({"n_points": 2.5}, InputError, "n_points"),
        ({"n_points": True}, InputError, "n_points"),
        ({"sigma": -0.001}, InputError, "sigma"),
        ({"sigma": float("nan")}, InputError, "sigma"),
        ({"sigma": "big"}, InputError, "sigma"),
        ({"sigma": 3.0}, UnitsError, "metres"),
        ({"rng": None}, InputError, "rng"),
        ({"rng": "seed"}, InputError, "rng"),
        ({"rng": -1}, InputError, "rng"),
    ],
)
def test_bad_arguments_raise(sensor, kwargs, error, match, mug):
    args = {"n_points": 100, "sigma": 0.001, "rng": 0} | kwargs
    with pytest.raises(error, match=match):
        sensor(mug, **args)


@pytest.mark.parametrize("sensor", [laser, inhand])
def test_bad_sources_raise(sensor, mug):
    with pytest.raises(InputError, match="DailyObject or a trimesh"):
        sensor("mug", 100, rng=0)
    with pytest.raises(MeshError, match="no faces"):
        sensor(trimesh.Trimesh(), 100, rng=0)
    mm = mug.mesh.copy()
    mm.apply_scale(1000.0)
    with pytest.raises(UnitsError, match="metres"):
        sensor(mm, 100, rng=0)
    nan = trimesh.Trimesh(np.array([[0, 0, 0], [1, 0, 0], [0, np.nan, 0]]) * 0.01, [[0, 1, 2]], process=False)
    with pytest.raises(MeshError, match="NaN"):
        sensor(nan, 100, rng=0)
    with pytest.raises(TypeError):
        sensor(mug, 100)  # rng is required: no hidden global randomness
