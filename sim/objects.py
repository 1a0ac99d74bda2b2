"""The built-in ``daily`` object set: procedural everyday objects made of labelled semantic parts.

Every object is a small assembly of watertight part meshes (revolved profiles, swept tubes, rounded
boxes) in metres, z up (the natural resting pose), with the origin at the centre of the axis-aligned
bounding box. Parts overlap, and their boolean union (manifold3d) is the object's single watertight
mesh; manifold3d's face provenance gives every face of the union the part it came from.

The containers (mug, cup, jug, pan) are open: the body is a thin-walled shell (``wall`` thick, a floor
``floor`` thick, a rounded rim, the cavity open at the top), and what sinks into its wall (a handle, the
jug's spout) is cut back to the middle of the wall, so that it holds on without reaching into the
cavity. The body carries its convex pieces (wall sectors and the floor) for the simulation.

Variant 0 of a category is its canonical shape; variant ``v > 0`` draws every dimension of the
category's parameter family from a generator seeded stably by ``(category, v)``. Canonical unions are
shipped in ``assets/objects/`` so that their bytes (and so a content-hash cache key) do not depend on
the machine or the manifold3d version; variants are generated on demand.
"""

from __future__ import annotations

import hashlib
import json
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from planner.errors import InputError, MeshError
from planner.perception.points import as_coordinates
from sim.assets import ASSETS
from sim.part_meshes import (
    arc,
    cavity,
    difference,
    fillet_profile,
    polyline,
    revolve,
    revolve_shell,
    rot_y,
    rounded_box,
    shell_hulls,
    transformed,
    tube,
)

__all__ = [
    "ObjectPart",
    "DailyObject",
    "CATEGORIES",
    "OBJECT_SETS",
    "make_object",
    "object_set",
    "parse_object_name",
    "variant_parameters",
    "variant_rng",
    "sample_surface",
    "write_assets",
    "ASSET_DIR",
    "MATERIAL_DENSITY",
]

#: Where canonical (variant 0) unions are shipped: ``<category>.npz`` with ``vertices``, ``faces``,
#: ``face_labels``.
ASSET_DIR = ASSETS / "objects"

#: Vertex coordinates are rounded to this grid (metres) before the union, so that last-ulp differences
#: of trigonometric functions between machines rarely change the boolean's input.
_VERTEX_GRID_M = 1e-7


# --------------------------------------------------------------------------------------------------
# Values
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ObjectPart:
    """One semantic part of a :class:`DailyObject`.

    Attributes:
        name: semantic part name: ``"body"``, ``"handle"``, ``"neck"``, ``"cap"``, ``"head"``, ...
        mesh: watertight part mesh, metres, object frame (it overlaps its neighbours).
        hulls: convex pieces that cover the part, known by construction (an open container's wall
            sectors and floor, :func:`sim.part_meshes.shell_hulls`), metres, object frame; None when
            the part is convex or left to CoACD (``sim.decompose``).
    """

    name: str
    mesh: trimesh.Trimesh
    hulls: tuple[trimesh.Trimesh, ...] | None = None


@dataclass(frozen=True, eq=False)
class DailyObject:
    """A built-in object: a category, a variant number and its parts.

    Attributes:
        category: category name, one of :data:`CATEGORIES`.
        variant: 0 for the canonical shape, ``v > 0`` for a seeded shape variant.
        parts: the parts (at most 3), each a watertight mesh in the object frame, metres.
    """

    category: str
    variant: int
    parts: tuple[ObjectPart, ...]

    @property
    def name(self) -> str:
        """``"mug"`` for variant 0, ``"mug_v3"`` for variant 3."""
        return self.category if self.variant == 0 else f"{self.category}_v{self.variant}"

    @property
    def part_names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.parts)

    @property
    def material_density(self) -> float | None:
        """kg/m^3 of its material where it is modelled as it is made (the open thin-walled containers:
        ceramic, aluminium), else None: the scene's default for a solid standing in for a hollow
        object (``sim.scene.DEFAULT_DENSITY``)."""
        return MATERIAL_DENSITY.get(self.category)

    @cached_property
    def _union(self) -> tuple[trimesh.Trimesh, np.ndarray]:
        shipped = _load_shipped(self) if self.variant == 0 else None
        return shipped if shipped is not None else _union_with_labels([p.mesh for p in self.parts])

    @property
    def mesh(self) -> trimesh.Trimesh:
        """The union of the parts: one watertight mesh without internal faces, metres.

        Cached and shared: ``copy()`` it before changing it in place.
        """
        return self._union[0]

    @property
    def face_labels(self) -> np.ndarray:
        """(F,) int: for every face of :attr:`mesh`, the index into :attr:`parts` it came from."""
        return self._union[1]

    @cached_property
    def _part_trees(self) -> list[tuple[cKDTree, np.ndarray, np.ndarray]]:
        return [_candidate_tree(p.mesh) for p in self.parts]

    def part_labels(self, points) -> np.ndarray:
        """Label points with the part whose surface is nearest.

        Args:
            points: (N, 3) float, metres, object frame.

        Returns:
            (N,) int, index into :attr:`parts`.

        Raises:
            PointCloudError: not an (N, 3) array of finite numbers.
        """
        pts = as_coordinates(points, allow_empty=True, check_units=False)
        if len(self.parts) == 1:
            return np.zeros(len(pts), dtype=np.int64)
        dist = np.stack([_surface_distance(tree, pts) for tree in self._part_trees], axis=1)
        return np.argmin(dist, axis=1).astype(np.int64)

    def __repr__(self) -> str:
        return f"DailyObject({self.name!r}, parts={self.part_names})"


