"""Which clouds are rings? ``ring_frame`` over every object, three sensors, three seeds.

    OMP_NUM_THREADS=1 python -m benchmarks.bench_rings [--objects daily,../shared/objects/object_sim,rings]
        [--sensors laser,inhand,depth] [--seeds 3] [--ring-prefix torus] [--json]

For each object (the daily set's unseen variants and every mesh of the folders), sensor (a laser
scan, an in-hand exploration, one depth view on the table) and seed, 5,000 points are perceived,
and the points synthesis reads of them (``planner.grasping.plan.synthesis_points``: smoothed where
the cloud is noisy, as an in-hand exploration's is) go through
``planner.grasping.contacts.ring_frame``, which tells the planner to pinch across a ring's tube
(with the table's height where the sensor knows it: one depth view). The objects whose names start
with ``--ring-prefix`` are the rings (the real meshes' three tori), and so are those of ``--objects
rings``: tori of other radii, a washer, a flat ring and a roll of tape (``object_sets.made_rings``);
every other one found is a false ring. Prints per sensor the rings found and the false rings, and
for each ring found the error of its centre circle's radius and of its section's half width across
and half height against the mesh's (lying flat: the centre circle's radius the mean of the inner and
outer edges' radii about the vertical axis through the mesh's centre).
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from benchmarks import run_script


def _true_ring(mesh) -> tuple[float, float, float]:
    """(centre circle radius, the section's half width across and half height) of a ring mesh lying
    flat, m."""
    v = mesh.vertices - mesh.bounding_box.centroid
    rho = np.hypot(v[:, 0], v[:, 1])
    return 0.5 * float(rho.min() + rho.max()), 0.5 * float(np.ptp(rho)), 0.5 * float(np.ptp(v[:, 2]))


def run(objects: str, sensors: list[str], seeds, ring_prefix: str, log=None) -> dict:
    import planner
    from benchmarks.cli import sense_cloud
    from benchmarks.object_sets import resolve_set
    from planner.grasping.contacts import ring_frame
    from planner.grasping.plan import synthesis_points

    rows = []
    for obj in [o for name in objects.split(",") if name for o in resolve_set(name)]:
        is_ring = obj.name.startswith((ring_prefix, "ring_"))
        truth = _true_ring(obj.mesh) if is_ring else None
        for sensor in sensors:
            for seed in seeds:
                cloud = sense_cloud(obj.source, sensor, 5000, seed)  # a depth camera knows the table
                model = planner.perceive(
                    cloud.points, rng=seed, origins=cloud.origins, support_z=cloud.support_z
                )
                ring = ring_frame(synthesis_points(model), support_z=cloud.support_z)
                row = {
                    "object": obj.name,
                    "sensor": sensor,
                    "seed": seed,
                    "ring": is_ring,
                    "found": ring is not None,
                }
                if ring is not None and truth is not None:
                    row["radius_err_mm"] = round(1e3 * (ring.radius - truth[0]), 2)
                    row["tube_err_mm"] = round(1e3 * (ring.tube - truth[1]), 2)
                    row["height_err_mm"] = round(1e3 * (ring.height - truth[2]), 2)
                rows.append(row)
        if log:
            log(f"{obj.name}: {sum(r['found'] for r in rows if r['object'] == obj.name)} found")
    summary = {}
    for sensor in sensors:
        mine = [r for r in rows if r["sensor"] == sensor]
        rings = [r for r in mine if r["ring"]]
        summary[sensor] = {
            "rings": len(rings),
            "found": sum(r["found"] for r in rings),
            "others": len(mine) - len(rings),
            "false": sum(r["found"] for r in mine if not r["ring"]),
        }
    return {"rows": rows, "summary": summary}


def main(argv: list[str] | None = None) -> int:
    from benchmarks import OBJECT_SIM

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--objects", default=f"daily,{OBJECT_SIM},rings")
    ap.add_argument("--sensors", default="laser,inhand,depth")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--ring-prefix", default="torus")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    sensors = [s for s in args.sensors.split(",") if s]
    doc = run(args.objects, sensors, range(args.seeds), args.ring_prefix,
              log=lambda m: print(m, file=sys.stderr, flush=True))  # fmt: skip
    if args.json:
        print(json.dumps(doc))
        return 0
    for sensor, s in doc["summary"].items():
        print(f"{sensor:7s} rings found {s['found']} of {s['rings']} clouds; false rings {s['false']} of "
              f"{s['others']} clouds of other objects")  # fmt: skip
    for r in doc["rows"]:
        if r["found"] and r["ring"]:
            print(f"  {r['sensor']:7s} {r['object']:16s} seed {r['seed']}  centre circle "
                  f"{r['radius_err_mm']:+.2f} mm  section across {r['tube_err_mm']:+.2f} mm, "
                  f"height {r['height_err_mm']:+.2f} mm")  # fmt: skip
        elif r["found"] != r["ring"]:
            print(f"  {r['sensor']:7s} {r['object']:16s} seed {r['seed']}  "
                  + ("not found" if r["ring"] else "FALSE RING"))  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(run_script(main))
