"""A depth camera: the partial, noisy point cloud a Kinect-like sensor sees of an object.

The object sits alone (optionally on a table) in a minimal ``mujoco.MjSpec`` scene with one fixed
camera per view. Each view is rendered offscreen (``mujoco.Renderer``, depth and segmentation),
object pixels are back-projected into the object frame, and depth noise is added in the camera frame
following the Kinect v1 model of Nguyen, Izadi & Lovell (3DIMPVT 2012): axial
sigma(z) = 1.2 mm + 1.9 mm/m^2 (z - 0.4 m)^2 (1.3 mm at 0.6 m) and lateral sigma = 0.8 px * z / f
with the Kinect's native focal length f = 585 px (0.8 mm at 0.6 m, whatever the rendered image size),
with optional disparity quantisation. Only surfaces facing a camera are seen.

Headless rendering needs ``MUJOCO_GL=egl``; this module sets it when it is the first to import mujoco.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

from collections.abc import Sequence  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from planner.errors import InputError, MeshError, SimulationError  # noqa: E402
from planner.perception.depth_images import CameraInfo, write_depth_png  # noqa: E402
from sim.sensors import PointCloud, as_rng, scan_surface  # noqa: E402

__all__ = [
    "DepthNoise",
    "KINECT_NOISE",
    "DepthFrames",
    "look_at",
    "orbit_poses",
    "render_depth",
    "depth_camera",
    "camera_info",
    "depth_images",
    "write_depth_images",
]

#: Clipping planes of the depth render, metres.
NEAR_M, FAR_M = 0.02, 10.0


@dataclass(frozen=True)
class DepthNoise:
    """Depth-dependent Gaussian noise of a structured-light camera (defaults: Kinect v1).

    Attributes:
        axial_base_m: axial sigma at ``axial_offset_m``, metres.
        axial_quadratic_per_m: growth of the axial sigma, metres per square metre of (z - offset).
        axial_offset_m: depth of the smallest axial sigma, metres.
        lateral_per_m: lateral sigma per metre of depth (Kinect v1: 0.8 px / 585 px), metres per metre.
        disparity_step_per_m: quantisation step of inverse depth, 1/m (Kinect v1: 2.85e-3, i.e. depth
            steps of 1 mm at 0.6 m); 0 turns quantisation off.
    """

    axial_base_m: float = 0.0012
    axial_quadratic_per_m: float = 0.0019
    axial_offset_m: float = 0.4
    lateral_per_m: float = 0.8 / 585.0
    disparity_step_per_m: float = 0.0

    def axial_sigma(self, z: np.ndarray) -> np.ndarray:
        """(N,) axial standard deviation in metres at depths ``z`` (N,) metres."""
        return self.axial_base_m + self.axial_quadratic_per_m * (np.asarray(z) - self.axial_offset_m) ** 2


#: The Kinect v1 noise model, with disparity quantisation.
KINECT_NOISE = DepthNoise(disparity_step_per_m=2.85e-3)


@dataclass(frozen=True)
class DepthFrames:
    """Noise-free depth renders of an object.

    Attributes:
        depth: (V, H, W) float32 depth along each camera's optical axis, metres (NaN off the object,
            or off the object and the table when rendered with ``keep_table``).
        part: (V, H, W) int, index of the part seen at each pixel (-1 for background and table).
        poses: (V, 4, 4) camera-to-object transforms (OpenGL convention: the camera looks along its
            -z axis, +y is image up), metres.
        focal_px: focal length in pixels (square pixels, principal point at the image centre).
    """

    depth: np.ndarray
    part: np.ndarray
    poses: np.ndarray
    focal_px: float


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Camera-to-object transform of a camera at ``eye`` looking at ``target``.

    Args:
        eye: (3,) camera position, metres.
        target: (3,) point on the optical axis, metres.
        up: (3,) direction that appears up in the image (must not be parallel to the view direction).

    Returns:
        (4, 4) transform; the camera looks along its -z axis, +y up, +x right.

    Raises:
        InputError: eye == target, or ``up`` parallel to the view direction.
    """
    eye, target, up = (np.asarray(a, dtype=np.float64).reshape(3) for a in (eye, target, up))
    forward = target - eye
    if np.linalg.norm(forward) < 1e-9:
        raise InputError("look_at: eye and target coincide")
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    if np.linalg.norm(right) < 1e-9:
        raise InputError("look_at: up is parallel to the viewing direction; pass another up vector")
    right /= np.linalg.norm(right)
    pose = np.eye(4)
    pose[:3, :3] = np.column_stack([right, np.cross(right, forward), -forward])
    pose[:3, 3] = eye
    return pose


