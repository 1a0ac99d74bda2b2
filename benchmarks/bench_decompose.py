"""CoACD speed and quality: seconds, hull count and volume error per object, medians per set.

Usage::

    OMP_NUM_THREADS=1 python -m benchmarks.bench_decompose [--set real|daily|both] [--all] [--json]
    python -m benchmarks.bench_decompose --write-assets      # regenerate assets/hulls/

``daily`` is the built-in set (``sim.objects.object_set("daily")``), decomposed part by part (the
shipped method) and, for comparison, as one mesh. ``real`` is ``../shared/objects/object_sim``; by
default a subset of it, ``--all`` for every mesh. Nothing is read from or written to a cache except
by ``--write-assets``. Progress goes to stderr.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

from benchmarks import OBJECT_SIM, run_script
from sim.decompose import (
    ASSETS_HULLS_DIR,
    DEFAULT_SETTINGS,
    WHOLE_MESH_SETTINGS,
    compute_hulls,
    decompose,
    hull_stats,
    mesh_key,
    write_hulls,
)
from sim.meshes import MeshRepairWarning, load_mesh

REAL_DIR = OBJECT_SIM

#: Real meshes of the default run: the issue's mug and waterbottle plus a spread of shapes.
REAL_SUBSET = ("mug", "waterbottle", "hammer", "banana", "stanfordbunny", "knife")


def _row(set_name: str, name: str, method: str, mesh, source, settings) -> dict:
    t0, c0 = time.perf_counter(), time.process_time()
    hulls = compute_hulls(source, settings)
    seconds, cpu_seconds = time.perf_counter() - t0, time.process_time() - c0
    st = hull_stats(mesh, hulls)
    return {
        "set": set_name,
        "object": name,
        "method": method,
        "seconds": round(seconds, 3),
        "cpu_seconds": round(cpu_seconds, 3),
        "hulls": st["n_hulls"],
        "max_hull_vertices": st["max_hull_vertices"],
        "sum_ratio": round(st["sum_ratio"], 4),
        "coverage": round(st["coverage"], 4),
        "excess": round(st["excess"], 4),
        "iou": round(st["iou"], 4),
        "outside_p95_mm": round(1000.0 * st["outside_p95_m"], 2),
        "outside_max_mm": round(1000.0 * st["outside_max_m"], 2),
        "volume_method": st["method"],
    }


def bench_daily(methods=("per_part", "whole")) -> list[dict]:
    """Rows for every built-in object, for each method."""
    from sim.objects import object_set

    rows = []
    for obj in object_set("daily"):
        for method in methods:
            settings = replace(DEFAULT_SETTINGS, per_part=method == "per_part")
            rows.append(_row("daily", obj.name, method, obj.mesh, obj, settings))
            if method == "per_part":
                rows[-1]["shipped_load_ms"] = _shipped_load_ms(obj)
            print(_format(rows[-1]), file=sys.stderr, flush=True)
    return rows


def _shipped_load_ms(obj, repeats: int = 5) -> float | None:
    """Median milliseconds of ``decompose(obj)`` served from ``assets/hulls`` (None if not shipped)."""
    if not (ASSETS_HULLS_DIR / f"{mesh_key(obj.mesh, DEFAULT_SETTINGS)}.npz").is_file():
        return None
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        decompose(obj, DEFAULT_SETTINGS)
        times.append(1000.0 * (time.perf_counter() - t0))
    return round(float(np.median(times)), 3)


def bench_real(names: list[str] | None = None) -> list[dict]:
    """Rows for the real meshes (``names`` from ``REAL_DIR``, default all)."""
    if not REAL_DIR.is_dir():
        print(f"skipping the real set: {REAL_DIR} is absent", file=sys.stderr)
        return []
    paths = sorted(p for p in REAL_DIR.iterdir() if p.is_dir())
    if names is not None:
        paths = [p for p in paths if p.name in names]
    rows = []
    for folder in paths:
        files = sorted(f for f in folder.iterdir() if f.suffix.lower() in (".stl", ".obj", ".ply"))
        if not files:
            continue
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", MeshRepairWarning)
            mesh = load_mesh(files[0])
        rows.append(_row("real", folder.name, "whole", mesh, mesh, WHOLE_MESH_SETTINGS))
        print(_format(rows[-1]), file=sys.stderr, flush=True)
    return rows


def summarise(rows: list[dict]) -> list[dict]:
    """Median seconds, hulls and IoU (and the worst coverage) per (set, method)."""
    out = []
    for key in sorted({(r["set"], r["method"]) for r in rows}):
        sel = [r for r in rows if (r["set"], r["method"]) == key]
        out.append(
            {
                "set": key[0],
                "method": key[1],
                "objects": len(sel),
                "median_seconds": round(float(np.median([r["seconds"] for r in sel])), 3),
                "max_seconds": round(max(r["seconds"] for r in sel), 3),
                "median_cpu_seconds": round(float(np.median([r["cpu_seconds"] for r in sel])), 3),
                "max_cpu_seconds": round(max(r["cpu_seconds"] for r in sel), 3),
                "median_hulls": float(np.median([r["hulls"] for r in sel])),
                "max_hulls": max(r["hulls"] for r in sel),
                "median_iou": round(float(np.median([r["iou"] for r in sel])), 4),
                "median_outside_p95_mm": round(float(np.median([r["outside_p95_mm"] for r in sel])), 2),
                "max_outside_p95_mm": max(r["outside_p95_mm"] for r in sel),
                "min_coverage": round(min(r["coverage"] for r in sel), 4),
                "median_excess": round(float(np.median([r["excess"] for r in sel])), 4),
            }
        )
        loads = [r["shipped_load_ms"] for r in sel if r.get("shipped_load_ms") is not None]
        if loads:
            out[-1]["median_shipped_load_ms"] = round(float(np.median(loads)), 3)
    return out


def write_assets(directory: Path = ASSETS_HULLS_DIR) -> list[Path]:
    """Decompose every built-in object and write its hulls to ``directory``; drop stale files there."""
    from sim.objects import object_set

    directory.mkdir(parents=True, exist_ok=True)
    written = []
    for obj in object_set("daily"):
        t0 = time.perf_counter()
        hulls = compute_hulls(obj, DEFAULT_SETTINGS)
        meta = {
            "object": obj.name,
            "method": "per_part",
            "seconds": round(time.perf_counter() - t0, 3),
            "settings": asdict(DEFAULT_SETTINGS),
        }
        written.append(write_hulls(directory / f"{mesh_key(obj.mesh, DEFAULT_SETTINGS)}.npz", hulls, meta))
        print(f"{obj.name}: {len(hulls)} hulls -> {written[-1].name}", file=sys.stderr, flush=True)
    for stale in set(directory.glob("*.npz")) - set(written):
        stale.unlink()
        print(f"removed stale {stale.name}", file=sys.stderr)
    return written


def _format(r: dict) -> str:
    return (
        f"{r['set']:5s} {r['object']:16s} {r['method']:8s} {r['seconds']:7.2f} s "
        f"(cpu {r['cpu_seconds']:6.2f})  "
        f"{r['hulls']:3d} hulls  "
        f"IoU {r['iou']:.3f}  coverage {r['coverage']:.3f}  excess {r['excess']:.3f}  "
        f"sum/mesh {r['sum_ratio']:.3f}  "
        f"outside p95 {r['outside_p95_mm']:.1f} mm (max {r['outside_max_mm']:.1f})"
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.bench_decompose", description=__doc__.split("\n")[0]
    )
    parser.add_argument("--set", choices=("real", "daily", "both"), default="both")
    parser.add_argument("--all", action="store_true", help="every real mesh, not the default subset")
    parser.add_argument("--objects", help="comma-separated real mesh names (overrides the subset)")
    parser.add_argument("--json", action="store_true", help="print one JSON document on stdout")
    parser.add_argument("--write-assets", action="store_true", help="regenerate assets/hulls/ and exit")
    args = parser.parse_args(argv)
    if args.write_assets:
        paths = write_assets()
        print(json.dumps({"written": [str(p) for p in paths]}) if args.json else f"wrote {len(paths)} files")
        return 0
    rows: list[dict] = []
    if args.set in ("daily", "both"):
        rows += bench_daily()
    if args.set in ("real", "both"):
        names = args.objects.split(",") if args.objects else (None if args.all else list(REAL_SUBSET))
        rows += bench_real(names)
    summary = summarise(rows)
    settings = {"per_part": asdict(DEFAULT_SETTINGS), "whole_mesh": asdict(WHOLE_MESH_SETTINGS)}
    if args.json:
        print(json.dumps({"settings": settings, "rows": rows, "summary": summary}, indent=1))
        return 0
    print(f"settings: {settings}")
    for r in rows:
        print(_format(r))
    for s in summary:
        print(
            f"{s['set']:5s} {s['method']:8s} n={s['objects']:2d}  median {s['median_seconds']:.2f} s "
            f"(max {s['max_seconds']:.2f}; cpu median {s['median_cpu_seconds']:.2f}, "
            f"max {s['max_cpu_seconds']:.2f})  "
            f"median {s['median_hulls']:g} hulls (max {s['max_hulls']})  "
            f"median IoU {s['median_iou']:.3f}  min coverage {s['min_coverage']:.3f}  "
            f"hull surface outside the mesh, p95: median {s['median_outside_p95_mm']:.1f} mm "
            f"(max {s['max_outside_p95_mm']:.1f})"
            + (
                f"  shipped load {s['median_shipped_load_ms']:.2f} ms"
                if "median_shipped_load_ms" in s
                else ""
            )
        )
    return 0


if __name__ == "__main__":
    sys.exit(run_script(main))
