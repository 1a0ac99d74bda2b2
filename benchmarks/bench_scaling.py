"""Scaling of ``geongrasp bench``: trials/s with 1 and 2 process workers and with Ray, and whether the
three give the same trials.

    python -m benchmarks.bench_scaling [--rounds 2] [--trials 2] [--tasks lift,pour,place] [--json]

Each configuration runs the same benchmark (the built-in objects, geongrasp, the 2F-85) as a whole
``geongrasp bench`` command into its own folder; a round runs the three in turn (1 worker, 2 workers,
Ray with 2), so that a drift of the machine's speed hits each alike, and the ratios are taken within a
round. Trials/s counts the whole command (start-up, scene builds, warm-up included), as a user waits
for it. Prints per round and the median over rounds: trials/s, 2 workers / 1 worker, Ray / pool, and
whether ``trials.jsonl`` holds the same trials (wall clocks aside) in all three.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchmarks import run_script

CLOCKS = {"wall_ms", "plan_ms", "sim_ms", "planner_details"}


def _content(path: Path) -> list[str]:
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return sorted(json.dumps({k: v for k, v in r.items() if k not in CLOCKS}, sort_keys=True) for r in rows)


def _run(out: Path, tasks: str, trials: int, workers: int, backend: str) -> tuple[float, int]:
    cmd = [
        sys.executable, "-m", "benchmarks.cli", "bench", "--objects", "daily", "--tasks", tasks,
        "--planners", "geongrasp", "--trials", str(trials), "--workers", str(workers), "--backend", backend,
        "--no-pictures", "--json", "--out", str(out),
    ]  # fmt: skip
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"bench failed ({proc.returncode}): {proc.stderr.strip().splitlines()[-1:]}")
    return wall, json.loads(proc.stdout)["trials"]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--trials", type=int, default=2)
    ap.add_argument("--tasks", default="lift,pour,place")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    rounds = []
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.rounds):
            res = {}
            for name, workers, backend in (
                ("pool1", 1, "process"),
                ("pool2", 2, "process"),
                ("ray2", 2, "ray"),
            ):
                out = Path(tmp) / f"{name}_{r}"
                wall, n = _run(out, args.tasks, args.trials, workers, backend)
                res[name] = {"wall_s": round(wall, 2), "trials": n, "trials_per_s": round(n / wall, 3)}
                res[name]["content"] = _content(out / "trials.jsonl")
                print(
                    f"round {r}: {name}: {n} trials in {wall:.1f} s, {n / wall:.2f} trials/s", file=sys.stderr
                )
            same = res["pool1"]["content"] == res["pool2"]["content"] == res["ray2"]["content"]
            for v in res.values():
                v.pop("content")
            res["speedup_2_workers"] = round(res["pool2"]["trials_per_s"] / res["pool1"]["trials_per_s"], 3)
            res["ray_over_pool"] = round(res["ray2"]["trials_per_s"] / res["pool2"]["trials_per_s"], 3)
            res["identical_trials"] = same
            rounds.append(res)
    doc = {
        "rounds": rounds,
        "median_speedup_2_workers": statistics.median(r["speedup_2_workers"] for r in rounds),
        "median_ray_over_pool": statistics.median(r["ray_over_pool"] for r in rounds),
        "identical_trials": all(r["identical_trials"] for r in rounds),
    }
    if args.json:
        print(json.dumps(doc))
    else:
        for i, r in enumerate(rounds):
            print(
                f"round {i}: 1 worker {r['pool1']['trials_per_s']:.2f}, "
                f"2 workers {r['pool2']['trials_per_s']:.2f}, "
                f"ray {r['ray2']['trials_per_s']:.2f} trials/s; 2/1 x{r['speedup_2_workers']:.2f}, "
                f"ray/pool x{r['ray_over_pool']:.2f}; identical trials: {r['identical_trials']}"
            )
        print(
            f"median: 2 workers x{doc['median_speedup_2_workers']:.2f} of 1 worker, "
            f"Ray x{doc['median_ray_over_pool']:.2f} "
            f"of the pool; identical trials in every round: {doc['identical_trials']}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(run_script(main))
