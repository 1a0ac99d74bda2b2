"""Watertight part meshes for the procedural objects: revolved profiles, open thin-walled shells, swept
tubes, rounded boxes.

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
    "revolve_shell",
    "shell_profile",
    "shell_hulls",
    "inner_radius",
    "cavity",
    "difference",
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
        radius: (P,) profile radii, metres, all > 0, from the bottom pole's ring to the top pole's.
        z: (P,) profile heights, metres: increasing for a plain solid; a closed profile that turns
            back down (:func:`shell_profile`) gives a solid with a cavity.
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


def inner_radius(radius: np.ndarray, z: np.ndarray, depth: float, heights: np.ndarray) -> np.ndarray:
    """Radii ``depth`` inside a revolved profile, measured along the profile's normal, at given heights.

    Args:
        radius: (P,) outer profile radii, metres, bottom to top.
        z: (P,) outer profile heights, metres, increasing.
        depth: wall depth, metres, along the profile's normal (a sloped wall is as thick as a straight
            one: the horizontal offset is ``depth / cos(slope)``).
        heights: (H,) heights to evaluate at, metres, within ``z``.

    Returns:
        (H,) radii, metres.
    """
    radius, z, heights = (np.asarray(a, dtype=float) for a in (radius, z, heights))
    seg = np.diff(radius) / np.diff(z)
    # the slope of the segment a height falls in; at a profile vertex the mean of its two segments
    above = np.clip(np.searchsorted(z, heights, side="right") - 1, 0, len(seg) - 1)
    below = np.clip(np.searchsorted(z, heights, side="left") - 1, 0, len(seg) - 1)
    slope = (seg[above] + seg[below]) / 2.0
    return np.interp(heights, z, radius) - depth * np.sqrt(1.0 + slope**2)


def _shell_curves(radius, z, wall: float, floor: float, n_rim: int):
    """The pieces of a shell's profile: outer wall (up to the rim's height), rim arc, inner wall (down
    to the floor), each (radius, z) arrays in metres; see :func:`shell_profile`."""
    radius, z = np.asarray(radius, dtype=float), np.asarray(z, dtype=float)
    z_rim = z[-1] - wall / 2.0  # the rim's half circle sits on this height
    z_floor = z[0] + floor
    below = z < z_rim - 1e-9
    r_rim_out = np.interp(z_rim, z, radius)
    (r_rim_in,) = inner_radius(radius, z, wall, np.array([z_rim]))
    a = np.linspace(0.0, np.pi, n_rim + 2)[1:-1]
    rim_r = (r_rim_out + r_rim_in) / 2.0 + (r_rim_out - r_rim_in) / 2.0 * np.cos(a)
    rim_z = z_rim + wall / 2.0 * np.sin(a)
    inner_z = np.concatenate([[z_rim], z[(z > z_floor + 1e-9) & below][::-1], [z_floor]])
    outer = (np.append(radius[below], r_rim_out), np.append(z[below], z_rim))
    return outer, (rim_r, rim_z), (inner_radius(radius, z, wall, inner_z), inner_z)


def shell_profile(
    radius: np.ndarray, z: np.ndarray, *, wall: float, floor: float, n_rim: int = 4
) -> tuple[np.ndarray, np.ndarray]:
    """Closed (radius, z) profile of an open thin-walled container, from its outer profile.

    The profile runs up the outer wall, over a rounded rim (a half circle across the wall) and down
    the inner wall, ``wall`` inside the outer one, to a flat floor ``floor`` above the bottom. Revolved
    with poles at ``z[0]`` and ``z[0] + floor`` (:func:`revolve_shell`) it bounds a solid with a cavity
    open at the top.

    Args:
        radius: (P,) outer profile radii, metres, bottom to top; the last point is the rim's height.
        z: (P,) outer profile heights, metres, increasing.
        wall: wall thickness, metres, along the wall's normal.
        floor: inner floor height above ``z[0]`` (the bottom's thickness), metres.
        n_rim: points across the rounded rim.

    Returns:
        (radius, z) of the closed profile, metres, from the outer bottom edge to the inner floor edge.
    """
    curves = _shell_curves(radius, z, wall, floor, n_rim)
    return np.concatenate([c[0] for c in curves]), np.concatenate([c[1] for c in curves])


def shell_hulls(
    radius: np.ndarray,
    z: np.ndarray,
    *,
    wall: float,
    floor: float,
    n_rim: int = 4,
    tolerance: float = 0.002,
) -> list[trimesh.Trimesh]:
    """Convex pieces that cover the shell of :func:`revolve_shell` and leave its cavity open.

    A wall cut into sectors around the axis and bands along it is convex piece by piece up to the
    chords across each piece's inner face: sectors are as few as keep the chord around within
    ``tolerance`` of the inner wall, bands as few as keep the chord along it within ``tolerance`` (and
    within ``tolerance`` of a concave outer wall). The floor is one more piece. Every piece is the
    convex hull of the shell mesh's own vertices (and points on its facets), so the pieces' union
    covers the mesh and reaches at most ``tolerance`` into the cavity where the wall is straight
    along the axis (one band), at most twice that where it bulges (the two chords add).

    Args:
        radius, z, wall, floor, n_rim: as for :func:`revolve_shell`.
        tolerance: how far a piece may reach into the cavity (or out of a concave wall), metres.

    Returns:
        Convex, watertight hulls, metres, the floor first.
    """
    (ro, zo), (rr, zr), (ri, zi) = _shell_curves(radius, z, wall, floor, n_rim)
    z_floor, z_rim = zi[-1], zo[-1]
    ri, zi = ri[::-1], zi[::-1]  # bottom to top, like the outer wall
    t = np.linspace(0.0, 2.0 * np.pi, N_AROUND, endpoint=False)

    def ring(r, h, angles):
        r, h = np.atleast_1d(r), np.atleast_1d(h)
        return np.stack(
            [np.outer(r, np.cos(angles)), np.outer(r, np.sin(angles)), np.repeat(h[:, None], len(angles), 1)],
            axis=-1,
        ).reshape(-1, 3)

    def outer_at(h):
        return np.interp(h, zo, ro)

    def inner_at(h):
        return np.interp(h, zi, ri)

    # bands: greedy over a fine grid of heights, each as long as its chords stay within tolerance
    grid = np.unique(np.concatenate([np.linspace(z_floor, z_rim, 65), zo[(zo > z_floor) & (zo < z_rim)], zi]))
    cuts, start = [0], 0
    while start < len(grid) - 1:
        end = start + 1
        while end + 1 < len(grid):
            h = grid[start : end + 2]
            w = (h - h[0]) / (h[-1] - h[0])
            chord_in = inner_at(h[0]) + w * (inner_at(h[-1]) - inner_at(h[0]))
            chord_out = outer_at(h[0]) + w * (outer_at(h[-1]) - outer_at(h[0]))
            if max(np.max(inner_at(h) - chord_in), np.max(chord_out - outer_at(h))) > tolerance:
                break
            end += 1
        cuts.append(end)
        start = end
    # sectors: whole segments of the revolved mesh, as many per sector as keep the chord of the widest
    # inner wall within tolerance
    span = 2.0 * np.arccos(max(1.0 - tolerance / float(np.max(ri)), -1.0))  # radians
    per_sector = max(1, min(N_AROUND // 3, int(np.floor(span * N_AROUND / (2.0 * np.pi)))))
    n_sectors = int(np.ceil(N_AROUND / per_sector))
    bounds = np.round(np.linspace(0, N_AROUND, n_sectors + 1)).astype(int)  # <= per_sector each
    floor_points = np.vstack(
        [
            [[0.0, 0.0, zo[0]], [0.0, 0.0, z_floor]],
            ring(np.append(ro[zo < z_floor], outer_at(z_floor)), np.append(zo[zo < z_floor], z_floor), t),
            ring(inner_at(z_floor), z_floor, t),
        ]
    )
    hulls = [trimesh.convex.convex_hull(floor_points)]
    for b0, b1 in zip(cuts[:-1], cuts[1:], strict=True):
        lo, hi = grid[b0], grid[b1]
        h_out = np.unique(np.concatenate([[lo, hi], zo[(zo > lo) & (zo < hi)]]))
        h_in = np.unique(np.concatenate([[lo, hi], zi[(zi > lo) & (zi < hi)]]))
        top = b1 == len(grid) - 1
        for j0, j1 in zip(bounds[:-1], bounds[1:], strict=True):
            angles = 2.0 * np.pi * np.arange(j0, j1 + 1) / N_AROUND
            pts = [ring(outer_at(h_out), h_out, angles), ring(inner_at(h_in), h_in, angles)]
            if top:
                pts.append(ring(rr, zr, angles))
            hulls.append(trimesh.convex.convex_hull(np.vstack(pts)))
    return hulls


def revolve_shell(
    radius: np.ndarray, z: np.ndarray, *, wall: float, floor: float, n_rim: int = 4
) -> trimesh.Trimesh:
    """Open thin-walled container about +z: a watertight solid of revolution of :func:`shell_profile`.

    Args:
        radius: (P,) outer profile radii, metres, all > 0, bottom to top (the last point at the rim).
        z: (P,) outer profile heights, metres, increasing.
        wall: wall thickness, metres (less than the smallest outer radius above the floor).
        floor: bottom thickness, metres.
        n_rim: points across the rounded rim.
    """
    pr, pz = shell_profile(radius, z, wall=wall, floor=floor, n_rim=n_rim)
    return revolve(pr, pz, z_poles=(float(z[0]), float(z[0]) + floor))


def cavity(
    radius: np.ndarray, z: np.ndarray, *, depth: float, floor: float, above: float = 0.05
) -> trimesh.Trimesh:
    """Solid of revolution ``depth`` inside an outer profile, from the floor to ``above`` over the rim.

    With ``depth`` half a shell's wall it is what to cut from the parts attached to the shell (a handle
    sinking into the wall, a spout on the rim) so that they end inside the wall and leave the cavity
    open (:func:`difference`).

    Args:
        radius: (P,) outer profile radii, metres, bottom to top; z: (P,) heights, increasing.
        depth: metres inside the outer wall, along its normal.
        floor: height of the solid's bottom above ``z[0]``, metres.
        above: height of its top over the rim, metres.
    """
    radius, z = np.asarray(radius, dtype=float), np.asarray(z, dtype=float)
    z_floor = z[0] + floor
    heights = np.concatenate([[z_floor], z[(z > z_floor + 1e-9) & (z < z[-1] - 1e-9)], [z[-1]]])
    r = inner_radius(radius, z, depth, heights)
    return revolve(np.append(r, r[-1]), np.append(heights, z[-1] + above))


def difference(mesh: trimesh.Trimesh, cutter: trimesh.Trimesh) -> trimesh.Trimesh:
    """``mesh`` minus ``cutter`` (manifold3d boolean), both watertight; the result is watertight."""
    import manifold3d

    def solid(m: trimesh.Trimesh):
        return manifold3d.Manifold(
            manifold3d.Mesh64(
                vert_properties=np.ascontiguousarray(m.vertices, dtype=np.float64),
                tri_verts=np.ascontiguousarray(m.faces, dtype=np.uint64),
            )
        )

    out = (solid(mesh) - solid(cutter)).to_mesh64()
    return trimesh.Trimesh(
        np.asarray(out.vert_properties, dtype=np.float64)[:, :3],
        np.asarray(out.tri_verts, dtype=np.int64),
        process=False,
    )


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
