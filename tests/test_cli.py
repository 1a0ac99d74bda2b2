"""The command line: bad input is one line on stderr and exit code 2, never a traceback."""

import json
import subprocess
import sys

import numpy as np
import pytest

from benchmarks import OBJECT_SIM
from benchmarks.cli import main


def run(argv, capsys):
    code = main(argv)
    out, err = capsys.readouterr()
    return code, out, err


def test_unknown_subcommand_is_one_line_exit_2(capsys):
    code, out, err = run(["nope"], capsys)
    assert code == 2 and out == "" and len(err.strip().splitlines()) == 1


def test_missing_points_file(tmp_path, capsys):
    code, out, err = run(["perceive", "--points", str(tmp_path / "none.npy"), "--json"], capsys)
    assert code == 2 and out == ""
    assert err.strip().splitlines() == [err.strip()] and "no such file" in err


@pytest.mark.parametrize(
    "cloud, needle",
    [
        (np.full((50, 3), np.nan), "NaN"),
        (np.random.default_rng(0).normal(scale=30.0, size=(100, 3)), "millimetres"),
        (np.zeros((1, 3)), "distinct"),
        (np.outer(np.linspace(0, 0.1, 60), [1.0, 0.0, 0.0]), "collinear"),
    ],
)
def test_bad_clouds(tmp_path, capsys, cloud, needle):
    path = tmp_path / "c.npy"
    np.save(path, cloud)
    code, out, err = run(["perceive", "--points", str(path)], capsys)
    assert code == 2 and out == "" and needle in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1


def test_console_script_exits_2_without_traceback(tmp_path):
    path = tmp_path / "c.npy"
    np.save(path, np.zeros((0, 3)))
    proc = subprocess.run(
        [sys.executable, "-m", "benchmarks.cli", "perceive", "--points", str(path)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2 and "Traceback" not in proc.stderr and "empty" in proc.stderr


def test_perceive_json_on_a_point_file(tmp_path, capsys):
    rng = np.random.default_rng(1)
    v = rng.normal(size=(3000, 3))
    pts = 0.03 * v / np.linalg.norm(v, axis=1, keepdims=True) + rng.normal(scale=0.0005, size=(3000, 3))
    path = tmp_path / "sphere.npy"
    np.save(path, pts)
    code, out, err = run(["perceive", "--points", str(path), "--json"], capsys)
    assert code == 0, err
    doc = json.loads(out)
    assert doc["k"] == len(doc["parts"]) >= 1
    part = max(doc["parts"], key=lambda p: p["n_points"])
    np.testing.assert_allclose(part["superquadric"]["scale"], [0.03] * 3, atol=0.003)


def test_trial_command_judges_a_top_grasp_and_an_empty_one(capsys):
    # Top grasp of the sponge (72 mm across y), closing along y; then the same grasp 20 cm to the side.
    top = "0 0 0.005 0 0.707107 0.707107 0"
    code, out, err = run(["trial", "--object", "sponge", "--grasp", top, "--task", "lift", "--json"], capsys)
    assert code == 0, err
    doc = json.loads(out)
    assert doc["lifted"] is True and doc["task_success"] is True and doc["error"] is None
    air = "0.2 0 0.005 0 0.707107 0.707107 0"
    code, out, err = run(["trial", "--object", "sponge", "--grasp", air, "--task", "lift", "--json"], capsys)
    assert code == 0, err
    assert json.loads(out)["lifted"] is False


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["--grasp", "0 0 0 1 0"], "7 numbers"),
        (["--grasp", "0 0 0 1 0 0 x"], "7 numbers"),
        (["--grasp", "0 0 0 0 0 0 0"], "unit length"),
        (["--grasp", "0 0 0 1 0 0 0", "--hand", "no_such_hand"], "no_such_hand"),
        (["--grasp", "0 0 0 1 0 0 0", "--opening", "-0.01"], "opening"),
        (["--grasp", "0 0 0 1 0 0 0", "--opening", "nan"], "opening"),
    ],
)
def test_trial_bad_input(capsys, argv, needle):
    code, out, err = run(["trial", "--object", "sponge", "--task", "lift", *argv], capsys)
    assert code == 2 and out == "" and needle in err and len(err.strip().splitlines()) == 1


