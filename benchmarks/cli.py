"""geongrasp: part-based grasp planning, proven in MuJoCo.

Every subcommand takes ``--json`` (one JSON document on stdout); those that draw random numbers take
``--seed`` (default 0). Progress goes to stderr. Exit 0 on success, 2 on bad input with a one-line
message (never a traceback), 1 on an internal error (one line; ``GEONGRASP_DEBUG=1`` shows the traceback).

Output paths follow one rule: a file's missing parent folders are made; a path whose parent is a file,
or a file path that is a folder (or the reverse), is refused before any work (exit 2).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from planner.errors import GeonGraspError, InputError
from planner.learning.demonstrations import TASKS
from sim.assets import ASSETS

__all__ = ["main", "build_parser", "DEFAULT_KB"]

#: Knowledge base shipped with the package, learned from the default protocol's demonstrations.
DEFAULT_KB = ASSETS / "kb" / "default.json"


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors that exit 2 (argparse's own prints the whole usage)."""

    def error(self, message: str):  # noqa: D401 - argparse API
        raise _UsageError(f"{self.prog}: {message}")


class _UsageError(Exception):
    pass


def _to_jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _to_jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    if isinstance(obj, Path):
        return str(obj)
    return obj


def emit(doc: dict, as_json: bool, text: str | None = None) -> None:
    """Print a result: the JSON document with ``--json``, else the human summary ``text``."""
    if as_json:
        print(json.dumps(_to_jsonable(doc), indent=None, separators=(",", ":")))
    else:
        print(text if text is not None else json.dumps(_to_jsonable(doc), indent=2))


