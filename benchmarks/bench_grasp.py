"""Grasp-synthesis benchmark: plans proven in MuJoCo, against baselines, on the same trials.

    python -m benchmarks.bench_grasp [--objects daily|FOLDER] [--tasks lift,pour,place] [--seeds 3]
        [--planners geongrasp,antipodal-mesh,centroid-top] [--variants 2] [--out rows.jsonl] [--json]
    python -m benchmarks.bench_grasp --auc [--candidates 8] ...      # quality metrics against outcomes
    python -m benchmarks.bench_grasp --timing [--repeats 3] ...      # planning time per object

Default: the built-in objects' unseen variants, the 2F-85, laser clouds (5,000 points), each task,
3 seeds, every planner on the same clouds and perturbed executions (see ``benchmarks.runner``). Prints
per planner and task the top-1 lift success, task success and task-correct success with 95 % Wilson
intervals, plan time p50 / p95, and the failures with their reasons.

``--auc`` executes, for every geongrasp plan, up to ``--candidates`` of its ranked collision-free
candidates spread over the ranks, and prints the ROC AUC of epsilon, of the robustness term and of the
score against task success (and lift). ``--timing`` times ``planner.plan`` (perception + inference +
synthesis + ranking) per object, median of ``--repeats`` after a warm-up, and the synthesis alone; run
it with ``OMP_NUM_THREADS=1`` on a quiet machine.

A mesh folder's objects (``../shared/objects/object_sim``) are kept when their narrowest part fits the
gripper: the antipodal-mesh sampler finds a pair within the opening (less the planner's margins) whose
normals are within 10 deg of the line between them (:func:`fits_gripper`).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks import run_script
from benchmarks.object_sets import BenchObject, resolve_set
from benchmarks.report import auc, format_rate, summarize
from benchmarks.runner import RunContext, key_seed, run_trial_row
from planner.learning.demonstrations import TASKS

__all__ = ["main", "fits_gripper", "context"]


def context(hand_name: str, seed: int, sensor: str = "laser", kb=None) -> RunContext:
    from benchmarks.cli import DEFAULT_KB
    from planner.learning.knowledge import KnowledgeBase
    from sim.demonstrator import load_protocol
    from sim.hands import load_hand

    hand = load_hand(hand_name)
    return RunContext(
        hand=hand, spec=hand.gripper_spec(), knowledge=KnowledgeBase.load(kb or DEFAULT_KB),
        protocol=load_protocol(), sensor=sensor, run_seed=seed,
    )  # fmt: skip


#: Room on each side at the widest opening that defines the objects that fit the gripper: the set's
#: own, fixed (4 mm, the planner's first default), so that tuning the planner's margin does not change
#: which objects are benchmarked.
SET_MARGIN = 0.004


def fits_gripper(obj: BenchObject, ctx: RunContext) -> bool:
    """The object has an antipodal pair (on its true mesh) within the gripper's opening, with margins
    (:data:`SET_MARGIN`),
    whose normals are within 10 deg of the line between them: parallel pads touch a smooth surface
    where its normal is along the closing line (a sphere only across its diameter), so the friction
    cone's chords narrower than the object do not count."""
    from benchmarks.baselines import antipodal_mesh_pairs

    pairs = antipodal_mesh_pairs(
        obj.mesh, 2000, np.random.default_rng(0), max_width=ctx.spec.max_opening - 2 * SET_MARGIN,
        min_width=0.002, mu=float(np.tan(np.deg2rad(10.0))),
    )  # fmt: skip
    return len(pairs) > 0


