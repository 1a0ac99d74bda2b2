"""Synthetic human demonstrations, generated the way the paper's subjects produced them.

A protocol (schema ``geongrasp.protocol/1``, see DESIGN.md) says, per object category and task, how
often people choose each semantic part and which grasp type goes with a part. Per trial the
demonstrator picks a part and its grasp type, places five fingertips on that ground-truth part in a
configuration typical of the grasp type, adds tracker noise and a tactile force profile that is zero
during the approach, and returns :class:`planner.learning.demonstrations.Demonstration` records.

Part choice. ``sampling="quota"`` (default) apportions the ``subjects x trials_per_task`` trials of
each object and task to the parts in proportion to the protocol's weights (largest remainder, ties
broken at random) and shuffles them over subjects and trials: the protocol is read as a designed
experiment's frequencies, so with 50 trials a weight of 0.25 gives 12 or 13 trials, not anywhere in
6–19 as independent draws would. ``sampling="iid"`` draws each trial independently instead.

Hand templates (object frame, z up):
    handle: thumb on one side of the handle's cross-section, the four fingers stacked along the
        handle's local axis on the opposite side.
    side: a palm-side wrap around the part's main axis: thumb on the near side, fingers spread over the
        far side at staggered heights.
    top: from above, fingertips spread around the part's top rim, thumb opposing the fingers.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from planner.errors import DemonstrationError
from planner.learning.demonstrations import GRASP_TYPES, TASKS, Demonstration, ObjectRef
from sim.assets import ASSETS

__all__ = [
    "PROTOCOL_SCHEMA",
    "DEFAULT_PROTOCOL",
    "Protocol",
    "load_protocol",
    "quota",
    "PartSurface",
    "fingertip_targets",
    "demonstrate",
    "generate_demonstrations",
]

PROTOCOL_SCHEMA = "geongrasp.protocol/1"
DEFAULT_PROTOCOL = ASSETS / "protocols" / "default.json"

_FRAME_DT_S = 1.0 / 30.0
_FINGER_GAP_M = 0.017  # spacing of neighbouring fingertips along a handle or body, metres
_CURLED_OFF_M = 0.015  # a finger that does not fit on a handle curls this far off its surface, metres


@dataclass(frozen=True)
class Protocol:
    """A demonstration protocol.

    Attributes:
        subjects: number of subjects.
        trials_per_task: trials per subject, task and object.
        tracker_sigma_m: magnetic-tracker position noise (standard deviation), metres.
        grasp_type_of_part: semantic part name -> grasp type.
        preferences: object category (or ``"*"``) -> task -> part -> relative weight.
        grasp_type_overrides: optional category -> part -> grasp type, taking precedence.
        force_n: (low, high) range of a touching finger's mean tactile force, newtons.
    """

    subjects: int
    trials_per_task: int
    tracker_sigma_m: float
    grasp_type_of_part: dict
    preferences: dict
    grasp_type_overrides: dict = field(default_factory=dict)
    force_n: tuple[float, float] = (1.5, 4.0)

    @classmethod
    def from_dict(cls, d) -> Protocol:
        """Raises: DemonstrationError naming the bad field."""
        if not isinstance(d, dict) or d.get("schema") != PROTOCOL_SCHEMA:
            got = d.get("schema") if isinstance(d, dict) else type(d).__name__
            raise DemonstrationError(f"protocol: 'schema' must be {PROTOCOL_SCHEMA!r}; got {got!r}")
        for key in ("subjects", "trials_per_task"):
            v = d.get(key)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise DemonstrationError(f"protocol: {key!r} must be an integer >= 1; got {v!r}")
        sigma = d.get("tracker_sigma_m", 0.003)
        if not _is_number(sigma) or not 0 <= sigma < 0.05:
            raise DemonstrationError(
                f"protocol: 'tracker_sigma_m' must be metres in [0, 0.05); got {sigma!r}"
            )
        gtp = d.get("grasp_type_of_part")
        if not isinstance(gtp, dict) or any(v not in GRASP_TYPES for v in gtp.values()):
            raise DemonstrationError(
                f"protocol: 'grasp_type_of_part' must map part names to one of {GRASP_TYPES}"
            )
        over = d.get("grasp_type_overrides", {})
        if not isinstance(over, dict) or any(
            not isinstance(m, dict) or any(v not in GRASP_TYPES for v in m.values()) for m in over.values()
        ):
            raise DemonstrationError(
                f"protocol: 'grasp_type_overrides' must be category -> part -> one of {GRASP_TYPES}"
            )
        prefs = d.get("preferences")
        if not isinstance(prefs, dict) or not prefs:
            raise DemonstrationError(
                "protocol: 'preferences' must be a non-empty object: category -> task -> part -> weight"
            )
        for cat, tasks in prefs.items():
            if not isinstance(tasks, dict):
                raise DemonstrationError(f"protocol: preferences[{cat!r}] must map tasks to part weights")
            for task, weights in tasks.items():
                where = f"protocol: preferences[{cat!r}][{task!r}]"
                if task not in TASKS:
                    raise DemonstrationError(f"{where}: unknown task; tasks are {', '.join(TASKS)}")
                if (
                    not isinstance(weights, dict)
                    or not weights
                    or any(not _is_number(w) or not 0 <= w < np.inf for w in weights.values())
                    or sum(weights.values()) <= 0
                ):
                    raise DemonstrationError(
                        f"{where}: must map part names to weights >= 0 with a positive sum"
                    )
        force = d.get("force_n", (1.5, 4.0))
        if (
            not isinstance(force, (list, tuple))
            or len(force) != 2
            or not all(_is_number(f) for f in force)
            or not 0.6 < force[0] <= force[1] < 50
        ):
            raise DemonstrationError(
                "protocol: 'force_n' must be [low, high] newtons with 0.6 < low <= high < 50"
            )
        return cls(
            d["subjects"],
            d["trials_per_task"],
            float(sigma),
            dict(gtp),
            prefs,
            over,
            (float(force[0]), float(force[1])),
        )

    def part_weights(self, category: str, parts: Sequence[str], task: str) -> dict[str, float]:
        """Normalised preferences over the object's semantic parts for a task.

        The category's entry for the task is used, else ``"*"``'s; parts the object lacks are dropped.
        With no entry, or no weight on any part the object has, the weights are uniform over its parts.
        """
        entry = self.preferences.get(category, {}).get(task) or self.preferences.get("*", {}).get(task) or {}
        w = {p: float(entry.get(p, 0.0)) for p in parts}
        total = sum(w.values())
        if total <= 0:
            return {p: 1.0 / len(parts) for p in parts}
        return {p: v / total for p, v in w.items()}

    def preferred_part(self, category: str, parts: Sequence[str], task: str) -> str:
        """The part with the largest weight (first in ``parts`` order on a tie)."""
        w = self.part_weights(category, parts, task)
        return max(parts, key=lambda p: w[p])

    def grasp_type(self, category: str, part: str) -> str:
        """Grasp type people use on ``part`` of a ``category`` object (default ``side``)."""
        return self.grasp_type_overrides.get(category, {}).get(part) or self.grasp_type_of_part.get(
            part, "side"
        )


def _is_number(v) -> bool:
    """A JSON number (bool is not one)."""
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def load_protocol(path: str | Path = DEFAULT_PROTOCOL) -> Protocol:
    """Read a protocol JSON file. Raises: DemonstrationError (missing file, bad JSON, bad field)."""
    p = Path(path)
    if not p.is_file():
        raise DemonstrationError(f"no such protocol file: {p}")
    try:
        d = json.loads(p.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise DemonstrationError(f"{p}: not JSON ({exc.msg} at line {exc.lineno})") from None
    except UnicodeDecodeError as exc:
        raise DemonstrationError(f"{p}: not UTF-8 JSON text ({exc.reason})") from None
    return Protocol.from_dict(d)


def quota(weights: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """Largest-remainder apportionment of ``n`` trials to categories with ``weights`` (sum > 0).

    Returns (len(weights),) int counts summing to ``n``; remainder ties are broken at random.
    """
    w = np.asarray(weights, dtype=float)
    share = n * w / w.sum()
    counts = np.floor(share).astype(int)
    rest = share - counts
    order = np.lexsort((rng.random(len(w)), -rest))
    counts[order[: n - counts.sum()]] += 1
    return counts


# ------------------------------------------------------------------------------------ part geometry


@dataclass(frozen=True, eq=False)
class PartSurface:
    """Dense surface samples of one ground-truth part, for placing and snapping fingertips.

    Attributes:
        points: (S, 3) metres, object frame.
        normals: (S, 3) outward unit normals.
    """

    points: np.ndarray
    normals: np.ndarray

    @classmethod
    def of_mesh(
        cls, mesh, rng: np.random.Generator, n: int = 3000, faces: np.ndarray | None = None
    ) -> PartSurface:
        """Area-weighted samples of a triangle mesh, or of the given subset of its faces.

        Args:
            mesh: a ``trimesh.Trimesh`` (anything with ``triangles``, ``area_faces``, ``face_normals``).
            rng: random generator.
            n: number of samples.
            faces: (F',) int face indices to sample from (e.g. one part's faces of an object's union
                mesh, so that no sample lies inside a neighbouring part); all faces if None.
        """
        idx = np.arange(len(mesh.faces)) if faces is None else np.asarray(faces)
        if len(idx) == 0:
            raise DemonstrationError("part has no surface faces to place fingertips on")
        tri = np.asarray(mesh.triangles)[idx]
        area = np.asarray(mesh.area_faces)[idx]
        face = rng.choice(len(tri), size=n, p=area / area.sum())
        u, v = rng.random((2, n))
        flip = u + v > 1
        u, v = np.where(flip, 1 - u, u), np.where(flip, 1 - v, v)
        t = tri[face]
        pts = t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])
        return cls(pts, np.asarray(mesh.face_normals)[idx][face])

    @classmethod
    def of_object(cls, obj, rng: np.random.Generator, n: int = 3000) -> dict[str, PartSurface]:
        """One surface per part of an object: the part's share of the union mesh (its outer surface)
        when the object has ``mesh`` and ``face_labels``, else each part's own mesh."""
        if hasattr(obj, "face_labels"):
            labels = np.asarray(obj.face_labels)
            return {
                p.name: cls.of_mesh(obj.mesh, rng, n, np.flatnonzero(labels == i))
                for i, p in enumerate(obj.parts)
            }
        return {p.name: cls.of_mesh(p.mesh, rng, n) for p in obj.parts}

    def snap(self, targets: np.ndarray, mask: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Nearest samples (within ``mask`` if given) to (K, 3) targets: points and normals."""
        idx = np.arange(len(self.points)) if mask is None or not mask.any() else np.flatnonzero(mask)
        _, near = cKDTree(self.points[idx]).query(targets)
        return self.points[idx[near]], self.normals[idx[near]]


def _axis(points: np.ndarray) -> np.ndarray:
    """Principal direction (unit) of a point set."""
    centred = points - points.mean(axis=0)
    return np.linalg.svd(centred, full_matrices=False)[2][0]


def _frame(axis: np.ndarray, toward: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit u ⟂ axis pointing as close to ``toward`` as possible, and v = axis × u."""
    u = toward - (toward @ axis) * axis
    if np.linalg.norm(u) < 1e-9:
        u = np.cross(axis, [1.0, 0.0, 0.0] if abs(axis[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    return u, np.cross(axis, u)


def fingertip_targets(
    surface: PartSurface, grasp_type: str, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Five fingertip positions on a part for a grasp type (thumb first), snapped to its surface.

    On a handle only as many fingers as fit along it (one per ``_FINGER_GAP_M`` of its central part,
    at least one, at most four) touch it; the others curl beside it without contact.

    Args:
        surface: the part's :class:`PartSurface`.
        grasp_type: one of ``GRASP_TYPES``.
        rng: random generator (grasp location on the part, approach side, finger spread).

    Returns:
        (5, 3) positions, metres; (5, 3) outward surface normals there; (5,) bool, which touch.
    """
    touching = np.ones(5, dtype=bool)
    pts = surface.points
    centre = pts.mean(axis=0)
    if grasp_type == "top":
        z_top = pts[:, 2].max()
        height = np.ptp(pts[:, 2])
        rim = pts[:, 2] >= z_top - max(0.15 * height, 0.004)
        c = pts[rim].mean(axis=0)
        theta0 = rng.uniform(0, 2 * np.pi)
        spread = rng.uniform(0.5, 0.8) * np.pi  # fingers fan over 90–145 degrees opposite the thumb
        angles = np.concatenate([[theta0], theta0 + np.pi + np.linspace(-spread / 2, spread / 2, 4)])
        r = np.max(np.linalg.norm(pts[rim, :2] - c[:2], axis=1))
        targets = np.column_stack([c[0] + r * np.cos(angles), c[1] + r * np.sin(angles), np.full(5, z_top)])
        return (*surface.snap(targets, rim), touching)
    if grasp_type not in ("side", "handle"):
        raise DemonstrationError(f"unknown grasp type {grasp_type!r}; accepted: {', '.join(GRASP_TYPES)}")
    # Grasp centre: a surface point of the part, away from its ends along the main axis. An upright
    # part (as tall as half its width or more) is wrapped around the vertical, anything else around
    # its principal direction.
    extent = np.ptp(pts, axis=0)
    upright = extent[2] >= 0.5 * max(extent[0], extent[1])
    axis = np.array([0.0, 0.0, 1.0]) if (grasp_type == "side" and upright) else _axis(pts)
    s = (pts - centre) @ axis
    lo, hi = np.quantile(s, [0.3, 0.7]) if grasp_type == "side" else np.quantile(s, [0.2, 0.8])
    p = pts[rng.choice(np.flatnonzero((s >= lo) & (s <= hi)))]
    if grasp_type == "handle":
        # Handles curve: take the axis and cross-section centre from the neighbourhood of p.
        near = np.linalg.norm(pts - p, axis=1) < 0.025
        axis = _axis(pts[near]) if near.sum() >= 10 else axis
        c = pts[near].mean(axis=0)
        reach = 0.03
    else:
        c = centre + ((p - centre) @ axis) * axis
        radial = (pts - centre) - np.outer((pts - centre) @ axis, axis)
        reach = 1.5 * np.max(np.linalg.norm(radial, axis=1)) + 0.01
    u, v = _frame(axis, p - c)
    if grasp_type == "handle":
        length = np.subtract(*np.quantile(s, [0.9, 0.1]))
        n_touch = int(np.clip(np.round(length / _FINGER_GAP_M), 1, 4))
        touching[1 + n_touch :] = False
        offsets = (np.arange(4) - (n_touch - 1) / 2) * _FINGER_GAP_M
        fingers = c - reach * u + offsets[:, None] * axis
        thumb = c + reach * u + rng.uniform(-0.3, 0.3) * _FINGER_GAP_M * axis
    else:
        phi = rng.uniform(0.25, 0.45) * np.pi * np.array([-1.0, -0.35, 0.35, 1.0])
        heights = (np.arange(4) - 1.5) * 0.5 * _FINGER_GAP_M
        fingers = c + reach * (-np.cos(phi)[:, None] * u + np.sin(phi)[:, None] * v) + heights[:, None] * axis
        thumb = c + reach * u
    return (*surface.snap(np.vstack([thumb, fingers])), touching)


# ----------------------------------------------------------------------------------------- trials


def _pad_angles(normals: np.ndarray) -> np.ndarray:
    """(5, 3) yaw, pitch, roll (ZYX, radians) of fingertip frames whose z faces into the surface."""
    z = -normals / np.linalg.norm(normals, axis=1, keepdims=True)
    ref = np.where(np.abs(z[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
    x = np.cross(ref, z)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    y = np.cross(z, x)
    return Rotation.from_matrix(np.stack([x, y, z], axis=2)).as_euler("ZYX")


def demonstrate(
    surface: PartSurface,
    grasp_type: str,
    task: str,
    obj: ObjectRef,
    *,
    subject: str,
    trial: int,
    rng: np.random.Generator,
    part: str | None = None,
    tracker_sigma_m: float = 0.003,
    force_range_n: tuple[float, float] = (1.5, 4.0),
    n_approach: int = 12,
    n_hold: int = 18,
) -> Demonstration:
    """One synthetic trial on one part: approach frames without contact, then a held grasp.

    The fingertips come in along the surface normals from 4–8 cm away (no force), then press with a
    per-finger force drawn from ``force_range_n`` ramped up over three frames with 10 % jitter
    (fingers that do not fit on a handle stay 1.5 cm off it with no force).
    Tracker noise (``tracker_sigma_m`` on positions, 2 degrees on angles) is added to every frame.
    """
    tips, normals, touching = fingertip_targets(surface, grasp_type, rng)
    angles = _pad_angles(normals)
    tips = tips + np.where(touching, 0.0, _CURLED_OFF_M)[:, None] * normals
    start = tips + normals * rng.uniform(0.04, 0.08)
    ease = 0.5 - 0.5 * np.cos(np.linspace(0.0, np.pi, n_approach, endpoint=False))
    approach = start[None] + ease[:, None, None] * (tips - start)[None]
    pos = np.concatenate([approach, np.repeat(tips[None], n_hold, axis=0)])
    n = n_approach + n_hold
    pos = pos + rng.normal(0.0, tracker_sigma_m, pos.shape)
    ang = np.repeat(angles[None], n, axis=0) + rng.normal(0.0, np.deg2rad(2.0), (n, 5, 3))
    force = np.zeros((n, 5))
    ramp = np.minimum(1.0, (np.arange(n_hold) + 1) / 3.0)
    level = rng.uniform(*force_range_n, size=5) * touching
    force[n_approach:] = ramp[:, None] * level[None] * (1 + 0.1 * rng.standard_normal((n_hold, 5)))
    force = np.clip(force + np.abs(rng.normal(0.0, 0.02, force.shape)), 0.0, None)
    return Demonstration(
        task=task,
        object=obj,
        subject=subject,
        trial=int(trial),
        t_s=np.arange(n) * _FRAME_DT_S,
        fingertips=np.concatenate([pos, ang], axis=2),
        force_n=force,
        grasp_type=grasp_type,
        part=part,
    )


def generate_demonstrations(
    protocol: Protocol,
    objects: Sequence,
    *,
    rng: np.random.Generator | int,
    subjects: int | None = None,
    trials: int | None = None,
    sampling: str = "quota",
    tasks: Sequence[str] = TASKS,
) -> list[Demonstration]:
    """Demonstrations of every subject, task and object as the protocol prescribes.

    Args:
        protocol: the :class:`Protocol`.
        objects: objects with ``.category``, ``.variant`` and ``.parts`` (``name``, ``mesh``) — e.g.
            ``sim.objects.DailyObject``.
        rng: generator or seed.
        subjects, trials: override the protocol's subject count and trials per task.
        sampling: ``"quota"`` or ``"iid"`` part choice (see module docstring).
        tasks: tasks to demonstrate.

    Returns:
        Records ordered by object, task, subject, trial.

    Raises:
        DemonstrationError: bad ``sampling``, ``subjects`` or ``trials``.
    """
    if sampling not in ("quota", "iid"):
        raise DemonstrationError(f"sampling must be 'quota' or 'iid'; got {sampling!r}")
    for name, v in (("subjects", subjects), ("trials", trials)):
        if v is not None and (not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1):
            raise DemonstrationError(f"{name} must be an integer >= 1 (None: the protocol's); got {v!r}")
    gen = np.random.default_rng(rng)
    n_sub = protocol.subjects if subjects is None else int(subjects)
    n_trial = protocol.trials_per_task if trials is None else int(trials)
    demos = []
    for obj in objects:
        names = [p.name for p in obj.parts]
        surfaces = PartSurface.of_object(obj, gen)
        ref = ObjectRef.daily(obj.category, obj.variant)
        for task in tasks:
            w = protocol.part_weights(obj.category, names, task)
            probs = np.array([w[p] for p in names])
            n = n_sub * n_trial
            if sampling == "quota":
                choice = gen.permutation(np.repeat(np.arange(len(names)), quota(probs, n, gen)))
            else:
                choice = gen.choice(len(names), size=n, p=probs)
            for slot, ci in enumerate(choice):
                part = names[ci]
                demos.append(
                    demonstrate(
                        surfaces[part],
                        protocol.grasp_type(obj.category, part),
                        task,
                        ref,
                        subject=f"s{slot // n_trial + 1}",
                        trial=slot % n_trial,
                        rng=gen,
                        part=part,
                        tracker_sigma_m=protocol.tracker_sigma_m,
                        force_range_n=protocol.force_n,
                    )
                )
    return demos
