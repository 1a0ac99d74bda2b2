"""Tests of the sparse Bayesian occupancy grid."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.special import expit, logit, ndtr

from planner.errors import DemonstrationError, InputError, PointCloudError, UnitsError
from planner.perception.occupancy import OccupancyGrid

RES = 0.005
SIGMA = 0.003


def _sphere(rng: np.random.Generator, n: int, radius: float = 0.04, centre=(0.0, 0.0, 0.0)) -> np.ndarray:
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return radius * d + np.asarray(centre) + rng.normal(0.0, SIGMA, (n, 3))


def _cell_mass(z: np.ndarray, cell: np.ndarray, res: float, sigma: float) -> float:
    """Gaussian mass of N(z, sigma^2 I) over one cell, independently of the module's code."""
    lo, hi = cell * res, (cell + 1) * res
    return float(np.prod(ndtr((hi - z) / sigma) - ndtr((lo - z) / sigma)))


def test_single_measurement_matches_the_sensor_model():
    g = OccupancyGrid(RES, sigma=SIGMA)
    z = np.array([0.0012, -0.0031, 0.0207])
    g.update(z[None])
    for offset in [(0, 0, 0), (1, 0, 0), (-1, 1, 0), (0, 0, -1)]:
        cell = np.floor(z / RES).astype(int) + np.array(offset)
        m = _cell_mass(z, cell, RES, SIGMA)
        expected = expit(logit(g.p_prior + (g.p_hit - g.p_prior) * m))
        assert g.probability(cell[None])[0] == pytest.approx(expected, rel=1e-9)


def test_many_measurements_add_their_log_odds_per_cell():
    """Every cell's log-odds is the prior's plus one sensor-model increment per measurement whose block
    of cells (its home cell and the cells within the grid's radius) holds it, whichever cells the
    measurements fall in (measurements sharing a home cell are summed together first)."""
    rng = np.random.default_rng(3)
    pts = rng.uniform(-0.006, 0.009, (40, 3))  # a few cells: many measurements share home cells
    g = OccupancyGrid.from_points(pts, resolution=RES, sigma=SIGMA)
    for cell in [np.array(c) for c in [(0, 0, 0), (1, 1, 0), (-1, 0, 1), (2, -1, 1)]]:
        near = np.abs(np.floor(pts / RES).astype(int) - cell).max(axis=1) <= g._radius
        assert 0 < near.sum() < len(pts)
        masses = [_cell_mass(z, cell, RES, SIGMA) for z in pts[near]]
        l0 = logit(g.p_prior)
        total = l0 + sum(logit(g.p_prior + (g.p_hit - g.p_prior) * m) - l0 for m in masses)
        assert g.probability(cell[None])[0] == pytest.approx(expit(total), rel=1e-9)


def test_repeated_measurements_raise_probability_monotonically_and_cross_the_threshold():
    g = OccupancyGrid(RES, sigma=SIGMA)
    z = np.array([[0.0025, 0.0025, 0.0025]])  # the centre of cell (0, 0, 0)
    probs = []
    for _ in range(8):
        g.update(z)
        probs.append(g.probability(z)[0])
    assert np.all(np.diff(probs) > 0)
    assert probs[0] < g.p_occupied  # seen once: not enough evidence
    assert probs[-1] > g.p_occupied  # seen many times: occupied
    empty = OccupancyGrid.from_points(z)
    assert not empty.probability(z)[0] > empty.p_occupied
    assert g.probability(z)[0] > g.p_occupied


def test_far_cells_stay_at_the_prior():
    rng = np.random.default_rng(0)
    g = OccupancyGrid.from_points(_sphere(rng, 2000), resolution=RES, sigma=SIGMA, p_prior=0.4)
    far = np.array([[0.5, 0.5, 0.5], [0.0, 0.0, 0.0], [0.1, -0.2, 0.0]])  # centre of the sphere is empty too
    np.testing.assert_allclose(g.probability(far), 0.4, rtol=0, atol=1e-12)