def progress(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def output_file(path: Path, what: str) -> Path:
    """Check an output file path before the work: make its missing parent folders; refuse (InputError)
    a path that is a folder or lies under a file."""
    path = Path(path)
    if path.is_dir():
        raise InputError(f"{what} {path} is a folder; give a file path")
    _make_parents(path, what)
    return path


def output_dir(path: Path, what: str) -> Path:
    """Check an output folder before the work: make it (and its parents); refuse a path that is a file."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise InputError(f"{what} {path} is a file; give a folder")
    _make_parents(path / "x", what)
    return path


def _make_parents(path: Path, what: str) -> None:
    for parent in reversed(path.parents):
        if parent.exists() and not parent.is_dir():
            raise InputError(f"{what} {path}: {parent} is a file, not a folder")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"{what} {path}: cannot make its folder ({exc.strerror})") from None
    if not os.access(path.parent, os.W_OK):
        raise InputError(f"{what} {path}: its folder is not writable")


# --------------------------------------------------------------------------------------- sources


def _add_source_args(p: argparse.ArgumentParser, *, required: bool = True) -> None:
    src = p.add_mutually_exclusive_group(required=required)
    src.add_argument("--mesh", type=Path, help="mesh file (OBJ/STL/PLY/GLB, metres)")
    src.add_argument("--points", type=Path, help="point cloud (.npy, .npz 'points', .xyz/.txt/.csv, .ply)")
    src.add_argument(
        "--object", help="built-in object: a daily category, e.g. mug, or a variant, e.g. mug_v3 (or mug/3)"
    )
    src.add_argument(
        "--depth", type=Path, action="append",
        help="depth image: 16-bit PNG (depth_scale units, mm by default) or .npy (metres); with --camera. "
        "Repeat both for several views whose camera files have poses in one frame",
    )  # fmt: skip
    p.add_argument(
        "--camera", type=Path, action="append", help="camera JSON of a --depth image (K, size, pose)"
    )
    p.add_argument(
        "--box", default=None,
        help="with --depth: keep the points in this box 'x0 y0 z0 x1 y1 z1' (m, the camera pose's frame) "
        "instead of the largest cluster above the table",
    )  # fmt: skip
    p.add_argument("--sensor", default="laser", help="sensor for --mesh/--object: laser, inhand or depth")
    p.add_argument(
        "--n-points", type=int, default=5000, help="points to sample with the sensor (default 5000)"
    )
    p.add_argument(
        "--views", type=int, default=None,
        help="depth cameras on an orbit for --sensor depth, the first at an azimuth drawn from --seed "
        "(default 1)",
    )  # fmt: skip


def parse_object_name(name: str):
    """The built-in object named ``mug``, ``mug_v3`` or ``mug/3``."""
    from sim.objects import make_object
    from sim.objects import parse_object_name as parse

    return make_object(*parse(name))


def load_source(args) -> tuple[object | None, np.ndarray | None]:
    """Resolve --mesh / --object / --points to (mesh-like source or None, points or None); None, None
    for --depth (see :func:`source_cloud`)."""
    if getattr(args, "depth", None) is not None:
        return None, None
    if args.points is not None:
        from planner.perception.points import read_points

        return None, read_points(args.points)
    if args.object is not None:
        return parse_object_name(args.object), None
    from sim.meshes import load_mesh

    return load_mesh(args.mesh), None


def sensor_names() -> tuple[str, ...]:
    """The simulated sensors: ``sim.sensors.SENSORS`` and the depth camera."""
    from sim.sensors import SENSORS

    return (*SENSORS, "depth")


def depth_views(seed: int) -> tuple[float, np.random.Generator]:
    """The first orbit camera's azimuth (degrees) drawn from ``seed``, and the generator of the noise."""
    rng = np.random.default_rng(seed)
    return float(rng.uniform(0.0, 360.0)), rng


def check_views(views, sensor: str) -> int:
    """``views`` (None: 1) as an int; InputError below 1, or other than 1 for a sensor without views."""
    if views is None:
        return 1
    if isinstance(views, bool) or not isinstance(views, (int, np.integer)) or views < 1:
        raise InputError(f"--views must be an integer >= 1 (depth cameras on the orbit); got {views!r}")
    if sensor != "depth" and views != 1:
        raise InputError(f"--views is the number of depth cameras: it needs --sensor depth (got {sensor})")
    return int(views)


def sense_cloud(source, sensor: str, n_points: int, seed: int, views: int = 1):
    """A ``sim.sensors.PointCloud`` of ``source`` (a DailyObject or a trimesh) seen by the named sensor
    (``views`` depth cameras on the orbit, the first at an azimuth drawn from ``seed``); its
    ``origins`` are the camera centres (None for the other sensors)."""
    if n_points < 1:
        raise InputError(f"--n-points must be positive; got {n_points}")
    names = sensor_names()
    if sensor not in names:
        raise InputError(f"unknown sensor {sensor!r}; choose from {', '.join(sorted(names))}")
    views = check_views(views, sensor)
    if sensor == "depth":
        from sim.camera import depth_camera

        azimuth, rng = depth_views(seed)
        return depth_camera(source, views=views, azimuth=azimuth, rng=rng)
    from sim.sensors import SENSORS

    return SENSORS[sensor](source, n_points, rng=seed)


def sense(source, sensor: str, n_points: int, seed: int, views: int = 1) -> np.ndarray:
    """The (N, 3) points of :func:`sense_cloud`."""
    return sense_cloud(source, sensor, n_points, seed, views).points


@dataclass(frozen=True, eq=False)
class Cloud:
    """What a command perceives: points (N, 3) m; origins (N, 3) the sensor centre of each point, or
    None; depth: the ``planner.perception.depth.DepthCloud`` of a --depth source (its frame and
    table), else None."""

    points: np.ndarray
    origins: np.ndarray | None = None
    depth: object = None
    table_z: float | None = None

    @property
    def support_z(self) -> float | None:
        """The table's height: a depth image's plane, or the simulated camera's table."""
        return self.table_z if self.depth is None else self.depth.support_z


def _parse_box(text: str) -> np.ndarray:
    try:
        values = np.array([float(f) for f in text.replace(",", " ").split()])
    except ValueError:
        values = np.zeros(0)
    if values.shape != (6,) or not np.isfinite(values).all():
        raise InputError(f"--box must be 6 numbers 'x0 y0 z0 x1 y1 z1' (metres); got {text!r}")
    return values.reshape(2, 3)


def source_cloud(args) -> tuple[object | None, Cloud]:
    """The source (a mesh-like object, or None for --points / --depth) and the cloud to perceive."""
    depth, cameras = getattr(args, "depth", None), getattr(args, "camera", None)
    if depth is None and (cameras or getattr(args, "box", None) is not None):
        raise InputError("--camera and --box go with --depth FILE (a depth image)")
    if depth is not None:
        if args.views is not None:
            raise InputError("--views is for the simulated depth camera (--sensor depth), not --depth images")
        if not cameras:
            raise InputError(
                "--depth needs --camera FILE: the camera's intrinsics (JSON with width, height and K); "
                "see the README's 'Depth images'"
            )
        from planner.perception.depth import load_depth_cloud

        box = None if args.box is None else _parse_box(args.box)
        dc = load_depth_cloud(depth, cameras, rng=args.seed, box=box)
        return None, Cloud(dc.points, dc.origins, dc)
    source, points = load_source(args)
    if points is not None:
        if args.views is not None:
            raise InputError(
                "--views is for the simulated depth camera (--sensor depth with --mesh/--object)"
            )
        return None, Cloud(points)
    cloud = sense_cloud(source, args.sensor, args.n_points, args.seed, args.views)
    return source, Cloud(cloud.points, cloud.origins, table_z=cloud.support_z)


def source_points(args) -> np.ndarray:
    return source_cloud(args)[1].points


def _superquadric_doc(sq, transform: np.ndarray) -> dict:
    from dataclasses import replace

    return replace(
        sq,
        rotation=transform[:3, :3] @ sq.rotation,
        translation=transform[:3, :3] @ sq.translation + transform[:3, 3],
    ).to_dict()


def _frame_doc(cloud: Cloud) -> dict | None:
    """What a --depth source did: readings, table, object, and the frame of the results."""
    dc = cloud.depth
    if dc is None:
        return None
    return {
        "readings": dc.readings, "table_points": dc.table_points, "object_points": len(dc.points),
        "levelled": dc.levelled, "transform": dc.transform.tolist(),
        "plane": {"normal": dc.plane.normal.tolist(), "offset": dc.plane.offset},
    }  # fmt: skip


def _depth_text(cloud: Cloud) -> list[str]:
    dc = cloud.depth
    if dc is None:
        return []
    where = (
        "the table is not level in the input frame: perceived levelled, results mapped back to it"
        if dc.levelled
        else "results in the camera pose's frame"
    )
    return [
        f"depth: {dc.readings} readings, {dc.table_points} on the table removed, {len(dc.points)} object "
        f"points; {where}"
    ]


# --------------------------------------------------------------------------------------- commands


def cmd_perceive(args) -> tuple[dict, str]:
    from planner.perception.perceive import perceive

    if args.png is not None:
        output_file(args.png, "--png")
    _, cloud = source_cloud(args)
    model = perceive(
        cloud.points,
        rng=args.seed,
        segmentation=args.segmentation,
        origins=cloud.origins,
        support_z=cloud.support_z,
    )
    doc = model.to_dict()
    if args.png is not None:
        from benchmarks.figures import draw_model, save_drawing

        title = f"{model.k} part(s): " + ", ".join(p.primitive for p in model.parts)
        progress(f"wrote {save_drawing(args.png, draw_model, model, title)}")
    if cloud.depth is not None:
        doc["depth"] = _frame_doc(cloud)
        for entry, part in zip(doc["parts"], model.parts, strict=True):
            entry["superquadric"] = _superquadric_doc(part.superquadric, cloud.depth.transform)
    lines = _depth_text(cloud)
    lines.append(f"{model.k} part(s), segmentation {model.segmentation}, {model.timings_ms['total']:.0f} ms")
    for part in model.parts:
        sq = part.superquadric
        lines.append(
            f"  part {part.index}: {part.primitive:<16} {len(part.points):5d} pts  "
            f"semi-axes {np.round(1000 * np.asarray(sq.scale), 1).tolist()} mm  "
            f"eps {np.round(np.asarray(sq.shape), 2).tolist()}  fit {1000 * part.fit_error:.2f} mm"
        )
    return doc, "\n".join(lines)


def _add_perceive(sub) -> None:
    p = sub.add_parser("perceive", help="segment an object into parts and fit a superquadric to each")
    _add_source_args(p)
    p.add_argument(
        "--segmentation", default=None, help="segmentation mode (default: the best; 'gmm': the paper's)"
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--png", type=Path, default=None, help="draw the parts' points and superquadrics to this PNG"
    )
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_perceive)


