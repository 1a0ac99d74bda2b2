"""Learning from demonstrations, measured (issue 4): ``python -m benchmarks.bench_learning [--json]``.

1. Grasp-type accuracy: demonstrations of every daily category (variant 0) under the default
   protocol; thresholds fitted on subjects s1–s3, accuracy on the held-out subjects s4–s5.
2. Tables against the protocol: the learned P(C | T) (C = semantic part: each perceived segment is
   mapped to the ground-truth part most of its points carry, segment probabilities summed) against the
   protocol's normalised preferences; max abs error per object, 5 subjects x 10 trials per task.
   Reported for quota sampling (the demonstrator's default) and for iid draws with contacts given
   to the part of the nearest segmented point (``tables_quota``, ``tables_iid``); for quota sampling
   with contacts given to the nearest part surface (``tables_quota_by_surface``: the learner's
   default, which 2b and 3 use); and, to separate learning from segmentation, for the same clouds
   segmented by their ground-truth part labels (contacts by nearest point, which is exact for exact
   segments, and by part surface).
3. Region accuracy on unknown objects: learn on the training categories' variants 0–1, then for unseen
   variants (2–3) of those and for held-out categories (jug, cup; variants 0–2) perceive a fresh
   sensor cloud, take the MAP segment, map it to the semantic part of most of its points and compare
   with the part the protocol prefers for the task. Reported per task and per object, and again with
   the pair threshold ``max_distance`` chosen on validation objects (variants 4–5 of the training
   categories, other scans; scored against the knowledge base with and without their own category),
   which are never scored as results.

Everything is seeded (``--seed``); figures go to stdout (one JSON document with ``--json``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace

import numpy as np

from benchmarks import run_script
from benchmarks.learning_pipeline import object_cloud, perceive_ref
from planner.learning.demonstrations import GRASP_TYPES, TASKS, ObjectRef
from planner.learning.inference import part_posterior
from planner.learning.knowledge import GraspTypeClassifier, KnowledgeBase, learn_knowledge, observe
from sim.demonstrator import generate_demonstrations, load_protocol
from sim.objects import CATEGORIES, make_object

HELD_OUT = ("jug", "cup")
TRAIN_VARIANTS = (0, 1)
TEST_VARIANTS = (2, 3)
HELD_OUT_VARIANTS = (0, 1, 2)
#: Pair thresholds reported on the test objects besides the default (sensitivity only).
MAX_DISTANCE_SWEEP = (0.4, 0.6, 1.2, 3.0)
#: Validation variants (of the training categories) and the grid they choose max_distance from.
VALIDATION_VARIANTS = (4, 5)
MAX_DISTANCE_GRID = (0.4, 0.6, 0.8, 1.0, 1.2, 1.5, 2.0)


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _models(refs, seed):
    """Perceived model and ground-truth point labels (for scoring only) per object key."""
    out = {}
    for ref in refs:
        _, labels = object_cloud(ref, seed=seed)
        out[ref.key] = (perceive_ref(ref, seed=seed), labels)
    return out


def _ground_truth_models(refs, seed):
    """Reference for item 2: the same clouds segmented by their ground-truth part labels (then fitted
    and described as ``perceive`` does), to separate learning errors from segmentation errors."""
    from planner.perception.fitting import fit_superquadric
    from planner.perception.model import ObjectModel, Part
    from planner.perception.primitives import classify_primitive, describe_parts

    out = {}
    for ref in refs:
        points, labels = object_cloud(ref, seed=seed)
        idx = [np.flatnonzero(labels == i) for i in range(labels.max() + 1)]
        fits = [fit_superquadric(points[i], rng=seed) for i in idx]
        prims = [classify_primitive(sq) for sq in fits]
        descs = describe_parts(fits, prims, [points[i] for i in idx])
        parts = [Part(i, points[ix], ix, fits[i], prims[i], descs[i], 0.0) for i, ix in enumerate(idx)]
        out[ref.key] = (ObjectModel(parts, labels, points, None, "ground_truth"), labels)
    return out


def _segment_semantics(model, labels, part_names) -> list[str]:
    """Semantic part most points of each segment carry (ground truth, used for scoring only)."""
    return [
        part_names[int(np.argmax(np.bincount(labels[p.point_indices], minlength=len(part_names))))]
        for p in model.parts
    ]


def grasp_type_accuracy(demos, models, *, k: float = 2.0) -> dict:
    """Thresholds per object (as ``learn_knowledge`` fits them) and, for comparison, one global set."""
    obs = [observe(d, models[d.object.key][0]) for d in demos]
    feats = np.array([o.features for o in obs])
    labels = np.array([d.grasp_type for d in demos])
    keys = np.array([d.object.key for d in demos])
    train = np.array([d.subject in ("s1", "s2", "s3") for d in demos])
    pred = np.empty(len(demos), dtype=object)
    for key in dict.fromkeys(keys.tolist()):
        m = keys == key
        clf = GraspTypeClassifier.fit(feats[m & train], labels[m & train], k=k)
        pred[m] = clf.classify(feats[m])
    test = ~train
    truth = labels[test]
    per_class = {
        g: round(float(np.mean(pred[test][truth == g] == g)), 4) for g in GRASP_TYPES if np.any(truth == g)
    }
    glob = GraspTypeClassifier.fit(feats[train], labels[train], k=k).classify(feats[test])
    return {
        "accuracy": round(float(np.mean(pred[test] == truth)), 4),
        "n_test": int(test.sum()),
        "per_class": per_class,
        "global_thresholds_accuracy": round(float(np.mean(glob == truth)), 4),
    }


def table_errors(protocol, objects, demos, models, *, alpha: float = 1.0, by_surface: bool = False) -> dict:
    kb = learn_knowledge(
        demos, {k: m for k, (m, _) in models.items()}, alpha=alpha, overlay=False, by_surface=by_surface
    )
    rows, worst = {}, 0.0
    for obj in objects:
        key = ObjectRef.daily(obj.category, obj.variant).key
        model, labels = models[key]
        sem = _segment_semantics(model, labels, obj.part_names)
        errs = {}
        for task in TASKS:
            learned = dict.fromkeys(obj.part_names, 0.0)
            for s, p in zip(sem, kb.p_part(key, task), strict=True):
                learned[s] += float(p)
            truth = protocol.part_weights(obj.category, obj.part_names, task)
            errs[task] = max(abs(learned[n] - truth[n]) for n in obj.part_names)
        rows[obj.name] = {
            "max_abs_error": round(max(errs.values()), 4),
            "per_task": {t: round(e, 4) for t, e in errs.items()},
            "segments": sem,
        }
        worst = max(worst, max(errs.values()))
    return {"max_abs_error": round(worst, 4), "per_object": rows}


def rotated_protocol(protocol, objects):
    """The protocol with every multi-part object's part weights rotated by one part, per task, so
    that the preferred part changes (e.g. mug pour 0.8 handle / 0.2 body becomes 0.2 / 0.8)."""
    prefs = {}
    for obj in objects:
        names = obj.part_names
        prefs[obj.category] = {}
        for task in TASKS:
            w = protocol.part_weights(obj.category, names, task)
            prefs[obj.category][task] = {names[(i + 1) % len(names)]: w[n] for i, n in enumerate(names)}
    return replace(protocol, preferences={**protocol.preferences, **prefs})


def map_parts_follow(protocol, objects, models, seed: int) -> dict:
    """Item 2's protocol change, through perception: learn under the protocol and under a rotated
    one; the fraction of (multi-part object, task) whose MAP part is the protocol's preferred part."""
    out = {}
    for name, prot in (("default", protocol), ("rotated", rotated_protocol(protocol, objects))):
        demos = generate_demonstrations(prot, objects, rng=seed)
        kb = learn_knowledge(demos, {k: m for k, (m, _) in models.items()}, overlay=False)
        ok = []
        for obj in objects:
            if len(obj.parts) < 2:
                continue
            model, labels = models[ObjectRef.daily(obj.category, obj.variant).key]
            sem = _segment_semantics(model, labels, obj.part_names)
            for task in TASKS:
                want = prot.preferred_part(obj.category, obj.part_names, task)
                ok.append(sem[part_posterior(model, task, kb).map_part] == want)
        out[name] = round(float(np.mean(ok)), 4)
    out["n"] = len(ok)
    return out


