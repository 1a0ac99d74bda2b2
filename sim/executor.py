"""Execute one grasp in MuJoCo and judge it: lifted, task success, slip, penetration.

A trial runs phases on a compiled :class:`sim.scene.Scene`: ``pregrasp`` (the hand, open, placed
``backoff`` behind the grasp pose along -approach), ``approach``, ``close`` (until the fingers stop),
``lift`` (15 cm), then the task: ``lift`` holds 2 s while shaking +-3 cm at 2 Hz along world x;
``pour`` tilts the hand 90 deg about a horizontal axis through the grasp centre (perpendicular to the
closing axis, or along the approach if the closing axis is vertical) and holds 1 s; ``place`` carries
the object 20 cm along world y, lowers it until it touches the table, opens, backs off and lets it
settle. Phases end when their goal is reached; a dropped object, or nothing lifted, ends the trial.

Judgement. *Held*: at least ``hand.min_pads`` fingers press on the object with more than ``touch_n``
(contact sensors). *Dropped*: not held for ``drop_s``. *lifted*: at the end of the lift phase the
object rose >= ``lifted_rise`` and is held. *task_success*: ``lift`` - still held and risen at the end
of the shake; ``pour`` - still held and the object's z axis tilted >= ``pour_deg`` - 15 deg;
``place`` - released, resting, within ``place_tolerance`` of the target and within ``upright_deg`` of
upright. *slip*: largest change of the object's pose in the hand base frame over the task phase (until
release for ``place``). *penetration*: deepest hand-object overlap with the open hand teleported to the
grasp pose. An unstable simulation (NaN, a speed over ``max_speed``, MuJoCo's bad-acceleration reset)
ends the trial with ``error`` set.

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
    "run_trial",
    "grasp_pose",
    "grasp_to_base_pose",
    "validate_pose",
]

TASKS: tuple[str, ...] = ("lift", "pour", "place")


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
        touch_n: net contact force of a finger on the object that counts as touching, N.
        drop_s: time without a hold after which the object counts as dropped, s.
        control_steps: physics steps per control update.
        pose_noise_m, pose_noise_deg, friction_jitter: seed-driven perturbations (see module doc).
        max_speed: a norm of the joint velocity vector (m/s and rad/s) above this marks the simulation
            unstable.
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
    touch_n: float = 0.2
    drop_s: float = 0.1
    control_steps: int = 5
    pose_noise_m: float = 0.001
    pose_noise_deg: float = 1.0
    friction_jitter: float = 0.1
    max_speed: float = 50.0

    def __post_init__(self) -> None:
        def finite(v) -> bool:
            return isinstance(v, int | float | np.number) and not isinstance(v, bool) and bool(np.isfinite(v))

        positive = ("approach_speed", "lift_speed", "carry_speed", "max_speed")
        bad = [k for k, v in vars(self).items() if not finite(v) or (k in positive and v <= 0)]
        if not isinstance(self.control_steps, int | np.integer) or self.control_steps < 1:
            bad.append("control_steps")
        if finite(self.friction_jitter) and not 0.0 <= self.friction_jitter < 1.0:
            bad.append("friction_jitter")
        if bad:
            raise InputError(
                f"TrialSettings: bad {', '.join(sorted(set(bad)))} (numbers, finite; speeds > 0, "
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
        lifted: the object rose >= ``lifted_rise`` and was held at the end of the lift phase.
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

    Per control period it only copies ``qpos`` and the pad forces; slip is computed once at the end
    from the log (keeps the per-step overhead small next to ``mj_step``).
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
        self.slip_window: list[int] = []  # [first, last) samples over which slip is measured
        self._oq, self._hq = scene.object_qpos, scene.hand_qpos
        self._bind = scene.binding
        self._touch2, self._min_pads = s.touch_n**2, scene.hand.min_pads
        self._speed2 = s.max_speed**2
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
        if not qvel @ qvel < self._speed2:  # also catches NaN
            raise _Unstable(f"unstable simulation: joint speeds over {self.s.max_speed} (m/s, rad/s) or NaN")
        if d.time < self.steps * self.m.opt.timestep - 1e-9:  # MuJoCo resets the state on bad qacc
            raise _Unstable("unstable simulation: bad accelerations (MuJoCo reset the state)")
        self.qpos[n] = d.qpos
        sensed = d.sensordata[self._sensor]
        f2 = (sensed * sensed) @ self._sum_force2
        self.force2[n] = f2
        self.n = n + 1
        self.held = np.count_nonzero(f2 > self._touch2) >= self._min_pads
        self.unheld_s = 0.0 if self.held else self.unheld_s + self.dt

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
def _close(tr: _Trial) -> None:
    """Close the hand until the fingers stop (on the object or fully closed)."""
    start = tr.steps
    tr.set_ctrl(tr.scene.hand.close())
    act = tr.scene.binding.actuator_ids
    n_max = int(np.ceil(tr.scene.hand.closing_s / tr.dt))
    still = 0
    for i in range(n_max):
        tr.step()
        moving = np.abs(tr.d.actuator_velocity[act]).max() > 0.05
        still = 0 if moving else still + 1
        if i * tr.dt > 0.05 and still >= 3:
            tr.phase("close", "held" if tr.held else "closed_empty", start)
            return
    tr.phase("close", "timeout_held" if tr.held else "timeout", start)


def _lift(tr: _Trial, z0: float) -> bool:
    """Lift by ``lift_height``; True when the object rose >= ``lifted_rise`` and is held."""
    s = tr.s
    goal = tr.target.copy()
    goal[2] += s.lift_height
    start = tr.steps
    tr.move("lift", goal, s.lift_speed, check_drop=False)
    # Let the object catch up with the hand (the weld lags a little), at most 0.2 s.
    for _ in range(int(np.ceil(0.2 / tr.dt))):
        if tr.object_z - z0 >= s.lift_height - 0.01 or tr.dropped():
            break
        tr.step()
    rise = float(tr.object_z - z0)
    lifted = rise >= s.lifted_rise and tr.held
    tr.phases[-1] = PhaseRecord(
        "lift", start, tr.steps, f"lifted rise={rise:.3f}" if lifted else f"failed rise={rise:.3f}"
    )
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
    for _ in range(int(np.ceil(tr.scene.hand.closing_s / tr.dt))):
        tr.step()
        if tr.unheld_s >= 0.05 and not tr.last_force().any():
            break
    tr.phase("release", "released" if not tr.held else "still_held", start)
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
    ok = tilt <= s.upright_deg and dist <= s.place_tolerance and speed < 0.05 and not tr.held
    tr.phase("settle", f"{'placed' if ok else 'failed'} tilt={tilt:.0f}deg dist={1e3 * dist:.0f}mm", start)
    return ok


def _penetration_mm(scene: Scene, pose_base: np.ndarray) -> float:
    """Deepest hand-object penetration with the open hand teleported to ``pose_base``, mm."""
    scene.reset(pose_base)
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
    s = settings or TrialSettings()
    if scene is None:
        scene = build_scene(obj, hand)
    rng = np.random.default_rng(seed)
    pose = _perturb(pose, rng, s)
    friction = 1.0 + s.friction_jitter * (2.0 * rng.random() - 1.0)
    t0 = time.perf_counter()
    pose_base = grasp_to_base_pose(scene, pose)
    penetration = _penetration_mm(scene, pose_base)
    approach_world = quat_to_mat(pose_base[3:]) @ scene.hand.approach_axis
    pregrasp = pose_base.copy()
    pregrasp[:3] -= s.backoff * approach_world
    scene.reset(pregrasp)
    scene.scale_object_friction(friction)
    budget = _sample_budget(s, scene)
    tr = _Trial(scene, s, budget)
    z0 = float(scene.pose_object_rest[2])
    error, lifted, success = None, False, False
    tr.phase("pregrasp", "placed", 0)
    if on_phase:
        on_phase("start", scene)
    try:
        tr.move("approach", pose_base, s.approach_speed, check_drop=False)
        _close(tr)
        if on_phase:
            on_phase("grasp", scene)
        lifted = _lift(tr, z0)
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
    )


def _sample_budget(s: TrialSettings, scene: Scene) -> int:
    """Upper bound on control samples of any task, with margin."""
    dt = scene.model.opt.timestep * s.control_steps
    seconds = (
        2 * s.backoff / s.approach_speed + 2 * scene.hand.closing_s + s.lift_height / s.lift_speed + 0.3
        + max(s.hold_s, s.pour_s + s.pour_hold_s, s.place_offset / s.carry_speed + 0.2 / s.lift_speed + 1.0)
    )  # fmt: skip
    return int(2 * seconds / dt) + 100
