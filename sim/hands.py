"""Robot hands from MuJoCo Menagerie behind one interface.

A :class:`Hand` knows its Menagerie model, its grasp frame, how to open and close (as actuator
targets) and which of its bodies are pads or fingertips for touch sensing. Constants were measured on
the Menagerie models (``sim.hands`` is the one place they live): see each class.

The *hand base* frame is the world frame of the hand's model file; :mod:`sim.scene` attaches the file
to a floating body, so a pose of the hand base is what the executor drives. The grasp frame is given
in the hand base frame: origin at the grasp centre, +z the approach direction (palm -> object), +x
the closing direction.
"""

from __future__ import annotations

import os
from abc import ABC, abstractmethod
from dataclasses import dataclass

import mujoco
import numpy as np

from planner.errors import HandModelError
from planner.grasping.gripper import GripperSpec
from sim.assets import ASSETS
from sim.poses import quat_to_mat

__all__ = [
    "Hand",
    "Robotiq2F85",
    "WonikAllegro",
    "UmiGripper",
    "HandBinding",
    "HANDS",
    "load_hand",
    "hand_model_path",
    "GRIPPER_SPECS_DIR",
]

#: Shipped gripper specs (``<hand name>.json``), measured by ``sim.hand_geometry``.
GRIPPER_SPECS_DIR = ASSETS / "grippers"


def hand_model_path(robot: str, entry: str) -> str:
    """Path of a Menagerie model file, through ``mujoco_menagerie``.

    Raises:
        HandModelError: the model is unknown or cannot be found (offline, ``MENAGERIE_ROOT`` unset or
            without the model).
    """
    try:
        import mujoco_menagerie
    except ImportError as err:  # pragma: no cover - a dependency of the package
        raise HandModelError("the mujoco-menagerie package is not installed") from err
    root = os.environ.get("MENAGERIE_ROOT")
    try:
        path = mujoco_menagerie.get(robot).xml(entry)
    except Exception as err:  # MenagerieError, DownloadError, UnknownRobotError, ...
        where = f"MENAGERIE_ROOT={root}" if root else "MENAGERIE_ROOT is not set"
        raise HandModelError(
            f"hand model {robot!r} ({entry}) could not be loaded ({where}): {err}. Offline, set "
            "MENAGERIE_ROOT to a folder holding the Menagerie models (e.g. ../shared/menagerie)."
        ) from err
    if not os.path.isfile(str(path)):
        raise HandModelError(f"hand model file {path} is missing; check MENAGERIE_ROOT={root}")
    return str(path)


