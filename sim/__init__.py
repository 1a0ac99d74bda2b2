"""Simulation side of geongrasp: objects, sensors, CoACD decomposition, MuJoCo scenes, hands, trials."""

import os

# MuJoCo picks its GL backend when it is first imported: default to headless EGL so that offscreen
# rendering (depth camera, trial renders) works on machines without a display.
os.environ.setdefault("MUJOCO_GL", "egl")
