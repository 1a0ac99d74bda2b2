"""The demonstrator: protocol, part quotas, fingertip placement, force profile, and learning that
follows the protocol (the protocol-change test)."""

from __future__ import annotations

import copy
import json
from dataclasses import dataclass

import numpy as np
import pytest

from planner.errors import DemonstrationError, InputError
from planner.learning.demonstrations import GRASP_TYPES, TASKS, ObjectRef, extract_contacts
from planner.learning.inference import part_posterior
from planner.learning.knowledge import learn_knowledge
from planner.perception.model import ObjectModel, Part
from planner.perception.primitives import describe_parts
from sim.demonstrator import (
    DEFAULT_PROTOCOL,
    PartSurface,
    Protocol,
    demonstrate,
    fingertip_targets,
    generate_demonstrations,
    load_protocol,
    quota,
)
from sim.objects import CATEGORIES, make_object
from sim.sensors import laser


@pytest.fixture(scope="module")
def protocol_dict():
    return json.loads(DEFAULT_PROTOCOL.read_text())


@pytest.fixture(scope="module")
def mug():
    return make_object("mug", 0)


def test_default_protocol_covers_every_category_part_and_task():
    p = load_protocol()
    assert (p.subjects, p.trials_per_task, p.tracker_sigma_m) == (5, 10, 0.003)
    for cat in CATEGORIES:
        names = make_object(cat, 0).part_names
        assert cat in p.preferences, cat
        for task in TASKS:
            w = p.part_weights(cat, names, task)
            assert sum(w.values()) == pytest.approx(1.0)
            best = sorted(w.values())[-2:]
            assert len(names) == 1 or best[1] > best[0], f"{cat}/{task}: no single preferred part"
        for n in names:
            assert p.grasp_type(cat, n) in GRASP_TYPES
    assert p.preferred_part("mug", ("body", "handle"), "pour") == "handle"
    assert p.preferred_part("bottle", ("body", "neck", "cap"), "pour") == "body"
    assert p.preferred_part("hammer", ("handle", "head"), "lift") == "handle"
    assert p.preferred_part("pan", ("body", "handle"), "pour") == "handle"
    assert p.preferred_part("sponge", ("body",), "place") == "body"


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (lambda d: d.update(schema="geongrasp.protocol/2"), "schema"),
        (lambda d: d.update(subjects=0), "subjects"),
        (lambda d: d.update(tracker_sigma_m=3.0), "tracker_sigma_m"),
        (lambda d: d["grasp_type_of_part"].update(handle="pinch"), "grasp_type_of_part"),
        (lambda d: d["preferences"]["mug"].update(throw={"body": 1.0}), "unknown task"),
        (lambda d: d["preferences"]["mug"].update(pour={"body": -1.0}), "weights"),
        (lambda d: d["preferences"]["mug"].update(pour={}), "weights"),
        (lambda d: d["preferences"]["mug"].update(pour={"body": float("nan"), "handle": 1.0}), "weights"),
        (lambda d: d["preferences"]["mug"].update(pour={"body": True}), "weights"),
        (lambda d: d.update(force_n=3.0), "force_n"),
        (lambda d: d.update(force_n=["1", "2"]), "force_n"),
        (lambda d: d.update(tracker_sigma_m=True), "tracker_sigma_m"),
    ],
)
def test_protocol_errors(protocol_dict, edit, match):
    d = copy.deepcopy(protocol_dict)
    edit(d)
    with pytest.raises(DemonstrationError, match=match):
        Protocol.from_dict(d)


def test_protocol_file_errors(tmp_path):
    with pytest.raises(DemonstrationError, match="no such"):
        load_protocol(tmp_path / "none.json")
    (tmp_path / "p.json").write_text("{oops")
    with pytest.raises(DemonstrationError, match="not JSON"):
        load_protocol(tmp_path / "p.json")


def test_part_weights_drop_absent_parts_and_fall_back():
    p = load_protocol()
    w = p.part_weights("jug", ("body", "handle"), "place")  # spout weight dropped, rest renormalised
    assert w == pytest.approx({"body": 0.6 / 0.9, "handle": 0.3 / 0.9})
    assert p.part_weights("teapot", ("body", "lid"), "lift") == {"body": 1.0, "lid": 0.0}  # "*"
    assert p.part_weights("teapot", ("lid", "knob"), "lift") == {"lid": 0.5, "knob": 0.5}  # uniform


def test_quota_matches_weights():
    rng = np.random.default_rng(0)
    for w in ([0.8, 0.2], [0.6, 0.3, 0.1], [0.25, 0.25, 0.5], [1 / 3] * 3, [1.0, 0.0]):
        c = quota(np.array(w), 50, rng)
        assert c.sum() == 50
        assert np.all(np.abs(c - 50 * np.array(w)) < 1.0)


