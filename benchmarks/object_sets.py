"""Object sets of the benchmarks: the built-in ``daily`` objects and folders of meshes.

A :class:`BenchObject` carries what a benchmark needs of an object: a name, the source a scene and a
sensor accept (a ``sim.objects.DailyObject`` or a mesh), the true mesh, and — where the object's parts
are known (the built-in objects) — its part names and a labeller of surface points.

``daily`` holds the built-in categories' unseen shape variants: the shipped knowledge base is learned on
variants 0 and 1 (``assets/kb/default.json``), so variants from 2 on were never demonstrated. A folder
holds meshes as ``NAME/NAME.stl|obj|ply`` or flat ``NAME.stl|obj|ply`` files (metres, z up).
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from planner.errors import InputError

__all__ = ["BenchObject", "daily_objects", "mesh_folder", "resolve_set", "UNSEEN_VARIANTS", "MESH_SUFFIXES"]

#: The variants of each built-in category that the shipped knowledge base never saw.
UNSEEN_VARIANTS: tuple[int, ...] = (2,)
#: Mesh files a folder set reads.
MESH_SUFFIXES: tuple[str, ...] = (".stl", ".obj", ".ply", ".glb", ".off")


@dataclass(frozen=True, eq=False)
class BenchObject:
    """One object of a benchmark set.

    Attributes:
        name: unique name in the set (``mug_v2``, or the mesh's name).
        source: what ``sim.scene.build_scene`` and the sensors take.
        mesh: the true mesh, metres, its own frame.
        category: the built-in category, or None for a mesh.
        part_names: semantic part names (None when unknown).
        label_points: ``f(points (N, 3)) -> (N,)`` part index of surface points (None when unknown).
        file_pose: (7,) x y z qw qx qy qz, this object's frame in the frame of the mesh file it came
            from, where :func:`mesh_folder` moved or rested the mesh (``sim.poses.mul_pose(file_pose,
            pose)`` takes a grasp pose into the file's frame); None: the two are one.
    """

    name: str
    source: object
    mesh: trimesh.Trimesh
    category: str | None = None
    part_names: tuple[str, ...] | None = None
    label_points: Callable[[np.ndarray], np.ndarray] | None = None
    file_pose: np.ndarray | None = None

    @property
    def parts_known(self) -> bool:
        return self.part_names is not None


def daily_objects(
    variants: Sequence[int] = UNSEEN_VARIANTS, categories: Sequence[str] | None = None
) -> list[BenchObject]:
    """The built-in objects of the given variants (every category unless ``categories``)."""
    from sim.objects import CATEGORIES, make_object

    out = []
    for cat in categories or CATEGORIES:
        for v in variants:
            obj = make_object(cat, v)
            out.append(BenchObject(obj.name, obj, obj.mesh, cat, obj.part_names, obj.part_labels))
    return out


def mesh_folder(folder: str | Path) -> list[BenchObject]:
    """Every mesh of a folder (``NAME/NAME.ext`` or flat ``NAME.ext``), sorted by name, each tilted
    into the stable resting pose nearest to its file's when it would not rest as modelled
    (``sim.objects.rest_rotation``, standing as modelled too): the simulation drops it onto the
    table, and one sensed in a pose it cannot hold tips over before the hand arrives. A mesh whose
    origin lies outside it (farther from its bounding box's centre than half its largest extent, a scan
    in its scanner's frame) is first moved so that the centre is the origin.

    Raises:
        InputError: the folder does not exist or holds no mesh.
    """
    from sim.meshes import load_mesh
    from sim.objects import rest_rotation
    from sim.part_meshes import transformed

    root = Path(folder)
    if not root.is_dir():
        raise InputError(f"object set '{folder}': not 'daily', not 'rings' and not a folder of meshes")
    files = {}
    for path in sorted(root.iterdir()):
        if path.is_dir():
            for suffix in MESH_SUFFIXES:
                f = path / f"{path.name}{suffix}"
                if f.is_file():
                    files.setdefault(path.name, f)
                    break
        elif path.suffix.lower() in MESH_SUFFIXES:
            files.setdefault(path.stem, path)
    if not files:
        raise InputError(
            f"object set {folder}: no mesh found (expected NAME/NAME.stl|obj|ply or NAME.stl|obj|ply)"
        )
    out = []
    for name, f in sorted(files.items()):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # repairs are reported by `geongrasp perceive --mesh`
            mesh = load_mesh(f)
            centre = mesh.bounds.mean(axis=0)
            moved = np.linalg.norm(centre) > 0.5 * float(np.ptp(mesh.bounds, axis=0).max())
            if moved:
                mesh = transformed(mesh, translation=-centre)  # a scan in its scanner's frame
            rot = rest_rotation([mesh], standing=True)
        if rot is not None:
            mesh = transformed(mesh, rot)
        file_pose = None
        if moved or rot is not None:  # x_here = rot (x_file - centre)
            back = Rotation.from_matrix(np.eye(3) if rot is None else rot.T).as_quat()  # x y z w
            file_pose = np.concatenate([centre if moved else np.zeros(3), np.roll(back, 1)])
        out.append(BenchObject(name, mesh, mesh, file_pose=file_pose))
    return out


#: The ``rings`` set (made here, all lying flat; m): tori of other radii than the real meshes'
#: (centre circle, tube) and rings of rectangular section (inner radius, outer, height).
RING_TORI = {"ring_torus_30_7": (0.030, 0.007), "ring_torus_45_11": (0.045, 0.011),
             "ring_torus_60_16": (0.060, 0.016)}  # fmt: skip
RING_ANNULI = {"ring_washer": (0.020, 0.040, 0.008), "ring_flat": (0.030, 0.045, 0.012),
               "ring_tape": (0.038, 0.050, 0.048)}  # fmt: skip


def made_rings() -> list[BenchObject]:
    """The ``rings`` set (:data:`RING_TORI`, :data:`RING_ANNULI`) as benchmark objects resting on the
    table at z = 0: what a ring the planner has not met looks like, beyond the real meshes' tori."""
    meshes = {name: trimesh.creation.torus(*radii, major_sections=96, minor_sections=48)
              for name, radii in RING_TORI.items()}  # fmt: skip
    for name, (r_in, r_out, height) in RING_ANNULI.items():
        meshes[name] = trimesh.creation.annulus(r_min=r_in, r_max=r_out, height=height, sections=96)
    for mesh in meshes.values():
        mesh.apply_translation([0.0, 0.0, -mesh.bounds[0, 2]])
    return [BenchObject(name, mesh, mesh) for name, mesh in meshes.items()]


def resolve_set(name: str, variants: Sequence[int] = UNSEEN_VARIANTS) -> list[BenchObject]:
    """``daily``, ``rings`` (:func:`made_rings`) or a folder of meshes."""
    if name == "rings":
        return made_rings()
    return daily_objects(variants) if name == "daily" else mesh_folder(name)
