"""Validation and reading of point clouds: the boundary every perception entry point goes through."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from planner.errors import FileFormatError, PointCloudError, UnitsError

__all__ = ["as_coordinates", "as_points", "read_points", "MAX_EXTENT_M"]

#: Largest object extent accepted, metres. Anything larger is taken for millimetres (or a scene).
MAX_EXTENT_M = 2.0


def as_coordinates(points, *, name: str = "points", allow_empty: bool = False, check_units: bool = True):
    """Check that ``points`` are (N, 3) finite coordinates in metres; return float64 (N, 3).

    The shape, type and unit checks every reader of points shares; :func:`as_points` adds what a
    fit needs on top (enough distinct, non-collinear points).

    Raises:
        PointCloudError: wrong shape or type, empty (unless ``allow_empty``), NaN or inf.
        UnitsError: extent over ``MAX_EXTENT_M`` (looks like millimetres), when ``check_units``.
    """
    try:
        arr = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise PointCloudError(f"{name} must be numeric (N, 3) coordinates in metres: {exc}") from None
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise PointCloudError(f"{name} must have shape (N, 3); got {arr.shape}")
    if arr.shape[0] == 0:
        if allow_empty:
            return arr
        raise PointCloudError(f"{name} is empty; at least one point is needed")
    if not np.isfinite(arr).all():
        bad = int((~np.isfinite(arr)).any(axis=1).sum())
        raise PointCloudError(f"{name} has {bad} point(s) with NaN or inf coordinates")
    if check_units:
        extent = float(np.max(arr.max(axis=0) - arr.min(axis=0)))
        if extent > MAX_EXTENT_M:
            raise UnitsError(
                f"{name} spans {extent:.3g} units; geongrasp works in metres and accepts objects up to "
                f"{MAX_EXTENT_M} m (millimetres? divide by 1000)"
            )
    return arr


def as_points(points, *, min_points: int = 10, name: str = "points") -> np.ndarray:
    """Check a point cloud for fitting and return it as a contiguous (N, 3) float64 array.

    Args:
        points: (N, 3) array-like, metres.
        min_points: fewest distinct points accepted.
        name: what to call the cloud in error messages.

    Raises:
        PointCloudError: wrong shape, too few (distinct) points, NaN/inf, or collinear points.
        UnitsError: extent over ``MAX_EXTENT_M`` (looks like millimetres).
    """
    arr = as_coordinates(points, name=name, allow_empty=True)
    if arr.shape[0] == 0:
        raise PointCloudError(f"{name} is empty; at least {min_points} distinct points are needed")
    if _n_distinct(arr[: 8 * min_points]) >= min_points:  # enough among the first rows: no full count
        n_distinct = min_points
    else:
        n_distinct = _n_distinct(arr) if arr.shape[0] <= 200_000 else arr.shape[0]
    if n_distinct < min_points:
        what = "all points are duplicates" if n_distinct == 1 else f"only {n_distinct} distinct points"
        raise PointCloudError(f"{name}: {what}; at least {min_points} distinct points are needed")
    centred = arr - arr.mean(axis=0)
    sv = np.linalg.svd(centred[:: max(1, len(arr) // 20000)], compute_uv=False)
    if sv[1] <= 1e-6 * max(sv[0], 1e-12) or sv[1] < 1e-7:
        raise PointCloudError(f"{name} is collinear (all points on one line): there is no surface to fit")
    return np.ascontiguousarray(arr)


def _n_distinct(arr: np.ndarray) -> int:
    """Number of distinct rows of (N, 3) float64 at nanometre resolution: the rows' bytes compared
    whole (``+ 0.0`` makes -0.0 and 0.0 one value), twice as fast as ``np.unique(..., axis=0)``."""
    rows = np.ascontiguousarray(np.round(arr, 9) + 0.0)
    return len(np.unique(rows.view(np.dtype((np.void, rows.itemsize * 3))).ravel()))


def read_points(path: str | Path) -> np.ndarray:
    """Read a point cloud file: ``.npy``, ``.npz`` (key ``points``), ``.xyz``/``.txt``/``.csv`` or ``.ply``.

    Returns (N, 3) float64 (not yet validated: pass it to :func:`as_points`).

    Raises:
        FileFormatError: the file is missing, unreadable or not a point cloud.
    """
    p = Path(path)
    if not p.is_file():
        raise FileFormatError(f"no such file: {p}")
    suffix = p.suffix.lower()
    try:
        if suffix == ".npy":
            arr = np.load(p, allow_pickle=False)
        elif suffix == ".npz":
            with np.load(p, allow_pickle=False) as z:
                if "points" not in z:
                    raise FileFormatError(f"{p}: .npz file has no 'points' array (keys: {list(z.keys())})")
                arr = z["points"]
        elif suffix in (".xyz", ".txt", ".csv"):
            delim = "," if suffix == ".csv" else None
            arr = np.loadtxt(p, delimiter=delim, ndmin=2, comments="#")
            if arr.shape[1] > 3:
                arr = arr[:, :3]
        elif suffix == ".ply":
            import trimesh

            geom = trimesh.load(p, process=False)
            arr = np.asarray(geom.vertices)
        else:
            raise FileFormatError(
                f"{p}: unsupported point file type {suffix!r}; use .npy, .npz, .xyz, .txt, .csv or .ply"
            )
    except FileFormatError:
        raise
    except ValueError as exc:
        if suffix == ".npy" and "pickle" in str(exc):  # numpy's advice to unpickle is not for a cloud
            raise FileFormatError(
                f"{p}: cannot read point cloud: not a numpy array of numbers (save an (N, 3) float array "
                "with numpy.save)"
            ) from None
        raise FileFormatError(f"{p}: cannot read point cloud ({exc})") from None
    except Exception as exc:  # numpy/trimesh raise many types on corrupt files
        raise FileFormatError(f"{p}: cannot read point cloud ({type(exc).__name__}: {exc})") from None
    return np.asarray(arr, dtype=np.float64)