@pytest.mark.parametrize(("part", "grasp_type"), [("body", "side"), ("handle", "handle"), ("body", "top")])
def test_fingertips_are_on_the_chosen_part(mug, part, grasp_type):
    rng = np.random.default_rng(1)
    surfaces = PartSurface.of_object(mug, rng)
    index = mug.part_names.index(part)
    for trial in range(5):
        d = demonstrate(
            surfaces[part],
            grasp_type,
            "lift",
            ObjectRef.daily("mug", 0),
            subject="s1",
            trial=trial,
            rng=rng,
            tracker_sigma_m=0.0,
        )
        touching = d.force_n[-1] > 0.5
        tips = d.fingertips[-1, touching, :3]
        assert touching[:2].all() and touching.sum() >= (2 if grasp_type == "handle" else 5)
        np.testing.assert_array_equal(mug.part_labels(tips), index)
        spread = np.linalg.norm(tips[1:] - tips[0], axis=1)
        assert spread.min() > 0.005  # the thumb opposes the fingers, it does not sit on them


def test_short_handles_take_fewer_fingers():
    rng = np.random.default_rng(5)
    touching = {}
    for cat in ("cup", "pan"):
        obj = make_object(cat, 0)
        s = PartSurface.of_object(obj, rng)["handle"]
        touching[cat] = [fingertip_targets(s, "handle", rng)[2].sum() for _ in range(5)]
    assert max(touching["cup"]) < min(touching["pan"]) and min(touching["pan"]) == 5


def test_grasp_configurations_differ_by_type(mug):
    """Handle: fingers close together, far from the body's axis; top: fingertips at the rim height."""
    rng = np.random.default_rng(2)
    s = PartSurface.of_object(mug, rng)
    ref = ObjectRef.daily("mug", 0)
    h = demonstrate(s["handle"], "handle", "pour", ref, subject="s", trial=0, rng=rng, tracker_sigma_m=0.0)
    side = demonstrate(s["body"], "side", "pour", ref, subject="s", trial=0, rng=rng, tracker_sigma_m=0.0)
    top = demonstrate(s["body"], "top", "pour", ref, subject="s", trial=0, rng=rng, tracker_sigma_m=0.0)
    finger_spread = lambda d: np.ptp(d.fingertips[-1, 1:, :3], axis=0).max()  # noqa: E731
    assert finger_spread(h) < finger_spread(side)
    z_top = mug.parts[0].mesh.vertices[:, 2].max()
    np.testing.assert_allclose(top.fingertips[-1, :, 2], z_top, atol=0.01)


def test_force_profile_and_noise(mug):
    rng = np.random.default_rng(3)
    s = PartSurface.of_object(mug, rng)
    d = demonstrate(
        s["body"],
        "side",
        "lift",
        ObjectRef.daily("mug", 0),
        subject="s1",
        trial=0,
        rng=rng,
        n_approach=12,
        n_hold=18,
    )
    assert d.fingertips.shape == (30, 5, 6) and d.force_n.shape == (30, 5)
    assert np.all(d.force_n[:12] < 0.5) and np.all(d.force_n[14:] > 1.0)
    c = extract_contacts(d)
    assert c.grasp_frames.min() >= 12
    # Tracker noise: the held fingertips scatter by about sigma = 3 mm around their mean.
    held = d.fingertips[14:, :, :3]
    assert 0.0015 < np.std(held - held.mean(axis=0)) < 0.0045
    # The approach starts well away from the surface.
    assert np.linalg.norm(d.fingertips[0, :, :3] - d.fingertips[-1, :, :3], axis=1).min() > 0.03


def test_same_seed_same_demonstrations(mug):
    p = load_protocol()
    a = generate_demonstrations(p, [mug], rng=7, subjects=2, trials=3)
    b = generate_demonstrations(p, [mug], rng=7, subjects=2, trials=3)
    c = generate_demonstrations(p, [mug], rng=8, subjects=2, trials=3)
    assert len(a) == 2 * 3 * len(TASKS)
    assert all(
        np.array_equal(x.fingertips, y.fingertips) and x.part == y.part for x, y in zip(a, b, strict=True)
    )
    assert not np.array_equal(a[0].fingertips, c[0].fingertips)
    assert {d.subject for d in a} == {"s1", "s2"} and {d.trial for d in a} == {0, 1, 2}