# --------------------------------------------------------------------------------------------------
# Categories: a parameter family each, {name: (canonical, low, high)} in metres (or radians/ratios)
# --------------------------------------------------------------------------------------------------

_Family = dict[str, tuple[float, float, float]]
#: What a builder returns per part: (name, mesh) or (name, mesh, its convex pieces).
_Built = tuple[str, trimesh.Trimesh] | tuple[str, trimesh.Trimesh, list[trimesh.Trimesh]]


def _attached(part: trimesh.Trimesh, radius: np.ndarray, z: np.ndarray, p: dict) -> trimesh.Trimesh:
    """A part that sinks into a container's wall, cut back to the middle of the wall: it holds on to
    the wall without reaching into the cavity (outer profile ``radius``, ``z``; ``p`` has ``wall`` and
    ``floor``)."""
    return difference(part, cavity(radius, z, depth=p["wall"] / 2.0, floor=p["floor"]))


def _shell(radius: np.ndarray, z: np.ndarray, p: dict) -> tuple[trimesh.Trimesh, list[trimesh.Trimesh]]:
    """An open container's body of outer profile ``radius``, ``z`` (``p`` has ``wall`` and ``floor``),
    and its convex pieces."""
    kw = {"wall": p["wall"], "floor": p["floor"]}
    return revolve_shell(radius, z, **kw), shell_hulls(radius, z, **kw)


def _mug(p: dict) -> list[_Built]:
    r, h = p["radius"], p["height"]
    fr, fz = fillet_profile(r, h, 0.004)
    radius, z = np.append(fr[:5], r), np.append(fz[:5], h)  # rounded bottom edge; the shell rounds the rim
    body, pieces = _shell(radius, z, p)
    # C-shaped handle: an arc of a circle in the xz plane whose ends sink into the wall.
    zc = h * p["handle_z"]
    rh = p["handle_span"] / 2.0
    cx = r + p["handle_reach"] - rh
    end = np.arccos(np.clip((r - 0.012 - cx) / rh, -1.0, 1.0))
    path = arc(np.array([cx, 0.0, zc]), rh, -end, end, 28)
    handle = tube(path, p["handle_width"], p["handle_thickness"], np.array([0.0, 1.0, 0.0]))
    return [("body", body, pieces), ("handle", _attached(handle, radius, z, p))]


_MUG: _Family = {
    "radius": (0.040, 0.032, 0.042),
    "height": (0.095, 0.080, 0.120),
    "handle_z": (0.50, 0.42, 0.58),
    "handle_span": (0.060, 0.048, 0.072),
    "handle_reach": (0.028, 0.022, 0.034),
    "handle_thickness": (0.005, 0.004, 0.006),
    "handle_width": (0.006, 0.0045, 0.0075),
    # open shell (appended last: the draws of the other dimensions of a variant stay as they were)
    "wall": (0.0035, 0.003, 0.0045),
    "floor": (0.005, 0.004, 0.007),
}


def _cup(p: dict) -> list[_Built]:
    rb, rt, h = p["radius_bottom"], p["radius_top"], p["height"]
    z = np.array([0.0, 0.003, h])
    radius = np.array([rb - 0.003, rb, rt])
    body, pieces = _shell(radius, z, p)
    # small ear handle high on the tapered wall
    zc = h * p["handle_z"]
    r_wall = rb + (rt - rb) * zc / h
    rh = p["handle_span"] / 2.0
    cx = r_wall + p["handle_reach"] - rh
    end = np.arccos(np.clip((r_wall - 0.009 - cx) / rh, -1.0, 1.0))
    handle = tube(
        arc(np.array([cx, 0.0, zc]), rh, -end, end, 24), 0.005, p["handle_thickness"], np.array([0, 1.0, 0])
    )
    return [("body", body, pieces), ("handle", _attached(handle, radius, z, p))]


_CUP: _Family = {
    "radius_bottom": (0.026, 0.022, 0.030),
    "radius_top": (0.037, 0.032, 0.042),
    "height": (0.075, 0.062, 0.090),
    "handle_z": (0.62, 0.55, 0.70),
    "handle_span": (0.036, 0.030, 0.044),
    "handle_reach": (0.020, 0.016, 0.024),
    "handle_thickness": (0.004, 0.0035, 0.005),
    "wall": (0.003, 0.0025, 0.0035),
    "floor": (0.004, 0.0035, 0.006),
}


