"""Recorded grasp demonstrations: the file format, its readers, and the contacts a demonstration gives.

A demonstration is one trial of one subject grasping one object for one task, as the paper's rig
records it: a magnetic tracker gives five fingertip 6-D poses per frame and a tactile glove a normal
force per finger. Everything is in the object's frame (metres, radians, newtons, seconds).

File format ``geongrasp.demo/1`` is JSON Lines, one trial per line::

    {"schema": "geongrasp.demo/1", "task": "pour", "subject": "s1", "trial": 3,
     "object": {"set": "daily", "category": "mug", "variant": 0}      # or {"mesh": PATH} / {"points": PATH}
     "frame": "object",
     "fingers": ["thumb", "index", "middle", "ring", "little"],
     "t_s": [T floats], "fingertips": [T x 5 x 6: x, y, z, yaw, pitch, roll], "force_n": [T x 5],
     "labels": {"grasp_type": "handle", "part": "handle"}}            # optional, see below

``labels`` are the ground truth the trial was generated with. The learner reads only
``labels.grasp_type``, and only where the paper uses labelled demonstrations: to learn the grasp-type
thresholds (§4.1). ``labels.part`` is for evaluation only. :data:`DEMO_SCHEMA` is the JSON schema.

The CSV export of the rig (:func:`read_rig_csv`) has one row per frame with the columns
``trial, subject, task, object, t_s`` then, for each finger F in :data:`FINGERS`,
``F_x, F_y, F_z, F_yaw, F_pitch, F_roll, F_force``; ``object`` is ``daily/CATEGORY/VARIANT`` or a
path to a mesh (``.stl``, ``.obj``, ``.ply``) or points file (``.npy``, ``.npz``, ``.xyz``).
"""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from planner.errors import DemonstrationError

__all__ = [
    "SCHEMA",
    "DEMO_SCHEMA",
    "FINGERS",
    "FORCE_THRESHOLD_N",
    "TASKS",
    "GRASP_TYPES",
    "ObjectRef",
    "Demonstration",
    "Contacts",
    "ContactCells",
    "demonstration_to_dict",
    "demonstration_from_dict",
    "write_demonstrations",
    "read_demonstrations",
    "read_rig_csv",
    "write_rig_csv",
    "rig_csv_columns",
    "extract_contacts",
    "contact_cells",
    "overlay_contacts",
    "assign_contacts",
]

SCHEMA = "geongrasp.demo/1"
FINGERS = ("thumb", "index", "middle", "ring", "little")
TASKS = ("place", "lift", "pour")
GRASP_TYPES = ("top", "side", "handle")
_MESH_SUFFIXES = (".stl", ".obj", ".ply", ".off", ".glb")

#: Default tactile threshold: a finger touches when its force is above this, newtons.
FORCE_THRESHOLD_N = 0.5

DEMO_SCHEMA: dict = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "$id": SCHEMA,
    "title": "One grasp demonstration (one trial) of the geongrasp rig",
    "type": "object",
    "required": ["schema", "task", "subject", "trial", "object", "frame", "t_s", "fingertips", "force_n"],
    "properties": {
        "schema": {"const": SCHEMA},
        "task": {"enum": list(TASKS)},
        "subject": {"type": "string"},
        "trial": {"type": "integer", "minimum": 0},
        "object": {
            "oneOf": [
                {
                    "type": "object",
                    "required": ["set", "category", "variant"],
                    "properties": {
                        "set": {"const": "daily"},
                        "category": {"type": "string"},
                        "variant": {"type": "integer", "minimum": 0},
                    },
                },
                {"type": "object", "required": ["mesh"], "properties": {"mesh": {"type": "string"}}},
                {"type": "object", "required": ["points"], "properties": {"points": {"type": "string"}}},
            ]
        },
        "frame": {"const": "object"},
        "fingers": {"const": list(FINGERS)},
        "t_s": {"type": "array", "items": {"type": "number"}, "minItems": 1, "description": "seconds"},
        "fingertips": {
            "type": "array",
            "description": "T x 5 x 6: x, y, z (metres), yaw, pitch, roll (radians, ZYX) per finger",
            "items": {"type": "array", "minItems": 5, "maxItems": 5, "items": {"minItems": 6, "maxItems": 6}},
        },
        "force_n": {
            "type": "array",
            "description": "T x 5 tactile normal force per finger, newtons",
            "items": {
                "type": "array",
                "minItems": 5,
                "maxItems": 5,
                "items": {"type": "number", "minimum": 0},
            },
        },
        "labels": {
            "type": "object",
            "description": "ground truth of generated trials: grasp_type trains §4.1, part is for evaluation",
            "properties": {"grasp_type": {"enum": list(GRASP_TYPES)}, "part": {"type": "string"}},
        },
    },
}