def test_warnings_are_one_line(tmp_path, capsys):
    import trimesh

    box = trimesh.creation.box(extents=(0.06, 0.05, 0.04))
    soup = trimesh.Trimesh(box.vertices, box.faces[:-1], process=False)  # one face missing: repaired
    path = tmp_path / "open_box.stl"
    soup.export(path)
    code, out, err = run(["perceive", "--mesh", str(path), "--n-points", "2000"], capsys)
    assert code == 0, err
    warns = [line for line in err.splitlines() if "warning" in line]
    assert warns and all(line.startswith("geongrasp perceive: warning: ") for line in warns)
    assert "check_mesh" not in err and "Warning:" not in err  # no source line, no category name


# --- what a new user meets (issue "The benchmark command ...": the command-line list) ---------------


def test_no_arguments_lists_the_subcommands_and_version_exists(capsys):
    code, out, err = run([], capsys)
    assert code == 0 and err == ""
    for name in ("demo", "perceive", "demos", "learn", "plan", "trial", "bench"):
        assert f"    {name}" in out
    assert "``" not in out  # no reStructuredText in the description
    with pytest.raises(SystemExit) as info:
        main(["--version"])
    assert info.value.code == 0 and capsys.readouterr().out.startswith("geongrasp ")


@pytest.mark.parametrize("command", ["demo", "perceive", "demos", "learn", "plan", "trial", "bench"])
def test_help_explains_seed_and_json_and_shows_defaults(command, capsys):
    with pytest.raises(SystemExit):
        main([command, "-h"])
    out = " ".join(capsys.readouterr().out.split())
    assert "--json print one JSON document" in out
    if "--seed" in out:
        seed_help = out.split("--seed SEED", 2)[-1].split(" --")[0]
        assert "seed" in seed_help and "(default: 0)" in seed_help, seed_help


def test_output_paths_are_checked_before_the_work(tmp_path, capsys):
    a_file = tmp_path / "afile"
    a_file.write_text("x")
    demos = tmp_path / "d.jsonl"
    for argv, needle in [
        (["learn", str(demos), "--out", str(a_file / "kb.json")], "is a file, not a folder"),
        (["demo", "--out", str(a_file)], "is a file; give a folder"),
        (["demos", "--objects", "mug", "--out", str(tmp_path)], "is a folder; give a file path"),
        (
            [
                "trial",
                "--object",
                "sponge",
                "--task",
                "lift",
                "--grasp",
                "0 0 0.03 0 0.707107 0.707107 0",
                "--png",
                str(a_file / "t.png"),
            ],
            "is a file, not a folder",
        ),  # fmt: skip
        (["perceive", "--object", "mug", "--png", str(a_file / "p.png")], "is a file, not a folder"),
        (["plan", "--object", "mug", "--task", "pour", "--png", str(tmp_path)], "is a folder; give a file"),
    ]:
        t0 = __import__("time").perf_counter()
        code, out, err = run(argv, capsys)
        assert code == 2 and needle in err and len(err.strip().splitlines()) == 1, (argv, err)
        assert __import__("time").perf_counter() - t0 < 5.0, "refused before the work"
    # a missing parent folder is made
    deep = tmp_path / "new" / "deeper" / "d.jsonl"
    code, out, err = run(
        ["demos", "--objects", "mug", "--trials", "1", "--subjects", "1", "--out", str(deep)], capsys
    )
    assert code == 0 and deep.is_file(), err


def test_demos_with_no_variants_and_learn_from_a_device_are_refused(tmp_path, capsys):
    code, out, err = run(["demos", "--variants", "0", "--out", str(tmp_path / "d.jsonl")], capsys)
    assert code == 2 and "--variants must be >= 1" in err and not (tmp_path / "d.jsonl").exists()
    code, out, err = run(["learn", "/dev/null", "--out", str(tmp_path / "kb.json")], capsys)
    assert code == 2 and "not a regular file" in err and "no such" not in err


def test_unreadable_inputs_read_plainly(tmp_path, capsys):
    text = tmp_path / "t.npy"
    text.write_text("0 0 0\n1 1 1\n")
    code, out, err = run(["perceive", "--points", str(text)], capsys)
    assert code == 2 and "not a numpy array" in err and "pickle" not in err
    empty = tmp_path / "e.npy"
    np.save(empty, np.zeros((0, 3)))
    code, out, err = run(["perceive", "--points", str(empty)], capsys)
    assert code == 2 and "at least 30 distinct points" in err  # the same words as too few points
    for argv in (["plan", "--object", "mug", "--task", "juggle"],
                 ["trial", "--object", "mug", "--task", "juggle", "--grasp", "0 0 0 1 0 0 0"]):  # fmt: skip
        code, out, err = run(argv, capsys)
        assert code == 2 and "unknown task 'juggle'; accepted: place, lift, pour" in err
    code, out, err = run(["trial", "--object", "mug", "--task", "lift", "--grasp", "0 0 nan 1 0 0 0"], capsys)
    assert code == 2 and "7 finite numbers" in err and "(7,)" not in err


