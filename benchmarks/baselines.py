"""The planners a benchmark compares, behind one interface: geongrasp and two baselines.

A planner takes a :class:`PlanningCase` (the task, the gripper, the knowledge base, the sensed points
and, for planners allowed to see it, the true mesh) and a generator, and returns ranked
:class:`PlannedGrasp` poses in the object's mesh frame.

* ``geongrasp`` — ``planner.plan``: parts, Bayes over demonstrations, grasps on the MAP part.
* ``antipodal-mesh`` — the Dex-Net style sampler: antipodal pairs sampled on the *true mesh* (area-
  uniform surface samples, the partner by ray casting along the inward normal), the same approach
  directions, collision test and soft-finger epsilon as geongrasp, ranked by epsilon alone; no parts, no
  task. It sees the mesh where geongrasp sees only points.
* ``centroid-top`` — a top grasp at the cloud's centroid, closing across its narrower horizontal
  extent, as low as the pads can go above the table.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import trimesh

from planner.errors import InputError
from planner.grasping.candidates import (
    SynthesisOptions,
    approach_candidates,
    best_collision_free,
    pregrasp_opening,
    voxel_thin,
)
from planner.grasping.contacts import ContactPairs
from planner.grasping.gripper import GripperSpec
from planner.grasping.plan import plan, pose_from_frame
from planner.grasping.ranking import QualityFrame, RankOptions, pair_epsilon

__all__ = ["PlanningCase", "PlannedGrasp", "PlannerOutput", "PLANNERS", "get_planner", "antipodal_mesh_pairs"]


@dataclass(frozen=True, eq=False)
class PlanningCase:
    """What a planner is given.

    Attributes:
        task: place, lift or pour. spec: the gripper. knowledge: a ``planner.KnowledgeBase``.
        points: (N, 3) the sensed cloud, mesh frame, m.
        mesh: the true mesh (only the ``antipodal-mesh`` baseline looks at it).
        origins: (N, 3) the sensor centre of each point (a depth camera's), or None.
        support_z: the table's height when the sensor saw it (a depth camera), or None.
    """

    task: str
    spec: GripperSpec
    knowledge: object
    points: np.ndarray
    mesh: trimesh.Trimesh
    origins: np.ndarray | None = None
    support_z: float | None = None


@dataclass(frozen=True)
class PlannedGrasp:
    """A ranked grasp: pose (7,) in the mesh frame, its epsilon (NaN when not computed), score, grasp
    type and the perceived part it is on (None for planners without parts), and the planned contacts
    (2, 3) where the planner has them, the pre-grasp opening (m; None: fully open) and where the
    contacts were found (``planner.Grasp.surface``; None for the baselines)."""

    pose: np.ndarray
    epsilon: float
    score: float
    grasp_type: str | None = None
    part: int | None = None
    contacts: np.ndarray | None = None
    opening: float | None = None
    surface: str | None = None


@dataclass(frozen=True)
class PlannerOutput:
    """Ranked grasps (best first, possibly none), planning time (ms), why there are none, and what the
    planner chose (the MAP part, the part grasped, the posterior) where it has parts; ``model`` is its
    perceived ``planner.ObjectModel`` (not stored in trial rows)."""

    grasps: tuple[PlannedGrasp, ...]
    plan_ms: float
    reason: str | None = None
    map_part: int | None = None
    grasped_part: int | None = None
    details: dict | None = None
    model: object = None


def _geongrasp(case: PlanningCase, rng: np.random.Generator, top_k: int) -> PlannerOutput:
    t0 = time.perf_counter()
    result = plan(
        case.points,
        case.task,
        case.knowledge,
        case.spec,
        rng=rng,
        top_k=top_k,
        origins=case.origins,
        support_z=case.support_z,
    )
    ms = 1e3 * (time.perf_counter() - t0)
    grasps = tuple(
        PlannedGrasp(g.pose, g.epsilon, g.score, g.grasp_type, g.part, g.contacts, g.opening, g.surface)
        for g in result.grasps
    )
    details = {
        "timings_ms": result.timings_ms,
        "posterior": [round(float(p), 4) for p in result.posterior.probabilities],
        "primitives": list(result.posterior.primitives),
        "robustness": [g.robustness for g in result.grasps],
    }
    return PlannerOutput(
        grasps, ms, result.reason, result.map_part, result.grasped_part, details, result.model
    )


def antipodal_mesh_pairs(
    mesh: trimesh.Trimesh,
    n_samples: int,
    rng: np.random.Generator,
    *,
    max_width: float,
    min_width: float,
    mu: float,
) -> ContactPairs:
    """Antipodal pairs on a mesh: area-uniform samples p with face normals, the partner q where the ray
    from p along the inward normal leaves the mesh, kept inside both friction cones and the widths."""
    p, faces = trimesh.sample.sample_surface(mesh, n_samples, seed=int(rng.integers(2**31)))
    n_p = mesh.face_normals[faces]
    origins = p - 1e-5 * n_p  # just inside, so that p's own face is not hit
    hit, ray, tri = mesh.ray.intersects_location(origins, -n_p, multiple_hits=False)
    q = np.full_like(p, np.nan)
    n_q = np.full_like(p, np.nan)
    q[ray], n_q[ray] = hit, mesh.face_normals[tri]
    ok = np.isfinite(q).all(axis=1)
    pairs = ContactPairs(p[ok], q[ok], n_p[ok], n_q[ok])
    w = pairs.width
    keep = (w >= min_width) & (w <= max_width) & (pairs.cone_angles().max(axis=1) <= np.arctan(mu))
    return pairs.select(keep)


def _mesh_frame(mesh: trimesh.Trimesh, spec: GripperSpec) -> QualityFrame:
    com = np.asarray(mesh.center_mass if mesh.is_volume else mesh.centroid, dtype=float)
    radius = float(np.linalg.norm(mesh.vertices - com, axis=1).max())
    return QualityFrame(com, 1.0 / max(radius, 1e-3), spec.friction, spec.torsional_friction)


def _antipodal_mesh(case: PlanningCase, rng: np.random.Generator, top_k: int) -> PlannerOutput:
    t0 = time.perf_counter()
    opts, rank = SynthesisOptions(), RankOptions()
    spec, mesh = case.spec, case.mesh
    frame = _mesh_frame(mesh, spec)
    support = float(mesh.bounds[0, 2])
    pairs = antipodal_mesh_pairs(
        mesh, opts.n_samples, rng, max_width=spec.max_opening - 2 * opts.width_margin,
        min_width=max(spec.min_opening, 0.002), mu=frame.mu,
    )  # fmt: skip
    if len(pairs) == 0:
        return PlannerOutput(
            (), 1e3 * (time.perf_counter() - t0), "no antipodal pair on the mesh fits the gripper"
        )
    cand = approach_candidates(pairs, spec, support, handle_like=False, part_diameter=0.0, opts=opts)
    eps = pair_epsilon(pairs, frame, rank)
    order = np.lexsort((np.abs(cand.slide), -eps[cand.pair]))
    points = voxel_thin(np.asarray(mesh.sample(4000, seed=int(rng.integers(2**31)))), opts.voxel, rng)
    sel, _ = best_collision_free(cand, order, spec, points, opts, top_k)
    ms = 1e3 * (time.perf_counter() - t0)
    if len(sel) == 0:
        return PlannerOutput((), ms, "every antipodal candidate collides with the mesh or the table")
    poses = pose_from_frame(cand.origin[sel], cand.rotation[sel])
    opening = pregrasp_opening(spec, cand.width[sel], opts)
    grasps = tuple(
        PlannedGrasp(poses[j], float(eps[cand.pair[i]]), float(eps[cand.pair[i]]), opening=float(opening[j]))
        for j, i in enumerate(sel)
    )
    return PlannerOutput(grasps, ms)


def _centroid_top(case: PlanningCase, rng: np.random.Generator, top_k: int) -> PlannerOutput:
    t0 = time.perf_counter()
    spec, pts = case.spec, np.asarray(case.points, dtype=float)
    c = pts.mean(axis=0)
    xy = pts[:, :2] - c[:2]
    _, vecs = np.linalg.eigh(xy.T @ xy)
    closing = np.array([vecs[0, 0], vecs[1, 0], 0.0])  # the narrower horizontal extent
    width = float(np.ptp(xy @ closing[:2]))
    z = np.array([0.0, 0.0, -1.0])
    rot = np.column_stack([closing, np.cross(z, closing), z])
    support = float(pts[:, 2].min())
    tip = float(spec.pad_center_z(min(width, spec.max_opening)) + 0.5 * spec.pad_size[2])
    origin = c.copy()
    origin[2] = max(c[2], support + SynthesisOptions().table_clearance + tip)  # pad tips above the table
    pose = pose_from_frame(origin[None], rot[None])[0]
    return PlannerOutput((PlannedGrasp(pose, float("nan"), 0.0, "top"),), 1e3 * (time.perf_counter() - t0))


#: Planner name -> function(case, rng, top_k) -> PlannerOutput.
PLANNERS: dict[str, Callable[[PlanningCase, np.random.Generator, int], PlannerOutput]] = {
    "geongrasp": _geongrasp,
    "antipodal-mesh": _antipodal_mesh,
    "centroid-top": _centroid_top,
}


def get_planner(name: str) -> Callable[[PlanningCase, np.random.Generator, int], PlannerOutput]:
    """The planner called ``name`` (one of :data:`PLANNERS`).

    Raises:
        InputError: unknown name.
    """
    if name not in PLANNERS:
        raise InputError(f"unknown planner {name!r}; accepted: {', '.join(PLANNERS)}")
    return PLANNERS[name]
