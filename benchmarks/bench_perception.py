"""Speed of whole perception (segmentation and fits; the grid is fused on first use) on 5,000-point
clouds of the daily set (variant 0 of each category), or of another object set.

    python -m benchmarks.bench_perception [--repeats 5] [--n-points 5000] [--sensor S|depth] [--deform M]
        [--fit-passes 5] [--objects daily|rings|FOLDER] [--json]

Prints per object the median wall time of ``planner.perceive`` over repeats and its stages, its median
process CPU time (one core's work: steadier than wall time on a shared machine), and the medians over
all objects. Target (issue 2, item 3): median <= 100 ms on one core. Run it with
``OMP_NUM_THREADS=1`` to measure one core. ``--deform`` passes a deformation mode to every part's fit
(default: perceive's own policy, bend/taper-capable fits on the smaller parts).

``fit min`` is the steady figure for before/after comparisons on a shared machine: the parts that
perceive fitted, each fitted again ``--fit-passes`` times with the same options, one by one (perceive
fits them side by side, which is faster), the fastest pass of each part summed per object (0 passes:
not measured).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from benchmarks import run_script
from benchmarks.cli import sense_cloud
from benchmarks.object_sets import resolve_set
from planner.perception.fitting import _fit_points
from planner.perception.perceive import part_deformation, perceive
from sim.objects import object_set
from sim.sensors import SENSORS


def fit_min_ms(model, passes: int, deform: str | None = None) -> float:
    """Sum over a model's parts of the fastest of ``passes`` fits of the part's points, ms."""
    total = 0.0
    for part in model.parts:
        mode = part_deformation(part.index, deform)
        best = np.inf
        for _ in range(passes):
            t0 = time.perf_counter()
            _fit_points(part.points, rng=0, deform=mode)
            best = min(best, time.perf_counter() - t0)
        total += 1000 * best
    return float(total)


def _objects(name: str) -> list[tuple[str, object, int | None]]:
    """(name, what the sensors take, true part count or None) of each object of a set."""
    if name == "daily":
        return [(obj.name, obj, len(obj.parts)) for obj in object_set("daily")]
    return [(o.name, o.source, len(o.part_names) if o.parts_known else None) for o in resolve_set(name)]


def run(
    repeats: int, n_points: int, sensor: str, seed: int, deform: str | None = None, fit_passes: int = 5,
    objects: str = "daily",
) -> dict:  # fmt: skip
    rows = []
    for name, source, true_k in _objects(objects):
        cloud = sense_cloud(source, sensor, n_points, seed)  # "depth": one Kinect-like view, 320 x 240
        kw = {"origins": cloud.origins, "support_z": cloud.support_z}
        perceive(cloud.points, rng=seed, deform=deform, **kw)  # warm-up: imports, caches
        times, cpu, stages = [], [], []
        for r in range(repeats):
            t0, c0 = time.perf_counter(), time.process_time()
            model = perceive(cloud.points, rng=seed + r, deform=deform, **kw)
            times.append(1000 * (time.perf_counter() - t0))
            cpu.append(1000 * (time.process_time() - c0))
            stages.append(model.timings_ms)
        rows.append(
            {
                "object": name,
                "k": model.k,
                "true_k": true_k,
                "ms": float(np.median(times)),
                "cpu_ms": float(np.median(cpu)),
                "fit_min_ms": fit_min_ms(model, fit_passes, deform) if fit_passes > 0 else float("nan"),
                **{f"{s}_ms": float(np.median([st[s] for st in stages])) for s in ("segmentation", "fit")},
            }
        )
    return {
        "n_points": n_points,
        "sensor": sensor,
        "objects": objects,
        "deform": deform or "default",
        "repeats": repeats,
        "rows": rows,
        "median_ms": float(np.median([r["ms"] for r in rows])),
        "median_cpu_ms": float(np.median([r["cpu_ms"] for r in rows])),
        "max_ms": float(np.max([r["ms"] for r in rows])),
        "fit_passes": fit_passes,
        "median_fit_min_ms": float(np.median([r["fit_min_ms"] for r in rows])),
        "sum_fit_min_ms": float(np.sum([r["fit_min_ms"] for r in rows])),
    }


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--n-points", type=int, default=5000)
    ap.add_argument("--sensor", default="laser", choices=sorted(SENSORS) + ["depth"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--deform", default=None, choices=["none", "taper", "bend", "auto"])
    ap.add_argument("--fit-passes", type=int, default=5, help="passes of the steady fit timing (0: off)")
    ap.add_argument("--objects", default="daily", help="'daily' (variant 0), 'rings' or a mesh folder")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    res = run(args.repeats, args.n_points, args.sensor, args.seed, args.deform, args.fit_passes, args.objects)
    if args.json:
        print(json.dumps(res))
        return
    seen = f"{res['n_points']} {res['sensor']} points"
    if res["sensor"] == "depth":
        seen = "one depth view (320 x 240) of each object"
    print(f"perceive on {seen}, deform {res['deform']}, median of {res['repeats']} runs")
    print(f"{'object':<16}{'k':>3}{'true':>5}{'total ms':>10}{'cpu ms':>8}{'seg':>8}{'fit':>8}{'fit min':>9}")
    for r in res["rows"]:
        true_k = "-" if r["true_k"] is None else r["true_k"]
        print(
            f"{r['object']:<16}{r['k']:>3}{true_k:>5}{r['ms']:>10.1f}{r['cpu_ms']:>8.1f}"
            f"{r['segmentation_ms']:>8.1f}{r['fit_ms']:>8.1f}{r['fit_min_ms']:>9.1f}"
        )
    print(
        f"median over objects: {res['median_ms']:.1f} ms wall (max {res['max_ms']:.1f} ms), "
        f"{res['median_cpu_ms']:.1f} ms CPU; target <= 100 ms on one core"
    )
    if res["fit_passes"] > 0:
        print(
            f"fit stage, fastest of {res['fit_passes']} passes per part: "
            f"median {res['median_fit_min_ms']:.1f} ms an object, {res['sum_fit_min_ms']:.1f} ms over all"
        )


if __name__ == "__main__":
    sys.exit(run_script(main))