def orbit_poses(
    n_views: int, target, *, distance: float = 0.6, elevation: float = 30.0, azimuth: float = 0.0
) -> np.ndarray:
    """Cameras evenly spaced in azimuth around ``target``, all at one elevation and distance.

    Args:
        n_views: number of cameras.
        target: (3,) point looked at, metres.
        distance: camera-to-target distance, metres.
        elevation: angle above the horizontal plane, degrees (in (-90, 90)).
        azimuth: azimuth of the first camera about +z, from +x, degrees.

    Returns:
        (n_views, 4, 4) camera-to-object transforms.
    """
    if not -90.0 < elevation < 90.0:
        raise InputError(f"elevation must be in (-90, 90); got {elevation}")
    target = np.asarray(target, dtype=np.float64)
    az = np.deg2rad(azimuth + 360.0 * np.arange(n_views) / n_views)
    el = np.deg2rad(elevation)
    eyes = target + distance * np.column_stack(
        [np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.full(n_views, np.sin(el))]
    )
    return np.stack([look_at(e, target) for e in eyes])


def render_depth(
    source,
    poses: np.ndarray,
    *,
    width: int = 320,
    height: int = 240,
    fovy: float = 45.0,
    table: bool = True,
    keep_table: bool = False,
) -> DepthFrames:
    """Render noise-free depth and part-id images of an object from the given camera poses.

    Args:
        source: ``trimesh.Trimesh`` (metres, object frame) or a ``sim.objects.DailyObject``.
        poses: (V, 4, 4) camera-to-object transforms (see :func:`look_at`).
        width, height: image size, pixels.
        fovy: vertical field of view, degrees.
        table: put a table plane under the object (it occludes the bottom).
        keep_table: keep the table's depth (as a real camera sees it); by default its pixels are NaN
            like the background. The table's pixels have part -1 either way.

    Raises:
        SimulationError: offscreen rendering is unavailable (set ``MUJOCO_GL=egl``).
    """
    mesh, face_labels = scan_surface(source)
    poses = _check_poses(poses)
    model = _build_model(mesh, face_labels, poses, width, height, fovy, table)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    part_of_geom = np.full(model.ngeom, -1, dtype=np.int64)
    for g in range(model.ngeom):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or ""
        if name.startswith("part_"):
            part_of_geom[g] = int(name[5:])
    try:
        renderer = mujoco.Renderer(model, height=height, width=width)
    except Exception as exc:  # GL backends raise assorted errors when no display/EGL is available
        raise SimulationError(
            f"offscreen rendering failed ({type(exc).__name__}: {exc}); "
            "set MUJOCO_GL=egl before mujoco is first imported"
        ) from None
    depth = np.empty((len(poses), height, width), dtype=np.float32)
    part = np.empty((len(poses), height, width), dtype=np.int64)
    try:
        for v in range(len(poses)):
            renderer.enable_depth_rendering()
            renderer.update_scene(data, camera=v)
            depth[v] = renderer.render()
            renderer.disable_depth_rendering()
            renderer.enable_segmentation_rendering()
            renderer.update_scene(data, camera=v)
            seg = renderer.render()
            renderer.disable_segmentation_rendering()
            is_geom = (seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM)) & (seg[..., 0] >= 0)
            part[v] = np.where(is_geom, part_of_geom[np.clip(seg[..., 0], 0, None)], -1)
            if keep_table:
                depth[v][~is_geom] = np.nan
    finally:
        renderer.close()
    if not keep_table:
        depth[part < 0] = np.nan
    focal = 0.5 * height / np.tan(np.deg2rad(fovy) / 2.0)
    return DepthFrames(depth=depth, part=part, poses=poses, focal_px=float(focal))