def _correct(protocol, objects, models, kb, **posterior_options) -> list[bool]:
    """Per (object, task): is the semantic part of the MAP segment the protocol's preferred part?"""
    out = []
    for obj in objects:
        model, labels = models[ObjectRef.daily(obj.category, obj.variant).key]
        sem = _segment_semantics(model, labels, obj.part_names)
        for task in TASKS:
            post = part_posterior(model, task, kb, **posterior_options)
            out.append(sem[post.map_part] == protocol.preferred_part(obj.category, obj.part_names, task))
    return out


def _validation_accuracy(protocol, objects, models, kb, max_distance: float) -> float:
    """Mean of two validation scores: the objects against the whole knowledge base (unseen variants)
    and each object against the knowledge base without its category (unseen categories)."""
    seen = np.mean(_correct(protocol, objects, models, kb, max_distance=max_distance))
    unseen = []
    for obj in objects:
        others = tuple(o for o in kb.objects if o.name.split("/")[1] != obj.category)
        kb_minus = KnowledgeBase(others, kb.alpha, kb.classifier)
        unseen += _correct(protocol, [obj], models, kb_minus, max_distance=max_distance)
    return float(0.5 * (seen + np.mean(unseen)))


def region_accuracy(protocol, seed: int) -> dict:
    train_objs = [make_object(c, v) for c in CATEGORIES if c not in HELD_OUT for v in TRAIN_VARIANTS]
    test_objs = [make_object(c, v) for c in CATEGORIES if c not in HELD_OUT for v in TEST_VARIANTS]
    test_objs += [make_object(c, v) for c in HELD_OUT for v in HELD_OUT_VARIANTS]
    demos = generate_demonstrations(protocol, train_objs, rng=seed)
    train_models = _models([ObjectRef.daily(o.category, o.variant) for o in train_objs], seed)
    kb = learn_knowledge(demos, {k: m for k, (m, _) in train_models.items()})
    test_seed = seed + 1000  # a fresh scan, never the one learned from
    test_models = _models([ObjectRef.daily(o.category, o.variant) for o in test_objs], test_seed)
    # Validation (never scored as a result): other unseen variants of the training categories, other
    # scans; picks the pair threshold max_distance, which is then applied to the test objects.
    val_objs = [make_object(c, v) for c in CATEGORIES if c not in HELD_OUT for v in VALIDATION_VARIANTS]
    val_models = _models([ObjectRef.daily(o.category, o.variant) for o in val_objs], seed + 2000)
    val_acc = {c: _validation_accuracy(protocol, val_objs, val_models, kb, c) for c in MAX_DISTANCE_GRID}
    selected = min(MAX_DISTANCE_GRID, key=lambda c: (-val_acc[c], c))
    test_at_selected = float(np.mean(_correct(protocol, test_objs, test_models, kb, max_distance=selected)))
    per_task = {t: [] for t in TASKS}
    per_object = {}
    sensitivity = {c: [] for c in MAX_DISTANCE_SWEEP}
    literal = []
    for obj in test_objs:
        model, labels = test_models[ObjectRef.daily(obj.category, obj.variant).key]
        sem = _segment_semantics(model, labels, obj.part_names)
        row = {}
        for task in TASKS:
            post = part_posterior(model, task, kb)
            want = protocol.preferred_part(obj.category, obj.part_names, task)
            got = sem[post.map_part]
            ok = got == want
            per_task[task].append(ok)
            literal.append(sem[part_posterior(model, task, kb, combination_first=True).map_part] == want)
            for c in MAX_DISTANCE_SWEEP:
                sensitivity[c].append(sem[part_posterior(model, task, kb, max_distance=c).map_part] == want)
            row[task] = {
                "correct": ok,
                "map_part": got,
                "preferred": want,
                "source": post.source,
                "evidence": post.evidence[0].object if post.evidence else None,
            }
        per_object[obj.name] = row
    all_ok = [v for vs in per_task.values() for v in vs]
    held = [r[t]["correct"] for n, r in per_object.items() for t in TASKS if n.split("_v")[0] in HELD_OUT]
    return {
        "accuracy": round(float(np.mean(all_ok)), 4),
        "n": len(all_ok),
        "held_out_categories_accuracy": round(float(np.mean(held)), 4),
        "per_task": {t: round(float(np.mean(v)), 4) for t, v in per_task.items()},
        "per_object": {
            n: round(float(np.mean([r[t]["correct"] for t in TASKS])), 4) for n, r in per_object.items()
        },
        "combination_first_accuracy": round(float(np.mean(literal)), 4),
        "validation_accuracy_by_max_distance": {str(c): round(v, 4) for c, v in val_acc.items()},
        "selected_max_distance": selected,
        "accuracy_at_selected_max_distance": round(test_at_selected, 4),
        "max_distance_sweep": {str(c): round(float(np.mean(v)), 4) for c, v in sensitivity.items()},
        "details": per_object,
        "train": [o.name for o in train_objs],
    }


