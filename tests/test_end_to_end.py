"""End to end through the command line: demonstrate, learn, plan; and the main job."""

import json
import warnings
from pathlib import Path

import numpy as np
import pytest

from benchmarks.cli import main
from benchmarks.demo import segment_semantics
from sim.objects import make_object
from sim.sensors import laser


def run(argv, capsys):
    code = main(argv)
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope="module")
def kb_path(tmp_path_factory):
    d = tmp_path_factory.mktemp("learn")
    demos, kb = d / "demos.jsonl", d / "kb.json"
    # two shape variants of each, as the shipped knowledge base learns from: one mug's handle alone
    # comes out a box or a bent cylinder by the scan's luck, and unseen mugs' handles generalise only
    # from the primitives seen (with variant 0 alone, a box: 0 of 4 unseen mugs poured by the handle)
    argv = ["demos", "--objects", "mug,pan,hammer", "--variants", "2", "--out", str(demos), "--json"]
    assert main(argv) == 0
    assert main(["learn", str(demos), "--out", str(kb), "--json"]) == 0
    return kb


def test_plan_picks_the_handle_of_unseen_mugs_to_pour(kb_path, tmp_path, capsys):
    from planner.perception.perceive import perceive

    hits = []
    for variant in (3, 4, 5, 6):
        obj = make_object("mug", variant)
        cloud = laser(obj, 4000, rng=11)
        path = tmp_path / f"mug{variant}.npy"
        np.save(path, cloud.points)
        argv = ["plan", "--points", str(path), "--task", "pour", "--kb", str(kb_path), "--json"]
        code, out, err = run(argv, capsys)
        assert code == 0, err
        doc = json.loads(out)
        assert {"task", "posterior", "map_part"} <= set(doc)
        # each probability is printed to 6 decimals: their sum is 1 to the rounding of up to 3 parts
        assert sum(e["probability"] for e in doc["posterior"]) == pytest.approx(1.0, abs=5e-6)
        model = perceive(cloud.points, rng=0)  # the plan command's own seed: the same segmentation
        sem = segment_semantics([p.point_indices for p in model.parts], cloud.labels, obj.part_names)
        hits.append(sem[doc["map_part"]] == "handle")
    # People pour from a mug by its handle (the default protocol); one miss in four is allowed for a
    # segmentation that splits a handle badly.
    assert sum(hits) >= 3, hits


