"""``geongrasp bench``: planners compared over object sets, tasks and hands, trial by trial in MuJoCo.

    geongrasp bench --objects daily,../shared/objects/object_sim --tasks lift,pour,place \\
        --hands robotiq_2f85 --planners geongrasp,antipodal-mesh,centroid-top --trials 3 --seed 0 \\
        --workers 2 --out runs/r1 [--resume] [--backend process|ray]

A run is the product of its objects (each set: ``daily``, the built-in categories' unseen variants;
``rings``, made rings of several sections; or a folder of meshes), tasks, hands, planners and trial
indices. Each trial draws its own sensor cloud, plan and perturbed execution from the run's seed and
the trial's key (``benchmarks.runner``), never from the order of execution, so a run gives the same
trials whatever its backend and worker count.

What a run writes in ``--out``:

* ``run.json``: the run's settings; ``--resume`` refuses to continue a run with other settings.
* ``trials.jsonl``: one JSON line per trial, appended (and flushed to disk) the moment the trial ends:
  the runner's row (object, task, hand, planner, seed, lifted, task_success, on_task_part,
  task_correct, part, pose, epsilon, disturbance, plan_ms, sim_ms, error, ...) plus the set, the
  trial index, the versions of mujoco and geongrasp and the contact solver's settings. A trial that
  raises or runs past ``--timeout`` is recorded with its error and the run goes on (each object's
  hulls are decomposed first, before any trial, so a mesh's first CoACD run does not count). An interrupted
  run loses at most the trials in flight; ``--resume`` runs only the trials not yet recorded (a torn
  last line, a write cut by a kill, is reported, dropped and its trial run again).
* ``summary.md``, ``summary.csv``: per planner, task and hand, and per object: lift, task success,
  task-correct (built-in objects, whose parts are known) and the disturbance test, with 95 % Wilson
  intervals, and plan and simulation time p50 / p95.
* ``task_correct.png`` (task-correct by planner and task, with the intervals), ``objects.png`` (task
  success per object and planner) and ``grasps/OBJECT.png`` (geongrasp's plan of each object for the
  first task: the parts coloured, the MAP part marked, the grasp's contacts and pads), linked from
  ``summary.md``.

Knowledge comes from ``--kb``, by default the shipped knowledge base: learned from the default
protocol on the built-in categories' variants 0 and 1 only (``daily`` runs their variant 2).
"""

from __future__ import annotations

import csv
import io
import json
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

from planner.errors import InputError

__all__ = ["BenchSettings", "BenchError", "run_bench", "read_trials", "trial_specs", "summary_tables"]

SCHEMA = "geongrasp.bench/1"


class BenchError(InputError):
    """A run that cannot start or continue: bad settings, a corrupt results file, a settings mismatch."""