def test_batch_update_equals_sequential_updates():
    rng = np.random.default_rng(1)
    pts = _sphere(rng, 500)
    a = OccupancyGrid.from_points(pts)
    b = OccupancyGrid()
    for chunk in np.array_split(pts, 7):
        b.update(chunk)
    assert a.n_cells == b.n_cells
    probe = np.vstack([pts, pts + 0.004])
    np.testing.assert_allclose(a.probability(probe), b.probability(probe), rtol=1e-12)


def test_occupied_cells_lie_on_the_measured_surface():
    rng = np.random.default_rng(2)
    pts = _sphere(rng, 5000, radius=0.05)
    g = OccupancyGrid.from_points(pts)
    centres = g.cell_centers(g.occupied_cells())
    assert 0 < g.n_occupied == len(centres) < g.n_cells
    r = np.linalg.norm(centres, axis=1)
    assert np.all(np.abs(r - 0.05) < 2.5 * RES)
    assert (g.probability(pts) > g.p_occupied).mean() > 0.9


def test_memory_does_not_grow_with_extent():
    rng = np.random.default_rng(3)
    blobs = [_sphere(rng, 1000, radius=0.03) for _ in range(4)]
    corners = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=float)
    compact = OccupancyGrid.from_points(
        np.vstack([b + 0.07 * c for b, c in zip(blobs, corners, strict=True)])
    )  # 0.13 m
    spread = OccupancyGrid.from_points(
        np.vstack([b + 0.9 * c for b, c in zip(blobs, corners, strict=True)])
    )  # 0.96 m
    assert spread.n_cells <= 1.1 * compact.n_cells
    assert spread.nbytes <= 1.1 * compact.nbytes
    dense_cells = (0.95 / RES) ** 3
    assert spread.n_cells < 1e-2 * dense_cells


def test_contact_statistics_per_cell():
    g = OccupancyGrid.from_points(np.array([[0.0, 0.0, 0.0], [0.02, 0.0, 0.0]]))
    contacts = np.array([[0.001, 0.001, 0.001], [0.002, 0.003, 0.004], [0.3, 0.3, 0.3]])
    g.add_contacts(contacts, np.array([2.0, 4.0, 1.0]))
    g.add_contacts(contacts[:1], np.array([6.0]))
    centres, counts, mean_force = g.contact_stats()
    order = np.argsort(centres[:, 0])
    np.testing.assert_allclose(centres[order], [[0.0025, 0.0025, 0.0025], [0.3025, 0.3025, 0.3025]])
    np.testing.assert_array_equal(counts[order], [3, 1])
    np.testing.assert_allclose(mean_force[order], [4.0, 1.0])
    # a contact in a never-measured cell creates the cell at the prior
    assert g.probability(contacts[2:])[0] == pytest.approx(g.p_prior)


def test_cell_index_and_centres_round_trip():
    g = OccupancyGrid(0.01)
    pts = np.array([[0.015, -0.001, 0.0], [-0.02, 0.0999, 0.5]])
    cells = g.cell_index(pts)
    np.testing.assert_array_equal(cells, [[1, -1, 0], [-2, 9, 50]])
    assert np.all(np.abs(g.cell_centers(cells) - pts) <= 0.005 + 1e-12)


@pytest.mark.parametrize(
    "points, error",
    [
        (np.full((3, 3), np.nan), PointCloudError),
        (np.zeros((4, 2)), PointCloudError),
        (np.zeros((0, 3)), PointCloudError),
        ("abc", PointCloudError),
        (np.array([[0.0, 0.0, 0.0], [150.0, 20.0, 0.0]]), UnitsError),
    ],
)
def test_bad_points_raise_typed_errors(points, error):
    with pytest.raises(error):
        OccupancyGrid().update(points)