def depth_camera(
    source,
    *,
    views: int | Sequence[np.ndarray] | np.ndarray = 1,
    width: int = 320,
    height: int = 240,
    fovy: float = 45.0,
    distance: float = 0.6,
    elevation: float = 30.0,
    azimuth: float = 0.0,
    table: bool = True,
    noise: DepthNoise | None = KINECT_NOISE,
    rng,
) -> PointCloud:
    """The partial point cloud of an object seen by one or more depth cameras.

    Args:
        source: ``trimesh.Trimesh`` (metres, object frame) or a ``sim.objects.DailyObject``.
        views: number of cameras on an orbit around the object's bounding-box centre (see
            :func:`orbit_poses`), or explicit (V, 4, 4) camera-to-object transforms.
        width, height: image size, pixels.
        fovy: vertical field of view, degrees.
        distance: orbit radius, metres (ignored with explicit poses).
        elevation: orbit elevation above the horizontal, degrees (ignored with explicit poses).
        azimuth: azimuth of the first orbit camera, degrees (ignored with explicit poses).
        table: the object stands on a table plane at its lowest point (the table is not in the cloud).
        noise: depth noise model, or None for exact depth.
        rng: ``numpy.random.Generator`` or int seed for the noise.

    Returns:
        ``sim.sensors.PointCloud`` with points (N, 3) in metres in the object frame, labels (N,) the
        part index of the surface seen (None for a plain mesh) and sensor ``"depth"``.

    Raises:
        InputError: bad views, image size or field of view, or no camera sees the object;
        MeshError / UnitsError: bad mesh; SimulationError: rendering unavailable.
    """
    rng = as_rng(rng)
    mesh, face_labels = scan_surface(source)
    poses = _view_poses(mesh, views, distance, elevation, azimuth)
    frames = render_depth(source, poses, width=width, height=height, fovy=fovy, table=table)
    if not (frames.part >= 0).any():
        raise InputError("no camera sees the object: check the camera poses (cameras look along their -z)")
    points, labels, origins = _back_project(frames, noise, rng)
    return PointCloud(
        points=points,
        labels=labels if face_labels is not None else None,
        sensor="depth",
        origins=origins,
        support_z=float(mesh.bounds[0, 2]) if table else None,
    )


def _view_poses(mesh, views, distance: float, elevation: float, azimuth: float) -> np.ndarray:
    """(V, 4, 4) camera-to-object poses: ``views`` cameras on the orbit about the mesh's bounding-box
    centre, or the explicit poses given."""
    if isinstance(views, (int, np.integer)) and not isinstance(views, bool):
        if views < 1:
            raise InputError(f"views must be >= 1 or a (V, 4, 4) array of camera poses; got {views}")
        if not 0.0 < distance <= 10.0:
            raise InputError(f"distance must be in (0, 10] metres; got {distance}")
        return orbit_poses(
            int(views), mesh.bounds.mean(axis=0), distance=distance, elevation=elevation, azimuth=azimuth
        )
    return _check_poses(views)


def camera_info(frames: DepthFrames, *, depth_scale: float = 0.001) -> list[CameraInfo]:
    """Each view's camera as an RGB-D driver describes it: intrinsics in pixels (OpenCV: the top-left
    pixel's centre at (0, 0)) and the pose camera-to-object in the OpenCV convention (x right, y down,
    z forward)."""
    _, height, width = frames.depth.shape
    out = []
    for pose in frames.poses:
        cv = pose.copy()
        cv[:3, :3] = pose[:3, :3] @ np.diag([1.0, -1.0, -1.0])
        out.append(
            CameraInfo(
                width=width,
                height=height,
                fx=frames.focal_px,
                fy=frames.focal_px,
                cx=width / 2.0 - 0.5,
                cy=height / 2.0 - 0.5,
                depth_scale=depth_scale,
                pose=cv,
                convention="opencv",
            )  # fmt: skip
        )
    return out


