"""The README's Python example runs as written and its commands name real subcommands and benchmarks."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

from benchmarks.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


BLOCKS = re.findall(r"```python\n(.*?)```", README, flags=re.S)


def test_python_examples_run(monkeypatch, capsys):
    assert len(BLOCKS) == 2  # the planner and the Gymnasium environment
    monkeypatch.chdir(ROOT)
    exec(compile(BLOCKS[0], "README.md", "exec"), {})
    printed = capsys.readouterr().out.split("\n")
    assert printed[1].split()[0] in ("True", "False")  # trial.lifted
    exec(compile(BLOCKS[1], "README.md", "exec"), {})
    reward, success = capsys.readouterr().out.split()[:2]
    assert reward in ("0.0", "1.0") and success in ("True", "False")


@pytest.mark.parametrize("line", [ln for ln in README.splitlines() if ln.lstrip().startswith("geongrasp ")])
def test_command_lines_parse(line):
    args = [a.replace("$M", "mesh.stl") for a in shlex.split(line.split("#")[0])[1:]]
    build_parser().parse_args(args)  # argparse exits (SystemExit) on an unknown option or subcommand


def test_benchmark_modules_named_exist():
    for mod in set(re.findall(r"python -m (benchmarks\.\w+)", README)):
        assert (ROOT / (mod.replace(".", "/") + ".py")).is_file(), mod
