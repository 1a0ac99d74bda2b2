"""Depth images as input: camera intrinsics and pose, back-projection, the support plane, the object.

What an RGB-D driver gives (a 16-bit PNG of depth in millimetres, or a ``.npy`` in metres, and the
camera's intrinsics, as in a ROS ``camera_info``) becomes the point cloud perception takes:

1. :mod:`planner.perception.depth_images` reads the camera JSON into a ``CameraInfo`` and the image
   in metres, and back-projects every reading into the frame of the camera's pose (the camera frame
   when the JSON has no pose), with the camera centre as each point's sensor origin.
2. :func:`remove_support_plane` finds the table by RANSAC and keeps what lies above it (on the
   cameras' side); :func:`crop_object` keeps the largest connected cluster and those near it, or the
   points in a box.
3. Perception wants z up with the object resting on the table. When the table's normal is more than
   ``LEVEL_ANGLE_DEG`` from +z of the input frame (no pose given: the camera frame, z forward), the
   cloud is *levelled*: rotated into a frame whose z is the table's normal, whose origin is on the
   table below the object and whose x is the cameras' viewing direction along the table.
   :class:`DepthCloud` carries the transform back, so results (grasp poses, superquadrics) are
   reported in the frame the caller gave.

:func:`load_depth_cloud` does all of it. No MuJoCo here: the simulated camera that writes such files
lives in ``sim/camera.py``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from planner.errors import InputError, PointCloudError
from planner.perception.depth_images import (
    depth_to_points,
    read_camera,
    read_depth,
    transform_points,
)

__all__ = [
    "Plane",
    "DepthCloud",
    "remove_support_plane",
    "crop_object",
    "load_depth_cloud",
    "PLANE_THRESHOLD_M",
    "LEVEL_ANGLE_DEG",
    "JOIN_GAP_M",
]

#: Points within this distance of the support plane (or below it) are the table, metres.
PLANE_THRESHOLD_M = 0.005
#: A table normal farther than this from +z of the input frame makes the cloud levelled, degrees.
LEVEL_ANGLE_DEG = 10.0
#: RANSAC: plane hypotheses drawn, and points each is scored on (a random subset).
RANSAC_HYPOTHESES = 256
RANSAC_SCORED_POINTS = 4000
#: The neighbourhood radius linking object points into one cluster: this many pixel footprints at the
#: median depth, and at least ``MIN_CLUSTER_RADIUS_M``.
CLUSTER_PIXELS = 3.0
MIN_CLUSTER_RADIUS_M = 0.01
#: Clusters this close to the object's are part of it (a handle seen apart from its body), metres.
JOIN_GAP_M = 0.03


@dataclass(frozen=True)
class Plane:
    """A plane ``normal . x = offset``; ``normal`` (3,) unit, pointing to the side the cameras are on.

    Attributes:
        normal: (3,) unit normal. offset: metres. inliers: points within the threshold when found.
    """

    normal: np.ndarray
    offset: float
    inliers: int = 0

    def distance(self, points: np.ndarray) -> np.ndarray:
        """(N,) signed distances of (N, 3) points, metres, positive on the normal's side."""
        return np.asarray(points, dtype=np.float64) @ self.normal - self.offset


@dataclass(frozen=True, eq=False)
class DepthCloud:
    """The object's points out of depth images, ready for perception.

    Attributes:
        points: (N, 3) float64 metres, the perception frame (z up, the table at ``support_z``).
        origins: (N, 3) float64 metres, perception frame: the centre of the camera that saw each point.
        transform: (4, 4) the perception frame in the input frame: ``transform_points(points,
            transform)`` gives the points in the frame of the camera pose (the camera frame without a
            pose); identity unless ``levelled``.
        levelled: whether the cloud was rotated into a z-up frame (see the module doc).
        plane: the support plane in the input frame.
        support_z: height of the support plane below the object in the perception frame, metres.
        readings: valid depth pixels read. table_points: of them, on or below the plane.
    """

    points: np.ndarray
    origins: np.ndarray
    transform: np.ndarray
    levelled: bool
    plane: Plane
    support_z: float
    readings: int
    table_points: int