@dataclass(frozen=True)
class BenchSettings:
    """What defines a run (``run.json``): two runs with equal settings have the same trials.

    Attributes:
        objects: object sets (``daily``, ``rings`` or mesh folders). tasks, hands, planners: names.
        trials: trial indices per (object, task, hand, planner). seed: the run's seed.
        sensor, n_points: how objects are seen; views: depth cameras on the orbit (``depth`` only).
        kb: knowledge base path (None: the shipped one).
        timeout_s: a trial running longer is recorded as an error.
        only: keep only the objects of these names (empty: all of each set).
    """

    objects: tuple[str, ...]
    tasks: tuple[str, ...]
    hands: tuple[str, ...]
    planners: tuple[str, ...]
    trials: int = 1
    seed: int = 0
    sensor: str = "laser"
    n_points: int = 5000
    kb: str | None = None
    timeout_s: float = 300.0
    only: tuple[str, ...] = ()
    views: int = 1

    def to_dict(self) -> dict:
        d = asdict(self)
        return {"schema": SCHEMA, **{k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}}

    @classmethod
    def from_dict(cls, d: dict) -> BenchSettings:
        fields = {k: v for k, v in d.items() if k != "schema"}
        for k in ("objects", "tasks", "hands", "planners", "only"):
            fields[k] = tuple(fields.get(k, ()))
        return cls(**fields)

    def validate(self) -> None:
        from benchmarks.baselines import PLANNERS
        from benchmarks.cli import sensor_names
        from planner.learning.demonstrations import TASKS
        from sim.hands import HANDS

        def check(kind, names, known):
            if not names:
                raise BenchError(f"no {kind} given")
            bad = [n for n in names if n not in known]
            if bad:
                raise BenchError(f"unknown {kind} {bad[0]!r}; accepted: {', '.join(known)}")

        check("task", self.tasks, TASKS)
        check("hand", self.hands, HANDS)
        check("planner", self.planners, tuple(PLANNERS))
        check("sensor", (self.sensor,), sensor_names())
        if isinstance(self.views, bool) or not isinstance(self.views, int) or self.views < 1:
            raise BenchError(
                f"--views must be an integer >= 1 (depth cameras on the orbit); got {self.views!r}"
            )
        if self.views != 1 and self.sensor != "depth":
            raise BenchError(
                f"--views is the number of depth cameras: it needs --sensor depth (got {self.sensor})"
            )
        if not self.objects:
            raise BenchError("no object set given")
        if isinstance(self.trials, bool) or not isinstance(self.trials, int) or self.trials < 1:
            raise BenchError(f"--trials must be an integer >= 1; got {self.trials!r}")
        if not (self.timeout_s > 0):
            raise BenchError(f"--timeout must be > 0 s; got {self.timeout_s}")
        if self.kb is not None and not Path(self.kb).is_file():
            raise BenchError(f"no knowledge base at {self.kb}")


@dataclass(frozen=True)
class TrialSpec:
    """One trial of a run: the set its object comes from, the object, task, hand, planner, index."""

    set: str
    object: str
    task: str
    hand: str
    planner: str
    index: int

    @property
    def key(self) -> str:
        from benchmarks.runner import trial_key

        return trial_key(self.object, self.task, self.hand, self.planner, self.index)


def _objects_of(set_name: str, only: Sequence[str] = ()):
    from benchmarks.object_sets import resolve_set

    objs = resolve_set(set_name)
    # a built-in category's name keeps its variants (``mug``: mug_v2)
    return [o for o in objs if o.name in only or o.name.rpartition("_v")[0] in only] if only else objs


def trial_specs(settings: BenchSettings, objects: dict[str, list]) -> list[TrialSpec]:
    """Every trial of the run, in a fixed order (objects, then tasks, hands, planners, indices)."""
    return [
        TrialSpec(s, o.name, t, h, p, i)
        for s in settings.objects
        for o in objects[s]
        for t in settings.tasks
        for h in settings.hands
        for p in settings.planners
        for i in range(settings.trials)
    ]


# --- one trial, in whichever process runs it ------------------------------------------------------

_STATE: dict = {}


class _Timeout(Exception):
    pass


def _on_alarm(signum, frame):  # pragma: no cover - runs in a signal handler
    raise _Timeout()


def _context(settings: BenchSettings, hand: str):
    key = ("ctx", hand, settings.seed, settings.sensor, settings.n_points, settings.views, settings.kb)
    if key not in _STATE:
        from benchmarks.bench_grasp import context

        ctx = context(hand, settings.seed, settings.sensor, settings.kb)
        ctx.n_points, ctx.views = settings.n_points, settings.views
        _warm_up(ctx)
        _STATE[key] = ctx
    return _STATE[key]


def _warm_up(ctx) -> None:
    """One plan of a small box before the first trial of a process: loading the compiled kernels
    (about a second) is not the first trial's planning time."""
    import numpy as np

    from planner.grasping.plan import plan

    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.02, 0.02, (600, 3))
    axis = rng.integers(0, 3, 600)
    pts[np.arange(600), axis] = np.sign(pts[np.arange(600), axis]) * 0.02
    plan(pts + [0.0, 0.0, 0.02], "lift", ctx.knowledge, ctx.spec, rng=0)


def _object(set_name: str, name: str):
    key = ("set", set_name)
    if name not in _STATE.get(key, {}):  # a trial names its object: the whole set, no filter
        _STATE[key] = {o.name: o for o in _objects_of(set_name)}
    return _STATE[key][name]


