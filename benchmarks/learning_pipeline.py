"""Glue of the learning commands: demonstrations from a protocol, a knowledge base from demonstrations,
and the part posterior of a point cloud (what ``geongrasp demos``, ``learn`` and ``plan`` call).

Object references in demonstrations are resolved here (``planner`` cannot import ``sim``): a built-in
object is scanned with a simulated sensor (seeded from the run's seed and the object's name, so a run
is reproducible), a mesh file is loaded and scanned, a points file is read; the cloud goes through
``planner.perceive`` and the learner sees only the perceived parts.
"""

from __future__ import annotations

import warnings
import zlib
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from planner.errors import DemonstrationError, InputError, KnowledgeBaseError
from planner.learning.demonstrations import ObjectRef, read_demonstrations, read_rig_csv, write_demonstrations
from planner.learning.inference import part_posterior
from planner.learning.knowledge import KnowledgeBase, learn_knowledge
from planner.perception.model import ObjectModel
from planner.perception.points import as_points, read_points
from sim.demonstrator import DEFAULT_PROTOCOL, generate_demonstrations, load_protocol
from sim.objects import CATEGORIES, DailyObject, make_object, object_set, parse_object_name

__all__ = [
    "LEARN_SENSOR",
    "LEARN_POINTS",
    "resolve_objects",
    "object_cloud",
    "perceive_ref",
    "generate_demos",
    "learn",
    "posterior_for",
]

#: Sensor used to see demonstrated objects when learning, and its point count.
LEARN_SENSOR = "laser"
LEARN_POINTS = 3000


def resolve_objects(objects: str | Sequence, variants: Sequence[int] = (0,)) -> list[DailyObject]:
    """Objects from a set name (``"daily"``), object names (``"mug"``: each of ``variants``; ``"mug_v2"``
    or ``"mug/2"``: that variant) or DailyObjects.

    Raises:
        InputError: an unknown set or category.
    """
    if isinstance(objects, str):
        if objects == "daily":
            return object_set("daily", variants=list(variants))
        objects = [s for s in objects.split(",") if s]
    out = []
    for o in objects:
        if isinstance(o, DailyObject):
            out.append(o)
            continue
        cat, var = parse_object_name(o)
        named = "/" in str(o) or str(o).strip() != cat  # a variant was named: that one only
        out.extend(make_object(cat, v) for v in ([var] if named else variants))
    return out


def _seed_for(seed: int, key: str) -> np.random.Generator:
    """A generator seeded by the run's seed and a name (CRC-32), so that each object has its own stream.

    Raises:
        InputError: ``seed`` is not an integer >= 0.
    """
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise InputError(f"seed must be an integer >= 0; got {seed!r}")
    return np.random.default_rng([int(seed), zlib.crc32(key.encode())])


def object_cloud(ref: ObjectRef, *, seed: int, sensor: str = LEARN_SENSOR, n_points: int = LEARN_POINTS):
    """A point cloud of a referenced object: (N, 3) points, metres, and (N,) part labels or None."""
    from sim.sensors import SENSORS

    if sensor not in SENSORS:
        raise InputError(f"unknown sensor {sensor!r}; accepted: {', '.join(SENSORS)}")
    rng = _seed_for(seed, ref.key)
    if ref.kind == "daily":
        if ref.category not in CATEGORIES:
            raise DemonstrationError(f"object {ref.key}: unknown category; built-in: {', '.join(CATEGORIES)}")
        pc = SENSORS[sensor](make_object(ref.category, ref.variant), n_points, rng=rng)
        return pc.points, pc.labels
    if ref.kind == "mesh":
        from sim.meshes import load_mesh

        pc = SENSORS[sensor](load_mesh(ref.path), n_points, rng=rng)
        return pc.points, None
    return as_points(read_points(ref.path)), None


def perceive_ref(ref: ObjectRef, *, seed: int, sensor: str = LEARN_SENSOR) -> ObjectModel:
    """``perceive`` on a sensor cloud of the referenced object (seeded by ``seed`` and the object)."""
    from planner.perception.perceive import perceive

    points, _ = object_cloud(ref, seed=seed, sensor=sensor)
    return perceive(points, rng=_seed_for(seed, "perceive:" + ref.key))


