"""Superquadric recovery after the EMS protocol (issue 2, item 1), with a plain-LM baseline beside it.

    python -m benchmarks.bench_superquadric [--shapes 30] [--seed 0] [--json]

Random superquadrics: semi-axes U[2, 8] cm, eps1, eps2 U[0.1, 1.9], a uniformly random rotation and a
centre U[-5, 5] cm per axis; 1000 area-uniform surface points each. Conditions:

- ``clean``: the points as sampled;
- ``noise``: plus 1 mm isotropic Gaussian noise;
- ``outliers``: 1 mm noise plus 250 points uniform in an axis-aligned cube of half-side 1.5 x the
  largest semi-axis around the centre;
- ``half``: the sampled points on one side of a random plane through the centre (about 500), 1 mm noise.

Error: symmetric mean surface-to-surface distance: 2000 points sampled on each surface, true distance
(``surface_distance``) to the other surface, the two means averaged. Reported per condition: median and
p90 over shapes (mm), median fit time (ms) as process CPU time (one core's work, steady on a shared
machine) and as wall time. Run with ``OMP_NUM_THREADS=1`` to measure one core.

Baseline ("plain LM"): the classic fit, scipy's trust-region least squares on the inside-outside
residual ``sqrt(a1 a2 a3) (F^eps1 - 1)`` from a PCA start (axes and extents, eps = 1).

Deformed condition (``--deformed``), each family ``--shapes`` shapes, 1 mm noise, fitted with
``deform="bend"``, ``"taper"`` and ``"auto"`` (error as above, fit time as CPU ms, and how often auto
picks the family's mode):

- ``bent``: handle-like bent tubes: tube semi-axes U[4, 10] mm (8-20 mm thick, the two drawn apart),
  eps1 U[0.1, 0.5], eps2 U[0.6, 1.0], arc radius 1/k U[15, 50] mm, arc angle U[60, 220] degrees
  (a3 = angle / 2k), bending plane alpha U[-pi, pi], random rotation, centre U[-5, 5] cm; 500 points;
- ``tapered``: semi-axes U[2, 8] cm, eps1, eps2 U[0.1, 1.9], taper kx, ky each of magnitude U[0.2, 0.6]
  and random sign, random pose; 1000 points;
- ``plain``: the undeformed shapes of the protocol; 1000 points (auto should pick "none").

Handles (``--deformed`` also): the handle points (true labels) of the built-in mug, cup, jug, pan and
ladle, canonical variants, 5000-point scans ``laser`` (1 mm) and ``inhand`` (3 mm), seed 0. Error: the
mean of (noise-free handle surface samples to the fitted surface) and (fitted surface samples to the
nearest of 60,000 samples of the handle part's mesh), mm; median over the ten clouds.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from benchmarks import run_script
from planner.perception.fitting import fit_superquadric, fit_superquadric_result, pack_params, unpack_params
from planner.perception.superquadric import Superquadric, surface_distance

CONDITIONS = ("clean", "noise", "outliers", "half")
NOISE_M = 1e-3
N_POINTS = 1000
N_OUTLIERS = 250
N_ERROR_SAMPLES = 2000


def random_superquadric(rng: np.random.Generator) -> Superquadric:
    """A superquadric of the protocol: semi-axes 2-8 cm, eps U[0.1, 1.9], random pose."""
    return Superquadric(
        scale=rng.uniform(0.02, 0.08, 3),
        shape=rng.uniform(0.1, 1.9, 2),
        rotation=Rotation.random(random_state=rng).as_matrix(),
        translation=rng.uniform(-0.05, 0.05, 3),
    )


def make_cloud(sq: Superquadric, condition: str, rng: np.random.Generator) -> np.ndarray:
    """The (M, 3) cloud of one condition, metres."""
    pts = sq.sample_surface(N_POINTS, rng)
    if condition == "half":
        normal = rng.normal(size=3)
        pts = pts[(pts - sq.translation) @ normal > 0]
    if condition != "clean":
        pts = pts + rng.normal(scale=NOISE_M, size=pts.shape)
    if condition == "outliers":
        half = 1.5 * float(np.max(sq.scale))
        pts = np.concatenate([pts, sq.translation + rng.uniform(-half, half, (N_OUTLIERS, 3))])
    return pts


def surface_error(truth: Superquadric, fit: Superquadric, rng: np.random.Generator) -> float:
    """Symmetric mean surface-to-surface distance, metres."""
    on_truth = truth.sample_surface(N_ERROR_SAMPLES, rng)
    on_fit = fit.sample_surface(N_ERROR_SAMPLES, rng)
    d1 = np.abs(surface_distance(on_truth, fit)).mean()
    d2 = np.abs(surface_distance(on_fit, truth)).mean()
    return float(0.5 * (d1 + d2))


def plain_lm(points: np.ndarray) -> Superquadric:
    """Baseline: least squares on sqrt(a1 a2 a3) (F^eps1 - 1) from a PCA start."""
    centre = points.mean(axis=0)
    _, vecs = np.linalg.eigh(np.cov((points - centre).T))
    if np.linalg.det(vecs) < 0:
        vecs[:, 0] *= -1
    local = (points - centre) @ vecs
    start = Superquadric(
        scale=np.maximum(np.abs(local).max(axis=0), 1e-3), shape=[1.0, 1.0], rotation=vecs, translation=centre
    )
    x0 = pack_params(start, base_rotation=vecs)

    def residual(x):
        sq = unpack_params(x, base_rotation=vecs)
        f = sq.inside_outside(points)
        return np.sqrt(np.prod(sq.scale)) * (f ** sq.shape[0] - 1.0)

    lo = np.array([1e-3] * 3 + [0.1, 0.1] + [-np.inf] * 6)
    hi = np.array([1.0] * 3 + [2.0, 2.0] + [np.inf] * 6)
    sol = least_squares(
        residual, np.clip(x0, lo + 1e-9, hi - 1e-9), bounds=(lo, hi), method="trf", max_nfev=200
    )
    return unpack_params(sol.x, base_rotation=vecs)


def run(n_shapes: int, seed: int, baseline: bool = True) -> dict:
    """Run every condition; returns {"conditions": {name: {"ours": {...}, "plain_lm": {...}}}}."""
    fitters = {"ours": lambda pts: fit_superquadric(pts, rng=0)}
    if baseline:
        fitters["plain_lm"] = plain_lm
    fit_superquadric(
        random_superquadric(np.random.default_rng(1)).sample_surface(500, np.random.default_rng(1))
    )
    out = {"shapes": n_shapes, "seed": seed, "conditions": {}}
    for ci, condition in enumerate(CONDITIONS):
        rng = np.random.default_rng([seed, ci])
        rows = {name: {"error_mm": [], "cpu_ms": [], "wall_ms": []} for name in fitters}
        for _ in range(n_shapes):
            truth = random_superquadric(rng)
            pts = make_cloud(truth, condition, rng)
            err_rng = rng.spawn(1)[0]
            for name, fitter in fitters.items():
                t0, c0 = time.perf_counter(), time.process_time()
                fit = fitter(pts)
                rows[name]["cpu_ms"].append(1000 * (time.process_time() - c0))
                rows[name]["wall_ms"].append(1000 * (time.perf_counter() - t0))
                rows[name]["error_mm"].append(1000 * surface_error(truth, fit, err_rng))
        out["conditions"][condition] = {
            name: {
                "median_mm": float(np.median(r["error_mm"])),
                "p90_mm": float(np.quantile(r["error_mm"], 0.9)),
                "median_cpu_ms": float(np.median(r["cpu_ms"])),
                "median_wall_ms": float(np.median(r["wall_ms"])),
                "error_mm": [float(v) for v in r["error_mm"]],
            }
            for name, r in rows.items()
        }
        print(f"{condition} done", file=sys.stderr)
    return out


DEFORM_FITS = ("none", "bend", "taper", "auto")


def random_deformed(family: str, rng: np.random.Generator) -> Superquadric:
    """A shape of one deformed family (see the module docstring)."""
    rotation = Rotation.random(random_state=rng).as_matrix()
    centre = rng.uniform(-0.05, 0.05, 3)
    if family == "bent":
        k = 1.0 / rng.uniform(0.015, 0.05)
        angle = np.radians(rng.uniform(60.0, 220.0))
        return Superquadric(
            scale=[*rng.uniform(0.004, 0.010, 2), angle / (2.0 * k)],
            shape=[rng.uniform(0.1, 0.5), rng.uniform(0.6, 1.0)],
            rotation=rotation,
            translation=centre,
            bend=[k, rng.uniform(-np.pi, np.pi)],
        )
    if family == "tapered":
        taper = rng.uniform(0.2, 0.6, 2) * rng.choice([-1.0, 1.0], 2)
        return Superquadric(
            rng.uniform(0.02, 0.08, 3), rng.uniform(0.1, 1.9, 2), rotation, centre, taper=taper
        )
    return random_superquadric(rng)


def run_deformed(n_shapes: int, seed: int) -> dict:
    """Deformed families: error, fit ms per mode, and auto's choices."""
    truth_mode = {"bent": "bend", "tapered": "taper", "plain": "none"}
    out = {}
    for fi, family in enumerate(truth_mode):
        rng = np.random.default_rng([seed, 100 + fi])
        rows = {m: {"error_mm": [], "cpu_ms": []} for m in DEFORM_FITS}
        picks = []
        for _ in range(n_shapes):
            truth = random_deformed(family, rng)
            n = 500 if family == "bent" else N_POINTS
            pts = truth.sample_surface(n, rng) + rng.normal(scale=NOISE_M, size=(n, 3))
            err_rng = rng.spawn(1)[0]
            for mode in DEFORM_FITS:
                c0 = time.process_time()
                res = fit_superquadric_result(pts, rng=0, deform=mode)
                rows[mode]["cpu_ms"].append(1000 * (time.process_time() - c0))
                rows[mode]["error_mm"].append(1000 * surface_error(truth, res.superquadric, err_rng))
                if mode == "auto":
                    picks.append(res.deform)
        out[family] = {
            "modes": {m: _summary(r) for m, r in rows.items()},
            "auto_picks": {m: picks.count(m) for m in ("none", "taper", "bend")},
            "auto_right": picks.count(truth_mode[family]) / len(picks),
        }
        print(f"{family} done", file=sys.stderr)
    return out


