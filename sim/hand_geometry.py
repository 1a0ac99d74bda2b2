"""Measure a parallel-jaw hand's :class:`planner.GripperSpec` from its MuJoCo Menagerie model.

The hand is compiled alone with gravity off, its actuators are driven from open to closed in steps,
and at each step (once the fingers have stopped) the collision geometry is read in the grasp frame:
the distance between the pad faces (the opening), the pads' height, one axis-aligned box per moving
body of the +x finger, and the boxes of the bodies that never move (the palm). What the planner plans
with is then what the judge executes.
"""

from __future__ import annotations

import mujoco
import numpy as np

from planner.errors import HandModelError
from planner.grasping.gripper import GripperSpec
from sim.poses import quat_to_mat

__all__ = ["measure_gripper_spec"]

#: The -x finger must mirror the +x finger to this tolerance (m) for the spec's symmetry to hold.
_MIRROR_TOL = 1e-3
#: Openings closer than this (m) are one sample of the table.
_OPENING_RES = 2e-4


def _geom_vertices(m: mujoco.MjModel, d: mujoco.MjData, g: int) -> np.ndarray | None:
    """(V, 3) world vertices of a mesh or box geom (None for other types)."""
    if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH:
        mesh = m.geom_dataid[g]
        start, n = m.mesh_vertadr[mesh], m.mesh_vertnum[mesh]
        local = m.mesh_vert[start : start + n]
    elif m.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX:
        corners = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], dtype=float)
        local = corners * m.geom_size[g]
    else:
        return None
    return local @ d.geom_xmat[g].reshape(3, 3).T + d.geom_xpos[g]


def _moving_bodies(m: mujoco.MjModel) -> np.ndarray:
    """(nbody,) bool: the body or one of its ancestors has a joint."""
    moving = np.zeros(m.nbody, dtype=bool)
    for b in range(1, m.nbody):
        parent = m.body_parentid[b]
        moving[b] = m.body_jntnum[b] > 0 or moving[parent]
    return moving


def _settle(m: mujoco.MjModel, d: mujoco.MjData, ctrl: np.ndarray, seconds: float = 3.0) -> None:
    mujoco.mj_resetData(m, d)
    d.ctrl[:] = ctrl
    for _ in range(int(seconds / m.opt.timestep)):
        mujoco.mj_step(m, d)
        if d.time > 0.3 and np.abs(d.qvel).max() < 1e-4:
            break
    mujoco.mj_forward(m, d)


def _body_boxes(m, d, bodies, to_grasp) -> dict[int, np.ndarray]:
    """{body: (2, 3) lower/upper corner of its collision geoms in the grasp frame}."""
    out = {}
    for b in bodies:
        verts = [
            _geom_vertices(m, d, g)
            for g in range(m.ngeom)
            if m.geom_bodyid[g] == b and (m.geom_contype[g] or m.geom_conaffinity[g])
        ]
        verts = [v for v in verts if v is not None]
        if verts:
            v = to_grasp(np.vstack(verts))
            out[b] = np.stack([v.min(axis=0), v.max(axis=0)])
    return out


def measure_gripper_spec(hand, *, samples: int = 15, torsional_friction: float | None = None) -> GripperSpec:
    """The :class:`GripperSpec` of a two-pad hand, measured on its model.

    Args:
        hand: a :class:`sim.hands.Hand` with two pads.
        samples: actuator steps from open to closed.
        torsional_friction: the pads' torsional friction, m (default: the scene's, ``sim.scene.CONTACT``).

    Raises:
        HandModelError: the hand has not two pads, or its fingers are not mirror images in x.
    """
    if len(hand.pad_bodies) != 2:
        from sim.hands import PLANNED_HANDS

        raise HandModelError(
            f"{hand.name}: a gripper spec describes a two-pad (parallel-jaw) hand; this one has "
            f"{len(hand.pad_bodies)} fingertips (the planner plans for {', '.join(PLANNED_HANDS)}; "
            "`geongrasp trial` executes any hand)"
        )
    if torsional_friction is None:
        from sim.scene import CONTACT

        torsional_friction = CONTACT.pad_torsional
    m = hand.spec().compile()
    m.opt.gravity[:] = 0.0
    d = mujoco.MjData(m)
    rot = quat_to_mat(hand.pose_grasp_in_base[3:])
    origin = hand.pose_grasp_in_base[:3]

    def to_grasp(p: np.ndarray) -> np.ndarray:
        return (p - origin) @ rot

    moving = _moving_bodies(m)
    pads = [m.body(name).id for name in hand.pad_bodies]
    palm = [b for b in range(1, m.nbody) if not moving[b]]
    openings, pad_z, fingers = [], [], []
    for s in np.linspace(0.0, 1.0, samples):
        _settle(m, d, (1.0 - s) * hand.open() + s * hand.close())
        boxes = _body_boxes(m, d, [b for b in range(1, m.nbody) if moving[b]], to_grasp)
        pad_boxes = [boxes[p] for p in pads]
        right = int(np.argmax([0.5 * (b[0, 0] + b[1, 0]) for b in pad_boxes]))
        rpad, lpad = pad_boxes[right], pad_boxes[1 - right]
        side = {b: np.sign(0.5 * (box[0, 0] + box[1, 0])) for b, box in boxes.items()}
        r_bodies = [pads[right]] + [b for b in boxes if side[b] > 0 and b != pads[right]]
        l_bodies = [pads[1 - right]] + [b for b in boxes if side[b] < 0 and b != pads[1 - right]]
        r = np.stack([boxes[b] for b in r_bodies])
        l_mirror = np.stack([boxes[b] for b in l_bodies])
        l_mirror[:, 0, 0], l_mirror[:, 1, 0] = -l_mirror[:, 1, 0], -l_mirror[:, 0, 0].copy()
        if (
            r.shape != l_mirror.shape
            or np.abs(np.sort(r, axis=0) - np.sort(l_mirror, axis=0)).max() > _MIRROR_TOL
        ):
            raise HandModelError(f"{hand.name}: its fingers are not mirror images in the grasp frame's x")
        openings.append(max(float(rpad[0, 0] - lpad[1, 0]), 0.0))
        pad_z.append(float(0.5 * (rpad[0, 2] + rpad[1, 2])))
        fingers.append(r)
        if s == 0.0:
            pad_size = rpad[1] - rpad[0]
    order = np.argsort(openings)
    keep = [order[0]]
    for i in order[1:]:
        if openings[i] - openings[keep[-1]] > _OPENING_RES:
            keep.append(i)
    palm_boxes = np.stack(list(_body_boxes(m, d, palm, to_grasp).values()))
    friction = min(
        float(m.geom_friction[g, 0])
        for g in range(m.ngeom)
        if m.geom_bodyid[g] in pads and (m.geom_contype[g] or m.geom_conaffinity[g])
    )
    return GripperSpec(
        name=hand.name,
        openings=np.array(openings)[keep],
        pad_z=np.array(pad_z)[keep],
        pad_size=pad_size,
        finger_boxes=np.stack(fingers)[keep],
        palm_boxes=palm_boxes,
        friction=friction,
        torsional_friction=float(torsional_friction),
    )
