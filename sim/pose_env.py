"""Gymnasium environment, continuous: place the grasp on a part's surface; MuJoCo judges.

    import gymnasium, sim
    env = gymnasium.make("geongrasp/GraspPose-v0", objects="daily", tasks=("lift",))
    obs, info = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())

The episodes, observations, rewards and ``info`` keys are those of ``geongrasp/GraspRegion-v0``
(:class:`sim.env.GraspRegionEnv`, whose options it takes); only the action differs. Instead of a part
and a grasp type for the planner to fill in, the action places the grasp itself:

Action (``Box(-1, 1, (4,), float32)``):

- ``a[0]``: the part, ``floor((a[0] + 1) / 2 * k)`` of the ``k`` parts perceived (parts largest first,
  as in the observation; ``a[0] = 1`` is the last);
- ``a[1]``, ``a[2]``: where on that part: the direction from the superquadric's centre, elevation
  ``a[1] pi / 2`` above the horizontal and azimuth ``a[2] pi`` about the vertical (object frame, z up:
  ``a[1] = 1`` is the top of the part); the grasp point is where the direction leaves the
  superquadric;
- ``a[3]``: the turn of the closing direction about the surface normal there, ``psi = a[3] pi / 2``,
  from the horizontal tangent (``psi = 0``: the jaws close horizontally).

The hand approaches against the surface normal at that point. Its pads close along the closing
direction on the widest section of the part under that point within the fingers' reach (of sections
as wide, the one nearest half a pad height deep first), centred on the chord the section cuts through
the superquadric, at each of the planner's pad slides in turn (the contacts at the pads' centre, then
nearer their tips); the first the hand can take is executed, the hand opened to the planner's
pre-grasp opening for its width. No trial runs, reward 0 and ``info["reason"]`` says why, where no
closing line there cuts the part within the gripper's opening, or where the hand would reach below
the table or pass through the object's points at every section and slide (the planner's own tests
of its candidates). ``info["grasp_type"]`` names the approach: ``top`` within 45 degrees of straight
down, else ``side``; ``info["epsilon"]`` is the Ferrari-Canny epsilon of the contacts on the
superquadric, as ``planner`` ranks its own (0.0, and the pose zeros, where no trial runs).
"""

from __future__ import annotations

import numpy as np
from gymnasium import spaces

from sim.env import MAX_PARTS, GraspRegionEnv

__all__ = ["GraspPoseEnv", "POSE_ENV_ID", "place_grasp"]

POSE_ENV_ID = "geongrasp/GraspPose-v0"


#: Depths below the surface point at which :func:`place_grasp` tries the closing line; sections within
#: this width (m) of the widest count as wide as it.
_DEPTHS, _WIDTH_TIE = 16, 0.001


def _tangent(normal: np.ndarray, axis: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """A unit tangent at a surface point: perpendicular to the normal and to ``axis`` (``fallback``
    where the two are parallel)."""
    t = np.cross(normal, axis)
    if np.linalg.norm(t) < 1e-6:
        t = np.cross(normal, fallback)
    return t / np.linalg.norm(t)


def place_grasp(sq, spec, elevation: float, azimuth: float, psi: float):
    """The grasps an action places on a superquadric (see the module docs), as planner candidates
    (``planner.grasping.candidates.Candidates`` in the superquadric's frame; ``slide`` says where on
    the pads the contacts are) in order of preference: the widest section first, then each pad slide;
    with the contact pairs (``planner.grasping.contacts.ContactPairs``) that ``Candidates.pair``
    indexes, and ""; or ``(None, None, reason)`` where no closing line at that point cuts the part
    within ``spec``'s opening."""
    from planner.grasping.candidates import Candidates, pad_slides
    from planner.grasping.contacts import first_exit, jaw_contacts
    from planner.grasping.plan import SynthesisOptions

    centre = np.asarray(sq.translation, dtype=float)
    reach = 4.0 * float(np.max(sq.scale))  # past any point of the superquadric from inside it
    ray = np.array(
        [np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)]
    )
    out, found = first_exit(sq, centre[None], ray[None], reach)
    if not found[0]:  # a bent or tapered part may not hold its own centre
        return None, None, "the part's surface is not found in that direction from its centre"
    s = centre[None] + out[0] * ray[None]
    n = sq.normals(s)[0]
    z = -n  # the approach: from the palm toward the object
    t1 = _tangent(n, np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0]))
    x = np.cos(psi) * t1 + np.sin(psi) * np.cross(n, t1)
    thickness, found = first_exit(sq, s - 1e-4 * n, z[None], reach)
    deepest = min(float(thickness[0]) if found[0] else reach, spec.finger_length)
    depths = np.linspace(0.002, max(deepest - 0.002, 0.002), _DEPTHS)
    pairs, hit = jaw_contacts(sq, s + depths[:, None] * z, np.tile(x, (_DEPTHS, 1)), spec.max_opening)
    if not hit.any():
        return None, None, "the closing line there does not cut the part within the gripper's opening"
    # the widest sections first (a narrower one leaves the part wider than the jaws past the pads);
    # sections as wide, nearest half a pad height deep first
    d, w = depths[hit], pairs.width
    order = np.lexsort((np.abs(d - 0.5 * float(spec.pad_size[2])), -np.round(w / _WIDTH_TIE)))
    slides = pad_slides(spec, SynthesisOptions())
    sec, sl = np.repeat(order, len(slides)), np.tile(slides, len(order))
    width = w[sec]
    offset = spec.pad_center_z(width) + sl * float(spec.pad_size[2])  # the contacts' z in the frame
    origin = pairs.center[sec] - offset[:, None] * z
    g = len(sec)
    rotation = np.broadcast_to(np.column_stack([x, np.cross(z, x), z]), (g, 3, 3)).copy()
    cand = Candidates(origin, rotation, sec, np.zeros(g, np.int64), width, sl, np.zeros((g, 3), bool))
    return cand, pairs, ""


