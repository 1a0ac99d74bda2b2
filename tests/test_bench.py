"""geongrasp bench: one row per trial appended as it ends, resume without repeats (after a kill too),
the same trials whatever the workers, summaries and pictures, and bad input refused before any work."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from benchmarks.bench import BenchError, BenchSettings, read_trials, run_bench
from benchmarks.cli import main

#: Fields that differ between two runs of the same trial (wall clocks), left out of comparisons.
CLOCKS = {"wall_ms", "plan_ms", "sim_ms", "planner_details"}

SMALL = dict(objects=("daily",), tasks=("lift",), hands=("robotiq_2f85",), planners=("centroid-top",),
             trials=2, only=("sponge_v2", "remote_v2"))  # fmt: skip


def _content(rows):
    return sorted(json.dumps({k: v for k, v in r.items() if k not in CLOCKS}, sort_keys=True) for r in rows)


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench") / "run"
    doc = run_bench(BenchSettings(**SMALL), out, progress=False, pictures=True, log=lambda m: None)
    return out, doc


def test_a_run_writes_rows_summaries_and_pictures(small_run):
    out, doc = small_run
    rows, note = read_trials(out / "trials.jsonl")
    assert note is None and len(rows) == 4 == doc["trials"]
    assert len({r["trial"] for r in rows}) == 4
    for r in rows:
        assert r["set"] == "daily" and r["planner"] == "centroid-top" and r["task"] == "lift"
        assert isinstance(r["lifted"], bool) and r["mujoco"] and r["solver"]["cone"] == "elliptic"
        assert r["error"] is None
    (e,) = doc["overall"]
    assert e["trials"] == 4 and 0.0 <= e["task_success"] <= 1.0
    lo, hi = e["task_success_ci"]
    assert lo <= e["task_success"] <= hi
    md = (out / "summary.md").read_text()
    assert "task_correct.png" in md and "| centroid-top | lift | robotiq_2f85 | 4 |" in md
    assert (
        (out / "summary.csv").read_text().splitlines()[1].startswith("all,lift,robotiq_2f85,centroid-top,4,")
    )
    assert (out / "task_correct.png").stat().st_size > 0 and (out / "objects.png").stat().st_size > 0


def test_resume_repeats_nothing_and_mends_a_torn_line(small_run, tmp_path):
    src, _ = small_run
    out = tmp_path / "run"
    out.mkdir()
    (out / "run.json").write_text((src / "run.json").read_text())
    lines = (src / "trials.jsonl").read_text().splitlines(keepends=True)
    # three whole rows and the fourth cut mid-write
    (out / "trials.jsonl").write_text("".join(lines[:3]) + lines[3][:40])
    notes = []
    run_bench(BenchSettings(**SMALL), out, resume=True, progress=False, pictures=False, log=notes.append)
    assert any("torn" in n for n in notes)
    rows, note = read_trials(out / "trials.jsonl")
    assert note is None and len(rows) == 4
    assert _content(rows) == _content(read_trials(src / "trials.jsonl")[0])
    # nothing left to run: the file is unchanged
    before = (out / "trials.jsonl").read_bytes()
    run_bench(BenchSettings(**SMALL), out, resume=True, progress=False, pictures=False, log=notes.append)
    assert (out / "trials.jsonl").read_bytes() == before


def test_a_run_is_refused_where_results_would_be_lost(small_run, tmp_path):
    src, _ = small_run
    with pytest.raises(BenchError, match="already holds a run"):
        run_bench(BenchSettings(**SMALL), src, progress=False)
    with pytest.raises(BenchError, match="other settings"):
        run_bench(BenchSettings(**{**SMALL, "trials": 3}), src, resume=True, progress=False)
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "run.json").write_text((src / "run.json").read_text())
    lines = (src / "trials.jsonl").read_text().splitlines(keepends=True)
    corrupt = lines[0] + "{not json\n" + "".join(lines[1:])
    (bad / "trials.jsonl").write_text(corrupt)
    with pytest.raises(BenchError, match="line 2 is not a trial row"):
        run_bench(BenchSettings(**SMALL), bad, resume=True, progress=False)
    assert (bad / "trials.jsonl").read_text() == corrupt


def test_two_workers_give_the_same_trials(small_run, tmp_path):
    src, _ = small_run
    run_bench(BenchSettings(**SMALL), tmp_path / "w2", workers=2, progress=False, pictures=False)
    assert _content(read_trials(tmp_path / "w2" / "trials.jsonl")[0]) == _content(
        read_trials(src / "trials.jsonl")[0]
    )


def test_ray_gives_the_same_trials(small_run, tmp_path):
    pytest.importorskip("ray")
    src, _ = small_run
    run_bench(
        BenchSettings(**SMALL), tmp_path / "ray", workers=2, backend="ray", progress=False, pictures=False
    )
    assert _content(read_trials(tmp_path / "ray" / "trials.jsonl")[0]) == _content(
        read_trials(src / "trials.jsonl")[0]
    )


def test_a_killed_run_resumes_to_the_same_trials(small_run, tmp_path):
    src, _ = small_run
    out = tmp_path / "killed"
    cmd = [
        sys.executable, "-m", "benchmarks.cli", "bench", "--objects", "daily",
        "--only", "sponge_v2,remote_v2",
        "--tasks", "lift", "--planners", "centroid-top", "--trials", "2", "--out", str(out), "--no-pictures",
    ]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=os.environ.copy())
    trials = out / "trials.jsonl"
    deadline = time.time() + 240
    while time.time() < deadline and (not trials.is_file() or trials.read_text().count("\n") < 1):
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    n_before = len(read_trials(trials)[0])
    assert 1 <= n_before < 4, "the kill lands mid-run"
    assert main(["bench", *cmd[cmd.index("--objects") :], "--resume"]) == 0
    rows, _ = read_trials(trials)
    assert len(rows) == 4 and len({r["trial"] for r in rows}) == 4
    assert _content(rows) == _content(read_trials(src / "trials.jsonl")[0])


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--objects", "nowhere"], "not 'rings' and not a folder"),
        (["--objects", "EMPTY"], "no mesh found"),
        (["--tasks", "juggle"], "unknown task 'juggle'"),
        (["--hands", "claw"], "unknown hand 'claw'"),
        (["--planners", "magic"], "unknown planner 'magic'"),
        (["--trials", "0"], "--trials must be"),
        (["--only", "teapot"], "holds no object named teapot"),
        (["--hands", "wonik_allegro"], "the planner plans for robotiq_2f85, umi_gripper"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(args, message, tmp_path, capsys):
    (tmp_path / "EMPTY").mkdir()
    args = [str(tmp_path / a) if a == "EMPTY" else a for a in args]
    code = main(
        ["bench", "--tasks", "lift", "--planners", "centroid-top", "--out", str(tmp_path / "o"), *args]
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and message in err[0], err
    assert not (tmp_path / "o" / "trials.jsonl").exists()


def test_a_trial_past_its_timeout_is_recorded_and_the_run_goes_on(tmp_path, monkeypatch):
    import benchmarks.runner

    # a trial that hangs (a 1 ms timeout on a real trial passed in the suite but failed run alone:
    # the trial finished, so where the alarm fell decided it)
    monkeypatch.setattr(benchmarks.runner, "run_trial_row", lambda *a, **k: time.sleep(30.0))
    settings = BenchSettings(**{**SMALL, "trials": 1, "only": ("sponge_v2",), "timeout_s": 0.2})
    doc = run_bench(settings, tmp_path / "t", progress=False, pictures=False)
    rows, _ = read_trials(tmp_path / "t" / "trials.jsonl")
    assert len(rows) == 1 and rows[0]["error"].startswith("timeout")
    assert rows[0]["lifted"] is False and doc["errors"][0]["trial"] == rows[0]["trial"]


def test_only_a_category_keeps_its_variants():
    """``--only mug`` keeps the daily set's mug (its unseen variant, mug_v2), not only an exact name."""
    from benchmarks.bench import _objects_of

    assert [o.name for o in _objects_of("daily", ("mug",))] == ["mug_v2"]
    assert [o.name for o in _objects_of("daily", ("mug_v2", "cup"))] == ["mug_v2", "cup_v2"]


def test_objects_are_decomposed_before_any_trial_and_outside_its_timeout(tmp_path, monkeypatch):
    """A mesh's first CoACD run may take longer than a trial's timeout: it runs before the trials."""
    import benchmarks.bench as bench
    import sim.decompose

    events = []
    real, run = sim.decompose.decompose, bench._execute

    def decompose(obj, *args, **kwargs):
        events.append("hulls")
        return real(obj, *args, **kwargs)

    def execute(todo, *args):
        events.append(f"trials {len(todo)}")
        return run(todo, *args)

    monkeypatch.setattr(sim.decompose, "decompose", decompose)
    monkeypatch.setattr(bench, "_execute", execute)
    settings = BenchSettings(**{**SMALL, "trials": 2})
    run_bench(settings, tmp_path / "d", progress=False, pictures=False, log=lambda m: None)
    assert events[:3] == ["hulls", "hulls", "trials 4"], events  # one per object, then the trials