def depth_images(
    source,
    *,
    views: int | Sequence[np.ndarray] | np.ndarray = 1,
    width: int = 320,
    height: int = 240,
    fovy: float = 45.0,
    distance: float = 0.6,
    elevation: float = 30.0,
    azimuth: float = 0.0,
    noise: DepthNoise | None = KINECT_NOISE,
    rng,
) -> tuple[np.ndarray, list[CameraInfo]]:
    """What a depth camera's driver gives of an object standing on a table: depth images with the table
    in them, and each camera's intrinsics and pose.

    The arguments are :func:`depth_camera`'s. A depth image holds only depth, so of the noise model
    only the axial part (and the disparity quantisation) applies, per pixel.

    Returns:
        depth (V, height, width) float64 metres along each optical axis, NaN where nothing was hit;
        and the cameras (:func:`camera_info`), poses in the object frame.
    """
    rng = as_rng(rng)
    mesh, _ = scan_surface(source)
    poses = _view_poses(mesh, views, distance, elevation, azimuth)
    frames = render_depth(source, poses, width=width, height=height, fovy=fovy, table=True, keep_table=True)
    depth = frames.depth.astype(np.float64)
    if noise is not None:
        seen = np.isfinite(depth)
        z = depth[seen]
        z = z + rng.normal(size=z.shape) * noise.axial_sigma(z)
        if noise.disparity_step_per_m > 0:
            step = noise.disparity_step_per_m
            z = 1.0 / (np.round(1.0 / (z * step)) * step)
        depth[seen] = z
    return depth, camera_info(frames)


def write_depth_images(folder, source, *, rng, **options) -> list[tuple[Path, Path]]:
    """Write :func:`depth_images` as a driver would: per view ``depth_V.png`` (16-bit, millimetres,
    0 = no reading) and ``camera_V.json`` (:meth:`planner.perception.depth.CameraInfo.to_json`).

    Args:
        folder: where to write (made if missing).
        source, rng, options: as :func:`depth_images`.

    Returns:
        (png, json) paths per view.
    """
    depth, cameras = depth_images(source, rng=rng, **options)
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for v, (image, cam) in enumerate(zip(depth, cameras, strict=True)):
        png = write_depth_png(folder / f"depth_{v}.png", image, cam.depth_scale)
        meta = folder / f"camera_{v}.json"
        meta.write_text(cam.to_json())
        out.append((png, meta))
    return out


def _back_project(frames: DepthFrames, noise: DepthNoise | None, rng: np.random.Generator):
    """Object-frame points (N, 3), part labels (N,) and camera centres (N, 3) of every object pixel,
    with noise."""
    _, height, width = frames.depth.shape
    rows, cols = np.mgrid[0:height, 0:width]
    u = (cols + 0.5 - width / 2.0) / frames.focal_px  # right, per metre of depth
    w = (height / 2.0 - rows - 0.5) / frames.focal_px  # up, per metre of depth
    out_points, out_labels, out_origins = [], [], []
    for depth, part, pose in zip(frames.depth, frames.part, frames.poses, strict=True):
        seen = part >= 0
        z = depth[seen].astype(np.float64)
        x, y = u[seen] * z, w[seen] * z
        if noise is not None:
            z = z + rng.normal(size=z.shape) * noise.axial_sigma(z)
            if noise.disparity_step_per_m > 0:
                step = noise.disparity_step_per_m
                z = 1.0 / (np.round(1.0 / (z * step)) * step)
            lateral = noise.lateral_per_m * z
            x = x + rng.normal(size=z.shape) * lateral
            y = y + rng.normal(size=z.shape) * lateral
        cam = np.column_stack([x, y, -z])
        out_points.append(cam @ pose[:3, :3].T + pose[:3, 3])
        out_labels.append(part[seen])
        out_origins.append(np.broadcast_to(pose[:3, 3], (len(z), 3)))
    return (
        np.concatenate(out_points),
        np.concatenate(out_labels).astype(np.int64),
        np.concatenate(out_origins).astype(np.float64),
    )


