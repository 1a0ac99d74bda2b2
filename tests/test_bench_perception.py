"""The perception speed benchmark runs on a folder of meshes as on the built-in objects."""

from __future__ import annotations

import json

import trimesh

from benchmarks import bench_perception


def test_a_mesh_folder_is_timed_object_by_object(tmp_path, capsys):
    box = trimesh.creation.box((0.06, 0.04, 0.03))
    box.apply_translation([0.0, 0.0, 0.015])
    box.export(tmp_path / "box.stl")
    argv = ["--objects", str(tmp_path), "--repeats", "1", "--fit-passes", "0", "--n-points", "1500", "--json"]
    bench_perception.main(argv)
    doc = json.loads(capsys.readouterr().out)
    assert doc["objects"] == str(tmp_path)
    [row] = doc["rows"]
    assert row["object"] == "box" and row["true_k"] is None  # a mesh carries no part labels
    assert row["k"] == 1 and row["ms"] > 0.0
