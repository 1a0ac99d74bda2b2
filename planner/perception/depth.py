"""Depth images as input: camera intrinsics and pose, back-projection, the support plane, the object.

What an RGB-D driver gives (a 16-bit PNG of depth in millimetres, or a ``.npy`` in metres, and the
camera's intrinsics, as in a ROS ``camera_info``) becomes the point cloud perception takes:

1. :func:`read_camera` reads the camera JSON into a :class:`CameraInfo`; :func:`read_depth` reads the
   image in metres; :func:`depth_to_points` back-projects every reading into the frame of the
   camera's pose (the camera frame when the JSON has no pose), with the camera centre as each point's
   sensor origin.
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

import json
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from planner.errors import FileFormatError, InputError, PointCloudError, UnitsError

__all__ = [
    "CameraInfo",
    "Plane",
    "DepthCloud",
    "read_camera",
    "camera_from_dict",
    "read_depth",
    "write_depth_png",
    "depth_to_points",
    "remove_support_plane",
    "crop_object",
    "load_depth_cloud",
    "transform_points",
    "transform_poses",
    "PLANE_THRESHOLD_M",
    "LEVEL_ANGLE_DEG",
    "MAX_DEPTH_M",
    "JOIN_GAP_M",
]

#: Points within this distance of the support plane (or below it) are the table, metres.
PLANE_THRESHOLD_M = 0.005
#: A table normal farther than this from +z of the input frame makes the cloud levelled, degrees.
LEVEL_ANGLE_DEG = 10.0
#: Depths beyond this look like the wrong unit (millimetres read as metres), metres.
MAX_DEPTH_M = 20.0
#: RANSAC: plane hypotheses drawn, and points each is scored on (a random subset).
RANSAC_HYPOTHESES = 256
RANSAC_SCORED_POINTS = 4000
#: The neighbourhood radius linking object points into one cluster: this many pixel footprints at the
#: median depth, and at least ``MIN_CLUSTER_RADIUS_M``.
CLUSTER_PIXELS = 3.0
MIN_CLUSTER_RADIUS_M = 0.01
#: Clusters this close to the object's are part of it (a handle seen apart from its body), metres.
JOIN_GAP_M = 0.03

_CONVENTIONS = ("opencv", "opengl")
#: OpenGL camera axes (x right, y up, looking along -z) in OpenCV ones (x right, y down, z forward).
_GL_TO_CV = np.diag([1.0, -1.0, -1.0])


@dataclass(frozen=True)
class CameraInfo:
    """A pinhole depth camera.

    Attributes:
        width, height: image size, pixels.
        fx, fy: focal lengths, pixels. cx, cy: principal point, pixels (OpenCV: the centre of the
            top-left pixel is (0, 0), u to the right, v down).
        depth_scale: metres per unit of a 16-bit depth PNG (0.001: millimetres).
        pose: (4, 4) camera-to-world transform, metres, in ``convention``; None when the camera file
            has none (points then come out in the camera's own OpenCV frame).
        convention: axes of the camera frame the pose is given in: ``"opencv"`` (x right, y down,
            z forward, as RGB-D drivers and ROS ``camera_info`` have it) or ``"opengl"`` (x right,
            y up, looking along -z). The intrinsics are in pixels either way.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    depth_scale: float = 0.001
    pose: np.ndarray | None = field(default=None, compare=False)
    convention: str = "opencv"

    @property
    def K(self) -> np.ndarray:  # noqa: N802 - the usual name of the intrinsic matrix
        """(3, 3) intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def camera_to_world(self) -> np.ndarray:
        """(4, 4) transform of the OpenCV camera frame into the world frame (identity without a pose)."""
        if self.pose is None:
            return np.eye(4)
        out = np.array(self.pose, dtype=np.float64)
        if self.convention == "opengl":
            out[:3, :3] = out[:3, :3] @ _GL_TO_CV
        return out

    def to_dict(self) -> dict:
        """The camera JSON (:func:`read_camera` reads it back)."""
        doc = {
            "width": int(self.width),
            "height": int(self.height),
            "K": self.K.tolist(),
            "depth_scale": float(self.depth_scale),
            "convention": self.convention,
        }
        if self.pose is not None:
            doc["pose"] = np.asarray(self.pose, dtype=float).tolist()
        return doc

    def to_json(self) -> str:
        """The camera JSON as text, a matrix row a line; K to 1e-6 px and the pose to 1e-9 (m)."""
        doc = self.to_dict()
        doc["K"] = np.round(doc["K"], 6).tolist()
        if "pose" in doc:
            doc["pose"] = np.round(doc["pose"], 9).tolist()

        def value(v) -> str:
            if isinstance(v, list) and v and isinstance(v[0], list):
                rows = ",\n  ".join(json.dumps(r) for r in v)
                return f"[\n  {rows}\n ]"
            return json.dumps(v)

        return "{\n" + ",\n".join(f" {json.dumps(k)}: {value(v)}" for k, v in doc.items()) + "\n}\n"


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

    def to_input_points(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) perception-frame points in the input frame."""
        return transform_points(points, self.transform)

    def to_input_poses(self, poses: np.ndarray) -> np.ndarray:
        """(N, 7) or (7,) perception-frame poses (x y z qw qx qy qz) in the input frame."""
        return transform_poses(poses, self.transform)


# --------------------------------------------------------------------------------------------------
# Rigid transforms
# --------------------------------------------------------------------------------------------------


def transform_points(points: np.ndarray, transform: np.ndarray) -> np.ndarray:
    """(N, 3) points mapped by a (4, 4) rigid transform."""
    pts = np.asarray(points, dtype=np.float64)
    return pts @ transform[:3, :3].T + transform[:3, 3]


def transform_poses(poses: np.ndarray, transform: np.ndarray) -> np.ndarray:
    """Poses (N, 7) or (7,) as x y z qw qx qy qz mapped by a (4, 4) rigid transform (w >= 0 out)."""
    from scipy.spatial.transform import Rotation

    arr = np.asarray(poses, dtype=np.float64)
    one = arr.ndim == 1
    arr = np.atleast_2d(arr)
    out = np.empty_like(arr)
    if len(arr) == 0:
        return out
    out[:, :3] = transform_points(arr[:, :3], transform)
    rot = Rotation.from_matrix(transform[:3, :3]) * Rotation.from_quat(arr[:, [4, 5, 6, 3]])
    xyzw = rot.as_quat()
    wxyz = np.column_stack([xyzw[:, 3], xyzw[:, :3]])
    out[:, 3:] = wxyz * np.where(wxyz[:, :1] < 0, -1.0, 1.0)
    return out[0] if one else out


# --------------------------------------------------------------------------------------------------
# Reading the camera and the image
# --------------------------------------------------------------------------------------------------


def read_camera(path: str | Path) -> CameraInfo:
    """Read a camera JSON (see :func:`camera_from_dict` for the fields).

    Raises:
        FileFormatError: no such file, not JSON, or missing / malformed fields.
        UnitsError: a pose translation that looks like millimetres.
    """
    p = Path(path)
    if not p.is_file():
        raise FileFormatError(f"no such camera file: {p}")
    try:
        doc = json.loads(p.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise FileFormatError(f"{p}: not a camera JSON ({exc})") from None
    return camera_from_dict(doc, name=str(p))


def camera_from_dict(doc, *, name: str = "camera") -> CameraInfo:
    """A :class:`CameraInfo` from the camera JSON's fields.

    Accepted: ``"width"``, ``"height"`` (pixels); the intrinsics as ``"K"`` (or ROS 2's ``"k"``): a
    3x3 matrix as nested rows or 9 numbers row-major, or as ``"fx"``, ``"fy"``, ``"cx"``, ``"cy"``;
    optional ``"depth_scale"`` (metres per PNG unit, default 0.001), ``"pose"`` (4x4 camera-to-world,
    nested rows or 16 numbers, metres) and ``"convention"`` (``"opencv"``, the default, or
    ``"opengl"``). Other fields (a ROS ``camera_info``'s ``header``, ``P``, ...) are ignored;
    distortion coefficients ``"D"`` that are not zero draw a warning (the image is taken as rectified).

    Raises:
        FileFormatError: a missing or malformed field; UnitsError: a pose in millimetres.
    """
    if not isinstance(doc, dict):
        raise FileFormatError(
            f"{name}: a camera JSON is an object with width, height and K (or fx, fy, cx, cy)"
        )
    width, height = (_pixels(doc, key, name) for key in ("width", "height"))
    fx, fy, cx, cy = _intrinsics(doc, name)
    scale = _number(doc.get("depth_scale", 0.001), "depth_scale", name)
    if not 0.0 < scale <= 1.0:
        raise FileFormatError(f"{name}: depth_scale must be metres per depth unit in (0, 1]; got {scale:g}")
    convention = doc.get("convention", "opencv")
    if convention not in _CONVENTIONS:
        raise FileFormatError(
            f"{name}: convention must be one of {', '.join(_CONVENTIONS)}; got {convention!r}"
        )
    pose = None if doc.get("pose") is None else _pose(doc["pose"], name)
    distortion = doc.get("D", doc.get("d"))
    if distortion is not None:
        try:
            nonzero = bool(np.any(np.asarray(distortion, dtype=float) != 0.0))
        except (TypeError, ValueError):
            raise FileFormatError(f"{name}: D must be a list of distortion coefficients") from None
        if nonzero:
            warnings.warn(f"{name}: distortion coefficients ignored (the depth image is taken as rectified)",
                          stacklevel=2)  # fmt: skip
    return CameraInfo(width, height, fx, fy, cx, cy, scale, pose, convention)


def _pixels(doc: dict, key: str, name: str) -> int:
    v = doc.get(key)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not 1 <= v <= 100_000 or v != int(v):
        raise FileFormatError(f"{name}: {key!r} must be a positive whole number of pixels; got {v!r}")
    return int(v)


def _number(v, key: str, name: str) -> float:
    if isinstance(v, bool):
        v = None
    try:
        x = float(v)
    except (TypeError, ValueError):
        raise FileFormatError(f"{name}: {key} must be a number; got {v!r}") from None
    if not np.isfinite(x):
        raise FileFormatError(f"{name}: {key} must be finite; got {v!r}")
    return x


def _matrix(value, n: int, key: str, name: str) -> np.ndarray:
    """``value`` as an (n, n) float matrix: nested rows or n * n numbers row-major.

    Raises:
        FileFormatError: not numbers, or another shape.
    """
    try:
        mat = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise FileFormatError(
            f"{name}: {key} must be a {n}x{n} matrix of numbers (nested rows or {n * n} numbers)"
        ) from None
    if mat.size != n * n or mat.ndim not in (1, 2) or (mat.ndim == 2 and mat.shape != (n, n)):
        raise FileFormatError(
            f"{name}: {key} must be a {n}x{n} matrix (nested rows or {n * n} numbers row-major); "
            f"got shape {mat.shape}"
        )
    return mat.reshape(n, n)


def _intrinsics(doc: dict, name: str) -> tuple[float, float, float, float]:
    key = "K" if "K" in doc else ("k" if "k" in doc else None)
    if key is not None:
        k = doc[key]
        if isinstance(k, dict) and "data" in k:  # OpenCV FileStorage style {"rows", "cols", "data"}
            k = k["data"]
        mat = _matrix(k, 3, key, name)
        if not np.isfinite(mat).all():
            raise FileFormatError(f"{name}: {key} has NaN or inf entries")
        if not np.allclose(mat[2], [0.0, 0.0, 1.0]) or mat[1, 0] != 0.0:
            raise FileFormatError(
                f"{name}: {key} must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]; got {mat.tolist()}"
            )
        if abs(mat[0, 1]) > 1e-9 * abs(mat[0, 0]):
            raise FileFormatError(
                f"{name}: {key} has a skew term ({mat[0, 1]:g}); skewed pixels are not supported"
            )
        fx, fy, cx, cy = mat[0, 0], mat[1, 1], mat[0, 2], mat[1, 2]
    elif all(k in doc for k in ("fx", "fy", "cx", "cy")):
        fx, fy, cx, cy = (_number(doc[k], k, name) for k in ("fx", "fy", "cx", "cy"))
    else:
        raise FileFormatError(
            f'{name}: no intrinsics; give "K" (3x3: [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], pixels) '
            'or "fx", "fy", "cx", "cy"'
        )
    if not (fx > 0 and fy > 0):
        raise FileFormatError(f"{name}: focal lengths fx, fy must be positive pixels; got {fx:g}, {fy:g}")
    return float(fx), float(fy), float(cx), float(cy)


def _pose(value, name: str) -> np.ndarray:
    arr = _matrix(value, 4, "pose", name)
    rot = arr[:3, :3]
    if (
        not np.isfinite(arr).all()
        or not np.allclose(arr[3], [0.0, 0.0, 0.0, 1.0])
        or not np.allclose(rot @ rot.T, np.eye(3), atol=1e-5)
        or not np.linalg.det(rot) > 0
    ):
        raise FileFormatError(
            f"{name}: pose must be a rigid camera-to-world transform (orthonormal right-handed rotation, "
            "last row 0 0 0 1)"
        )
    if np.abs(arr[:3, 3]).max() > MAX_DEPTH_M:
        raise UnitsError(
            f"{name}: the pose's translation is {np.abs(arr[:3, 3]).max():.4g} units from the origin; poses "
            "are in metres (millimetres? divide by 1000)"
        )
    return arr


def read_depth(path: str | Path, camera: CameraInfo) -> np.ndarray:
    """Read a depth image in metres: a 16-bit PNG in units of ``camera.depth_scale`` (0 = no reading)
    or a ``.npy`` of metres (0 or NaN = no reading).

    Returns:
        (height, width) float64 metres, NaN where there is no reading.

    Raises:
        FileFormatError: no such file, an unreadable or 8-bit/colour image, negative depths, or an image
            whose size is not the camera's. UnitsError: depths that look like millimetres.
    """
    p = Path(path)
    if not p.is_file():
        raise FileFormatError(f"no such depth image: {p}")
    if p.suffix.lower() == ".npy":
        depth = _read_npy(p)
    elif p.suffix.lower() == ".png":
        depth = _read_png(p) * camera.depth_scale
    else:
        raise FileFormatError(f"{p}: a depth image is a 16-bit .png (depth_scale units) or a .npy (metres)")
    if depth.shape != (camera.height, camera.width):
        raise FileFormatError(
            f"{p}: the image is {depth.shape[1]}x{depth.shape[0]} pixels but the camera is "
            f"{camera.width}x{camera.height} (width x height)"
        )
    depth = np.where(depth > 0.0, depth, np.nan)
    valid = depth[np.isfinite(depth)]
    if len(valid) and np.median(valid) > MAX_DEPTH_M:
        hint = "check depth_scale in the camera file" if p.suffix.lower() == ".png" else "a .npy is metres"
        raise UnitsError(
            f"{p}: the median depth is {np.median(valid):.4g} m, beyond {MAX_DEPTH_M:g} m ({hint}; "
            "millimetres?)"
        )
    return depth


def _read_npy(p: Path) -> np.ndarray:
    try:
        arr = np.load(p, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise FileFormatError(f"{p}: cannot read the depth array ({exc})") from None
    if not isinstance(arr, np.ndarray):  # an .npz under another name
        arr.close()
        raise FileFormatError(f"{p}: a depth .npy holds one 2-D array of metres (height, width)")
    if arr.ndim != 2 or not np.issubdtype(arr.dtype, np.number):
        raise FileFormatError(f"{p}: a depth .npy is a 2-D array of metres (height, width); got {arr.shape}")
    arr = arr.astype(np.float64)
    if (arr[np.isfinite(arr)] < 0).any() or np.isinf(arr).any():
        raise FileFormatError(
            f"{p}: depths must be >= 0 metres (0 or NaN for no reading); found negative or inf"
        )
    return arr


def _read_png(p: Path) -> np.ndarray:
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(p) as img:
            mode = img.mode
            arr = np.asarray(img)
    except (OSError, UnidentifiedImageError, ValueError) as exc:
        raise FileFormatError(f"{p}: cannot read the PNG ({exc})") from None
    if mode not in ("I;16", "I;16B", "I;16L", "I"):
        raise FileFormatError(
            f"{p}: a depth PNG is 16-bit single-channel (depth_scale units, 0 = no reading); got mode {mode}"
        )
    arr = arr.astype(np.float64)
    if arr.ndim != 2 or arr.min(initial=0) < 0 or arr.max(initial=0) > 65535:
        raise FileFormatError(f"{p}: a depth PNG holds 16-bit values 0..65535")
    return arr


def write_depth_png(path: str | Path, depth_m: np.ndarray, depth_scale: float = 0.001) -> Path:
    """Write (H, W) depths in metres as a 16-bit PNG in units of ``depth_scale`` (rounded; NaN, 0 and
    depths past 65535 units are written as 0, no reading)."""
    from PIL import Image

    units = np.asarray(depth_m, dtype=np.float64) / depth_scale
    ok = np.isfinite(units) & (units > 0) & (np.round(units) <= 65535)
    img = np.where(ok, np.round(np.where(ok, units, 0.0)), 0).astype(np.uint16)
    path = Path(path)
    Image.fromarray(img).save(path)  # mode I;16: written as 16-bit grayscale
    return path


# --------------------------------------------------------------------------------------------------
# Back-projection, the table, the object
# --------------------------------------------------------------------------------------------------


def depth_to_points(depth: np.ndarray, camera: CameraInfo) -> tuple[np.ndarray, np.ndarray]:
    """Back-project a depth image.

    Args:
        depth: (height, width) depth along the optical axis, metres (NaN or 0: no reading).
        camera: the camera; its pose places the points (identity: the camera's OpenCV frame).

    Returns:
        points (N, 3) and origins (N, 3) (the camera centre, one row per point), float64 metres, in
        the world frame of the pose, for the N valid pixels in row-major order.
    """
    depth = np.asarray(depth, dtype=np.float64)
    rows, cols = np.nonzero(np.isfinite(depth) & (depth > 0.0))
    z = depth[rows, cols]
    cam = np.column_stack([(cols - camera.cx) / camera.fx * z, (rows - camera.cy) / camera.fy * z, z])
    pose = camera.camera_to_world
    points = cam @ pose[:3, :3].T + pose[:3, 3]
    return points, np.repeat(pose[None, :3, 3], len(points), axis=0)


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
    origins = np.concatenate([o for _, o in clouds])
    names = ", ".join(map(str, depths))
    if len(points) == 0:
        raise PointCloudError(f"{names}: no depth readings (every pixel is 0 or NaN)")
    if len(points) < 3:
        raise PointCloudError(
            f"{names}: only {len(points)} depth reading(s); a table and an object need more"
        )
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
    obj, obj_origins = points[keep], origins[keep]
    forward = np.mean([c.camera_to_world[:3, 2] for c in cameras], axis=0)
    tilt = np.degrees(np.arccos(np.clip(plane.normal[2], -1.0, 1.0)))
    if tilt > LEVEL_ANGLE_DEG:
        frame = _levelling(plane, obj, forward)
        inverse = np.linalg.inv(frame)
        obj, obj_origins = transform_points(obj, inverse), transform_points(obj_origins, inverse)
        support_z = 0.0
    else:
        frame = np.eye(4)
        centre = obj.mean(axis=0)
        support_z = float(centre[2] - plane.distance(centre[None])[0] / plane.normal[2])
    return DepthCloud(
        points=obj, origins=obj_origins, transform=frame, levelled=bool(tilt > LEVEL_ANGLE_DEG), plane=plane,
        support_z=support_z, readings=len(points), table_points=int(len(points) - above.sum()),
    )  # fmt: skip
