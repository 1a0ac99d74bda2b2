"""Poses (7,) x y z qw qx qy qz and quaternions (w, x, y, z): the small algebra the simulation shares.

Positions in metres. The single-pose operations go through MuJoCo's ``mju_*`` functions; the batched
ones are numpy.
"""

from __future__ import annotations

import mujoco
import numpy as np

from planner.errors import InputError

__all__ = [
    "mul_pose",
    "inv_pose",
    "axis_angle_quat",
    "quat_mul_batch",
    "quat_to_mat",
    "relative_poses",
    "slerp",
    "grasp_pose",
    "validate_pose",
]


def mul_pose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(7,) pose ``a * b``: ``b`` expressed in the frame ``a``, composed."""
    pos, quat = np.zeros(3), np.zeros(4)
    mujoco.mju_mulPose(pos, quat, a[:3], a[3:], b[:3], b[3:])
    return np.concatenate([pos, quat])


def inv_pose(a: np.ndarray) -> np.ndarray:
    """(7,) inverse of pose ``a``."""
    pos, quat = np.zeros(3), np.zeros(4)
    mujoco.mju_negPose(pos, quat, a[:3], a[3:])
    return np.concatenate([pos, quat])


def axis_angle_quat(axis: np.ndarray, angle: float) -> np.ndarray:
    """(4,) quaternion of a rotation by ``angle`` radians about the unit ``axis`` (3,)."""
    q = np.zeros(4)
    mujoco.mju_axisAngle2Quat(q, axis, angle)
    return q


def quat_mul_batch(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, 4) Hamilton products of (N, 4) quaternions (w, x, y, z)."""
    w1, x1, y1, z1 = a.T
    w2, x2, y2, z2 = b.T
    return np.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        axis=1,
    )


def relative_poses(frame: np.ndarray, body: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Poses (N, 7) of ``body`` in ``frame`` (both (N, 7) world): positions (N, 3), quaternions (N, 4)."""
    conj = frame[:, 3:] * np.array([1.0, -1.0, -1.0, -1.0])
    conj /= np.linalg.norm(conj, axis=1, keepdims=True)
    d = np.concatenate([np.zeros((len(frame), 1)), body[:, :3] - frame[:, :3]], axis=1)
    pos = quat_mul_batch(quat_mul_batch(conj, d), frame[:, 3:])[:, 1:]
    quat = quat_mul_batch(conj, body[:, 3:])
    return pos, quat / np.linalg.norm(quat, axis=1, keepdims=True)


def grasp_pose(position, approach, closing) -> np.ndarray:
    """A grasp pose (7,) x y z qw qx qy qz from its centre and axes (object frame).

    Args:
        position: (3,) grasp centre, metres.
        approach: (3,) approach direction (palm -> object), the frame's +z.
        closing: (3,) closing direction, the frame's +x; made orthogonal to ``approach``.

    Raises:
        InputError: zero or parallel axes.
    """
    z = np.asarray(approach, dtype=float)
    x = np.asarray(closing, dtype=float)
    nz = np.linalg.norm(z)
    if not nz > 0:
        raise InputError("the approach axis must be a nonzero 3-vector")
    z = z / nz
    x = x - np.dot(x, z) * z
    nx = np.linalg.norm(x)
    if not nx > 1e-9:
        raise InputError("the closing axis must not be parallel to the approach axis")
    x = x / nx
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.column_stack([x, np.cross(z, x), z]).ravel())
    return np.concatenate([np.asarray(position, dtype=float), quat])


#: A grasp quaternion's norm may differ from 1 by this much (printed with 3 decimals); it is renormalised.
_QUAT_NORM_TOLERANCE = 0.01


def validate_pose(pose) -> np.ndarray:
    """Check a grasp pose (7,) x y z qw qx qy qz and return it with a unit quaternion.

    Raises:
        InputError: wrong shape, non-finite, a quaternion whose norm is off 1 by more than 1 %, or a
            position that is not in metres.
    """
    try:
        p = np.asarray(pose, dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"a grasp pose is 7 numbers x y z qw qx qy qz (metres), got {pose!r}") from None
    if p.shape != (7,) or not np.isfinite(p).all():
        raise InputError(f"a grasp pose is 7 finite numbers x y z qw qx qy qz (metres), got {np.shape(pose)}")
    n = np.linalg.norm(p[3:])
    if abs(n - 1.0) > _QUAT_NORM_TOLERANCE:  # rounding is renormalised; anything else is a mistake
        raise InputError(f"the grasp quaternion (w, x, y, z) must be unit length, got norm {n:.4g}")
    if np.abs(p[:3]).max() > 2.0:
        raise InputError(
            "grasp position is over 2 m from the object origin; geongrasp works in metres, with the "
            "object near its origin (a mesh far from its own: move it there)"
        )
    return np.concatenate([p[:3], p[3:] / n])


def slerp(q0: np.ndarray, q1: np.ndarray, a: np.ndarray) -> np.ndarray:
    """(N, 4) unit quaternions from ``q0`` to ``q1`` at fractions ``a`` (N,)."""
    dot = float(np.dot(q0, q1))
    if dot < 0.0:
        q1, dot = -q1, -dot
    a = np.asarray(a, dtype=float)[:, None]
    if dot > 0.9995:
        q = q0 + a * (q1 - q0)
    else:
        theta = np.arccos(dot)
        q = (np.sin((1 - a) * theta) * q0 + np.sin(a * theta) * q1) / np.sin(theta)
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def quat_to_mat(quat: np.ndarray) -> np.ndarray:
    """(3, 3) rotation matrix of a unit quaternion (w, x, y, z)."""
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, np.asarray(quat, dtype=float))
    return mat.reshape(3, 3)