@dataclass(frozen=True)
class HandBinding:
    """A hand resolved to ids in one compiled model (names turned into ids once).

    Attributes:
        hand: the :class:`Hand`.
        model: the compiled model the ids refer to.
        body_ids: (B,) int, every body of the hand, floating base included.
        geom_ids: (G,) int, the hand's collision geoms.
        pad_of_geom: (ngeom,) int, for each geom of the model the pad (finger) whose touch surface it
            belongs to (see ``Hand.touch_roots``), -1 for every other geom.
        actuator_ids: (nu_hand,) int, the hand's actuators in the order of ``Hand.open()``.
        site_ids: (P,) int, one site per pad/fingertip (their centres).
    """

    hand: Hand
    model: mujoco.MjModel
    body_ids: np.ndarray
    geom_ids: np.ndarray
    pad_of_geom: np.ndarray
    actuator_ids: np.ndarray
    site_ids: np.ndarray

    @property
    def n_pads(self) -> int:
        return len(self.site_ids)

    def set_ctrl(self, data: mujoco.MjData, ctrl: np.ndarray) -> None:
        """Write hand actuator targets (from ``open()``/``close()``) into ``data.ctrl``."""
        data.ctrl[self.actuator_ids] = ctrl

    def pad_forces(self, data: mujoco.MjData, other_geoms: np.ndarray | None = None) -> np.ndarray:
        """Touch sensing, decoded from ``data.contact``: normal force on each finger's touch surface, N.

        The scene's contact sensors (``Scene.touch_forces``) report the same contacts' net force
        faster; this works on any model and with any set of other geoms.

        Args:
            data: the simulation state of ``model`` (after a step or ``mj_forward``).
            other_geoms: (ngeom,) bool mask; count only contacts with these geoms (e.g. the object's).

        Returns:
            (P,) float64, summed normal force per pad, newtons.
        """
        out = np.zeros(self.n_pads)
        n = data.ncon
        if n == 0:
            return out
        con = data.contact
        g1, g2, adr = con.geom1[:n], con.geom2[:n], con.efc_address[:n]
        p1 = self.pad_of_geom[g1]
        pad = np.where(p1 >= 0, p1, self.pad_of_geom[g2])
        other = np.where(p1 >= 0, g2, g1)
        keep = (pad >= 0) & (adr >= 0)
        if other_geoms is not None:
            keep &= other_geoms[other]
        if not keep.any():
            return out
        idx = np.flatnonzero(keep)
        if self.model.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC:
            force = data.efc_force[adr[idx]]  # the first row of an elliptic contact is its normal force
        else:
            buf = np.zeros(6)
            force = np.empty(idx.size)
            for k, i in enumerate(idx):  # pyramidal cones: decode with mj_contactForce
                mujoco.mj_contactForce(self.model, data, int(i), buf)
                force[k] = buf[0]
        return np.bincount(pad[idx], weights=force, minlength=len(out))


