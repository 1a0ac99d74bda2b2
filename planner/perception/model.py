"""Results of perception: an object model made of parts, each with a superquadric and a primitive class."""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from planner.perception.superquadric import median_distance

__all__ = ["PartDescriptor", "Part", "ObjectModel"]


@dataclass(frozen=True)
class PartDescriptor:
    """What a part looks like, in terms that compare across objects (used by learning, §4.2).

    Attributes:
        primitive: primitive class name (see ``planner.perception.primitives.PRIMITIVES``).
        size: (3,) semi-axes of the part's superquadric, sorted largest first, metres.
        height: height of the part's centre above the object's lowest point, as a fraction of the
            object's height (0 bottom, 1 top); the world z axis is taken as up.
        radial: horizontal distance of the part's centre from the object's vertical axis (through
            the centroid of all points), as a fraction of the object's horizontal diameter about that
            axis (twice the largest horizontal distance of a point from it).
        volume_fraction: the part's superquadric volume over the sum over all parts, in [0, 1].
    """

    primitive: str
    size: np.ndarray
    height: float
    radial: float
    volume_fraction: float

    @property
    def aspect(self) -> np.ndarray:
        """(2,) middle / largest and smallest / largest semi-axis."""
        return np.array([self.size[1] / self.size[0], self.size[2] / self.size[0]])

    def to_dict(self) -> dict:
        return {
            "primitive": self.primitive,
            "size": [float(v) for v in self.size],
            "height": float(self.height),
            "radial": float(self.radial),
            "volume_fraction": float(self.volume_fraction),
        }

    @classmethod
    def from_dict(cls, d: dict) -> PartDescriptor:
        return cls(
            primitive=str(d["primitive"]),
            size=np.asarray(d["size"], dtype=float),
            height=float(d["height"]),
            radial=float(d["radial"]),
            volume_fraction=float(d["volume_fraction"]),
        )


@dataclass(frozen=True)
class Part:
    """One segment of an object.

    Attributes:
        index: position in ``ObjectModel.parts``.
        points: (M, 3) float64, metres, the input frame: the points assigned to this part.
        point_indices: (M,) int, indices of those points in the cloud given to ``perceive``.
        superquadric: the fitted ``planner.Superquadric``.
        primitive: primitive class name.
        descriptor: the part's :class:`PartDescriptor`.
        fit_residual: median distance of the points the part was fitted to (its inliers; a smaller
            part's points inside the largest part's quick fit are left out, see ``perceive``) to the
            least-squares fit, before that fit was cut to the points' reach, held to the evidence and
            rounded, metres: the cloud's noise as this part tells it
            (``planner.grasping.plan.cloud_noise``).
    """

    index: int
    points: np.ndarray
    point_indices: np.ndarray
    superquadric: object
    primitive: str
    descriptor: PartDescriptor
    fit_residual: float

    @cached_property
    def fit_error(self) -> float:
        """Median Euclidean distance of the part's points to its superquadric's surface, metres (of
        at most 1,000 of them, evenly strided): how well the final superquadric explains them."""
        return median_distance(self.points, self.superquadric, 1000)

    @property
    def centroid(self) -> np.ndarray:
        return self.points.mean(axis=0)


@dataclass(frozen=True)
class ObjectModel:
    """Output of ``planner.perceive``.

    Attributes:
        parts: the parts, largest first.
        labels: (N,) int, the part index of every input point (-1 for points dropped as outliers).
        points: (N, 3) the input cloud, metres.
        grid: the ``OccupancyGrid`` of the cloud (the paper's map), fused on first use: segmentation and
            fits work on the points, and only the demonstrations' overlay reads the grid (building it
            on every call cost 1-7 ms of a 100 ms ``perceive``: ``bench_perception``'s grid column).
        k: number of parts.
        segmentation: name of the segmentation mode used.
        timings_ms: wall time per stage, milliseconds.
        origins: (N, 3) the sensor position that saw each point (``perceive(..., origins=)``), or None.
        evidence: the ``planner.perception.evidence.Evidence`` the fits were held to (synthesis reads
            it for where a contact may stand), or None.
    """

    parts: list[Part]
    labels: np.ndarray
    points: np.ndarray
    _grid: object  # an OccupancyGrid, None, or a zero-argument function that builds one
    segmentation: str
    timings_ms: dict = field(default_factory=dict)
    origins: np.ndarray | None = None
    evidence: object = None

    @property
    def grid(self):
        """The ``OccupancyGrid`` (built now if it was deferred), or None."""
        if callable(self._grid):
            object.__setattr__(self, "_grid", self._grid())
        return self._grid

    @property
    def k(self) -> int:
        return len(self.parts)

    @property
    def primitive_combination(self) -> tuple[str, ...]:
        """Sorted primitive names of the parts: the key of §4.2's tables (e.g. a mug's)."""
        return tuple(sorted(p.primitive for p in self.parts))

    def to_dict(self) -> dict:
        return {
            "k": self.k,
            "segmentation": self.segmentation,
            "parts": [
                {
                    "index": p.index,
                    "primitive": p.primitive,
                    "superquadric": p.superquadric.to_dict(),
                    "n_points": int(len(p.points)),
                    "fit_error_mm": 1000.0 * float(p.fit_error),
                    "descriptor": p.descriptor.to_dict(),
                }
                for p in self.parts
            ],
            "timings_ms": {k: round(float(v), 3) for k, v in self.timings_ms.items()},
        }
