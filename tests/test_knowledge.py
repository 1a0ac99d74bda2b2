"""Occurrence tables (§4.2): smoothing, learning from demonstrations, JSON save/load."""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np
import pytest

from planner.errors import KnowledgeBaseError
from planner.learning.demonstrations import GRASP_TYPES, TASKS, Demonstration, ObjectRef
from planner.learning.knowledge import KB_SCHEMA, KnowledgeBase, KnownObject, learn_knowledge, observe
from planner.perception.model import ObjectModel, Part, PartDescriptor
from planner.perception.primitives import describe_parts


@dataclass(frozen=True)
class _BoxFit:
    """Stand-in for a fitted superquadric: half extents and box volume."""

    scale: np.ndarray

    def volume(self) -> float:
        return float(8 * np.prod(self.scale))


def labelled_model(points: np.ndarray, labels: np.ndarray, primitives: list[str]) -> ObjectModel:
    """An ObjectModel whose segmentation is given (hand-made fixture)."""
    idx = [np.flatnonzero(labels == i) for i in range(len(primitives))]
    fits = [_BoxFit(np.ptp(points[i], axis=0) / 2 + 1e-4) for i in idx]
    descs = describe_parts(fits, primitives, [points[i] for i in idx])
    parts = [Part(i, points[ix], ix, fits[i], primitives[i], descs[i], 0.0) for i, ix in enumerate(idx)]
    return ObjectModel(parts, labels, points, None, "given")


