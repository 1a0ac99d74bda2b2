"""From contact pairs to hand poses: approach directions, grasp types, pad placement, collisions.

Each contact pair fixes the closing axis x (p -> q) and the grasp centre between the contacts; the
approach direction z turns about x (``n_approaches`` angles, the first straight from above where x
allows it). The grasp frame's origin goes where the pads, closed to the pair's width, sit on the
contacts (a four-bar gripper's pads rise as they close: ``GripperSpec.pad_center_z``), then slides
along z by a fraction of the pad's height when the centred placement collides (toward the pad tips
first: away from the table and the palm).

A candidate is dropped when the hand would pass through the object or the table: the *whole*
perceived object's points (every part, not only the grasped one) inside the hand's boxes at the grasp
(fingers closed to the width plus a clearance), inside the hand's boxes in its pre-grasp shape (pads
``pregrasp_margin`` wider than the grasp, as the executor opens them) swept back along the approach by
``backoff`` (the executor's pre-grasp distance), or inside the pads' closing path short of the
contacts (the pads would meet the object there first); or any of those boxes below the support plane.
From camera views, the other parts' surface that no camera saw counts as points too
(``SynthesisOptions.unseen_surface``). A few points are tolerated (outliers). Everything is
vectorised over candidates.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from planner.errors import InputError
from planner.grasping.contacts import ContactPairs
from planner.grasping.gripper import GripperSpec

__all__ = [
    "SynthesisOptions",
    "Candidates",
    "approach_candidates",
    "collision_free",
    "grasp_types_of",
    "voxel_thin",
    "smoothed_points",
    "best_collision_free",
    "pregrasp_opening",
    "pad_slides",
]

_UP = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class SynthesisOptions:
    """Settings of candidate synthesis (metres, radians).

    Attributes:
        n_samples: surface samples on the part (each may give an antipodal pair).
        n_approaches: approach directions about each contact line.
        width_margin: room left on each side at the widest opening: widths up to
            ``max_opening - 2 width_margin`` are accepted. 2 mm (it was 4): an 80 mm torus fits the
            2F-85's 85 mm. Chosen on ``bench_grasp`` over the real meshes, lift, whose set of objects
            is fixed by its own 4 mm (``bench_grasp.SET_MARGIN``): 4 / 2 mm lifted 0.876 / 0.905
            (laser), 0.848 / 0.886 (laser, ``--seed 1``), 0.800 / 0.809 and 0.752 / 0.762 (one depth view,
            seeds 0 and 1); the daily
            set, where it was not chosen, 0.980 / 0.950 / 0.879 -> 0.980 / 0.970 / 0.889.
        clearance: free space kept between the hand and the object beside the contacts.
        table_clearance: how far above the support plane every box of the hand must stay. 0: the
            fingertips may graze the table, as a parallel gripper's do when it pinches a flat object
            off it (a lying flute, a knife, a toothbrush: 12-17 mm tall, their contacts 6-8 mm up).
            Chosen on ``bench_grasp`` over the real meshes, lift, one depth view and laser: 3, 1 and
            0 mm lifted 0.743 / 0.857, 0.781 / 0.876 and 0.800 / 0.886. (The lowest point of a laser
            cloud, the default support, lies 2-3 mm below the true table: its noise.)
        backoff: how far back along the approach the open hand's path is checked (the executor's
            pre-grasp distance).
        pregrasp_margin: the hand approaches with its pads this much farther apart than the grasp's
            width (capped at its widest), and closes from there: ``Grasp.opening``, what the executor
            opens the hand to; None: it approaches fully open. The open hand's path and the pads'
            closing path are checked at that opening. Fully open, the finger that goes into a ring's
            hole reached the ring's far side, and near anything beside the part the hand found no
            room. Too small a margin and the pads land on an object wider than its fit. Chosen on
            ``bench_grasp`` over the real meshes, lift, one depth view (run seeds 0 / 1): fully
            open 0.800 / 0.752, margins of 10, 20, 30 and 40 mm 0.686 / -, 0.809 / 0.762,
            0.829 / 0.809 and 0.819 / 0.800; laser 0.914 fully open, 0.943 at 20 mm, 0.952 at 30.
        max_points_in_hand: points tolerated inside the hand's boxes (sensor outliers).
        top_deg: an approach within this angle of straight down is a top grasp.
        side_deg: an approach within this angle of horizontal is a side grasp.
        below_deg: approaches from more than this angle below horizontal are not generated.
        pad_slides: pad placements tried, in order of preference, as fractions of the pad height along
            +z (0: the contacts at the pads' centre; 0.4: a tenth of the pad height from the tips).
        tip_margin: a pad so long that the last of ``pad_slides`` leaves more than this (m) between
            the contacts and its tip is also tried with the contacts this far from the tip (a long
            finger's tip grasp: the UMI's 156 mm pads, whose 0.4 is 16 mm short of the tip; the
            2F-85's 37.5 mm pads, 3.75 mm, are not); None: ``pad_slides`` alone. See :func:`pad_slides`.
        table_tip: where every candidate on a part would put the hand through the table (a flat
            thing: a 6 mm wrench, whose contacts lie closer to the table than ``tip_margin``), each
            (pair, approach) from above is also tried with its pads slid so that the hand's lowest
            box rests on the table (at ``table_clearance``), where that leaves at least this much
            (m) between the contacts and the pads' tips: the fingertips pinch it off the table; 0:
            off. One depth view's table is the true one (a laser cloud's lowest point lies 2-3 mm
            below it), and its flat parts came out with no grasp.
        handle_width_ratio: a grasp on a handle-like part is a handle grasp when its width is at most this
            times the part's middle diameter (it closes across the thin section, not along the part).
        voxel: the object's points are thinned to one per cell of this size for the collision test.
        from_points: where a part's superquadric gives no grasp, look for contact pairs on its points.
        contact_support: a contact farther than this from every observed point of the object is on a
            surface the superquadric claims and nothing showed (a fit reaching past the points): its
            pair is dropped; with sensor origins (depth cameras) only where a camera saw through it,
            since the back of a one-view object is unseen and a grasp's far contact lies there.
        jaw_depth: with sensor origins, a pair read off the points wider than this is kept only
            where, this far out along each contact's outward normal, a pad would be outside the part's
            superquadric or where a camera saw through (the parity the pairs take their inward side
            from fails where one view leaves the cloud open: ``planner.grasping.plan._jaws_outside``);
            0: not checked.
        rim_wall: with sensor origins, where neither the superquadric nor the points give a grasp,
            pinches across the wall just below the object's top are tried, the wall assumed this thick
            behind the seen side (:func:`planner.grasping.contacts.rim_pairs`: one view of an open
            container shows each wall from one side only); 0: not tried.
        noise_clearance: where this many times the cloud's noise (its standard deviation, from the
            best-fitted part's median distance to its superquadric: ``planner.grasping.plan.cloud_noise``)
            exceeds ``clearance``, synthesis reads the cloud smoothed (:func:`smoothed_points`), and
            the hand's clearance is at least this many times the noise left in it; 0: off. A noisy
            cloud's points scatter into the pads' boxes beside every contact: an in-hand
            exploration's 3 mm noise left 40 of 105 real-mesh trials with no grasp at a 3 mm
            clearance, 19 at 2.5 noise widths, 4 with the cloud smoothed (``bench_grasp --sensor
            inhand``).
        unseen_surface: with sensor origins (depth cameras), the hand also keeps clear of the
            surface the other parts' superquadrics put where the cameras saw neither points nor free
            space (``planner.grasping.plan.unseen_surface``): a mushroom's cap seen from above hides
            its underside, and fingers closing on the stem would rise into it.
        rings: where the object's points form a ring around a through-hole
            (:func:`planner.grasping.contacts.ring_frame`), pinches across its tube (one jaw in the
            hole) and, where it fits the opening, across the whole ring are tried before anything
            else: a ring's superquadrics are a disc over the hole and pieces of the tube, and one
            camera view shows the tube's inner wall on the far side only.
    """

    n_samples: int = 400
    n_approaches: int = 12
    width_margin: float = 0.002
    clearance: float = 0.003
    table_clearance: float = 0.0
    backoff: float = 0.06
    pregrasp_margin: float | None = 0.03
    max_points_in_hand: int = 2
    top_deg: float = 45.0
    side_deg: float = 45.0
    below_deg: float = 30.0
    pad_slides: tuple[float, ...] = (0.0, 0.15, -0.15, 0.3, -0.3, 0.4)
    tip_margin: float | None = 0.004
    table_tip: float = 0.0015
    handle_width_ratio: float = 1.2
    voxel: float = 0.004
    contact_support: float = 0.008
    from_points: bool = True
    jaw_depth: float = 0.012
    rim_wall: float = 0.006
    rings: bool = True
    noise_clearance: float = 2.5
    unseen_surface: bool = True

    def __post_init__(self) -> None:
        if self.n_samples < 1 or self.n_approaches < 1 or self.max_points_in_hand < 0:
            raise InputError("n_samples and n_approaches must be >= 1, max_points_in_hand >= 0")
        lengths = ("width_margin", "clearance", "table_clearance", "backoff", "voxel", "contact_support",
                   "noise_clearance", "jaw_depth", "table_tip")  # fmt: skip
        for name in (*lengths, "rim_wall"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise InputError(f"SynthesisOptions.{name} must be a finite length >= 0 m; got {v}")
        m = self.pregrasp_margin
        if m is not None and (
            isinstance(m, bool)
            or not isinstance(m, int | float | np.integer | np.floating)
            or not (np.isfinite(m) and m >= 0)
        ):
            raise InputError(
                f"SynthesisOptions.pregrasp_margin must be a finite length >= 0 m or None; got {m!r}"
            )
        if not self.pad_slides or any(abs(s) >= 0.5 for s in self.pad_slides):
            raise InputError("SynthesisOptions.pad_slides must be fractions of the pad height in (-0.5, 0.5)")
        t = self.tip_margin
        if t is not None and (isinstance(t, bool) or not isinstance(t, int | float | np.number) or not t > 0):
            raise InputError(f"SynthesisOptions.tip_margin must be a length > 0 m or None; got {t!r}")


@dataclass(frozen=True)
class Candidates:
    """Grasp candidates (object frame, metres).

    Attributes:
        origin: (G, 3) grasp frame origins. rotation: (G, 3, 3) columns x (closing), y, z (approach).
        pair: (G,) index of each candidate's contact pair. angle: (G,) index of its approach angle.
        width: (G,) contact width. slide: (G,) pad placement (fraction of the pad height).
        types: (G, 3) bool, which of the grasp types (``planner.learning.GRASP_TYPES``: top, side,
            handle) the candidate is.
    """

    origin: np.ndarray
    rotation: np.ndarray
    pair: np.ndarray
    angle: np.ndarray
    width: np.ndarray
    slide: np.ndarray
    types: np.ndarray

    def __len__(self) -> int:
        return len(self.origin)

    def select(self, mask) -> Candidates:
        return Candidates(
            self.origin[mask], self.rotation[mask], self.pair[mask], self.angle[mask], self.width[mask],
            self.slide[mask], self.types[mask],
        )  # fmt: skip


def _approach_basis(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors (N, 3) spanning the plane normal to each x: the first as close to straight
    down as x allows (any horizontal direction when x is vertical), the second x times the first."""
    down = -_UP - (x @ -_UP)[:, None] * x
    norm = np.linalg.norm(down, axis=1)
    vertical = norm < 1e-6
    if vertical.any():  # x vertical: start from a horizontal direction
        h = np.cross(x[vertical], [1.0, 0.0, 0.0])
        h[np.linalg.norm(h, axis=1) < 1e-6] = [0.0, 1.0, 0.0]
        down[vertical] = h
        norm[vertical] = np.linalg.norm(h, axis=1)
    a = down / norm[:, None]
    return a, np.cross(x, a)


def grasp_types_of(
    approach: np.ndarray, width: np.ndarray, handle_like: bool, part_diameter: float, opts: SynthesisOptions
) -> np.ndarray:
    """(G, 3) bool membership of each grasp in :data:`GRASP_TYPES`.

    Top: the approach within ``top_deg`` of straight down. Side: within ``side_deg`` of horizontal.
    Handle: on a handle-like part (see ``planner.grasping.plan``: a smaller part, or an elongated one),
    closing across its thin section (width at most ``handle_width_ratio`` times the part's middle
    diameter), from any approach not from below.
    """
    elevation = np.degrees(np.arcsin(np.clip(-approach[:, 2], -1.0, 1.0)))  # 90: straight down
    top = elevation >= 90.0 - opts.top_deg
    side = np.abs(elevation) <= opts.side_deg
    handle = np.full(len(approach), bool(handle_like)) & (width <= opts.handle_width_ratio * part_diameter)
    handle &= elevation >= -opts.side_deg
    return np.column_stack([top, side, handle])


def approach_candidates(
    pairs: ContactPairs,
    spec: GripperSpec,
    support_z: float,
    *,
    handle_like: bool,
    part_diameter: float,
    opts: SynthesisOptions,
) -> Candidates:
    """Every (pair, approach angle, pad slide) candidate whose hand stays above the support plane,
    before the test against the object's points.

    Args:
        pairs: contact pairs on the part.
        spec: the gripper.
        support_z: height of the support plane, m.
        handle_like: the part may be held as a handle (see :func:`grasp_types_of`).
        part_diameter: twice the part's middle semi-axis, m.
        opts: synthesis settings.
    """
    slides = pad_slides(spec, opts)
    n, a_count, s_count = len(pairs), opts.n_approaches, len(slides)
    x = pairs.axis
    a, b = _approach_basis(x)
    theta = 2.0 * np.pi * np.arange(a_count) / a_count
    z = np.cos(theta)[None, :, None] * a[:, None] + np.sin(theta)[None, :, None] * b[:, None]  # (n, A, 3)
    xx = np.broadcast_to(x[:, None], z.shape)
    rot = np.stack([xx, np.cross(z, xx), z], axis=-1)  # columns x, y = z cross x, z
    width = np.broadcast_to(pairs.width[:, None], (n, a_count))
    pad_z = spec.pad_center_z(width)  # (n, A)
    offset = (
        pad_z[..., None] + slides[None, None, :] * spec.pad_size[2]
    )  # (n, A, S): contacts' z in the frame
    origin = pairs.center[:, None, None, :] - offset[..., None] * z[:, :, None, :]
    shape = (n, a_count, s_count)
    cand = Candidates(
        origin=origin.reshape(-1, 3),
        rotation=np.broadcast_to(rot[:, :, None], shape + (3, 3)).reshape(-1, 3, 3),
        pair=np.broadcast_to(np.arange(n)[:, None, None], shape).reshape(-1),
        angle=np.broadcast_to(np.arange(a_count)[None, :, None], shape).reshape(-1),
        width=np.broadcast_to(width[..., None], shape).reshape(-1),
        slide=np.broadcast_to(slides, shape).reshape(-1),
        types=np.zeros((n * a_count * s_count, 3), dtype=bool),
    )
    approach = cand.rotation[:, :, 2]
    types = grasp_types_of(approach, cand.width, handle_like, part_diameter, opts)
    keep = np.degrees(np.arcsin(np.clip(-approach[:, 2], -1.0, 1.0))) >= -opts.below_deg
    cand = Candidates(
        cand.origin, cand.rotation, cand.pair, cand.angle, cand.width, cand.slide, types
    ).select(keep)
    # the boxes depend on the width alone and a pad slide moves them along the approach: the lowest
    # corner of each (pair, approach) is computed once, and each slide adds its origin's height
    boxes = _hand_box_sets(spec, pairs.width, opts)  # (n, M, 2, 3)
    rz = rot[:, :, 2, :]  # (n, A, 3): object-frame height of grasp-frame coordinates
    low = (
        np.minimum(rz[:, :, None, :] * boxes[:, None, :, 0, :], rz[:, :, None, :] * boxes[:, None, :, 1, :])
        .sum(axis=3)
        .min(axis=2)
    )  # (n, A)
    floor = support_z + opts.table_clearance
    above = cand.origin[:, 2] + low[cand.pair, cand.angle] >= floor
    if above.any() or opts.table_tip <= 0.0:
        return cand.select(above)
    return _on_table(pairs, spec, opts, rot, pad_z, low, floor, handle_like, part_diameter)


def _on_table(pairs, spec, opts, rot, pad_z, low, floor, handle_like, part_diameter) -> Candidates:
    """One candidate per (pair, approach) from above whose pads slide so that the hand's lowest box
    rests on the table (``floor``), where the contacts stay ``opts.table_tip`` from the tips
    (:attr:`SynthesisOptions.table_tip`); ``rot``, ``pad_z``, ``low``: (n, A) of
    :func:`approach_candidates`, at no slide."""
    z = rot[:, :, :, 2]  # (n, A, 3) approaches
    rise = -z[..., 2] * spec.pad_size[2]  # how much a unit of slide raises the hand
    at_zero = pairs.center[:, None, 2] - pad_z * z[..., 2]  # the origin's height at no slide
    with np.errstate(divide="ignore", invalid="ignore"):
        slide = (floor - low - at_zero) / rise
    most = 0.5 - opts.table_tip / spec.pad_size[2]
    ok = (rise > 0.0) & (slide <= most) & (slide >= 0.0)
    ok &= np.degrees(np.arcsin(np.clip(-z[..., 2], -1.0, 1.0))) >= -opts.below_deg
    i, j = np.nonzero(ok)
    s = slide[i, j] + 1e-9  # on the table, not a rounding below it
    origin = pairs.center[i] - (pad_z[i, j] + s * spec.pad_size[2])[:, None] * z[i, j]
    width = pairs.width[i]
    types = grasp_types_of(z[i, j], width, handle_like, part_diameter, opts)
    return Candidates(origin, rot[i, j], i, j, width, s, types)


def pad_slides(spec: GripperSpec, opts: SynthesisOptions) -> np.ndarray:
    """(S,) the pad placements tried, fractions of the pad height along +z in order of preference:
    ``opts.pad_slides``, then, where the pad is so long that the last of them leaves more than
    ``opts.tip_margin`` between the contacts and the tip, the contacts ``tip_margin`` from the tip."""
    slides = [float(v) for v in opts.pad_slides]
    if opts.tip_margin is not None:
        tip = 0.5 - float(opts.tip_margin) / float(spec.pad_size[2])
        if tip > max(slides):
            slides.append(tip)
    return np.asarray(slides, dtype=np.float64)


def pregrasp_opening(spec: GripperSpec, width, opts: SynthesisOptions) -> np.ndarray:
    """The opening between the pads the hand approaches a grasp of ``width`` with, m (same shape)."""
    width = np.asarray(width, dtype=np.float64)
    if opts.pregrasp_margin is None:
        return np.full(width.shape, spec.max_opening)
    return np.minimum(width + opts.pregrasp_margin, spec.max_opening)


def _hand_box_sets(spec: GripperSpec, width: np.ndarray, opts: SynthesisOptions) -> np.ndarray:
    """(G, M, 2, 3) the boxes checked for each candidate, grasp frame: the fingers at the grasp, the
    hand in its pre-grasp shape (palm included) swept back along the approach, and each pad's closing
    path from there to just short of its contact."""
    n_palm = len(spec.palm_boxes)
    grasp = spec.hand_boxes(width + 2.0 * opts.clearance)[:, :-n_palm]  # the palm is in the sweep
    opening = pregrasp_opening(spec, width, opts)
    sweep = spec.hand_boxes(opening).copy()
    sweep[..., 0, 2] -= opts.backoff
    pad_open = spec.finger_boxes_at(opening)[:, 0]
    pad_shut = spec.finger_boxes_at(width)[:, 0]
    path = np.stack(
        [np.minimum(pad_open[:, 0], pad_shut[:, 0]), np.maximum(pad_open[:, 1], pad_shut[:, 1])], axis=1
    )
    path[:, 0, 0] = 0.5 * width + opts.clearance  # from just outside the contact to the open pad
    path[:, 1, 0] = np.maximum(path[:, 1, 0], path[:, 0, 0])
    mirror = path.copy()
    mirror[:, 0, 0], mirror[:, 1, 0] = -path[:, 1, 0], -path[:, 0, 0]
    return np.concatenate([grasp, sweep, path[:, None], mirror[:, None]], axis=1)


def voxel_thin(points: np.ndarray, voxel: float, rng: np.random.Generator) -> np.ndarray:
    """One point per occupied cell of a ``voxel`` grid (all points when voxel is 0), in random order
    (the collision test stops at the first few points inside the hand: spread them). The grid is
    anchored at the cloud's lowest corner, so a moved cloud keeps the same cells."""
    if voxel > 0 and len(points):
        cells = np.floor((points - points.min(axis=0)) / voxel).astype(np.int64)
        span = cells.max(axis=0) + 1
        keys = (cells[:, 0] * span[1] + cells[:, 1]) * span[2] + cells[:, 2]  # one integer a cell
        _, first = np.unique(keys, return_index=True)
        points = points[first]
    return points[rng.permutation(len(points))]


def smoothed_points(points: np.ndarray, sigma: float, *, k: int = 48, spread: float = 2.0) -> np.ndarray:
    """``points`` (N, 3) with their noise averaged out: each point moved to the centroid of its ``k``
    nearest points along the directions in which those spread no more than ``spread`` times the
    noise ``sigma`` (m) (noise alone), and kept along the directions they span further (the surface).

    An in-hand exploration's points lie along strokes with 3 mm of noise, and a small neighbourhood
    is a ball of noise: its centroid is on the stroke, so on the surface. A dense scan's neighbourhood
    is a patch of surface: a point moves along its normal only. With ``sigma`` 0 nothing moves. Bias:
    a wall thinner than the noise is drawn to its middle."""
    points = np.asarray(points, dtype=np.float64)
    if sigma <= 0.0 or len(points) < 4:
        return points.copy()
    from scipy.spatial import cKDTree

    _, idx = cKDTree(points).query(points, min(k, len(points)))
    near = points[idx]  # (N, k, 3)
    centre = near.mean(axis=1)
    d = near - centre[:, None]
    spread2, axes = np.linalg.eigh(np.einsum("nki,nkj->nij", d, d) / idx.shape[1])
    along = np.einsum("ni,nij->nj", centre - points, axes) * (spread2 < (spread * sigma) ** 2)
    return points + np.einsum("nij,nj->ni", axes, along)


@njit(cache=True, nogil=True)
def _count_inside(points, origins, rotations, boxes, limit, out):  # pragma: no cover - compiled
    """out[g] = number of points inside any box of candidate g (stops counting past ``limit``).

    points (N, 3); origins (G, 3); rotations (G, 3, 3), columns the grasp frame's axes; boxes
    (G, M, 2, 3) in the grasp frame. A point outside the boxes' common bounding box skips the boxes.
    """
    n, g_count, m = points.shape[0], origins.shape[0], boxes.shape[1]
    for g in range(g_count):
        lo0, lo1, lo2 = boxes[g, 0, 0, 0], boxes[g, 0, 0, 1], boxes[g, 0, 0, 2]
        hi0, hi1, hi2 = boxes[g, 0, 1, 0], boxes[g, 0, 1, 1], boxes[g, 0, 1, 2]
        for b in range(1, m):
            lo0, lo1, lo2 = (
                min(lo0, boxes[g, b, 0, 0]),
                min(lo1, boxes[g, b, 0, 1]),
                min(lo2, boxes[g, b, 0, 2]),
            )
            hi0, hi1, hi2 = (
                max(hi0, boxes[g, b, 1, 0]),
                max(hi1, boxes[g, b, 1, 1]),
                max(hi2, boxes[g, b, 1, 2]),
            )
        count = 0
        for i in range(n):
            dx = points[i, 0] - origins[g, 0]
            dy = points[i, 1] - origins[g, 1]
            dz = points[i, 2] - origins[g, 2]
            x = dx * rotations[g, 0, 0] + dy * rotations[g, 1, 0] + dz * rotations[g, 2, 0]
            if x < lo0 or x > hi0:
                continue
            y = dx * rotations[g, 0, 1] + dy * rotations[g, 1, 1] + dz * rotations[g, 2, 1]
            if y < lo1 or y > hi1:
                continue
            z = dx * rotations[g, 0, 2] + dy * rotations[g, 1, 2] + dz * rotations[g, 2, 2]
            if z < lo2 or z > hi2:
                continue
            for b in range(m):
                if (
                    boxes[g, b, 0, 0] <= x <= boxes[g, b, 1, 0]
                    and boxes[g, b, 0, 1] <= y <= boxes[g, b, 1, 1]
                    and boxes[g, b, 0, 2] <= z <= boxes[g, b, 1, 2]
                ):
                    count += 1
                    break
            if count > limit:
                break
        out[g] = count


def collision_free(
    cand: Candidates,
    spec: GripperSpec,
    points: np.ndarray,
    opts: SynthesisOptions,
) -> np.ndarray:
    """(G,) bool: the candidates whose hand stays clear of the object's points (the support plane is
    checked by :func:`approach_candidates`).

    Args:
        cand: the candidates.
        spec: the gripper.
        points: (N, 3) the whole object's points (thinned with ``voxel_thin`` by the caller), m; in an
            order without spatial runs (``voxel_thin``'s), so that a colliding hand is found early.
        opts: synthesis settings.
    """
    boxes = np.ascontiguousarray(_hand_box_sets(spec, cand.width, opts))
    counts = np.zeros(len(cand), dtype=np.int64)
    _count_inside(
        np.ascontiguousarray(points, dtype=np.float64), np.ascontiguousarray(cand.origin),
        np.ascontiguousarray(cand.rotation), boxes, int(opts.max_points_in_hand), counts,
    )  # fmt: skip
    return counts <= opts.max_points_in_hand


def pads_touch(cand: Candidates, spec: GripperSpec, points: np.ndarray, opts: SynthesisOptions,
               reach: float) -> np.ndarray:  # fmt: skip
    """(G,) bool: where more than ``opts.max_points_in_hand`` of ``points`` lie over either pad's face
    (its width and height), from ``reach`` in front of it (toward the other pad) to the clearance
    behind it: what the pads would press on besides their contacts (given another part's points: a
    handle held with one pad against the body)."""
    pad = spec.finger_boxes_at(cand.width)[:, 0].copy()  # (G, 2, 3), the +x pad at the grasp
    half = 0.5 * cand.width
    pad[:, 0, 0], pad[:, 1, 0] = half - reach, half + opts.clearance
    mirror = pad.copy()
    mirror[:, 0, 0], mirror[:, 1, 0] = -pad[:, 1, 0], -pad[:, 0, 0]
    boxes = np.ascontiguousarray(np.stack([pad, mirror], axis=1))
    counts = np.zeros(len(cand), dtype=np.int64)
    if len(points):
        _count_inside(
            np.ascontiguousarray(points, dtype=np.float64), np.ascontiguousarray(cand.origin),
            np.ascontiguousarray(cand.rotation), boxes, int(opts.max_points_in_hand), counts,
        )  # fmt: skip
    return counts > opts.max_points_in_hand


def best_collision_free(
    cand: Candidates,
    order: np.ndarray,
    spec: GripperSpec,
    points: np.ndarray,
    opts: SynthesisOptions,
    keep: int,
    *,
    chunk: int = 128,
) -> tuple[np.ndarray, int]:
    """The first ``keep`` collision-free candidates in ``order``, at most one per (pair, approach):
    the pad slides of one (pair, approach) tried in their order of preference.

    Returns:
        (indices into ``cand`` of the chosen candidates, number of collision-free candidates tested).
    """
    chosen: list[int] = []
    seen: set[tuple[int, int]] = set()
    n_free = 0
    for start in range(0, len(order), chunk):
        idx = order[start : start + chunk]
        free = collision_free(cand.select(idx), spec, points, opts)
        n_free += int(free.sum())
        for i in idx[free]:
            key = (int(cand.pair[i]), int(cand.angle[i]))
            if key not in seen:
                seen.add(key)
                chosen.append(int(i))
        if len(chosen) >= keep:
            break
    return np.array(chosen[:keep], dtype=np.int64), n_free