def parse_pose(text: str) -> np.ndarray:
    """``"x y z qw qx qy qz"`` (spaces or commas) -> (7,) float; InputError otherwise."""
    fields = text.replace(",", " ").split()
    try:
        values = np.array([float(f) for f in fields])
    except ValueError:
        raise InputError(f"--grasp must be 7 numbers 'x y z qw qx qy qz'; got {text!r}") from None
    if values.shape != (7,):
        raise InputError(f"--grasp must be 7 numbers 'x y z qw qx qy qz'; got {len(fields)}")
    if not np.all(np.isfinite(values)):
        raise InputError(f"--grasp must be 7 finite numbers 'x y z qw qx qy qz'; got {text!r}")
    from sim.executor import validate_pose

    return validate_pose(values)


def _rest_note(source) -> str | None:
    """A note when a mesh would not rest on the table as modelled (the simulation drops it in its file
    pose, and it tips over before the hand arrives, away from where it was seen), else None. The
    built-in objects are made at rest."""
    import trimesh

    from sim.objects import rest_rotation

    if not isinstance(source, trimesh.Trimesh):
        return None
    rot = rest_rotation([source], standing=True)
    if rot is None:
        return None
    tilt = float(np.degrees(np.arccos(np.clip((np.trace(rot) - 1.0) / 2.0, -1.0, 1.0))))
    return (
        f"note: this mesh does not rest on a table as modelled (its nearest resting pose is {tilt:.0f} deg "
        "away): in the simulation it tips over before the grasp; give it in a resting pose"
    )


