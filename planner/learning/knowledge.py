"""What demonstrations teach (§4.2): occurrence tables P(G | T) and P(C | T) per object.

For every demonstrated object the knowledge base keeps the segmentation's parts (their primitive
classes and :class:`~planner.perception.model.PartDescriptor`) and a count table ``counts[t, c, g]``:
the number of trials of task ``t`` whose contacts fell mostly on part ``c`` with grasp type ``g``
(one vote per trial, the part with the largest total tactile force). Probabilities are smoothed with
a symmetric Dirichlet prior of strength ``alpha`` (``alpha = 1`` is Laplace's rule)::

    P(C = c | T = t) = (n[t, c] + alpha) / (n[t] + alpha * n_parts)
    P(G = g | T = t) = (n[t, g] + alpha) / (n[t] + alpha * n_grasp_types)

Objects are indexed by their primitive combination (as in §4.2) and every part is also listed with
its descriptor, so that parts of different objects can be compared (see ``planner.learning.inference``).
The JSON file has schema ``geongrasp.kb/1``.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from planner.errors import KnowledgeBaseError
from planner.learning.demonstrations import (
    FORCE_THRESHOLD_N,
    GRASP_TYPES,
    TASKS,
    Demonstration,
    assign_contacts,
    extract_contacts,
    overlay_contacts,
)
from planner.learning.grasp_types import GraspTypeClassifier, grasp_features
from planner.perception.model import ObjectModel, PartDescriptor
from planner.perception.superquadric import Superquadric, surface_distance

__all__ = ["KB_SCHEMA", "KnownObject", "KnowledgeBase", "Observation", "observe", "learn_knowledge"]

KB_SCHEMA = "geongrasp.kb/1"


@dataclass(frozen=True, eq=False)
class KnownObject:
    """One demonstrated object and its occurrence counts.

    Attributes:
        name: the object's reference key (e.g. ``daily/mug/0``).
        descriptors: one :class:`PartDescriptor` per segmented part, in part-index order.
        counts: (len(TASKS), n_parts, len(GRASP_TYPES)) int, trials per task, part and grasp type.
        classifier: grasp-type thresholds learned on this object's labelled demonstrations (D_c is
            measured from this object's centroid, so §4.1's thresholds are per object), or None.
    """

    name: str
    descriptors: tuple[PartDescriptor, ...]
    counts: np.ndarray
    classifier: GraspTypeClassifier | None = None

    @property
    def n_parts(self) -> int:
        return len(self.descriptors)

    @property
    def primitive_combination(self) -> tuple[str, ...]:
        return tuple(sorted(d.primitive for d in self.descriptors))

    def n_trials(self, task: str) -> int:
        return int(self.counts[_task_index(task)].sum())


def _task_index(task: str) -> int:
    if task not in TASKS:
        raise KnowledgeBaseError(f"unknown task {task!r}; tasks are {', '.join(TASKS)}")
    return TASKS.index(task)


@dataclass(frozen=True, eq=False)
class KnowledgeBase:
    """The learned tables.

    Attributes:
        objects: the demonstrated objects.
        alpha: Dirichlet smoothing strength (pseudo-count per cell), >= 0.
        classifier: a grasp-type classifier over all objects' labelled demonstrations (used for
            objects without one of their own), or None.
    """

    objects: tuple[KnownObject, ...]
    alpha: float = 1.0
    classifier: GraspTypeClassifier | None = None
    _by_name: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self):
        if not (np.isfinite(self.alpha) and self.alpha >= 0):
            raise KnowledgeBaseError(f"alpha must be a finite number >= 0; got {self.alpha}")
        self._by_name.update({o.name: o for o in self.objects})

    def __getitem__(self, name: str) -> KnownObject:
        try:
            return self._by_name[name]
        except KeyError:
            raise KnowledgeBaseError(f"object {name!r} is not in the knowledge base") from None

    def p_part(self, obj: KnownObject | str, task: str) -> np.ndarray:
        """(n_parts,) smoothed P(C | T) over the object's parts."""
        o = self[obj] if isinstance(obj, str) else obj
        n = o.counts[_task_index(task)].sum(axis=1).astype(float)
        return _smoothed(n, self.alpha)

    def p_grasp(self, obj: KnownObject | str, task: str) -> np.ndarray:
        """(len(GRASP_TYPES),) smoothed P(G | T)."""
        o = self[obj] if isinstance(obj, str) else obj
        n = o.counts[_task_index(task)].sum(axis=0).astype(float)
        return _smoothed(n, self.alpha)

    def p_grasp_given_part(self, obj: KnownObject | str, task: str) -> np.ndarray:
        """(n_parts, len(GRASP_TYPES)) smoothed P(G | C, T), rows sum to 1."""
        o = self[obj] if isinstance(obj, str) else obj
        n = o.counts[_task_index(task)].astype(float)
        return np.stack([_smoothed(row, self.alpha) for row in n]) if len(n) else n

    def by_combination(self) -> dict[tuple[str, ...], list[KnownObject]]:
        """Objects grouped by primitive combination (the §4.2 index)."""
        out: dict[tuple[str, ...], list[KnownObject]] = {}
        for o in self.objects:
            out.setdefault(o.primitive_combination, []).append(o)
        return out

    # ------------------------------------------------------------------------------------- files

    def to_dict(self) -> dict:
        return {
            "schema": KB_SCHEMA,
            "alpha": self.alpha,
            "tasks": list(TASKS),
            "grasp_types": list(GRASP_TYPES),
            "grasp_classifier": self.classifier.to_dict() if self.classifier else None,
            "objects": [
                {
                    "name": o.name,
                    "primitive_combination": list(o.primitive_combination),
                    "parts": [d.to_dict() for d in o.descriptors],
                    "counts": o.counts.astype(int).tolist(),
                    "grasp_classifier": o.classifier.to_dict() if o.classifier else None,
                }
                for o in self.objects
            ],
            # Derived views, written for readers of the file; recomputed on load.
            "by_combination": {"+".join(k): [o.name for o in v] for k, v in self.by_combination().items()},
            "parts": [
                {
                    "object": o.name,
                    "part": i,
                    "descriptor": d.to_dict(),
                    "p_part_given_task": {t: round(float(self.p_part(o, t)[i]), 6) for t in TASKS},
                }
                for o in self.objects
                for i, d in enumerate(o.descriptors)
            ],
        }

    @classmethod
    def from_dict(cls, d) -> KnowledgeBase:
        """Raises: KnowledgeBaseError for a foreign, corrupt or unsupported-version document."""
        if not isinstance(d, dict) or "schema" not in d:
            raise KnowledgeBaseError("not a geongrasp knowledge base (no 'schema' field)")
        if d["schema"] != KB_SCHEMA:
            raise KnowledgeBaseError(
                f"knowledge base schema {d['schema']!r} is not supported; expected {KB_SCHEMA!r}"
            )
        if list(d.get("tasks", [])) != list(TASKS) or list(d.get("grasp_types", [])) != list(GRASP_TYPES):
            raise KnowledgeBaseError(
                f"knowledge base tasks/grasp_types must be {list(TASKS)} / {list(GRASP_TYPES)}"
            )
        objects = []
        try:
            for i, od in enumerate(d["objects"]):
                descs = tuple(_descriptor(p, f"objects[{i}].parts[{j}]") for j, p in enumerate(od["parts"]))
                counts = np.asarray(od["counts"], dtype=float)
                shape = (len(TASKS), len(descs), len(GRASP_TYPES))
                whole = np.isfinite(counts) & (counts >= 0) & (counts == np.round(counts))
                if counts.shape != shape or not whole.all():
                    raise KnowledgeBaseError(
                        f"objects[{i}].counts must be non-negative integers with shape {shape}; "
                        f"got shape {counts.shape}"
                    )
                oc = od.get("grasp_classifier")
                own = GraspTypeClassifier.from_dict(oc) if oc else None
                objects.append(KnownObject(str(od["name"]), descs, counts.astype(np.int64), own))
            clf = d.get("grasp_classifier")
            return cls(tuple(objects), float(d["alpha"]), GraspTypeClassifier.from_dict(clf) if clf else None)
        except KnowledgeBaseError:
            raise
        except (KeyError, TypeError, ValueError) as exc:
            raise KnowledgeBaseError(f"corrupt knowledge base: {type(exc).__name__}: {exc}") from None

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=1), encoding="utf-8")

    @classmethod
    def load(cls, path: str | Path) -> KnowledgeBase:
        """Raises: KnowledgeBaseError if the file is missing, not JSON, foreign or corrupt."""
        p = Path(path)
        if not p.is_file():
            raise KnowledgeBaseError(f"no such knowledge base file: {p}")
        try:
            d = json.loads(p.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise KnowledgeBaseError(f"{p}: not a JSON knowledge base ({exc})") from None
        return cls.from_dict(d)


def _descriptor(d, where: str) -> PartDescriptor:
    """A part descriptor read from the file, checked: (3,) positive sizes and finite fractions."""
    desc = PartDescriptor.from_dict(d)
    values = np.array([desc.height, desc.radial, desc.volume_fraction])
    if desc.size.shape != (3,) or not (np.all(np.isfinite(desc.size)) and np.all(desc.size > 0)):
        raise KnowledgeBaseError(f"{where}.size must be 3 positive semi-axes in metres; got {desc.size}")
    if not np.all(np.isfinite(values)):
        raise KnowledgeBaseError(f"{where}: height, radial and volume_fraction must be finite")
    return desc


def _smoothed(n: np.ndarray, alpha: float) -> np.ndarray:
    total = n.sum() + alpha * len(n)
    if total <= 0:
        return np.full(len(n), 1.0 / max(len(n), 1))
    return (n + alpha) / total


# ----------------------------------------------------------------------------------------- learning


@dataclass(frozen=True, eq=False)
class Observation:
    """What one demonstration shows about its object.

    Attributes:
        part: index of the part with the largest total contact force, -1 if none.
        features: (2,) (D_f, D_c) of §4.1, see :func:`planner.learning.grasp_types.grasp_features`.
        n_contacts: contacts found (frames x fingers above threshold).
    """

    part: int
    features: np.ndarray
    n_contacts: int


def observe(
    demo: Demonstration,
    model: ObjectModel,
    *,
    force_threshold: float = FORCE_THRESHOLD_N,
    max_distance: float = 0.03,
    normalised: bool = True,
    overlay: bool = False,
    by_surface: bool = True,
) -> Observation:
    """Contacts of one demonstration assigned to the model's parts, and its grasp-type features.

    Args:
        demo: the demonstration (object frame = the frame of ``model.points``).
        model: the perceived object.
        force_threshold: newtons, tactile activation threshold.
        max_distance: metres; contacts farther from every segmented point belong to no part.
        normalised: divide (D_f, D_c) by the object's mean squared radius.
        overlay: also record the contacts on ``model.grid`` (counts and forces per cell).
        by_surface: assign contacts by their true (Euclidean) distances to the parts' superquadric
            surfaces (see :func:`~planner.learning.demonstrations.assign_contacts`; the default) rather
            than to the part of the nearest segmented point. A handle's contacts lie around it, and on
            its inner side nearer to points of the body than to points of the handle's thin segment;
            the handle's superquadric claims them. Measured by ``benchmarks/bench_learning.py``
            (seeds 0-2, perceived segments): the learned tables off the protocol by at most 0.300 /
            0.100 / 0.315 against 0.319 / 0.254 / 0.450 by nearest point (the cup's pour, seed 0:
            0.008 against 0.200); the MAP part the protocol's on 1.000 / 1.000 / 0.926 of the known
            objects x tasks against 0.889 / 0.926 / 0.926; the unknown objects' region 0.958 / 0.944
            / 0.917 against 0.944 / 0.944 / 0.917. (An earlier perception measured it the other way.)
    """
    contacts = extract_contacts(demo, force_threshold=force_threshold)
    if overlay and model.grid is not None:
        overlay_contacts(model.grid, contacts)
    surfaces = [_surface_distance_of(p.superquadric) for p in model.parts]
    part_of = assign_contacts(
        model.points,
        model.labels,
        contacts.points,
        max_distance=max_distance,
        surface_distances=surfaces if by_surface and all(surfaces) else None,
    )
    ok = part_of >= 0
    force = np.bincount(part_of[ok], weights=contacts.force_n[ok], minlength=model.k)
    part = int(np.argmax(force)) if ok.any() else -1
    centroid = model.points.mean(axis=0)
    scale = float(np.mean(np.sum((model.points - centroid) ** 2, axis=1))) if normalised else None
    return Observation(part, grasp_features(demo, contacts, centroid, scale_m2=scale), len(contacts))


#: Refinement steps of a contact's distance to a part's surface (contacts lie near it: a few suffice).
_CONTACT_DISTANCE_ITERATIONS = 4


def _surface_distance_of(sq):
    """(K, 3) metres -> (K,) distances to the surface of ``sq``, or None if it is not a superquadric."""
    if not isinstance(sq, Superquadric):
        return None
    return lambda x: surface_distance(x, sq, resolution=None, iterations=_CONTACT_DISTANCE_ITERATIONS)


def learn_knowledge(
    demos: Sequence[Demonstration],
    models: Mapping[str, ObjectModel],
    *,
    alpha: float = 1.0,
    k: float = 2.0,
    classifier: GraspTypeClassifier | None = None,
    normalised: bool = True,
    overlay: bool = True,
    by_surface: bool = True,
) -> KnowledgeBase:
    """Build the knowledge base from demonstrations and the perceived model of each object.

    Grasp-type thresholds (§4.1) are fitted on the demonstrations that carry a grasp-type label, as
    the paper does: one classifier per object (its D_c is measured from its own centroid) and one over
    all objects; then every demonstration's grasp type is *classified* with its object's classifier
    (or the global one when its object has no labelled demonstration) — labels are not copied into
    the tables. Part labels are never read.

    Args:
        demos: the demonstrations.
        models: ``ObjectModel`` per object key (``Demonstration.object.key``).
        alpha: Dirichlet smoothing strength.
        k: threshold half-width in standard deviations (eq. 5).
        classifier: a ready global classifier; if given, it classifies every demonstration and no
            per-object classifier is fitted.
        normalised: divide D_f, D_c by the object's mean squared radius.
        overlay: record every demonstration's contacts on its model's ``grid`` (a side effect on
            ``models``: learning twice from the same models counts the contacts twice).
        by_surface: assign contacts to parts by their superquadric surfaces (see :func:`observe`).

    Raises:
        KnowledgeBaseError: a demonstration's object has no model, or no labelled demonstrations to
            learn grasp types from.
    """
    missing = sorted({d.object.key for d in demos} - set(models))
    if missing:
        raise KnowledgeBaseError(f"no object model for {', '.join(missing[:3])}")
    obs = [
        observe(d, models[d.object.key], normalised=normalised, overlay=overlay, by_surface=by_surface)
        for d in demos
    ]
    feats = np.array([o.features for o in obs])
    keys = np.array([d.object.key for d in demos])
    labels = np.array([d.grasp_type for d in demos], dtype=object)
    labelled = labels != None  # noqa: E711 (element-wise)
    own: dict[str, GraspTypeClassifier | None] = dict.fromkeys(dict.fromkeys(keys.tolist()))
    if classifier is None:
        if not labelled.any():
            raise KnowledgeBaseError("no demonstration carries a grasp-type label to learn thresholds from")
        classifier = GraspTypeClassifier.fit(feats[labelled], labels[labelled], k=k, normalised=normalised)
        for key in own:
            m = labelled & (keys == key)
            own[key] = (
                GraspTypeClassifier.fit(feats[m], labels[m], k=k, normalised=normalised) if m.any() else None
            )
    types = np.empty(len(demos), dtype=object)
    for key, clf in own.items():
        m = keys == key
        types[m] = (clf or classifier).classify(feats[m])
    counts = {key: np.zeros((len(TASKS), models[key].k, len(GRASP_TYPES)), dtype=np.int64) for key in own}
    for d, o, g in zip(demos, obs, types, strict=True):
        if o.part >= 0:
            counts[d.object.key][TASKS.index(d.task), o.part, GRASP_TYPES.index(g)] += 1
    objects = tuple(
        KnownObject(key, tuple(p.descriptor for p in models[key].parts), counts[key], own[key]) for key in own
    )
    return KnowledgeBase(objects, alpha, classifier)