@dataclass(frozen=True)
class ObjectRef:
    """Which object a demonstration was recorded on.

    Attributes:
        category: built-in category name (``set == "daily"``), else None.
        variant: built-in variant number, else None.
        path: mesh or points file, else None.
        kind: ``"daily"``, ``"mesh"`` or ``"points"``.
    """

    kind: str
    category: str | None = None
    variant: int | None = None
    path: str | None = None

    @property
    def key(self) -> str:
        """A stable name: ``daily/mug/0`` or the file path."""
        return f"daily/{self.category}/{self.variant}" if self.kind == "daily" else str(self.path)

    def to_dict(self) -> dict:
        if self.kind == "daily":
            return {"set": "daily", "category": self.category, "variant": self.variant}
        return {self.kind: self.path}

    @classmethod
    def daily(cls, category: str, variant: int = 0) -> ObjectRef:
        return cls(kind="daily", category=str(category), variant=int(variant))

    @classmethod
    def from_dict(cls, d) -> ObjectRef:
        """Raises: DemonstrationError for anything but the three accepted forms."""
        if not isinstance(d, dict):
            raise DemonstrationError("object must be a JSON object")
        if "set" in d:
            if d["set"] != "daily":
                raise DemonstrationError(f"object.set must be 'daily'; got {d['set']!r}")
            cat, var = d.get("category"), d.get("variant")
            if not isinstance(cat, str) or not isinstance(var, int) or isinstance(var, bool) or var < 0:
                raise DemonstrationError("object needs 'category' (string) and 'variant' (integer >= 0)")
            return cls.daily(cat, var)
        for kind in ("mesh", "points"):
            if kind in d:
                if not isinstance(d[kind], str) or not d[kind]:
                    raise DemonstrationError(f"object.{kind} must be a file path string")
                return cls(kind=kind, path=d[kind])
        raise DemonstrationError(
            "object must be {'set': 'daily', 'category', 'variant'}, {'mesh': PATH} or {'points': PATH}"
        )

    @classmethod
    def parse(cls, text: str) -> ObjectRef:
        """From the CSV form: ``daily/CATEGORY/VARIANT`` or a file path."""
        parts = text.strip().split("/")
        if len(parts) == 3 and parts[0] == "daily" and parts[2].isdigit():
            return cls.daily(parts[1], int(parts[2]))
        suffix = Path(text).suffix.lower()
        if not suffix:
            raise DemonstrationError(f"object {text!r}: expected daily/CATEGORY/VARIANT or a file path")
        return cls(kind="mesh" if suffix in _MESH_SUFFIXES else "points", path=text.strip())


