"""Gymnasium environment: choose the part and the grasp type for a task; MuJoCo judges.

    import gymnasium, sim
    env = gymnasium.make("geongrasp/GraspRegion-v0", objects="daily", tasks=("pour",))
    obs, info = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample(mask=info["action_mask"]))

(``gymnasium.make("sim:geongrasp/GraspRegion-v0")`` imports ``sim`` itself: Gymnasium 1.x dropped
entry-point plugins, and its ``module:env`` form is what finds an environment without an import.)

An episode is one grasp. ``reset`` draws an object of the set and a task (from ``self.np_random``),
scans the object with the simulated sensor and perceives it (parts, primitives, superquadrics); the
observation describes the parts. The action picks a part and a grasp type; ``step`` plans contacts on
that part with only that grasp type allowed (``planner.plan``'s synthesis), executes the best grasp
with the hand in MuJoCo (a perturbed execution seeded from the episode) and ends the episode.

Observation (``Box`` in +-4, float32, ``MAX_PARTS * PART_FEATURES + len(tasks)``), per part slot (padded to
three, empty slots all zero): ``present`` (1), primitive one-hot (``len(PRIMITIVES)``), semi-axes
sorted largest first over the object's size (3), shape exponents eps1, eps2 (2), the part's centre
relative to the object's centroid over its size (3), its height and radial descriptors (2), its share
of the points (1); then the task one-hot. ``info["parts"]`` repeats it readably.

Action (``Discrete(MAX_PARTS * len(GRASP_TYPES))``): ``part * 3 + type`` with types ``top, side,
handle``. ``info["action_mask"]`` (int8) marks the parts that exist (any type); a masked action raises
``InputError`` (``invalid_action="raise"``, the default), never a silent wrong episode; with
``invalid_action="end"`` it ends the episode with reward 0 and ``info["invalid_action"] = True`` (for
tools that sample actions without the mask, as Gymnasium's ``check_env`` does).

Reward: 1.0 for task-correct success (the task done with the jaws on the part the protocol prefers
for the task, on the built-in objects; on meshes, whose parts are unknown, task success), else 0.0; no
shaping. ``terminated`` is always True after the step. ``info`` has the same keys and types every step
(vector envs stack them): ``is_success``, ``lifted``, ``task_success``, ``on_task_part`` (1, 0, or -1
where parts are unknown), ``part``, ``grasp_type``, ``grasp_pose`` (7,) and ``epsilon`` (all zeros, not a
pose, and 0.0 when no grasp of that type fits the part, ``reason`` then says why: no NaN, so that
equal episodes give equal infos), ``invalid_action``, and ``trial``: the whole ``TrialResult`` as a
JSON string ("" when none ran).
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from dataclasses import dataclass

import gymnasium
import numpy as np
from gymnasium import spaces

from planner.errors import InputError

__all__ = ["GraspRegionEnv", "MAX_PARTS", "PART_FEATURES", "ENV_ID", "register"]

ENV_ID = "geongrasp/GraspRegion-v0"
MAX_PARTS = 3
#: Observation features are clipped to +-this (sizes and offsets are over the object's size, so they
#: stay within +-2; shape exponents within (0, 2]).
OBS_BOUND = 4.0


def _primitives() -> tuple[str, ...]:
    from planner.perception.primitives import PRIMITIVES

    return PRIMITIVES


def _tasks() -> tuple[str, ...]:
    from planner.learning.demonstrations import TASKS

    return TASKS


def _grasp_types() -> tuple[str, ...]:
    from planner.learning.demonstrations import GRASP_TYPES

    return GRASP_TYPES


PART_FEATURES = 1 + len(_primitives()) + 3 + 2 + 3 + 2 + 1


class GraspRegionEnv(gymnasium.Env):
    """Choose where (which part) and how (which grasp type) to grasp an object for a task.

    Args:
        objects: ``daily`` (the built-in categories), ``rings`` (made rings: tori, a washer, a flat
            ring, a roll of tape) or a folder of meshes.
        variants: the built-in categories' shape variants drawn (``daily``); (2,) are those the shipped
            knowledge base never saw.
        categories: the built-in categories kept (None: all); ``exclude``: categories left out (a
            held-out split: train without them, test on them).
        tasks: tasks drawn. hand: the Menagerie hand (a two-pad gripper). sensor, n_points: the scan
            (``laser`` or ``inhand``, ``n_points`` points; or ``depth``: ``views`` Kinect-like cameras
            on the orbit, the first at an azimuth drawn each episode, whose free space and table
            perception and synthesis use, as ``plan`` does).
        render_mode: None or ``rgb_array`` (the scene after the step, or at rest after ``reset``).
        invalid_action: ``raise`` (InputError) or ``end`` (reward 0, flagged in ``info``) for an action
            outside the mask.
        disturbance: also run the trial's disturbance test (not part of the reward; off by default,
            it doubles a step's time).
        prefetch: perceive the next episode's object in a background thread as soon as ``reset``
            returns, while the agent acts and the step runs (its draws are taken from
            ``self.np_random`` then, in the order ``reset`` takes them: the episodes are the same with
            and without). In a vector env it fills the time a worker waits for the slower one; in one
            env it overlaps perception with the agent and the step on a second core.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(
        self,
        objects: str = "daily",
        variants: Sequence[int] = (2,),
        categories: Sequence[str] | None = None,
        exclude: Sequence[str] = (),
        tasks: Sequence[str] | None = None,
        hand: str = "robotiq_2f85",
        sensor: str = "laser",
        n_points: int = 3000,
        views: int = 1,
        render_mode: str | None = None,
        invalid_action: str = "raise",
        disturbance: bool = False,
        prefetch: bool = False,
    ):
        from benchmarks.cli import sensor_names
        from benchmarks.object_sets import daily_objects, resolve_set
        from sim.hands import HANDS, load_hand
        from sim.objects import CATEGORIES

        tasks = tuple(_tasks() if tasks is None else tasks)
        bad = [t for t in tasks if t not in _tasks()]
        if bad or not tasks:
            raise InputError(f"unknown task {bad[0] if bad else None!r}; accepted: {', '.join(_tasks())}")
        if hand not in HANDS:
            raise InputError(f"unknown hand {hand!r}; accepted: {', '.join(HANDS)}")
        if sensor not in sensor_names():
            raise InputError(f"unknown sensor {sensor!r}; accepted: {', '.join(sorted(sensor_names()))}")
        if isinstance(views, bool) or not isinstance(views, (int, np.integer)) or views < 1:
            raise InputError(f"views must be an integer >= 1 (depth cameras on the orbit); got {views!r}")
        if sensor != "depth" and views != 1:
            raise InputError(f"views is the number of depth cameras: it needs sensor='depth', not {sensor!r}")
        self.views = int(views)
        self._support_z = None
        if invalid_action not in ("raise", "end"):
            raise InputError(f"invalid_action must be 'raise' or 'end'; got {invalid_action!r}")
        self.invalid_action = invalid_action
        self.disturbance = bool(disturbance)
        if not isinstance(prefetch, (bool, np.bool_)):
            raise InputError(f"prefetch must be True or False; got {prefetch!r}")
        self.prefetch = bool(prefetch)
        self._pending: _Pending | None = None
        self._step_rng: np.random.Generator | None = None
        if render_mode not in (None, "rgb_array"):
            raise InputError(f"render_mode must be None or 'rgb_array'; got {render_mode!r}")
        if objects == "daily":
            cats = list(CATEGORIES) if categories is None else list(categories)
            unknown = [c for c in [*cats, *exclude] if c not in CATEGORIES]
            if unknown:
                raise InputError(f"unknown category {unknown[0]!r}; built-in: {', '.join(CATEGORIES)}")
            cats = [c for c in cats if c not in set(exclude)]
            self._objects = daily_objects(tuple(variants), cats) if cats else []
        else:  # the made rings or a folder of meshes
            self._objects = resolve_set(objects)
        if not self._objects:
            raise InputError(f"object set {objects!r} with these options holds no object")
        self.tasks = tasks
        self.hand = load_hand(hand)
        self.gripper = self.hand.gripper_spec()
        self.sensor, self.n_points = sensor, int(n_points)
        self.render_mode = render_mode
        self.action_space = spaces.Discrete(MAX_PARTS * len(_grasp_types()))
        n = MAX_PARTS * PART_FEATURES + len(tasks)
        self.observation_space = spaces.Box(-OBS_BOUND, OBS_BOUND, (n,), dtype=np.float32)
        self._scenes: dict = {}
        self._protocol = None
        self._model = self._object = self._task = None
        self._ran = False

    # --- helpers ---------------------------------------------------------------------------------------

    def _scene(self, obj):
        from sim.scene import build_scene

        if obj.name not in self._scenes:
            self._scenes[obj.name] = build_scene(obj.source, self.hand)
        return self._scenes[obj.name]

    def _observation(self) -> tuple[np.ndarray, list[dict]]:
        model, prims = self._model, _primitives()
        pts = model.points
        centroid = pts.mean(axis=0)
        size = float(np.max(pts.max(axis=0) - pts.min(axis=0))) or 1.0
        obs = np.zeros(self.observation_space.shape, dtype=np.float32)
        parts = []
        for i, part in enumerate(model.parts[:MAX_PARTS]):
            d, sq = part.descriptor, part.superquadric
            f = np.zeros(PART_FEATURES)
            f[0] = 1.0
            f[1 + prims.index(part.primitive)] = 1.0
            k = 1 + len(prims)
            f[k : k + 3] = np.sort(np.asarray(sq.scale))[::-1] / size
            f[k + 3 : k + 5] = np.asarray(sq.shape)
            f[k + 5 : k + 8] = (np.asarray(sq.translation) - centroid) / size
            f[k + 8 : k + 10] = (d.height, d.radial)
            f[k + 10] = len(part.points) / len(pts)
            obs[i * PART_FEATURES : (i + 1) * PART_FEATURES] = f
            parts.append({"index": i, "primitive": part.primitive, "points": len(part.points)})
        obs[MAX_PARTS * PART_FEATURES + self.tasks.index(self._task)] = 1.0
        return np.clip(obs, -OBS_BOUND, OBS_BOUND), parts

    @property
    def model(self):
        """The perceived object of the episode (``planner.ObjectModel``), for policies that reason on
        it (the Bayesian MAP policy); None before ``reset``."""
        return self._model

    @property
    def task(self) -> str | None:
        return self._task

    def action_mask(self) -> np.ndarray:
        """(MAX_PARTS * 3,) int8: 1 where the action's part exists."""
        k = 0 if self._model is None else min(len(self._model.parts), MAX_PARTS)
        mask = np.zeros(MAX_PARTS * len(_grasp_types()), dtype=np.int8)
        mask[: k * len(_grasp_types())] = 1
        return mask

    # --- the Gymnasium API ------------------------------------------------------------------------------

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:  # a new stream: an episode drawn from the old one is not this one's
            self._drop_pending()
        self._ran = False  # render() shows the scene at rest until a trial runs
        if self._pending is not None:
            pending, self._pending = self._pending, None  # taken even if it failed, as a reset's draws are
            episode, self._model = pending.result()
        else:
            episode = self._draw_episode()
            self._model = _perceive_episode(episode)
        self._object, self._task, self._support_z = episode.obj, episode.task, episode.cloud.support_z
        self._step_rng = np.random.default_rng(episode.step_seed)
        if self.prefetch:
            self._pending = _Pending(self._draw_episode())
        obs, parts = self._observation()
        info = {
            "object": self._object.name,
            "task": self._task,
            "parts": parts,
            "action_mask": self.action_mask(),
        }
        return obs, info

    def _draw_episode(self) -> _Episode:
        """The next episode's draws from ``self.np_random`` (object, task, scan seed, perception seed,
        step seed, in this order) and its scan (taken here, in the caller's thread)."""
        from benchmarks.cli import sense_cloud

        rng = self.np_random
        obj = self._objects[int(rng.integers(len(self._objects)))]
        task = self.tasks[int(rng.integers(len(self.tasks)))]
        scan_seed = int(rng.integers(2**31))
        cloud = sense_cloud(obj.source, self.sensor, self.n_points, scan_seed, self.views)
        perceive_seed = int(rng.integers(2**31))
        step_seed = int(rng.integers(2**31))
        return _Episode(obj, task, cloud, perceive_seed, step_seed)

    def _drop_pending(self) -> None:
        if self._pending is not None:
            self._pending.wait()
            self._pending = None

    def step(self, action):
        from planner.grasping.plan import synthesize

        if self._model is None:
            raise InputError("step() before reset()")
        a = int(action)
        if not self.action_space.contains(a) or not self.action_mask()[a]:
            if self.invalid_action == "end" and self.action_space.contains(a):
                obs, _ = self._observation()
                return (
                    obs,
                    0.0,
                    True,
                    False,
                    self._step_info(-1, "", None, "action outside the mask", None, None, True),
                )
            raise InputError(
                f"action {action!r} is outside the mask: the object has {len(self._model.parts)} part(s) "
                f"(valid actions: {np.flatnonzero(self.action_mask()).tolist()})"
            )
        part, gtype = divmod(a, len(_grasp_types()))
        only = np.zeros(len(_grasp_types()))
        only[gtype] = 1.0
        synth_rng = np.random.default_rng(int(self._step_rng.integers(2**31)))
        grasps, attempt = synthesize(
            self._model, part, self.gripper, only, synth_rng, support_z=self._support_z, top_k=1
        )
        reward, trial, on_part, g = 0.0, None, None, None
        if grasps and grasps[0].grasp_type == _grasp_types()[gtype]:
            g = grasps[0]
            reward, trial, on_part = self._execute(g.pose, g.opening)
        reason = "" if g is not None else (attempt.reason or f"no {_grasp_types()[gtype]} grasp on this part")
        info = self._step_info(part, _grasp_types()[gtype], g, reason, trial, on_part, False)
        info["is_success"] = reward == 1.0
        obs, _ = self._observation()
        return obs, reward, True, False, info

    def _execute(self, pose: np.ndarray, opening: float) -> tuple[float, object, bool | None]:
        """Execute a grasp of the episode's object in MuJoCo (seeded from the episode's step seed): the
        reward (1.0 for task-correct success), the ``TrialResult`` and whether the jaws were on the
        task's part (None where the object's parts are unknown)."""
        from benchmarks.runner import _task_part
        from sim.executor import TrialSettings, run_trial

        exec_seed = int(self._step_rng.integers(2**31))
        settings = TrialSettings(disturbance=self.disturbance)
        self._ran = True
        scene = self._scene(self._object)
        trial = run_trial(
            None, None, pose, self._task, exec_seed, scene=scene, settings=settings, opening=opening
        )
        on_part = None
        if self._object.parts_known:
            on_part, _ = _task_part(self._object, self._ctx_like(), self._task, pose)
        return (1.0 if trial.task_success and (on_part is None or on_part) else 0.0), trial, on_part

    def _step_info(self, part, gtype, grasp, reason, trial, on_part, invalid) -> dict:
        """The step's info, the same keys and types every step (what vector envs stack)."""
        import json

        t = {} if trial is None else {k: v for k, v in trial.to_dict().items() if k != "wall_ms"}  # no clocks
        return {
            "object": self._object.name, "task": self._task, "part": int(part), "grasp_type": gtype,
            "action_mask": self.action_mask(), "invalid_action": bool(invalid), "is_success": False,
            "on_task_part": np.int8(-1 if on_part is None else int(on_part)), "reason": reason,
            "grasp_pose": np.zeros(7) if grasp is None else np.asarray(grasp.pose, dtype=np.float64),
            "epsilon": 0.0 if grasp is None else float(grasp.epsilon),
            "lifted": bool(t.get("lifted", False)), "task_success": bool(t.get("task_success", False)),
            "trial": json.dumps(t, default=float) if t else "",
        }  # fmt: skip

    def _ctx_like(self):
        """What ``benchmarks.runner._task_part`` reads of a run context: the protocol and the spec."""
        from types import SimpleNamespace

        from sim.demonstrator import load_protocol

        if self._protocol is None:
            self._protocol = load_protocol()
        return SimpleNamespace(protocol=self._protocol, spec=self.gripper, hand=self.hand)

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        from sim.render import render_scene

        if self._object is None:
            raise InputError("render() before reset()")
        scene = self._scene(self._object)
        if not self._ran:  # the scene is shared by the object's episodes: it may hold an earlier trial
            scene.reset()
        return render_scene(scene)

    def close(self):
        self._drop_pending()
        self._scenes.clear()

    def __getstate__(self) -> dict:
        # compiled MuJoCo scenes and the hand model are rebuilt where the copy lands; a next episode
        # being perceived travels as its result
        state = dict(self.__dict__)
        state["_scenes"] = {}
        state["hand"] = self.hand.name
        if self._pending is not None:
            state["_pending"] = self._pending.settled()
        return state

    def __setstate__(self, state: dict) -> None:
        from sim.hands import load_hand

        self.__dict__.update(state)
        self.hand = load_hand(state["hand"])


