"""Tests of sim.camera: the MuJoCo depth camera and its Kinect-like noise."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from planner.errors import InputError, UnitsError
from sim.camera import KINECT_NOISE, DepthNoise, depth_camera, look_at, orbit_poses, render_depth

CENTRE = np.array([0.02, -0.01, 0.05])
RADIUS = 0.05


@pytest.fixture(scope="module")
def sphere() -> trimesh.Trimesh:
    s = trimesh.creation.icosphere(subdivisions=4, radius=RADIUS)
    s.apply_translation(CENTRE)
    return s


def _radial(points: np.ndarray) -> np.ndarray:
    return np.linalg.norm(points - CENTRE, axis=1) - RADIUS


def test_look_at_points_the_camera_minus_z_at_the_target():
    pose = look_at([0.5, 0.2, 0.3], [0.0, 0.0, 0.1])
    np.testing.assert_allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-12)
    assert np.linalg.det(pose[:3, :3]) == pytest.approx(1.0)
    forward = -pose[:3, 2]
    np.testing.assert_allclose(forward, -np.array([0.5, 0.2, 0.2]) / np.linalg.norm([0.5, 0.2, 0.2]))
    assert pose[2, 1] > 0, "image up must point up in the world"
    with pytest.raises(InputError):
        look_at([0, 0, 1], [0, 0, 0])  # up parallel to the view


def test_noise_free_points_lie_on_the_surface(sphere):
    cloud = depth_camera(sphere, views=1, noise=None, table=False, rng=0)
    assert cloud.sensor == "depth" and cloud.labels is None
    assert len(cloud) > 1000
    # the icosphere's facets lie at most 0.06 mm inside the true sphere
    assert np.abs(_radial(cloud.points)).max() < 2e-4


def test_off_axis_points_land_on_the_surface_they_show():
    """A box off the optical axis, seen obliquely: a flipped image row or column would mirror its
    points about the axis, off the box (the centred sphere cannot tell)."""
    lo, hi = np.array([-0.02, 0.0, 0.02]), np.array([0.08, 0.04, 0.08])
    box = trimesh.creation.box(hi - lo)
    box.apply_translation((lo + hi) / 2)
    cloud = depth_camera(
        box, views=look_at([0.5, -0.3, 0.4], [0.0, 0.0, 0.0]), noise=None, table=False, rng=0
    )
    q = np.maximum(lo - cloud.points, cloud.points - hi)  # box distance: > 0 outside, < 0 inside
    dist = np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.abs(np.minimum(q.max(axis=1), 0.0))
    assert len(cloud) > 500 and dist.max() < 1e-4
    # three faces face the camera (+x, -y, +z): all three are seen
    for axis, value in ((0, hi[0]), (1, lo[1]), (2, hi[2])):
        assert np.mean(np.abs(cloud.points[:, axis] - value) < 1e-4) > 0.05


def test_noisy_points_stay_within_the_kinect_noise(sphere):
    cloud = depth_camera(sphere, views=1, noise=DepthNoise(), table=False, rng=1)
    residual = _radial(cloud.points)
    # axial sigma at ~0.55 m is 1.2 mm + 1.9 mm/m^2 * 0.15^2 ~ 1.24 mm and lateral 0.75 mm; the
    # radial residual mixes the two by the angle between the ray and the surface normal
    assert 0.7e-3 < np.std(residual) < 1.4e-3
    assert np.abs(np.median(residual)) < 3e-4
    assert np.abs(residual).max() < 8e-3


def test_one_view_sees_only_the_near_side(sphere):
    poses = orbit_poses(1, CENTRE, distance=0.6, elevation=20.0, azimuth=40.0)
    cloud = depth_camera(sphere, views=poses, noise=None, table=False, rng=0)
    to_camera = poses[0, :3, 3] - CENTRE
    to_camera /= np.linalg.norm(to_camera)
    cos = (cloud.points - CENTRE) @ to_camera / RADIUS
    # from 0.6 m a 5 cm sphere shows a cap a little smaller than the hemisphere facing the camera
    assert cos.min() > 0.0
    assert cos.min() < 0.2 and cos.max() > 0.99


def test_more_views_cover_more_of_the_surface(sphere):
    def covered(views: int) -> float:
        cloud = depth_camera(sphere, views=views, elevation=0.0, noise=None, table=False, rng=0)
        directions = sphere.vertices - CENTRE
        directions /= np.linalg.norm(directions, axis=1, keepdims=True)
        seen = (cloud.points - CENTRE) / RADIUS
        # a direction counts as covered when a point lies within 5 degrees of it
        return float(np.mean((directions @ seen.T).max(axis=1) > np.cos(np.deg2rad(5.0))))

    one, four = covered(1), covered(4)
    assert one < 0.55
    assert four > 0.85
    assert four > 1.6 * one


def test_same_seed_same_cloud(sphere):
    a = depth_camera(sphere, views=2, rng=7)
    b = depth_camera(sphere, views=2, rng=np.random.default_rng(7))
    c = depth_camera(sphere, views=2, rng=8)
    np.testing.assert_array_equal(a.points, b.points)
    assert a.points.shape == c.points.shape
    assert not np.array_equal(a.points, c.points)


def test_table_hides_nothing_above_it_and_is_removed(sphere):
    with_table = depth_camera(sphere, views=1, noise=None, table=True, rng=0)
    assert np.abs(_radial(with_table.points)).max() < 2e-4, "no table points in the cloud"
    below = depth_camera(
        sphere, views=orbit_poses(1, CENTRE, elevation=-30.0), noise=None, table=False, rng=0
    )
    assert below.points[:, 2].min() < CENTRE[2] - 0.9 * RADIUS, "without a table the underside is seen"
    with pytest.raises(InputError, match="above the table"):
        depth_camera(sphere, views=orbit_poses(1, CENTRE, distance=0.6, elevation=-30.0), table=True, rng=0)


def test_quantisation_puts_depths_on_disparity_levels(sphere):
    pose = look_at(CENTRE + [0.0, 0.0, 0.6], CENTRE, up=(0.0, 1.0, 0.0))
    noise = DepthNoise(
        axial_base_m=0.0, axial_quadratic_per_m=0.0, lateral_per_m=0.0, disparity_step_per_m=2.85e-3
    )
    cloud = depth_camera(sphere, views=pose, noise=noise, table=False, rng=0)
    depth = pose[2, 3] - cloud.points[:, 2]
    levels = 1.0 / (depth * 2.85e-3)
    np.testing.assert_allclose(levels, np.round(levels), atol=1e-6)
    assert len(np.unique(np.round(depth, 6))) < 0.2 * len(depth)
    assert KINECT_NOISE.disparity_step_per_m > 0


def test_builtin_object_points_are_labelled_by_the_part_they_show():
    objects = pytest.importorskip("sim.objects")
    mug = objects.make_object("mug")
    handle = mug.part_names.index("handle")
    # look at the side where the handle is (its centre is off the body's axis)
    handle_dir = mug.parts[handle].mesh.centroid - mug.mesh.bounds.mean(axis=0)
    azimuth = np.rad2deg(np.arctan2(handle_dir[1], handle_dir[0]))
    cloud = depth_camera(mug, views=1, azimuth=azimuth, noise=None, rng=0)
    assert cloud.labels is not None and cloud.labels.shape == (len(cloud),)
    assert set(np.unique(cloud.labels)) == set(range(len(mug.parts)))
    agree = np.mean(cloud.labels == mug.part_labels(cloud.points))
    assert agree > 0.97


def test_render_depth_frames_match_the_cloud(sphere):
    poses = orbit_poses(2, CENTRE)
    frames = render_depth(sphere, poses, width=64, height=48, table=False)
    assert frames.depth.shape == frames.part.shape == (2, 48, 64)
    seen = frames.part >= 0
    assert np.isnan(frames.depth[~seen]).all()
    assert np.all((frames.depth[seen] > 0.5) & (frames.depth[seen] < 0.6))
    cloud = depth_camera(sphere, views=poses, width=64, height=48, table=False, noise=None, rng=0)
    assert len(cloud) == seen.sum()


def test_bad_input_is_refused(sphere):
    with pytest.raises(InputError):
        depth_camera(sphere, views=0, rng=0)
    with pytest.raises(InputError):
        depth_camera(sphere, views=np.eye(3), rng=0)
    with pytest.raises(InputError):
        depth_camera(sphere, views=np.diag([1.0, 1.0, -1.0, 1.0]), rng=0)  # a reflection
    with pytest.raises(InputError):
        depth_camera(sphere, rng=None)
    with pytest.raises(InputError):
        depth_camera(sphere, width=4, rng=0)
    with pytest.raises(InputError):
        depth_camera("mug.stl", rng=0)
    away = look_at(CENTRE + [0.6, 0.0, 0.0], CENTRE + [1.2, 0.0, 0.0])
    with pytest.raises(InputError, match="no camera sees"):
        depth_camera(sphere, views=away, table=False, rng=0)
    with pytest.raises(UnitsError):
        depth_camera(sphere.copy().apply_scale(1000.0), rng=0)