@dataclass(frozen=True, eq=False)
class Demonstration:
    """One recorded trial.

    Attributes:
        task: one of :data:`TASKS`.
        object: the :class:`ObjectRef`.
        subject: subject identifier.
        trial: trial number of this subject for this task and object.
        t_s: (T,) float64, frame times, seconds, increasing.
        fingertips: (T, 5, 6) float64, per finger (order :data:`FINGERS`) x, y, z in metres and yaw,
            pitch, roll in radians, object frame.
        force_n: (T, 5) float64, tactile normal force per finger, newtons, >= 0.
        grasp_type: labelled grasp type (trains §4.1 thresholds), or None.
        part: ground-truth semantic part the trial was generated on (evaluation only), or None.
    """

    task: str
    object: ObjectRef
    subject: str
    trial: int
    t_s: np.ndarray
    fingertips: np.ndarray
    force_n: np.ndarray
    grasp_type: str | None = None
    part: str | None = None

    @property
    def n_frames(self) -> int:
        return int(len(self.t_s))


def demonstration_to_dict(demo: Demonstration) -> dict:
    """The JSON object of one line of a ``geongrasp.demo/1`` file."""
    d = {
        "schema": SCHEMA,
        "task": demo.task,
        "subject": demo.subject,
        "trial": int(demo.trial),
        "object": demo.object.to_dict(),
        "frame": "object",
        "fingers": list(FINGERS),
        "t_s": [round(float(t), 6) for t in demo.t_s],
        "fingertips": np.round(demo.fingertips, 7).tolist(),
        "force_n": np.round(demo.force_n, 5).tolist(),
    }
    labels = {k: v for k, v in (("grasp_type", demo.grasp_type), ("part", demo.part)) if v is not None}
    if labels:
        d["labels"] = labels
    return d


def _field_error(where: str, field: str, what: str) -> DemonstrationError:
    return DemonstrationError(f"{where}: field {field!r}: {what}")


def _array(d: dict, field: str, shape_tail: tuple, where: str) -> np.ndarray:
    try:
        arr = np.asarray(d[field], dtype=np.float64)
    except (TypeError, ValueError):
        raise _field_error(where, field, "must be a (ragged-free) array of numbers") from None
    if arr.ndim != 1 + len(shape_tail) or arr.shape[1:] != shape_tail or arr.shape[0] == 0:
        want = " x ".join(["T", *map(str, shape_tail)])
        raise _field_error(where, field, f"must have shape {want} with T >= 1; got {arr.shape}")
    if not np.isfinite(arr).all():
        raise _field_error(where, field, "contains NaN or inf")
    return arr


def demonstration_from_dict(d, *, where: str = "record") -> Demonstration:
    """Validate one record against :data:`DEMO_SCHEMA` and build the :class:`Demonstration`.

    Raises:
        DemonstrationError: naming ``where`` (e.g. ``demos.jsonl:12``) and the offending field.
    """
    if not isinstance(d, dict):
        raise DemonstrationError(f"{where}: a demonstration must be a JSON object")
    missing = [k for k in DEMO_SCHEMA["required"] if k not in d]
    if missing:
        raise _field_error(
            where, missing[0], "is required (required: " + ", ".join(DEMO_SCHEMA["required"]) + ")"
        )
    if d["schema"] != SCHEMA:
        raise _field_error(where, "schema", f"is {d['schema']!r}; this reader accepts {SCHEMA!r}")
    if d["task"] not in TASKS:
        raise _field_error(where, "task", f"is {d['task']!r}; accepted: {', '.join(TASKS)}")
    if not isinstance(d["subject"], str):
        raise _field_error(where, "subject", "must be a string")
    if not isinstance(d["trial"], int) or isinstance(d["trial"], bool) or d["trial"] < 0:
        raise _field_error(where, "trial", "must be an integer >= 0")
    if d["frame"] != "object":
        raise _field_error(where, "frame", "must be 'object' (poses in the object's frame)")
    if "fingers" in d and (not isinstance(d["fingers"], list) or d["fingers"] != list(FINGERS)):
        raise _field_error(where, "fingers", f"must be {list(FINGERS)}")
    try:
        obj = ObjectRef.from_dict(d["object"])
    except DemonstrationError as exc:
        raise _field_error(where, "object", str(exc)) from None
    t = _array(d, "t_s", (), where)
    tips = _array(d, "fingertips", (5, 6), where)
    force = _array(d, "force_n", (5,), where)
    if not (len(t) == len(tips) == len(force)):
        raise _field_error(
            where,
            "fingertips",
            f"frame counts differ: t_s {len(t)}, fingertips {len(tips)}, force_n {len(force)}",
        )
    if len(t) > 1 and np.any(np.diff(t) <= 0):
        raise _field_error(where, "t_s", "times must increase strictly")
    if np.any(force < 0):
        raise _field_error(where, "force_n", "forces must be >= 0 newtons")
    if np.max(np.abs(tips[..., :3])) > 2.0:
        raise _field_error(
            where, "fingertips", "positions over 2 m from the object origin: millimetres? use metres"
        )
    labels = d.get("labels", {}) or {}
    if not isinstance(labels, dict):
        raise _field_error(where, "labels", "must be a JSON object")
    gt = labels.get("grasp_type")
    if gt is not None and gt not in GRASP_TYPES:
        raise _field_error(where, "labels.grasp_type", f"is {gt!r}; accepted: {', '.join(GRASP_TYPES)}")
    part = labels.get("part")
    if part is not None and not isinstance(part, str):
        raise _field_error(where, "labels.part", "must be a string")
    return Demonstration(d["task"], obj, d["subject"], d["trial"], t, tips, force, gt, part)


