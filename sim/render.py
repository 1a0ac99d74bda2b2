"""Offscreen pictures of a trial: start, grasp (hand closed) and end, side by side in one PNG.

Uses MuJoCo's offscreen renderer; headless machines need ``MUJOCO_GL=egl`` (set here if unset).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from planner.errors import SimulationError
from sim.executor import TrialResult, run_trial
from sim.scene import Scene, build_scene

__all__ = ["render_scene", "render_trial", "save_png"]

os.environ.setdefault("MUJOCO_GL", "egl")


def render_scene(scene: Scene, camera: str = "front", size: tuple[int, int] = (480, 360)) -> np.ndarray:
    """Render the scene's current state.

    Args:
        scene: the scene; camera: one of its cameras ("front", "side", "top"); size: (width, height), px.

    Returns:
        (height, width, 3) uint8 RGB image.

    Raises:
        SimulationError: no offscreen OpenGL context (try ``MUJOCO_GL=egl``) or an unknown camera.
    """
    import mujoco

    try:
        with mujoco.Renderer(scene.model, height=size[1], width=size[0]) as renderer:
            renderer.update_scene(scene.data, camera=camera)
            return renderer.render().copy()
    except Exception as err:  # GL errors come as several exception types
        raise SimulationError(
            f"offscreen rendering failed ({err}); MUJOCO_GL={os.environ.get('MUJOCO_GL')}"
        ) from err


def save_png(image: np.ndarray, path: str | Path) -> Path:
    """Write an (H, W, 3) uint8 image to ``path`` as PNG; returns the path."""
    from PIL import Image

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.ascontiguousarray(image)).save(path)
    return path


def render_trial(
    obj,
    hand,
    pose_grasp_in_object,
    task: str,
    path: str | Path,
    seed: int = 0,
    *,
    scene: Scene | None = None,
    camera: str = "front",
    size: tuple[int, int] = (480, 360),
    opening: float | None = None,
) -> tuple[TrialResult, Path]:
    """Run a trial and write a PNG of its start, grasp and end frames side by side.

    Args:
        obj, hand, pose_grasp_in_object, task, seed, scene, opening: as for
            :func:`sim.executor.run_trial`.
        path: PNG file to write. camera, size: as for :func:`render_scene`.

    Returns:
        The trial result and the PNG path.
    """
    if scene is None:
        scene = build_scene(obj, hand, image_size=(max(640, size[0]), max(480, size[1])))
    frames: dict[str, np.ndarray] = {}

    def grab(name: str, sc: Scene) -> None:
        frames[name] = render_scene(sc, camera, size)

    result = run_trial(
        obj, hand, pose_grasp_in_object, task, seed, scene=scene, on_phase=grab, opening=opening
    )
    blank = np.zeros((size[1], size[0], 3), np.uint8)
    strip = [frames.get(k, blank) for k in ("start", "grasp", "end")]
    gap = np.full((size[1], 4, 3), 255, np.uint8)
    image = np.concatenate([strip[0], gap, strip[1], gap, strip[2]], axis=1)
    return result, save_png(image, path)