class Hand(ABC):
    """One Menagerie hand: model file, grasp frame, open/close targets, pads.

    Attributes:
        name: the Menagerie name (a member of :data:`HANDS`).
        entry: the Menagerie entry point of the hand model.
        max_aperture: widest object the hand can take between its pads, metres.
        pose_grasp_in_base: (7,) x y z qw qx qy qz, the grasp frame in the hand base frame, metres.
        pad_bodies: body names (in the model file) whose geoms are pads or fingertips, one per pad.
        touch_roots: per pad, the finger body whose subtree (the pad included) counts as that pad's
            touch surface (an object wedged against a finger link is held by that finger too).
        min_pads: pads that must touch the object for it to count as held.
        closing_s: time the fingers take to close fully in free air, seconds (a phase timeout).
    """

    name: str
    entry: str
    max_aperture: float
    pose_grasp_in_base: np.ndarray
    pad_bodies: tuple[str, ...]
    touch_roots: tuple[str, ...]
    min_pads: int
    closing_s: float

    def spec(self) -> mujoco.MjSpec:
        """A fresh MjSpec of the hand, with a site at every pad centre and gravity compensation."""
        spec = mujoco.MjSpec.from_file(hand_model_path(self.name, self.entry))
        for body in spec.bodies:
            body.gravcomp = 1.0
        for name, pos in zip(self.pad_bodies, self._pad_site_offsets(), strict=True):
            spec.body(name).add_site(name=f"{name}_touch", pos=pos, size=[0.004, 0, 0], group=5)
        return spec

    @abstractmethod
    def _pad_site_offsets(self) -> list[list[float]]:
        """Pad centres in their bodies, metres, one per ``pad_bodies``."""

    @abstractmethod
    def open(self) -> np.ndarray:
        """(nu,) actuator targets that open the hand fully."""

    @abstractmethod
    def close(self) -> np.ndarray:
        """(nu,) actuator targets that close the hand (on an object, they squeeze it)."""

    def preshape(self, opening: float) -> np.ndarray:
        """(nu,) actuator targets that open the pads ``opening`` m apart, the hand's pre-grasp shape for
        a grasp of a known width; a hand without a measured opening map opens fully. (A two-pad hand
        added with a ``GripperSpec`` needs its map: the planner checks its hand at the grasp's
        ``opening``, or plan it with ``SynthesisOptions(pregrasp_margin=None)``.)"""
        return self.open()

    def joint_state(self, ctrl: np.ndarray) -> tuple[tuple[str, np.ndarray], ...]:
        """The hand's joint positions once its fingers have come to rest at ``ctrl``: ((joint name in
        the hand's model file, qpos), ...), measured on the hand alone without gravity (about 5 ms,
        then cached; the first call of a hand compiles it, about 15 ms). A scene starts a trial from
        it so that the hand is already in that shape."""
        key = (self.name, tuple(float(c) for c in np.asarray(ctrl, dtype=float).ravel()))
        if key not in _JOINT_STATES:
            if self.name not in _ALONE:  # the hand compiled alone once (~15 ms), each shape ~5 ms
                m = self.spec().compile()
                m.opt.gravity[:] = 0.0
                _ALONE[self.name] = m, mujoco.MjData(m)
            m, d = _ALONE[self.name]
            mujoco.mj_resetData(m, d)
            d.ctrl[:] = key[1]
            for _ in range(int(3.0 / m.opt.timestep)):
                mujoco.mj_step(m, d)
                if d.time > 0.3 and np.abs(d.qvel).max() < 1e-4:
                    break
            widths = {int(mujoco.mjtJoint.mjJNT_FREE): 7, int(mujoco.mjtJoint.mjJNT_BALL): 4}
            _JOINT_STATES[key] = tuple(
                (
                    m.joint(j).name,
                    d.qpos[m.jnt_qposadr[j] : m.jnt_qposadr[j] + widths.get(int(m.jnt_type[j]), 1)].copy(),
                )
                for j in range(m.njnt)
            )
        return _JOINT_STATES[key]

    def bind(self, model: mujoco.MjModel, prefix: str, base_body: str) -> HandBinding:
        """Resolve the hand's names in a compiled scene whose hand was attached with ``prefix``.

        Raises:
            HandModelError: a name of the hand is missing from the model.
        """
        try:
            pad_body_ids = [model.body(prefix + b).id for b in self.pad_bodies]
            root_ids = [model.body(prefix + b).id for b in self.touch_roots]
            site_ids = [model.site(prefix + name).id for name in self.touch_sites]
            base_id = model.body(base_body).id
        except KeyError as err:
            raise HandModelError(f"{self.name}: {err} is not in the scene model") from err
        body_ids = [base_id] + [
            i for i in range(model.nbody) if model.body(i).name.startswith(prefix) and i != base_id
        ]
        subtree = np.zeros(model.nbody, dtype=bool)
        subtree[body_ids] = True
        geom_mask = subtree[model.geom_bodyid] & ((model.geom_contype != 0) | (model.geom_conaffinity != 0))
        pad_of_body = np.full(model.nbody, -1)
        for pad, root in enumerate(root_ids):
            for body in range(model.nbody):  # bodies in the subtree of the finger root
                b = body
                while b > 0 and b != root:
                    b = model.body_parentid[b]
                if b == root:
                    pad_of_body[body] = pad
        if (pad_of_body[pad_body_ids] != np.arange(len(pad_body_ids))).any():
            raise HandModelError(f"{self.name}: each pad body must lie in its touch root's subtree")
        pad_of_geom = np.where(geom_mask, pad_of_body[model.geom_bodyid], -1)
        act = [i for i in range(model.nu) if model.actuator(i).name.startswith(prefix)]
        if len(act) != len(self.open()):
            raise HandModelError(f"{self.name}: found {len(act)} actuators, expected {len(self.open())}")
        return HandBinding(
            hand=self,
            model=model,
            body_ids=np.asarray(body_ids),
            geom_ids=np.flatnonzero(geom_mask),
            pad_of_geom=pad_of_geom,
            actuator_ids=np.asarray(act),
            site_ids=np.asarray(site_ids),
        )

    def gripper_spec(self, *, measure: bool = False) -> GripperSpec:
        """The hand's :class:`planner.GripperSpec`: the shipped one (``assets/grippers/``), or measured
        on the model (``measure=True``, or nothing shipped; about a second).

        Raises:
            HandModelError: the hand is not a two-pad gripper.
        """
        path = GRIPPER_SPECS_DIR / f"{self.name}.json"
        if not measure and path.is_file():
            return GripperSpec.load(path)
        from sim.hand_geometry import measure_gripper_spec

        return measure_gripper_spec(self)

    @property
    def touch_sites(self) -> tuple[str, ...]:
        """Names (without the scene's prefix) of the sites at the pad/fingertip centres."""
        return tuple(f"{b}_touch" for b in self.pad_bodies)

    @property
    def approach_axis(self) -> np.ndarray:
        """(3,) unit approach direction (palm -> object) in the hand base frame."""
        return quat_to_mat(self.pose_grasp_in_base[3:])[:, 2]

    @property
    def closing_axis(self) -> np.ndarray:
        """(3,) unit closing direction in the hand base frame."""
        return quat_to_mat(self.pose_grasp_in_base[3:])[:, 0]

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r})"