def _bottle(p: dict) -> list[tuple[str, trimesh.Trimesh]]:
    r, hb, rn, ln = p["radius"], p["body_height"], p["neck_radius"], p["neck_length"]
    shoulder = hb * p["shoulder"]
    a = np.linspace(0.0, np.pi / 2.0, 7)[1:]
    fr, fz = fillet_profile(r, shoulder, 0.006)
    fr, fz = fr[:5], fz[:5]  # rounded bottom edge only
    sr = rn * 1.15 + (r - rn * 1.15) * np.cos(a)
    sz = shoulder + (hb - shoulder) * np.sin(a)
    body = revolve(np.concatenate([fr, [r], sr]), np.concatenate([fz, [shoulder], sz]))
    nz = np.array([hb - 0.006, hb + ln])
    neck = revolve(np.array([rn, rn]), nz)
    rc, hc = rn * p["cap_ratio"], p["cap_height"]
    cap = revolve(*fillet_profile(rc, hc, 0.0015, n=2))
    cap = transformed(cap, translation=(0.0, 0.0, hb + ln - 0.003))
    return [("body", body), ("neck", neck), ("cap", cap)]


_BOTTLE: _Family = {
    "radius": (0.034, 0.028, 0.040),
    "body_height": (0.165, 0.130, 0.190),
    "shoulder": (0.72, 0.62, 0.80),
    "neck_radius": (0.0125, 0.010, 0.015),
    "neck_length": (0.026, 0.018, 0.034),
    "cap_ratio": (1.15, 1.05, 1.30),
    "cap_height": (0.018, 0.014, 0.024),
}


def _sponge(p: dict) -> list[tuple[str, trimesh.Trimesh]]:
    return [("body", rounded_box([p["length"], p["width"], p["thickness"]], p["corner"]))]


_SPONGE: _Family = {
    "length": (0.110, 0.090, 0.130),
    "width": (0.072, 0.060, 0.080),
    "thickness": (0.030, 0.022, 0.040),
    "corner": (0.006, 0.004, 0.009),
}


def _remote(p: dict) -> list[tuple[str, trimesh.Trimesh]]:
    # a wii-mote: one long rounded box; no clear second part
    return [("body", rounded_box([p["length"], p["width"], p["thickness"]], p["corner"]))]


_REMOTE: _Family = {
    "length": (0.148, 0.125, 0.175),
    "width": (0.036, 0.030, 0.044),
    "thickness": (0.030, 0.024, 0.034),
    "corner": (0.008, 0.006, 0.010),
}


def _nunchuck(p: dict) -> list[tuple[str, trimesh.Trimesh]]:
    length, r = p["length"], p["radius"]
    u = np.linspace(-1.0, 1.0, 20)[1:-1]
    profile = r * np.sqrt(1.0 - u**2) * (1.0 + p["egg"] * u)  # thicker towards +x (the head end)
    egg = revolve(profile, u * length / 2.0, z_poles=(-length / 2.0, length / 2.0))
    body = transformed(egg, rot_y(np.pi / 2.0))
    body = trimesh.Trimesh(body.vertices * np.array([1.0, 1.0, p["flat"]]), body.faces, process=False)
    hl, hw, ht = p["head_length"], p["head_width"], p["head_height"]
    head = rounded_box([hl, hw, ht], 0.006)
    head = transformed(head, translation=(length / 2.0 - 0.45 * hl, 0.0, r * p["flat"] * 0.55))
    return [("body", body), ("head", head)]


_NUNCHUCK: _Family = {
    "length": (0.105, 0.090, 0.120),
    "radius": (0.022, 0.019, 0.026),
    "egg": (0.25, 0.15, 0.35),
    "flat": (0.85, 0.75, 0.95),
    "head_length": (0.036, 0.030, 0.042),
    "head_width": (0.040, 0.034, 0.046),
    "head_height": (0.028, 0.024, 0.034),
}


def _ladle(p: dict) -> list[tuple[str, trimesh.Trimesh]]:
    rb, depth = p["bowl_radius"], p["bowl_depth"]
    a = np.linspace(0.0, np.pi / 2.0, 10)[1:]
    bowl = revolve(rb * np.sin(a), depth * (1.0 - np.cos(a)), z_poles=(0.0, depth))
    t = p["handle_thickness"] / 2.0
    z0 = depth - t - 0.0015
    tilt = p["handle_tilt"]
    length = p["handle_length"]
    start = np.array([0.35 * rb, 0.0, z0])
    bend = np.array([rb + 0.012, 0.0, z0])
    tip = bend + length * np.array([np.cos(tilt), 0.0, np.sin(tilt)])
    path = polyline(start, bend, tip)
    handle = tube(path, p["handle_width"] / 2.0, t, np.array([0.0, 1.0, 0.0]), squareness=0.5)
    return [("head", bowl), ("handle", handle)]


