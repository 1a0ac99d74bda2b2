"""Eq. 7 posterior, MAP part, grasp types, and the unknown-object path."""

from __future__ import annotations

import numpy as np
import pytest

from planner.errors import KnowledgeBaseError
from planner.learning.demonstrations import GRASP_TYPES, TASKS
from planner.learning.inference import DescriptorMetric, descriptor_distances, part_posterior
from planner.learning.knowledge import KnowledgeBase, KnownObject
from planner.perception.model import PartDescriptor

BODY = PartDescriptor("cylinder", np.array([0.05, 0.04, 0.04]), 0.5, 0.05, 0.85)
HANDLE = PartDescriptor("bent_cylinder", np.array([0.035, 0.02, 0.006]), 0.5, 0.6, 0.15)
SPOUT = PartDescriptor("flat_box", np.array([0.02, 0.01, 0.003]), 0.95, 0.6, 0.03)
HEAD = PartDescriptor("box", np.array([0.05, 0.015, 0.015]), 0.5, 0.9, 0.4)
SHAFT = PartDescriptor("cylinder", np.array([0.15, 0.012, 0.012]), 0.5, 0.3, 0.6)


def _counts(n_parts, table):
    """table: {task: {part: {grasp type: count}}} -> (T, P, G) array."""
    c = np.zeros((len(TASKS), n_parts, len(GRASP_TYPES)), int)
    for task, parts in table.items():
        for p, gs in parts.items():
            for g, n in gs.items():
                c[TASKS.index(task), p, GRASP_TYPES.index(g)] = n
    return c


MUG = KnownObject(
    "daily/mug/0",
    (BODY, HANDLE),
    _counts(
        2, {"pour": {0: {"side": 2}, 1: {"handle": 8}}, "place": {0: {"side": 7, "top": 1}, 1: {"handle": 2}}}
    ),
)
HAMMER = KnownObject("daily/hammer/0", (SHAFT, HEAD), _counts(2, {"pour": {0: {"handle": 9}, 1: {"top": 1}}}))


def test_eq7_on_a_hand_made_table():
    kb = KnowledgeBase((MUG,), alpha=1.0)
    post = part_posterior([BODY, HANDLE], "pour", kb)
    np.testing.assert_allclose(post.probabilities, [3 / 12, 9 / 12])
    assert post.map_part == 1 and post.source == "combination" and post.familiar
    # Grasp types on the MAP part (handle): (8 + 1) / (8 + 3) for handle.
    assert post.grasp_types["handle"] == pytest.approx(9 / 11)
    assert sum(post.grasp_types.values()) == pytest.approx(1.0)
    # Parts listed in another order: the assignment carries the probabilities with them.
    swapped = part_posterior([HANDLE, BODY], "pour", kb)
    np.testing.assert_allclose(swapped.probabilities, [9 / 12, 3 / 12])
    assert swapped.evidence[0].object == "daily/mug/0"
    assert {(q, k) for q, k, _ in swapped.evidence[0].pairs} == {(0, 1), (1, 0)}
    # Another task, another answer from the same table.
    assert part_posterior([BODY, HANDLE], "place", kb).map_part == 0


def test_two_known_objects_of_one_combination_are_weighted_by_similarity():
    other = KnownObject("daily/mug/1", (BODY, HANDLE), _counts(2, {"pour": {0: {"side": 10}}}))
    kb = KnowledgeBase((MUG, other), alpha=0.0)
    post = part_posterior([BODY, HANDLE], "pour", kb)
    # Equal similarity: the mixture of 0.2/0.8 and 1.0/0.0.
    np.testing.assert_allclose(post.probabilities, [0.6, 0.4])
    np.testing.assert_allclose([m.weight for m in post.evidence], [0.5, 0.5])


def test_unknown_object_matched_part_by_part():
    kb = KnowledgeBase((MUG, HAMMER), alpha=1.0)
    # A jug: body, handle and a spout nobody has seen: a new primitive combination.
    jug = [BODY, SPOUT, HANDLE]
    post = part_posterior(jug, "pour", kb)
    assert post.source == "parts" and post.familiar
    assert post.evidence[0].object == "daily/mug/0"
    assert post.map_part == 2  # the handle
    pairs = {q: k for q, k, _ in post.evidence[0].pairs}
    assert pairs == {0: 0, 2: 1}  # the spout stays unmatched
    assert post.probabilities[1] < post.probabilities[0] < post.probabilities[2]
    np.testing.assert_allclose(post.probabilities.sum(), 1.0)


