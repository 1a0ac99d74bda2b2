"""Sensor models: turn an object (or any mesh) into a noisy point cloud with ground-truth part labels.

``laser`` is a dense, area-uniform scan of the whole surface (an open container's inner wall and floor
too, in proportion to their area: 44 % of the built-in mug's points, more than a scan through its
opening would see). ``inhand`` mimics the paper's in-hand
exploration with a magnetic tracker (Faria et al., Fig. 2): a fingertip follows contours of the
object from the top down in strokes (loops around the main axis at irregular spacing, plus a few
strokes down the profile), at varying speed and with gaps between strokes, with 3 mm tracker noise.
A depth camera lives in ``sim/camera.py``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import trimesh

from planner.errors import InputError, MeshError, UnitsError
from sim.meshes import check_metres
from sim.objects import DailyObject, sample_surface

__all__ = ["PointCloud", "laser", "inhand", "SENSORS", "as_rng", "scan_surface"]

# In-hand stroke model (see inhand)
#: Fraction of each stroke's contour that is followed before the finger lifts off (uniform range).
_COVERAGE = (0.6, 1.0)
#: Gamma shape of the per-stroke dwell time factor (mean 1; smaller = more uneven between strokes).
_DWELL_SHAPE = 3.0
#: Amplitude of the log-speed variation along a stroke.
_SPEED_LOG_AMPLITUDE = 0.8
#: Ranges of the number of horizontal loops, and of vertical sweeps per horizontal axis.
_N_LOOPS = (6, 11)
_N_SWEEPS = (2, 5)


@dataclass(frozen=True)
class PointCloud:
    """A simulated scan.

    Attributes:
        points: (N, 3) float64, metres, object frame.
        labels: (N,) int64 part index into ``DailyObject.parts`` of the surface point each sample was
            taken from, or None when the source had no parts (a plain mesh).
        sensor: name of the sensor model that produced it.
        origins: (N, 3) float64 position of the sensor that saw each point (a depth camera's centre),
            metres, object frame; None when the sensor has no single viewpoint per point.
        support_z: height of the table the object stands on when the sensor saw one (a depth camera
            sees the table around the object, as a real one does: ``perceive(..., support_z=)``).
    """

    points: np.ndarray
    labels: np.ndarray | None
    sensor: str
    origins: np.ndarray | None = None
    support_z: float | None = None

    def __len__(self) -> int:
        return len(self.points)


# --------------------------------------------------------------------------------------------------
# Input validation
# --------------------------------------------------------------------------------------------------


def as_rng(rng) -> np.random.Generator:
    """``rng`` itself if a Generator, else a new one seeded by the non-negative int ``rng``.

    Raises:
        InputError: anything else (None included: every scan is seeded).
    """
    if isinstance(rng, np.random.Generator):
        return rng
    if isinstance(rng, (int, np.integer)) and not isinstance(rng, bool) and rng >= 0:
        return np.random.default_rng(int(rng))
    raise InputError(f"rng must be a numpy.random.Generator or a non-negative int seed; got {rng!r}")


def _count(n_points, minimum: int = 1) -> int:
    if isinstance(n_points, bool) or not isinstance(n_points, (int, np.integer)) or n_points < minimum:
        raise InputError(f"n_points must be an integer >= {minimum}; got {n_points!r}")
    return int(n_points)


def _sigma(sigma) -> float:
    try:
        s = float(sigma)
    except (TypeError, ValueError):
        raise InputError(f"sigma must be a number of metres >= 0; got {sigma!r}") from None
    if not np.isfinite(s) or s < 0.0:
        raise InputError(f"sigma must be a finite number of metres >= 0; got {sigma!r}")
    if s > 0.05:
        raise UnitsError(
            f"sigma = {s:g} m is larger than 5 cm; sigma is in metres (millimetres? divide by 1000)"
        )
    return s


def scan_surface(source) -> tuple[trimesh.Trimesh, np.ndarray | None]:
    """The mesh a sensor sees and its (F,) face part labels (None for a plain mesh).

    Args:
        source: a :class:`DailyObject` (or anything with ``mesh`` and ``face_labels``) or a
            ``trimesh.Trimesh`` in metres.

    Raises:
        InputError: another type. MeshError: no faces, non-finite vertices or no area.
        UnitsError: extent over ``MAX_EXTENT_M`` (millimetres?).
    """
    if isinstance(source, DailyObject) or (
        not isinstance(source, trimesh.Trimesh) and hasattr(source, "mesh") and hasattr(source, "face_labels")
    ):
        return source.mesh, np.asarray(source.face_labels)
    if not isinstance(source, trimesh.Trimesh):
        raise InputError(f"source must be a DailyObject or a trimesh.Trimesh; got {type(source).__name__}")
    if len(source.faces) == 0 or len(source.vertices) < 3:
        raise MeshError("mesh has no faces: nothing to scan")
    check_metres(source.vertices)
    if not source.area > 0.0:
        raise MeshError("mesh has zero surface area: nothing to scan")
    return source, None


def _noisy(points: np.ndarray, sigma: float, rng: np.random.Generator) -> np.ndarray:
    return points + rng.normal(0.0, sigma, points.shape) if sigma > 0.0 else points


# --------------------------------------------------------------------------------------------------
# Laser
# --------------------------------------------------------------------------------------------------


def laser(source, n_points: int = 5000, *, sigma: float = 0.001, rng) -> PointCloud:
    """Dense laser scan: area-uniform samples of the whole surface plus isotropic Gaussian noise.

    Args:
        source: a :class:`DailyObject` (scans its union mesh, labels every point with its part) or a
            ``trimesh.Trimesh`` in metres (every face is scanned; no labels).
        n_points: number of points.
        sigma: standard deviation of the noise per axis, metres.
        rng: ``numpy.random.Generator`` or an int seed.

    Returns:
        A :class:`PointCloud` with (n_points, 3) points.

    Raises:
        InputError: bad count, sigma, rng or source type; MeshError / UnitsError for a bad mesh.
    """
    n, s, gen = _count(n_points), _sigma(sigma), as_rng(rng)
    mesh, face_labels = scan_surface(source)
    face, pts = sample_surface(mesh, n, gen)
    labels = None if face_labels is None else face_labels[face]
    return PointCloud(points=_noisy(pts, s, gen), labels=labels, sensor="laser")


# --------------------------------------------------------------------------------------------------
# In-hand exploration
# --------------------------------------------------------------------------------------------------


def inhand(source, n_points: int = 5000, *, sigma: float = 0.003, rng) -> PointCloud:
    """In-hand exploration: contour-following strokes from the top down, uneven density, tracker noise.

    Args:
        source: a :class:`DailyObject` or a ``trimesh.Trimesh`` in metres.
        n_points: total number of tracker samples.
        sigma: tracker noise per axis, metres (the paper's magnetic tracker: 3 mm).
        rng: ``numpy.random.Generator`` or an int seed.

    Returns:
        A :class:`PointCloud` with (n_points, 3) points.
    """
    n, s, gen = _count(n_points), _sigma(sigma), as_rng(rng)
    mesh, face_labels = scan_surface(source)
    face, pts = _strokes(mesh, n, gen)
    labels = None if face_labels is None else face_labels[face]
    return PointCloud(points=_noisy(pts, s, gen), labels=labels, sensor="inhand")


def _strokes(mesh: trimesh.Trimesh, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Samples along contour strokes: (n,) face indices and (n, 3) points on the surface, metres."""
    tri = mesh.triangles
    lo, hi = mesh.bounds
    centre = (lo + hi) / 2.0
    ext = hi - lo
    planes = _stroke_planes(lo, hi, rng)
    faces, p0, p1, weight, stroke = [], [], [], [], []
    for k, (normal, offset, up, from_top) in enumerate(planes):
        origin = centre + offset * normal
        f, a, b = _section(tri, origin, normal)
        if len(f) == 0:
            continue
        # angular coordinate of each segment around the stroke's centre, in the plane, 0 = "up"
        side = np.cross(normal, up)
        mid = (a + b) / 2.0 - origin
        angle = np.arctan2(mid @ side, mid @ up)
        # the finger lifts off before closing the loop; a sweep runs from the top down both sides
        reach = rng.uniform(*_COVERAGE)
        keep = (
            np.abs(angle) <= reach * np.pi if from_top else np.mod(angle, 2.0 * np.pi) <= reach * 2.0 * np.pi
        )
        speed = _speed_profile(angle, rng)
        length = np.linalg.norm(b - a, axis=1)
        faces.append(f[keep])
        p0.append(a[keep])
        p1.append(b[keep])
        weight.append((length / speed)[keep])
        stroke.append(np.full(int(keep.sum()), k))
    if not faces or not np.concatenate(weight).sum() > 0.0:
        raise MeshError(f"no contour of the mesh (extent {np.round(ext, 4)} m) could be followed")
    faces, p0, p1 = np.concatenate(faces), np.vstack(p0), np.vstack(p1)
    weight, stroke = np.concatenate(weight), np.concatenate(stroke)
    # time spent on each stroke: its length times a random dwell factor
    dwell = rng.gamma(_DWELL_SHAPE, 1.0 / _DWELL_SHAPE, len(planes))
    weight = weight * dwell[stroke]
    cdf = np.cumsum(weight)
    seg = np.minimum(np.searchsorted(cdf, rng.random(n) * cdf[-1], side="right"), len(weight) - 1)
    t = rng.random(n)[:, None]
    return faces[seg], p0[seg] + t * (p1[seg] - p0[seg])


def _stroke_planes(lo: np.ndarray, hi: np.ndarray, rng: np.random.Generator) -> list[tuple]:
    """Stroke planes: (unit normal, offset from the box centre along it, in-plane start, from the top).

    Horizontal loops from the top down at irregular spacing (each starting at a random azimuth),
    then, for each horizontal axis, vertical sweeps over the top and down the sides: the first close
    to the centre plane (the outline people trace first, which runs along handles and spouts), the
    others at irregular spacing across the object.
    """
    ext = hi - lo
    planes = []
    n_loops = int(rng.integers(*_N_LOOPS))
    gaps = rng.dirichlet(np.full(n_loops + 1, 2.0))
    heights = ext[2] / 2.0 - np.cumsum(gaps[:-1]) * ext[2]
    start = rng.uniform(0.0, 2.0 * np.pi, n_loops)
    for z, b in zip(heights, start, strict=True):
        planes.append((np.array([0.0, 0.0, 1.0]), z, np.array([np.cos(b), np.sin(b), 0.0]), False))
    for axis in (0, 1):
        n_sweeps = int(rng.integers(*_N_SWEEPS))
        heading = axis * np.pi / 2.0 + rng.normal(0.0, 0.1, n_sweeps)
        gaps = rng.dirichlet(np.full(n_sweeps, 2.0))
        offsets = ext[axis] * (np.cumsum(gaps) - gaps[-1] / 2.0 - 0.5)
        offsets[0] = rng.normal(0.0, 0.02 * ext[axis])
        for h, off in zip(heading, offsets, strict=True):
            planes.append((np.array([np.cos(h), np.sin(h), 0.0]), off, np.array([0.0, 0.0, 1.0]), True))
    return planes


def _section(tri: np.ndarray, origin: np.ndarray, normal: np.ndarray):
    """Intersect triangles (F, 3, 3) with a plane: (S,) face indices and (S, 3) segment end points."""
    d = (tri - origin) @ normal
    pos = d > 0.0
    n_pos = pos.sum(axis=1)
    crossing = np.flatnonzero((n_pos == 1) | (n_pos == 2))
    t3, d3, p3 = tri[crossing], d[crossing], pos[crossing]
    lone = np.where(n_pos[crossing] == 1, np.argmax(p3, axis=1), np.argmin(p3, axis=1))
    rows = np.arange(len(crossing))
    i0, i1, i2 = lone, (lone + 1) % 3, (lone + 2) % 3
    v0, v1, v2 = t3[rows, i0], t3[rows, i1], t3[rows, i2]
    e0, e1, e2 = d3[rows, i0], d3[rows, i1], d3[rows, i2]
    a = v0 + (e0 / (e0 - e1))[:, None] * (v1 - v0)
    b = v0 + (e0 / (e0 - e2))[:, None] * (v2 - v0)
    return crossing, a, b


def _speed_profile(angle: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Relative fingertip speed along a stroke: a smooth random positive function of the angle."""
    j = np.arange(1, 4)
    amp = rng.normal(0.0, 1.0, 3) / j
    phase = rng.uniform(0.0, 2.0 * np.pi, 3)
    return np.exp(_SPEED_LOG_AMPLITUDE * np.sin(angle[:, None] * j + phase) @ amp)


#: Sensor name -> function ``(source, n_points, *, sigma, rng) -> PointCloud``.
SENSORS: dict[str, Callable[..., PointCloud]] = {"laser": laser, "inhand": inhand}