def run(seed: int = 0) -> dict:
    protocol = load_protocol()
    t0 = time.perf_counter()
    objects = [make_object(c, 0) for c in CATEGORIES]
    models = _models([ObjectRef.daily(o.category, 0) for o in objects], seed)
    _log(f"perceived {len(objects)} objects in {time.perf_counter() - t0:.1f} s")
    demos = generate_demonstrations(protocol, objects, rng=seed)
    demos_iid = generate_demonstrations(protocol, objects, rng=seed, sampling="iid")
    out = {"seed": seed, "n_demos": len(demos)}
    out["grasp_type"] = grasp_type_accuracy(demos, models)
    _log(f"1. grasp type accuracy {out['grasp_type']['accuracy']:.3f}")
    out["tables_quota"] = table_errors(protocol, objects, demos, models)
    out["tables_iid"] = table_errors(protocol, objects, demos_iid, models)
    out["tables_quota_by_surface"] = table_errors(protocol, objects, demos, models, by_surface=True)
    gt_models = _ground_truth_models([ObjectRef.daily(o.category, 0) for o in objects], seed)
    out["tables_quota_ground_truth_segments"] = table_errors(protocol, objects, demos, gt_models)
    out["tables_quota_ground_truth_segments_by_surface"] = table_errors(
        protocol, objects, demos, gt_models, by_surface=True
    )
    _log(
        f"2. P(C|T) max abs error: quota {out['tables_quota']['max_abs_error']}, "
        f"iid {out['tables_iid']['max_abs_error']}"
    )
    out["map_parts_follow_protocol"] = map_parts_follow(protocol, objects, models, seed)
    out["map_parts_follow_protocol_ground_truth_segments"] = map_parts_follow(
        protocol, objects, gt_models, seed
    )
    _log(f"2b. MAP parts follow the protocol: {out['map_parts_follow_protocol']}")
    out["region"] = region_accuracy(protocol, seed)
    _log(f"3. region accuracy {out['region']['accuracy']:.3f} over {out['region']['n']} object x task")
    out["wall_s"] = round(time.perf_counter() - t0, 1)
    return out


