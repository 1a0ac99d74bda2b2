"""Test-wide set-up: offscreen rendering and the offline Menagerie copy beside the repository."""

import os
from pathlib import Path

SHARED = Path(__file__).resolve().parents[1].parent / "shared"

os.environ.setdefault("MUJOCO_GL", "egl")
if not os.environ.get("MENAGERIE_ROOT") and (SHARED / "menagerie").is_dir():
    os.environ["MENAGERIE_ROOT"] = str(SHARED / "menagerie")