_LADLE: _Family = {
    "bowl_radius": (0.042, 0.035, 0.050),
    "bowl_depth": (0.032, 0.025, 0.040),
    "handle_length": (0.190, 0.150, 0.200),
    "handle_tilt": (0.30, 0.20, 0.45),
    "handle_width": (0.016, 0.013, 0.020),
    "handle_thickness": (0.006, 0.005, 0.008),
}


def _jug(p: dict) -> list[_Built]:
    r, h = p["radius"], p["height"]
    s = np.linspace(0.0, 1.0, 12)
    radius = r * (1.0 + p["bulge"] * np.sin(np.pi * s) - p["taper"] * s)
    radius[0] -= 0.004
    body, pieces = _shell(radius, h * s, p)
    # a D-shaped handle on +x: out from the upper wall, down, back into the lower wall
    r_top = r * (1.0 + p["bulge"] * np.sin(np.pi * 0.85) - p["taper"] * 0.85)
    r_low = r * (1.0 + p["bulge"] * np.sin(np.pi * 0.3) - p["taper"] * 0.3)
    reach = p["handle_reach"]
    zt, zl = 0.85 * h, 0.3 * h
    c = np.array([max(r_top, r_low) + reach - (zt - zl) / 2.0, 0.0, (zt + zl) / 2.0])
    rr = (zt - zl) / 2.0
    loop = arc(c, rr, -np.pi / 2.0, np.pi / 2.0, 20)
    path = polyline([r_low - 0.010, 0.0, zl], loop[0])[:-1]
    path = np.vstack([path, loop, polyline(loop[-1], [r_top - 0.010, 0.0, zt])[1:]])
    handle = tube(path, p["handle_width"] / 2.0, p["handle_thickness"] / 2.0, np.array([0.0, 1.0, 0.0]))
    # spout: a flattened lip box tilted up, half sunk into the rim opposite the handle; cut back to the
    # middle of the wall, it is a lip outside the opening and leaves the opening free
    r_rim = radius[-2]
    spout = rounded_box([p["spout_length"], p["spout_width"], 0.012], 0.004)
    spout = transformed(spout, rot_y(-0.35), translation=(-(r_rim + 0.1 * p["spout_length"]), 0.0, h - 0.008))
    return [
        ("body", body, pieces),
        ("handle", _attached(handle, radius, h * s, p)),
        ("spout", _attached(spout, radius, h * s, p)),
    ]


_JUG: _Family = {
    "radius": (0.050, 0.042, 0.058),
    "height": (0.190, 0.160, 0.220),
    "bulge": (0.12, 0.05, 0.20),
    "taper": (0.12, 0.05, 0.20),
    "handle_reach": (0.032, 0.028, 0.040),
    "handle_width": (0.018, 0.014, 0.022),
    "handle_thickness": (0.011, 0.009, 0.013),
    "spout_length": (0.036, 0.028, 0.044),
    "spout_width": (0.030, 0.024, 0.036),
    "wall": (0.004, 0.0035, 0.005),
    "floor": (0.006, 0.005, 0.008),
}


def _hammer(p: dict) -> list[tuple[str, trimesh.Trimesh]]:
    length, rh = p["handle_length"], p["handle_radius"]
    z = np.array([0.0, 0.004, length - 0.004, length])
    grip = revolve(np.array([rh * 0.8, rh, rh * p["neck_ratio"], rh * p["neck_ratio"] * 0.8]), z)
    handle = transformed(grip, rot_y(np.pi / 2.0))  # along +x, the head end at x = length
    handle = trimesh.Trimesh(handle.vertices * np.array([1.0, 1.0, p["oval"]]), handle.faces, process=False)
    hx, hy = p["head_size"], p["head_length"]
    head = rounded_box([hx, hy, hx * 0.95], 0.003)
    head = transformed(head, translation=(length - 0.35 * hx, p["head_offset"] * hy, 0.0))
    return [("handle", handle), ("head", head)]


_HAMMER: _Family = {
    "handle_length": (0.240, 0.200, 0.265),
    "handle_radius": (0.0135, 0.011, 0.016),
    "neck_ratio": (0.80, 0.65, 0.95),
    "oval": (0.80, 0.70, 0.95),
    "head_size": (0.026, 0.022, 0.032),
    "head_length": (0.100, 0.085, 0.120),
    "head_offset": (0.10, 0.0, 0.20),
}


def _pan(p: dict) -> list[_Built]:
    r, h = p["radius"], p["height"]
    s = np.linspace(0.0, 1.0, 5)
    radius = np.concatenate([[r * p["base"] - 0.004], r * p["base"] + (r - r * p["base"]) * s])
    z = np.concatenate([[0.0], 0.004 + (h - 0.004) * s])
    body, pieces = _shell(radius, z, p)
    tilt = p["handle_tilt"]
    zh = h - p["handle_thickness"] / 2.0 - 0.002
    start = np.array([r - 0.015, 0.0, zh])
    tip = start + np.array([0.015 + p["handle_length"], 0.0, 0.0]) @ rot_y(tilt)
    path = polyline(start, tip)
    handle = tube(
        path, p["handle_width"] / 2.0, p["handle_thickness"] / 2.0, np.array([0, 1.0, 0]), squareness=0.6
    )
    return [("body", body, pieces), ("handle", _attached(handle, radius, z, p))]