class _OneActuatorJaws(Hand):
    """A parallel-jaw hand driven by one actuator, open at ctrl 0, whose opening is a measured table:
    ``_PRESHAPE_OPENING`` (m, decreasing) at ``_PRESHAPE_CTRL``."""

    _CLOSED_CTRL: float
    _PRESHAPE_CTRL: np.ndarray
    _PRESHAPE_OPENING: np.ndarray

    def open(self) -> np.ndarray:
        return np.array([0.0])

    def close(self) -> np.ndarray:
        return np.array([self._CLOSED_CTRL])

    def preshape(self, opening: float) -> np.ndarray:
        o = np.clip(float(opening), self._PRESHAPE_OPENING[-1], self._PRESHAPE_OPENING[0])
        return np.array(
            [self._round_ctrl(np.interp(o, self._PRESHAPE_OPENING[::-1], self._PRESHAPE_CTRL[::-1]))]
        )

    @staticmethod
    def _round_ctrl(ctrl: float) -> float:
        return float(ctrl)


class Robotiq2F85(_OneActuatorJaws):
    """Robotiq 2F-85 parallel gripper.

    Measured on the Menagerie model (gravity off, ctrl held 2 s): the pads move along base +-x; their
    box centres are 93.2 mm apart at ctrl 0 (85 mm between the pad faces) and meet near ctrl 255; the
    pads' centre rises from z = 141.6 mm (open) to 155 mm (closed) above the file origin, 150 mm at a
    60 mm aperture, which is taken as the grasp centre. Closing fully takes ~0.45 s.
    """

    name = "robotiq_2f85"
    entry = "2f85"
    max_aperture = 0.085
    pose_grasp_in_base = np.array([0.0, 0.0, 0.150, 1.0, 0.0, 0.0, 0.0])
    pad_bodies = ("left_pad", "right_pad")
    touch_roots = ("left_follower", "right_follower")
    min_pads = 2
    closing_s = 0.6

    def _pad_site_offsets(self) -> list[list[float]]:
        # Centre of the two pad boxes (pad_box1/pad_box2 defaults of the model).
        return [[0.0, -0.0026, 0.01875]] * 2

    # Opening between the pad faces (m) at ctrl 0, 15, ..., 240, each settled without gravity until still
    # (``Hand.joint_state``); ctrl 255 shuts the pads. A test holds the table to the model.
    _PRESHAPE_CTRL = np.arange(0.0, 241.0, 15.0)
    _PRESHAPE_OPENING = 1e-3 * np.array(
        [85.16, 80.78, 76.24, 71.57, 66.75, 61.82, 56.77, 51.62, 46.37, 41.04, 35.64, 30.17, 24.65, 19.10,
         13.51, 7.91, 2.30]
    )  # fmt: skip

    _CLOSED_CTRL = 255.0

    @staticmethod
    def _round_ctrl(ctrl: float) -> float:
        # the whole ctrl unit at or below the table's value: at most 0.37 mm wider than asked and
        # than the hand synthesis swept: each pad at most 0.19 mm a side farther out
        return float(np.floor(ctrl))