def _print_text(r: dict) -> None:
    g = r["grasp_type"]
    print(
        f"1. grasp-type accuracy on held-out subjects: {g['accuracy']:.3f} (n={g['n_test']}) "
        f"per class {g['per_class']}"
    )
    print(f"   (one global set of thresholds instead of per object: {g['global_thresholds_accuracy']:.3f})")
    names = (
        "tables_quota",
        "tables_iid",
        "tables_quota_by_surface",
        "tables_quota_ground_truth_segments",
        "tables_quota_ground_truth_segments_by_surface",
    )
    for name in names:
        t = r[name]
        print(f"2. {name}: max |P(C|T) - protocol| = {t['max_abs_error']:.3f}")
        for obj, row in t["per_object"].items():
            print(f"     {obj:14s} {row['max_abs_error']:.3f}  {row['per_task']}  segments={row['segments']}")
    for key, what in (("", "perceived"), ("_ground_truth_segments", "ground-truth segments")):
        f = r["map_parts_follow_protocol" + key]
        print(
            f"2b. MAP part = protocol's preferred part (known objects, {what}, n={f['n']}): "
            f"default protocol {f['default']:.3f}, rotated protocol {f['rotated']:.3f}"
        )
    reg = r["region"]
    print(
        f"3. region accuracy on unknown objects: {reg['accuracy']:.3f} (n={reg['n']}), "
        f"held-out categories {reg['held_out_categories_accuracy']:.3f}"
    )
    print(f"   per task: {reg['per_task']}")
    print(f"   with the literal same-combination-first rule: {reg['combination_first_accuracy']:.3f}")
    print(
        f"   max_distance chosen on validation variants {VALIDATION_VARIANTS}: "
        f"{reg['selected_max_distance']} "
        f"(validation {reg['validation_accuracy_by_max_distance']}) -> test accuracy "
        f"{reg['accuracy_at_selected_max_distance']:.3f}"
    )
    print(f"   sensitivity on the test objects, other max_distance: {reg['max_distance_sweep']}")
    for obj, acc in reg["per_object"].items():
        wrong = [
            f"{t}: got {d['map_part']} want {d['preferred']} ({d['source']}, {d['evidence']})"
            for t, d in reg["details"][obj].items()
            if not d["correct"]
        ]
        print(f"     {obj:16s} {acc:.2f}  {'; '.join(wrong)}")
    print(f"wall {r['wall_s']} s")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON document")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--seeds", type=int, default=1, help="repeat with seeds seed .. seed+N-1 and summarise")
    args = ap.parse_args(argv)
    runs = [run(args.seed + i) for i in range(max(1, args.seeds))]
    summary = summarise(runs)
    if args.json:
        print(json.dumps(runs[0] if len(runs) == 1 else {"runs": runs, "summary": summary}, indent=1))
    else:
        for r in runs:
            print(f"=== seed {r['seed']}")
            _print_text(r)
        if len(runs) > 1:
            print("=== summary over seeds (mean, min, max)")
            for k, v in summary.items():
                print(f"   {k:44s} {v['mean']:.3f}  [{v['min']:.3f}, {v['max']:.3f}]")
    return 0