def _decompose_first(todo: list[TrialSpec], log: Callable[[str], None]) -> None:
    """Decompose (and so cache) every object the trials to run need before any trial starts: a mesh's
    first CoACD run takes seconds to a minute, and inside a trial it counted against ``--timeout``
    (where a timeout cut it short, before its hulls were cached, every trial of that object would time
    out in turn). A mesh that does not decompose is left to its trials, which record why."""
    from sim.decompose import decompose

    seen = set()
    for spec in todo:
        if (spec.set, spec.object) in seen:
            continue
        seen.add((spec.set, spec.object))
        t0 = time.perf_counter()
        try:
            decompose(_object(spec.set, spec.object).source)
        except Exception:  # recorded by each of its trials
            continue
        seconds = time.perf_counter() - t0
        if seconds > 2.0:  # a first CoACD run, not a cache read
            log(f"bench: {spec.object} decomposed in {seconds:.0f} s (CoACD; cached)")


def _provenance() -> dict:
    if "prov" not in _STATE:
        from importlib.metadata import PackageNotFoundError, version

        import mujoco

        from sim.scene import CONTACT

        try:
            ours = version("geongrasp")
        except PackageNotFoundError:  # pragma: no cover - run from a checkout without install
            ours = "unknown"
        _STATE["prov"] = {"mujoco": mujoco.__version__, "geongrasp": ours, "solver": asdict(CONTACT)}
    return _STATE["prov"]


def run_one(spec: TrialSpec, settings: BenchSettings) -> dict:
    """Run one trial and return its row (errors and timeouts recorded, never raised)."""
    from benchmarks.runner import run_trial_row

    t0 = time.perf_counter()
    base = {
        "set": spec.set, "object": spec.object, "task": spec.task, "hand": spec.hand, "planner": spec.planner,
        "seed": spec.index, "trial": spec.key, "index": spec.index,
    }  # fmt: skip
    # the timeout is a SIGALRM, which only the main thread can take (a thread-pool runner would skip it)
    use_alarm = hasattr(signal, "SIGALRM") and threading.current_thread() is threading.main_thread()
    try:
        if use_alarm:
            old = signal.signal(signal.SIGALRM, _on_alarm)
            signal.setitimer(signal.ITIMER_REAL, settings.timeout_s)
        try:
            row = run_trial_row(_object(spec.set, spec.object), spec.task, spec.planner, spec.index,
                                _context(settings, spec.hand))  # fmt: skip
        finally:
            if use_alarm:
                signal.setitimer(signal.ITIMER_REAL, 0)
                signal.signal(signal.SIGALRM, old)
        row = {**base, **row}
    except _Timeout:
        row = {**base, "lifted": False, "task_success": False, "task_correct": None,
               "error": f"timeout: the trial ran past {settings.timeout_s:g} s"}  # fmt: skip
    except Exception as exc:  # a trial that raises is recorded, and the run goes on
        row = {**base, "lifted": False, "task_success": False, "task_correct": None,
               "error": f"{type(exc).__name__}: {exc}"}  # fmt: skip
    row.update(_provenance())
    row["wall_ms"] = round(1e3 * (time.perf_counter() - t0), 1)
    return row


def _run_one_dicts(spec: dict, settings: dict) -> dict:
    return run_one(TrialSpec(**spec), BenchSettings.from_dict(settings))


# --- the results file -------------------------------------------------------------------------------


def read_trials(path: Path, *, repair: bool = False) -> tuple[list[dict], str | None]:
    """The rows of a ``trials.jsonl`` and a note when its last line was torn (and, with ``repair``,
    cut off so the trial runs again).

    Raises:
        BenchError: a line other than the last is not a JSON object (the file is left as it is).
    """
    if not path.is_file():
        return [], None
    data = path.read_bytes()
    lines = data.split(b"\n")
    rows, note = [], None
    for i, raw in enumerate(lines):
        if not raw.strip():
            continue
        last = i == len(lines) - 1  # no newline after it: the write was cut
        try:
            row = json.loads(raw)
            if not isinstance(row, dict) or "trial" not in row:
                raise ValueError("not a trial row")
        except ValueError:
            if last:
                note = f"{path}: the last line was torn (a write cut short); its trial runs again"
                if repair:
                    with path.open("r+b") as fh:
                        fh.truncate(len(data) - len(raw))
                break
            raise BenchError(
                f"{path}: line {i + 1} is not a trial row; the file is left as it is (move it aside to "
                "start over)"
            ) from None
        if last:  # a complete JSON object without its newline: keep it, end the line
            if repair:
                with path.open("ab") as fh:
                    fh.write(b"\n")
        rows.append(row)
    return rows, note


