"""Disturbance test of a lifted object, in the DexGraspBench manner, on a copy of the simulation.

The object is pushed at its centre of mass by a world-frame force (``MjData.xfrc_applied``) along
+x, -x, +y, -y, +z, -z in turn, each push starting from the same post-lift state copied into a
scratch ``MjData`` (the trial's own state is not touched), with the hand held where it is and closed.
A push of ``force_ratio`` x the object's weight lasts ``push_s``; the grasp passes when under every
push the object stays within ``tol_m`` and ``tol_deg`` of its post-lift pose in the hand base frame.

Then, in the same copy, the force grows geometrically from that push to ``ramp_max`` x the weight over
``ramp_s``; the largest force under which the object is still within the tolerances is the
direction's survived force, and the smallest over the directions is ``max_force_ratio`` (a continuous
robustness figure, in weights). A direction that fails its push is ramped instead from zero to the
push over ``ramp_s`` from the post-lift state, so weak grasps get a figure below ``force_ratio``.

A push or ramp stops as soon as the object leaves the tolerances, so a failed direction's
displacement is the one at which it was stopped (just over a tolerance), not the end of a fall.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import mujoco
import numpy as np

__all__ = ["DIRECTIONS", "Disturbance", "pose_change", "push_test"]

#: Push directions (world frame) and their labels.
DIRECTIONS: tuple[str, ...] = ("+x", "-x", "+y", "-y", "+z", "-z")
_UNIT = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], dtype=float)


def pose_change(ref: np.ndarray, cur: np.ndarray) -> tuple[float, float]:
    """Distance (m) and rotation angle (rad) between two poses (7,) x y z qw qx qy qz."""
    d = cur[:3] - ref[:3]
    dot = abs(float(cur[3:] @ ref[3:]))
    return math.sqrt(float(d @ d)), 2.0 * math.acos(min(1.0, dot))


@dataclass(frozen=True)
class Disturbance:
    """Outcome of the disturbance test (see module doc).

    Attributes:
        passed: the object stayed within the tolerances under every push.
        force_ratio: the push, in multiples of the object's weight.
        shift_mm: per direction of :data:`DIRECTIONS`, largest displacement of the object's centre of
            mass in the hand base frame during the push, mm (NaN where the test was abandoned).
        turn_deg: per direction, largest rotation of the object in the hand base frame, degrees.
        max_force_ratio: smallest over the directions of the largest force survived on the ramp, in
            weights (at most ``ramp_max``).
        survived_ratio: per direction, the largest force survived on the ramp, in weights.
        sim_steps: physics steps simulated on the copy.
        error: why the copy's simulation was abandoned (unstable), or None.
        wall_ms: wall time of the test, ms (not in :meth:`to_dict`: the dict stays deterministic).
    """

    passed: bool
    force_ratio: float
    shift_mm: tuple[float, ...]
    turn_deg: tuple[float, ...]
    max_force_ratio: float
    survived_ratio: tuple[float, ...]
    sim_steps: int
    error: str | None = None
    wall_ms: float = field(default=0.0, compare=False)

    def to_dict(self) -> dict:
        """JSON-ready dict; per-direction figures keyed by direction, None where not measured."""

        def per_dir(values) -> dict:
            pairs = zip(DIRECTIONS, values, strict=True)
            return {k: float(v) if math.isfinite(v) else None for k, v in pairs}

        return {
            "passed": bool(self.passed),
            "force_ratio": float(self.force_ratio),
            "shift_mm": per_dir(self.shift_mm),
            "turn_deg": per_dir(self.turn_deg),
            "max_force_ratio": float(self.max_force_ratio),
            "survived_ratio": per_dir(self.survived_ratio),
            "sim_steps": int(self.sim_steps),
            "error": self.error,
        }


class _Push:
    """Steps a scratch copy under a push and tracks the object's pose change in the hand frame."""

    def __init__(self, scene, work: mujoco.MjData, ref: np.ndarray, tol_m: float, tol_rad: float, k: int):
        self.scene, self.m, self.d = scene, scene.model, work
        self.ref, self.tol_m, self.tol_rad, self.k = ref, tol_m, tol_rad, k
        self.steps = 0
        self.worst_m = self.worst_rad = 0.0

    def step(self) -> bool:
        """Simulate ``k`` steps; True while the object is within the tolerances.

        Raises:
            FloatingPointError: the copy went unstable (NaN, MuJoCo's bad-acceleration reset).
        """
        t = self.d.time
        mujoco.mj_step(self.m, self.d, self.k)
        self.steps += self.k
        if not self.d.time > t or not np.isfinite(self.d.qpos).all():
            raise FloatingPointError("unstable simulation during the disturbance test")
        dm, drad = pose_change(self.ref, self.scene.object_in_hand(self.d))
        self.worst_m, self.worst_rad = max(self.worst_m, dm), max(self.worst_rad, drad)
        return dm < self.tol_m and drad < self.tol_rad


