"""Pictures of what geongrasp does, for the README and for looking at results.

    MUJOCO_GL=egl python -m benchmarks.figures [--out assets/figures] [--seed 0]

Writes ``perception.png`` (built-in objects: sensor points coloured by perceived part, and the fitted
superquadrics with their primitive names), ``plans.png`` (``planner.plan`` on unseen objects for a
task: the parts, the MAP part's name, the best grasp's contacts, closing line and the 2F-85's pads,
and what MuJoCo made of it) and ``trial.png`` (a MuJoCo trial of the 2F-85 pouring from the real mug
held by its handle: start, grasp, end).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from benchmarks import OBJECT_SIM

OBJECTS = ("mug", "bottle", "hammer", "pan", "spray_bottle", "ladle")
COLOURS = ("tab:orange", "tab:blue", "tab:green")


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _frame(ax, points: np.ndarray, pad: float = 0.5) -> None:
    """Equal axes around ``points`` (a cube ``2 pad`` times their largest extent wide), no box."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    mid, r = 0.5 * (lo + hi), pad * float(np.max(hi - lo))
    ax.set_xlim(mid[0] - r, mid[0] + r)
    ax.set_ylim(mid[1] - r, mid[1] + r)
    ax.set_zlim(mid[2] - r, mid[2] + r)
    ax.set_axis_off()