def run_handles(seed: int = 0) -> dict:
    """Handles of the built-in objects, both sensors: error and fit ms per mode."""
    import trimesh

    from sim.objects import make_object
    from sim.sensors import inhand, laser

    rows = {m: {"error_mm": [], "cpu_ms": []} for m in ("none", "bend", "auto")}
    clouds = []
    for category in ("mug", "cup", "jug", "pan", "ladle"):
        obj = make_object(category)
        part = obj.part_names.index("handle")
        clean = laser(obj, 20000, sigma=1e-9, rng=seed + 1)
        truth = clean.points[clean.labels == part]
        dense, _ = trimesh.sample.sample_surface(obj.parts[part].mesh, 60000, seed=seed)
        tree = cKDTree(dense)
        for sensor in (laser, inhand):
            cloud = sensor(obj, 5000, rng=seed)
            pts = cloud.points[cloud.labels == part]
            row = {"object": category, "sensor": cloud.sensor, "n_points": len(pts)}
            for mode in rows:
                c0 = time.process_time()
                res = fit_superquadric_result(pts, rng=0, deform=mode)
                ms = 1000 * (time.process_time() - c0)
                on_fit = res.superquadric.sample_surface(1000, np.random.default_rng(seed))
                err = 0.5 * (
                    np.abs(surface_distance(truth, res.superquadric)).mean() + tree.query(on_fit)[0].mean()
                )
                rows[mode]["cpu_ms"].append(ms)
                rows[mode]["error_mm"].append(1000 * err)
                row[mode] = {"deform": res.deform, "error_mm": 1000 * err, "cpu_ms": ms}
            clouds.append(row)
    return {"modes": {m: _summary(r) for m, r in rows.items()}, "clouds": clouds}