def test_combination_first_is_the_literal_rule():
    # A query whose handle was classified "cylinder": same combination as the hammer, shaped like the mug.
    handle_as_cylinder = PartDescriptor(
        "cylinder", HANDLE.size, HANDLE.height, HANDLE.radial, HANDLE.volume_fraction
    )
    cap = PartDescriptor("cylinder", np.array([0.015, 0.015, 0.012]), 0.95, 0.0, 0.04)
    bottle = KnownObject("daily/bottle/0", (BODY, cap), _counts(2, {"pour": {0: {"side": 9}, 1: {"top": 1}}}))
    kb = KnowledgeBase((MUG, bottle), alpha=1.0)
    soft = part_posterior([BODY, handle_as_cylinder], "pour", kb)
    assert soft.evidence[0].object == "daily/mug/0" and soft.source == "parts" and soft.map_part == 1
    literal = part_posterior([BODY, handle_as_cylinder], "pour", kb, combination_first=True)
    assert literal.source == "combination" and [m.object for m in literal.evidence] == ["daily/bottle/0"]
    assert literal.map_part == 0


def test_a_pair_too_far_apart_is_no_match():
    kb = KnowledgeBase((MUG,), alpha=1.0)
    odd = PartDescriptor("sphere", np.array([0.2, 0.2, 0.2]), 0.1, 0.95, 0.3)
    post = part_posterior([BODY, odd], "place", kb)
    assert [(q, k) for q, k, _ in post.evidence[0].pairs] == [(0, 0)]
    # Body keeps its place probability (8 + 1) / (10 + 2); the odd part gets a never-grasped share.
    unseen = 1.0 / (10 + 3)
    np.testing.assert_allclose(post.probabilities, np.array([9 / 12, unseen]) / (9 / 12 + unseen))
    assert post.evidence[0].cost == pytest.approx((0.0 + 0.8) / 2)
    with pytest.raises(KnowledgeBaseError, match="max_distance"):
        part_posterior([BODY], "place", kb, max_distance=float("inf"))


def test_nothing_familiar_is_flat_and_says_so():
    kb = KnowledgeBase((MUG,), alpha=1.0)
    strange = [PartDescriptor("sphere", np.array([0.3, 0.3, 0.3]), 0.1, 0.9, 0.5)] * 2
    post = part_posterior(strange, "lift", kb)
    assert post.source == "none" and not post.familiar and post.evidence == ()
    np.testing.assert_allclose(post.probabilities, [0.5, 0.5])
    assert part_posterior(strange, "lift", KnowledgeBase((), alpha=1.0)).source == "none"


def test_descriptor_distance():
    d = descriptor_distances([BODY, HANDLE], [BODY, HANDLE])
    assert d[0, 0] == 0.0 and d[1, 1] == 0.0 and d[0, 1] > 0.5
    np.testing.assert_allclose(d, d.T)
    m = DescriptorMetric(primitive=0.0, aspect=0.0, log_size=0.0, height=0.0, radial=1.0, volume_fraction=0.0)
    assert descriptor_distances([BODY], [HANDLE], m)[0, 0] == pytest.approx(0.55)
    # Aspect only: body (0.8, 0.8) vs handle (20/35, 6/35).
    m = DescriptorMetric(primitive=0.0, aspect=1.0, log_size=0.0, height=0.0, radial=0.0, volume_fraction=0.0)
    want = 0.5 * (abs(0.8 - 20 / 35) + abs(0.8 - 6 / 35))
    assert descriptor_distances([BODY], [HANDLE], m)[0, 0] == pytest.approx(want)
    # Size alone does not make parts different in shape: a scaled copy is close.
    big = PartDescriptor("cylinder", 2 * BODY.size, BODY.height, BODY.radial, BODY.volume_fraction)
    assert descriptor_distances([BODY], [big])[0, 0] == pytest.approx(0.2 * np.log(2))


def test_plan_json_fields_and_errors():
    kb = KnowledgeBase((MUG,), alpha=1.0)
    d = part_posterior([BODY, HANDLE], "pour", kb).to_dict()
    assert d["task"] == "pour" and d["map_part"] == 1
    assert [set(e) for e in d["posterior"]] == [{"part", "probability", "primitive"}] * 2
    assert d["posterior"][1]["primitive"] == "bent_cylinder"
    assert d["evidence"]["source"] == "combination" and d["evidence"]["matches"][0]["object"] == "daily/mug/0"
    with pytest.raises(KnowledgeBaseError, match="unknown task"):
        part_posterior([BODY], "throw", kb)
    with pytest.raises(KnowledgeBaseError, match="no parts"):
        part_posterior([], "pour", kb)
