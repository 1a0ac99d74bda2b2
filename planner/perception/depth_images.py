"""Cameras and depth images: intrinsics and pose from a small JSON file (as in a ROS ``camera_info``),
depth images read in metres (a 16-bit PNG in millimetres, or a ``.npy`` in metres) and written, and
back-projection into the frame of the camera's pose with the camera centre as each point's sensor
origin. :mod:`planner.perception.depth` turns such clouds into an object on a table.
"""

from __future__ import annotations

import json
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from planner.errors import FileFormatError, UnitsError

__all__ = [
    "CameraInfo",
    "read_camera",
    "camera_from_dict",
    "read_depth",
    "write_depth_png",
    "depth_to_points",
    "transform_points",
    "transform_poses",
    "MAX_DEPTH_M",
]

#: Depths beyond this look like the wrong unit (millimetres read as metres), metres.
MAX_DEPTH_M = 20.0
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
