"""Which part to grasp for a task (§5, eq. 7), for known and unknown objects.

For an object with parts ``c_1..c_P`` and a task ``T``, eq. 7 gives

    P(c_i | T) ∝ Σ_e w_e · P_e(C = σ_e(i) | T)

where ``e`` runs over known objects whose parts were put in correspondence with the query's parts by
an assignment ``σ_e`` (Hungarian, minimum total descriptor distance) and ``w_e`` weighs each known
object by how similar it is. A pair farther apart than ``max_distance`` is no match: the query part
stays unmatched and gets the smoothed probability of a part nobody grasped. An object's cost is the
mean over ``max(P, P_e)`` slots of its pair distances, ``max_distance`` for an unmatched slot.

Every known object is a candidate; primitive classes count through the descriptor distance, so an
object of the same primitive combination (§4.2) wins when it is also similar in shape. The literal
rule (only same-combination objects when any is familiar) is ``combination_first=True``; it is not
the default because perceived primitive classes are noisy, and one misclassified part then matches a
pan to a ladle rather than to another pan. ``source`` says whether the best match shares the query's
combination. When no known part of any object is within ``max_distance`` of a query part, nothing is
familiar: the posterior is flat and says so (``familiar = False``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from planner.errors import KnowledgeBaseError
from planner.learning.demonstrations import GRASP_TYPES, TASKS
from planner.learning.knowledge import KnowledgeBase, KnownObject
from planner.perception.model import ObjectModel, PartDescriptor

__all__ = ["DescriptorMetric", "Match", "PartPosterior", "descriptor_distances", "part_posterior"]


@dataclass(frozen=True)
class DescriptorMetric:
    """Weights of the part descriptor distance (dimensionless; see :func:`descriptor_distances`).

    Attributes:
        primitive: added when the primitive classes differ.
        aspect: per unit of mean difference of the two aspect ratios (middle / largest and smallest /
            largest semi-axis): the part's shape, whatever its size.
        log_size: per unit of mean |log| ratio of the sorted semi-axes (absolute size; kept small so a
            jug's handle still resembles a mug's).
        height: per unit of relative-height difference.
        radial: per unit of relative radial-offset difference.
        volume_fraction: per unit of volume-fraction difference.
    """

    primitive: float = 0.3
    aspect: float = 1.0
    log_size: float = 0.2
    height: float = 1.0
    radial: float = 1.0
    volume_fraction: float = 1.0


def descriptor_distances(
    a: list[PartDescriptor], b: list[PartDescriptor], metric: DescriptorMetric = DescriptorMetric()
) -> np.ndarray:
    """(len(a), len(b)) dissimilarity between parts; 0 for identical descriptors."""
    if not a or not b:
        return np.zeros((len(a), len(b)))
    sa = np.log(np.maximum([d.size for d in a], 1e-6))
    sb = np.log(np.maximum([d.size for d in b], 1e-6))
    feat = lambda ds: np.array([[d.height, d.radial, d.volume_fraction] for d in ds])  # noqa: E731
    fa, fb = feat(a), feat(b)
    w = np.array([metric.height, metric.radial, metric.volume_fraction])
    prim = np.array([[da.primitive != db.primitive for db in b] for da in a], dtype=float)
    asp_a, asp_b = np.array([d.aspect for d in a]), np.array([d.aspect for d in b])
    return (
        metric.primitive * prim
        + metric.aspect * np.mean(np.abs(asp_a[:, None] - asp_b[None]), axis=2)
        + metric.log_size * np.mean(np.abs(sa[:, None] - sb[None]), axis=2)
        + np.sum(w * np.abs(fa[:, None] - fb[None]), axis=2)
    )


@dataclass(frozen=True)
class Match:
    """Evidence: how the query's parts were matched to one known object.

    Attributes:
        object: known object name.
        pairs: ((query part, known part, distance), ...) of the accepted pairs.
        cost: mean slot cost, unmatched slots at ``max_distance`` (0 = identical).
        weight: the object's share of the posterior, in [0, 1].
    """

    object: str
    pairs: tuple[tuple[int, int, float], ...]
    cost: float
    weight: float

    def to_dict(self) -> dict:
        return {
            "object": self.object,
            "pairs": [{"part": q, "known_part": k, "distance": round(d, 4)} for q, k, d in self.pairs],
            "cost": round(self.cost, 4),
            "weight": round(self.weight, 4),
        }


@dataclass(frozen=True, eq=False)
class PartPosterior:
    """Posterior over an object's parts for a task.

    Attributes:
        task: the task.
        probabilities: (P,) float64, P(part | task), sums to 1.
        primitives: (P,) primitive class per part.
        grasp_types: P(G | MAP part, task) per grasp type name.
        part_grasp_types: (P, len(GRASP_TYPES)) P(G | part, task) of every part, rows in part order and
            columns in the order of ``GRASP_TYPES`` (row ``map_part`` is ``grasp_types``).
        source: ``"combination"`` (same primitive combination known), ``"parts"`` (matched part by
            part to other objects) or ``"none"`` (nothing familiar: flat).
        evidence: the matches the posterior rests on, most weight first.
    """

    task: str
    probabilities: np.ndarray
    primitives: tuple[str, ...]
    grasp_types: dict
    source: str
    evidence: tuple[Match, ...]
    part_grasp_types: np.ndarray | None = None

    @property
    def map_part(self) -> int:
        return int(np.argmax(self.probabilities))

    @property
    def familiar(self) -> bool:
        return self.source != "none"

    def to_dict(self) -> dict:
        """Matches the plan JSON (``task``, ``posterior``, ``map_part``) plus ``evidence``."""
        return {
            "task": self.task,
            "posterior": [
                {"part": i, "probability": round(float(p), 6), "primitive": self.primitives[i]}
                for i, p in enumerate(self.probabilities)
            ],
            "map_part": self.map_part,
            "grasp_types": {k: round(float(v), 6) for k, v in self.grasp_types.items()},
            "evidence": {
                "source": self.source,
                "familiar": self.familiar,
                "matches": [m.to_dict() for m in self.evidence],
            },
        }


def _assign(dist: np.ndarray, max_distance: float) -> tuple[tuple[tuple[int, int, float], ...], float]:
    """Accepted pairs of the minimum-cost assignment, and the mean slot cost."""
    capped = np.minimum(dist, max_distance)
    rows, cols = linear_sum_assignment(capped)
    pairs = tuple(
        (int(r), int(c), float(dist[r, c]))
        for r, c in zip(rows, cols, strict=True)
        if dist[r, c] <= max_distance
    )
    n = max(dist.shape)
    return pairs, (sum(p[2] for p in pairs) + max_distance * (n - len(pairs))) / n


def part_posterior(
    model: ObjectModel | list[PartDescriptor],
    task: str,
    kb: KnowledgeBase,
    *,
    metric: DescriptorMetric = DescriptorMetric(),
    max_distance: float = 0.8,
    temperature: float = 0.05,
    combination_first: bool = False,
) -> PartPosterior:
    """Eq. 7: posterior over the parts of a (known or unknown) object for ``task``.

    Args:
        model: the perceived object (or its part descriptors, in part order).
        task: one of ``TASKS``.
        kb: the knowledge base.
        metric: descriptor distance weights.
        max_distance: descriptor distance beyond which two parts are no match.
        temperature: softness of the weights ``w_e ∝ exp(-(cost_e - best) / temperature)``.
        combination_first: restrict the candidates to objects of the same primitive combination when
            any is familiar (the literal §4.2 rule). Off by default: every known object competes and
            the primitive classes count through the descriptor distance, since one misclassified
            primitive otherwise sends a pan to a ladle (see the module docstring).

    Raises:
        KnowledgeBaseError: unknown task or an object without parts.
    """
    if task not in TASKS:
        raise KnowledgeBaseError(f"unknown task {task!r}; tasks are {', '.join(TASKS)}")
    if not (np.isfinite(max_distance) and max_distance > 0 and temperature > 0):
        raise KnowledgeBaseError(
            f"max_distance and temperature must be finite and > 0; got {max_distance}, {temperature}"
        )
    descs = [p.descriptor for p in model.parts] if isinstance(model, ObjectModel) else list(model)
    if not descs:
        raise KnowledgeBaseError("the object has no parts to choose from")
    prims = tuple(d.primitive for d in descs)
    combination = tuple(sorted(prims))
    if combination_first:
        same = [o for o in kb.objects if o.primitive_combination == combination]
        scored, source = _score(descs, same, metric, max_distance), "combination"
        if not scored:  # no familiar object of the same combination: match part by part against all
            scored, source = _score(descs, list(kb.objects), metric, max_distance), "parts"
    else:
        scored = _score(descs, list(kb.objects), metric, max_distance)
        best_obj = min(scored, key=lambda s: s[0])[1] if scored else None
        source = "combination" if best_obj and best_obj.primitive_combination == combination else "parts"
    n = len(descs)
    if not scored:
        flat = {g: 1.0 / len(GRASP_TYPES) for g in GRASP_TYPES}
        flat_parts = np.full((n, len(GRASP_TYPES)), 1.0 / len(GRASP_TYPES))
        return PartPosterior(task, np.full(n, 1.0 / n), prims, flat, "none", (), flat_parts)
    best = min(c for c, _, _ in scored)
    w = np.array([np.exp(-(c - best) / temperature) for c, _, _ in scored])
    w /= w.sum()
    post = np.zeros(n)
    grasp = np.zeros((n, len(GRASP_TYPES)))
    for wi, (_, o, pairs) in zip(w, scored, strict=True):
        like, g = _transfer(kb, o, task, pairs, n)
        post += wi * like
        grasp += wi * g
    post /= post.sum()
    m = int(np.argmax(post))
    per_part = grasp / np.maximum(grasp.sum(axis=1, keepdims=True), 1e-300)
    gt = per_part[m]
    order = np.argsort(-w, kind="stable")
    evidence = tuple(
        Match(scored[i][1].name, scored[i][2], float(scored[i][0]), float(w[i])) for i in order if w[i] > 1e-3
    )
    return PartPosterior(
        task, post, prims, dict(zip(GRASP_TYPES, gt.tolist(), strict=True)), source, evidence, per_part
    )


def _score(descs, candidates, metric: DescriptorMetric, max_distance: float) -> list:
    """(cost, known object, pairs) for each candidate with at least one accepted pair."""
    out = []
    for o in candidates:
        pairs, cost = _assign(descriptor_distances(descs, list(o.descriptors), metric), max_distance)
        if pairs:
            out.append((cost, o, pairs))
    return out


def _transfer(kb: KnowledgeBase, o: KnownObject, task: str, pairs, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Known object's P(C | T) and P(G | C, T) carried over to the query's parts by the assignment."""
    counts = o.counts[TASKS.index(task)].sum(axis=1).astype(float)
    # A query part without partner is treated as one more part of ``o`` that nobody grasped.
    unseen = kb.alpha / (counts.sum() + kb.alpha * (len(counts) + 1)) if counts.sum() + kb.alpha > 0 else 0.0
    p_known = kb.p_part(o, task)
    pg_known = kb.p_grasp_given_part(o, task)
    like = np.full(n, unseen)
    grasp = np.full((n, len(GRASP_TYPES)), 1.0 / len(GRASP_TYPES))
    for q, k, _ in pairs:
        like[q] = p_known[k]
        grasp[q] = pg_known[k]
    if like.sum() <= 0:
        like[:] = 1.0
    return like / like.sum(), grasp