def mug_like(rng, n=600) -> ObjectModel:
    """Body: points on a cylinder r = 4 cm, h = 10 cm; handle: an arc beside it at x = 6.5 cm."""
    t = rng.uniform(0, 2 * np.pi, n)
    body = np.column_stack([0.04 * np.cos(t), 0.04 * np.sin(t), rng.uniform(0, 0.1, n)])
    a = rng.uniform(-np.pi / 2, np.pi / 2, n // 4)
    handle = np.column_stack(
        [0.04 + 0.025 * np.cos(a), rng.normal(0, 0.003, len(a)), 0.05 + 0.03 * np.sin(a)]
    )
    pts = np.vstack([body, handle])
    labels = np.r_[np.zeros(n, int), np.ones(len(a), int)]
    return labelled_model(pts, labels, ["cylinder", "bent_cylinder"])


def grasp_on(model: ObjectModel, part: int, task: str, rng, grasp_type: str, trial: int = 0) -> Demonstration:
    """Five fingertips on surface points of one part (held for 5 frames after 3 approach frames)."""
    pts = model.parts[part].points
    tips_xyz = pts[rng.choice(len(pts), 5, replace=False)]
    tips = np.zeros((8, 5, 6))
    tips[:, :, :3] = tips_xyz
    tips[:3, :, 2] += 0.1
    force = np.zeros((8, 5))
    force[3:] = rng.uniform(1, 3, (5, 5))
    return Demonstration(
        task, ObjectRef.daily("mug", 0), "s1", trial, np.arange(8) / 30, tips, force, grasp_type, None
    )


def test_laplace_and_dirichlet_smoothing():
    counts = np.zeros((len(TASKS), 2, len(GRASP_TYPES)), int)
    counts[TASKS.index("pour"), 1, GRASP_TYPES.index("handle")] = 8
    counts[TASKS.index("pour"), 0, GRASP_TYPES.index("side")] = 2
    descs = tuple(PartDescriptor("cylinder", np.ones(3), 0.5, 0.0, 0.5) for _ in range(2))
    o = KnownObject("daily/mug/0", descs, counts)
    np.testing.assert_allclose(KnowledgeBase((o,), alpha=1.0).p_part(o, "pour"), [3 / 12, 9 / 12])
    np.testing.assert_allclose(KnowledgeBase((o,), alpha=0.0).p_part(o, "pour"), [0.2, 0.8])
    np.testing.assert_allclose(
        KnowledgeBase((o,), alpha=0.5).p_part("daily/mug/0", "pour"), [2.5 / 11, 8.5 / 11]
    )
    # No trials for a task: uniform.
    np.testing.assert_allclose(KnowledgeBase((o,), alpha=0.0).p_part(o, "lift"), [0.5, 0.5])
    kb = KnowledgeBase((o,), alpha=1.0)
    g = dict(zip(GRASP_TYPES, kb.p_grasp(o, "pour"), strict=True))
    assert (
        g["handle"] == pytest.approx(9 / 13)
        and g["side"] == pytest.approx(3 / 13)
        and g["top"] == pytest.approx(1 / 13)
    )
    pg = kb.p_grasp_given_part(o, "pour")
    np.testing.assert_allclose(pg.sum(axis=1), 1.0)
    assert pg[1, GRASP_TYPES.index("handle")] == pytest.approx(9 / 11)
    with pytest.raises(KnowledgeBaseError):
        KnowledgeBase((o,), alpha=-1.0)
    with pytest.raises(KnowledgeBaseError, match="unknown task"):
        kb.p_part(o, "throw")
    with pytest.raises(KnowledgeBaseError, match="not in the knowledge base"):
        kb.p_part("daily/cup/0", "pour")


def test_observe_assigns_the_touched_part():
    rng = np.random.default_rng(0)
    model = mug_like(rng)
    for part in (0, 1):
        o = observe(grasp_on(model, part, "pour", rng, "side"), model)
        assert o.part == part and o.n_contacts == 25


def _mug_demos(model, rng, n_handle, n_body, task="pour"):
    demos = [grasp_on(model, 1, task, rng, "handle", i) for i in range(n_handle)]
    return demos + [grasp_on(model, 0, task, rng, "side", n_handle + i) for i in range(n_body)]


def test_learn_counts_follow_the_demonstrations():
    rng = np.random.default_rng(1)
    model = mug_like(rng)
    kb = learn_knowledge(
        _mug_demos(model, rng, 8, 2) + _mug_demos(model, rng, 1, 9, "place"),
        {"daily/mug/0": model},
        alpha=0.0,
    )
    o = kb["daily/mug/0"]
    assert o.primitive_combination == ("bent_cylinder", "cylinder")
    np.testing.assert_allclose(kb.p_part(o, "pour"), [0.2, 0.8])
    np.testing.assert_allclose(kb.p_part(o, "place"), [0.9, 0.1])
    assert o.n_trials("lift") == 0
    assert kb.classifier is not None and set(kb.classifier.classes) == {"handle", "side"}
    assert set(kb.by_combination()) == {("bent_cylinder", "cylinder")}


def test_learn_needs_models_and_labels():
    rng = np.random.default_rng(2)
    model = mug_like(rng)
    demos = _mug_demos(model, rng, 2, 2)
    with pytest.raises(KnowledgeBaseError, match="no object model"):
        learn_knowledge(demos, {})
    unlabelled = [
        Demonstration(d.task, d.object, d.subject, d.trial, d.t_s, d.fingertips, d.force_n) for d in demos
    ]
    with pytest.raises(KnowledgeBaseError, match="grasp-type label"):
        learn_knowledge(unlabelled, {"daily/mug/0": model})


def test_save_load_round_trip(tmp_path):
    rng = np.random.default_rng(3)
    model = mug_like(rng)
    kb = learn_knowledge(_mug_demos(model, rng, 6, 4), {"daily/mug/0": model})
    path = tmp_path / "kb.json"
    kb.save(path)
    back = KnowledgeBase.load(path)
    assert back.alpha == kb.alpha and [o.name for o in back.objects] == ["daily/mug/0"]
    np.testing.assert_array_equal(back.objects[0].counts, kb.objects[0].counts)
    np.testing.assert_allclose(back.p_part("daily/mug/0", "pour"), kb.p_part("daily/mug/0", "pour"))
    np.testing.assert_array_equal(back.classifier.mean, kb.classifier.mean)
    d = json.loads(path.read_text())
    assert d["schema"] == KB_SCHEMA and d["by_combination"] == {"bent_cylinder+cylinder": ["daily/mug/0"]}
    assert len(d["parts"]) == 2 and set(d["parts"][0]["p_part_given_task"]) == set(TASKS)


@pytest.mark.parametrize(
    ("content", "match"),
    [
        ("{not json", "not a JSON"),
        ('{"type": "FeatureCollection"}', "not a geongrasp knowledge base"),
        ('{"schema": "geongrasp.kb/9"}', "not supported"),
        ("[1, 2]", "not a geongrasp knowledge base"),
    ],
)
def test_corrupt_or_foreign_files(tmp_path, content, match):
    path = tmp_path / "kb.json"
    path.write_text(content)
    with pytest.raises(KnowledgeBaseError, match=match):
        KnowledgeBase.load(path)


def test_bad_counts_and_missing_fields(tmp_path):
    rng = np.random.default_rng(4)
    model = mug_like(rng)
    d = learn_knowledge(_mug_demos(model, rng, 3, 3), {"daily/mug/0": model}).to_dict()
    d["objects"][0]["counts"] = [[1, 2]]
    with pytest.raises(KnowledgeBaseError, match="counts must be"):
        KnowledgeBase.from_dict(d)
    del d["objects"][0]["counts"]
    with pytest.raises(KnowledgeBaseError, match="corrupt"):
        KnowledgeBase.from_dict(d)
    with pytest.raises(KnowledgeBaseError, match="no such"):
        KnowledgeBase.load(tmp_path / "nope.json")


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (lambda d: d.update(alpha=float("nan")), "alpha"),
        (lambda d: d["objects"][0]["counts"][0][0].__setitem__(0, float("nan")), "counts must be"),
        (lambda d: d["objects"][0]["counts"][0][0].__setitem__(0, 1.5), "counts must be"),
        (lambda d: d["objects"][0]["counts"][0][0].__setitem__(0, float("inf")), "counts must be"),
        (lambda d: d["objects"][0]["parts"][0].update(size=[0.05]), r"parts\[0\]\.size"),
        (lambda d: d["objects"][0]["parts"][1].update(size=[0.05, 0.0, 0.01]), r"parts\[1\]\.size"),
        (lambda d: d["objects"][0]["parts"][0].update(radial=float("nan")), "finite"),
        (lambda d: d["grasp_classifier"].update(std=[[0.0, 1.0]] * len(d["grasp_classifier"]["std"])), "std"),
        (lambda d: d["grasp_classifier"].update(k=-1.0), "k must be"),
    ],
)
def test_values_that_would_give_garbage_are_refused(edit, match):
    """A file that parses but holds NaN, fractional counts or broken descriptors is a clear error."""
    rng = np.random.default_rng(5)
    model = mug_like(rng)
    d = learn_knowledge(_mug_demos(model, rng, 3, 3), {"daily/mug/0": model}).to_dict()
    KnowledgeBase.from_dict(json.loads(json.dumps(d)))  # the untouched document loads
    edit(d)
    with pytest.raises(KnowledgeBaseError, match=match):
        KnowledgeBase.from_dict(d)
