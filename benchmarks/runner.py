"""Run benchmark trials: sense an object, plan with a planner, execute the top grasp in MuJoCo, judge.

A trial is one (object, task, hand, planner, seed). Everything random in it is seeded from the run's
seed and the trial's key, never from the order of execution: the cloud from (run seed, object, seed) —
so every planner and task of one seed sees the same cloud —, the planner's generator from the whole key,
and the execution's perturbation from (run seed, object, task, hand, seed) — so planners are compared on
the same perturbed executions.

*On the task's part* (built-in objects only): the planned grasp's jaws, closing along its x axis from
the open gripper, first meet the true mesh on the part the protocol prefers most for the task (ray
casting; judged the same way for every planner). *Task-correct*: task success and on the task's part.
"""

from __future__ import annotations

import time
import zlib
from dataclasses import dataclass, field

import numpy as np
import trimesh

from benchmarks.baselines import PlanningCase, get_planner
from benchmarks.object_sets import BenchObject
from planner.grasping.gripper import GripperSpec

__all__ = ["RunContext", "trial_key", "key_seed", "jaw_mesh_contacts", "run_trial_row"]


def trial_key(obj: str, task: str, hand: str, planner: str, seed: int) -> str:
    return f"{obj}|{task}|{hand}|{planner}|{seed}"


def key_seed(run_seed: int, *key) -> np.random.Generator:
    """A generator seeded by the run's seed and a key (CRC-32 of its parts)."""
    return np.random.default_rng([int(run_seed), zlib.crc32("|".join(map(str, key)).encode())])


@dataclass
class RunContext:
    """What every trial of a run shares.

    Attributes:
        hand: the ``sim.hands.Hand``; spec: its gripper spec. knowledge: the knowledge base.
        protocol: the demonstration protocol (which part is preferred per task).
        sensor, n_points: how objects are seen; views: depth cameras (``depth`` only).
        run_seed: the run's seed.
        scenes: cache of built scenes per object name.
    """

    hand: object
    spec: GripperSpec
    knowledge: object
    protocol: object
    sensor: str = "laser"
    n_points: int = 5000
    views: int = 1
    run_seed: int = 0
    scenes: dict = field(default_factory=dict)

    def scene(self, obj: BenchObject):
        from sim.scene import build_scene

        if obj.name not in self.scenes:
            self.scenes[obj.name] = build_scene(obj.source, self.hand)
        return self.scenes[obj.name]


def _sensed(obj: BenchObject, ctx: RunContext, seed: int):
    """The trial's ``sim.sensors.PointCloud`` (points and, from a depth camera, their origins)."""
    from benchmarks.cli import sense_cloud

    rng = key_seed(ctx.run_seed, "cloud", obj.name, seed)
    return sense_cloud(obj.source, ctx.sensor, ctx.n_points, int(rng.integers(2**31)), ctx.views)


def _cloud(obj: BenchObject, ctx: RunContext, seed: int) -> np.ndarray:
    return _sensed(obj, ctx, seed).points


def jaw_mesh_contacts(
    mesh, pose: np.ndarray, spec: GripperSpec, step: float = 0.0023, width_step: float = 0.001
) -> np.ndarray:
    """(2, 3) where each pad of a grasp, closing from the open gripper along its x axis, first meets the
    mesh (NaN rows where a pad meets nothing).

    A four-bar gripper's pads move along z as they close (``GripperSpec.pad_center_z``), so the rays
    cover every height a pad face passes through, on a raster of ``step`` across the pad's width and
    along z, cast inward from the open pads. Closing in steps of ``width_step`` from the widest
    opening, a pad meets the mesh at the first width where a ray within the pad's face at that width
    hits at or before the pad's position; its contact is that ray's hit nearest to the open pad.
    """
    from scipy.spatial.transform import Rotation

    w, x, y, z = pose[3:]
    rot = Rotation.from_quat([x, y, z, w]).as_matrix()
    half = 0.5 * spec.max_opening
    widths = np.arange(spec.max_opening, spec.min_opening - 1e-12, -width_step)
    centers = spec.pad_center_z(widths)
    h = 0.5 * spec.pad_size[2]
    zs = np.arange(centers.min() - h, centers.max() + h + step, step)
    ys = np.linspace(-0.5, 0.5, max(2, int(np.ceil(spec.pad_size[1] / step)) + 1)) * spec.pad_size[1]
    face = (ys[:, None, None] * rot[:, 1] + zs[None, :, None] * rot[:, 2]).reshape(-1, 3)
    ray_z = np.broadcast_to(zs[None, :], (len(ys), len(zs))).reshape(-1)
    out = np.full((2, 3), np.nan)
    # Only triangles that reach into the box the rays sweep (the grasp frame's |x| <= half, the pads'
    # width and heights) can be met where a contact counts (travel <= half): the rays are cast on
    # those alone, the same first hits within the box at a fraction of the cost.
    local = (mesh.triangles - pose[:3]) @ rot  # (F, 3, 3) in the grasp frame
    lo, hi = local.min(axis=1), local.max(axis=1)
    box_lo = np.array([-half, ys[0], zs[0]]) - 1e-6
    box_hi = np.array([half, ys[-1], zs[-1]]) + 1e-6
    near = np.flatnonzero(np.all((hi >= box_lo) & (lo <= box_hi), axis=1))
    if len(near) == 0:
        return out
    swept = trimesh.Trimesh(mesh.vertices, mesh.faces[near], process=False)
    for k, side in enumerate((-1.0, 1.0)):
        origins = pose[:3] + side * half * rot[:, 0] + face
        dirs = np.broadcast_to(-side * rot[:, 0], origins.shape)
        with np.errstate(over="ignore", divide="ignore", invalid="ignore"):  # rays parallel to a slab
            hits, ray, _ = swept.ray.intersects_location(origins, dirs, multiple_hits=False)
        if not len(ray):
            continue
        travel = np.linalg.norm(hits - origins[ray], axis=1)
        hz = ray_z[ray]
        for wi, c in zip(widths, centers, strict=True):
            on_pad = (np.abs(hz - c) <= h) & (travel <= half - 0.5 * wi)
            if on_pad.any():
                idx = np.flatnonzero(on_pad)
                out[k] = hits[idx[np.argmin(travel[idx])]]
                break
    return out


