"""Simulation side of geongrasp: objects, sensors, CoACD decomposition, MuJoCo scenes, hands, trials."""

from __future__ import annotations

import importlib
import os

# MuJoCo picks its GL backend when it is first imported: default to headless EGL so that offscreen
# rendering (depth camera, trial renders) works on machines without a display.
os.environ.setdefault("MUJOCO_GL", "egl")

__all__ = [
    "make_object",
    "object_set",
    "CATEGORIES",
    "laser",
    "inhand",
    "depth_camera",
    "load_mesh",
    "decompose",
    "load_hand",
    "HANDS",
    "build_scene",
    "run_trial",
    "TrialResult",
    "render_trial",
]

# Modules load on first use: importing `sim` does not import MuJoCo.
_LAZY = {
    "make_object": "sim.objects",
    "object_set": "sim.objects",
    "CATEGORIES": "sim.objects",
    "laser": "sim.sensors",
    "inhand": "sim.sensors",
    "depth_camera": "sim.camera",
    "load_mesh": "sim.meshes",
    "decompose": "sim.decompose",
    "load_hand": "sim.hands",
    "HANDS": "sim.hands",
    "build_scene": "sim.scene",
    "run_trial": "sim.executor",
    "TrialResult": "sim.executor",
    "render_trial": "sim.render",
}


def _register_envs() -> None:
    """Register the Gymnasium environments (``sim.env``; the module loads on the first ``make``)."""
    try:
        import gymnasium
    except ImportError:  # pragma: no cover - gymnasium is a dependency
        return
    if "geongrasp/GraspRegion-v0" not in gymnasium.registry:
        gymnasium.register(id="geongrasp/GraspRegion-v0", entry_point="sim.env:GraspRegionEnv")
    if "geongrasp/GraspPose-v0" not in gymnasium.registry:
        gymnasium.register(id="geongrasp/GraspPose-v0", entry_point="sim.pose_env:GraspPoseEnv")


_register_envs()


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'sim' has no attribute {name!r}")