_PAN: _Family = {
    "radius": (0.080, 0.068, 0.086),
    "height": (0.035, 0.028, 0.045),
    "base": (0.85, 0.78, 0.92),
    "handle_length": (0.115, 0.100, 0.120),
    "handle_tilt": (0.20, 0.10, 0.30),
    "handle_width": (0.022, 0.018, 0.026),
    "handle_thickness": (0.012, 0.010, 0.015),
    "wall": (0.003, 0.0025, 0.0035),
    "floor": (0.004, 0.0035, 0.005),
}


def _spray_bottle(p: dict) -> list[tuple[str, trimesh.Trimesh]]:
    r, hb, rn, ln = p["radius"], p["body_height"], p["neck_radius"], p["neck_length"]
    a = np.linspace(0.0, np.pi / 2.0, 5)[1:]
    fr, fz = fillet_profile(r, hb, 0.006)
    fr, fz = fr[:5], fz[:5]
    shoulder = hb - 0.02
    sr = rn * 1.2 + (r - rn * 1.2) * np.cos(a)
    sz = shoulder + 0.02 * np.sin(a)
    body = revolve(np.concatenate([fr, [r], sr]), np.concatenate([fz, [shoulder], sz]))
    neck = revolve(np.array([rn, rn]), np.array([hb - 0.006, hb + ln]))
    hl, hw, hh = p["head_length"], p["head_width"], p["head_height"]
    head = rounded_box([hl, hw, hh], 0.006)
    head = transformed(head, translation=(-p["head_forward"] * hl, 0.0, hb + ln + hh / 2.0 - 0.004))
    return [("body", body), ("neck", neck), ("head", head)]


_SPRAY_BOTTLE: _Family = {
    "radius": (0.034, 0.029, 0.039),
    "body_height": (0.150, 0.120, 0.175),
    "neck_radius": (0.0140, 0.012, 0.016),
    "neck_length": (0.024, 0.018, 0.032),
    "head_length": (0.060, 0.050, 0.072),
    "head_width": (0.030, 0.026, 0.034),
    "head_height": (0.045, 0.038, 0.052),
    "head_forward": (0.20, 0.12, 0.28),
}


_BUILDERS: dict[str, tuple[Callable[[dict], list], _Family]] = {
    "mug": (_mug, _MUG),
    "bottle": (_bottle, _BOTTLE),
    "sponge": (_sponge, _SPONGE),
    "remote": (_remote, _REMOTE),
    "nunchuck": (_nunchuck, _NUNCHUCK),
    "ladle": (_ladle, _LADLE),
    "jug": (_jug, _JUG),
    "hammer": (_hammer, _HAMMER),
    "pan": (_pan, _PAN),
    "cup": (_cup, _CUP),
    "spray_bottle": (_spray_bottle, _SPRAY_BOTTLE),
}

#: Densities (kg/m^3) of the categories modelled as the thin shells they are: a ceramic mug, cup and
#: jug (2,300), an aluminium pan (2,700). The canonical mug weighs 247 g, the cup 119 g, the jug 676 g
#: and the pan 343 g (a solid body at the scene's default 500 kg/m^3 stands in for the hollow rest).
MATERIAL_DENSITY: dict[str, float] = {"mug": 2300.0, "cup": 2300.0, "jug": 2300.0, "pan": 2700.0}

#: Names of the built-in categories.
CATEGORIES: tuple[str, ...] = tuple(_BUILDERS)

#: Named object sets: ``daily`` is every category.
OBJECT_SETS: dict[str, tuple[str, ...]] = {"daily": CATEGORIES}


# --------------------------------------------------------------------------------------------------
# Construction
# --------------------------------------------------------------------------------------------------


def variant_rng(category: str, variant: int) -> np.random.Generator:
    """The generator of a variant's parameters, seeded stably by ``(category, variant)`` (CRC-32)."""
    return np.random.default_rng([zlib.crc32(category.encode("utf-8")), int(variant)])


def variant_parameters(category: str, variant: int) -> dict[str, float]:
    """Shape parameters of a variant: the canonical values for 0, uniform draws from the family else."""
    family = _BUILDERS[category][1]
    if variant == 0:
        return {k: v[0] for k, v in family.items()}
    rng = variant_rng(category, variant)
    draws = rng.random(len(family))
    return {k: lo + u * (hi - lo) for (k, (_, lo, hi)), u in zip(family.items(), draws, strict=True)}