def cmd_trial(args) -> tuple[dict, str]:
    from sim.executor import run_trial, validate_opening
    from sim.hands import load_hand
    from sim.scene import build_scene

    pose = parse_pose(args.grasp)
    validate_opening(args.opening)
    if args.task not in TASKS:
        raise InputError(f"unknown task {args.task!r}; accepted: {', '.join(TASKS)}")
    if args.png is not None:
        output_file(args.png, "--png")
    hand = load_hand(args.hand)
    source, points = load_source(args)
    if source is None:
        raise InputError("a trial needs an object: give --mesh PATH or --object NAME")
    note = _rest_note(source)
    if note:
        progress(note)
    progress(f"building the scene ({hand.name})")
    scene = build_scene(source, hand)
    if args.png is not None:
        from sim.render import render_trial

        result, path = render_trial(
            None, None, pose, args.task, args.png, seed=args.seed, scene=scene, opening=args.opening
        )
        progress(f"wrote {path}")
    else:
        result = run_trial(None, None, pose, args.task, args.seed, scene=scene, opening=args.opening)
    doc = result.to_dict()
    if note:
        doc["warnings"] = [note]
    text = (
        f"{args.task} with {hand.name}: lifted={result.lifted} task_success={result.task_success} "
        f"slip={result.slip_mm:.2f} mm penetration={result.penetration_mm:.2f} mm "
        f"{result.sim_steps} steps {result.wall_ms:.0f} ms"
        + (f" error={result.error}" if result.error else "")
    )
    return doc, text


def _add_trial(sub) -> None:
    p = sub.add_parser("trial", help="execute one given grasp in MuJoCo and judge it")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--mesh", type=Path, help="object mesh (OBJ/STL/PLY/GLB, metres)")
    src.add_argument("--object", help="built-in object, e.g. mug or mug_v3 (or mug/3)")
    p.set_defaults(points=None)
    p.add_argument(
        "--hand", default="robotiq_2f85", help="Menagerie hand: robotiq_2f85, umi_gripper or wonik_allegro"
    )
    p.add_argument(
        "--grasp",
        required=True,
        help="grasp frame in the object frame: 'x y z qw qx qy qz' (+z approach, +x closing)",
    )
    p.add_argument("--task", required=True, help="place, lift or pour")
    p.add_argument("--png", type=Path, default=None, help="write start / grasp / end frames to this PNG")
    p.add_argument(
        "--opening", type=float, default=None,
        help="approach with the pads this far apart, m (a plan's grasp 'opening'); default fully open",
    )  # fmt: skip
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_trial)


def cmd_demos(args) -> tuple[dict, str]:
    from benchmarks.learning_pipeline import generate_demos

    if args.variants is not None and args.variants < 1:
        raise InputError(
            f"--variants must be >= 1 (shape variants 0..N-1 of each category); got {args.variants}"
        )
    output_file(args.out, "--out")
    variants = range(args.variants) if args.variants is not None else (0,)
    n = generate_demos(
        args.protocol, args.objects, args.subjects, args.trials, args.seed, args.out, variants=variants
    )
    return {"demonstrations": n, "out": str(args.out)}, f"wrote {n} demonstrations to {args.out}"


def _add_demos(sub) -> None:
    p = sub.add_parser("demos", help="generate human-like grasp demonstrations under a protocol")
    p.add_argument(
        "--protocol", type=Path, default=None, help="protocol JSON (default: assets/protocols/default.json)"
    )
    p.add_argument(
        "--objects", default="daily", help="'daily' or objects: mug,pan or a variant mug_v2 (or mug/2)"
    )
    p.add_argument(
        "--variants", type=int, default=None, help="shape variants 0..N-1 of each category (default 1)"
    )
    p.add_argument("--subjects", type=int, default=None, help="subjects (default: the protocol's)")
    p.add_argument(
        "--trials", type=int, default=None, help="trials per subject, task and object (default: protocol's)"
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, required=True, help="demonstrations file to write (JSON Lines)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_demos)


def cmd_learn(args) -> tuple[dict, str]:
    from benchmarks.learning_pipeline import learn
    from planner.learning.demonstrations import GRASP_TYPES

    output_file(args.out, "--out")
    kb, models = learn(
        args.demos,
        args.out,
        seed=args.seed,
        sensor=args.sensor,
        progress=progress,
        thresholds=args.thresholds,
    )
    per_type = sum(o.counts.sum(axis=(0, 1)) for o in kb.objects)  # (type,) over tasks and parts
    grasp_types = {t: int(n) for t, n in zip(GRASP_TYPES, per_type, strict=True)}
    doc = {
        "out": str(args.out),
        "objects": [
            {"object": key, "k": m.k, "primitives": [p.primitive for p in m.parts]}
            for key, m in models.items()
        ],
        "grasp_types": grasp_types,
    }
    counted = ", ".join(f"{t} {n}" for t, n in grasp_types.items())
    return doc, f"learned {len(models)} object(s) into {args.out}; grasps counted by type: {counted}"


def _add_learn(sub) -> None:
    p = sub.add_parser("learn", help="learn a knowledge base from demonstrations")
    p.add_argument(
        "demos",
        type=Path,
        help="demonstrations (JSON Lines, geongrasp.demo/1; or the rig's CSV export, .csv)",
    )
    p.add_argument("--out", type=Path, required=True, help="knowledge base JSON to write")
    p.add_argument(
        "--sensor", default="laser", choices=["laser", "inhand"], help="how the learner sees objects"
    )
    p.add_argument(
        "--thresholds", type=Path, default=None,
        help="knowledge base whose grasp-type thresholds classify the demonstrations (default: learned "
        "from the demonstrations' grasp-type labels; where none has one, the shipped knowledge base's)",
    )  # fmt: skip
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_learn)


