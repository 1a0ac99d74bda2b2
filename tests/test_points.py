"""Point-cloud validation and reading: every bad input gets a typed error."""

import numpy as np
import pytest

from planner.errors import FileFormatError, PointCloudError, UnitsError
from planner.perception.points import as_points, read_points


def _blob(n=200, seed=0):
    return np.random.default_rng(seed).normal(scale=0.03, size=(n, 3))


def test_accepts_a_good_cloud_and_returns_float64_contiguous():
    pts = as_points(_blob().astype(np.float32))
    assert pts.dtype == np.float64 and pts.flags.c_contiguous and pts.shape == (200, 3)


@pytest.mark.parametrize(
    "bad, match",
    [
        (np.zeros((0, 3)), "empty"),
        (np.zeros((5, 2)), r"shape \(N, 3\)"),
        (np.zeros(3), r"shape \(N, 3\)"),
        ([["a", "b", "c"]], "numeric"),
    ],
)
def test_shape_and_type_errors(bad, match):
    with pytest.raises(PointCloudError, match=match):
        as_points(bad)


def test_nan_and_inf_are_refused_and_counted():
    pts = _blob()
    pts[3, 1] = np.nan
    pts[7, 0] = np.inf
    with pytest.raises(PointCloudError, match="2 point"):
        as_points(pts)


def test_too_few_and_duplicate_points():
    with pytest.raises(PointCloudError, match="distinct"):
        as_points(_blob(5), min_points=10)
    with pytest.raises(PointCloudError, match="duplicates"):
        as_points(np.tile([[0.1, 0.2, 0.3]], (500, 1)))


def test_collinear_is_refused_but_coplanar_is_accepted():
    t = np.linspace(0, 0.1, 100)[:, None]
    with pytest.raises(PointCloudError, match="collinear"):
        as_points(t * np.array([[1.0, 2.0, 0.5]]))
    flat = _blob()
    flat[:, 2] = 0.0
    assert as_points(flat).shape == (200, 3)


def test_millimetres_are_refused_with_a_hint():
    with pytest.raises(UnitsError, match="millimetres"):
        as_points(_blob() * 1000 * 30)


def test_errors_are_value_errors_too():
    with pytest.raises(ValueError):
        as_points(np.zeros((0, 3)))


@pytest.mark.parametrize("suffix", [".npy", ".npz", ".xyz", ".csv"])
def test_read_points_round_trip(tmp_path, suffix):
    pts = _blob()
    path = tmp_path / f"cloud{suffix}"
    if suffix == ".npy":
        np.save(path, pts)
    elif suffix == ".npz":
        np.savez(path, points=pts)
    else:
        np.savetxt(path, pts, delimiter="," if suffix == ".csv" else " ")
    np.testing.assert_allclose(read_points(path), pts, rtol=0, atol=1e-12)


def test_read_points_errors(tmp_path):
    with pytest.raises(FileFormatError, match="no such file"):
        read_points(tmp_path / "missing.npy")
    garbage = tmp_path / "bad.npy"
    garbage.write_bytes(b"not a numpy file")
    with pytest.raises(FileFormatError, match="cannot read"):
        read_points(garbage)
    other = tmp_path / "cloud.foo"
    other.write_text("1 2 3\n")
    with pytest.raises(FileFormatError, match="unsupported"):
        read_points(other)
    npz = tmp_path / "nokey.npz"
    np.savez(npz, xyz=_blob())
    with pytest.raises(FileFormatError, match="'points'"):
        read_points(npz)