def make_object(category: str, variant: int = 0) -> DailyObject:
    """Build a built-in object, deterministically.

    Args:
        category: one of :data:`CATEGORIES`.
        variant: 0 for the canonical shape, ``v > 0`` for a seeded variant.

    Raises:
        InputError: unknown category or a negative / non-integer variant.
    """
    if category not in _BUILDERS:
        raise InputError(f"unknown object category {category!r}; known: {', '.join(CATEGORIES)}")
    if isinstance(variant, bool) or not isinstance(variant, (int, np.integer)) or variant < 0:
        raise InputError(f"variant must be an integer >= 0 (0 = canonical shape); got {variant!r}")
    variant = int(variant)
    built = [
        (item[0], item[1], item[2] if len(item) > 2 else None)
        for item in _BUILDERS[category][0](variant_parameters(category, variant))
    ]
    parts = _at_rest(built)
    lo = np.min([m.vertices.min(axis=0) for _, m, _ in parts], axis=0)
    hi = np.max([m.vertices.max(axis=0) for _, m, _ in parts], axis=0)
    centre = (lo + hi) / 2.0
    out = []
    for name, m, hulls in parts:
        v = np.round((m.vertices - centre) / _VERTEX_GRID_M) * _VERTEX_GRID_M
        if hulls is not None:
            hulls = tuple(transformed(h, translation=-centre) for h in hulls)
        out.append(ObjectPart(name=name, mesh=trimesh.Trimesh(v, m.faces, process=False), hulls=hulls))
    return DailyObject(category=category, variant=variant, parts=tuple(out))


#: A modelled pose within this tilt (degrees) of its nearest stable resting pose is kept as modelled
#: (a rounded bottom rocks a few degrees in the simulation, and its faceted hull rests a few degrees off).
_REST_TILT_DEG = 10.0
#: Height band (m) above a hull's lowest point whose vertices are what it stands on.
_REST_SUPPORT_M = 0.001


def _at_rest(parts: list[tuple[str, trimesh.Trimesh, list | None]]) -> list[tuple]:
    """The parts (name, mesh, convex pieces or None) tilted, when needed, into the stable resting pose
    nearest to the modelled one.

    A simulated scene drops the object onto the table in its modelled pose; one that is not at rest
    there (a ladle modelled with its handle in the air) tips over before the hand arrives, away from
    where the sensors saw it. See :func:`rest_rotation`.
    """
    rot = rest_rotation([m for _, m, _ in parts])
    if rot is None:
        return parts
    return [
        (name, transformed(m, rot), None if hulls is None else [transformed(h, rot) for h in hulls])
        for name, m, hulls in parts
    ]


#: Most faces of the hull whose stable poses :func:`rest_rotation` finds: trimesh's search takes time
#: quadratic in them (1.5 s for the 4,800 faces of a real sphere mesh, hours for a 300,000-face scan).
_REST_HULL_FACES = 6000


def _one_per_cell(v: np.ndarray, cells: int) -> np.ndarray:
    """One point of ``v`` per cell of a grid of ``cells`` over its largest extent: the one farthest from
    the centroid (a hull through them shrinks least)."""
    lo, span = v.min(axis=0), float(np.ptp(v, axis=0).max()) or 1.0
    key = np.floor((v - lo) * (cells / span)).astype(np.int64) @ np.array([1, cells + 1, (cells + 1) ** 2])
    order = np.lexsort((-np.linalg.norm(v - v.mean(axis=0), axis=1), key))
    return v[order[np.r_[True, key[order][1:] != key[order][:-1]]]]


def _coarse_hull(vertices: np.ndarray) -> trimesh.Trimesh:
    """The convex hull of ``vertices``; one with more than :data:`_REST_HULL_FACES` faces (a smooth
    dense scan) is remade through one of its vertices per cell of a grid, coarsened until it has fewer."""
    hull = trimesh.convex.convex_hull(vertices)
    cells = 128
    while len(hull.faces) > _REST_HULL_FACES and cells > 4:
        cells //= 2
        hull = trimesh.convex.convex_hull(_one_per_cell(hull.vertices, cells))
    return hull


def stands_as_modelled(hull: trimesh.Trimesh, com: np.ndarray, band: float = _REST_SUPPORT_M) -> bool:
    """Whether a convex hull on a table in its modelled pose holds still: its centre of mass ``com``
    (3,) lies over the polygon of the hull's vertices within ``band`` (m) of its lowest point (a sphere's
    or a rounded bottom's small disc, a box's face). One point or an edge (a spoon on its bowl's
    bottom, a banana on its belly) stands on nothing."""
    from scipy.spatial import ConvexHull, QhullError

    v = np.asarray(hull.vertices)
    low = v[v[:, 2] <= v[:, 2].min() + band, :2]
    if len(low) < 3:
        return False
    try:
        eq = ConvexHull(low).equations
    except QhullError:  # collinear: an edge
        return False
    return bool((eq[:, :2] @ np.asarray(com)[:2] + eq[:, 2]).max() <= 0.0)