def test_quota_sampling_gives_the_protocol_frequencies(mug):
    p = load_protocol()
    demos = generate_demonstrations(p, [mug], rng=0)
    for task, want in (("pour", 40), ("lift", 30), ("place", 15)):
        parts = [d.part for d in demos if d.task == task]
        assert len(parts) == 50 and parts.count("handle") == want
    iid = generate_demonstrations(p, [mug], rng=0, sampling="iid")
    assert len(iid) == 150
    with pytest.raises(DemonstrationError):
        generate_demonstrations(p, [mug], rng=0, sampling="bogus")
    for bad in ({"subjects": 0}, {"subjects": -2}, {"trials": 0}, {"trials": 2.5}):
        with pytest.raises(DemonstrationError, match="must be an integer >= 1"):
            generate_demonstrations(p, [mug], rng=0, **bad)


# ------------------------------------------------------------------------- learning follows protocol


@dataclass(frozen=True)
class _BoxFit:
    scale: np.ndarray

    def volume(self) -> float:
        return float(8 * np.prod(self.scale))


def _ground_truth_model(obj, rng) -> ObjectModel:
    """ObjectModel segmented by the ground-truth part labels: isolates learning from perception."""
    pc = laser(obj, 3000, rng=rng)
    idx = [np.flatnonzero(pc.labels == i) for i in range(len(obj.parts))]
    fits = [_BoxFit(np.ptp(pc.points[i], axis=0) / 2) for i in idx]
    prims = ["cylinder" if n == "body" else "bent_cylinder" for n in obj.part_names]
    descs = describe_parts(fits, prims, [pc.points[i] for i in idx])
    parts = [Part(i, pc.points[ix], ix, fits[i], prims[i], descs[i], 0.0) for i, ix in enumerate(idx)]
    return ObjectModel(parts, pc.labels, pc.points, None, "ground_truth")


def test_tables_and_map_parts_follow_the_protocol(mug, protocol_dict):
    rng = np.random.default_rng(4)
    model = _ground_truth_model(mug, rng)
    key = ObjectRef.daily("mug", 0).key
    handle = mug.part_names.index("handle")
    flipped = copy.deepcopy(protocol_dict)
    flipped["preferences"]["mug"] = {
        "pour": {"handle": 0.1, "body": 0.9},
        "lift": {"handle": 0.3, "body": 0.7},
        "place": {"handle": 0.75, "body": 0.25},
    }
    for d in (protocol_dict, flipped):
        protocol = Protocol.from_dict(d)
        demos = generate_demonstrations(protocol, [mug], rng=rng)
        kb = learn_knowledge(demos, {key: model})
        for task in TASKS:
            want = protocol.part_weights("mug", mug.part_names, task)
            learned = kb.p_part(key, task)
            assert abs(learned[handle] - want["handle"]) <= 0.05, (task, learned, want)
            post = part_posterior(model, task, kb)
            assert mug.part_names[post.map_part] == protocol.preferred_part("mug", mug.part_names, task)
        # Grasp types were classified from the fingertips, not copied: on the handle they are "handle".
        pg = kb.p_grasp_given_part(key, "pour")[handle]
        assert GRASP_TYPES[int(np.argmax(pg))] == "handle"


def test_command_line_glue_end_to_end(tmp_path):
    """demos -> learn (through perceive on a sensor cloud) -> posterior JSON, as the CLI calls them."""
    from benchmarks.learning_pipeline import generate_demos, learn, object_cloud, posterior_for

    demos = tmp_path / "demos.jsonl"
    assert generate_demos(None, "mug", 2, 3, 0, demos) == 2 * 3 * len(TASKS)
    kb_path = tmp_path / "kb.json"
    kb, models = learn(demos, kb_path, seed=0)
    assert kb_path.is_file() and list(models) == ["daily/mug/0"]
    assert sum(kb.objects[0].n_trials(t) for t in TASKS) > 0
    points, _ = object_cloud(ObjectRef.daily("mug", 0), seed=3)
    out = posterior_for(points, "pour", kb_path, seed=0)
    assert out["task"] == "pour" and 0 <= out["map_part"] < len(out["posterior"])
    assert sum(e["probability"] for e in out["posterior"]) == pytest.approx(1.0, abs=1e-5)
    assert {"part", "probability", "primitive"} <= set(out["posterior"][0])
    assert out["evidence"]["familiar"] and out["evidence"]["matches"][0]["object"] == "daily/mug/0"
    with pytest.raises(InputError, match="unknown object"):
        generate_demos(None, "teapot", 1, 1, 0, tmp_path / "x.jsonl")
    with pytest.raises(InputError, match="variant"):
        generate_demos(None, "mug/x", 1, 1, 0, tmp_path / "x.jsonl")
    with pytest.raises(InputError, match="unknown sensor"):
        object_cloud(ObjectRef.daily("mug", 0), seed=0, sensor="sonar")
    with pytest.raises(InputError, match="seed"):
        object_cloud(ObjectRef.daily("mug", 0), seed=-1)