def _pose_text(pose) -> str:
    return " ".join(f"{v:.4f}" for v in pose)


def _plan_text(doc: dict, args, hand_name: str) -> str:
    post = {e["part"]: e for e in doc["posterior"]}
    m = doc["map_part"]
    lines = [f"task {doc['task']}: MAP part {m} ({post[m]['primitive']}, P = {post[m]['probability']:.3f})"]
    for e in doc["posterior"]:
        if e["part"] != m:
            lines.append(f"  part {e['part']}: {e['primitive']:<16} P = {e['probability']:.3f}")
    if not doc["grasps"]:
        lines.append(f"no grasp for {hand_name}: {doc['reason']}")
        return "\n".join(lines)
    part = doc["grasped_part"]
    if part != m:
        lines.append(f"no grasp fits part {m}; grasps on part {part} ({post[part]['primitive']}) instead")
    lines.append(
        f"{len(doc['grasps'])} grasp(s) for {hand_name} on part {part}, best first "
        "(pose: x y z qw qx qy qz in the input's frame; +z approach, +x closing):"
    )
    for a in doc.get("attempts", []):
        if a.get("note") and a["part"] == part:
            lines.append(f"  contacts not on the part's superquadric: {a['note']}")
    trials = doc.get("validation") or []
    for i, g in enumerate(doc["grasps"]):
        opening = f" (open {1e3 * g['opening']:.1f})" if g.get("opening") else ""
        line = (
            f"  #{i + 1} {g['grasp_type']:<6} score {g['score']:.4f}  eps {g['epsilon']:.4f}  "
            f"width {1e3 * g['width']:.1f} mm{opening}  pose {_pose_text(g['pose'])}"
        )
        if i < len(trials):
            t = trials[i]
            line += f"\n      sim: lifted={t['lifted']} task_success={t['task_success']}" + (
                f" error={t['error']}" if t.get("error") else ""
            )
        lines.append(line)
    source = (
        f"--mesh {args.mesh}"
        if args.mesh is not None
        else (f"--object {args.object}" if args.object is not None else "--mesh YOUR_MESH")
    )
    best = doc["grasps"][0]
    lines.append(
        f'next: geongrasp trial {source} --hand {hand_name} --grasp "{_pose_text(best["pose"])}" '
        + (f"--opening {best['opening']:.6f} " if best.get("opening") else "")
        + f"--task {doc['task']} --png trial.png"
    )
    return "\n".join(lines)