class WonikAllegro(Hand):
    """Wonik Allegro right hand (16 position actuators), closed by a one-parameter synergy.

    The palm faces +z of the file frame and the fingers point along +x. Open: fingers straight, thumb
    abducted beside the palm (out of the way of the approach). Closed: every finger joint flexes by
    ``_FLEX`` while the thumb swings into opposition and flexes as much. Measured without gravity (tip
    sites, 2 s per closure): the thumb tip sits beside the fingers (y = -50 mm at 70 % closure), so
    the thumb -> fingers direction is not +x but turned about +z, by 28 deg at 80 % closure (gap 70 mm),
    25 deg at 85 % (58 mm) and 22 deg at 90 % (47 mm). The grasp frame is taken at 85 %: origin
    midway between the thumb tip and the fingertips' centroid, (17.6, -12.3, 86.6) mm, +x turned
    25.4 deg about +z (the closing direction), +z the palm normal (the approach).
    """

    name = "wonik_allegro"
    entry = "right_hand"
    max_aperture = 0.10
    # 85 % closure, see the class docstring: +x turned 25.4 deg about +z (quaternion w, x, y, z).
    pose_grasp_in_base = np.array(
        [0.0176, -0.0123, 0.0866, np.cos(np.deg2rad(12.7)), 0.0, 0.0, np.sin(np.deg2rad(12.7))]
    )
    pad_bodies = ("ff_tip", "mf_tip", "rf_tip", "th_tip")
    touch_roots = ("ff_distal", "mf_distal", "rf_distal", "th_distal")
    min_pads = 2
    closing_s = 1.0
    _FLEX = 0.9  # rad, flexion of each finger joint when closed
    _THUMB_ABDUCTED, _THUMB_OPPOSED, _THUMB_ROLL = 0.263, 1.396, 0.4  # rad, thumb joints 0 and 1

    def _pad_site_offsets(self) -> list[list[float]]:
        return [[0.0, 0.0, 0.019]] * 3 + [[0.0, 0.0, 0.035]]

    def _targets(self, closure: float) -> np.ndarray:
        ctrl = np.zeros(16)
        for finger in range(3):
            ctrl[4 * finger + 1 : 4 * finger + 4] = closure * self._FLEX
        ctrl[12] = self._THUMB_ABDUCTED + closure * (self._THUMB_OPPOSED - self._THUMB_ABDUCTED)
        ctrl[13] = self._THUMB_ROLL
        ctrl[14:16] = closure * self._FLEX
        return ctrl

    def open(self) -> np.ndarray:
        return self._targets(0.0)

    def close(self) -> np.ndarray:
        return self._targets(1.0)


