"""Speed, slip and scripted-grasp benchmark of the MuJoCo trial executor (2F-85).

    python -m benchmarks.bench_trial [--json] [--trials N] [--rounds R] [--seeds S] [--skip-grasps]

Prints, for the Robotiq 2F-85 on the real mug decomposed by CoACD (<= 16 hulls):
  * trials/s per task, simulated steps/s, and the ratio of trial wall time to the time of the same
    number of raw ``mj_step`` calls on the same scene (the trial's own commands replayed step by step,
    measured in the same run, interleaved; medians over trials and rounds), without the disturbance
    test after the lift, and trials/s with it (as ``geongrasp bench`` runs them);
  * slip during the 2 s hold of a firm grasp of a 100 g object, and how slip and speed change with the
    contact settings (the justification of ``sim.scene.CONTACT``);
  * outcomes of scripted grasps (box top, cylinder side, empty air, a miss) over seeds, and hand-picked
    grasps of real meshes from ``../shared/objects/object_sim`` per task against the expected outcome,
    and the Allegro hand's top grasps of the primitives (reported, judged on lift only).

Needs ``MENAGERIE_ROOT`` offline; CoACD hulls are cached under ``$GEONGRASP_CACHE/hulls`` (default
``/tmp/geongrasp-cache/hulls``). Run with ``OMP_NUM_THREADS=1``; the machine's load shows in the raw
``mj_step`` rate printed beside every figure.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import mujoco
import trimesh

from benchmarks import OBJECT_SIM, run_script
from sim.executor import TASKS, TrialResult, TrialSettings, grasp_pose, run_trial
from sim.scene import CONTACT, Scene, build_scene

__all__ = [
    "ScriptedGrasp",
    "SCRIPTED",
    "REAL_GRASPS",
    "ALLEGRO_GRASPS",
    "OBJECT_SIM",
    "real_mesh",
    "scripted_object",
    "scene_for",
    "hull_cache_dir",
    "main",
]

_DOWN, _X, _Y = [0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]


@dataclass(frozen=True)
class ScriptedGrasp:
    """A hand-picked grasp and what it should do.

    Attributes:
        name: label. obj: object name (a scripted primitive or a mesh in ``OBJECT_SIM``).
        pose: (7,) grasp pose in the object frame (x y z qw qx qy qz, metres).
        expect: task -> expected task success; None where the task has no meaning for the object
            (pouring a banana): it is run and reported, not judged.
        hand: the hand (``sim.hands.HANDS``).
    """

    name: str
    obj: str
    pose: tuple[float, ...]
    expect: dict[str, bool | None]
    hand: str = "robotiq_2f85"


def _g(name, obj, position, approach, closing, expect, hand="robotiq_2f85") -> ScriptedGrasp:
    return ScriptedGrasp(name, obj, tuple(grasp_pose(position, approach, closing)), expect, hand)


_ALL = {"lift": True, "pour": True, "place": True}
_NONE = {"lift": False, "pour": False, "place": False}

#: Grasps of scripted primitives: box 50 x 50 x 80 mm (100 g), cylinder r 30 mm, h 100 mm (100 g).
SCRIPTED: tuple[ScriptedGrasp, ...] = (
    _g("box_top", "box", [0, 0, 0.015], _DOWN, _X, _ALL),
    _g("cylinder_side", "cylinder", [0, 0, 0.0], _X, _Y, _ALL),
    _g("empty_air", "box", [0.0, 0.25, 0.10], _DOWN, _X, _NONE),
    _g("miss_beside", "cylinder", [0.0, 0.09, 0.0], _X, _Y, _NONE),
)

#: Hand-picked grasps of real meshes (object frames of the STL files; measured from their vertices).
REAL_GRASPS: tuple[ScriptedGrasp, ...] = (
    _g("mug_handle", "mug", [0.0525, 0, 0.02], _DOWN, _Y, _ALL),
    _g("mug_body", "mug", [-0.017, 0, 0.0], _X, _Y, _ALL),
    _g("waterbottle_body", "waterbottle", [0, 0, 0.0], _X, _Y, _ALL),
    _g("hammer_handle", "hammer", [0.0, 0.0155, 0.010], _DOWN, _Y, _ALL),
    _g(
        "banana_middle",
        "banana",
        [0.0, 0.0285, 0.008],  # 5 mm over its section's middle: at 3 mm, tight hulls drop it 1 in 3
        _DOWN,
        _Y,
        {"lift": True, "pour": None, "place": True},
    ),
    _g("mouse_across", "mouse", [0.0, 0.0, 0.003], _DOWN, _Y, _ALL),
    _g("lightbulb_bulb", "lightbulb", [0.025, 0.0, 0.005], _DOWN, _Y, _ALL),
)


_LIFT_ONLY = {"lift": True, "pour": None, "place": None}

#: The dexterous hand on the scripted primitives (top grasps, thumb opposing the fingers along x).
ALLEGRO_GRASPS: tuple[ScriptedGrasp, ...] = (
    _g("allegro_box_top", "box", [0, 0, 0.0], _DOWN, _X, _LIFT_ONLY, "wonik_allegro"),
    _g("allegro_cylinder_top", "cylinder", [0, 0, 0.0], _DOWN, _X, _LIFT_ONLY, "wonik_allegro"),
)


def scripted_object(name: str) -> trimesh.Trimesh:
    """The scripted primitives: "box" (50 x 50 x 80 mm) and "cylinder" (r 30 mm, h 100 mm)."""
    if name == "box":
        return trimesh.creation.box([0.05, 0.05, 0.08])
    if name == "cylinder":
        return trimesh.creation.cylinder(radius=0.03, height=0.10, sections=48)
    raise KeyError(name)


def real_mesh(name: str) -> trimesh.Trimesh:
    """A mesh of ``OBJECT_SIM`` loaded through ``sim.meshes.load_mesh`` (checked, metres)."""
    import warnings

    from sim.meshes import load_mesh

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # repairs are reported by sim.meshes; not this benchmark's topic
        return load_mesh(OBJECT_SIM / name / f"{name}.stl")


def hull_cache_dir() -> Path:
    """CoACD cache of this benchmark and the tests: ``$GEONGRASP_CACHE/hulls``, else under /tmp."""
    return Path(os.environ.get("GEONGRASP_CACHE") or "/tmp/geongrasp-cache") / "hulls"


def scene_for(obj: str, hand: str = "robotiq_2f85", **kw) -> Scene:
    """Scene of a scripted primitive (100 g unless ``mass`` is given) or a real mesh (CoACD hulls)."""
    if obj in ("box", "cylinder"):
        mesh = scripted_object(obj)
        kw.setdefault("mass", 0.1)
        return build_scene(mesh, hand, hulls=[mesh], **kw)
    from sim.decompose import decompose

    mesh = real_mesh(obj)
    return build_scene(mesh, hand, hulls=decompose(mesh, cache_dir=hull_cache_dir()), **kw)


# ---------------------------------------------------------------- speed
def _replay_raw(scene: Scene, result: TrialResult) -> float:
    """Seconds taken by the trial's commands replayed with one ``mj_step`` call per step."""
    m, d = scene.model, scene.data
    scene.reset(result.pose_pregrasp)
    scene.scale_object_friction(result.friction_scale)
    k = (result.sim_steps // max(len(result.commands), 1)) or 1
    mocap, act = scene.mocap, scene.binding.actuator_ids
    t0 = time.perf_counter()
    for c in result.commands:
        d.mocap_pos[mocap] = c[:3]
        d.mocap_quat[mocap] = c[3:7]
        d.ctrl[act] = c[7:]
        for _ in range(k):
            mujoco.mj_step(m, d)
    return time.perf_counter() - t0


def bench_speed(scene: Scene, grasp: ScriptedGrasp, trials: int, rounds: int) -> dict:
    """Trials/s, steps/s and trial/raw ratio per task, and trials/s with the disturbance test.

    Each trial runs without the disturbance test (``TrialSettings.disturbance``) and is paired with a
    raw replay of its own commands right after it, so both see the same machine load, and then again
    with the test, as ``geongrasp bench`` runs it (its pushes are simulated steps the replay does not
    have). Figures are medians over all trials of all rounds (robust to load bursts on a shared
    machine), rounds interleave the tasks.
    """
    plain = TrialSettings(disturbance=False)
    for task in TASKS:
        run_trial(None, None, grasp.pose, task, 0, scene=scene)  # warm up
    rows: dict[str, list[tuple[float, float, int, bool, float]]] = {task: [] for task in TASKS}
    for _ in range(rounds):
        for task in TASKS:
            for seed in range(trials):
                t0 = time.perf_counter()
                r = run_trial(None, None, grasp.pose, task, seed, scene=scene, settings=plain)
                wall = time.perf_counter() - t0
                raw = _replay_raw(scene, r)
                t0 = time.perf_counter()
                run_trial(None, None, grasp.pose, task, seed, scene=scene)
                rows[task].append((wall, raw, r.sim_steps, r.task_success, time.perf_counter() - t0))
    out = {}
    for task, rs in rows.items():
        out[task] = {
            "trials_per_s": 1.0 / statistics.median(w for w, *_ in rs),
            "steps_per_s": statistics.median(n / w for w, _, n, _, _ in rs),
            "raw_steps_per_s": statistics.median(n / r for _, r, n, _, _ in rs),
            "ratio": statistics.median(w / r for w, r, _, _, _ in rs),
            "steps_per_trial": statistics.median(n for _, _, n, _, _ in rs),
            "success": sum(ok for _, _, _, ok, _ in rs) / len(rs),
            "trials_per_s_disturbance": 1.0 / statistics.median(d for *_, d in rs),
            "trials": len(rs),
        }
    return out


# ---------------------------------------------------------------- slip and contact settings
def bench_slip(seeds: int) -> dict:
    """Slip (mm, deg) during the 2 s hold + shake of firm grasps of 100 g objects, per contact setting."""
    variants = {
        "chosen (elliptic, impratio 10, noslip 4)": CONTACT,
        "chosen without noslip": replace(CONTACT, noslip_iterations=0),
        "elliptic, impratio 1, no noslip": replace(CONTACT, impratio=1.0, noslip_iterations=0),
        "pyramidal, impratio 1, no noslip": replace(
            CONTACT, cone="pyramidal", impratio=1.0, noslip_iterations=0
        ),
        "chosen without pad torsional friction": replace(CONTACT, pad_condim=3),
    }
    hammer = next(g for g in REAL_GRASPS if g.name == "hammer_handle")
    cases = {
        "box_100g": (SCRIPTED[0], {}),
        "mug_handle_100g": (REAL_GRASPS[0], {"mass": 0.1}),
        "hammer_handle_100g": (hammer, {"mass": 0.1}),
    }
    out = {}
    for label, settings in variants.items():
        row = {}
        for case, (grasp, kw) in cases.items():
            scene = scene_for(grasp.obj, settings=settings, **kw)
            results, walls = [], []
            for seed in range(seeds):
                t0 = time.perf_counter()
                results.append(run_trial(None, None, grasp.pose, "lift", seed, scene=scene))
                walls.append(time.perf_counter() - t0)
            row[case] = {
                "slip_mm_median": statistics.median(r.slip_mm for r in results),
                "slip_mm_max": max(r.slip_mm for r in results),
                "slip_deg_max": max(r.slip_deg for r in results),
                "lift_success": sum(r.task_success for r in results) / seeds,
                "steps_per_s": sum(r.sim_steps for r in results) / sum(walls),
            }
        out[label] = row
    return out


# ---------------------------------------------------------------- scripted and real grasps
def bench_grasps(grasps, seeds: int) -> list[dict]:
    """Run every grasp for every task and seed; compare with the expected outcome."""
    rows, scenes = [], {}
    for g in grasps:
        if (g.obj, g.hand) not in scenes:
            scenes[g.obj, g.hand] = scene_for(g.obj, g.hand)
        scene = scenes[g.obj, g.hand]
        for task in TASKS:
            res = [run_trial(None, None, g.pose, task, seed, scene=scene) for seed in range(seeds)]
            rows.append(
                {
                    "grasp": g.name,
                    "object": g.obj,
                    "hand": g.hand,
                    "hulls": scene.n_hulls,
                    "mass_kg": round(scene.object_mass, 4),
                    "task": task,
                    "seeds": seeds,
                    "lifted": sum(r.lifted for r in res),
                    "task_success": sum(r.task_success for r in res),
                    "expected": g.expect[task],
                    "as_expected": g.expect[task] is None
                    or all(r.task_success == g.expect[task] for r in res),
                    "slip_mm_max": max(r.slip_mm for r in res),
                    "errors": sum(r.error is not None for r in res),
                }
            )
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON document")
    ap.add_argument("--trials", type=int, default=10, help="trials per task and round (speed)")
    ap.add_argument("--rounds", type=int, default=3, help="rounds (speed); medians are reported")
    ap.add_argument("--seeds", type=int, default=5, help="seeds per grasp and task")
    ap.add_argument("--skip-grasps", action="store_true", help="speed and slip only")
    args = ap.parse_args(argv)
    if not OBJECT_SIM.is_dir():
        print(f"needs the real meshes in {OBJECT_SIM}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    mug = scene_for("mug")
    build_s = time.perf_counter() - t0
    report = {
        "hand": "robotiq_2f85",
        "object": "mug (object_sim, CoACD)",
        "hulls": mug.n_hulls,
        "scene_build_s_incl_decompose": build_s,
        "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
    }
    print(f"speed: mug handle grasp, {mug.n_hulls} hulls ...", file=sys.stderr)
    report["speed"] = bench_speed(mug, REAL_GRASPS[0], args.trials, args.rounds)
    print("slip ...", file=sys.stderr)
    report["slip"] = bench_slip(args.seeds)
    if not args.skip_grasps:
        print("grasps ...", file=sys.stderr)
        report["grasps"] = bench_grasps(SCRIPTED + REAL_GRASPS + ALLEGRO_GRASPS, args.seeds)
    if args.json:
        print(json.dumps(report, indent=1))
    else:
        _print(report)
    return 0


def _print(r: dict) -> None:
    build = r["scene_build_s_incl_decompose"]
    print(f"2F-85 on {r['object']}: {r['hulls']} hulls; scene built in {build:.2f} s")
    print("trials without the disturbance test, and (last column) with it")
    head = ("task", "trials/s", "steps/s", "raw st/s", "ratio", "steps", "success", "+disturb")
    print(f"{head[0]:6} " + " ".join(f"{h:>9}" for h in head[1:]))
    for task, v in r["speed"].items():
        print(
            f"{task:6} {v['trials_per_s']:9.1f} {v['steps_per_s']:9.0f} {v['raw_steps_per_s']:9.0f} "
            f"{v['ratio']:9.3f} {v['steps_per_trial']:9.0f} {v['success']:9.2f} "
            f"{v['trials_per_s_disturbance']:9.1f}"
        )
    print("\nslip during the 2 s hold + shake (lift task), 100 g objects: median/max mm, max deg")
    for label, row in r["slip"].items():
        print(f"  {label}")
        for case, v in row.items():
            print(
                f"    {case:20} {v['slip_mm_median']:7.3f} /{v['slip_mm_max']:7.3f} mm "
                f"{v['slip_deg_max']:6.2f} deg  lift ok {v['lift_success']:4.0%}  "
                f"{v['steps_per_s']:6.0f} steps/s"
            )
    if "grasps" in r:
        print("\ngrasps (task_success / seeds, expected):")
        for g in r["grasps"]:
            flag = "-- " if g["expected"] is None else "ok " if g["as_expected"] else "BAD"
            print(
                f"  {flag} {g['grasp']:20} {g['task']:6} lifted {g['lifted']}/{g['seeds']} "
                f"success {g['task_success']}/{g['seeds']} expected {g['expected']!s:5} "
                f"slip<= {g['slip_mm_max']:.2f} mm  hulls {g['hulls']}  {1e3 * g['mass_kg']:.0f} g"
            )


if __name__ == "__main__":
    sys.exit(run_script(main))