def push_test(
    scene,
    data: mujoco.MjData,
    *,
    force_ratio: float = 1.0,
    push_s: float = 1.0,
    tol_m: float = 0.02,
    tol_deg: float = 15.0,
    ramp_max: float = 20.0,
    ramp_s: float = 0.5,
    steps_per_check: int = 5,
) -> Disturbance:
    """Push the object of ``scene`` (state ``data``, left untouched) in the six directions.

    Args:
        scene: the :class:`sim.scene.Scene`; data: its state after the lift (the hand closed on the
            object, the mocap target where the hand should stay).
        force_ratio: the push, in weights; push_s: its duration, s.
        tol_m, tol_deg: allowed displacement (m) and rotation (deg) in the hand base frame.
        ramp_max: the ramp's end, in weights; ramp_s: its duration, s.
        steps_per_check: physics steps between two checks of the object's pose.

    Returns:
        The :class:`Disturbance`.
    """
    t0 = time.perf_counter()
    m, body, k = scene.model, scene.object_body, steps_per_check
    weight = scene.object_mass * float(np.linalg.norm(m.opt.gravity))
    dt = m.opt.timestep * k
    n_push, n_ramp = max(1, round(push_s / dt)), max(1, round(ramp_s / dt))
    up = (np.arange(1, n_ramp + 1) / n_ramp)[:, None]
    ramp_up = force_ratio * (ramp_max / force_ratio) ** up[:, 0]  # geometric, from the push on
    ramp_zero = force_ratio * up[:, 0]  # linear, from zero, for a direction that failed its push
    ref = scene.object_in_hand(data)
    work = mujoco.MjData(m)
    shift, turn, survived, held_all = [math.nan] * 6, [math.nan] * 6, [0.0] * 6, True
    steps, error = 0, None
    try:
        for i, u in enumerate(_UNIT):
            mujoco.mj_copyData(work, m, data)
            push = _Push(scene, work, ref, tol_m, math.radians(tol_deg), k)
            work.xfrc_applied[body, :3] = force_ratio * weight * u
            held = all(push.step() for _ in range(n_push))  # all() stops at the first failure
            held_all &= held
            shift[i], turn[i] = 1e3 * push.worst_m, math.degrees(push.worst_rad)
            ramp, best = (ramp_up, force_ratio) if held else (ramp_zero, 0.0)
            if not held:
                mujoco.mj_copyData(work, m, data)
            for ratio in ramp:
                work.xfrc_applied[body, :3] = ratio * weight * u
                if not push.step():
                    break
                best = float(ratio)
            survived[i] = best
            steps += push.steps
    except FloatingPointError as err:
        error, held_all = str(err), False
    return Disturbance(
        passed=bool(held_all),
        force_ratio=float(force_ratio),
        shift_mm=tuple(shift),
        turn_deg=tuple(turn),
        max_force_ratio=float(min(survived)),
        survived_ratio=tuple(survived),
        sim_steps=steps,
        error=error,
        wall_ms=1e3 * (time.perf_counter() - t0),
    )