def generate_demos(
    protocol_path: str | Path | None,
    objects: str | Sequence,
    subjects: int | None,
    trials: int | None,
    seed: int,
    out_path: str | Path,
    *,
    variants: Sequence[int] = (0,),
    sampling: str = "quota",
) -> int:
    """Write demonstrations of ``objects`` under a protocol (default protocol if None); returns the count."""
    protocol = load_protocol(protocol_path or DEFAULT_PROTOCOL)
    demos = generate_demonstrations(
        protocol,
        resolve_objects(objects, variants),
        rng=seed,
        subjects=subjects,
        trials=trials,
        sampling=sampling,
    )
    return write_demonstrations(out_path, demos)


def learn(
    demos_path: str | Path,
    out_kb_path: str | Path | None,
    *,
    seed: int = 0,
    alpha: float = 1.0,
    sensor: str = LEARN_SENSOR,
    progress=None,
    thresholds: str | Path | None = None,
):
    """Learn a knowledge base from a demonstrations file (``geongrasp.demo/1`` JSON Lines, or the rig's
    CSV export: ``.csv``) and write it (if ``out_kb_path``); ``progress(message)``, when given, hears
    of each object perceived.

    Grasp-type thresholds (§4.1) are learned from the demonstrations that carry a grasp-type label.
    Where none does (a rig's recordings, nobody told which grasp each was), or where ``thresholds``
    names a knowledge base, the thresholds of that knowledge base (default the shipped one,
    ``benchmarks.cli.DEFAULT_KB``) classify every demonstration instead, with a warning when it was
    not asked for.

    Returns:
        (KnowledgeBase, {object key: ObjectModel}) — the models are what the learner perceived.

    Raises:
        KnowledgeBaseError: the thresholds' knowledge base holds no grasp-type classifier.
    """
    demos = (
        read_rig_csv(demos_path)
        if Path(demos_path).suffix.lower() == ".csv"
        else read_demonstrations(demos_path)
    )
    classifier = None
    if thresholds is not None or all(d.grasp_type is None for d in demos):
        from benchmarks.cli import DEFAULT_KB

        source = DEFAULT_KB if thresholds is None else Path(thresholds)
        classifier = KnowledgeBase.load(source).classifier
        if classifier is None:
            raise KnowledgeBaseError(
                f"{source} holds no grasp-type thresholds to classify demonstrations with"
            )
        if thresholds is None:
            warnings.warn(
                f"no demonstration carries a grasp-type label: grasp types classified with the "
                f"thresholds of {source}, fitted over other objects (--thresholds KB to choose them; "
                "label a few demonstrations of each object for thresholds of its own)",
                stacklevel=2,
            )
    keys = list(dict.fromkeys(d.object for d in demos))
    if progress:
        progress(f"read {len(demos)} demonstrations of {len(keys)} object(s); perceiving them")
    models = {}
    for i, ref in enumerate(keys):
        models[ref.key] = perceive_ref(ref, seed=seed, sensor=sensor)
        if progress:
            progress(f"  [{i + 1}/{len(keys)}] {ref.key}: {models[ref.key].k} part(s)")
    if progress:
        progress("learning the tables")
    kb = learn_knowledge(demos, models, alpha=alpha, classifier=classifier)
    if out_kb_path is not None:
        kb.save(out_kb_path)
    return kb, models


def posterior_for(
    points, task: str, kb: KnowledgeBase | str | Path, *, seed: int = 0, model: ObjectModel | None = None
) -> dict:
    """Part posterior of a point cloud for a task, as DESIGN's plan JSON (``task``, ``posterior``,
    ``map_part``) plus ``grasp_types`` and ``evidence``; ``perceive`` runs unless ``model`` is given."""
    from planner.perception.perceive import perceive

    if not isinstance(kb, KnowledgeBase):
        kb = KnowledgeBase.load(kb)
    if model is None:
        model = perceive(as_points(points), rng=seed)
    out = part_posterior(model, task, kb).to_dict()
    for entry in out["posterior"]:
        entry["n_points"] = int(len(model.parts[entry["part"]].points))
    return out
