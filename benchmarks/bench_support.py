"""Do the fitted superquadrics claim surface that is not there? Three figures per part on real meshes.

    OMP_NUM_THREADS=1 python -m benchmarks.bench_support [--objects ../shared/objects/object_sim]
        [--sensors laser,inhand,depth1,depth2] [--seeds 3] [--against points|truth] [--json]

For every mesh, sensor and seed, the object is scanned (5,000 points; ``depthV``: V depth cameras on
an orbit at 30 degrees elevation, the first at an azimuth drawn from the seed, the object on a table)
and perceived; each part's superquadric surface is sampled (2,000 area-uniform points) and measured
against a reference: the cloud itself (``--against points``, issue "Perception, second pass") or the
true mesh (``--against truth``, issue "Perception from depth cameras": its bounds, its convex hull and
50,000 points of its surface):

* *overshoot*: how far the surface reaches beyond the bounding box of the reference (mm, the
  largest over the samples);
* *outside*: the fraction of the samples more than 1 cm outside the convex hull of the reference;
* *unsupported*: the fraction of the samples farther than 1 cm from every reference point.

A cloud is *supported* when every part has overshoot <= 10 mm, outside <= 5 % and unsupported <= 40 %
(loose on purpose: a closed superquadric over an open cup leaves its lid unsupported). Prints per
sensor the fraction of clouds supported (targets of issue "Perception, second pass": >= 95 % laser,
>= 90 % in-hand) and, for each object, its worst part over the seeds.

The three figures cannot see a superquadric that shrank onto a patch of its points (it claims no
surface that is not there), so a fourth is printed beside them, not part of
*supported*: each part's *fit*, the median distance of its own points to its superquadric
(``Part.fit_error``), with the parts over :data:`MISFIT_MM`.
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from pathlib import Path

import numpy as np

from benchmarks import OBJECT_SIM, run_script

OVERSHOOT_MM, OUTSIDE, UNSUPPORTED = 10.0, 0.05, 0.40
FAR = 0.01  # 1 cm
#: A part whose points lie a median of more than this from its superquadric (mm) is listed as a misfit.
MISFIT_MM = 5.0


def part_figures(sq, points: np.ndarray, hull_eq: np.ndarray, tree, rng) -> dict:
    """The three figures of one superquadric against the object's points (module doc)."""
    s = sq.sample_surface(2000, rng)
    lo, hi = points.min(axis=0), points.max(axis=0)
    beyond = np.maximum(np.maximum(lo - s, s - hi), 0.0)
    overshoot = float(np.linalg.norm(beyond, axis=1).max())
    outside = float(np.mean((s @ hull_eq[:, :3].T + hull_eq[:, 3]).max(axis=1) > FAR))
    unsupported = float(np.mean(tree.query(s)[0] > FAR))
    return {
        "overshoot_mm": round(1e3 * overshoot, 1),
        "outside": round(outside, 3),
        "unsupported": round(unsupported, 3),
    }


def is_supported(f: dict) -> bool:
    return f["overshoot_mm"] <= OVERSHOOT_MM and f["outside"] <= OUTSIDE and f["unsupported"] <= UNSUPPORTED


def _badness(f: dict) -> float:
    return max(f["overshoot_mm"] / OVERSHOOT_MM, f["outside"] / OUTSIDE, f["unsupported"] / UNSUPPORTED)


def scan(source, sensor: str, seed: int, n_points: int = 5000):
    """The cloud of ``source`` seen by ``sensor`` ("laser", "inhand" or "depthV") with ``seed``: the
    command line's own sensing (``benchmarks.cli.sense_cloud``), V depth cameras for "depthV"."""
    from benchmarks.cli import sense_cloud

    if sensor.startswith("depth"):
        return sense_cloud(source, "depth", n_points, seed, int(sensor[5:] or 1))
    return sense_cloud(source, sensor, n_points, seed)


def _check_sensor(sensor: str) -> str:
    from sim.sensors import SENSORS

    if sensor in SENSORS or (
        sensor.startswith("depth") and (sensor[5:] or "1").isdigit() and int(sensor[5:] or 1) >= 1
    ):
        return sensor
    raise SystemExit(f"unknown sensor {sensor!r}: laser, inhand or depthV (V >= 1 views)")