def test_demonstrations_without_grasp_type_labels_learn_with_the_shipped_thresholds(
    kb_path, tmp_path, capsys
):
    """A rig's recordings carry no grasp-type label (``labels`` is optional in the format): ``learn``
    classifies them with the shipped knowledge base's thresholds and says so on stderr. The counts
    of each grasp type it learns are within 15 % of the demonstrations of the labels' counts
    (measured: 12 %; one by one, 22 % of the demonstrations get another type than their label: the
    shipped thresholds are fitted over every built-in object at once; from these demonstrations' own
    labels, 0.4 %). ``--thresholds`` names another knowledge base; a missing one is refused. The
    rig's CSV export, which has no labels, learns as the JSON Lines do."""
    from planner.learning.knowledge import KnowledgeBase

    rows = [json.loads(line) for line in (kb_path.parent / "demos.jsonl").read_text().splitlines()]
    unlabelled = tmp_path / "unlabelled.jsonl"
    unlabelled.write_text(
        "".join(json.dumps({k: v for k, v in r.items() if k != "labels"}) + "\n" for r in rows)
    )
    kb_out = tmp_path / "kb.json"
    with warnings.catch_warnings():
        warnings.simplefilter("always")
        code, out, err = run(["learn", str(unlabelled), "--out", str(kb_out), "--json"], capsys)
    assert code == 0, err
    assert "warning: no demonstration carries a grasp-type label" in err
    kb = KnowledgeBase.load(kb_out)
    counted = sum(o.counts.sum(axis=(0, 1)) for o in kb.objects)  # (top, side, handle) over everything
    labelled = np.array(
        [sum(r["labels"]["grasp_type"] == t for r in rows) for t in ("top", "side", "handle")]
    )
    assert counted.sum() >= 0.9 * len(rows)  # demonstrations whose contacts fell on a part
    assert np.abs(counted - labelled).sum() / 2 <= 0.15 * len(rows), (counted, labelled)
    assert json.loads(out)["grasp_types"] == dict(
        zip(("top", "side", "handle"), counted.tolist(), strict=True)
    )
    code, _, err = run(["learn", str(unlabelled), "--out", str(kb_out), "--thresholds", str(kb_path)], capsys)
    assert code == 0 and "warning: no demonstration" not in err
    # the rig's CSV export, which carries no labels, learns the same tables
    from planner.learning.demonstrations import read_demonstrations, write_rig_csv

    write_rig_csv(tmp_path / "rig.csv", read_demonstrations(unlabelled))
    with warnings.catch_warnings():  # the command is one process; here the same warning comes twice
        warnings.simplefilter("always")
        code, _, err = run(
            ["learn", str(tmp_path / "rig.csv"), "--out", str(tmp_path / "kb_csv.json")], capsys
        )
    assert code == 0 and "warning: no demonstration carries a grasp-type label" in err
    from_csv = KnowledgeBase.load(tmp_path / "kb_csv.json")
    assert sum(o.counts.sum() for o in from_csv.objects) == sum(o.counts.sum() for o in kb.objects)
    code, _, err = run(
        ["learn", str(unlabelled), "--out", str(kb_out), "--thresholds", str(tmp_path / "none.json")], capsys
    )
    assert code == 2 and err.count("\n") == 1 and "no such knowledge base" in err


def test_learning_commands_refuse_bad_files(tmp_path, capsys):
    bad = tmp_path / "bad.jsonl"
    bad.write_text("{not json\n")
    code, out, err = run(["learn", str(bad), "--out", str(tmp_path / "kb.json")], capsys)
    assert code == 2 and "not JSON" in err and len(err.strip().splitlines()) == 1
    kb = tmp_path / "kb.json"
    kb.write_text('{"schema": "something.else/9"}')
    code, out, err = run(["plan", "--object", "mug", "--task", "pour", "--kb", str(kb)], capsys)
    assert code == 2 and out == "" and len(err.strip().splitlines()) == 1
    code, out, err = run(
        ["demos", "--protocol", str(tmp_path / "none.json"), "--out", str(tmp_path / "d")], capsys
    )
    assert code == 2 and len(err.strip().splitlines()) == 1
    code, out, err = run(["demos", "--objects", "teapot", "--out", str(tmp_path / "d")], capsys)
    assert code == 2 and "teapot" in err
    code, out, err = run(["plan", "--object", "mug", "--task", "juggle"], capsys)
    assert code == 2 and "juggle" in err


def test_demo_main_job(tmp_path, capsys):
    code, out, err = run(["demo", "--out", str(tmp_path), "--json"], capsys)
    assert code == 0, err
    doc = json.loads(out)
    assert (tmp_path / "report.json").is_file() and (tmp_path / "kb.json").is_file()
    assert len(doc["rows"]) == 39
    # Chance is about 0.4 (2–3 parts per object); the learned planner does far better.
    assert doc["region_accuracy"] >= 0.75
    # Held-out categories (jug, cup) are planned through familiar parts only.
    assert doc["held_out_accuracy"] >= 0.5
    # The planned grasps are executed: 0.87 lifted and 0.82 task-correct at seed 0 (the heavy held-out
    # jugs slip by their handles); floors below that, far above no grasp at all.
    assert doc["lift_success"] >= 0.75 and doc["task_correct"] >= 0.7
    for row in doc["rows"]:
        assert row["lifted"] is False or len(row["pose"]) == 7
        assert row["task_correct"] == bool(row["task_success"] and row["on_task_part"])
    assert doc["pictures"] and all(Path(p).is_file() and Path(p).suffix == ".png" for p in doc["pictures"])