def rest_rotation(meshes: Sequence[trimesh.Trimesh], *, standing: bool = False) -> np.ndarray | None:
    """The (3, 3) tilt that puts meshes (one object's parts) into the stable resting pose nearest to
    their modelled one, or None when they rest as modelled (within :data:`_REST_TILT_DEG`, and with
    ``standing`` also standing as modelled: :func:`stands_as_modelled`).

    The resting poses are those of the parts' convex hull about their volume-weighted centre of mass
    (trimesh's quasi-static stable poses; a mesh that does not close is weighed as its hull); the
    nearest is the one whose up direction is closest to +z, and the tilt onto it turns about a
    horizontal axis (no yaw). ``standing`` catches the few degrees the angle lets through that a long
    object turns by at its far end: a spoon modelled flat, its handle's end 5 mm above the table,
    tips 1.9 deg onto it in the simulation, and its handle drops 3 mm under the pads.
    """
    hull = _coarse_hull(np.vstack([m.vertices for m in meshes]))
    solid = [m if m.is_watertight else m.convex_hull for m in meshes]
    vols = np.array([abs(m.volume) for m in solid])
    com = (vols[:, None] * np.array([m.center_mass for m in solid])).sum(axis=0) / max(vols.sum(), 1e-18)
    transforms, _ = hull.compute_stable_poses(center_mass=com, n_samples=1, threshold=0.0)
    ups = np.array([t[:3, :3].T @ [0.0, 0.0, 1.0] for t in transforms])  # modelled-frame up of each pose
    up = ups[np.argmax(ups[:, 2])]
    tilt = float(np.degrees(np.arccos(np.clip(up[2], -1.0, 1.0))))
    if tilt <= _REST_TILT_DEG and (not standing or tilt < 1e-6 or stands_as_modelled(hull, com)):
        return None
    axis = np.cross(up, [0.0, 0.0, 1.0])
    return trimesh.transformations.rotation_matrix(np.radians(tilt), axis / np.linalg.norm(axis))[:3, :3]


def parse_object_name(name: str) -> tuple[str, int]:
    """``"mug"`` -> ("mug", 0); a variant as its name ``"mug_v3"`` or as ``"mug/3"`` -> ("mug", 3).

    Raises:
        InputError: an unknown category, or a variant that is not an integer >= 0.
    """
    text = str(name).strip()
    category, variant = text, "0"
    if "/" in text:
        category, _, variant = text.partition("/")
    elif "_v" in text and text.rpartition("_v")[2].isdigit():
        category, _, variant = text.rpartition("_v")
    if category not in _BUILDERS:
        raise InputError(f"unknown object {name!r}; built-in categories: {', '.join(CATEGORIES)}")
    if not variant.isdigit():
        raise InputError(f"object {name!r}: the variant must be an integer >= 0, e.g. 'mug_v2' or 'mug/2'")
    return category, int(variant)


def object_set(name: str = "daily", variants: int | Sequence[int] = (0,)) -> list[DailyObject]:
    """All objects of a named set, for the given variants.

    Args:
        name: set name, one of :data:`OBJECT_SETS` (``"daily"``).
        variants: an int ``n`` for variants ``0 .. n-1``, or a sequence of variant numbers.

    Returns:
        Objects ordered by category, then variant.

    Raises:
        InputError: unknown set name or bad variants.
    """
    if name not in OBJECT_SETS:
        raise InputError(f"unknown object set {name!r}; known: {', '.join(OBJECT_SETS)}")
    if isinstance(variants, (int, np.integer)) and not isinstance(variants, bool):
        if variants < 1:
            raise InputError(f"variants as a count must be >= 1; got {variants}")
        numbers = list(range(int(variants)))
    else:
        try:
            numbers = [v for v in variants]
        except TypeError:
            raise InputError(
                f"variants must be an int count or a sequence of ints; got {variants!r}"
            ) from None
    return [make_object(c, v) for c in OBJECT_SETS[name] for v in numbers]


# --------------------------------------------------------------------------------------------------
# Union with face provenance, shipped canonical meshes
# --------------------------------------------------------------------------------------------------


def _union_with_labels(meshes: Sequence[trimesh.Trimesh]) -> tuple[trimesh.Trimesh, np.ndarray]:
    """Boolean union (manifold3d) of watertight meshes, and the (F,) index of the input each face is from."""
    import manifold3d

    solids = []
    ids = {}
    for i, m in enumerate(meshes):
        mm = manifold3d.Mesh64(
            vert_properties=np.ascontiguousarray(m.vertices, dtype=np.float64),
            tri_verts=np.ascontiguousarray(m.faces, dtype=np.uint64),
        )
        solid = manifold3d.Manifold(mm).as_original()
        if solid.status() != manifold3d.Error.NoError or solid.is_empty():
            raise MeshError(f"part {i} is not a valid manifold solid ({solid.status()})")
        solids.append(solid)
        ids[solid.original_id()] = i
    result = (
        manifold3d.Manifold.batch_boolean(solids, manifold3d.OpType.Add) if len(solids) > 1 else solids[0]
    )
    out = result.to_mesh64()
    faces = np.asarray(out.tri_verts, dtype=np.int64)
    verts = np.asarray(out.vert_properties, dtype=np.float64)[:, :3]
    labels = np.zeros(len(faces), dtype=np.int64)
    run_index = np.asarray(out.run_index, dtype=np.int64) // 3
    for k, oid in enumerate(np.asarray(out.run_original_id)):
        labels[run_index[k] : run_index[k + 1]] = ids[int(oid)]
    mesh = trimesh.Trimesh(verts, faces, process=False)
    return mesh, labels