def _progress(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def run_rows(objects, tasks, planners, seeds, ctx: RunContext, out: Path | None) -> list[dict]:
    rows = []
    fh = out.open("w") if out else None
    for obj in objects:
        for seed in seeds:
            for task in tasks:
                for planner in planners:
                    row = run_trial_row(obj, task, planner, seed, ctx)
                    rows.append(row)
                    if fh:
                        fh.write(json.dumps(row, default=float) + "\n")
                        fh.flush()
                    _progress(
                        f"{obj.name:16s} s{seed} {task:5s} {planner:14s} lifted={row['lifted']!s:5s} "
                        f"task={row['task_success']!s:5s} on_part={row['on_task_part']} "
                        + (f"reason={row['reason']}" if row.get("no_grasp") else "")
                    )
    if fh:
        fh.close()
    return rows


def _failure(row: dict) -> str:
    if row.get("no_grasp"):
        return f"no grasp: {row.get('reason')}"
    if row.get("error"):
        return f"error: {row['error']}"
    phases = [p["outcome"] for p in row.get("phases", [])]
    if not row["lifted"]:
        return "not lifted: " + ", ".join(phases[-3:])
    return "task failed: " + ", ".join(phases[-2:])


def print_summary(rows: list[dict]) -> None:
    print(
        f"{'planner':15s} {'task':6s} {'n':>4s}  {'lift':18s} {'task success':18s} {'task-correct':18s} "
        "plan ms p50/p95"
    )

    def rate(e, name):
        return "-" if e[name] is None else format_rate(round(e[name] * e[f"{name}_n"]), e[f"{name}_n"])

    for e in summarize(rows):
        pm = e["plan_ms"]
        print(
            f"{e['planner']:15s} {e['task']:6s} {e['trials']:4d}  {rate(e, 'lift_success'):18s} "
            f"{rate(e, 'task_success'):18s} {rate(e, 'task_correct'):18s} {pm['p50']:.0f}/{pm['p95']:.0f}"
        )
    for e in summarize(rows, keys=("planner",)):
        print(
            f"{e['planner']:15s} {'all':6s} {e['trials']:4d}  lift {e['lift_success']:.3f}  "
            f"task {e['task_success']:.3f}  "
            f"correct {e['task_correct'] if e['task_correct'] is None else round(e['task_correct'], 3)}"
        )
    fails = [r for r in rows if not r["task_success"]]
    if fails:
        print("failures:")
        for r in fails:
            print(f"  {r['planner']:14s} {r['object']:16s} {r['task']:5s} s{r['seed']}: {_failure(r)}")


def run_auc(objects, tasks, seeds, ctx: RunContext, n_exec: int) -> dict:
    """Execute up to ``n_exec`` ranked candidates of every geongrasp plan; AUCs of its quality terms."""
    from benchmarks.runner import _cloud, _task_part
    from planner.grasping.plan import plan
    from planner.grasping.ranking import RankOptions
    from sim.executor import run_trial

    rows = []
    for obj in objects:
        for seed in seeds:
            points = _cloud(obj, ctx, seed)
            for task in tasks:
                rng = key_seed(ctx.run_seed, "auc", obj.name, task, seed)
                res = plan(
                    points, task, ctx.knowledge, ctx.spec, rng=rng, top_k=24, rank=RankOptions(keep=24)
                )
                picks = np.unique(
                    np.linspace(0, len(res.grasps) - 1, min(n_exec, len(res.grasps))).round().astype(int)
                )
                exec_seed = int(key_seed(ctx.run_seed, "exec", obj.name, task, seed).integers(2**31))
                for rank_i in picks:
                    g = res.grasps[rank_i]
                    t = run_trial(
                        None, None, g.pose, task, exec_seed, scene=ctx.scene(obj), opening=g.opening
                    )
                    on_part, _ = _task_part(obj, ctx, task, g.pose)
                    rows.append({
                        "object": obj.name, "task": task, "seed": seed, "rank": int(rank_i),
                        "epsilon": g.epsilon,
                        "robustness": g.robustness, "score": g.score, "lifted": t.lifted,
                        "task_success": t.task_success, "on_task_part": on_part,
                        "disturbance": t.to_dict().get("disturbance"),
                    })  # fmt: skip
                _progress(
                    f"{obj.name:16s} s{seed} {task:5s}: {len(picks)} executed, "
                    f"{sum(r['task_success'] for r in rows[-len(picks) :])} succeeded"
                )
    out = {"candidates": len(rows)}
    for label in ("task_success", "lifted"):
        y = [r[label] for r in rows]
        out[label] = {
            "rate": float(np.mean(y)) if y else None,
            **{f"auc_{k}": auc([r[k] for r in rows], y) for k in ("epsilon", "robustness", "score")},
        }
    out["rows"] = rows
    return out


def run_timing(objects, ctx: RunContext, repeats: int) -> dict:
    """planner.plan wall time per object (median of ``repeats`` after a warm-up), and its stages."""
    from benchmarks.runner import _cloud
    from planner.grasping.plan import plan

    per = []
    for obj in objects:
        points = _cloud(obj, ctx, 0)
        plan(points, "pour", ctx.knowledge, ctx.spec, rng=0)  # warm-up (compiled kernels, caches)
        runs = []
        for r in range(repeats):
            t0 = time.perf_counter()
            res = plan(points, "pour", ctx.knowledge, ctx.spec, rng=r)
            runs.append((1e3 * (time.perf_counter() - t0), res.timings_ms))
        per.append({
            "object": obj.name, "total_ms": statistics.median(t for t, _ in runs),
            **{
                f"{k}_ms": statistics.median(tm[k] for _, tm in runs)
                for k in ("perception", "inference", "synthesis")
            },
        })  # fmt: skip
        _progress(f"{obj.name:16s} {per[-1]['total_ms']:.0f} ms (synthesis {per[-1]['synthesis_ms']:.0f})")
    return {
        "objects": per,
        "median_total_ms": statistics.median(p["total_ms"] for p in per),
        "median_synthesis_ms": statistics.median(p["synthesis_ms"] for p in per),
        "median_perception_ms": statistics.median(p["perception_ms"] for p in per),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.bench_grasp", description=__doc__.splitlines()[0])
    ap.add_argument("--objects", default="daily", help="'daily' (unseen variants), 'rings' or a mesh folder")
    ap.add_argument("--variants", default="2", help="variants of the daily categories (default 2: unseen)")
    ap.add_argument("--only", default=None, help="comma-separated object names to keep")
    ap.add_argument("--tasks", default=",".join(TASKS))
    ap.add_argument("--planners", default="geongrasp,antipodal-mesh,centroid-top")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0, help="the run's seed")
    ap.add_argument("--hand", default="robotiq_2f85")
    ap.add_argument("--sensor", default="laser")
    ap.add_argument("--auc", action="store_true", help="quality metrics against executed candidates")
    ap.add_argument("--candidates", type=int, default=8, help="candidates executed per plan with --auc")
    ap.add_argument("--timing", action="store_true", help="planning time per object")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", type=Path, default=None, help="write the trial rows (JSON Lines)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    ctx = context(args.hand, args.seed, args.sensor)
    objects = resolve_set(args.objects, [int(v) for v in args.variants.split(",")])
    if args.only:
        keep = set(args.only.split(","))
        objects = [o for o in objects if o.name in keep]
    if args.objects != "daily":
        fitting = [o for o in objects if fits_gripper(o, ctx)]
        _progress(
            f"{len(fitting)} of {len(objects)} meshes fit the gripper; left out: "
            + ", ".join(o.name for o in objects if o not in fitting)
        )
        objects = fitting
    tasks = args.tasks.split(",")
    seeds = range(args.seeds)
    if args.timing:
        doc = run_timing(objects, ctx, args.repeats)
        if not args.json:
            print(
                f"planning: median {doc['median_total_ms']:.1f} ms an object (perception "
                f"{doc['median_perception_ms']:.1f}, synthesis + ranking {doc['median_synthesis_ms']:.1f})"
            )
    elif args.auc:
        doc = run_auc(objects, tasks, seeds, ctx, args.candidates)
        if not args.json:
            for label in ("task_success", "lifted"):
                d = doc[label]
                print(
                    f"{doc['candidates']} candidates, {label} rate {d['rate']:.3f}: AUC epsilon "
                    f"{d['auc_epsilon']:.3f}, robustness {d['auc_robustness']:.3f}, "
                    f"score {d['auc_score']:.3f}"
                )
    else:
        rows = run_rows(objects, tasks, args.planners.split(","), seeds, ctx, args.out)
        doc = {"rows": summarize(rows), "overall": summarize(rows, keys=("planner",))}
        if not args.json:
            print_summary(rows)
    if args.json:
        doc.pop("rows", None) if args.auc else None
        print(json.dumps(doc, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(run_script(main))