def cmd_plan(args) -> tuple[dict, str]:
    from planner.grasping.plan import plan
    from planner.learning.demonstrations import TASKS
    from planner.perception.perceive import perceive
    from sim.hands import load_hand

    if args.task not in TASKS:
        raise InputError(f"unknown task {args.task!r}; accepted: {', '.join(TASKS)}")
    if args.top < 1:
        raise InputError(f"--top must be >= 1; got {args.top}")
    if args.validate and (args.points is not None or args.depth is not None):
        raise InputError(
            "--validate executes the grasps in MuJoCo and needs the object: give --mesh or --object"
        )
    kb = args.kb if args.kb is not None else DEFAULT_KB
    if not Path(kb).is_file():
        raise InputError(
            f"no knowledge base at {kb}; make one with 'geongrasp learn DEMOS --out KB' and pass --kb"
        )
    if args.png is not None:
        output_file(args.png, "--png")
    hand = load_hand(args.hand)
    spec = hand.gripper_spec()
    source, cloud = source_cloud(args)
    # perceived as ``geongrasp perceive`` does, so that the same cloud and seed show the same parts
    model = perceive(cloud.points, rng=args.seed, origins=cloud.origins, support_z=cloud.support_z)
    result = plan(
        cloud.points, args.task, kb, spec, rng=args.seed, top_k=args.top, origins=cloud.origins,
        support_z=cloud.support_z, model=model,
    )  # fmt: skip
    doc = result.to_dict()
    timings = doc["timings_ms"]
    timings["perception"] = round(float(model.timings_ms["total"]), 3)
    timings["total"] = round(timings["total"] + timings["perception"], 3)
    doc["hand"] = hand.name
    if args.png is not None:
        from benchmarks.figures import draw_plan, save_drawing

        head = f"{args.task}: MAP part {result.map_part}" + (
            f", best grasp {result.grasps[0].grasp_type}" if result.grasps else ", no grasp"
        )
        progress(f"wrote {save_drawing(args.png, draw_plan, result, result.model.points, spec, head)}")
    if cloud.depth is not None:
        doc["depth"] = _frame_doc(cloud)
        _grasps_to_input(doc, cloud.depth.transform)
    if args.validate:
        from sim.executor import run_trial
        from sim.scene import build_scene

        doc["validation"] = []
        note = _rest_note(source)
        if note:
            progress(note)
            doc["warnings"] = [note]
        if result.grasps:
            progress(f"building the scene ({hand.name})")
            scene = build_scene(source, hand)
            for i, g in enumerate(result.grasps):
                trial = run_trial(None, None, g.pose, args.task, args.seed, scene=scene, opening=g.opening)
                doc["validation"].append(trial.to_dict())
                progress(f"  grasp #{i + 1}: lifted={trial.lifted} task_success={trial.task_success}")
    return doc, "\n".join([*_depth_text(cloud), _plan_text(doc, args, hand.name)])


def _grasps_to_input(doc: dict, transform: np.ndarray) -> None:
    """Map a plan document's grasps (pose, contacts, normals) from the perception frame to the input's."""
    from planner.perception.depth_images import transform_points, transform_poses

    if np.allclose(transform, np.eye(4)):
        return
    for g in doc["grasps"]:
        g["pose"] = np.round(transform_poses(np.asarray(g["pose"]), transform), 6).tolist()
        g["contacts"] = np.round(transform_points(np.asarray(g["contacts"]), transform), 6).tolist()
        g["normals"] = np.round(np.asarray(g["normals"]) @ transform[:3, :3].T, 6).tolist()


def _add_plan(sub) -> None:
    p = sub.add_parser(
        "plan", help="grasps on the part to grasp for a task (Bayes over a knowledge base), ranked"
    )
    _add_source_args(p)
    p.add_argument("--task", required=True, help="place, lift or pour")
    p.add_argument("--kb", type=Path, default=None, help="knowledge base JSON (default: the shipped one)")
    p.add_argument(
        "--hand", default="robotiq_2f85",
        help="two-finger Menagerie hand: robotiq_2f85 (default) or umi_gripper",
    )  # fmt: skip
    p.add_argument("--top", type=int, default=5, help="grasps to report (default 5)")
    p.add_argument(
        "--validate",
        action="store_true",
        help="execute each reported grasp in MuJoCo (needs --mesh or --object)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--png", type=Path, default=None,
        help="draw the parts (the MAP part darker), the best grasp's contacts and the pads to this PNG",
    )  # fmt: skip
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_plan)


def cmd_camera(args) -> tuple[dict, str]:
    from sim.camera import KINECT_NOISE, write_depth_images

    views = check_views(args.views, "depth")
    output_dir(args.out, "--out")
    source, _ = load_source(args)
    azimuth, rng = depth_views(args.seed)
    noise = None if args.exact else KINECT_NOISE
    files = write_depth_images(
        args.out, source, views=views, width=args.width, height=args.height, azimuth=azimuth, noise=noise,
        rng=rng,
    )  # fmt: skip
    doc = {"views": [{"depth": str(d), "camera": str(c)} for d, c in files], "out": str(args.out)}
    lines = [f"wrote {d} and {c}" for d, c in files]
    flags = " ".join(f"--depth {d} --camera {c}" for d, c in files)
    lines.append(f"next: geongrasp perceive {flags}")
    return doc, "\n".join(lines)


