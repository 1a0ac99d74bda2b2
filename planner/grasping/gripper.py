"""What grasp synthesis needs to know of a parallel-jaw hand, shared by the planner and the judge.

A :class:`GripperSpec` describes the hand in its *grasp frame* (DESIGN.md): origin between the pads,
+z the approach direction (palm -> object), +x the closing direction, +y = z x x. Everything is in
metres. The fingers of real grippers do not simply slide: the Robotiq 2F-85's pads ride a four-bar
linkage, so their height along z and the finger links' extent change with the opening. The spec
therefore holds its boxes as tables over the opening (pad faces' distance), sampled from fully open
to closed, and interpolates between them.

``planner`` knows nothing of MuJoCo: ``sim`` measures a spec from the Menagerie model
(``sim.load_hand(name).gripper_spec()``), the measured spec is shipped as JSON, and a test holds the two
to agree. ``GripperSpec.load`` reads such a file.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from planner.errors import FileFormatError, InputError

__all__ = ["GripperSpec", "SCHEMA"]

#: Schema tag of a gripper spec file.
SCHEMA = "geongrasp.gripper/1"


def _floats(value, name: str) -> np.ndarray:
    """``value`` as a float64 array; InputError (not numpy's ValueError) for strings or ragged lists."""
    try:
        return np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(
            f"GripperSpec.{name} must be a (nested) list of numbers; got {type(value).__name__}"
        ) from None


def _array(value, shape: tuple, name: str) -> np.ndarray:
    arr = _floats(value, name)
    if arr.shape != shape or not np.isfinite(arr).all():
        raise InputError(f"GripperSpec.{name} must be finite numbers of shape {shape}; got shape {arr.shape}")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class GripperSpec:
    """A parallel-jaw hand's geometry in its grasp frame (metres).

    Attributes:
        name: the hand's name (a Menagerie name, e.g. ``"robotiq_2f85"``).
        openings: (n,) distances between the pad faces, ascending, from closed to fully open; the
            tables below are sampled at these openings.
        pad_z: (n,) height of the pads' centre along the approach axis at each opening (the grasp
            frame's origin is fixed to the hand, so on a four-bar linkage the pads rise as they close).
        pad_size: (3,) the pad's extent: thickness along x, width along y, height along z.
        finger_boxes: (n, B, 2, 3) the +x finger's collision geometry at each opening as B axis-aligned
            boxes (lower and upper corners); the -x finger is its mirror image in x. The pad is box 0.
        palm_boxes: (P, 2, 3) boxes of the palm (the parts that do not move), lower and upper corners.
        friction: sliding friction coefficient of the pads.
        torsional_friction: the pads' torsional friction, metres (torque about the contact normal per
            newton of normal force: the soft-finger coefficient).
    """

    name: str
    openings: np.ndarray
    pad_z: np.ndarray
    pad_size: np.ndarray
    finger_boxes: np.ndarray
    palm_boxes: np.ndarray
    friction: float
    torsional_friction: float

    def __post_init__(self) -> None:
        openings = _floats(self.openings, "openings").reshape(-1)
        n = len(openings)
        if n < 2 or not np.isfinite(openings).all() or (np.diff(openings) <= 0).any() or openings[0] < 0:
            raise InputError("GripperSpec.openings must be >= 2 ascending, non-negative distances in metres")
        openings.setflags(write=False)
        fingers = _floats(self.finger_boxes, "finger_boxes")
        if fingers.ndim != 4 or fingers.shape[0] != n or fingers.shape[2:] != (2, 3) or fingers.shape[1] < 1:
            raise InputError(
                f"GripperSpec.finger_boxes must be (n, B, 2, 3) with n = {n}; got {fingers.shape}"
            )
        palm = _floats(self.palm_boxes, "palm_boxes")
        if palm.ndim != 3 or palm.shape[1:] != (2, 3):
            raise InputError(f"GripperSpec.palm_boxes must be (P, 2, 3); got {palm.shape}")
        for name, boxes in (("finger_boxes", fingers), ("palm_boxes", palm)):
            if not np.isfinite(boxes).all() or (boxes[..., 1, :] < boxes[..., 0, :]).any():
                raise InputError(f"GripperSpec.{name}: every box needs finite corners with lower <= upper")
            boxes.setflags(write=False)
        values = {
            "openings": openings,
            "pad_z": _array(self.pad_z, (n,), "pad_z"),
            "pad_size": _array(self.pad_size, (3,), "pad_size"),
            "finger_boxes": fingers,
            "palm_boxes": palm,
        }
        if (values["pad_size"] <= 0).any():
            raise InputError("GripperSpec.pad_size must be positive (thickness, width, height) in metres")
        for name in ("friction", "torsional_friction"):
            v = getattr(self, name)
            if (
                isinstance(v, bool)
                or not isinstance(v, int | float | np.number)
                or not np.isfinite(v)
                or v < 0
            ):
                raise InputError(f"GripperSpec.{name} must be a finite number >= 0; got {v!r}")
            values[name] = float(v)
        if not isinstance(self.name, str) or not self.name:
            raise InputError("GripperSpec.name must be a non-empty string")
        for key, v in values.items():
            object.__setattr__(self, key, v)

    # ----------------------------------------------------------------------------------- geometry

    @property
    def max_opening(self) -> float:
        """Widest distance between the pad faces, metres."""
        return float(self.openings[-1])

    @property
    def min_opening(self) -> float:
        """Narrowest distance between the pad faces (fully closed), metres."""
        return float(self.openings[0])

    @property
    def finger_length(self) -> float:
        """How deep an object can enter between the open fingers: from the pad tips to the palm, metres."""
        pad_tip = float(self.pad_z[-1] + 0.5 * self.pad_size[2])
        return pad_tip - float(self.palm_boxes[:, 1, 2].max())

    def pad_center_z(self, width) -> np.ndarray:
        """Height of the pads' centre along +z when they close on an object ``width`` (m) wide."""
        return np.interp(np.asarray(width, dtype=np.float64), self.openings, self.pad_z)

    def finger_boxes_at(self, width) -> np.ndarray:
        """(..., B, 2, 3) boxes of the +x finger at opening ``width`` (m; any shape), interpolated."""
        w = np.clip(np.asarray(width, dtype=np.float64), self.openings[0], self.openings[-1])
        hi = np.clip(np.searchsorted(self.openings, w, side="right"), 1, len(self.openings) - 1)
        lo = hi - 1
        a = (w - self.openings[lo]) / (self.openings[hi] - self.openings[lo])
        a = a[..., None, None, None]
        return (1.0 - a) * self.finger_boxes[lo] + a * self.finger_boxes[hi]

    def hand_boxes(self, width) -> np.ndarray:
        """(..., 2B + P, 2, 3) every box of the hand at opening ``width``: +x finger, -x finger, palm."""
        right = self.finger_boxes_at(width)
        left = right.copy()  # the mirror image in x: lower x = -upper x and upper x = -lower x
        left[..., 0, 0], left[..., 1, 0] = -right[..., 1, 0], -right[..., 0, 0]
        palm = np.broadcast_to(self.palm_boxes, right.shape[:-3] + self.palm_boxes.shape)
        return np.concatenate([right, left, palm], axis=-3)

    # -------------------------------------------------------------------------------- serialisation

    def to_dict(self) -> dict:
        return {
            "schema": SCHEMA,
            "name": self.name,
            "openings": self.openings.tolist(),
            "pad_z": self.pad_z.tolist(),
            "pad_size": self.pad_size.tolist(),
            "finger_boxes": self.finger_boxes.tolist(),
            "palm_boxes": self.palm_boxes.tolist(),
            "friction": self.friction,
            "torsional_friction": self.torsional_friction,
        }

    @classmethod
    def from_dict(cls, d: dict) -> GripperSpec:
        """Inverse of :meth:`to_dict`.

        Raises:
            FileFormatError: not a gripper spec of this schema, or a field is missing or malformed.
        """
        if not isinstance(d, dict) or d.get("schema") != SCHEMA:
            got = d.get("schema") if isinstance(d, dict) else type(d).__name__
            raise FileFormatError(f"not a gripper spec (schema {SCHEMA!r} expected, got {got!r})")
        try:
            return cls(
                name=d["name"],
                openings=d["openings"],
                pad_z=d["pad_z"],
                pad_size=d["pad_size"],
                finger_boxes=d["finger_boxes"],
                palm_boxes=d["palm_boxes"],
                friction=d["friction"],
                torsional_friction=d["torsional_friction"],
            )
        except KeyError as err:
            raise FileFormatError(f"gripper spec: missing field {err}") from None
        except InputError as err:
            raise FileFormatError(f"gripper spec: {err}") from None

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.write_text(json.dumps(self.to_dict(), indent=1) + "\n")
        return path

    @classmethod
    def load(cls, path: str | Path) -> GripperSpec:
        """Read a spec written by :meth:`save`.

        Raises:
            FileFormatError: missing, unreadable or not a gripper spec.
        """
        path = Path(path)
        try:
            d = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
            raise FileFormatError(f"cannot read gripper spec {path}: {err}") from None
        return cls.from_dict(d)

    def __repr__(self) -> str:
        return (
            f"GripperSpec({self.name!r}, "
            f"opening {1e3 * self.min_opening:.1f}-{1e3 * self.max_opening:.1f} mm, "
            f"pad {np.round(1e3 * self.pad_size, 1).tolist()} mm)"
        )