def run(folder: Path, sensors, seeds, n_points: int = 5000, log=None, against: str = "points") -> dict:
    from scipy.spatial import ConvexHull, cKDTree

    from benchmarks.object_sets import mesh_folder
    from planner.perception.perceive import perceive

    objects = mesh_folder(folder)
    rows = []
    for obj in objects:
        truth = None
        if against == "truth":
            import trimesh

            mesh = obj.source
            ref = trimesh.sample.sample_surface(mesh, 50_000, seed=0)[0]
            truth = (mesh.vertices, ConvexHull(mesh.vertices).equations, cKDTree(ref))
        for sensor in sensors:
            for seed in seeds:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    cloud = scan(obj.source, sensor, seed, n_points)
                    pts = cloud.points
                    model = perceive(pts, rng=seed, origins=cloud.origins, support_z=cloud.support_z)
                if truth is None:
                    ref_pts, hull_eq, tree = pts, ConvexHull(pts).equations, cKDTree(pts)
                else:
                    ref_pts, hull_eq, tree = truth
                rng = np.random.default_rng(seed)
                parts = [
                    {
                        "part": p.index,
                        "primitive": p.primitive,
                        **part_figures(p.superquadric, ref_pts, hull_eq, tree, rng),
                        "fit_mm": round(1e3 * p.fit_error, 2),
                    }  # fmt: skip
                    for p in model.parts
                ]
                rows.append({"object": obj.name, "sensor": sensor, "seed": seed, "parts": parts,
                             "supported": all(is_supported(f) for f in parts)})  # fmt: skip
            if log:
                ok = [r["supported"] for r in rows if r["object"] == obj.name and r["sensor"] == sensor]
                log(f"{obj.name:16s} {sensor:7s} supported {sum(ok)}/{len(ok)}")
    summary = {}
    for sensor in sensors:
        rs = [r for r in rows if r["sensor"] == sensor]
        fits = np.array([f["fit_mm"] for r in rs for f in r["parts"]])
        summary[sensor] = {
            "clouds": len(rs),
            "supported": round(float(np.mean([r["supported"] for r in rs])), 4),
            "parts": len(fits),
            "fit_mm_median": round(float(np.median(fits)), 2),
            "fit_mm_p90": round(float(np.percentile(fits, 90)), 2),
            "misfits": int(np.sum(fits > MISFIT_MM)),
        }
    return {"summary": summary, "rows": rows}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--objects", type=Path, default=OBJECT_SIM)
    ap.add_argument("--sensors", default="laser,inhand")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--against", choices=("points", "truth"), default="points")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    sensors = [_check_sensor(s) for s in args.sensors.split(",") if s]
    doc = run(
        args.objects,
        sensors,
        range(args.seeds),
        log=lambda m: print(m, file=sys.stderr, flush=True),
        against=args.against,
    )
    if args.json:
        print(json.dumps(doc))
        return 0
    for sensor, s in doc["summary"].items():
        print(f"{sensor}: {s['supported']:.3f} of {s['clouds']} clouds supported (against {args.against}); "
              f"parts' points to their surface: median {s['fit_mm_median']:.2f} mm, "
              f"p90 {s['fit_mm_p90']:.2f}, "
              f"{s['misfits']} of {s['parts']} parts over {MISFIT_MM:g} mm")  # fmt: skip
    print("worst part of each object (over seeds), the unsupported ones:")
    for sensor in sensors:
        worst: dict = {}
        for r in doc["rows"]:
            if r["sensor"] != sensor:
                continue
            for f in r["parts"]:
                if r["object"] not in worst or _badness(f) > _badness(worst[r["object"]]):
                    worst[r["object"]] = {**f, "seed": r["seed"]}
        for name, f in sorted(worst.items(), key=lambda kv: -_badness(kv[1])):
            if not is_supported(f):
                print(f"  {sensor:7s} {name:16s} seed {f['seed']} part {f['part']} {f['primitive']:<16} "
                      f"overshoot {f['overshoot_mm']:6.1f} mm  outside {100 * f['outside']:5.1f} %  "
                      f"unsupported {100 * f['unsupported']:5.1f} %")  # fmt: skip
    misfits = [(r, f) for r in doc["rows"] for f in r["parts"] if f["fit_mm"] > MISFIT_MM]
    if misfits:
        print(f"parts whose points lie a median of more than {MISFIT_MM:g} mm from their surface:")
        for r, f in sorted(misfits, key=lambda rf: -rf[1]["fit_mm"]):
            print(f"  {r['sensor']:7s} {r['object']:16s} seed {r['seed']} part {f['part']} "
                  f"{f['primitive']:<16} {f['fit_mm']:6.1f} mm")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(run_script(main))