def summarise(runs: list[dict]) -> dict:
    """Mean, min and max over runs of the headline figures."""
    figures = {
        "1. grasp-type accuracy": lambda r: r["grasp_type"]["accuracy"],
        "2. max |P(C|T) err|, perceived, quota": lambda r: r["tables_quota"]["max_abs_error"],
        "2. max |P(C|T) err|, ground-truth segments": lambda r: r["tables_quota_ground_truth_segments"][
            "max_abs_error"
        ],
        "2b. MAP follows rotated protocol": lambda r: r["map_parts_follow_protocol"]["rotated"],
        "2b. ... with ground-truth segments": lambda r: r["map_parts_follow_protocol_ground_truth_segments"][
            "rotated"
        ],
        "3. region accuracy (all unknown)": lambda r: r["region"]["accuracy"],
        "3. region accuracy (held-out categories)": lambda r: r["region"]["held_out_categories_accuracy"],
        "3. region accuracy, max_distance by validation": lambda r: r["region"][
            "accuracy_at_selected_max_distance"
        ],
        "   (selected max_distance)": lambda r: r["region"]["selected_max_distance"],
    }
    out = {}
    for name, get in figures.items():
        v = np.array([get(r) for r in runs], dtype=float)
        out[name] = {
            "mean": round(float(v.mean()), 4),
            "min": round(float(v.min()), 4),
            "max": round(float(v.max()), 4),
        }
    return out


if __name__ == "__main__":
    sys.exit(run_script(main))
