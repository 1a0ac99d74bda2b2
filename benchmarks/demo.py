"""The main job, ``geongrasp demo``: demonstrate, learn, perceive unseen objects, pick the part to grasp.

On the built-in ``daily`` set: the demonstrator produces human-like demonstrations under the default
protocol for training objects (two shape variants of every category but the held-out ones), the learner
turns them into a knowledge base, and for each test object (a variant never seen, and whole categories
never seen: jug and cup) and task, ``plan`` perceives a fresh sensor scan and picks the MAP part. Each
pick is scored against the part the protocol prefers (via the ground-truth labels of the segment's
points; the planner never sees them). Files go to ``--out``.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from benchmarks.learning_pipeline import generate_demos, learn, object_cloud, posterior_for
from planner.learning.demonstrations import TASKS, ObjectRef
from sim.demonstrator import load_protocol
from sim.objects import CATEGORIES

__all__ = ["HELD_OUT", "run_demo", "segment_semantics"]

#: Categories never demonstrated: the planner meets them only through familiar parts.
HELD_OUT = ("jug", "cup")
TRAIN_VARIANTS = (0, 1)
TEST_VARIANT = 2


def segment_semantics(part_indices, labels: np.ndarray, part_names) -> list[str]:
    """The ground-truth part most points of each segment carry (scoring only)."""
    return [
        part_names[int(np.argmax(np.bincount(labels[idx], minlength=len(part_names))))]
        for idx in part_indices
    ]


def run_demo(out_dir: Path, *, seed: int = 0, sensor: str = "laser", progress=print) -> dict:
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    train = [c for c in CATEGORIES if c not in HELD_OUT]
    demos_path = out_dir / "demos.jsonl"
    kb_path = out_dir / "kb.json"
    n = generate_demos(None, ",".join(train), None, None, seed, demos_path, variants=TRAIN_VARIANTS)
    progress(f"demonstrations: {n} trials of {len(train)} categories x {len(TRAIN_VARIANTS)} variants")
    learn(demos_path, kb_path, seed=seed)
    progress(f"learned {kb_path}")
    protocol = load_protocol()
    rows = []
    tests = [(c, TEST_VARIANT) for c in train] + [(c, v) for c in HELD_OUT for v in (0, 1)]
    for category, variant in tests:
        ref = ObjectRef.daily(category, variant)
        points, labels = object_cloud(ref, seed=seed + 1000, sensor=sensor)  # a scan never learned from
        from planner.perception.perceive import perceive
        from sim.objects import make_object

        part_names = make_object(category, variant).part_names
        model = perceive(points, rng=seed)
        sem = segment_semantics([p.point_indices for p in model.parts], labels, part_names)
        for task in TASKS:
            t1 = time.perf_counter()
            plan = posterior_for(points, task, kb_path, seed=seed, model=model)
            want = protocol.preferred_part(category, part_names, task)
            got = sem[plan["map_part"]]
            rows.append(
                {
                    "object": ref.key,
                    "task": task,
                    "held_out_category": category in HELD_OUT,
                    "k": model.k,
                    "primitives": [p.primitive for p in model.parts],
                    "map_part": plan["map_part"],
                    "map_semantic": got,
                    "preferred": want,
                    "probability": max(e["probability"] for e in plan["posterior"]),
                    "region_correct": got == want,
                    "source": plan.get("evidence", {}).get("source"),
                    "plan_ms": 1000 * (time.perf_counter() - t1) + model.timings_ms["total"],
                }
            )
            progress(
                f"  {ref.key:<22} {task:<6} MAP part {plan['map_part']} ({got:<7}) want {want:<7} "
                f"{'ok' if got == want else 'MISS'}"
            )
    acc = float(np.mean([r["region_correct"] for r in rows]))
    held = [r["region_correct"] for r in rows if r["held_out_category"]]
    report = {
        "rows": rows,
        "region_accuracy": acc,
        "held_out_accuracy": float(np.mean(held)),
        "per_task": {t: float(np.mean([r["region_correct"] for r in rows if r["task"] == t])) for t in TASKS},
        "demos": str(demos_path),
        "kb": str(kb_path),
        "report": str(out_dir / "report.json"),
        "wall_s": time.perf_counter() - t0,
    }
    (out_dir / "report.json").write_text(json.dumps(report, indent=1))
    return report