def remove_support_plane(
    points: np.ndarray,
    *,
    rng: np.random.Generator | int,
    threshold: float = PLANE_THRESHOLD_M,
    viewpoint: np.ndarray | None = None,
) -> tuple[Plane, np.ndarray]:
    """Find the support plane by RANSAC and what lies above it.

    The plane with the most points within ``threshold`` (hypotheses from random point triples, scored on
    a random subset) is refined by least squares on its inliers, twice. Its normal is turned toward
    ``viewpoint`` (a camera centre: a camera sees the top of its table), or, without one, toward the
    side holding most of the points off the plane.

    Args:
        points: (N, 3) metres, N >= 3.
        rng: generator or seed (same seed, same plane).
        threshold: inlier distance, metres.
        viewpoint: (3,) a point on the cameras' side of the table, or None.

    Returns:
        The plane and an (N,) bool mask of the points more than ``threshold`` above it.

    Raises:
        PointCloudError: fewer than 3 points, or no plane through them (all collinear).
    """
    pts = np.asarray(points, dtype=np.float64)
    if len(pts) < 3:
        raise PointCloudError(f"{len(pts)} point(s): a support plane needs at least 3")
    gen = np.random.default_rng(rng)
    tri = pts[gen.integers(0, len(pts), size=(RANSAC_HYPOTHESES, 3))]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(normals, axis=1)
    good = norm > 1e-12
    if not good.any():
        raise PointCloudError("no support plane: the points are collinear or repeated")
    normals = normals[good] / norm[good, None]
    offsets = np.einsum("ij,ij->i", normals, tri[good, 0])
    scored = pts[gen.choice(len(pts), size=min(len(pts), RANSAC_SCORED_POINTS), replace=False)]
    counts = (np.abs(scored @ normals.T - offsets) <= threshold).sum(axis=0)
    best = int(np.argmax(counts))
    normal, offset = normals[best], offsets[best]
    for _ in range(2):  # least squares on the inliers of the whole cloud
        inlier = np.abs(pts @ normal - offset) <= threshold
        if inlier.sum() < 3:
            break
        centre = pts[inlier].mean(axis=0)
        normal = np.linalg.svd(pts[inlier] - centre, full_matrices=False)[2][2]
        offset = float(normal @ centre)
    signed = pts @ normal - offset
    if viewpoint is not None:
        flip = float(np.asarray(viewpoint, dtype=np.float64) @ normal - offset) < 0.0
    else:
        flip = (signed < -threshold).sum() > (signed > threshold).sum()
    if flip:
        normal, offset, signed = -normal, -offset, -signed
    plane = Plane(normal=normal, offset=float(offset), inliers=int((np.abs(signed) <= threshold).sum()))
    return plane, signed > threshold


def crop_object(
    points: np.ndarray, *, radius: float = MIN_CLUSTER_RADIUS_M, join: float = JOIN_GAP_M, box=None
) -> np.ndarray:
    """The object among the points above the table: inside ``box``, or the largest connected cluster
    with the clusters near it.

    One view splits an object where its visible surfaces do not meet: a mug's handle, seen beside the
    body whose side it joins is hidden, is a cluster of its own a couple of centimetres away. So the
    clusters within ``join`` of the kept points are kept too (repeatedly); two objects standing closer
    than that are taken as one (give a box to tell them apart).

    Args:
        points: (N, 3) metres.
        radius: points closer than this are linked into one cluster, metres.
        join: clusters this close to the kept ones are kept, metres.
        box: (2, 3) lowest and highest corner of an axis-aligned box in the frame of ``points``
            (metres), or None for the clusters.

    Returns:
        (N,) bool mask of the object's points.

    Raises:
        InputError: a malformed box.
    """
    pts = np.asarray(points, dtype=np.float64)
    if box is not None:
        b = np.asarray(box, dtype=np.float64)
        if b.shape != (2, 3) or not np.isfinite(b).all() or (b[0] > b[1]).any():
            raise InputError("box must be (2, 3): its lowest corner (x, y, z) then its highest, metres")
        return ((pts >= b[0]) & (pts <= b[1])).all(axis=1)
    if len(pts) == 0:
        return np.zeros(0, dtype=bool)
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    pairs = cKDTree(pts).query_pairs(radius, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(pts), len(pts)))
    n, label = connected_components(graph, directed=False)
    kept = np.zeros(n, dtype=bool)
    kept[np.argmax(np.bincount(label))] = True
    while not kept.all():
        rest = ~kept[label]
        gap = np.full(n, np.inf)
        np.minimum.at(gap, label[rest], cKDTree(pts[~rest]).query(pts[rest], distance_upper_bound=join)[0])
        near = gap <= join
        if not near.any():
            break
        kept |= near
    return kept[label]