def test_bad_parameters_and_forces_raise_typed_errors():
    with pytest.raises(InputError):
        OccupancyGrid(resolution=-1.0)
    with pytest.raises(InputError):
        OccupancyGrid(sigma=0.0)
    with pytest.raises(InputError):
        OccupancyGrid(p_prior=0.5, p_hit=0.4)
    g = OccupancyGrid()
    with pytest.raises(DemonstrationError):
        g.add_contacts(np.zeros((2, 3)), np.array([1.0]))
    with pytest.raises(DemonstrationError):
        g.add_contacts(np.zeros((1, 3)), np.array([-1.0]))
    with pytest.raises(InputError):
        g.probability(np.zeros((2, 2), dtype=int))


@pytest.mark.parametrize("spread", [0.02, 0.6])
def test_dense_and_sorted_summing_give_the_same_grid(monkeypatch, spread):
    """Touched cells are summed by a dense index of their bounding box when it is small, else by a
    sort: the same keys and log-odds (a compact cloud, and one spread over 1.2 m)."""
    import planner.perception.occupancy as occupancy

    rng = np.random.default_rng(11)
    pts = np.concatenate([_sphere(rng, 3000), rng.uniform(-spread, spread, (200, 3))])
    dense = OccupancyGrid.from_points(pts, resolution=RES, sigma=SIGMA)
    monkeypatch.setattr(occupancy, "_DENSE_CELLS_PER_KEY", -(10**9))  # always sort
    sorted_ = OccupancyGrid.from_points(pts, resolution=RES, sigma=SIGMA)
    np.testing.assert_array_equal(dense._keys, sorted_._keys)  # integer cell keys: exact
    # compiled dense sums vs numpy's bincount: sums of positive increments, a few ulp apart if added in
    # another order (relative error below 1e-13 for the few hundred terms of a cell)
    np.testing.assert_allclose(dense._dlogodds, sorted_._dlogodds, rtol=1e-12, atol=0)
    assert dense.n_cells > 1000


@pytest.mark.parametrize("resolution, sigma", [(RES, SIGMA), (0.005, 0.005), (0.004, 0.01)])
def test_axis_mass_is_the_normal_mass_per_cell(resolution, sigma):
    """The per-axis Gaussian mass of the 2 radius + 1 cells around a measurement: positive, summing to
    the normal mass between the block's outer faces, and mirrored (cell o at offset f is cell -o at
    offset 1 - f), at the home cell's faces too."""
    grid = OccupancyGrid(resolution=resolution, sigma=sigma)
    radius, cells_per_sigma = grid._radius, resolution / sigma
    rng = np.random.default_rng(7)
    frac = rng.random((4000, 3))
    frac[:3], frac[3:6] = 0.0, 1.0 - 1e-12
    got = grid._axis_mass(frac)
    assert got.shape == (4000, 3, 2 * radius + 1)
    assert (got > 0).all()
    span = ndtr((radius + 1 - frac) * cells_per_sigma) - ndtr((-radius - frac) * cells_per_sigma)
    np.testing.assert_allclose(got.sum(axis=2), span, rtol=0, atol=1e-15)
    np.testing.assert_allclose(grid._axis_mass(1.0 - frac)[..., ::-1], got, rtol=0, atol=1e-12)


def test_thousands_of_measurements_of_one_cell_add_up_without_overflow():
    """A home cell's measurements multiply their sensor-model factors before one log is taken; with
    thousands of them the product is folded into the sum before it overflows: the log-odds is still
    the sum of every measurement's increment."""
    g = OccupancyGrid(RES, sigma=SIGMA)
    z = np.array([0.0012, 0.0031, 0.0007])
    n = 5000
    g.update(np.repeat(z[None], n, axis=0))
    cell = np.floor(z / RES).astype(int)
    m = _cell_mass(z, cell, RES, SIGMA)
    l0 = logit(g.p_prior)
    increment = logit(g.p_prior + (g.p_hit - g.p_prior) * m) - l0
    assert n * increment > 1000  # far beyond what a product of the factors could hold
    assert np.isfinite(g._dlogodds).all()
    assert g._dlogodds.max() == pytest.approx(n * increment, rel=1e-9)
