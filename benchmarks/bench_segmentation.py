"""Segmentation against the ground-truth parts of the ``daily`` set, both modes, both sensors.

    python -m benchmarks.bench_segmentation [--variants 5] [--seed 0] [--n-points 5000] [--json]
        [--convex-options '{"geon_merge": true}'] [--single-seeds 3]

For every object variant and sensor, one cloud is drawn and segmented by each mode (``convex``, the
default, and ``gmm``, the paper's). Parts are matched to segments by the Hungarian method on the
IoU matrix (points of a true part vs points of a segment; outliers belong to no segment); a part left
unmatched scores 0. Printed per mode and sensor: median part IoU over all parts and over the small
parts (handle, neck, head, cap), how often the chosen K equals the true part count, how often an
object of several parts collapsed into one segment, and the segmentation time (median wall and
process CPU milliseconds). Then per object (both sensors pooled), and the occupancy-grid build time.
Run with ``OMP_NUM_THREADS=1`` to measure one core. Targets (issue 2, item 2), best mode: median IoU
>= 0.9 over all parts, >= 0.85 over small parts, collapsed in <= 5 % of runs.

Then the single-part shapes: procedural boxes, cylinders, a sphere, a capsule and a cone, and the real
primitive meshes of ``../shared/objects/object_sim`` (cubes, cylinders, spheres, pyramids; read there at
run time when present, never copied), each drawn by both sensors with seeds ``seed .. seed +
single_seeds - 1`` and segmented by the default mode: the share of runs kept in one segment (K = 1)
per sensor, and the mean share of points outside the largest segment (issue 2: segmentation must
not cut simple shapes).

``--convex-options`` passes options to the convex mode, for ablations: e.g.
``'{"geon_merge": false, "geon_refine": false, "geon_split": false}'`` is the mode without its
superquadric tests (convexity and cross-section steps only), and ``'{"junctions": false}'`` the mode
without the waist cue (a neck between two stacked parts, see ``planner.perception.profiles``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import defaultdict

import numpy as np
import trimesh
from scipy.optimize import linear_sum_assignment

from benchmarks import OBJECT_SIM, run_script
from planner.perception.occupancy import OccupancyGrid
from planner.perception.segmentation import MODES, segment
from sim.meshes import load_mesh
from sim.objects import object_set
from sim.sensors import SENSORS

#: Semantic parts reported separately: the small, grasp-relevant ones.
SMALL_PARTS = ("handle", "neck", "head", "cap")


def part_ious(true_labels: np.ndarray, labels: np.ndarray, n_parts: int) -> np.ndarray:
    """(n_parts,) IoU of every true part with its Hungarian-matched segment (0 if unmatched)."""
    segs = np.unique(labels[labels >= 0])
    if len(segs) == 0:
        return np.zeros(n_parts)
    t = (true_labels[:, None] == np.arange(n_parts)[None, :]).astype(np.int64)
    s = (labels[:, None] == segs[None, :]).astype(np.int64)
    inter = t.T @ s
    union = t.sum(axis=0)[:, None] + s.sum(axis=0)[None, :] - inter
    iou = np.where(union > 0, inter / np.maximum(union, 1), 0.0)
    rows, cols = linear_sum_assignment(-iou)
    out = np.zeros(n_parts)
    out[rows] = iou[rows, cols]
    return out


def run(variants: int, seed: int, n_points: int, convex_options: dict | None = None) -> dict:
    runs = []
    grid_ms = []
    for obj in object_set("daily", variants=variants):
        for sensor in ("laser", "inhand"):
            cloud = SENSORS[sensor](obj, n_points, rng=seed * 100_003 + obj.variant)
            t0 = time.perf_counter()
            OccupancyGrid.from_points(cloud.points)
            grid_ms.append(1000 * (time.perf_counter() - t0))
            for mode in MODES:
                w0, c0 = time.perf_counter(), time.process_time()
                extra = (convex_options or {}) if mode == "convex" else {}
                seg = segment(cloud.points, mode=mode, rng=seed, **extra)
                wall, cpu = 1000 * (time.perf_counter() - w0), 1000 * (time.process_time() - c0)
                ious = part_ious(cloud.labels, seg.labels, len(obj.parts))
                runs.append(
                    {
                        "object": obj.category,
                        "variant": obj.variant,
                        "sensor": sensor,
                        "mode": mode,
                        "k": seg.k,
                        "true_k": len(obj.parts),
                        "parts": list(obj.part_names),
                        "iou": [round(float(v), 4) for v in ious],
                        "wall_ms": wall,
                        "cpu_ms": cpu,
                    }
                )
            print(f"{obj.name} {sensor}", file=sys.stderr)
    return {
        "variants": variants,
        "seed": seed,
        "convex_options": convex_options or {},
        "n_points": n_points,
        "summary": [_summary(runs, mode, sensor) for mode in MODES for sensor in ("laser", "inhand", "both")],
        "objects": [
            _per_object(runs, mode, name) for mode in MODES for name in sorted({r["object"] for r in runs})
        ],
        "grid_ms_median": float(np.median(grid_ms)),
        "runs": runs,
    }


#: Real single-part meshes, beside the repository (not part of it).
REAL_PRIMITIVES = OBJECT_SIM
_REAL_NAMES = tuple(
    f"{shape}{size}" for shape in ("cube", "cylinder", "sphere", "pyramid") for size in ("large", "small")
)


def single_part_shapes() -> dict[str, trimesh.Trimesh]:
    """Simple one-part shapes (metres): procedural ones, and the real primitive meshes if present."""
    shapes = {
        "box_6x4x3": trimesh.creation.box(extents=(0.06, 0.04, 0.03)),
        "box_12x3x3": trimesh.creation.box(extents=(0.12, 0.03, 0.03)),
        "cyl_r3_h10": trimesh.creation.cylinder(radius=0.03, height=0.10, sections=48),
        "cyl_r5_h3": trimesh.creation.cylinder(radius=0.05, height=0.03, sections=48),
        "sphere_r4": trimesh.creation.icosphere(subdivisions=3, radius=0.04),
        "capsule": trimesh.creation.capsule(height=0.08, radius=0.02),
        "cone": trimesh.creation.cone(radius=0.04, height=0.08, sections=48),
    }
    for name in _REAL_NAMES:
        path = REAL_PRIMITIVES / name / f"{name}.stl"
        if path.is_file():
            shapes["real_" + name] = load_mesh(path)
    return shapes


def run_single_part(seed: int, n_seeds: int, n_points: int, convex_options: dict | None = None) -> dict:
    """K = 1 rate and mean share of points outside the largest segment, per sensor, on single parts."""
    rows = []
    for name, mesh in single_part_shapes().items():
        for sensor in ("laser", "inhand"):
            for s in range(seed, seed + n_seeds):
                seg = segment(SENSORS[sensor](mesh, n_points, rng=s).points, rng=s, **(convex_options or {}))
                counts = np.bincount(seg.labels[seg.labels >= 0])
                rows.append(
                    {
                        "shape": name,
                        "sensor": sensor,
                        "seed": s,
                        "k": seg.k,
                        "outside": 1 - counts.max() / counts.sum(),
                    }
                )
            print(f"{name} {sensor}", file=sys.stderr)
    summary = {
        sensor: {
            "runs": len([r for r in rows if r["sensor"] == sensor]),
            "whole": float(np.mean([r["k"] == 1 for r in rows if r["sensor"] == sensor])),
            "outside_mean": float(np.mean([r["outside"] for r in rows if r["sensor"] == sensor])),
        }
        for sensor in ("laser", "inhand")
    }
    return {"seeds": [seed, seed + n_seeds - 1], "summary": summary, "rows": rows}


def _print_single(res: dict) -> None:
    shapes = sorted({r["shape"] for r in res["rows"]}, key=[r["shape"] for r in res["rows"]].index)
    print(f"\nsingle-part shapes ({len(shapes)}), seeds {res['seeds'][0]}..{res['seeds'][1]}: K per run")
    for name in shapes:
        cells = []
        for sensor in ("laser", "inhand"):
            ks = [r["k"] for r in res["rows"] if r["shape"] == name and r["sensor"] == sensor]
            cells.append(f"{sensor}: " + " ".join(map(str, ks)))
        print(f"  {name:20s} " + " | ".join(cells))
    for sensor, s in res["summary"].items():
        print(
            f"single-part {sensor:7s} runs {s['runs']:3d}  K=1 rate {s['whole']:.2f}  "
            f"points outside the largest segment {s['outside_mean']:.3f}"
        )


def _summary(runs: list[dict], mode: str, sensor: str) -> dict:
    sel = [r for r in runs if r["mode"] == mode and (sensor == "both" or r["sensor"] == sensor)]
    all_iou = [v for r in sel for v in r["iou"]]
    small = [v for r in sel for v, n in zip(r["iou"], r["parts"], strict=True) if n in SMALL_PARTS]
    multi = [r for r in sel if r["true_k"] > 1]
    return {
        "mode": mode,
        "sensor": sensor,
        "runs": len(sel),
        "iou_median": float(np.median(all_iou)),
        "iou_mean": float(np.mean(all_iou)),
        "small_iou_median": float(np.median(small)),
        "small_iou_mean": float(np.mean(small)),
        "k_correct": float(np.mean([r["k"] == r["true_k"] for r in sel])),
        "collapsed": float(np.mean([r["k"] == 1 for r in multi])) if multi else 0.0,
        "wall_ms_median": float(np.median([r["wall_ms"] for r in sel])),
        "cpu_ms_median": float(np.median([r["cpu_ms"] for r in sel])),
    }


def _per_object(runs: list[dict], mode: str, name: str) -> dict:
    sel = [r for r in runs if r["mode"] == mode and r["object"] == name]
    per_part = defaultdict(list)
    for r in sel:
        for v, n in zip(r["iou"], r["parts"], strict=True):
            per_part[n].append(v)
    ks = defaultdict(int)
    for r in sel:
        ks[r["k"]] += 1
    return {
        "mode": mode,
        "object": name,
        "true_k": sel[0]["true_k"],
        "k_counts": dict(sorted(ks.items())),
        "part_iou_median": {n: float(np.median(v)) for n, v in per_part.items()},
    }


def _print(res: dict) -> None:
    print(
        f"segmentation on the daily set: {res['variants']} variants x 2 sensors, {res['n_points']} points, "
        f"seed {res['seed']}; convex options {res['convex_options']}; "
        "IoU by Hungarian matching of parts to segments"
    )
    head = f"{'mode':7s} {'sensor':7s} {'runs':>4s} {'IoU med':>7s} {'small med':>9s} {'small mean':>10s} "
    print(head + f"{'K ok':>5s} {'collapsed':>9s} {'wall ms':>7s} {'cpu ms':>6s}")
    for s in res["summary"]:
        cells = [
            f"{s['mode']:7s} {s['sensor']:7s} {s['runs']:4d}",
            f"{s['iou_median']:7.3f} {s['small_iou_median']:9.3f} {s['small_iou_mean']:10.3f}",
            f"{s['k_correct']:5.2f} {s['collapsed']:9.3f}",
            f"{s['wall_ms_median']:7.1f} {s['cpu_ms_median']:6.1f}",
        ]
        print(" ".join(cells))
    print("\nper object (both sensors): K chosen (count) and median IoU per part")
    for o in res["objects"]:
        parts = " ".join(f"{n}={v:.2f}" for n, v in o["part_iou_median"].items())
        print(f"{o['mode']:7s} {o['object']:13s} true K={o['true_k']} K={o['k_counts']}  {parts}")
    print(f"\noccupancy grid from {res['n_points']} points: median {res['grid_ms_median']:.1f} ms")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variants", type=int, default=5, help="variants per category (0 .. N-1)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--n-points", type=int, default=5000)
    ap.add_argument("--json", action="store_true", help="print one JSON document instead of the table")
    ap.add_argument(
        "--convex-options",
        type=json.loads,
        default={},
        help="JSON options of the convex mode, e.g. geon_merge",
    )
    ap.add_argument(
        "--single-seeds", type=int, default=3, help="seeds per single-part shape and sensor (0: skip)"
    )
    args = ap.parse_args(argv)
    res = run(args.variants, args.seed, args.n_points, args.convex_options)
    if args.single_seeds > 0:
        res["single_part"] = run_single_part(args.seed, args.single_seeds, args.n_points, args.convex_options)
    if args.json:
        print(json.dumps(res))
    else:
        _print(res)
        if "single_part" in res:
            _print_single(res["single_part"])


if __name__ == "__main__":
    sys.exit(run_script(main))