def _levelling(plane: Plane, object_points: np.ndarray, forward: np.ndarray) -> np.ndarray:
    """(4, 4) the levelled frame in the input frame: z the plane's normal, origin on the plane below the
    object's centroid, x the cameras' mean viewing direction along the plane."""
    z = plane.normal
    x = forward - (forward @ z) * z
    if np.linalg.norm(x) < 1e-6:  # a camera looking straight down: any horizontal x
        x = np.cross(z, [1.0, 0.0, 0.0] if abs(z[0]) < 0.9 else [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    centre = object_points.mean(axis=0)
    out = np.eye(4)
    out[:3, :3] = np.column_stack([x, np.cross(z, x), z])
    out[:3, 3] = centre - plane.distance(centre[None])[0] * z
    return out


def load_depth_cloud(
    depth_paths: str | Path | Sequence[str | Path],
    camera_paths: str | Path | Sequence[str | Path],
    *,
    rng: np.random.Generator | int,
    box=None,
    threshold: float = PLANE_THRESHOLD_M,
) -> DepthCloud:
    """The object's point cloud from one or more depth images and their camera files.

    Reads each image with its camera (paired in order; several images need poses in one world frame),
    back-projects, removes the support plane (:func:`remove_support_plane`), keeps the object
    (:func:`crop_object`: inside ``box``, given in the input frame, or the largest cluster and those
    near it) and
    levels the cloud when the table is not level in the input frame (module doc).

    Raises:
        FileFormatError: a missing or malformed image or camera file; UnitsError: wrong units.
        InputError: images and cameras that do not pair up, or several images without poses.
        PointCloudError: no readings (an image of zeros), nothing above the table, an empty box.
    """
    points, origins, cameras, names = _readings(depth_paths, camera_paths)
    plane, above = remove_support_plane(points, rng=rng, threshold=threshold, viewpoint=origins.mean(axis=0))
    if not above.any():
        raise PointCloudError(
            f"{names}: no points above the support plane ({plane.inliers} of {len(points)} readings on it): "
            f"the image shows no object standing on a table, or one thinner than {1e3 * threshold:g} mm"
        )
    # the cluster radius follows the pixel footprint at the object's range
    reach = float(np.median(np.linalg.norm(points[above] - origins[above], axis=1)))
    radius = max(MIN_CLUSTER_RADIUS_M, CLUSTER_PIXELS * reach / min(min(c.fx, c.fy) for c in cameras))
    idx = np.flatnonzero(above)
    keep = idx[crop_object(points[idx], radius=radius, box=box)]
    if len(keep) == 0:
        raise PointCloudError(
            f"{names}: no point above the support plane lies inside the box {np.asarray(box).tolist()}"
        )
    forward = np.mean([c.camera_to_world[:3, 2] for c in cameras], axis=0)
    return DepthCloud(
        **_on_the_table(plane, points[keep], origins[keep], forward),
        plane=plane,
        readings=len(points),
        table_points=int(len(points) - above.sum()),
    )


def _readings(depth_paths, camera_paths) -> tuple[np.ndarray, np.ndarray, list, str]:
    """Every reading of the images (paired in order with their cameras): points (N, 3), their
    sensor origins (N, 3), the cameras and the images' names (for messages)."""
    depths = [depth_paths] if isinstance(depth_paths, (str, Path)) else list(depth_paths)
    cams = [camera_paths] if isinstance(camera_paths, (str, Path)) else list(camera_paths)
    if not depths or len(depths) != len(cams):
        raise InputError(
            f"give one camera file per depth image; got {len(depths)} image(s), {len(cams)} camera(s)"
        )
    cameras = [read_camera(c) for c in cams]
    if len(cameras) > 1 and any(c.pose is None for c in cameras):
        raise InputError('several depth images need a "pose" in every camera file (one world frame)')
    clouds = [depth_to_points(read_depth(d, c), c) for d, c in zip(depths, cameras, strict=True)]
    points = np.concatenate([p for p, _ in clouds])
    names = ", ".join(map(str, depths))
    if len(points) == 0:
        raise PointCloudError(f"{names}: no depth readings (every pixel is 0 or NaN)")
    if len(points) < 3:
        raise PointCloudError(
            f"{names}: only {len(points)} depth reading(s); a table and an object need more"
        )
    return points, np.concatenate([o for _, o in clouds]), cameras, names


def _on_the_table(plane: Plane, obj: np.ndarray, origins: np.ndarray, forward: np.ndarray) -> dict:
    """The object's points and origins (N, 3) in the frame perception takes, and that frame: levelled
    (module doc) when the table's normal is more than ``LEVEL_ANGLE_DEG`` from +z, the cameras
    looking along ``forward`` (3,); as :class:`DepthCloud`'s fields ``points``, ``origins``,
    ``transform``, ``levelled`` and ``support_z``."""
    tilt = np.degrees(np.arccos(np.clip(plane.normal[2], -1.0, 1.0)))
    if tilt > LEVEL_ANGLE_DEG:
        frame = _levelling(plane, obj, forward)
        inverse = np.linalg.inv(frame)
        obj, origins, support_z = transform_points(obj, inverse), transform_points(origins, inverse), 0.0
    else:
        frame = np.eye(4)
        centre = obj.mean(axis=0)
        support_z = float(centre[2] - plane.distance(centre[None])[0] / plane.normal[2])
    levelled = bool(tilt > LEVEL_ANGLE_DEG)
    return dict(points=obj, origins=origins, transform=frame, levelled=levelled, support_z=support_z)