def draw_model(ax, model, title: str = "") -> None:
    """Draw a ``planner.ObjectModel`` on a 3-D axis: each part's points and its fitted superquadric in
    the part's colour, the primitive names in the legend."""
    for part in model.parts:
        c = COLOURS[part.index % len(COLOURS)]
        p = part.points[:: max(1, len(part.points) // 1500)]
        ax.scatter(*p.T, s=0.6, c=c, alpha=0.5, linewidths=0, label=f"{part.index}: {part.primitive}")
        v, f = part.superquadric.mesh(16, 32)
        ax.plot_trisurf(*v.T, triangles=f, color=c, alpha=0.18, linewidth=0)
    ax.legend(loc="lower left", fontsize=6, markerscale=6, frameon=False)
    ax.set_title(title, fontsize=8)
    _frame(ax, model.points)


def save_drawing(path: Path, draw, *args, size: float = 5.0) -> Path:
    """One 3-D axis drawn by ``draw(ax, *args)``, saved to ``path`` (PNG)."""
    plt = _pyplot()
    fig = plt.figure(figsize=(size, size))
    draw(fig.add_subplot(1, 1, 1, projection="3d"), *args)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def perception_figure(path: Path, seed: int = 0) -> Path:
    from planner.perception.perceive import perceive
    from sim.objects import make_object
    from sim.sensors import inhand, laser

    plt = _pyplot()
    fig = plt.figure(figsize=(3.2 * len(OBJECTS), 6.4))
    for col, name in enumerate(OBJECTS):
        obj = make_object(name, 0)
        for row, sensor in enumerate((laser, inhand)):
            cloud = sensor(obj, 5000, rng=seed)
            model = perceive(cloud.points, rng=seed)
            ax = fig.add_subplot(2, len(OBJECTS), row * len(OBJECTS) + col + 1, projection="3d")
            names = ", ".join(p.primitive for p in model.parts)
            draw_model(ax, model, f"{name} ({cloud.sensor})\n{names}")
            ax.get_legend().remove()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


#: (object, variant or mesh name, task) drawn by :func:`plans_figure`.
PLANS = (("mug", 2, "pour"), ("hammer", 2, "lift"), ("pan", 2, "pour"), ("jug", 2, "place"),
         ("toruslarge", None, "lift"), ("headphones", None, "lift"))  # fmt: skip


def draw_plan(ax, plan, points, spec, title: str = "") -> None:
    """Draw a ``planner.GraspPlan`` on a 3-D axis: each part's points (the MAP part's darker, its name
    in the legend), the best grasp's contacts and closing line, and the pads of ``spec`` at the pose."""
    from scipy.spatial.transform import Rotation

    model = plan.model
    for part in model.parts:
        c = COLOURS[part.index % len(COLOURS)]
        p = part.points[:: max(1, len(part.points) // 1200)]
        mark = part.index == plan.map_part
        label = f"{part.primitive}{' (MAP)' if mark else ''} P={plan.posterior.probabilities[part.index]:.2f}"
        ax.scatter(*p.T, s=2.0 if mark else 1.0, c=c, alpha=0.8 if mark else 0.35, linewidths=0, label=label)
    if plan.grasps:
        g = plan.grasps[0]
        ax.plot(*g.contacts.T, color="k", lw=1.5)
        ax.scatter(*g.contacts.T, s=25, c="red", depthshade=False)
        rot = Rotation.from_quat([*g.pose[4:], g.pose[3]]).as_matrix()
        for box in spec.finger_boxes_at(np.array([g.width + 0.002]))[0][:1]:  # the pads
            for sign in (1.0, -1.0):
                lo, hi = box[0].copy(), box[1].copy()
                if sign < 0:
                    lo[0], hi[0] = -box[1][0], -box[0][0]
                corners = np.array(
                    [[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
                )
                w = g.pose[:3] + corners @ rot.T
                for i, j in (
                    (0, 1),
                    (0, 2),
                    (0, 4),
                    (1, 3),
                    (1, 5),
                    (2, 3),
                    (2, 6),
                    (3, 7),
                    (4, 5),
                    (4, 6),
                    (5, 7),
                    (6, 7),
                ):
                    ax.plot(*w[[i, j]].T, color="0.2", lw=0.6)
        approach = rot[:, 2]
        start = g.contacts.mean(axis=0) - 0.06 * approach
        ax.quiver(*start, *(0.04 * approach), color="k", lw=0.8, arrow_length_ratio=0.3)
    ax.legend(loc="lower left", fontsize=6, markerscale=4, frameon=False)
    ax.set_title(title, fontsize=8)
    _frame(ax, points, 0.55)


def plans_figure(path: Path, seed: int = 0) -> Path:
    from benchmarks.cli import DEFAULT_KB
    from planner.grasping.plan import plan
    from sim.executor import run_trial
    from sim.hands import load_hand
    from sim.meshes import load_mesh
    from sim.objects import make_object
    from sim.sensors import laser

    plt = _pyplot()
    hand = load_hand("robotiq_2f85")
    spec = hand.gripper_spec()
    cols = 3
    rows = -(-len(PLANS) // cols)
    fig = plt.figure(figsize=(3.6 * cols, 3.6 * rows))
    for col, (name, variant, task) in enumerate(PLANS):
        mesh = OBJECT_SIM / name / f"{name}.stl"
        if variant is None and not mesh.is_file():
            continue
        obj = make_object(name, variant) if variant is not None else load_mesh(mesh)
        points = laser(obj, 5000, rng=seed).points
        result = plan(points, task, DEFAULT_KB, spec, rng=seed)
        ax = fig.add_subplot(rows, cols, col + 1, projection="3d")
        label = f"{name}{f' v{variant}' if variant is not None else ' (real)'}, {task}"
        if result.grasps:
            trial = run_trial(obj, hand, result.grasps[0].pose, task, seed, opening=result.grasps[0].opening)
            g = result.grasps[0]
            label += (
                f"\n{g.grasp_type} on part {g.part} ({g.surface}), eps {g.epsilon:.3f}"
                f"\nMuJoCo: lifted {trial.lifted}, task {'done' if trial.task_success else 'failed'}"
            )
        else:
            label += f"\nno grasp: {result.reason[:60]}"
        draw_plan(ax, result, points, spec, label)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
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
    print(plans_figure(args.out / "plans.png", args.seed))
    print(trial_figure(args.out / "trial.png", args.seed))


if __name__ == "__main__":
    main()
