"""Test-wide set-up: offscreen rendering and the offline Menagerie copy beside the repository.

Tests that load Menagerie hands carry ``pytest.mark.menagerie`` and are skipped, with a reason, where
no models can be found.
"""

import os
from pathlib import Path

import pytest

SHARED = Path(__file__).resolve().parents[1].parent / "shared"

os.environ.setdefault("MUJOCO_GL", "egl")
if not os.environ.get("MENAGERIE_ROOT") and (SHARED / "menagerie").is_dir():
    os.environ["MENAGERIE_ROOT"] = str(SHARED / "menagerie")


def pytest_configure(config):
    config.addinivalue_line("markers", "menagerie: needs MuJoCo Menagerie hand models (MENAGERIE_ROOT)")


def pytest_collection_modifyitems(config, items):
    if os.environ.get("MENAGERIE_ROOT"):
        return
    skip = pytest.mark.skip(reason="no Menagerie models: set MENAGERIE_ROOT")
    for item in items:
        if "menagerie" in item.keywords:
            item.add_marker(skip)