def _add_camera(sub) -> None:
    p = sub.add_parser(
        "camera",
        help="write what a simulated depth camera sees of an object on a table: 16-bit PNG (mm), camera JSON",
    )
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--mesh", type=Path, help="object mesh (OBJ/STL/PLY/GLB, metres)")
    src.add_argument("--object", help="built-in object, e.g. mug or mug_v3 (or mug/3)")
    p.set_defaults(points=None)
    p.add_argument("--out", type=Path, required=True, help="folder for depth_V.png and camera_V.json")
    p.add_argument(
        "--views", type=int, default=None,
        help="cameras on an orbit, the first at an azimuth drawn from --seed (default 1)",
    )  # fmt: skip
    p.add_argument("--width", type=int, default=320, help="image width, pixels")
    p.add_argument("--height", type=int, default=240, help="image height, pixels")
    p.add_argument("--exact", action="store_true", help="no sensor noise (Kinect v1 axial noise by default)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_camera)


def cmd_demo(args) -> tuple[dict, str]:
    from benchmarks.demo import run_demo

    output_dir(args.out, "--out")
    res = run_demo(args.out, seed=args.seed, hand=args.hand, progress=progress)

    def yn(v) -> str:
        return "-" if v is None else ("yes" if v else "no")

    lines = [
        f"{'object':<16} {'task':<6} {'part':<8} {'want':<8} {'lifted':<7} {'task ok':<8} on task's part"
    ]
    for r in res["rows"]:
        lines.append(
            f"{r['object']:<16} {r['task']:<6} {r['map_semantic'] or '-':<8} {r['preferred']:<8} "
            f"{yn(r['lifted']):<7} {yn(r['task_success']):<8} {yn(r['on_task_part'])}"
        )
    lines.append(
        f"part picked right {res['region_accuracy']:.2f} "
        f"(held-out categories {res['held_out_accuracy']:.2f}); "
        f"lifted {res['lift_success']:.2f}, task success {res['task_success']:.2f}, task-correct "
        f"{res['task_correct']:.2f} over {len(res['rows'])} object x task "
        f"({res['hand']}); {res['wall_s']:.0f} s"
    )
    lines.append(f"report {res['report']}; pictures: {', '.join(res['pictures']) or 'none'}")
    return res, "\n".join(lines)


def _add_demo(sub) -> None:
    p = sub.add_parser("demo", help="the main job on the built-in objects: demonstrate, learn, plan, report")
    p.add_argument(
        "--out",
        type=Path,
        default=Path("out/demo"),
        help="folder for demos, knowledge base, report, pictures",
    )
    p.add_argument(
        "--hand", default="robotiq_2f85",
        help="two-finger Menagerie hand: robotiq_2f85 (default) or umi_gripper",
    )  # fmt: skip
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_demo)


def _names(text: str) -> tuple[str, ...]:
    return tuple(n.strip() for n in text.split(",") if n.strip())


def cmd_bench(args) -> tuple[dict, str]:
    from benchmarks.bench import BenchSettings, run_bench

    settings = BenchSettings(
        objects=_names(args.objects), tasks=_names(args.tasks), hands=_names(args.hands),
        planners=_names(args.planners), trials=args.trials, seed=args.seed, sensor=args.sensor,
        n_points=args.n_points, kb=None if args.kb is None else str(args.kb), timeout_s=args.timeout,
        only=_names(args.only or ""), views=1 if args.views is None else args.views,
    )  # fmt: skip
    doc = run_bench(
        settings, args.out, workers=args.workers, backend=args.backend, resume=args.resume,
        progress=not args.json, pictures=not args.no_pictures,
    )  # fmt: skip
    lines = [
        f"{'planner':<15} {'task':<6} {'hand':<13} {'n':>4}  {'lift':<18} {'task success':<18} task-correct"
    ]
    for e in doc["overall"]:

        def r(name, e=e):
            return (
                "-"
                if e.get(name) is None
                else f"{e[name]:.2f} [{e[name + '_ci'][0]:.2f}, {e[name + '_ci'][1]:.2f}]"
            )

        lines.append(
            f"{e['planner']:<15} {e['task']:<6} {e['hand']:<13} {e['trials']:>4}  {r('lift_success'):<18} "
            f"{r('task_success'):<18} {r('task_correct')}"
        )
    if doc["errors"]:
        lines.append(f"{len(doc['errors'])} trial(s) with errors (see summary.md)")
    lines.append(f"results: {args.out}/trials.jsonl, {args.out}/summary.md")
    if args.min_task_correct is not None:
        floor_rows = [
            e for e in doc["planners"] if e["planner"] == "geongrasp" and e["task_correct"] is not None
        ]
        if not floor_rows:
            raise InputError(
                "--min-task-correct needs geongrasp trials on objects whose parts are known (daily)"
            )
        worst = min(e["task_correct"] for e in floor_rows)
        doc["floor"] = {
            "min_task_correct": args.min_task_correct,
            "task_correct": worst,
            "passed": worst >= args.min_task_correct,
        }
        lines.append(
            f"floor: geongrasp task-correct {worst:.3f} {'>=' if doc['floor']['passed'] else '<'} "
            f"{args.min_task_correct}"
        )
    return doc, "\n".join(lines)


