"""The main job, ``geongrasp demo``: demonstrate, learn, plan grasps on unseen objects, prove them in MuJoCo.

On the built-in ``daily`` set: the demonstrator produces human-like demonstrations under the default
protocol for training objects (two shape variants of every category but the held-out ones), the learner
turns them into a knowledge base, and for each test object (a variant never seen, and whole categories
never seen: jug and cup) and task, ``planner.plan`` perceives a fresh laser scan, picks the MAP part and
plans grasps on it for the Robotiq 2F-85; the top grasp is executed in MuJoCo (``sim.executor``, on the
object's CoACD hulls). Each row says which part was picked (scored against the part the protocol
prefers, via the ground-truth labels of the segment's points: the planner never sees them), whether
the object was lifted and the task done, and whether the jaws met the task's part (``on_task_part``,
``benchmarks.runner``). A few executed grasps are rendered to PNG. Files go to ``--out``: the
demonstrations, the knowledge base, ``report.json`` and ``grasp_*.png``.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from benchmarks.learning_pipeline import generate_demos, learn
from benchmarks.object_sets import daily_objects
from benchmarks.runner import RunContext, key_seed, run_trial_row
from planner.learning.demonstrations import TASKS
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


def run_demo(
    out_dir: Path,
    *,
    seed: int = 0,
    sensor: str = "laser",
    hand: str = "robotiq_2f85",
    pictures: int = 4,
    progress=print,
) -> dict:
    """Run the main job; returns the report (also written to ``out_dir/report.json``)."""
    from planner.learning.knowledge import KnowledgeBase
    from sim.hands import load_hand
    from sim.render import render_trial

    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    train = [c for c in CATEGORIES if c not in HELD_OUT]
    demos_path = out_dir / "demos.jsonl"
    kb_path = out_dir / "kb.json"
    n = generate_demos(None, ",".join(train), None, None, seed, demos_path, variants=TRAIN_VARIANTS)
    progress(f"demonstrations: {n} trials of {len(train)} categories x {len(TRAIN_VARIANTS)} variants")
    learn(demos_path, kb_path, seed=seed)
    progress(f"learned {kb_path}")
    hand_model = load_hand(hand)
    ctx = RunContext(
        hand=hand_model, spec=hand_model.gripper_spec(), knowledge=KnowledgeBase.load(kb_path),
        protocol=load_protocol(), sensor=sensor, run_seed=seed,
    )  # fmt: skip
    tests = daily_objects((TEST_VARIANT,), train) + daily_objects((0, 1), HELD_OUT)
    rows, trial_rows = [], []
    for obj in tests:
        for task in TASKS:
            seen = {}
            r = run_trial_row(
                obj, task, "geongrasp", 0, ctx, on_plan=lambda out, pts, s=seen: s.update(out=out, pts=pts)
            )
            model, points = seen["out"].model, seen["pts"]  # a scan never learned from
            labels = np.asarray(obj.label_points(points), dtype=np.int64)
            sem = segment_semantics([p.point_indices for p in model.parts], labels, obj.part_names)
            want = ctx.protocol.preferred_part(obj.category, obj.part_names, task)
            got = sem[r["map_part"]]
            row = {
                "object": obj.name,
                "task": task,
                "held_out_category": obj.category in HELD_OUT,
                "primitives": (r.get("planner_details") or {}).get("primitives"),
                "map_part": r["map_part"],
                "map_semantic": got,
                "preferred": want,
                "region_correct": got == want,
                "grasped_part": r["part"],
                "grasp_type": r.get("grasp_type"),
                "contact_parts": r.get("contact_parts"),
                "lifted": bool(r["lifted"]),
                "task_success": bool(r["task_success"]),
                "on_task_part": r["on_task_part"],
                "task_correct": bool(r["task_correct"]),
                "disturbance_passed": (r.get("disturbance") or {}).get("passed"),
                "reason": r["reason"],
                "pose": r["pose"],
                "opening": r.get("opening"),
                "plan_ms": r["plan_ms"],
                "sim_ms": r["sim_ms"],
            }
            rows.append(row)
            trial_rows.append(r)
            progress(
                f"  {obj.name:<16} {task:<6} part {got or '-':<7} (want {want:<7}) "
                f"lifted={row['lifted']!s:<5} "
                f"task={row['task_success']!s:<5} on_part={row['on_task_part']}"
                + (f" no grasp: {r['reason']}" if r.get("no_grasp") else "")
            )
    pngs = _pictures(rows, tests, ctx, out_dir, pictures, render_trial)
    report = {
        "rows": rows,
        "region_accuracy": _mean(r["region_correct"] for r in rows),
        "held_out_accuracy": _mean(r["region_correct"] for r in rows if r["held_out_category"]),
        "lift_success": _mean(r["lifted"] for r in rows),
        "task_success": _mean(r["task_success"] for r in rows),
        "task_correct": _mean(r["task_correct"] for r in rows),
        "per_task": {
            t: {
                k: _mean(r[k] for r in rows if r["task"] == t)
                for k in ("region_correct", "lifted", "task_success", "task_correct")
            }
            for t in TASKS
        },
        "hand": hand,
        "pictures": [str(p) for p in pngs],
        "demos": str(demos_path),
        "kb": str(kb_path),
        "report": str(out_dir / "report.json"),
        "wall_s": time.perf_counter() - t0,
    }
    (out_dir / "report.json").write_text(json.dumps(report, indent=1, default=float))
    return report


def _mean(values) -> float:
    v = [bool(x) for x in values]
    return float(np.mean(v)) if v else float("nan")


def _pictures(rows, tests, ctx, out_dir: Path, count: int, render_trial) -> list[Path]:
    """Render up to ``count`` executed top grasps: first a task-correct one per task (distinct objects),
    then any other executed ones."""
    by_name = {o.name: o for o in tests}
    chosen, used = [], set()
    for task in TASKS:
        for r in rows:
            if r["task"] == task and r["task_correct"] and r["object"] not in used:
                chosen.append(r)
                used.add(r["object"])
                break
    for r in rows:
        if len(chosen) >= count:
            break
        if r["pose"] is not None and r not in chosen and r["object"] not in used:
            chosen.append(r)
            used.add(r["object"])
    out = []
    for r in chosen[:count]:
        obj = by_name[r["object"]]
        exec_seed = int(key_seed(ctx.run_seed, "exec", obj.name, r["task"], ctx.hand.name, 0).integers(2**31))
        path = out_dir / f"grasp_{obj.name}_{r['task']}.png"
        render_trial(
            obj.source, ctx.hand, np.array(r["pose"]), r["task"], path, exec_seed, opening=r.get("opening")
        )
        out.append(path)
    return out
