"""Rank grasp candidates: force-closure quality, its robustness to pose error, the grasp type people use.

The score of a candidate is ``P(type | part, task) * robust_epsilon * hold``:

* ``robust_epsilon`` is the expectation of the Ferrari-Canny epsilon (soft fingers, torques about the
  object's estimated centre of mass, scaled by the object's radius) when the hand's pose is off by
  N(0, ``pose_sigma_m``) per axis and a rotation of N(0, ``pose_sigma_deg``) (in the manner of Dex-Net's
  robust epsilon): the contacts are where the jaws of the perturbed pose meet the part's superquadric,
  and a pose whose jaws miss it counts 0. It rewards grasps that are in force closure (epsilon > 0), that
  hold against the object's weight about its centre of mass (the torque terms), and that stay so when
  the hand lands a few millimetres off: the three ways a planned grasp fails in execution.
* ``hold`` = 1 / (1 + r^2) weighs the load the grasp will carry, the object's weight, against what two
  pads squeezing with ``grip_force`` each can resist (epsilon measures the worst direction of a unit
  grasp, not this load). The weight ``G`` acts at the estimated centre of mass; about the contacts'
  midpoint it needs, shared by the two soft contacts: the force across the line ``G_t`` (friction), the
  torque about the line ``T_a`` (torsional friction) and the torque about the axes across it ``T_t``
  (opposite friction forces ``T_t / w`` at the two contacts, ``w`` apart). Each contact then needs the
  normal force ``sqrt((|G_t / 2| + |T_t| / w)^2 / mu^2 + (T_a / 2)^2 / torsional^2)`` (its elliptic
  soft-contact limit, MuJoCo's), and ``r`` is that over ``grip_force``. The mass is a prior: the
  parts' superquadric volume times ``density``. A mug by its handle (light, short lever) keeps hold
  ~1; a full jug by its handle's thickness, or a piggy bank by an ear, does not.
* ``P(type | part, task)`` is the learned probability of the candidate's grasp type on that part for
  the task (eq. 7's grasp-type table): among geometrically equal grasps, the one people use wins. A
  candidate of several types (a top grasp on a handle) takes its most probable type.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planner.grasping.candidates import Candidates
from planner.grasping.contacts import ContactPairs, jaw_contacts
from planner.grasping.gripper import GripperSpec
from planner.grasping.quality import epsilon_batch

__all__ = [
    "RankOptions",
    "QualityFrame",
    "gravity_hold",
    "load_ratio",
    "pair_epsilon",
    "robust_epsilon",
    "type_weights",
]


@dataclass(frozen=True)
class RankOptions:
    """Settings of the ranking.

    Attributes:
        pose_samples: perturbed poses per candidate for the robust epsilon.
        pose_sigma_m: position error of the hand per axis, m.
        pose_sigma_deg: rotation error of the hand, deg (per axis of a rotation vector).
        n_edges: friction cone edges of the linearised quality.
        keep: candidates (collision-free) whose robustness is evaluated.
        type_floor: candidates whose type probability is below this fraction of the best available
            are dropped (the grasp type the inference favours).
        density: prior density of the object for its weight, kg/m^3 (a solid volume of hollow
            household objects; the simulator's default is the same).
        grip_force: normal force of each pad, N (the Menagerie 2F-85 squeezes with about 49 N per pad
            in MuJoCo; 40 keeps a margin).
    """

    pose_samples: int = 8
    pose_sigma_m: float = 0.003
    pose_sigma_deg: float = 5.0
    n_edges: int = 8
    keep: int = 24
    type_floor: float = 0.5
    density: float = 500.0
    grip_force: float = 40.0


@dataclass(frozen=True)
class QualityFrame:
    """Where torques are taken and how they are scaled, and the contact model.

    Attributes:
        center: (3,) estimated centre of mass, m. torque_scale: 1 / the object's radius about it, 1/m.
        mu: friction coefficient. torsional: soft-finger torsional friction, m.
    """

    center: np.ndarray
    torque_scale: float
    mu: float
    torsional: float


def _epsilon(contacts: np.ndarray, normals: np.ndarray, frame: QualityFrame, opts: RankOptions) -> np.ndarray:
    return epsilon_batch(
        contacts, normals, mu=frame.mu, n_edges=opts.n_edges, center=frame.center,
        torque_scale=frame.torque_scale, contact_model="soft", torsional=frame.torsional,
    )  # fmt: skip


def pair_epsilon(pairs: ContactPairs, frame: QualityFrame, opts: RankOptions) -> np.ndarray:
    """(N,) epsilon of each contact pair as planned (soft fingers)."""
    if len(pairs) == 0:
        return np.zeros(0)
    contacts = np.stack([pairs.p, pairs.q], axis=1)
    normals = np.stack([pairs.normal_p, pairs.normal_q], axis=1)
    return _epsilon(contacts, normals, frame, opts)


def type_weights(cand: Candidates, part_type_probabilities: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(G,) probability of each candidate's most probable type, and (G,) that type's index."""
    p = np.where(cand.types, np.asarray(part_type_probabilities, dtype=np.float64)[None, :], -1.0)
    best = np.argmax(p, axis=1)
    return np.maximum(p[np.arange(len(p)), best], 0.0), best


def _small_rotations(rotvec: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotation matrices of (N, 3) rotation vectors (Rodrigues)."""
    angle = np.linalg.norm(rotvec, axis=1)
    axis = rotvec / np.maximum(angle, 1e-300)[:, None]
    k = np.zeros((len(rotvec), 3, 3))
    k[:, 0, 1], k[:, 0, 2], k[:, 1, 2] = -axis[:, 2], axis[:, 1], -axis[:, 0]
    k -= np.transpose(k, (0, 2, 1))
    s, c = np.sin(angle)[:, None, None], np.cos(angle)[:, None, None]
    return np.eye(3) + s * k + (1.0 - c) * (k @ k)


GRAVITY = 9.81


def gravity_hold(
    p: np.ndarray, q: np.ndarray, frame: QualityFrame, mass: float, opts: RankOptions
) -> np.ndarray:
    """(G,) the ``hold`` factor (module doc) of contact pairs p, q (G, 3), z up, for an object of
    ``mass`` kg whose centre of mass is ``frame.center``."""
    return 1.0 / (1.0 + load_ratio(p, q, frame, mass, opts) ** 2)


def load_ratio(
    p: np.ndarray, q: np.ndarray, frame: QualityFrame, mass: float, opts: RankOptions
) -> np.ndarray:
    """(G,) normal force each contact needs to carry the object's weight, over ``opts.grip_force``
    (module doc; < 1: the pads can hold it)."""
    d = q - p
    w = np.maximum(np.linalg.norm(d, axis=1), 1e-6)
    axis = d / w[:, None]
    weight = np.array([0.0, 0.0, -mass * GRAVITY])
    torque = np.cross(frame.center - 0.5 * (p + q), weight)  # (G, 3) about the midpoint
    t_axis = np.einsum("ij,ij->i", torque, axis)
    t_across = np.linalg.norm(torque - t_axis[:, None] * axis, axis=1)
    g_across = np.linalg.norm(weight[None, :] - (axis @ weight)[:, None] * axis, axis=1)
    friction = 0.5 * g_across + t_across / w
    need = np.sqrt((friction / frame.mu) ** 2 + (0.5 * t_axis / max(frame.torsional, 1e-9)) ** 2)
    return need / max(opts.grip_force, 1e-9)


def robust_epsilon(
    sq,
    cand: Candidates,
    spec: GripperSpec,
    frame: QualityFrame,
    rng: np.random.Generator,
    opts: RankOptions,
) -> np.ndarray:
    """(G,) mean epsilon over ``opts.pose_samples`` perturbed poses of each candidate (see module doc)."""
    g, s = len(cand), opts.pose_samples
    if g == 0:
        return np.zeros(0)
    rot = np.repeat(cand.rotation, s, axis=0)
    rot = rot @ _small_rotations(rng.normal(0.0, np.deg2rad(opts.pose_sigma_deg), (g * s, 3)))
    origin = np.repeat(cand.origin, s, axis=0) + rng.normal(0.0, opts.pose_sigma_m, (g * s, 3))
    width = np.repeat(cand.width, s)
    jaw_z = spec.pad_center_z(width) + np.repeat(cand.slide, s) * spec.pad_size[2]
    centers = origin + jaw_z[:, None] * rot[:, :, 2]
    pairs, hit = jaw_contacts(sq, centers, rot[:, :, 0], spec.max_opening)
    eps = np.zeros(g * s)
    if hit.any():
        eps[hit] = pair_epsilon(pairs, frame, opts)
    return eps.reshape(g, s).mean(axis=1)