def _task_part(obj: BenchObject, ctx: RunContext, task: str, pose: np.ndarray) -> tuple[bool | None, list]:
    """Whether the grasp is on the part the protocol prefers for the task (None: parts unknown), and the
    true parts its jaws meet."""
    if not obj.parts_known:
        return None, []
    contacts = jaw_mesh_contacts(obj.mesh, pose, ctx.spec)
    ok = np.isfinite(contacts).all(axis=1)
    names = [None, None]
    if ok.any():
        labels = obj.label_points(contacts[ok])
        for i, lab in zip(np.flatnonzero(ok), labels, strict=True):
            names[i] = obj.part_names[int(lab)]
    want = ctx.protocol.preferred_part(obj.category, obj.part_names, task)
    return all(n == want for n in names), names


def run_trial_row(
    obj: BenchObject, task: str, planner: str, seed: int, ctx: RunContext, on_plan=None
) -> dict:
    """One trial, as the row of ``trials.jsonl`` (DESIGN.md's fields and the trial's own); ``on_plan``,
    when given, is called with the planner's ``PlannerOutput`` and the cloud before the execution."""
    from sim.executor import run_trial

    row = {
        "object": obj.name, "task": task, "hand": ctx.hand.name, "planner": planner, "seed": int(seed),
        "trial": trial_key(obj.name, task, ctx.hand.name, planner, seed),
    }  # fmt: skip
    cloud = _sensed(obj, ctx, seed)
    points = cloud.points
    case = PlanningCase(task, ctx.spec, ctx.knowledge, points, obj.mesh, cloud.origins, cloud.support_z)
    out = get_planner(planner)(case, key_seed(ctx.run_seed, row["trial"]), 1)
    if on_plan is not None:
        on_plan(out, points)
    row.update(
        {"plan_ms": out.plan_ms, "map_part": out.map_part, "part": out.grasped_part, "reason": out.reason}
    )
    if out.details:
        row["planner_details"] = out.details
    if not out.grasps:
        row.update(
            {"lifted": False, "task_success": False, "on_task_part": None if not obj.parts_known else False,
             "task_correct": False if obj.parts_known else None, "pose": None, "sim_ms": 0.0, "error": None,
             "no_grasp": True}
        )  # fmt: skip
        return row
    g = out.grasps[0]
    exec_seed = int(key_seed(ctx.run_seed, "exec", obj.name, task, ctx.hand.name, seed).integers(2**31))
    t0 = time.perf_counter()
    trial = run_trial(None, None, g.pose, task, exec_seed, scene=ctx.scene(obj))
    sim_ms = 1e3 * (time.perf_counter() - t0)
    on_part, contact_parts = _task_part(obj, ctx, task, g.pose)
    row.update(trial.to_dict())
    row.update(
        {
            "seed": int(seed), "exec_seed": exec_seed, "pose": [float(v) for v in g.pose],
            "epsilon": None if not np.isfinite(g.epsilon) else float(g.epsilon), "score": float(g.score),
            "grasp_type": g.grasp_type, "on_task_part": on_part, "contact_parts": contact_parts,
            "task_correct": bool(trial.task_success and on_part) if on_part is not None else None,
            "sim_ms": sim_ms, "no_grasp": False,
        }
    )  # fmt: skip
    return row
