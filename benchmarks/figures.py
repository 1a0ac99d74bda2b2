"""Pictures of what geongrasp does, for the README and for looking at results.

    MUJOCO_GL=egl python -m benchmarks.figures [--out assets/figures] [--seed 0]

Writes ``perception.png`` (built-in objects: sensor points coloured by perceived part, and the fitted
superquadrics with their primitive names) and ``trial.png`` (a MuJoCo trial of the 2F-85 pouring from
the real mug held by its handle: start, grasp, end).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from benchmarks import OBJECT_SIM

OBJECTS = ("mug", "bottle", "hammer", "pan", "spray_bottle", "ladle")
COLOURS = ("tab:orange", "tab:blue", "tab:green")


def perception_figure(path: Path, seed: int = 0) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from planner.perception.perceive import perceive
    from sim.objects import make_object
    from sim.sensors import inhand, laser

    fig = plt.figure(figsize=(3.2 * len(OBJECTS), 6.4))
    for col, name in enumerate(OBJECTS):
        obj = make_object(name, 0)
        for row, sensor in enumerate((laser, inhand)):
            cloud = sensor(obj, 5000, rng=seed)
            model = perceive(cloud.points, rng=seed)
            ax = fig.add_subplot(2, len(OBJECTS), row * len(OBJECTS) + col + 1, projection="3d")
            for part in model.parts:
                c = COLOURS[part.index % len(COLOURS)]
                p = part.points[:: max(1, len(part.points) // 1500)]
                ax.scatter(*p.T, s=0.6, c=c, alpha=0.5, linewidths=0)
                v, f = part.superquadric.mesh(16, 32)
                ax.plot_trisurf(*v.T, triangles=f, color=c, alpha=0.18, linewidth=0)
            names = ", ".join(p.primitive for p in model.parts)
            ax.set_title(f"{name} ({cloud.sensor})\n{names}", fontsize=8)
            lo, hi = cloud.points.min(axis=0), cloud.points.max(axis=0)
            mid, r = 0.5 * (lo + hi), 0.5 * float(np.max(hi - lo))
            ax.set_xlim(mid[0] - r, mid[0] + r)
            ax.set_ylim(mid[1] - r, mid[1] + r)
            ax.set_zlim(mid[2] - r, mid[2] + r)
            ax.set_axis_off()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def trial_figure(path: Path, seed: int = 0) -> Path | None:
    from sim.executor import grasp_pose
    from sim.meshes import load_mesh
    from sim.render import render_trial

    mug = OBJECT_SIM / "mug" / "mug.stl"
    if not mug.is_file():
        return None
    pose = grasp_pose([0.0525, 0.0, 0.02], approach=[0, 0, -1], closing=[0, 1, 0])
    result, out = render_trial(load_mesh(mug), "robotiq_2f85", pose, "pour", path, seed=seed)
    print(f"trial: lifted={result.lifted} task_success={result.task_success} slip={result.slip_mm:.2f} mm")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("assets/figures"))
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    print(perception_figure(args.out / "perception.png", args.seed))
    print(trial_figure(args.out / "trial.png", args.seed))


if __name__ == "__main__":
    main()