def _build_model(mesh, face_labels, poses, width, height, fovy, table) -> mujoco.MjModel:
    """Compile a scene with the object (one geom per part) at the origin, a table and the cameras."""
    if (
        not (isinstance(width, (int, np.integer)) and isinstance(height, (int, np.integer)))
        or min(width, height) < 8
    ):
        raise InputError(f"width and height must be integers >= 8 pixels; got {width} x {height}")
    if max(width, height) > 4096:
        raise InputError(f"images larger than 4096 pixels are not supported; got {width} x {height}")
    if not 1.0 <= fovy <= 170.0:
        raise InputError(f"fovy must be in [1, 170] degrees; got {fovy}")
    spec = mujoco.MjSpec()
    spec.visual.global_.offwidth = int(width)
    spec.visual.global_.offheight = int(height)
    labels = np.zeros(len(mesh.faces), dtype=np.int64) if face_labels is None else np.asarray(face_labels)
    for k in np.unique(labels):
        faces = mesh.faces[labels == k]
        used, inverse = np.unique(faces, return_inverse=True)
        m = spec.add_mesh()
        m.name = f"mesh_{k}"
        m.uservert = mesh.vertices[used].ravel().tolist()
        m.userface = inverse.reshape(-1, 3).ravel().tolist()
        m.inertia = mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL  # a part's faces alone are an open shell
        g = spec.worldbody.add_geom()
        g.name = f"part_{k}"
        g.type = mujoco.mjtGeom.mjGEOM_MESH
        g.meshname = m.name
        g.contype = g.conaffinity = 0
    if table:
        g = spec.worldbody.add_geom()
        g.name = "table"
        g.type = mujoco.mjtGeom.mjGEOM_PLANE
        g.size = [2.0, 2.0, 0.01]
        g.pos = [0.0, 0.0, float(mesh.bounds[0, 2])]
        g.contype = g.conaffinity = 0
        if np.any(poses[:, 2, 3] <= mesh.bounds[0, 2]):
            raise InputError(
                "with table=True every camera must be above the table (the object's lowest point)"
            )
    for v, pose in enumerate(poses):
        quat = np.empty(4)
        mujoco.mju_mat2Quat(quat, np.ascontiguousarray(pose[:3, :3]).ravel())
        c = spec.worldbody.add_camera()
        c.name = f"view_{v}"
        c.pos = pose[:3, 3].tolist()
        c.quat = quat.tolist()
        c.fovy = float(fovy)
    try:
        model = spec.compile()
    except Exception as exc:  # MuJoCo reports compile problems as ValueError with its message
        raise MeshError(f"cannot build the camera scene for this mesh: {exc}") from None
    model.vis.map.znear = NEAR_M / model.stat.extent
    model.vis.map.zfar = FAR_M / model.stat.extent
    return model


def _check_poses(poses) -> np.ndarray:
    try:
        arr = np.asarray(poses, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError("camera poses must be numeric (V, 4, 4) transforms") from None
    if arr.ndim == 2:
        arr = arr[None]
    if arr.ndim != 3 or arr.shape[1:] != (4, 4) or len(arr) == 0:
        raise InputError(f"camera poses must have shape (V, 4, 4); got {arr.shape}")
    rot = arr[:, :3, :3]
    if not np.isfinite(arr).all() or not np.allclose(rot @ rot.transpose(0, 2, 1), np.eye(3), atol=1e-6):
        raise InputError("camera poses must be rigid transforms (orthonormal rotation, finite translation)")
    if not np.allclose(np.linalg.det(rot), 1.0, atol=1e-6):
        raise InputError("camera pose rotations must be right-handed (determinant +1)")
    return arr