@dataclass(frozen=True, eq=False)
class _Episode:
    """What ``reset`` draws for an episode: the object, the task, its scan and the seeds of its
    perception and of its step (synthesis and execution)."""

    obj: object
    task: str
    cloud: object
    perceive_seed: int
    step_seed: int


def _perceive_episode(episode: _Episode):
    from planner.perception.perceive import perceive

    c = episode.cloud
    rng = np.random.default_rng(episode.perceive_seed)
    return perceive(c.points, rng=rng, origins=c.origins, support_z=c.support_z)


class _Pending:
    """An episode whose perception runs in a background thread (``prefetch``)."""

    def __init__(self, episode: _Episode | None) -> None:
        self.episode, self._out, self._error = episode, None, None
        self._thread = None
        if episode is not None:
            self._thread = threading.Thread(target=self._run, name="geongrasp-prefetch", daemon=True)
            self._thread.start()

    def settled(self) -> _Pending:
        """This episode once its perception has finished, without the thread (what a pickled copy
        carries: the model, or the error it raised)."""
        self.wait()
        p = _Pending(None)
        p.episode, p._out, p._error = self.episode, self._out, self._error
        return p

    def _run(self) -> None:
        try:
            self._out = _perceive_episode(self.episode)
        except BaseException as e:  # raised where the result is taken
            self._error = e

    def wait(self) -> None:
        if self._thread is not None:
            self._thread.join()

    def result(self):
        """(the episode, its ``ObjectModel``); re-raises what the perception raised."""
        self.wait()
        if self._error is not None:
            raise self._error
        return self.episode, self._out


def register() -> None:
    """Register :data:`ENV_ID` with Gymnasium (idempotent)."""
    if ENV_ID not in gymnasium.registry:
        gymnasium.register(id=ENV_ID, entry_point="sim.env:GraspRegionEnv")