def write_demonstrations(path: str | Path, demos: Iterable[Demonstration]) -> int:
    """Write demonstrations as ``geongrasp.demo/1`` JSON Lines; returns the number written."""
    n = 0
    with open(path, "w", encoding="utf-8") as fh:
        for demo in demos:
            fh.write(json.dumps(demonstration_to_dict(demo), separators=(",", ":")) + "\n")
            n += 1
    return n


def _read_text(p: Path, expected: str) -> str:
    try:
        return p.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise DemonstrationError(f"{p}: not UTF-8 text ({exc.reason}); expected {expected}") from None


def read_demonstrations(path: str | Path) -> list[Demonstration]:
    """Read and validate a ``geongrasp.demo/1`` JSON Lines file (blank lines are skipped).

    Raises:
        DemonstrationError: missing file, bad JSON or a schema violation, naming the line and field.
    """
    p = Path(path)
    if not p.exists():
        raise DemonstrationError(f"no such demonstrations file: {p}")
    if not p.is_file():
        if p.is_dir():
            raise DemonstrationError(f"{p} is a folder, not a demonstrations file")
        raise DemonstrationError(
            f"{p} is not a regular file (a device or a pipe): give a demonstrations file"
        )
    demos = []
    for i, line in enumerate(_read_text(p, f"{SCHEMA} JSON Lines").split("\n"), start=1):
        if not line.strip():
            continue
        try:
            d = json.loads(line)
        except json.JSONDecodeError as exc:
            raise DemonstrationError(
                f"{p.name}:{i}: not JSON ({exc.msg}); expected one {SCHEMA} record per line"
            ) from None
        demos.append(demonstration_from_dict(d, where=f"{p.name}:{i}"))
    if not demos:
        raise DemonstrationError(f"{p}: no demonstrations in file")
    return demos


def rig_csv_columns() -> list[str]:
    """The CSV export's header, in order."""
    cols = ["trial", "subject", "task", "object", "t_s"]
    for f in FINGERS:
        cols += [f"{f}_{q}" for q in ("x", "y", "z", "yaw", "pitch", "roll", "force")]
    return cols