#: The eight corners of a box (lower, upper) as indices into its two rows.
_CORNERS = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)])


def first_free(cand, spec, points: np.ndarray, table: float, rng: np.random.Generator) -> tuple[int, str]:
    """The first candidate the hand can take, tested as the planner tests its own (its boxes: the
    fingers at the grasp, the hand swept back along the approach, the pads' closing paths, against the
    table and the object's points), and "", or -1 and why none can be taken."""
    from planner.grasping.candidates import _hand_box_sets, collision_free, voxel_thin
    from planner.grasping.plan import SynthesisOptions

    opts = SynthesisOptions()
    boxes = _hand_box_sets(spec, cand.width, opts)  # (G, M, 2, 3), grasp frame
    corners = boxes[:, :, _CORNERS, [0, 1, 2]].reshape(len(cand), -1, 3)
    lowest = (cand.origin[:, None, :] + corners @ cand.rotation.transpose(0, 2, 1))[..., 2].min(axis=1)
    above = np.flatnonzero(lowest >= table + opts.table_clearance)
    if not len(above):
        return -1, "the hand at that pose would reach below the table"
    free = collision_free(cand.select(above), spec, voxel_thin(points, opts.voxel, rng), opts)
    if not free.any():
        return -1, "the hand at that pose would pass through the object's points"
    return int(above[np.argmax(free)]), ""


class GraspPoseEnv(GraspRegionEnv):
    """Place the grasp on a perceived part's surface (two surface angles and a closing angle) for a
    task; the options are :class:`sim.env.GraspRegionEnv`'s (``invalid_action`` is moot: every action
    in the box is valid)."""

    def __init__(self, **options):
        super().__init__(**options)
        self.action_space = spaces.Box(-1.0, 1.0, (4,), dtype=np.float32)

    def step(self, action):
        from planner.errors import InputError
        from planner.grasping.candidates import pregrasp_opening
        from planner.grasping.plan import SynthesisOptions, _quality_frame, pose_from_frame
        from planner.grasping.ranking import RankOptions, pair_epsilon

        if self._model is None:
            raise InputError("step() before reset()")
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (4,) or not np.isfinite(a).all():
            raise InputError(f"a GraspPose-v0 action is 4 finite numbers in [-1, 1]; got {action!r}")
        a = np.clip(a, -1.0, 1.0)
        k = min(len(self._model.parts), MAX_PARTS)
        part = min(k - 1, int((a[0] + 1.0) / 2.0 * k))
        sq = self._model.parts[part].superquadric
        cand, pairs, reason = place_grasp(sq, self.gripper, a[1] * np.pi / 2, a[2] * np.pi, a[3] * np.pi / 2)
        reward, trial, on_part, grasp, gtype = 0.0, None, None, None, ""
        if cand is not None:
            gtype = "top" if -cand.rotation[0, 2, 2] >= np.cos(np.radians(45.0)) else "side"
            table = self._support_z if self._support_z is not None else float(self._model.points[:, 2].min())
            test_rng = np.random.default_rng(int(self._step_rng.integers(2**31)))
            best, reason = first_free(cand, self.gripper, self._model.points, table, test_rng)
            if best >= 0:
                pose = pose_from_frame(cand.origin[best : best + 1], cand.rotation[best : best + 1])[0]
                opening = float(pregrasp_opening(self.gripper, cand.width[best], SynthesisOptions()))
                frame = _quality_frame(self._model, self.gripper, None)
                grasp = _Placed(pose, float(pair_epsilon(pairs, frame, RankOptions())[cand.pair[best]]))
                reward, trial, on_part = self._execute(pose, opening)
        info = self._step_info(part, gtype, grasp, reason, trial, on_part, False)
        info["is_success"] = reward == 1.0
        obs, _ = self._observation()
        return obs, reward, True, False, info


class _Placed:
    """What ``GraspRegionEnv._step_info`` reads of a grasp: its pose and epsilon."""

    def __init__(self, pose: np.ndarray, epsilon: float):
        self.pose, self.epsilon = pose, epsilon