def test_a_mesh_that_would_tip_over_is_named_before_the_trial(tmp_path, capsys):
    """A mesh given in a pose it cannot rest in falls in the simulation before the hand arrives: the
    trial says so (stderr and the JSON's ``warnings``); a resting mesh gets no such note."""
    import trimesh

    box = trimesh.creation.box(extents=[0.08, 0.05, 0.03])
    box.export(tmp_path / "box.stl")
    box.apply_transform(trimesh.transformations.rotation_matrix(np.radians(30.0), [1.0, 0.0, 0.0]))
    box.export(tmp_path / "tipped.stl")
    grasp = "0 0 0.02 0 1 0 0"
    code, out, err = run(["trial", "--mesh", str(tmp_path / "tipped.stl"), "--grasp", grasp, "--task", "lift",
                          "--json"], capsys)  # fmt: skip
    assert code == 0 and "does not rest on a table as modelled" in err
    assert "30 deg" in err and json.loads(out)["warnings"]
    code, out, err = run(["trial", "--mesh", str(tmp_path / "box.stl"), "--grasp", grasp, "--task", "lift",
                          "--json"], capsys)  # fmt: skip
    assert code == 0 and "rest" not in err and "warnings" not in json.loads(out)


def _colour_fraction(image: np.ndarray, rgb, tol: float = 0.12) -> float:
    """The fraction of the image's pixels within ``tol`` of ``rgb`` (each channel in [0, 1])."""
    return float((np.abs(image[..., :3] - np.asarray(rgb)).max(axis=-1) < tol).mean())


def test_perceive_and_plan_draw_what_they_found(tmp_path, capsys):
    """``perceive --png`` draws each part in its colour (the mug: its body orange, its handle blue);
    ``plan --png`` draws the parts and the best grasp's contacts in red."""
    import matplotlib.colors
    import matplotlib.image

    code, out, err = run(["perceive", "--object", "mug", "--png", str(tmp_path / "p.png")], capsys)
    assert code == 0 and "wrote" in err, err
    image = matplotlib.image.imread(tmp_path / "p.png")
    assert image.shape[0] >= 400 and image.shape[1] >= 400

    # the superquadrics are drawn translucent over white: lighter tints of the parts' colours
    def tint(name):
        return 0.65 + 0.35 * np.asarray(matplotlib.colors.to_rgb(name))

    assert _colour_fraction(image, tint("tab:orange"), 0.06) > 0.002
    assert _colour_fraction(image, tint("tab:blue"), 0.06) > 0.002
    assert _colour_fraction(image, tint("tab:green"), 0.06) < 1e-4  # no third part
    code, out, err = run(
        ["plan", "--object", "mug", "--task", "pour", "--png", str(tmp_path / "q.png"), "--json"], capsys
    )
    assert code == 0 and json.loads(out)["grasps"], err
    image = matplotlib.image.imread(tmp_path / "q.png")
    assert _colour_fraction(image, (1.0, 0.0, 0.0), 0.25) > 1e-4  # the contacts


@pytest.mark.parametrize("seed", ["0", "3"])
def test_plan_plans_on_the_parts_perceive_shows_for_the_same_seed(capsys, seed):
    """A user looks at ``perceive``'s parts and then plans: the same cloud and seed, the same parts
    (a real mug's scan, whose segmentation draws differ between two seeded generators)."""
    mesh = str(OBJECT_SIM / "mug" / "mug.stl")
    code, out, err = run(["perceive", "--mesh", mesh, "--seed", seed, "--json"], capsys)
    assert code == 0, err
    parts = [(p["primitive"], p["n_points"]) for p in json.loads(out)["parts"]]
    code, out, err = run(["plan", "--mesh", mesh, "--task", "pour", "--seed", seed, "--json"], capsys)
    assert code == 0, err
    doc = json.loads(out)
    assert sorted((e["primitive"], e["n_points"]) for e in doc["posterior"]) == sorted(parts)
    assert doc["timings_ms"]["perception"] > 0.0