def read_rig_csv(path: str | Path) -> list[Demonstration]:
    """Read the rig's plain CSV export (columns :func:`rig_csv_columns`, one row per frame).

    Rows are grouped into trials by ``(trial, subject, task, object)`` in order of appearance. The CSV
    carries no labels.

    Raises:
        DemonstrationError: missing columns or non-numeric values, naming the row and column.
    """
    p = Path(path)
    if not p.exists():
        raise DemonstrationError(f"no such CSV file: {p}")
    if not p.is_file():
        raise DemonstrationError(f"{p} is not a regular file: give the rig's CSV export")
    cols = rig_csv_columns()
    groups: dict[tuple, list[list[float]]] = {}
    reader = csv.DictReader(io.StringIO(_read_text(p, "the rig's CSV export"), newline=""))
    absent = [c for c in cols if c not in (reader.fieldnames or [])]
    if absent:
        raise DemonstrationError(
            f"{p.name}: missing column(s) {', '.join(absent[:5])}; expected {', '.join(cols)}"
        )
    for row_no, row in enumerate(reader, start=2):
        key = (row["trial"], row["subject"], row["task"], row["object"])
        try:
            values = [float(row[c]) for c in cols[4:]]
        except (TypeError, ValueError):  # TypeError: a short row leaves its last cells None
            bad = next(c for c in cols[4:] if not _is_float(row[c]))
            raise DemonstrationError(
                f"{p.name}:{row_no}: column {bad!r} is not a number: {row[bad]!r}"
            ) from None
        groups.setdefault(key, []).append(values)
    demos = []
    for (trial, subject, task, obj), rows in groups.items():
        arr = np.asarray(rows)
        d = {
            "schema": SCHEMA,
            "task": task,
            "subject": subject,
            "trial": int(trial) if trial.isdigit() else -1,
            "object": ObjectRef.parse(obj).to_dict(),
            "frame": "object",
            "t_s": arr[:, 0],
            "fingertips": arr[:, 1:].reshape(-1, 5, 7)[:, :, :6],
            "force_n": arr[:, 1:].reshape(-1, 5, 7)[:, :, 6],
        }
        demos.append(demonstration_from_dict(d, where=f"{p.name} trial {trial} of {subject}"))
    if not demos:
        raise DemonstrationError(f"{p}: no rows")
    return demos


def write_rig_csv(path: str | Path, demos: Iterable[Demonstration]) -> int:
    """Write demonstrations as the rig's CSV export (labels are not part of it); returns rows written."""
    n = 0
    with open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(rig_csv_columns())
        for d in demos:
            per_frame = np.concatenate([d.fingertips, d.force_n[:, :, None]], axis=2).reshape(d.n_frames, 35)
            for t, row in zip(d.t_s, per_frame, strict=True):
                w.writerow(
                    [d.trial, d.subject, d.task, d.object.key, repr(float(t)), *map(repr, row.tolist())]
                )
                n += 1
    return n


def _is_float(s: str | None) -> bool:
    try:
        float(s)
    except (TypeError, ValueError):
        return False
    return True


# ---------------------------------------------------------------------------------------- contacts


@dataclass(frozen=True, eq=False)
class Contacts:
    """The contacts of one demonstration: one entry per (frame, finger) with force above threshold.

    Attributes:
        points: (K, 3) float64, contact positions (fingertip positions), metres, object frame.
        force_n: (K,) float64, tactile force, newtons.
        finger: (K,) int, finger index into :data:`FINGERS`.
        frame: (K,) int, frame index.
        grasp_frames: (F,) int, the frames in which at least one finger touches.
    """

    points: np.ndarray
    force_n: np.ndarray
    finger: np.ndarray
    frame: np.ndarray
    grasp_frames: np.ndarray

    def __len__(self) -> int:
        return int(len(self.points))


def extract_contacts(demo: Demonstration, *, force_threshold: float = FORCE_THRESHOLD_N) -> Contacts:
    """The frames where the tactile sensors are active give the contact points.

    Args:
        demo: the demonstration.
        force_threshold: newtons; a finger is in contact when its force exceeds it.
    """
    active = demo.force_n > force_threshold
    frame, finger = np.nonzero(active)
    return Contacts(
        points=demo.fingertips[frame, finger, :3].copy(),
        force_n=demo.force_n[frame, finger].copy(),
        finger=finger,
        frame=frame,
        grasp_frames=np.flatnonzero(active.any(axis=1)),
    )


