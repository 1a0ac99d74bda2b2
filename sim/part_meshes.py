"""Watertight part meshes for the procedural objects: revolved profiles, swept tubes, rounded boxes.

All in metres with outward normals, at a moderate resolution (``N_AROUND`` segments around a revolved
part's axis, ``N_TUBE`` around a tube); plus the small placement helpers the object families share.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import trimesh
from scipy.spatial import ConvexHull

__all__ = [
    "revolve",
    "tube",
    "rounded_box",
    "arc",
    "rot_y",
    "transformed",
    "polyline",
    "fillet_profile",
    "N_AROUND",
    "N_TUBE",
]

#: Angular resolution of revolved parts and swept tubes (segments around the axis).
N_AROUND = 40
N_TUBE = 16


def _ring_faces(n_rings: int, n_around: int, offset: int = 0) -> np.ndarray:
    """(2 * (n_rings - 1) * n_around, 3) faces joining consecutive vertex rings, ring-major layout."""
    i, j = np.meshgrid(np.arange(n_rings - 1), np.arange(n_around), indexing="ij")
    a = i * n_around + j
    b = i * n_around + (j + 1) % n_around
    c = a + n_around
    d = b + n_around
    quads = np.stack([np.stack([a, b, d], -1), np.stack([a, d, c], -1)], axis=2)
    return quads.reshape(-1, 3) + offset


def _cap_faces(ring_start: int, n_around: int, pole: int, flip: bool) -> np.ndarray:
    j = np.arange(n_around)
    f = np.stack([np.full(n_around, pole), ring_start + (j + 1) % n_around, ring_start + j], axis=1)
    return f[:, ::-1] if flip else f


def _closed_rings(rings: np.ndarray, pole_start: np.ndarray, pole_end: np.ndarray) -> trimesh.Trimesh:
    """Close a stack of vertex rings (R, M, 3) with a fan to a pole vertex at each end."""
    n_rings, n_around, _ = rings.shape
    verts = np.vstack([rings.reshape(-1, 3), pole_start, pole_end])
    p0, p1 = len(verts) - 2, len(verts) - 1
    faces = np.vstack(
        [
            _ring_faces(n_rings, n_around),
            _cap_faces(0, n_around, p0, flip=False),
            _cap_faces((n_rings - 1) * n_around, n_around, p1, flip=True),
        ]
    )
    mesh = trimesh.Trimesh(verts, faces, process=False)
    if mesh.volume < 0:  # ring orientation depends on the frame's handedness: make normals outward
        mesh = trimesh.Trimesh(verts, faces[:, ::-1], process=False)
    return mesh


def revolve(
    radius: np.ndarray, z: np.ndarray, *, z_poles: tuple[float, float] | None = None
) -> trimesh.Trimesh:
    """Solid of revolution about +z.

    Args:
        radius: (P,) profile radii, metres, all > 0, bottom to top.
        z: (P,) profile heights, metres, increasing.
        z_poles: heights of the bottom and top pole vertices; default ``z[0], z[-1]`` (flat caps).
    """
    t = np.linspace(0.0, 2.0 * np.pi, N_AROUND, endpoint=False)
    rings = np.stack(
        [
            radius[:, None] * np.cos(t)[None],
            radius[:, None] * np.sin(t)[None],
            np.broadcast_to(z[:, None], (len(z), len(t))),
        ],
        axis=-1,
    )
    zb, zt = (z[0], z[-1]) if z_poles is None else z_poles
    return _closed_rings(rings, np.array([[0.0, 0.0, zb]]), np.array([[0.0, 0.0, zt]]))


def tube(
    path: np.ndarray, half_width: float, half_thickness: float, normal: np.ndarray, *, squareness: float = 1.0
):
    """Sweep a superellipse cross-section along a planar polyline.

    Args:
        path: (P, 3) centre line, metres.
        half_width: cross-section semi-axis along ``normal`` (out of the path's plane), metres.
        half_thickness: cross-section semi-axis in the path's plane, metres.
        normal: (3,) unit normal of the plane that holds the path.
        squareness: superellipse exponent of the section: 1 ellipse, < 1 towards a rounded rectangle.
    """
    tangent = np.gradient(path, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    inplane = np.cross(normal[None], tangent)
    inplane /= np.linalg.norm(inplane, axis=1, keepdims=True)
    t = np.linspace(0.0, 2.0 * np.pi, N_TUBE, endpoint=False)
    c, s = np.cos(t), np.sin(t)
    u = np.sign(c) * np.abs(c) ** squareness * half_thickness
    v = np.sign(s) * np.abs(s) ** squareness * half_width
    rings = path[:, None] + u[None, :, None] * inplane[:, None] + v[None, :, None] * normal[None, None]
    return _closed_rings(rings, path[:1], path[-1:])


def rounded_box(extents: Sequence[float], radius: float, n_arc: int = 4) -> trimesh.Trimesh:
    """Box with rounded edges and corners (convex hull of corner sphere octants), centred at the origin.

    Args:
        extents: (3,) full side lengths, metres.
        radius: edge/corner radius, metres, less than half the smallest side.
        n_arc: segments per quarter circle.
    """
    half = np.asarray(extents, dtype=float) / 2.0 - radius
    a = np.linspace(0.0, np.pi / 2.0, n_arc + 1)
    th, ph = np.meshgrid(a, a, indexing="ij")
    octant = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1).reshape(-1, 3)
    signs = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1], indexing="ij")).reshape(3, -1).T
    pts = (signs[:, None] * (half[None, None] + radius * octant[None])).reshape(-1, 3)
    pts = np.unique(np.round(pts, 12), axis=0)
    hull = ConvexHull(pts)
    mesh = trimesh.Trimesh(pts, hull.simplices, process=True)
    trimesh.repair.fix_normals(mesh)
    return mesh


def arc(
    center: np.ndarray, radius: float, angle0: float, angle1: float, n: int, plane: str = "xz"
) -> np.ndarray:
    """(n, 3) points of a circular arc in the ``xz`` or ``xy`` plane; angles from +x, radians."""
    a = np.linspace(angle0, angle1, n)
    pts = np.zeros((n, 3))
    pts[:, 0] = radius * np.cos(a)
    pts[:, 2 if plane == "xz" else 1] = radius * np.sin(a)
    return pts + center


def rot_y(angle: float) -> np.ndarray:
    """(3, 3) rotation by ``angle`` radians about +y."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def transformed(mesh: trimesh.Trimesh, rotation: np.ndarray | None = None, translation=(0.0, 0.0, 0.0)):
    """The mesh rotated by ``rotation`` (3, 3) about the origin, then moved by ``translation`` (3,) metres."""
    v = mesh.vertices if rotation is None else mesh.vertices @ rotation.T
    return trimesh.Trimesh(v + np.asarray(translation), mesh.faces, process=False)


def polyline(*points) -> np.ndarray:
    """Densify a polyline through the given points (about 4 mm steps) for a smooth sweep."""
    pts = np.asarray(points, dtype=float)
    out = [pts[:1]]
    for p, q in zip(pts[:-1], pts[1:], strict=True):
        n = max(2, int(np.ceil(np.linalg.norm(q - p) / 0.004)) + 1)
        out.append(p + np.linspace(0.0, 1.0, n)[1:, None] * (q - p))
    return np.vstack(out)


def fillet_profile(r: float, h: float, fillet: float, n: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Radius/height profile of a cylinder of radius r, height h with rounded bottom and top edges."""
    a = np.linspace(0.0, np.pi / 2.0, n + 1)
    bottom_r = r - fillet + fillet * np.sin(a)
    bottom_z = fillet - fillet * np.cos(a)
    return (
        np.concatenate([bottom_r, bottom_r[::-1]]),
        np.concatenate([bottom_z, h - bottom_z[::-1]]),
    )
