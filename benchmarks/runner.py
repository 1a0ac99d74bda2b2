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
    face_y = np.broadcast_to(ys[:, None], (len(ys), len(zs))).reshape(-1)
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
    for k, side in enumerate((-1.0, 1.0)):
        # each ray's first hit, cast from the open pad at x = side * half along -side * x
        hit_x = _first_hits(local[near], ys, zs, side * half, -side)
        travel = side * (side * half - hit_x)  # inf where a ray meets nothing ahead of it
        for wi, c in zip(widths, centers, strict=True):
            on_pad = (np.abs(ray_z - c) <= h) & (travel <= half - 0.5 * wi)
            if on_pad.any():
                idx = np.flatnonzero(on_pad)
                best = idx[np.argmin(travel[idx])]
                out[k] = pose[:3] + rot @ np.array([hit_x[best], face_y[best], ray_z[best]])
                break
    return out


def _first_hits(tri: np.ndarray, ys: np.ndarray, zs: np.ndarray, x0: float, direction: float) -> np.ndarray:
    """x (len(ys) * len(zs),) where each ray of the raster (y, z) from ys x zs, cast from x = ``x0``
    along ``direction`` (+1 or -1) * x, first meets one of the triangles ``tri`` (T, 3, 3) (+-inf:
    none ahead). All rays are parallel, so each triangle is a 2-D triangle in (y, z) with x
    interpolated over it: the rays of each y column test the triangles that span it."""
    ty, tz, tx = tri[:, :, 1], tri[:, :, 2], tri[:, :, 0]
    # barycentric coordinates in (y, z); triangles seen edge-on (no area in (y, z)) meet no ray
    d = (ty[:, 1] - ty[:, 0]) * (tz[:, 2] - tz[:, 0]) - (ty[:, 2] - ty[:, 0]) * (tz[:, 1] - tz[:, 0])
    keep = np.abs(d) > 1e-18
    ty, tz, tx, d = ty[keep], tz[keep], tx[keep], d[keep]
    y_lo, y_hi = ty.min(axis=1), ty.max(axis=1)
    miss = direction * np.inf
    out = np.full((len(ys), len(zs)), miss)
    for i, y in enumerate(ys):
        t = np.flatnonzero((y_lo <= y) & (y <= y_hi))
        if len(t) == 0:
            continue
        dy, dz = y - ty[t, 0, None], zs[None, :] - tz[t, 0, None]  # (T, Z)
        l1 = (dy * (tz[t, 2] - tz[t, 0])[:, None] - (ty[t, 2] - ty[t, 0])[:, None] * dz) / d[t, None]
        l2 = ((ty[t, 1] - ty[t, 0])[:, None] * dz - dy * (tz[t, 1] - tz[t, 0])[:, None]) / d[t, None]
        eps = 1e-12
        inside = (l1 >= -eps) & (l2 >= -eps) & (l1 + l2 <= 1.0 + eps)
        x = tx[t, 0, None] + l1 * (tx[t, 1] - tx[t, 0])[:, None] + l2 * (tx[t, 2] - tx[t, 0])[:, None]
        ahead = inside & (direction * (x - x0) >= 0.0)
        x = np.where(ahead, x, miss)
        out[i] = x.min(axis=0) if direction > 0 else x.max(axis=0)
    return out.reshape(-1)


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
    when given, is called with the planner's ``PlannerOutput`` and the cloud before the execution.
    ``pose`` is in the object's frame as the set gives it; ``pose_file``, for a mesh the set moved or
    rested (``BenchObject.file_pose``), in its file's frame."""
    from sim.executor import run_trial
    from sim.poses import mul_pose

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
    trial = run_trial(None, None, g.pose, task, exec_seed, scene=ctx.scene(obj), opening=g.opening)
    sim_ms = 1e3 * (time.perf_counter() - t0)
    on_part, contact_parts = _task_part(obj, ctx, task, g.pose)
    row.update(trial.to_dict())
    row.update(
        {
            "seed": int(seed), "exec_seed": exec_seed, "pose": [float(v) for v in g.pose],
            "opening": None if g.opening is None else float(g.opening),
            "epsilon": None if not np.isfinite(g.epsilon) else float(g.epsilon), "score": float(g.score),
            "grasp_type": g.grasp_type, "surface": g.surface, "on_task_part": on_part,
            "contact_parts": contact_parts,
            "task_correct": bool(trial.task_success and on_part) if on_part is not None else None,
            "sim_ms": sim_ms, "no_grasp": False,
        }
    )  # fmt: skip
    if obj.file_pose is not None:  # a mesh the set moved or rested: the pose in its file's frame too
        row["pose_file"] = [float(v) for v in mul_pose(obj.file_pose, g.pose)]
    return row