@dataclass(frozen=True, eq=False)
class ContactCells:
    """Contacts overlaid on an occupancy grid: one row per touched cell.

    Attributes:
        cells: (M, 3) int, grid cell indices (i, j, k).
        counts: (M,) int, contacts in each cell.
        mean_force_n: (M,) float64, mean tactile force in each cell, newtons.
    """

    cells: np.ndarray
    counts: np.ndarray
    mean_force_n: np.ndarray


def contact_cells(cell_of, contacts: Contacts) -> ContactCells:
    """Count contacts and average their forces per grid cell.

    Args:
        cell_of: the grid's ``cell_index`` (a callable mapping (K, 3) metres to (K, 3) int cells), or
            a grid object that has one.
        contacts: from :func:`extract_contacts`.
    """
    fn = getattr(cell_of, "cell_index", cell_of)
    if len(contacts) == 0:
        return ContactCells(np.zeros((0, 3), int), np.zeros(0, int), np.zeros(0))
    idx = np.asarray(fn(contacts.points), dtype=np.int64).reshape(len(contacts), -1)
    cells, inverse, counts = np.unique(idx, axis=0, return_inverse=True, return_counts=True)
    force_sum = np.bincount(inverse.ravel(), weights=contacts.force_n, minlength=len(cells))
    return ContactCells(cells, counts, force_sum / counts)


def overlay_contacts(grid, contacts: Contacts) -> None:
    """Record contacts on an ``OccupancyGrid`` (its per-cell contact counts and force sums grow).

    Read them back with ``grid.contact_stats()``; :func:`contact_cells` gives the same per-cell
    figures for one demonstration without touching the grid.
    """
    if len(contacts):
        grid.add_contacts(contacts.points, contacts.force_n)


def assign_contacts(
    part_points: np.ndarray,
    part_labels: np.ndarray,
    contact_points: np.ndarray,
    *,
    max_distance: float = 0.03,
    surface_distances=None,
) -> np.ndarray:
    """Give each contact a part of the segmentation.

    Without ``surface_distances`` a contact takes the part of the nearest segmented point. With them
    (one callable per part mapping (K, 3) metres to (K,) signed distances to the part's model
    surface, e.g. ``surface_distance`` of its superquadric), a contact takes, among the parts that have a
    point within ``max_distance`` of it, the part whose surface it lies closest to: a part is its
    fitted primitive, so a contact on a handle goes to the handle even where the segmentation gave
    some handle points to the body (``benchmarks/bench_learning.py`` reports the learned tables
    both ways).

    Args:
        part_points: (N, 3) metres, the segmented cloud (``ObjectModel.points``).
        part_labels: (N,) int part index per point; negative labels (outliers) are ignored.
        contact_points: (K, 3) metres, object frame.
        max_distance: metres; contacts farther than this from every point get -1 (touching nothing seen).
        surface_distances: optional list of per-part distance callables, in part-index order.

    Returns:
        (K,) int part index per contact, -1 where none.
    """
    keep = np.asarray(part_labels) >= 0
    pts, labels = np.asarray(part_points)[keep], np.asarray(part_labels)[keep]
    cp = np.asarray(contact_points, dtype=float).reshape(-1, 3)
    if len(cp) == 0 or len(pts) == 0:
        return np.full(len(cp), -1, dtype=np.int64)
    dist, nearest = cKDTree(pts).query(cp)
    out = np.where(dist <= max_distance, labels[nearest], -1).astype(np.int64)
    if surface_distances is None:
        return out
    near = np.zeros((len(cp), len(surface_distances)), dtype=bool)
    for i in range(len(surface_distances)):
        own = pts[labels == i]
        if len(own):
            near[:, i] = cKDTree(own).query(cp)[0] <= max_distance
    surf = np.abs(np.column_stack([np.asarray(f(cp), dtype=float) for f in surface_distances]))
    best = np.argmin(np.where(near, surf, np.inf), axis=1)
    return np.where(out >= 0, best, -1).astype(np.int64)