class UmiGripper(_OneActuatorJaws):
    """The UMI gripper (Chi et al., Universal Manipulation Interface): two fingers on a linear rail,
    moved together by one position actuator on a tendon (each finger's travel, 0 to 50 mm) against a
    100 N/m spring that opens them.

    The Menagerie file gives the gripper six joints of its own (``gripper_joint_x`` ... ``_rz``) to
    float it; here the scene moves the hand base, so :meth:`spec` removes them and their actuators.
    Without them the gripper's body is welded to its parent, and MuJoCo's parent-child contact filter
    does not apply when that parent is the world (the hand compiled alone): the finger holders are
    excluded from contact with the body explicitly.

    Measured on the model (gravity off, ctrl held until still): the holder's and the finger's hulls
    are flush on the inside, flat at x = +-41.7 mm (83.4 mm apart) when open, over y = 45..201 mm (the
    fingers point along the file's +y) and z = 88..126 mm; the body (base link) reaches y = 67.7 mm,
    its hull z = 1.5..185.6 mm (the handle). A finger settles at 0.833 x ctrl from open (the actuator's
    kp 1000 on the half-sum tendon against the spring), so the fingers meet at ctrl 0.05 and squeeze
    an 80 mm object with about 23 N each, a 20 mm one with about 6 N. Grasp frame: origin midway
    between the inner faces (y = 123 mm, z = 107 mm), +z along the file's +y, +x the closing direction.
    """

    name = "umi_gripper"
    entry = "umi_gripper"
    max_aperture = 0.083
    # +z along the file's +y: a -90 deg turn about x (quaternion w, x, y, z)
    pose_grasp_in_base = np.array([0.0, 0.123, 0.107, np.sqrt(0.5), -np.sqrt(0.5), 0.0, 0.0])
    pad_bodies = ("left_finger_holder", "right_finger_holder")
    touch_roots = ("left_finger_holder", "right_finger_holder")
    min_pads = 2
    closing_s = 0.6
    _BODY = "umi_base"  # the name given to the file's unnamed gripper body

    def spec(self) -> mujoco.MjSpec:
        spec = super().spec()
        for joint in list(spec.joints):
            if joint.name.startswith("gripper_joint_"):
                spec.delete(joint)
        for actuator in list(spec.actuators):
            if actuator.name.startswith("gripper_joint_"):
                spec.delete(actuator)
        spec.worldbody.first_body().name = self._BODY
        for pad in self.pad_bodies:
            spec.add_exclude(bodyname1=self._BODY, bodyname2=pad)
        return spec

    def _pad_site_offsets(self) -> list[list[float]]:
        # 3 mm inside each inner face, at the grasp centre (the holders' frames are the file's, 110 mm up)
        return [[-0.0447, 0.123, -0.003], [0.0447, 0.123, -0.003]]

    # Opening between the inner faces (m) at ctrl 0, 0.005, ..., 0.05, each settled from open without
    # gravity until still (``Hand.joint_state``). A test holds the table to the model.
    _PRESHAPE_CTRL = np.linspace(0.0, 0.05, 11)
    _PRESHAPE_OPENING = 1e-3 * np.array(
        [83.44, 74.98, 66.99, 58.74, 50.34, 41.94, 33.54, 25.15, 16.75, 8.36, 0.13]
    )

    _CLOSED_CTRL = 0.05


#: ``Hand.joint_state``'s cache: (hand name, ctrl) -> joint states.
_JOINT_STATES: dict[tuple[str, tuple[float, ...]], tuple[tuple[str, np.ndarray], ...]] = {}
#: The hands compiled alone, without gravity, for ``Hand.joint_state``: name -> (model, data).
_ALONE: dict[str, tuple[mujoco.MjModel, mujoco.MjData]] = {}

_HAND_CLASSES: dict[str, type[Hand]] = {
    "robotiq_2f85": Robotiq2F85,
    "wonik_allegro": WonikAllegro,
    "umi_gripper": UmiGripper,
}
HANDS: tuple[str, ...] = tuple(_HAND_CLASSES)
#: The hands the planner plans for (two pads: a ``GripperSpec``); the others run in ``geongrasp trial``.
PLANNED_HANDS: tuple[str, ...] = ("robotiq_2f85", "umi_gripper")


def load_hand(name: str | Hand) -> Hand:
    """The hand called ``name`` (one of :data:`HANDS`); a :class:`Hand` passes through.

    Raises:
        HandModelError: unknown name, or the model file cannot be found (see ``MENAGERIE_ROOT``).
    """
    if isinstance(name, Hand):
        return name
    if name not in _HAND_CLASSES:
        raise HandModelError(f"unknown hand {name!r}; accepted: {', '.join(HANDS)}")
    hand = _HAND_CLASSES[name]()
    hand_model_path(hand.name, hand.entry)  # fail early and clearly when the model is absent
    return hand
