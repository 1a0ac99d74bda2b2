"""``planner.plan``: from a point cloud and a task to ranked grasps on the part people would grasp.

Perception (§3) splits the cloud into parts with a superquadric each; inference (§5) gives the
posterior over the parts for the task and the grasp types people use on each; synthesis puts
antipodal contact pairs on the most probable part's superquadric, turns them into hand poses of the
given gripper, drops those that collide with the whole object or the table, and ranks the rest
(``planner.grasping.ranking``). When no grasp fits the MAP part, the next most probable part is tried,
and the plan says so.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from planner.errors import InputError
from planner.grasping.candidates import (
    SynthesisOptions,
    approach_candidates,
    best_collision_free,
    pads_touch,
    pregrasp_opening,
    smoothed_points,
    voxel_thin,
)
from planner.grasping.contacts import (
    antipodal_pairs,
    cloud_pairs,
    inside_solid,
    rim_pairs,
    ring_frame,
    ring_pairs,
)
from planner.grasping.gripper import GripperSpec
from planner.grasping.ranking import (
    QualityFrame,
    RankOptions,
    gravity_hold,
    pair_epsilon,
    robust_epsilon,
    type_weights,
)
from planner.learning.demonstrations import GRASP_TYPES, TASKS
from planner.learning.inference import PartPosterior, part_posterior
from planner.learning.knowledge import KnowledgeBase
from planner.perception.model import ObjectModel, Part
from planner.perception.superquadric import surface_distance
from planner.seeding import generator, own_generator

__all__ = ["Grasp", "GraspPlan", "plan", "synthesize", "rim_grasps", "pose_from_frame", "synthesis_points"]


def pose_from_frame(origin: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """(N, 7) poses x y z qw qx qy qz from (N, 3) origins and (N, 3, 3) rotations."""
    from scipy.spatial.transform import Rotation

    xyzw = Rotation.from_matrix(rotation).as_quat()
    wxyz = np.column_stack([xyzw[:, 3], xyzw[:, :3]])
    wxyz *= np.where(wxyz[:, :1] < 0, -1.0, 1.0)  # one sign: w >= 0
    return np.column_stack([origin, wxyz])


@dataclass(frozen=True)
class Grasp:
    """One planned grasp.

    Attributes:
        pose: (7,) the hand's grasp frame in the frame of the points as given: x y z (m), qw qx qy qz;
            +z the approach, +x the closing direction, origin between the pads.
        contacts: (2, 3) where the pads meet the part, m. normals: (2, 3) outward normals.
        width: distance between the contacts, m.
        epsilon: Ferrari-Canny epsilon of the contacts as planned (soft fingers).
        robustness: expected epsilon under pose error (see ``planner.grasping.ranking``).
        score: the rank score (``P(type) * robustness * hold``, ``planner.grasping.ranking``).
        grasp_type: top, side or handle. type_probability: P(type | part, task).
        part: index of the part in the plan's object model.
        surface: where the contacts were found: ``superquadric`` (the part's fit), ``points`` (the
            part's points, where its fit gave no grasp), ``ring`` (across the tube of a ring that the
            object's points form; tried first on a ring) or ``rim`` (across a wall below the object's
            top, its unseen side assumed ``SynthesisOptions.rim_wall`` behind the seen one).
        opening: the pre-grasp opening between the pads, m: the hand approaches in that shape and
            closes from it (``SynthesisOptions.pregrasp_margin``; the executor's ``opening``); the
            hand's widest where the margin is None.
    """

    pose: np.ndarray
    contacts: np.ndarray
    normals: np.ndarray
    width: float
    epsilon: float
    robustness: float
    score: float
    grasp_type: str
    type_probability: float
    part: int
    surface: str = "superquadric"
    opening: float | None = None

    def to_dict(self) -> dict:
        return {
            "pose": [round(float(v), 6) for v in self.pose],
            "contacts": np.round(self.contacts, 6).tolist(),
            "normals": np.round(self.normals, 6).tolist(),
            "width": round(float(self.width), 6),
            "epsilon": round(float(self.epsilon), 6),
            "robustness": round(float(self.robustness), 6),
            "score": round(float(self.score), 6),
            "grasp_type": self.grasp_type,
            "type_probability": round(float(self.type_probability), 6),
            "part": int(self.part),
            "surface": self.surface,
            "opening": None if self.opening is None else round(float(self.opening), 6),
        }


@dataclass(frozen=True)
class PartAttempt:
    """What synthesis found on one part: how many pairs and candidates survived each step, and why it
    gave no grasp (None when it gave some); ``note`` says how grasps were found when not plainly on
    the superquadric."""

    part: int
    pairs: int
    candidates: int
    collision_free: int
    reason: str | None
    note: str | None = None

    def counts(self) -> tuple[int, int, int, int]:
        return self.part, self.pairs, self.candidates, self.collision_free

    def to_dict(self) -> dict:
        return {
            "part": self.part,
            "pairs": self.pairs,
            "candidates": self.candidates,
            "collision_free": self.collision_free,
            "reason": self.reason,
            "note": self.note,
        }


@dataclass(frozen=True, eq=False)
class GraspPlan:
    """Result of :func:`plan`.

    Attributes:
        task: the task.
        posterior: the part posterior (``planner.PartPosterior``).
        model: the perceived object (``planner.ObjectModel``).
        grasps: the ranked grasps, best first (empty when nothing fits: see ``attempts``).
        attempts: per part tried, in order, what synthesis found.
        timings_ms: wall time per stage: perception, inference, synthesis, ranking, total.
    """

    task: str
    posterior: PartPosterior
    model: ObjectModel
    grasps: tuple[Grasp, ...]
    attempts: tuple[PartAttempt, ...]
    timings_ms: dict = field(default_factory=dict)

    @property
    def map_part(self) -> int:
        return self.posterior.map_part

    @property
    def grasped_part(self) -> int | None:
        """The part the grasps are on (the MAP part unless none fitted it), None without grasps."""
        return self.grasps[0].part if self.grasps else None

    @property
    def reason(self) -> str | None:
        """Why there is no grasp (None when there are grasps)."""
        if self.grasps:
            return None
        return "; ".join(f"part {a.part}: {a.reason}" for a in self.attempts)

    def to_dict(self) -> dict:
        doc = self.posterior.to_dict()
        for entry in doc["posterior"]:
            entry["n_points"] = int(len(self.model.parts[entry["part"]].points))
        doc.update(
            {
                "grasped_part": self.grasped_part,
                "grasps": [g.to_dict() for g in self.grasps],
                "attempts": [a.to_dict() for a in self.attempts],
                "reason": self.reason,
                "timings_ms": {k: round(float(v), 3) for k, v in self.timings_ms.items()},
            }
        )
        return doc


def _quality_frame(model: ObjectModel, spec: GripperSpec, mu: float | None) -> QualityFrame:
    """Torques about the volume-weighted centre of the parts' superquadrics (a solid object's centre of
    mass), scaled by the largest distance of a point from it."""
    vols = np.array([max(p.superquadric.volume(), 1e-12) for p in model.parts])
    centers = np.array([p.superquadric.translation for p in model.parts])
    com = (vols[:, None] * centers).sum(axis=0) / vols.sum()
    radius = float(np.linalg.norm(model.points - com, axis=1).max())
    return QualityFrame(
        center=com,
        torque_scale=1.0 / max(radius, 1e-3),
        mu=float(spec.friction if mu is None else mu),
        torsional=spec.torsional_friction,
    )


#: How far in front of a pad's face another part's points count as pressed on by the pad, m (see
#: ``candidates.pads_touch``): of a part's best collision-free grasps, those whose pads press on this
#: part alone are kept where there are any.
PAD_REACH = 0.004

#: A part whose longest semi-axis is at least this times its middle one is elongated (a handle, a shaft).
ELONGATED = 2.0


def _part_diameter(part: Part) -> float:
    return 2.0 * float(np.sort(part.superquadric.scale)[1])


def handle_like(model: ObjectModel, index: int) -> bool:
    """Whether a part may be held as a handle: a part smaller than the object's largest, or an
    elongated one (a hammer's or a pan's handle can be the largest part)."""
    a = np.sort(model.parts[index].superquadric.scale)
    return index != 0 or a[2] >= ELONGATED * a[1]


def _clear_of_other_parts(model: ObjectModel, part_index: int, pairs, clearance: float) -> np.ndarray:
    """(P,) bool: both pads, ``clearance`` off their contacts along the outward normals, lie outside
    every other part's superquadric. Parts overlap where the segmentation leaves a part inside
    another (a patch of a box's face beside the whole box); a pad there would be inside the solid,
    and a surface cloud is too sparse for the point collision test to see it."""
    keep = np.ones(len(pairs), dtype=bool)
    pads = np.concatenate([pairs.p + clearance * pairs.normal_p, pairs.q + clearance * pairs.normal_q])
    for j, other in enumerate(model.parts):
        if j != part_index and len(pairs):
            inside = inside_solid(other.superquadric, pads)
            keep &= ~(inside[: len(pairs)] | inside[len(pairs) :])
    return keep


def _evidence(model: ObjectModel):
    """What the cameras saw of the model's points (``planner.perception.evidence.Evidence``)."""
    from planner.perception.evidence import Evidence

    return model.evidence or Evidence(model.points, model.origins)


def _supported(model: ObjectModel, pairs, options) -> np.ndarray:
    """(P,) bool: both contacts within ``options.contact_support`` of the points or, with camera
    origins, one of them there and neither where a camera saw through: cameras leave the back of an
    object unseen, and a contact there is where a model closes the shape
    (``planner.perception.evidence``). A pair with both contacts off the points lies on the fit's
    unseen back alone (a one-view thermos fitted 171 mm deep: the pads closed on nothing)."""
    tree = cKDTree(model.points)
    near = np.stack([tree.query(pairs.p)[0], tree.query(pairs.q)[0]]) <= options.contact_support
    seen = near.all(axis=0)
    if model.origins is not None:
        evidence = _evidence(model)
        unseen = (evidence.violation(pairs.p) == 0.0) & (evidence.violation(pairs.q) == 0.0)
        seen |= unseen & near.any(axis=0)
    return seen


def _jaws_outside(model: ObjectModel, part_index: int, pairs, depth: float) -> np.ndarray:
    """(P,) bool, with camera origins: the pair is at most ``depth`` (m) wide, or at ``depth`` out
    along each contact's outward normal a pad would be outside the part's superquadric or where a
    camera saw through. All True without origins.

    Pairs read off the points take which way is inward from the parity of the crossings along the
    closing line, and one view leaves the cloud open: a kettle's lid paired with its handle's top, as
    if the lid were the handle's underside, puts a pad inside the body, where the camera saw nothing.
    Across an open jug's thin wall the point out there is past the wall; in a ring's hole, which a
    disc's fit may cover, the camera saw through. A pair that thin (a headband, a handle's tube) is
    the two seen faces of one thin piece, whose part's fit, where the superquadric gave no grasp, is
    seldom its material. A full scan closes the cloud around the object, and its parity holds."""
    keep = np.ones(len(pairs), dtype=bool)
    if model.origins is None or len(pairs) == 0:
        return keep
    sq, evidence = model.parts[part_index].superquadric, _evidence(model)
    for x, n in ((pairs.p, pairs.normal_p), (pairs.q, pairs.normal_q)):
        pad = x + depth * n
        keep &= (sq.radial_distance(pad) > 0.0) | (evidence.violation(pad) > 0.0)
    return keep | (pairs.width <= depth)


def _spans_free_space(model: ObjectModel, pairs, depth: float) -> np.ndarray:
    """(P,) bool, with camera origins: the pair is wider than ``depth`` (m) and a camera saw through
    its closing line somewhere between a tenth and nine tenths of the way between the contacts
    (sampled every twentieth). All False without origins.

    A pinch closes on the solid between its contacts. Pairs read off one view's points may span a
    cavity the camera looked into: an open pitcher 90 mm across, too wide for the gripper, gave a
    pair from its near wall's outer face to its far wall's inner face, and the far pad closed on
    nothing."""
    if model.origins is None or len(pairs) == 0:
        return np.zeros(len(pairs), dtype=bool)
    f = (np.arange(2, 19) / 20.0)[:, None, None]
    line = (pairs.p[None] + f * (pairs.q - pairs.p)[None]).reshape(-1, 3)  # (17 P, 3), one query
    seen_through = (_evidence(model).violation(line) > 0.0).reshape(len(f), len(pairs)).any(axis=0)
    return seen_through & (pairs.width > depth)


def unseen_surface(model: ObjectModel, voxel: float) -> tuple[np.ndarray, np.ndarray]:
    """Points on the parts' superquadrics where the cameras saw neither the object nor through it
    (farther than ``voxel`` from every point, not seen through: ``Evidence.violation`` 0, above the
    table), one per ``voxel`` cell of each part, and the index of the part each lies on: (M, 3), (M,).
    What the model says of the object's hidden side. :func:`synthesize` keeps the hand clear of the
    other parts' (``SynthesisOptions.unseen_surface``): a mushroom's cap seen from above hides its
    underside, and fingers closing on the stem would rise into it. The grasped part's own is where
    its contacts were planned, and a ring's parts (a disc over its hole) are not where a ring grasp
    looks. Remembered for the last model (a plan asks once a part); empty without camera origins."""
    if model.origins is None or not model.parts:
        return np.zeros((0, 3)), np.zeros(0, dtype=np.int64)
    if _UNSEEN_CACHE and _UNSEEN_CACHE[0] is model and _UNSEEN_CACHE[1] == voxel:
        return _UNSEEN_CACHE[2]
    gen = np.random.default_rng(0)  # a fixed draw: the model, not the plan's generator, decides it
    tree, evidence = cKDTree(model.points), _evidence(model)
    kept, of_part = [], []
    for part in model.parts:
        s = part.superquadric.sample_surface(_UNSEEN_SAMPLES, gen, resolution=32)  # a third of 64's cost
        s = s[tree.query(s)[0] > voxel]
        s = voxel_thin(s[evidence.violation(s) == 0.0], voxel, gen)
        kept.append(s)
        of_part.append(np.full(len(s), part.index, dtype=np.int64))
    out = (np.concatenate(kept), np.concatenate(of_part))
    _UNSEEN_CACHE[:] = [model, voxel, out]
    return out


#: Samples drawn on each part's superquadric for :func:`unseen_surface`.
_UNSEEN_SAMPLES = 2000
#: The last model asked about, the voxel and its unseen surface with its parts (:func:`unseen_surface`).
_UNSEEN_CACHE: list = []


#: The last model asked about and its ring (:func:`_ring_of`): a plan asks once a part.
_RING_CACHE: list = []


def _ring_of(model: ObjectModel, support_z: float | None):
    """:func:`planner.grasping.contacts.ring_frame` of the model's points on a table at ``support_z``
    (when known; remembered for the last model and table)."""
    if not _RING_CACHE or _RING_CACHE[0] is not model or _RING_CACHE[1] != support_z:
        _RING_CACHE[:] = [model, support_z, ring_frame(model.points, support_z=support_z)]
    return _RING_CACHE[2]


def _ring_table(ring, support_z: float | None, lowest: float) -> float:
    """The table under a ring: ``support_z`` where known; else, for a ring that lies flat, its
    section's lowest point, where it rests (or the cloud's ``lowest`` point, if higher); else the
    cloud's lowest point. The lowest point alone lies a few noise widths under the table: laser noise
    put it 3 mm under a torus, and the planned fingers into the table."""
    if support_z is not None:
        return support_z
    return max(ring.bottom, lowest) if ring.lies_flat else lowest


#: Parts with fewer points do not tell the cloud's noise (:func:`cloud_noise`).
_NOISE_MIN_POINTS = 100
#: The median of |N(0, 1)|: a Gaussian's median absolute value over its standard deviation.
_HALF_NORMAL_MEDIAN = 0.6745


def cloud_noise(model: ObjectModel) -> float:
    """The standard deviation of the cloud's noise, m, as its best-fitted part tells it: the smallest
    median distance of a part's points to its least-squares fit (``Part.fit_residual``; parts of at least
    :data:`_NOISE_MIN_POINTS` points where any has them) over the half-normal's median. The best fit
    because a poor one adds its misfit (a laser cloud's parts' errors: median 0.99 mm, up to 3.9;
    their best: median 0.74 mm; an in-hand exploration's 3 mm noise: 2.0 mm)."""
    sized = [p for p in model.parts if len(p.points) >= _NOISE_MIN_POINTS] or list(model.parts)
    return min(float(p.fit_residual) for p in sized) / _HALF_NORMAL_MEDIAN if sized else 0.0


def _noise_handled(
    model: ObjectModel, options: SynthesisOptions
) -> tuple[ObjectModel, SynthesisOptions, float]:
    """The model and options synthesis works with, and the table's height where none is given. Where
    the cloud is noisy (``noise_clearance`` times :func:`cloud_noise` over ``options.clearance``),
    the model's points smoothed (:func:`planner.grasping.candidates.smoothed_points`: the hand's
    collision test, the ring and the contacts' support read them), the clearance raised to
    ``noise_clearance`` times the noise left in them (:func:`_noise_left`) where that is larger.
    Otherwise the model and options as given. The table: the lowest of the points synthesis reads
    (an in-hand exploration's raw lowest point lies a median 6 mm under the table, the smoothed
    one's 1.3 mm; lowering that by the noise left cost flat objects more than it gained a thin
    knife, whose smoothed points meet mid-blade). Remembered for the last model (a plan asks once a
    part)."""
    sigma = cloud_noise(model)
    if options.noise_clearance * sigma <= options.clearance:
        return model, options, float(model.points[:, 2].min())
    if not _SMOOTHED or _SMOOTHED[0] is not model:
        smooth = replace(model, points=smoothed_points(model.points, sigma))
        _SMOOTHED[:] = [model, smooth, _noise_left(smooth)]
    smooth, noise = _SMOOTHED[1], _SMOOTHED[2]
    need = options.noise_clearance * noise
    options = replace(options, clearance=need) if need > options.clearance else options
    return smooth, options, float(smooth.points[:, 2].min())


def synthesis_points(model: ObjectModel, options: SynthesisOptions | None = None) -> np.ndarray:
    """(N, 3) the points :func:`synthesize` reads of ``model`` with ``options`` (default: the
    defaults): the model's own, smoothed where the cloud is noisy (:func:`_noise_handled`)."""
    return _noise_handled(model, SynthesisOptions() if options is None else options)[0].points


#: The last noisy model asked about, its smoothed twin and the noise left in it (:func:`_noise_handled`).
_SMOOTHED: list = []


def _noise_left(model: ObjectModel) -> float:
    """:func:`cloud_noise` of a model whose points were smoothed: the smallest median Euclidean
    distance of a part's (smoothed) points to its superquadric, over the half-normal's median."""
    parts = [p for p in model.parts if len(p.point_indices)]
    sized = [p for p in parts if len(p.points) >= _NOISE_MIN_POINTS] or parts
    medians = [
        np.median(np.abs(surface_distance(model.points[p.point_indices], p.superquadric))) for p in sized
    ]
    return float(min(medians, default=0.0)) / _HALF_NORMAL_MEDIAN


def _ring_pairs(model: ObjectModel, part_index: int, spec: GripperSpec, rng, options, frame):
    """Pinches across the tube of the ring ``frame`` (:func:`planner.grasping.contacts.ring_pairs`) at
    the part's azimuths, outside the other parts and on surface the points support; (pairs, None) or
    (None, why not)."""
    max_width = spec.max_opening - 2.0 * options.width_margin
    pairs = ring_pairs(
        model.parts[part_index].points, model.points, options.n_samples, rng, max_width=max_width,
        min_width=max(spec.min_opening, 0.002), frame=frame,
    )  # fmt: skip
    if len(pairs) == 0:
        return None, (
            f"its tube ({2e3 * frame.tube:.0f} mm) and the whole ring "
            f"({2e3 * (frame.radius + frame.tube):.0f} mm) are outside the gripper's opening"
        )
    # not held to the other parts' superquadrics: on a ring, they are a disc over the hole and
    # pieces of the tube, and the jaw in the hole is inside the disc
    pairs = pairs.select(_supported(model, pairs, options))
    if len(pairs) == 0:
        return None, "every pinch of the ring is where a camera saw through"
    return pairs, None


def _superquadric_pairs(model: ObjectModel, part_index: int, spec: GripperSpec, rng, frame, options):
    """Antipodal pairs on the part's superquadric that fit the gripper, lie outside the other parts
    and on surface the points support; (pairs, None) or (None, why not)."""
    sq = model.parts[part_index].superquadric
    max_width = spec.max_opening - 2.0 * options.width_margin
    pairs = antipodal_pairs(
        sq, options.n_samples, rng, max_width=max_width, min_width=max(spec.min_opening, 0.002), mu=frame.mu
    )
    if len(pairs) == 0:
        narrow = 2.0 * float(np.min(sq.scale))
        if narrow > max_width:
            return None, (
                f"no antipodal pair fits the gripper: the part is {1e3 * narrow:.0f} mm across at its "
                f"narrowest and {spec.name} opens to {1e3 * max_width:.0f} mm (with margins)"
            )
        return None, "no antipodal pair inside the friction cones fits the gripper's opening"
    pairs = pairs.select(_clear_of_other_parts(model, part_index, pairs, options.clearance))
    if len(pairs) == 0:
        return None, "every antipodal pair on this part has a contact inside another part of the object"
    pairs = pairs.select(_supported(model, pairs, options))
    if len(pairs) == 0:
        far = f"more than {1e3 * options.contact_support:.0f} mm from the points"
        if model.origins is None:
            why = f"a contact {far} (the fitted surface reaches where nothing was seen)"
            return None, f"every antipodal pair on this part has {why}"
        return None, (
            f"every antipodal pair on this part has both contacts {far} (on the fit's unseen back) or one "
            "there where a camera saw through it"
        )
    return pairs, None


def synthesize(
    model: ObjectModel,
    part_index: int,
    spec: GripperSpec,
    type_probabilities,
    rng: np.random.Generator,
    *,
    support_z: float | None = None,
    mu: float | None = None,
    top_k: int = 5,
    options: SynthesisOptions = SynthesisOptions(),
    rank: RankOptions = RankOptions(),
) -> tuple[list[Grasp], PartAttempt]:
    """Grasps on one part of a perceived object, ranked (see the module docs of ``candidates`` and
    ``ranking``); with the attempt's counts and, when there are none, the reason.

    Where the object's points form a ring around a through-hole and ``options.rings``, contacts come
    first from the ring, across its tube or the whole ring
    (:func:`planner.grasping.contacts.ring_pairs`: a ring's superquadrics are a disc over the hole
    and pieces of the tube). Then from the part's superquadric; where it gives no grasp (a fit that
    claims surface nothing showed, a thin band), and ``options.from_points``, from the part's points
    (:func:`planner.grasping.contacts.cloud_pairs`);
    where those give none and cameras saw the points, across an assumed thin wall below the top
    (:func:`planner.grasping.contacts.rim_pairs`). The grasps say which (``Grasp.surface``). A
    noisy cloud (an in-hand exploration's) is smoothed first, and the hand keeps a clearance of at
    least ``options.noise_clearance`` times the noise left (:func:`_noise_handled`); with no
    ``support_z``, the table is the lowest point of the cloud it reads."""
    model, options, lowest = _noise_handled(model, options)
    table = lowest if support_z is None else support_z
    frame = _quality_frame(model, spec, mu)
    ring_why = ""
    if options.rings and (ring := _ring_of(model, support_z)) is not None:
        ring_rng = own_generator(rng)
        rpairs, rwhy = _ring_pairs(model, part_index, spec, ring_rng, options, ring)
        # a hole too narrow for the finger at the usual margin may take it at a smaller one (the ring's
        # fit is close: the margin's guard against objects wider than their fits is not needed)
        margins = [options.pregrasp_margin] if options.pregrasp_margin is None else [
            options.pregrasp_margin * f for f in (1.0, 0.5, 0.25)
        ]  # fmt: skip
        on = _ring_table(ring, support_z, lowest)
        for margin in margins if rpairs is not None else []:
            grasps, rattempt = _ranked(model, part_index, spec, rpairs, type_probabilities, ring_rng, frame,
                                       on, top_k, replace(options, pregrasp_margin=margin), rank,
                                       "ring")  # fmt: skip
            if grasps:
                return grasps, PartAttempt(*rattempt.counts(), None, "found on a ring")
            rwhy = rattempt.reason
        ring_why = f"on a ring: {rwhy}; "
    pairs, why = _superquadric_pairs(model, part_index, spec, rng, frame, options)
    grasps, attempt = [], PartAttempt(part_index, 0, 0, 0, ring_why + (why or ""))
    if pairs is not None:
        grasps, attempt = _ranked(model, part_index, spec, pairs, type_probabilities, rng, frame, table,
                                  top_k, options, rank, "superquadric")  # fmt: skip
        if not grasps:
            attempt = replace(attempt, reason=ring_why + attempt.reason)
    if grasps or not options.from_points:
        return grasps, attempt
    max_width = spec.max_opening - 2.0 * options.width_margin
    cpairs = cloud_pairs(
        model.parts[part_index].points, model.points, options.n_samples, rng,
        max_width=max_width, min_width=max(spec.min_opening, 0.002), mu=frame.mu,
    )  # fmt: skip
    if options.jaw_depth > 0.0:
        cpairs = cpairs.select(_jaws_outside(model, part_index, cpairs, options.jaw_depth))
        cpairs = cpairs.select(~_spans_free_space(model, cpairs, options.jaw_depth))
    why, counts = f"{attempt.reason}; from its points: no antipodal pair fits", attempt.counts()
    if len(cpairs):
        grasps, cattempt = _ranked(model, part_index, spec, cpairs, type_probabilities, rng, frame, table,
                                   top_k, options, rank, "points")  # fmt: skip
        if grasps:
            note = f"superquadric: {attempt.reason}; found on its points"
            return grasps, PartAttempt(*cattempt.counts(), None, note)
        why, counts = f"{attempt.reason}; from its points: {cattempt.reason}", cattempt.counts()
    if model.origins is None or options.rim_wall <= 0.0:
        return [], PartAttempt(*counts, why)
    return rim_grasps(
        model, part_index, spec, type_probabilities, rng, support_z=table, mu=mu, top_k=top_k,
        options=options, rank=rank, why=why, counts=counts,
    )  # fmt: skip


def rim_grasps(
    model: ObjectModel,
    part_index: int,
    spec: GripperSpec,
    type_probabilities,
    rng: np.random.Generator,
    *,
    support_z: float | None = None,
    mu: float | None = None,
    top_k: int = 5,
    options: SynthesisOptions = SynthesisOptions(),
    rank: RankOptions = RankOptions(),
    why: str = "",
    counts: tuple | None = None,
) -> tuple[list[Grasp], PartAttempt]:
    """Grasps across an assumed thin wall below the object's top (:func:`synthesize`'s last resort
    with camera origins; one view of an open container shows no wall from both sides): the pairs of
    :func:`planner.grasping.contacts.rim_pairs`, ranked as the others. ``why`` and ``counts``: what
    the part's earlier attempts said, carried into the attempt."""
    counts = counts or (part_index, 0, 0, 0)
    if model.origins is None or options.rim_wall <= 0.0:
        return [], PartAttempt(*counts, f"{why}; below the rim: no camera origins" if why else None)
    frame = _quality_frame(model, spec, mu)
    pts = model.parts[part_index].points
    rpairs = rim_pairs(pts, model.points, model.origins, _evidence(model), options.n_samples, rng,
                       wall=options.rim_wall)  # fmt: skip
    prefix = f"{why}; " if why else ""
    if len(rpairs) == 0:
        return [], PartAttempt(*counts, f"{prefix}below the rim: no wall with its inner side seen empty")
    grasps, rattempt = _ranked(model, part_index, spec, rpairs, type_probabilities, rng, frame, support_z,
                               top_k, options, rank, "rim")  # fmt: skip
    if grasps:
        note = f"{prefix}found across the wall below the rim ({1e3 * options.rim_wall:.0f} mm assumed)"
        return grasps, PartAttempt(*rattempt.counts(), None, note)
    return [], PartAttempt(*rattempt.counts(), f"{prefix}below the rim: {rattempt.reason}")


def _ranked(model, part_index, spec, pairs, type_probabilities, rng, frame, support_z, top_k, options, rank,
            surface: str) -> tuple[list[Grasp], PartAttempt]:  # fmt: skip
    """Approach candidates around the pairs, the collision test, and the ranking (module doc)."""
    part = model.parts[part_index]
    support = float(model.points[:, 2].min()) if support_z is None else float(support_z)
    cand = approach_candidates(
        pairs, spec, support, handle_like=handle_like(model, part_index), part_diameter=_part_diameter(part),
        opts=options,
    )  # fmt: skip
    weight, type_index = type_weights(cand, type_probabilities)
    # the types the inference favours first; the others only where none of those is free (a side grasp
    # whose palm would meet the table on a low object leaves the top grasp)
    preferred = weight >= rank.type_floor * weight.max() if len(cand) and weight.max() > 0 else weight >= 0
    eps_pair = pair_epsilon(pairs, frame, rank)
    mass = rank.density * float(sum(p.superquadric.volume() for p in model.parts))
    hold_pair = gravity_hold(pairs.p, pairs.q, frame, mass, rank)
    proxy = weight * eps_pair[cand.pair] * hold_pair[cand.pair]
    # best-first: pad slides of one (pair, approach) are consecutive; the first collision-free wins.
    # Candidates of no type the probabilities allow (weight 0: the environment's one-type request)
    # are not tested: they could only come last, at score 0.
    order = np.lexsort((np.abs(cand.slide), -proxy, ~preferred))
    order = order[weight[order] > 0.0]
    points = voxel_thin(model.points, options.voxel, rng)
    if options.unseen_surface and model.origins is not None and surface != "ring":
        hidden, of_part = unseen_surface(model, options.voxel)
        points = np.concatenate([points, hidden[of_part != part_index]])
    sel, n_free = best_collision_free(cand, order, spec, points, options, rank.keep)
    if preferred[sel].any():
        sel = sel[preferred[sel]]
    if len(sel) > 1 and model.k > 1:  # grasps whose pads press on this part alone, where there are any
        others = model.points[(model.labels >= 0) & (model.labels != part_index)]
        alone = ~pads_touch(cand.select(sel), spec, others, options, PAD_REACH)
        if alone.any():
            sel = sel[alone]
    attempt_counts = (part_index, len(pairs), len(cand), n_free)
    if len(sel) == 0:
        if len(cand) == 0:
            why = "every candidate grasp would put the hand through the table"
        elif len(order) == 0:
            why = "no candidate grasp is of a type the grasp-type probabilities allow"
        else:
            why = "every candidate grasp collides with the object"
        return [], PartAttempt(*attempt_counts, why)
    kept = cand.select(sel)
    if surface == "superquadric":
        robust = robust_epsilon(part.superquadric, kept, spec, frame, rng, rank)
    else:  # no surface to meet the perturbed jaws: the planned contacts' epsilon
        robust = eps_pair[kept.pair]
    score = weight[sel] * robust * hold_pair[kept.pair]
    best = np.argsort(-score, kind="stable")[:top_k]
    poses = pose_from_frame(kept.origin[best], kept.rotation[best])
    opening = pregrasp_opening(spec, kept.width, options)
    grasps = [
        Grasp(
            pose=poses[j],
            contacts=np.stack([pairs.p[kept.pair[i]], pairs.q[kept.pair[i]]]),
            normals=np.stack([pairs.normal_p[kept.pair[i]], pairs.normal_q[kept.pair[i]]]),
            width=float(kept.width[i]),
            epsilon=float(eps_pair[kept.pair[i]]),
            robustness=float(robust[i]),
            score=float(score[i]),
            grasp_type=GRASP_TYPES[int(type_index[sel][i])],
            type_probability=float(weight[sel][i]),
            part=part_index,
            surface=surface,
            opening=float(opening[i]),
        )
        for j, i in enumerate(best)
    ]
    return grasps, PartAttempt(*attempt_counts, None)


def _knowledge(knowledge) -> KnowledgeBase:
    if isinstance(knowledge, KnowledgeBase):
        return knowledge
    if isinstance(knowledge, str | Path):
        return KnowledgeBase.load(knowledge)
    raise InputError(f"knowledge must be a KnowledgeBase or the path of one; got {type(knowledge).__name__}")


def plan(
    points,
    task: str,
    knowledge,
    gripper: GripperSpec,
    *,
    rng: np.random.Generator | int | None = None,
    top_k: int = 5,
    model: ObjectModel | None = None,
    support_z: float | None = None,
    mu: float | None = None,
    options: SynthesisOptions = SynthesisOptions(),
    rank: RankOptions = RankOptions(),
    origins=None,
) -> GraspPlan:
    """Plan grasps for a task on an object seen as points.

    Args:
        points: (N, 3) metres, z up (the object rests on a table below its lowest point).
        task: one of ``place``, ``lift``, ``pour``.
        knowledge: a ``planner.KnowledgeBase`` or the path of one (JSON).
        gripper: the hand (``planner.GripperSpec``).
        rng: seed or generator (perception, contact sampling and the robustness draws; None: seed 0,
            :mod:`planner.seeding`). Perception draws from a generator spawned from it, so its parts
            are not those of ``perceive(points, rng=rng)``: pass that model to plan on those.
        top_k: grasps returned.
        model: an already perceived model of these points (skips perception).
        support_z: height of the support plane, m (default: the lowest point of the cloud).
        mu: friction coefficient for the quality (default: the gripper's pad friction).
        options, rank: synthesis and ranking settings.
        origins: the sensor position of each point, (N, 3) or (3,) (a depth camera's centre; see
            ``planner.perceive``), or None.

    Returns:
        The :class:`GraspPlan`; poses are in the frame of ``points``.

    Raises:
        InputError: unknown task, bad knowledge base or gripper; PointCloudError, UnitsError: bad points.
    """
    from planner.perception.perceive import perceive

    if task not in TASKS:
        raise InputError(f"unknown task {task!r}; accepted: {', '.join(TASKS)}")
    if not isinstance(gripper, GripperSpec):
        raise InputError(f"gripper must be a planner.GripperSpec; got {type(gripper).__name__}")
    if not isinstance(top_k, int | np.integer) or top_k < 1:
        raise InputError(f"top_k must be an integer >= 1; got {top_k!r}")
    kb = _knowledge(knowledge)
    gen = generator(rng)
    perceive_rng, synth_rng = gen.spawn(2)
    t0 = time.perf_counter()
    if model is None:
        model = perceive(points, rng=perceive_rng, origins=origins, support_z=support_z)
    t1 = time.perf_counter()
    posterior = part_posterior(model, task, kb)
    t2 = time.perf_counter()
    grasps: list[Grasp] = []
    attempts = []
    order = [int(p) for p in np.argsort(-posterior.probabilities, kind="stable")]
    # every part on what was seen first; only then pinches across assumed thin walls below the rim
    seen_only = replace(options, rim_wall=0.0)
    for part in order:
        grasps, attempt = synthesize(
            model, part, gripper, posterior.part_grasp_types[part], synth_rng,
            support_z=support_z, mu=mu, top_k=top_k, options=seen_only, rank=rank,
        )  # fmt: skip
        attempts.append(attempt)
        if grasps:
            break
    if not grasps and model.origins is not None and options.rim_wall > 0.0:
        for i, part in enumerate(order):
            grasps, attempts[i] = rim_grasps(
                model, part, gripper, posterior.part_grasp_types[part], synth_rng, support_z=support_z, mu=mu,
                top_k=top_k, options=options, rank=rank, why=attempts[i].reason, counts=attempts[i].counts(),
            )  # fmt: skip
            if grasps:
                break
    t3 = time.perf_counter()
    timings = {
        "perception": 1e3 * (t1 - t0),
        "inference": 1e3 * (t2 - t1),
        "synthesis": 1e3 * (t3 - t2),
        "total": 1e3 * (t3 - t0),
    }
    return GraspPlan(task, posterior, model, tuple(grasps), tuple(attempts), timings)
