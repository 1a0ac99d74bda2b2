"""Loading and repair of triangle meshes: the boundary every mesh file goes through.

A mesh that comes in through :func:`load_mesh` (or :func:`check_mesh` for one already in memory) is
either usable — finite, in metres, with a nonzero volume, duplicate vertices merged, degenerate and
duplicate faces removed, normals consistent and outward, holes filled — or refused with a typed error.
Every repair is reported with a :class:`MeshRepairWarning`; nothing is fixed silently.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import trimesh

from planner.errors import FileFormatError, MeshError, UnitsError
from planner.perception.points import MAX_EXTENT_M

__all__ = [
    "MeshRepairWarning",
    "MESH_SUFFIXES",
    "MIN_VOLUME_M3",
    "load_mesh",
    "check_mesh",
    "check_metres",
    "fill_holes",
]

#: File types :func:`load_mesh` reads (anything trimesh reads as triangles works; these are promised).
MESH_SUFFIXES = (".obj", ".stl", ".ply", ".glb", ".gltf", ".off")

#: Smallest volume accepted (convex-hull volume, m^3): 1 mm^3. Below it a mesh is a sheet or a line.
MIN_VOLUME_M3 = 1e-9

#: Vertices closer than this are one vertex (metres).
MERGE_TOLERANCE_M = 1e-8


class MeshRepairWarning(UserWarning):
    """A mesh was repaired on loading; the message lists what was changed."""


def load_mesh(path: str | Path) -> trimesh.Trimesh:
    """Read a mesh file (OBJ, STL, PLY, GLB, ...) in metres and return it checked and repaired.

    A file holding a scene (several meshes, e.g. GLB) is flattened into one mesh in the scene's frame.

    Args:
        path: mesh file; coordinates in metres.

    Returns:
        A watertight-if-possible ``trimesh.Trimesh`` (see :func:`check_mesh`).

    Raises:
        FileFormatError: missing, unreadable, or not a triangle mesh.
        UnitsError: extent over ``MAX_EXTENT_M`` (looks like millimetres).
        MeshError: empty, non-finite or without volume.
    """
    p = Path(path)
    if not p.is_file():
        raise FileFormatError(f"no such mesh file: {p} (accepted: {', '.join(MESH_SUFFIXES)})")
    try:
        geom = trimesh.load(p, process=False)
    except Exception as exc:  # trimesh raises many types on corrupt or unknown files
        raise FileFormatError(
            f"{p}: cannot read mesh ({type(exc).__name__}: {exc}); accepted: {', '.join(MESH_SUFFIXES)}"
        ) from None
    if isinstance(geom, trimesh.Scene):
        meshes = [g for g in geom.dump() if isinstance(g, trimesh.Trimesh)]
        if not meshes:
            raise FileFormatError(f"{p}: the scene holds no triangle mesh")
        geom = trimesh.util.concatenate(meshes)
    if not isinstance(geom, trimesh.Trimesh):
        raise FileFormatError(f"{p}: not a triangle mesh (got {type(geom).__name__}; a point cloud?)")
    # STL stores a triangle soup: shared vertices are duplicated by the format, merging them is no repair.
    return check_mesh(geom, name=str(p), soup=p.suffix.lower() == ".stl")


def check_mesh(mesh: trimesh.Trimesh, *, name: str = "mesh", soup: bool = False) -> trimesh.Trimesh:
    """Validate a mesh and return a repaired copy (the input is not modified).

    Repairs, each reported by one :class:`MeshRepairWarning`: merge duplicate vertices, drop
    degenerate and duplicate faces and unreferenced vertices, make winding consistent with outward
    normals, fill holes. A mesh that stays open after hole filling is kept with a warning (CoACD and
    MuJoCo cope; its volume is then approximate).

    Args:
        mesh: triangle mesh, metres.
        name: what to call the mesh in messages.
        soup: the format duplicates shared vertices (STL): merge them without a warning.

    Raises:
        MeshError: no faces, NaN/inf vertices, or (convex-hull) volume under ``MIN_VOLUME_M3``.
        UnitsError: extent over ``MAX_EXTENT_M``.
    """
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    if len(faces) == 0 or len(vertices) < 4:
        what = "empty mesh" if len(faces) == 0 else "no volume: fewer than 4 vertices"
        raise MeshError(f"{name}: {what} ({len(vertices)} vertices, {len(faces)} faces)")
    if not np.isfinite(vertices).all():
        raise MeshError(f"{name}: {int((~np.isfinite(vertices)).any(axis=1).sum())} vertices are NaN or inf")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise MeshError(f"{name}: face indices out of range (0..{len(vertices) - 1})")
    check_metres(vertices[np.unique(faces)], name)

    out = trimesh.Trimesh(vertices.copy(), faces.copy(), process=False)
    repairs: list[str] = []

    n_v = len(out.vertices)
    out.merge_vertices(merge_tex=True, merge_norm=True, digits_vertex=int(-np.log10(MERGE_TOLERANCE_M)))
    if len(out.vertices) < n_v and not soup:
        repairs.append(f"merged {n_v - len(out.vertices)} duplicate vertices")
    keep = out.nondegenerate_faces(height=MERGE_TOLERANCE_M)
    if not keep.all():
        out.update_faces(keep)
        repairs.append(f"removed {int((~keep).sum())} degenerate faces")
    unique = out.unique_faces()
    if len(out.faces) - unique.sum() > 0:
        repairs.append(f"removed {int(len(out.faces) - unique.sum())} duplicate faces")
        out.update_faces(unique)
    n_v = len(out.vertices)
    out.remove_unreferenced_vertices()
    if len(out.vertices) < n_v:
        repairs.append(f"removed {n_v - len(out.vertices)} unreferenced vertices")
    if len(out.faces) < 4:
        raise MeshError(f"{name}: only {len(out.faces)} faces left after removing degenerate ones")

    if not out.is_watertight:
        n_added = fill_holes(out)
        out = trimesh.Trimesh(out.vertices, out.faces, process=False)
        if n_added:
            repairs.append(f"filled holes with {n_added} faces")
        if not out.is_watertight:
            repairs.append("still not watertight after hole filling (volume is approximate)")
    if not out.is_winding_consistent or (out.is_watertight and out.volume < 0):
        trimesh.repair.fix_normals(out)
        repairs.append("fixed face winding / normals")

    hull_volume = _hull_volume(out.vertices)
    if hull_volume < MIN_VOLUME_M3:
        raise MeshError(
            f"{name}: no volume (convex hull {hull_volume:.3g} m^3 < {MIN_VOLUME_M3:g} m^3): "
            "a flat sheet or a line"
        )
    if out.is_watertight and abs(out.volume) < MIN_VOLUME_M3:
        raise MeshError(f"{name}: enclosed volume {out.volume:.3g} m^3 is below {MIN_VOLUME_M3:g} m^3")
    if repairs:
        warnings.warn(f"{name}: repaired mesh: " + "; ".join(repairs), MeshRepairWarning, stacklevel=2)
    return out


def check_metres(vertices: np.ndarray, name: str = "mesh") -> float:
    """The extent of (V, 3) vertices in metres, refusing what is not a mesh in metres.

    Raises:
        MeshError: NaN or inf coordinates.
        UnitsError: an extent over ``MAX_EXTENT_M`` (the mesh looks like millimetres).
    """
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    if not np.isfinite(v).all():
        raise MeshError(f"{name}: {int((~np.isfinite(v)).any(axis=1).sum())} vertices are NaN or inf")
    extent = float(np.max(v.max(axis=0) - v.min(axis=0))) if len(v) else 0.0
    if extent > MAX_EXTENT_M:
        raise UnitsError(
            f"{name} spans {extent:.4g} units; geongrasp works in metres and accepts objects up to "
            f"{MAX_EXTENT_M} m (millimetres? scale by 0.001)"
        )
    return extent


def fill_holes(mesh: trimesh.Trimesh) -> int:
    """Close every boundary loop of ``mesh`` in place with a fan around the loop's centroid.

    Boundary edges are walked into simple loops (a vertex shared by two holes splits them), and each
    loop gets its own centre vertex. The filling faces run against the boundary edges, so they take
    the winding of their neighbours.

    Returns:
        Number of faces added (0 when the mesh has no boundary).
    """
    faces = np.asarray(mesh.faces, dtype=np.int64)
    directed = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    n_v = len(mesh.vertices)
    key = directed[:, 0] * n_v + directed[:, 1]
    boundary = directed[~np.isin(directed[:, 1] * n_v + directed[:, 0], key)]
    if len(boundary) == 0:
        return 0
    loops = _boundary_loops(boundary)
    vertices = np.asarray(mesh.vertices)
    centroids = np.array([vertices[loop].mean(axis=0) for loop in loops])
    new_faces = []
    for i, loop in enumerate(loops):
        # A boundary edge u->v belongs to an existing face; the filling face must run v->u.
        nxt = np.roll(loop, -1)
        new_faces.append(np.column_stack([nxt, loop, np.full(len(loop), n_v + i)]))
    mesh.vertices = np.vstack([vertices, centroids])
    mesh.faces = np.vstack([faces, *new_faces])
    return int(sum(len(f) for f in new_faces))


def _boundary_loops(boundary: np.ndarray) -> list[np.ndarray]:
    """Split directed boundary edges (E, 2) into simple vertex loops (each a (L,) int array, L >= 3)."""
    outgoing: dict[int, list[int]] = {}
    for u, v in boundary.tolist():
        outgoing.setdefault(u, []).append(v)
    loops: list[np.ndarray] = []
    while outgoing:
        start = next(iter(outgoing))
        path, position = [start], {start: 0}
        while True:
            u = path[-1]
            v = outgoing[u].pop()
            if not outgoing[u]:
                del outgoing[u]
            if v in position:  # closed a simple loop: cut it out of the walk
                cut = position[v]
                loop = path[cut:]
                for w in loop[1:]:
                    del position[w]
                del path[cut + 1 :]
                if len(loop) >= 3:
                    loops.append(np.array(loop))
                if len(path) == 1 and path[0] not in outgoing:
                    break
                if path[-1] not in outgoing:
                    break  # open chain (non-manifold boundary): leave the rest unfilled
                continue
            if v not in outgoing:
                break  # dangling chain: cannot close it
            position[v] = len(path)
            path.append(v)
    return loops


def _hull_volume(vertices: np.ndarray) -> float:
    """Convex-hull volume of a vertex set, m^3 (0 for flat or collinear sets)."""
    from scipy.spatial import ConvexHull, QhullError

    try:
        return float(ConvexHull(vertices).volume)
    except (QhullError, ValueError):
        return 0.0