def _summary(r: dict) -> dict:
    return {
        "median_mm": float(np.median(r["error_mm"])),
        "p90_mm": float(np.quantile(r["error_mm"], 0.9)),
        "median_cpu_ms": float(np.median(r["cpu_ms"])),
        "error_mm": [float(v) for v in r["error_mm"]],
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--shapes", type=int, default=30, help="shapes per condition (default 30)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-baseline", action="store_true", help="skip the plain-LM baseline")
    ap.add_argument("--json", action="store_true", help="print one JSON document")
    ap.add_argument("--deformed", action="store_true", help="also the deformed families and the handles")
    ap.add_argument("--only-deformed", action="store_true", help="only the deformed families and handles")
    args = ap.parse_args(argv)
    if args.only_deformed:
        res = {"shapes": args.shapes, "seed": args.seed, "conditions": {}}
    else:
        res = run(args.shapes, args.seed, baseline=not args.no_baseline)
    if args.deformed or args.only_deformed:
        res["deformed"] = run_deformed(args.shapes, args.seed)
        res["handles"] = run_handles(args.seed)
    if args.json:
        print(json.dumps(res))
        return 0
    print(f"superquadric recovery, {args.shapes} shapes per condition, seed {args.seed}")
    print(f"{'condition':<10}{'method':<10}{'median mm':>11}{'p90 mm':>9}{'cpu ms':>9}{'wall ms':>9}")
    for condition, methods in res["conditions"].items():
        for name, r in methods.items():
            print(
                f"{condition:<10}{name:<10}{r['median_mm']:>11.4f}{r['p90_mm']:>9.3f}"
                f"{r['median_cpu_ms']:>9.1f}{r['median_wall_ms']:>9.1f}"
            )
    print("errors: symmetric mean surface distance, median / p90 over shapes; times: median per fit")
    print("targets (issue 2): clean <= 0.01, noise <= 0.09, outliers <= 0.09, half <= 0.45 mm; <= 20 ms")
    if "deformed" in res:
        _print_deformed(res)
    return 0


def _print_deformed(res: dict) -> None:
    print(
        f"\ndeformed families, {res['shapes']} shapes each, 1 mm noise (error mm median/p90, cpu ms median)"
    )
    print(f"{'family':<9}" + "".join(f"{m:>22}" for m in DEFORM_FITS) + "   auto picks (right)")
    for family, r in res["deformed"].items():
        cells = "".join(
            f"{v['median_mm']:>9.3f}/{v['p90_mm']:<6.2f}{v['median_cpu_ms']:>5.0f}ms"
            for v in r["modes"].values()
        )
        picks = " ".join(f"{m}:{c}" for m, c in r["auto_picks"].items())
        print(f"{family:<9}{cells}   {picks} ({100 * r['auto_right']:.0f} %)")
    h = res["handles"]
    print("\nhandles of mug, cup, jug, pan, ladle (laser 1 mm, inhand 3 mm): error mm, cpu ms, chosen mode")
    for row in h["clouds"]:
        cells = "".join(
            f"  {m}: {row[m]['error_mm']:6.2f} {row[m]['cpu_ms']:4.0f}ms {row[m]['deform']:<5}"
            for m in h["modes"]
        )
        print(f"{row['object']:<6}{row['sensor']:<7}{row['n_points']:>5}{cells}")
    print(
        "median  "
        + "  ".join(
            f"{m}: {v['median_mm']:.2f} mm {v['median_cpu_ms']:.0f} ms" for m, v in h["modes"].items()
        )
    )


if __name__ == "__main__":
    sys.exit(run_script(main))
