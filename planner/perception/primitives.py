"""Primitive classes ("geons") named from fitted superquadric parameters, and part descriptors.

The class is read off the shape exponents (ε1 shapes the profile along the local z axis, ε2 the
cross-section), the proportions of the semi-axes and the deformations. All thresholds are gathered in
:class:`PrimitiveThresholds` so they can be seen and changed in one place.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planner.perception.model import PartDescriptor

__all__ = ["PRIMITIVES", "PrimitiveThresholds", "classify_primitive", "describe_parts", "equivalent_scale"]

#: Every class name :func:`classify_primitive` can return.
PRIMITIVES = (
    "sphere",
    "ellipsoid",
    "cylinder",
    "box",
    "flat_box",
    "tapered_cylinder",
    "tapered_box",
    "bent_cylinder",
    "bent_box",
)


@dataclass(frozen=True)
class PrimitiveThresholds:
    """Decision thresholds of :func:`classify_primitive` (dimensionless unless stated).

    Attributes:
        square_max: ε1 at or below this gives flat ends along the local z axis.
        round_min: ε2 in [round_min, 2 - round_min] gives a round cross-section.
        flat_ratio: smallest / middle semi-axis at or below this makes a "flat" part (the paper's plane).
        equal_ratio: smallest / largest semi-axis at or above this makes an ellipsoid a sphere.
        taper: |taper| at or above this counts as tapered.
        bend_angle: bending angle over the half-length, k·a3 in radians, at or above this counts as bent.
    """

    square_max: float = 0.55
    round_min: float = 0.55
    flat_ratio: float = 0.25
    equal_ratio: float = 0.8
    taper: float = 0.3
    bend_angle: float = 0.35


DEFAULT_THRESHOLDS = PrimitiveThresholds()


def classify_primitive(sq, thresholds: PrimitiveThresholds = DEFAULT_THRESHOLDS) -> str:
    """Name the primitive a fitted superquadric stands for.

    ε2 in [``round_min``, 2 - ``round_min``] gives a round cross-section (local xy; ε2 near 0 is a
    rectangle, near 2 a rhombus, both straight-edged), ε1 <= ``square_max`` flat ends along
    the local z axis: round and flat-ended is a cylinder, round all over an ellipsoid (a sphere when
    its axes are near equal), flat-sided a box. A part whose smallest semi-axis is under
    ``flat_ratio`` of its middle one is a flat box (the paper's plane); a stick, thin in two
    directions, is not flat. Bending and tapering qualify the
    class.

    Args:
        sq: a ``planner.Superquadric``.
        thresholds: decision thresholds.

    Returns:
        One of :data:`PRIMITIVES`.
    """
    t = thresholds
    a = equivalent_scale(sq, t)  # a rhombic twin's half-diagonals would read a slab as flat
    e1, e2 = (float(v) for v in sq.shape)
    taper = np.asarray(getattr(sq, "taper", np.zeros(2)), dtype=float)
    bend = np.asarray(getattr(sq, "bend", np.zeros(2)), dtype=float)
    bent = abs(bend[0]) * a[2] >= t.bend_angle
    tapered = bool(np.max(np.abs(taper)) >= t.taper)
    # eps2 near 1 is a curved (elliptic) cross-section; near 0 a rectangle, near 2 a rhombus (the
    # square rotated by 45 degrees: a fit may land on either twin): both straight-edged.
    round_cross = t.round_min <= e2 <= 2.0 - t.round_min
    flat_ends = e1 <= t.square_max
    a_sorted = np.sort(a)
    flatness = a_sorted[0] / a_sorted[1]
    ratio = a_sorted[0] / a_sorted[2]

    if bent:
        return "bent_cylinder" if round_cross else "bent_box"
    if flatness <= t.flat_ratio:
        return "flat_box"
    if round_cross and flat_ends:
        return "tapered_cylinder" if tapered else "cylinder"
    if round_cross:
        return "sphere" if ratio >= t.equal_ratio else "ellipsoid"
    return "tapered_box" if tapered else "box"


def equivalent_scale(sq, thresholds: PrimitiveThresholds = DEFAULT_THRESHOLDS) -> np.ndarray:
    """(3,) semi-axes, metres, with a rhombic cross-section read as the square it is.

    A cross-section with ε2 near 2 and near-equal semi-axes a1, a2 is a square turned by 45 degrees
    whose semi-axes are its half-diagonals; its twin (EMS's "switching") has half-sides
    ``a 2^((1 - ε2) / 2)``. Other shapes keep their semi-axes. So a cube's descriptor has three equal
    sizes whichever twin its fit chose.
    """
    a = np.asarray(sq.scale, dtype=float).copy()
    shape = getattr(sq, "shape", None)  # a bare box model (scale and volume only) keeps its sizes
    e2 = 1.0 if shape is None else float(shape[1])
    if e2 > 2.0 - thresholds.round_min and min(a[0], a[1]) >= 0.8 * max(a[0], a[1]):
        a[:2] = 0.5 * (a[0] + a[1]) * 2.0 ** (0.5 * (1.0 - e2))
    return a


def describe_parts(superquadrics, primitives, points_per_part) -> list[PartDescriptor]:
    """Descriptors of an object's parts, relative to the whole object.

    Args:
        superquadrics: one fitted superquadric per part.
        primitives: the class name of each part.
        points_per_part: (M_i, 3) arrays, metres; world z is up.

    Returns:
        One :class:`PartDescriptor` per part, in the same order.
    """
    all_points = np.concatenate(points_per_part, axis=0)
    z_lo, z_hi = all_points[:, 2].min(), all_points[:, 2].max()
    height = max(z_hi - z_lo, 1e-9)
    axis_xy = all_points[:, :2].mean(axis=0)
    # The horizontal span is read as a diameter about the vertical axis, so that turning the object
    # about z changes no descriptor.
    span_xy = max(2.0 * float(np.max(np.linalg.norm(all_points[:, :2] - axis_xy, axis=1))), 1e-9)
    volumes = np.array([sq.volume() for sq in superquadrics], dtype=float)
    total = max(volumes.sum(), 1e-18)
    out = []
    for sq, prim, pts, vol in zip(superquadrics, primitives, points_per_part, volumes, strict=True):
        centre = pts.mean(axis=0)
        out.append(
            PartDescriptor(
                primitive=prim,
                size=np.sort(equivalent_scale(sq))[::-1].copy(),
                height=float((centre[2] - z_lo) / height),
                radial=float(np.linalg.norm(centre[:2] - axis_xy) / span_xy),
                volume_fraction=float(vol / total),
            )
        )
    return out