class _Writer:
    def __init__(self, path: Path):
        self.fh = path.open("a", encoding="utf-8")

    def write(self, row: dict) -> None:
        self.fh.write(json.dumps(row, sort_keys=True) + "\n")
        self.fh.flush()
        os.fsync(self.fh.fileno())

    def close(self) -> None:
        self.fh.close()


# --- backends -----------------------------------------------------------------------------------------


def _execute(todo: list[TrialSpec], settings: BenchSettings, workers: int, backend: str, on_row: Callable):
    if backend == "ray":
        _execute_ray(todo, settings, workers, on_row)
    elif workers <= 1:
        for spec in todo:
            on_row(run_one(spec, settings))
    else:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed

        # fork where there is one: the workers start with the parent's imports and compiled kernels
        # (loaded by a warm-up plan here), not a second of start-up each; spawn elsewhere
        method = "fork" if "fork" in mp.get_all_start_methods() else "spawn"
        if method == "fork":
            for hand in settings.hands:
                _context(settings, hand)
        with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context(method)) as pool:
            futures = [pool.submit(_run_one_dicts, asdict(s), settings.to_dict()) for s in todo]
            for f in as_completed(futures):
                on_row(f.result())


def _execute_ray(todo, settings, workers, on_row) -> None:
    try:
        import ray
    except ImportError:
        raise BenchError("--backend ray needs Ray: pip install 'geongrasp[distributed]'") from None
    started = not ray.is_initialized()
    if started:
        ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
    try:
        remote = ray.remote(num_cpus=1)(_run_one_dicts)
        pending = [remote.remote(asdict(s), settings.to_dict()) for s in todo]
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            on_row(ray.get(done[0]))
    finally:
        if started:
            ray.shutdown()


# --- the run --------------------------------------------------------------------------------------------


def check_out_dir(out: Path, settings: BenchSettings, resume: bool) -> None:
    """Refuse (BenchError) an output that is a file, a finished or foreign run without ``--resume``,
    or a run with other settings; nothing in ``out`` is touched."""
    if out.exists() and not out.is_dir():
        raise BenchError(f"--out {out} is a file, not a folder")
    run_file, trials = out / "run.json", out / "trials.jsonl"
    if not resume:
        if trials.is_file() and trials.stat().st_size > 0:
            raise BenchError(f"{out} already holds a run: --resume continues it, or give another --out")
        return
    if not run_file.is_file():
        if trials.is_file():
            raise BenchError(f"{out} has trials.jsonl but no run.json: cannot tell its settings")
        return
    try:
        old = BenchSettings.from_dict(json.loads(run_file.read_text()))
    except (ValueError, TypeError, KeyError) as exc:
        raise BenchError(f"{run_file} is not a geongrasp run: {exc}") from None
    if old != settings:
        diff = [k for k in settings.to_dict() if settings.to_dict()[k] != old.to_dict().get(k)]
        raise BenchError(
            f"--resume with other settings than the run in {out} ({', '.join(diff)} differ); "
            "give the same options or another --out"
        )