def _add_bench(sub) -> None:
    p = sub.add_parser(
        "bench", help="compare planners over object sets, tasks and hands in MuJoCo",
    )  # fmt: skip
    p.add_argument("--objects", default="daily", help="comma-separated sets: daily, rings or mesh folders")
    p.add_argument(
        "--only",
        default=None,
        help="comma-separated object names to keep from the sets (a built-in category keeps its variants)",
    )
    p.add_argument("--tasks", default="lift,pour,place", help="comma-separated tasks")
    p.add_argument("--hands", default="robotiq_2f85", help="comma-separated Menagerie hands")
    p.add_argument("--planners", default="geongrasp,antipodal-mesh,centroid-top", help="comma-separated")
    p.add_argument("--trials", type=int, default=1, help="trials per object, task, hand and planner")
    p.add_argument("--seed", type=int, default=0, help="the run's seed (every trial's seed derives from it)")
    p.add_argument("--sensor", default="laser", help="simulated sensor: laser, inhand or depth")
    p.add_argument("--n-points", type=int, default=5000, help="points per sensor cloud")
    p.add_argument(
        "--views", type=int, default=None,
        help="depth cameras on the orbit with --sensor depth, the first at a seeded azimuth (default 1)",
    )  # fmt: skip
    p.add_argument("--kb", type=Path, default=None, help="knowledge base (default: the shipped one)")
    p.add_argument("--workers", type=int, default=1, help="trials run at once")
    p.add_argument("--backend", default="process", choices=["process", "ray"], help="where trials run")
    p.add_argument("--timeout", type=float, default=300.0, help="seconds before a trial is recorded as hung")
    p.add_argument("--out", type=Path, required=True, help="run folder (trials.jsonl, summary.md, ...)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out")
    p.add_argument("--no-pictures", action="store_true", help="skip the charts and grasp pictures")
    p.add_argument(
        "--min-task-correct", type=float, default=None,
        help="exit 1 when geongrasp's task-correct success (per hand) falls below this (a CI floor)",
    )  # fmt: skip
    p.add_argument("--json", action="store_true", help="print one JSON document on stdout")
    p.set_defaults(func=cmd_bench)


COMMANDS = [_add_demo, _add_perceive, _add_demos, _add_learn, _add_plan, _add_trial, _add_camera, _add_bench]


class _Help(argparse.HelpFormatter):
    """Shows an option's default where it has one and its help does not already say it."""

    def _get_help_string(self, action):
        text = action.help or ""
        default = action.default
        if (
            "default" not in text
            and default is not None
            and default is not False
            and default != argparse.SUPPRESS
            and action.option_strings
            and action.nargs != 0
        ):
            text += f" (default: {default})"
        return text


_COMMON_HELP = {
    "seed": "seed of everything random in the command (same seed, same output)",
    "json": "print one JSON document on stdout instead of the text summary",
}


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("geongrasp")
    except PackageNotFoundError:  # pragma: no cover - a checkout without install
        return "unknown"


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="geongrasp", description=__doc__.split("\n\n")[0],
        epilog="Run 'geongrasp COMMAND -h' for a command's options.",
    )  # fmt: skip
    parser.add_argument("--version", action="version", version=f"geongrasp {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for add in COMMANDS:
        add(sub)
    for p in sub.choices.values():
        p.formatter_class = _Help
        for action in p._actions:
            if action.dest in _COMMON_HELP and not action.help:
                action.help = _COMMON_HELP[action.dest]
    return parser


def _one_line_warnings(command: str) -> None:
    """Warnings (a repaired mesh, ...) as one ``geongrasp CMD: warning: ...`` line each on stderr,
    without the source line Python would print."""

    def show(message, category, filename, lineno, file=None, line=None):
        print(f"geongrasp {command}: warning: {message}", file=sys.stderr)

    warnings.showwarning = show


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except _UsageError as exc:
        print(f"{exc}", file=sys.stderr)
        return 2
    if args.command is None:  # no subcommand: what there is
        parser.print_help()
        return 0
    shown = warnings.showwarning
    if not os.environ.get("GEONGRASP_DEBUG"):
        _one_line_warnings(args.command)
    try:
        return _run(args)
    finally:
        warnings.showwarning = shown


def _run(args) -> int:
    try:
        doc, text = args.func(args)
    except GeonGraspError as exc:
        print(f"geongrasp {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"geongrasp {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # a bug: one line, the traceback on request
        if os.environ.get("GEONGRASP_DEBUG"):
            raise
        print(
            f"geongrasp {args.command}: internal error: {type(exc).__name__}: {exc} "
            "(set GEONGRASP_DEBUG=1 for the traceback)",
            file=sys.stderr,
        )
        return 1
    emit(doc, getattr(args, "json", False), text)
    if isinstance(doc, dict) and isinstance(doc.get("floor"), dict) and not doc["floor"]["passed"]:
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
