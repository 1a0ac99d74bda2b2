"""Pose and quaternion algebra (sim/poses.py) against scipy's rotations."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from planner.errors import InputError
from sim.poses import (
    axis_angle_quat,
    grasp_pose,
    inv_pose,
    mul_pose,
    quat_mul_batch,
    quat_to_mat,
    relative_poses,
    slerp,
)


def _random_poses(rng, n):
    xyzw = Rotation.random(n, random_state=rng).as_quat()
    return np.concatenate([rng.normal(size=(n, 3)), xyzw[:, [3, 0, 1, 2]]], axis=1)


def test_quaternions_agree_with_scipy():
    rng = np.random.default_rng(0)
    for pose in _random_poses(rng, 5):
        w, x, y, z = pose[3:]
        assert np.allclose(quat_to_mat(pose[3:]), Rotation.from_quat([x, y, z, w]).as_matrix())
    axis = np.array([0.0, 0.6, 0.8])
    q = axis_angle_quat(axis, 0.7)
    assert np.allclose(quat_to_mat(q), Rotation.from_rotvec(0.7 * axis).as_matrix())


def test_composition_inverse_and_relative_poses_are_consistent():
    rng = np.random.default_rng(1)
    a, b = _random_poses(rng, 2)
    ident = mul_pose(a, inv_pose(a))
    assert np.allclose(ident[:3], 0.0, atol=1e-12) and np.isclose(abs(ident[3]), 1.0)
    # the pose of b in a's frame, composed with a, is b again
    pos, quat = relative_poses(a[None], b[None])
    back = mul_pose(a, np.concatenate([pos[0], quat[0]]))
    assert np.allclose(back[:3], b[:3])
    assert np.isclose(abs(np.dot(back[3:], b[3:])), 1.0)
    qa, qb = _random_poses(rng, 2)[:, 3:]
    batch = quat_mul_batch(qa[None], qb[None])[0]
    assert np.allclose(quat_to_mat(batch), quat_to_mat(qa) @ quat_to_mat(qb))


def test_slerp_ends_and_midpoint():
    q0 = np.array([1.0, 0.0, 0.0, 0.0])
    q1 = axis_angle_quat(np.array([0.0, 0.0, 1.0]), np.pi / 2)
    q = slerp(q0, q1, np.array([0.0, 0.5, 1.0]))
    assert np.allclose(q[0], q0) and np.allclose(q[2], q1)
    assert np.allclose(q[1], axis_angle_quat(np.array([0.0, 0.0, 1.0]), np.pi / 4))


def test_grasp_pose_axes_and_errors():
    pose = grasp_pose([0.0, 0.0, 0.1], [0.0, 0.0, -1.0], [1.0, 0.0, 0.3])
    rot = quat_to_mat(pose[3:])
    assert np.allclose(rot[:, 2], [0.0, 0.0, -1.0]) and np.allclose(rot[:, 0], [1.0, 0.0, 0.0])
    with pytest.raises(InputError, match="parallel"):
        grasp_pose([0, 0, 0], [0, 0, 1], [0, 0, 2])
    with pytest.raises(InputError, match="nonzero"):
        grasp_pose([0, 0, 0], [0, 0, 0], [1, 0, 0])