def run_bench(
    settings: BenchSettings,
    out: Path,
    *,
    workers: int = 1,
    backend: str = "process",
    resume: bool = False,
    progress: bool = True,
    pictures: bool = True,
    log: Callable[[str], None] = lambda m: print(m, file=sys.stderr, flush=True),
) -> dict:
    """Run (or continue) a benchmark and write its results (module doc); returns the summary document."""
    settings.validate()
    if backend not in ("process", "ray"):
        raise BenchError(f"unknown backend {backend!r}; accepted: process, ray")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise BenchError(f"--workers must be an integer >= 1; got {workers!r}")
    out = Path(out)
    check_out_dir(out, settings, resume)
    objects = {}
    for s in settings.objects:
        objs = _objects_of(s, settings.only)
        if not objs:
            raise BenchError(
                f"object set {s!r} holds no object"
                + (f" named {', '.join(settings.only)}" if settings.only else "")
            )
        objects[s] = objs
        # read once: the trials of this process and of forked workers find them here
        _STATE[("set", s)] = {**_STATE.get(("set", s), {}), **{o.name: o for o in objs}}
    for h in settings.hands:  # a hand the planners cannot plan for fails here, not in every trial
        from planner.errors import HandModelError
        from sim.hands import load_hand

        try:
            load_hand(h).gripper_spec()
        except HandModelError as exc:
            raise BenchError(str(exc)) from None
    specs = trial_specs(settings, objects)
    out.mkdir(parents=True, exist_ok=True)
    trials_path = out / "trials.jsonl"
    done_rows, note = read_trials(trials_path, repair=True)
    if note:
        log(note)
    (out / "run.json").write_text(json.dumps(settings.to_dict(), indent=1) + "\n")
    done_keys = {r["trial"] for r in done_rows}
    todo = [s for s in specs if s.key not in done_keys]
    if done_rows:
        log(f"resuming {out}: {len(done_rows)} trial(s) recorded, {len(todo)} to run")
    bar = None
    if progress and todo:
        from tqdm import tqdm

        # a bar on a terminal; off one (a CI log) a line at every tenth of the run instead
        bar = tqdm(total=len(specs), initial=len(specs) - len(todo), file=sys.stderr, unit="trial",
                   desc="bench", dynamic_ncols=True, disable=None)  # fmt: skip
    writer = _Writer(trials_path)
    ok = [sum(bool(r.get("task_success")) for r in done_rows), len(done_rows)]

    every = max(1, len(specs) // 10)
    t_start = time.perf_counter()

    def on_row(row: dict) -> None:
        writer.write(row)
        ok[0] += bool(row.get("task_success"))
        ok[1] += 1
        if bar is not None and not bar.disable:
            bar.set_postfix_str(f"task success {ok[0] / ok[1]:.2f}")
            bar.update(1)
        elif progress and (ok[1] % every == 0 or ok[1] == len(specs)):
            ran = ok[1] - len(done_rows)
            rate = ran / max(time.perf_counter() - t_start, 1e-9)
            eta = (len(specs) - ok[1]) / max(rate, 1e-9)
            log(f"bench: {ok[1]}/{len(specs)} trials, task success {ok[0] / ok[1]:.2f}, ETA {eta:.0f} s")

    _decompose_first(todo, log)
    try:
        _execute(todo, settings, workers, backend, on_row)
    finally:
        writer.close()
        if bar is not None:
            bar.close()
    rows, _ = read_trials(trials_path)
    keys = {s.key for s in specs}
    rows = [r for r in rows if r["trial"] in keys]
    doc = summary_tables(rows)
    doc.update({"out": str(out), "trials": len(rows), "settings": settings.to_dict()})
    write_summary(out, doc, rows, settings, objects if pictures else None, log)
    return doc


# --- summaries ---------------------------------------------------------------------------------------------

_RATES = ("lift_success", "task_success", "task_correct", "disturbance")


def summary_tables(rows: Sequence[dict]) -> dict:
    """``overall`` per (planner, task, hand) and ``per_object`` per (object, task, hand, planner)."""
    from benchmarks.report import summarize

    return {
        "overall": summarize(rows, keys=("planner", "task", "hand")),
        "planners": summarize(rows, keys=("planner", "hand")),
        "per_object": summarize(rows, keys=("object", "task", "hand", "planner")),
        "errors": [{"trial": r["trial"], "error": r["error"]} for r in rows if r.get("error")],
    }


def _rate_text(e: dict, name: str) -> str:
    if e.get(name) is None:
        return "-"
    lo, hi = e[f"{name}_ci"]
    return f"{e[name]:.2f} [{lo:.2f}, {hi:.2f}]"


def _ms_text(e: dict, name: str) -> str:
    v = e.get(name)
    return "-" if not v else f"{v['p50']:.0f} / {v['p95']:.0f}"


def _md_table(entries: Sequence[dict], keys: Sequence[str]) -> str:
    head = [
        *keys,
        "n",
        "lift",
        "task success",
        "task-correct",
        "disturbance",
        "plan ms p50/p95",
        "sim ms p50/p95",
    ]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for e in entries:
        cells = [str(e[k]) for k in keys] + [str(e["trials"])] + [_rate_text(e, n) for n in _RATES]
        cells += [_ms_text(e, "plan_ms"), _ms_text(e, "sim_ms")]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _csv(doc: dict) -> str:
    buf = io.StringIO()
    w = csv.writer(buf)
    cols = ["object", "task", "hand", "planner", "trials"]
    for n in _RATES:
        cols += [n, f"{n}_low", f"{n}_high", f"{n}_n"]
    cols += ["plan_ms_p50", "plan_ms_p95", "sim_ms_p50", "sim_ms_p95"]
    w.writerow(cols)
    for e in [*({**x, "object": "all"} for x in doc["overall"]), *doc["per_object"]]:
        row = [e.get("object"), e["task"], e["hand"], e["planner"], e["trials"]]
        for n in _RATES:
            ci = e.get(f"{n}_ci") or [None, None]
            row += [e.get(n), ci[0], ci[1], e.get(f"{n}_n")]
        for n in ("plan_ms", "sim_ms"):
            v = e.get(n) or {}
            row += [v.get("p50"), v.get("p95")]
        w.writerow(["" if v is None else v for v in row])
    return buf.getvalue()


def write_summary(out: Path, doc: dict, rows, settings: BenchSettings, objects, log) -> None:
    """``summary.md``, ``summary.csv`` and, with ``objects``, the charts and grasp pictures."""
    (out / "summary.csv").write_text(_csv(doc))
    pics = {}
    if objects is not None:
        try:
            import matplotlib  # noqa: F401
        except ImportError:
            log("charts and grasp pictures need matplotlib: pip install 'geongrasp[plot]'")
        else:
            pics = _pictures(out, doc, rows, settings, objects, log)
    md = [
        "# geongrasp bench",
        "",
        f"{len(rows)} trials: objects {', '.join(settings.objects)}; tasks {', '.join(settings.tasks)}; "
        f"hands {', '.join(settings.hands)}; planners {', '.join(settings.planners)}; {settings.trials} "
        f"trial(s) each; seed {settings.seed}; sensor {settings.sensor}"
        + (f" ({settings.views} views)" if settings.sensor == "depth" else "")
        + ". Rates with 95 % Wilson intervals; "
        "task-correct only where the object's parts are known (built-in objects).",
        "",
        "## By planner, task and hand",
        "",
        _md_table(doc["overall"], ("planner", "task", "hand")),
        "",
    ]
    if "chart" in pics:
        md += [f"![task-correct by planner and task]({pics['chart']})", ""]
    md += ["## Per object", "", _md_table(doc["per_object"], ("object", "task", "hand", "planner")), ""]
    if "objects" in pics:
        md += [f"![task success per object]({pics['objects']})", ""]
    if pics.get("grasps"):
        md += ["## Chosen grasps (geongrasp, first task, trial 0)", ""]
        md += [f"- [{name}]({path})" for name, path in pics["grasps"]]
        md.append("")
    if doc["errors"]:
        md += ["## Errors", ""] + [f"- `{e['trial']}`: {e['error']}" for e in doc["errors"]] + [""]
    (out / "summary.md").write_text("\n".join(md))


def _pictures(out: Path, doc: dict, rows, settings: BenchSettings, objects, log) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    pics: dict = {}
    overall = [e for e in doc["overall"] if e.get("task_correct") is not None]
    if overall:
        planners = sorted({e["planner"] for e in overall})
        tasks = [t for t in settings.tasks if any(e["task"] == t for e in overall)]
        fig, ax = plt.subplots(figsize=(1.8 + 1.4 * len(tasks), 3.2))
        width = 0.8 / max(1, len(planners))
        for j, p in enumerate(planners):
            es = {e["task"]: e for e in overall if e["planner"] == p and e["hand"] == settings.hands[0]}
            x = np.arange(len(tasks)) + (j - (len(planners) - 1) / 2) * width
            y = np.array([es[t]["task_correct"] if t in es else np.nan for t in tasks])
            lo = np.array([es[t]["task_correct_ci"][0] if t in es else np.nan for t in tasks])
            hi = np.array([es[t]["task_correct_ci"][1] if t in es else np.nan for t in tasks])
            ax.bar(x, y, width, label=p, yerr=[y - lo, hi - y], capsize=3)
        ax.set_xticks(np.arange(len(tasks)), tasks)
        ax.set_ylim(0, 1.05)
        ax.set_ylabel("task-correct success")
        ax.set_title(f"{settings.hands[0]}, 95 % Wilson intervals", fontsize=9)
        ax.legend(fontsize=7, loc="lower right")
        fig.tight_layout()
        fig.savefig(out / "task_correct.png", dpi=100)
        plt.close(fig)
        pics["chart"] = "task_correct.png"
    per = doc["per_object"]
    if per:
        names = sorted({e["object"] for e in per})
        planners = sorted({e["planner"] for e in per})
        grid = np.full((len(names), len(planners)), np.nan)
        for i, n in enumerate(names):
            for j, p in enumerate(planners):
                es = [e for e in per if e["object"] == n and e["planner"] == p]
                k = sum(e["task_success"] * e["trials"] for e in es)
                grid[i, j] = k / max(1, sum(e["trials"] for e in es))
        fig, ax = plt.subplots(figsize=(2.0 + 1.3 * len(planners), 0.8 + 0.22 * len(names)))
        im = ax.imshow(grid, vmin=0, vmax=1, cmap="RdYlGn", aspect="auto")
        ax.set_xticks(range(len(planners)), planners, fontsize=7)
        ax.set_yticks(range(len(names)), names, fontsize=6)
        for i in range(len(names)):
            for j in range(len(planners)):
                ax.text(j, i, f"{grid[i, j]:.2f}", ha="center", va="center", fontsize=5)
        fig.colorbar(im, ax=ax, label="task success (all tasks)")
        fig.tight_layout()
        fig.savefig(out / "objects.png", dpi=100)
        plt.close(fig)
        pics["objects"] = "objects.png"
    if "geongrasp" in settings.planners:
        pics["grasps"] = _grasp_pictures(out, settings, objects, log)
    return pics


def _grasp_pictures(out: Path, settings: BenchSettings, objects, log) -> list[tuple[str, str]]:
    import matplotlib.pyplot as plt

    from benchmarks.figures import draw_plan
    from benchmarks.runner import _sensed, key_seed, trial_key
    from planner.grasping.plan import plan

    folder = out / "grasps"
    folder.mkdir(exist_ok=True)
    hand, task = settings.hands[0], settings.tasks[0]
    ctx = _context(settings, hand)
    done = []
    for s in settings.objects:
        for obj in objects[s]:
            try:
                cloud = _sensed(obj, ctx, 0)
                points = cloud.points
                rng = key_seed(ctx.run_seed, trial_key(obj.name, task, ctx.hand.name, "geongrasp", 0))
                result = plan(
                    points, task, ctx.knowledge, ctx.spec, rng=rng, top_k=1, origins=cloud.origins,
                    support_z=cloud.support_z,
                )  # fmt: skip
                fig = plt.figure(figsize=(4, 4))
                ax = fig.add_subplot(projection="3d")
                g = result.grasps[0] if result.grasps else None
                title = f"{obj.name}, {task}: " + (
                    f"{g.grasp_type} on part {g.part} ({g.surface})" if g else "no grasp"
                )
                draw_plan(ax, result, points, ctx.spec, title)
                fig.tight_layout()
                path = folder / f"{obj.name}.png"
                fig.savefig(path, dpi=90)
                plt.close(fig)
                done.append((obj.name, f"grasps/{path.name}"))
            except Exception as exc:  # a picture is not worth a lost summary
                log(f"picture of {obj.name} not drawn: {type(exc).__name__}: {exc}")
    return done