#: Bump when a builder's geometry changes without a change of its canonical parameters.
_GEOMETRY_VERSION = 1
#: Categories whose geometry changed since version 1, with their own version (2: the ladle is tilted into
#: its resting pose by ``_at_rest``; the containers are open thin-walled shells); a version bump
#: invalidates only these shipped meshes and hulls.
_CATEGORY_GEOMETRY_VERSION = {"ladle": 2, "mug": 2, "cup": 2, "jug": 2, "pan": 2}


def _fingerprint(category: str) -> str:
    """What a shipped canonical mesh was generated from: builder version, parameters and parts."""
    params = {k: float(v) for k, v in variant_parameters(category, 0).items()}
    version = _CATEGORY_GEOMETRY_VERSION.get(category, _GEOMETRY_VERSION)
    text = json.dumps({"v": version, "category": category, "params": params}, sort_keys=True)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:16]


def _load_shipped(obj: DailyObject) -> tuple[trimesh.Trimesh, np.ndarray] | None:
    """The shipped union of a canonical object, or None when absent or generated from other parameters."""
    path = ASSET_DIR / f"{obj.category}.npz"
    if not path.is_file():
        return None
    with np.load(path, allow_pickle=False) as z:
        if str(z["fingerprint"]) != _fingerprint(obj.category):
            return None  # stale: the parameters changed since it was written; regenerate with write_assets
        verts, faces, labels = z["vertices"].astype(np.float64), z["faces"].astype(np.int64), z["face_labels"]
    if labels.max(initial=0) >= len(obj.parts):
        raise MeshError(f"{path}: shipped labels do not match the parts of {obj.category!r}; regenerate it")
    return trimesh.Trimesh(verts, faces, process=False), labels.astype(np.int64)


def write_assets(directory: Path = ASSET_DIR) -> list[Path]:
    """Generate the canonical union of every category and write ``<category>.npz`` into ``directory``."""
    directory.mkdir(parents=True, exist_ok=True)
    paths = []
    for category in CATEGORIES:
        obj = make_object(category, 0)
        mesh, labels = _union_with_labels([p.mesh for p in obj.parts])
        path = directory / f"{category}.npz"
        np.savez_compressed(
            path,
            vertices=mesh.vertices,
            faces=mesh.faces.astype(np.int32),
            face_labels=labels.astype(np.int8),
            fingerprint=np.array(_fingerprint(category)),
        )
        paths.append(path)
    return paths


# --------------------------------------------------------------------------------------------------
# Nearest-part queries
# --------------------------------------------------------------------------------------------------


def _candidate_tree(mesh: trimesh.Trimesh, spacing: float = 0.002) -> tuple[cKDTree, np.ndarray, np.ndarray]:
    """KD-tree of surface samples (vertices, centroids and a regular-ish area sampling) tagged by face."""
    tri = mesh.triangles
    n_extra = int(np.ceil(mesh.area / spacing**2))
    rng = np.random.default_rng(0)  # fixed: only the candidate set depends on it, not the distances
    faces_extra, pts_extra = sample_surface(mesh, n_extra, rng)
    pts = np.vstack([tri.reshape(-1, 3), tri.mean(axis=1), pts_extra])
    face = np.concatenate([np.repeat(np.arange(len(tri)), 3), np.arange(len(tri)), faces_extra])
    return cKDTree(pts), face, tri


def _surface_distance(tree_data: tuple[cKDTree, np.ndarray, np.ndarray], points: np.ndarray, k: int = 8):
    """(N,) distance from points to a mesh surface: exact over the triangles of the k nearest samples."""
    tree, face, tri = tree_data
    _, idx = tree.query(points, k=k)
    cand = face[idx]  # (N, k)
    closest = trimesh.triangles.closest_point(tri[cand.ravel()], np.repeat(points, k, axis=0))
    d = np.linalg.norm(closest - np.repeat(points, k, axis=0), axis=1).reshape(-1, k)
    return d.min(axis=1)


def sample_surface(mesh: trimesh.Trimesh, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Area-uniform samples of a mesh surface.

    Args:
        mesh: triangle mesh, metres.
        n: number of samples.
        rng: the generator to draw from.

    Returns:
        (n,) int face index of each sample and (n, 3) float64 sample points, metres.
    """
    area = mesh.area_faces
    cdf = np.cumsum(area)
    face = np.minimum(np.searchsorted(cdf, rng.random(n) * cdf[-1], side="right"), len(area) - 1)
    u = rng.random((n, 2))
    su = np.sqrt(u[:, 0])
    w = np.stack([1.0 - su, su * (1.0 - u[:, 1]), su * u[:, 1]], axis=1)
    tri = mesh.triangles[face]
    return face, np.einsum("nk,nkd->nd", w, tri)


if __name__ == "__main__":  # python -m sim.objects: regenerate the shipped canonical meshes
    for written in write_assets():
        print(written)
