"""Execute one grasp in MuJoCo and judge it by what the object does: lifted, task success, slip.

A trial runs phases on a compiled :class:`sim.scene.Scene`: ``pregrasp`` (the hand, open, placed
``backoff`` behind the grasp pose along -approach), ``approach``, ``close`` (until the fingers stop),
``lift`` (15 cm), then the task: ``lift`` holds 2 s while shaking +-3 cm at 2 Hz along world x;
``pour`` tilts the hand 90 deg about a horizontal axis through the grasp centre (perpendicular to the
closing axis, or along the approach if the closing axis is vertical) and holds 1 s; ``place`` carries
the object 20 cm along world y, lowers it until it touches the table, opens, backs off and lets it
settle. Phases end when their goal is reached; a dropped object, or nothing lifted, ends the trial.

Judgement, by the object's motion (which links touch it is reported, not required). The *in-hand
pose* is the object's centre of mass and orientation in the hand base frame; its reference is taken
when the fingers have closed. *Held*: the in-hand pose is within ``hold_tol_m`` and ``hold_tol_deg``
of the reference and some link of the hand touches the object. *Dropped*: not held for ``drop_s``
(the object fell or slid away from the hand). *lifted*: at the end of the lift phase the object rose
>= ``lifted_rise`` and is held. *task_success*: ``lift`` - still held and risen at the end of the
shake; ``pour`` - still held and the object's z axis tilted >= ``pour_deg`` - 15 deg; ``place`` -
released (no hand contact), resting, within ``place_tolerance`` of the target and within
``upright_deg`` of upright. *slip*: largest change of the object's pose in the hand base frame over
the task phase (until release for ``place``). *close shift*: how far the object moved (world frame)
while the fingers closed: near zero when the fingers met it where the plan's contacts are.
*penetration*: deepest hand-object overlap with the open hand teleported to the grasp pose. Beside
the judgement, at the end of the lift: the fingers whose net contact force on the object exceeds
``touch_n``, each finger's force and the whole hand's. An unstable simulation (NaN, a speed over
``max_speed``, MuJoCo's bad-acceleration reset) ends the trial with ``error`` set.

Hold tolerances (``hold_tol_m`` 30 mm, ``hold_tol_deg`` 30 deg), measured with
``benchmarks/bench_trial.py``: firm pad grasps move < 1 mm and < 1 deg in the hand between the end of
the close and the end of the lift; the heavy jug lifted by its handle turns in the hand by up to
10 mm and 8 deg while it rises and then holds (``python -m benchmarks.bench_grasp``, daily, 3 seeds:
its successful handle lifts); an object left behind or falling leaves 30 mm within 0.1 s of the hand's
rise (0.4 m/s).

After the lift (when ``disturbance`` is on) the :mod:`sim.disturbance` test pushes the object with its
weight along +-x, +-y, +-z (world) for 1 s each, on a copy of the state, and ramps the push up to find
the largest force it survives; the task then continues from the undisturbed state.

The hand is driven through its mocap target, updated every ``control_steps`` physics steps.

What the seed randomises: the grasp pose is perturbed by N(0, ``pose_noise_m``) per axis and a rotation
of N(0, ``pose_noise_deg``) per axis, and the object's friction is scaled by U(1 - j, 1 + j) with
j = ``friction_jitter``. Same seed, same result.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import mujoco
import numpy as np

from planner.errors import InputError
from planner.learning.demonstrations import TASKS
from sim.disturbance import Disturbance, pose_change, push_test
from sim.poses import (
    axis_angle_quat,
    grasp_pose,
    inv_pose,
    mul_pose,
    quat_mul_batch,
    quat_to_mat,
    relative_poses,
    slerp,
    validate_pose,
)
from sim.scene import Scene, build_scene

__all__ = [
    "TASKS",
    "TrialSettings",
    "PhaseRecord",
    "TrialResult",
    "Disturbance",
    "run_trial",
    "grasp_pose",
    "grasp_to_base_pose",
    "validate_pose",
    "validate_opening",
]

# TASKS (re-exported): the tasks' one definition, planner.learning.demonstrations'.


@dataclass(frozen=True)
class TrialSettings:
    """Motion, timing and success thresholds of a trial (metres, seconds, degrees, newtons).

    Attributes:
        backoff: pre-grasp distance behind the grasp pose along -approach, m.
        approach_speed, lift_speed, carry_speed: hand speeds, m/s.
        lift_height: how far the hand lifts, m. lifted_rise: rise that counts as lifted, m.
        hold_s: lift task hold, s; shake_amplitude (m) and shake_hz (Hz) of the shake during it.
        pour_deg: tilt of the pour task, deg; pour_s: tilt duration, s; pour_hold_s: hold after, s.
        place_offset: carry distance of the place task along world y, m; place_tolerance: allowed
            distance of the placed object from the target, m; upright_deg: allowed tilt when placed, deg.
        hold_tol_m, hold_tol_deg: how far (m) and how much (deg) the object may move in the hand base
            frame, from its pose when the fingers closed, and still count as held (see module doc).
        touch_n: net contact force of a finger on the object that counts as touching, N (reported).
        drop_s: time without a hold after which the object counts as dropped, s.
        disturbance: run the disturbance test after the lift (:mod:`sim.disturbance`).
        disturb_ratio: its push, in multiples of the object's weight; disturb_s: each push, s.
        disturb_tol_m, disturb_tol_deg: allowed displacement (m) and turn (deg) under a push.
        disturb_ramp_max: end of the force ramp, in weights; disturb_ramp_s: its duration, s.
        control_steps: physics steps per control update.
        pose_noise_m, pose_noise_deg, friction_jitter: seed-driven perturbations (see module doc).
        max_speed: a speed above this marks the simulation unstable: the norm of the hand's joint
            velocities (m/s and rad/s), or the fastest point of the object (its linear speed plus its
            angular speed times its reach from its origin, m/s: a light ring spinning at 45 rad/s out
            of the pads moves at 1 m/s, and is not a simulation gone wrong).
    """

    backoff: float = 0.06
    approach_speed: float = 0.3
    lift_height: float = 0.15
    lift_speed: float = 0.4
    carry_speed: float = 0.4
    lifted_rise: float = 0.10
    hold_s: float = 2.0
    shake_amplitude: float = 0.03
    shake_hz: float = 2.0
    pour_deg: float = 90.0
    pour_s: float = 0.75
    pour_hold_s: float = 1.0
    place_offset: float = 0.20
    place_tolerance: float = 0.03
    upright_deg: float = 15.0
    hold_tol_m: float = 0.03
    hold_tol_deg: float = 30.0
    touch_n: float = 0.2
    drop_s: float = 0.1
    disturbance: bool = True
    disturb_ratio: float = 1.0
    disturb_s: float = 1.0
    disturb_tol_m: float = 0.02
    disturb_tol_deg: float = 15.0
    disturb_ramp_max: float = 20.0
    disturb_ramp_s: float = 0.5
    control_steps: int = 5
    pose_noise_m: float = 0.001
    pose_noise_deg: float = 1.0
    friction_jitter: float = 0.1
    max_speed: float = 50.0

    def __post_init__(self) -> None:
        def finite(v) -> bool:
            return isinstance(v, int | float | np.number) and not isinstance(v, bool) and bool(np.isfinite(v))

        positive = (
            "approach_speed", "lift_speed", "carry_speed", "max_speed", "hold_tol_m", "hold_tol_deg",
            "disturb_ratio", "disturb_s", "disturb_tol_m", "disturb_tol_deg", "disturb_ramp_s",
        )  # fmt: skip
        numbers = {k: v for k, v in vars(self).items() if k != "disturbance"}
        bad = [k for k, v in numbers.items() if not finite(v) or (k in positive and v <= 0)]
        if not isinstance(self.disturbance, bool):
            bad.append("disturbance")
        if not isinstance(self.control_steps, int | np.integer) or self.control_steps < 1:
            bad.append("control_steps")
        if finite(self.friction_jitter) and not 0.0 <= self.friction_jitter < 1.0:
            bad.append("friction_jitter")
        ratio, ramp = self.disturb_ratio, self.disturb_ramp_max
        if finite(ratio) and finite(ramp) and ramp < ratio:
            bad.append("disturb_ramp_max")
        if bad:
            raise InputError(
                f"TrialSettings: bad {', '.join(sorted(set(bad)))} (numbers, finite; speeds, tolerances "
                "and disturbance settings > 0, disturb_ramp_max >= disturb_ratio, disturbance a bool, "
                "control_steps an integer >= 1, friction_jitter in [0, 1))"
            )


@dataclass(frozen=True)
class PhaseRecord:
    """One phase of a trial: name, first and last simulated step, and how it ended."""

    name: str
    start_step: int
    end_step: int
    outcome: str

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "start_step": self.start_step,
            "end_step": self.end_step,
            "outcome": self.outcome,
        }


@dataclass(frozen=True)
class TrialResult:
    """The outcome of one trial.

    Attributes:
        lifted: the object rose >= ``lifted_rise`` and was held (in the hand within the hold
            tolerances, touched by the hand) at the end of the lift phase.
        task_success: the task's own test passed (see module doc).
        slip_mm: largest displacement of the object in the hand base frame during the task phase, mm.
        slip_deg: largest rotation of the object in the hand frame during the task phase, degrees.
        penetration_mm: deepest hand-object interpenetration with the open hand at the grasp pose, mm.
        sim_steps: physics steps simulated. wall_ms: wall time of the trial (scene build excluded), ms.
        error: why the simulation was abandoned (unstable, NaN), or None.
        task, seed, hand: what was run.
        phases: the phases run, in order.
        max_pad_force_n: largest sum over the fingers of their net contact force on the object, N.
        times_s: (T,) float32 sample times, s (one sample per control update).
        object_pos: (T, 3) float32 object position, world, m.
        pad_forces: (T, P) float32 net contact force of each finger (pad) on the object, N.
        commands: (T, 7 + nu) float64 the mocap pose and controls applied before each sample (for replay).
        pose_pregrasp: (7,) world pose of the hand base at the start; friction_scale: the seed's factor.
        close_shift_mm, close_shift_deg: how far (mm, centre of mass) and how much (deg) the object
            moved in the world while the fingers closed.
        lift_shift_mm, lift_shift_deg: how far and how much it moved in the hand base frame from the
            end of the close to the end of the lift (what the hold tolerances are compared with).
        touching: the fingers (``hand.pad_bodies`` names) whose net contact force on the object
            exceeds ``touch_n`` at the end of the lift phase (or of the trial, if it ended before).
        finger_forces_n: net contact force of each finger (``hand.pad_bodies`` order) at that moment, N.
        link_forces_n: normal contact force of each hand body touching the object then (body names of
            the hand's model file), N: shows where the object bears when no pad does.
        hand_force_n: their sum, N.
        disturbance: the :class:`sim.disturbance.Disturbance` test after the lift, or None when it
            did not run (switched off, nothing lifted, or the trial ended before).
    """

    lifted: bool
    task_success: bool
    slip_mm: float
    slip_deg: float
    penetration_mm: float
    sim_steps: int
    wall_ms: float
    error: str | None
    task: str
    seed: int
    hand: str
    phases: tuple[PhaseRecord, ...]
    max_pad_force_n: float
    times_s: np.ndarray = field(repr=False)
    object_pos: np.ndarray = field(repr=False)
    pad_forces: np.ndarray = field(repr=False)
    commands: np.ndarray = field(repr=False)
    pose_pregrasp: np.ndarray = field(repr=False)
    friction_scale: float = 1.0
    close_shift_mm: float = 0.0
    close_shift_deg: float = 0.0
    lift_shift_mm: float = 0.0
    lift_shift_deg: float = 0.0
    touching: tuple[str, ...] = ()
    finger_forces_n: tuple[float, ...] = ()
    link_forces_n: dict[str, float] = field(default_factory=dict)
    hand_force_n: float = 0.0
    disturbance: Disturbance | None = None

    def to_dict(self, *, series: bool = False) -> dict:
        """JSON-ready dict with the DESIGN.md names; ``series`` adds the time series as lists."""
        d = {
            "lifted": bool(self.lifted),
            "task_success": bool(self.task_success),
            "slip_mm": float(self.slip_mm),
            "slip_deg": float(self.slip_deg),
            "penetration_mm": float(self.penetration_mm),
            "sim_steps": int(self.sim_steps),
            "wall_ms": float(self.wall_ms),
            "error": self.error,
            "task": self.task,
            "seed": int(self.seed),
            "hand": self.hand,
            "max_pad_force_n": float(self.max_pad_force_n),
            "close_shift_mm": float(self.close_shift_mm),
            "close_shift_deg": float(self.close_shift_deg),
            "lift_shift_mm": float(self.lift_shift_mm),
            "lift_shift_deg": float(self.lift_shift_deg),
            "touching": list(self.touching),
            "finger_forces_n": [float(f) for f in self.finger_forces_n],
            "link_forces_n": {k: float(v) for k, v in self.link_forces_n.items()},
            "hand_force_n": float(self.hand_force_n),
            "disturbance": self.disturbance.to_dict() if self.disturbance is not None else None,
            "phases": [p.to_dict() for p in self.phases],
        }
        if series:
            d["series"] = {
                "t_s": self.times_s.tolist(),
                "object_pos": self.object_pos.tolist(),
                "pad_forces": self.pad_forces.tolist(),
            }
        return d


class _Unstable(Exception):
    pass


class _Dropped(Exception):
    pass


def grasp_to_base_pose(scene: Scene, pose_grasp_in_object: np.ndarray) -> np.ndarray:
    """(7,) world pose of the hand base that puts the grasp frame at ``pose_grasp_in_object``."""
    world_grasp = mul_pose(scene.pose_object_rest, pose_grasp_in_object)
    return mul_pose(world_grasp, inv_pose(scene.hand.pose_grasp_in_base))


def _link_forces(scene: Scene) -> dict[str, float]:
    """Normal contact force of each hand body on the object now, N (bodies without contact left out)."""
    m, d = scene.model, scene.data
    n = d.ncon
    if n == 0:
        return {}
    g1, g2 = d.contact.geom1[:n], d.contact.geom2[:n]
    hand = np.zeros(m.ngeom, dtype=bool)
    hand[scene.binding.geom_ids] = True
    obj = scene.object_geoms
    out: dict[str, float] = {}
    buf = np.zeros(6)
    for i in np.flatnonzero((hand[g1] & obj[g2]) | (hand[g2] & obj[g1])):
        mujoco.mj_contactForce(m, d, int(i), buf)
        geom = g1[i] if hand[g1[i]] else g2[i]
        name = m.body(m.geom_bodyid[geom]).name.split("/", 1)[-1]  # without the scene's "hand/" prefix
        out[name] = out.get(name, 0.0) + float(buf[0])
    return dict(sorted(out.items()))


def _perturb(pose: np.ndarray, rng: np.random.Generator, s: TrialSettings) -> np.ndarray:
    dpos = rng.normal(0.0, s.pose_noise_m, 3)
    rotvec = rng.normal(0.0, np.deg2rad(s.pose_noise_deg), 3)
    angle = float(np.linalg.norm(rotvec))
    dq = axis_angle_quat(rotvec / angle, angle) if angle > 0 else np.array([1.0, 0, 0, 0])
    quat = np.zeros(4)
    mujoco.mju_mulQuat(quat, pose[3:], dq)
    return np.concatenate([pose[:3] + dpos, quat])


# ---------------------------------------------------------------- the trial
class _Trial:
    """State of one running trial: steps the scene, records samples, knows when the object is held.

    Per control period it copies ``qpos`` and the pad forces and, once the fingers have closed,
    compares the object's pose in the hand with the reference; slip is computed once at the end from
    the log (keeps the per-step overhead small next to ``mj_step``).
    """

    def __init__(self, scene: Scene, s: TrialSettings, max_samples: int):
        self.scene, self.s = scene, s
        self.m, self.d = scene.model, scene.data
        self.k = s.control_steps
        self.dt = self.m.opt.timestep * self.k
        self.steps = 0
        nu, npads = self.m.nu, len(scene.hand.pad_bodies)
        self.qpos = np.empty((max_samples, self.m.nq))
        self.force2 = np.empty((max_samples, npads))  # squared finger forces, N^2
        self.cmd = np.empty((max_samples, 7 + nu))
        self.n = 0
        self.target = scene.pose_hand_base
        self.ctrl = self.d.ctrl.copy()
        self.phases: list[PhaseRecord] = []
        self.held = False
        self.unheld_s = 0.0
        self.reference: np.ndarray | None = None  # (7,) the object in the hand when the fingers closed
        self.shift = (0.0, 0.0)  # in-hand pose change from the reference, m and rad
        self.slip_window: list[int] = []  # [first, last) samples over which slip is measured
        self._oq, self._hq = scene.object_qpos, scene.hand_qpos
        self._bind = scene.binding
        self._tol_m, self._tol_rad = s.hold_tol_m, np.deg2rad(s.hold_tol_deg)
        self._speed2 = s.max_speed**2
        self._od = scene.object_dof
        geoms = np.flatnonzero(self.m.geom_bodyid == scene.object_body)
        self._reach = float(
            max((np.linalg.norm(self.m.geom_pos[g]) + self.m.geom_rbound[g] for g in geoms), default=0.0)
        )
        # Views into MjData (its buffers do not move) and a matrix that sums squared force components.
        self._mocap_pos = self.d.mocap_pos[scene.mocap]
        self._mocap_quat = self.d.mocap_quat[scene.mocap]
        self._sensor = scene.touch_slice
        self._sum_force2 = np.zeros((4 * npads, npads))
        for i in range(npads):
            self._sum_force2[4 * i + 1 : 4 * i + 4, i] = 1.0

    @property
    def object_z(self) -> float:
        return float(self.d.qpos[self._oq + 2])

    @property
    def forces(self) -> np.ndarray:
        """(n, P) finger forces of the samples so far, N."""
        return np.sqrt(self.force2[: self.n])

    def last_force(self) -> np.ndarray:
        return np.sqrt(self.force2[self.n - 1])

    def set_target(self, pose: np.ndarray) -> None:
        self.target = pose
        self._mocap_pos[:] = pose[:3]
        self._mocap_quat[:] = pose[3:]

    def set_ctrl(self, ctrl: np.ndarray) -> None:
        self._bind.set_ctrl(self.d, ctrl)
        self.ctrl = self.d.ctrl.copy()

    def step(self) -> None:
        """One control period: simulate, record a sample, check stability and the hold."""
        d, n = self.d, self.n
        if n == len(self.qpos):
            raise _Unstable("trial exceeded its sample budget")
        self.cmd[n, :7] = self.target
        self.cmd[n, 7:] = self.ctrl
        try:
            mujoco.mj_step(self.m, d, self.k)
        except (mujoco.FatalError, mujoco.UnexpectedError) as err:
            raise _Unstable(f"unstable simulation: MuJoCo failed ({err})") from err
        self.steps += self.k
        qvel = d.qvel
        o = qvel[self._od : self._od + 6]
        lin, ang = o[:3] @ o[:3], o[3:] @ o[3:]
        fastest = np.sqrt(lin) + np.sqrt(ang) * self._reach
        if not (qvel @ qvel - lin - ang < self._speed2 and fastest < self.s.max_speed):  # also catches NaN
            raise _Unstable(
                f"unstable simulation: the hand's joint speeds or the object's over {self.s.max_speed} "
                "(m/s, rad/s) or NaN"
            )
        if d.time < self.steps * self.m.opt.timestep - 1e-9:  # MuJoCo resets the state on bad qacc
            raise _Unstable("unstable simulation: bad accelerations (MuJoCo reset the state)")
        self.qpos[n] = d.qpos
        sensed = d.sensordata[self._sensor]
        self.force2[n] = (sensed * sensed) @ self._sum_force2
        self.n = n + 1
        if self.reference is not None:
            dm, drad = self.shift = pose_change(self.reference, self.scene.object_in_hand())
            self.held = dm < self._tol_m and drad < self._tol_rad and self.scene.hand_touches_object()
        self.unheld_s = 0.0 if self.held else self.unheld_s + self.dt

    def take_reference(self) -> None:
        """The object's pose in the hand now is the one it must keep to count as held."""
        self.reference = self.scene.object_in_hand()
        self.shift = (0.0, 0.0)
        self.held = self.scene.hand_touches_object()
        self.unheld_s = 0.0

    def touching(self) -> tuple[tuple[str, ...], tuple[float, ...], dict[str, float]]:
        """Fingers pressing on the object over ``touch_n``, each finger's force (N) and each link's.

        Finger forces are the contact sensors' net force per finger; link forces the normal forces
        of the current contacts summed per hand body (a hook on a link shows there), N.
        """
        hand = self.scene.hand
        f = self.last_force() if self.n else np.zeros(len(hand.pad_bodies))
        names = tuple(b for b, fi in zip(hand.pad_bodies, f, strict=True) if fi > self.s.touch_n)
        return names, tuple(float(x) for x in f), _link_forces(self.scene)

    def start_slip(self) -> None:
        self.slip_window = [self.n, -1]

    def stop_slip(self) -> None:
        if self.slip_window:
            self.slip_window[1] = self.n

    def slip(self) -> tuple[float, float]:
        """Largest object displacement (mm) and rotation (deg) in the hand base frame over the window."""
        if not self.slip_window:
            return 0.0, 0.0
        first, last = self.slip_window[0], self.slip_window[1] if self.slip_window[1] >= 0 else self.n
        if last - first < 1:
            return 0.0, 0.0
        q = self.qpos[max(first - 1, 0) : last]
        rel_pos, rel_quat = relative_poses(q[:, self._hq : self._hq + 7], q[:, self._oq : self._oq + 7])
        dpos = np.linalg.norm(rel_pos - rel_pos[0], axis=1).max()
        dots = np.clip(np.abs(rel_quat @ rel_quat[0]), 0.0, 1.0)
        return 1e3 * float(dpos), float(np.rad2deg(2.0 * np.arccos(dots.min())))

    def dropped(self) -> bool:
        return self.unheld_s >= self.s.drop_s

    def phase(self, name: str, outcome: str, start: int) -> None:
        self.phases.append(PhaseRecord(name, start, self.steps, outcome))

    def move(self, name: str, goal: np.ndarray, speed: float, *, check_drop: bool) -> None:
        """Move the target linearly to ``goal`` (position and slerped orientation) at ``speed`` m/s."""
        start = self.target.copy()
        dist = float(np.linalg.norm(goal[:3] - start[:3]))
        n = max(1, int(np.ceil(dist / speed / self.dt)))
        a = np.arange(1, n + 1) / n
        path = np.empty((n, 7))  # the whole path at once: keeps the per-step work small
        path[:, :3] = start[:3] + a[:, None] * (goal[:3] - start[:3])
        path[:, 3:] = slerp(start[3:], goal[3:], a)
        self.follow(name, path, check_drop=check_drop)

    def follow(self, name: str, path: np.ndarray, *, check_drop: bool) -> None:
        """Drive the target along ``path`` (N, 7), one pose per control period.

        Raises:
            _Dropped: ``check_drop`` and the object was not held for ``drop_s``.
        """
        start_step = self.steps
        for pose in path:
            self.set_target(pose)
            self.step()
            if check_drop and self.dropped():
                self.phase(name, "dropped", start_step)
                raise _Dropped
        self.phase(name, "done", start_step)


# ---------------------------------------------------------------- phases
def _close(tr: _Trial) -> tuple[float, float]:
    """Close the hand until the fingers stop (on the object or fully closed); take the reference.

    Returns:
        How far (m, centre of mass) and how much (rad) the object moved in the world meanwhile.
    """
    start, first = tr.steps, tr.n - 1
    tr.set_ctrl(tr.scene.hand.close())
    act = tr.scene.binding.actuator_ids
    n_max = int(np.ceil(tr.scene.hand.closing_s / tr.dt))
    still, outcome = 0, "timeout"
    for i in range(n_max):
        tr.step()
        moving = np.abs(tr.d.actuator_velocity[act]).max() > 0.05
        still = 0 if moving else still + 1
        if i * tr.dt > 0.05 and still >= 3:
            outcome = "closed"
            break
    tr.take_reference()
    names = tr.touching()[0]
    tr.phase("close", f"{outcome} touching={','.join(names) or 'none'}", start)
    before = tr.scene.object_com_world(tr.qpos[first])
    return pose_change(before, tr.scene.object_com_world(tr.qpos[tr.n - 1]))


def _lift(tr: _Trial, z0: float) -> bool:
    """Lift by ``lift_height``; True when the object rose >= ``lifted_rise`` and is held.

    A dropped object (not held for ``drop_s``) ends the lift at once.
    """
    s = tr.s
    goal = tr.target.copy()
    goal[2] += s.lift_height
    start = tr.steps
    dropped = False
    try:
        tr.move("lift", goal, s.lift_speed, check_drop=True)
        # Let the object catch up with the hand (the weld lags a little), at most 0.2 s.
        for _ in range(int(np.ceil(0.2 / tr.dt))):
            if tr.object_z - z0 >= s.lift_height - 0.01 or tr.dropped():
                break
            tr.step()
    except _Dropped:
        dropped = True
    rise = float(tr.object_z - z0)
    lifted = not dropped and rise >= s.lifted_rise and tr.held
    outcome = "lifted" if lifted else "dropped" if dropped or tr.dropped() else "failed"
    tr.phases[-1] = PhaseRecord("lift", start, tr.steps, f"{outcome} rise={rise:.3f}")
    return lifted


def _task_lift(tr: _Trial, z0: float) -> bool:
    s = tr.s
    n = int(round(s.hold_s / tr.dt))
    path = np.repeat(tr.target[None], n, axis=0)
    path[:, 0] += s.shake_amplitude * np.sin(2 * np.pi * s.shake_hz * tr.dt * np.arange(1, n + 1))
    tr.start_slip()
    tr.follow("hold_shake", path, check_drop=True)
    ok = tr.held and float(tr.object_z - z0) >= s.lifted_rise
    tr.phases[-1] = replace(tr.phases[-1], outcome="held" if ok else "lost")
    return ok


def _tilt_axis(tr: _Trial) -> np.ndarray:
    """Horizontal unit axis perpendicular to the closing axis (along the approach if closing is vertical)."""
    rot = quat_to_mat(tr.target[3:]) @ quat_to_mat(tr.scene.hand.pose_grasp_in_base[3:])
    axis = np.cross(rot[:, 0], [0.0, 0.0, 1.0])
    if np.linalg.norm(axis) < 0.3:
        axis = rot[:, 2] * np.array([1.0, 1.0, 0.0])
    if np.linalg.norm(axis) < 1e-6:
        axis = np.array([1.0, 0.0, 0.0])
    return axis / np.linalg.norm(axis)


def _tilt_path(base: np.ndarray, centre: np.ndarray, axis: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """(N, 7) poses of ``base`` rotated by ``angles`` (N,) rad about ``axis`` through ``centre``."""
    c, s = np.cos(angles)[:, None], np.sin(angles)[:, None]
    v = base[:3] - centre
    pos = centre + v * c + np.cross(axis, v) * s + axis * (axis @ v) * (1 - c)  # Rodrigues
    q = np.concatenate([np.cos(angles / 2)[:, None], np.sin(angles / 2)[:, None] * axis], axis=1)
    return np.concatenate([pos, quat_mul_batch(q, np.repeat(base[None, 3:], len(angles), axis=0))], axis=1)


def _task_pour(tr: _Trial) -> bool:
    s = tr.s
    base = tr.target.copy()
    centre = mul_pose(base, tr.scene.hand.pose_grasp_in_base)[:3]
    n = max(1, int(round(s.pour_s / tr.dt)))
    angles = np.deg2rad(s.pour_deg) * 0.5 * (1 - np.cos(np.pi * np.arange(1, n + 1) / n))  # smooth ends
    tilt_path = _tilt_path(base, centre, _tilt_axis(tr), angles)
    tr.start_slip()
    tr.follow("tilt", tilt_path, check_drop=True)
    hold = np.repeat(tilt_path[-1:], int(round(s.pour_hold_s / tr.dt)), axis=0)
    tr.follow("pour_hold", hold, check_drop=True)
    up = quat_to_mat(tr.scene.pose_object[3:])[:, 2]
    tilt = np.rad2deg(np.arccos(np.clip(up[2], -1.0, 1.0)))
    ok = tr.held and tilt >= s.pour_deg - 15.0
    tr.phases[-1] = replace(tr.phases[-1], outcome=f"{'poured' if ok else 'failed'} tilt={tilt:.0f}deg")
    return ok


def _task_place(tr: _Trial, z0: float) -> bool:
    s = tr.s
    target_xy = tr.scene.pose_object_rest[:2] + np.array([0.0, s.place_offset])
    tr.start_slip()
    goal = tr.target.copy()
    goal[1] += s.place_offset
    tr.move("carry", goal, s.carry_speed, check_drop=True)
    # Lower until the object touches the table (at most the lift height plus 1 cm).
    start = tr.steps
    rise = float(tr.object_z - z0)
    n = int(np.ceil((rise + 0.01) / (0.5 * s.lift_speed) / tr.dt))
    path = np.repeat(tr.target[None], n, axis=0)
    path[:, 2] -= (rise + 0.01) * np.arange(1, n + 1) / n
    touched = False
    for pose in path:
        tr.set_target(pose)
        tr.step()
        if tr.scene.object_on_table():
            touched = True
            break
        if tr.dropped():
            tr.phase("lower", "dropped", start)
            return False
    tr.phase("lower", "touched" if touched else "no_contact", start)
    tr.stop_slip()
    start = tr.steps
    tr.set_ctrl(tr.scene.hand.open())
    # Retreat once the fingers have let go: fewer than min_pads of them pressing over touch_n for
    # 0.05 s (counted from the last sample where they did) and none touching now.
    touch2, min_pads = tr.s.touch_n**2, tr.scene.hand.min_pads
    pressing = np.flatnonzero(np.count_nonzero(tr.force2[: tr.n] > touch2, axis=1) >= min_pads)
    open_s = (tr.n - 1 - pressing[-1] if pressing.size else tr.n) * tr.dt
    for _ in range(int(np.ceil(tr.scene.hand.closing_s / tr.dt))):
        tr.step()
        f2 = tr.force2[tr.n - 1]
        open_s = open_s + tr.dt if np.count_nonzero(f2 > touch2) < min_pads else 0.0
        if open_s >= 0.05 and not f2.any():
            break
    tr.phase("release", "still_held" if tr.scene.hand_touches_object() else "released", start)
    approach = (quat_to_mat(tr.target[3:]) @ tr.scene.hand.approach_axis).copy()
    back = tr.target.copy()
    back[:3] -= s.backoff * approach
    tr.move("retreat", back, s.approach_speed, check_drop=False)
    start, dof = tr.steps, tr.scene.object_dof
    for i in range(int(round(0.3 / tr.dt))):  # settle, at most 0.3 s
        tr.step()
        if i >= 5 and np.abs(tr.d.qvel[dof : dof + 6]).max() < 0.005:
            break
    pose = tr.scene.pose_object
    up = quat_to_mat(pose[3:])[:, 2]
    tilt = float(np.rad2deg(np.arccos(np.clip(up[2], -1.0, 1.0))))
    dist = float(np.linalg.norm(pose[:2] - target_xy))
    speed = float(np.linalg.norm(tr.d.qvel[tr.scene.object_dof : tr.scene.object_dof + 3]))
    free = not tr.scene.hand_touches_object()
    ok = tilt <= s.upright_deg and dist <= s.place_tolerance and speed < 0.05 and free
    tr.phase("settle", f"{'placed' if ok else 'failed'} tilt={tilt:.0f}deg dist={1e3 * dist:.0f}mm", start)
    return ok


def validate_opening(opening) -> float | None:
    """A pre-grasp opening (m) as a float, or None (fully open).

    Raises:
        InputError: not a positive, finite number.
    """
    if opening is None:
        return None
    if (
        isinstance(opening, bool) or not isinstance(opening, int | float | np.number) or not opening > 0
        or not np.isfinite(opening)
    ):  # fmt: skip
        raise InputError(
            f"opening must be a positive distance in metres, or omitted for fully open; got {opening!r}"
        )
    return float(opening)


def _penetration_mm(scene: Scene, pose_base: np.ndarray, ctrl: np.ndarray) -> float:
    """Deepest hand-object penetration with the hand, in its pre-grasp shape ``ctrl``, teleported to
    ``pose_base``, mm."""
    scene.reset(pose_base, ctrl)
    d = scene.data
    n = d.ncon
    if n == 0:
        return 0.0
    g1, g2, dist = d.contact.geom1[:n], d.contact.geom2[:n], d.contact.dist[:n]
    pads = np.zeros(scene.model.ngeom, dtype=bool)
    pads[scene.binding.geom_ids] = True
    mask = (pads[g1] & scene.object_geoms[g2]) | (pads[g2] & scene.object_geoms[g1])
    return float(max(0.0, -dist[mask].min()) * 1e3) if mask.any() else 0.0


def run_trial(
    obj,
    hand="robotiq_2f85",
    pose_grasp_in_object=None,
    task: str = "lift",
    seed: int = 0,
    *,
    scene: Scene | None = None,
    settings: TrialSettings | None = None,
    on_phase=None,
    opening: float | None = None,
) -> TrialResult:
    """Execute one grasp and judge it.

    Args:
        obj: the object (anything :func:`sim.scene.build_scene` takes); ignored when ``scene`` is given.
        hand: a hand name or ``sim.hands.Hand``; ignored when ``scene`` is given.
        pose_grasp_in_object: (7,) x y z qw qx qy qz, the hand's grasp frame in the object's mesh
            frame (metres; +z approach, +x closing).
        task: one of :data:`TASKS`.
        seed: drives the perturbations described in the module doc.
        scene: a scene built once for (object, hand) and reused (it is reset here).
        settings: motion and threshold settings (default :class:`TrialSettings`).
        on_phase: optional callback ``f(name, scene)`` called at "start", "grasp" (hand closed) and "end".
        opening: the pre-grasp opening between the pads, m (``planner.Grasp.opening``): the hand
            approaches in that shape (``Hand.preshape``, within the hand's range: wider is fully
            open); None: fully open. A hand without a measured opening map approaches fully open.

    Returns:
        A :class:`TrialResult`; an unstable simulation is reported in ``error``, not raised.

    Raises:
        InputError: bad pose, task or seed.
    """
    if task not in TASKS:
        raise InputError(f"unknown task {task!r}; accepted: {', '.join(TASKS)}")
    if pose_grasp_in_object is None:
        raise InputError("a grasp pose (7,) x y z qw qx qy qz is required")
    pose = validate_pose(pose_grasp_in_object)
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise InputError(f"seed must be an integer >= 0 (same seed, same trial); got {seed!r}")
    opening = validate_opening(opening)
    s = settings or TrialSettings()
    if scene is None:
        scene = build_scene(obj, hand)
    rng = np.random.default_rng(seed)
    pose = _perturb(pose, rng, s)
    friction = 1.0 + s.friction_jitter * (2.0 * rng.random() - 1.0)
    t0 = time.perf_counter()
    shape = scene.hand.open() if opening is None else scene.hand.preshape(opening)
    pose_base = grasp_to_base_pose(scene, pose)
    penetration = _penetration_mm(scene, pose_base, shape)
    approach_world = quat_to_mat(pose_base[3:]) @ scene.hand.approach_axis
    pregrasp = pose_base.copy()
    pregrasp[:3] -= s.backoff * approach_world
    scene.reset(pregrasp, shape)
    scene.scale_object_friction(friction)
    budget = _sample_budget(s, scene)
    tr = _Trial(scene, s, budget)
    z0 = float(scene.pose_object_rest[2])
    error, lifted, success = None, False, False
    close_shift, lift_shift, grip, disturbance = (0.0, 0.0), (0.0, 0.0), None, None
    tr.phase("pregrasp", "placed", 0)
    if on_phase:
        on_phase("start", scene)
    try:
        tr.move("approach", pose_base, s.approach_speed, check_drop=False)
        close_shift = _close(tr)
        if on_phase:
            on_phase("grasp", scene)
        lifted = _lift(tr, z0)
        lift_shift, grip = tr.shift, tr.touching()
        if lifted and s.disturbance:
            disturbance = push_test(
                scene, tr.d, force_ratio=s.disturb_ratio, push_s=s.disturb_s, tol_m=s.disturb_tol_m,
                tol_deg=s.disturb_tol_deg, ramp_max=s.disturb_ramp_max, ramp_s=s.disturb_ramp_s,
                steps_per_check=s.control_steps,
            )  # fmt: skip
        if lifted:
            if task == "lift":
                success = _task_lift(tr, z0)
            elif task == "pour":
                success = _task_pour(tr)
            else:
                success = _task_place(tr, z0)
    except _Dropped:
        success = False
    except _Unstable as err:
        error, success = str(err), False
    wall_ms = 1e3 * (time.perf_counter() - t0)
    if on_phase:
        on_phase("end", scene)
    n = tr.n
    slip_mm, slip_deg = tr.slip()
    oq = scene.object_qpos
    touching, finger_forces, link_forces = grip if grip is not None else tr.touching()
    return TrialResult(
        lifted=bool(lifted),
        task_success=bool(success),
        slip_mm=slip_mm,
        slip_deg=slip_deg,
        penetration_mm=penetration,
        sim_steps=tr.steps,
        wall_ms=wall_ms,
        error=error,
        task=task,
        seed=int(seed),
        hand=scene.hand.name,
        phases=tuple(tr.phases),
        max_pad_force_n=float(tr.forces.sum(axis=1).max()) if n else 0.0,
        times_s=(np.arange(1, n + 1) * tr.dt).astype(np.float32),
        object_pos=tr.qpos[:n, oq : oq + 3].astype(np.float32),
        pad_forces=tr.forces.astype(np.float32),
        commands=tr.cmd[:n].copy(),
        pose_pregrasp=pregrasp,
        friction_scale=float(friction),
        close_shift_mm=1e3 * close_shift[0],
        close_shift_deg=float(np.rad2deg(close_shift[1])),
        lift_shift_mm=1e3 * lift_shift[0],
        lift_shift_deg=float(np.rad2deg(lift_shift[1])),
        touching=touching,
        finger_forces_n=finger_forces,
        link_forces_n=link_forces,
        hand_force_n=float(sum(link_forces.values())),
        disturbance=disturbance,
    )


def _sample_budget(s: TrialSettings, scene: Scene) -> int:
    """Upper bound on control samples of any task, with margin."""
    dt = scene.model.opt.timestep * s.control_steps
    seconds = (
        2 * s.backoff / s.approach_speed + 2 * scene.hand.closing_s + s.lift_height / s.lift_speed + 0.3
        + max(s.hold_s, s.pour_s + s.pour_hold_s, s.place_offset / s.carry_speed + 0.2 / s.lift_speed + 1.0)
    )  # fmt: skip
    return int(2 * seconds / dt) + 100
