"""The superquadric: inside-outside function, gradients, normals, sampling, volume, distances, dicts."""

import json

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from planner.errors import InputError
from planner.perception.superquadric import Superquadric, surface_distance

ROT = Rotation.from_rotvec([0.3, -1.1, 0.7]).as_matrix()

SHAPES = {
    "plain": Superquadric([0.03, 0.05, 0.07], [0.4, 1.3], ROT, [0.01, 0.02, -0.03]),
    "boxy": Superquadric([0.02, 0.04, 0.03], [0.15, 0.2], ROT, [0.0, 0.01, 0.0]),
    "tapered": Superquadric([0.03, 0.04, 0.06], [0.6, 0.9], ROT, [0.0, 0.0, 0.02], taper=[0.4, -0.3]),
    "bent": Superquadric([0.008, 0.01, 0.05], [0.3, 1.0], ROT, [0.02, 0.0, 0.0], bend=[12.0, 0.7]),
    "tapered_bent": Superquadric(
        [0.01, 0.012, 0.05], [0.5, 0.8], ROT, [0.0, 0.0, 0.0], [0.3, 0.2], [-8.0, 2.0]
    ),
}


def near_surface(sq, n, rng, spread=0.004):
    return sq.sample_surface(n, rng) + rng.normal(scale=spread, size=(n, 3))


@pytest.mark.parametrize("name", list(SHAPES))
def test_gradient_matches_finite_differences(name):
    sq = SHAPES[name]
    p = near_surface(sq, 200, np.random.default_rng(1))
    grad = sq.gradient(p)
    h = 1e-7
    fd = np.column_stack(
        [(sq.inside_outside(p + h * e) - sq.inside_outside(p - h * e)) / (2 * h) for e in np.eye(3)]
    )
    scale = np.linalg.norm(fd, axis=1, keepdims=True)
    assert np.max(np.abs(grad - fd) / scale) < 1e-5


@pytest.mark.parametrize("name", list(SHAPES))
def test_normals_are_unit_outward_gradients(name):
    sq = SHAPES[name]
    rng = np.random.default_rng(2)
    s = sq.sample_surface(300, rng)
    n = sq.normals(s)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-12)
    g = sq.gradient(s)
    np.testing.assert_allclose(n, g / np.linalg.norm(g, axis=1, keepdims=True), atol=1e-9)
    # A small step along the normal leaves the solid; one against it enters.
    assert np.all(sq.inside_outside(s + 1e-5 * n) > 1.0)
    assert np.all(sq.inside_outside(s - 1e-5 * n) < 1.0)


@pytest.mark.parametrize("name", list(SHAPES))
def test_samples_and_parametric_points_lie_on_the_surface(name):
    sq = SHAPES[name]
    rng = np.random.default_rng(3)
    np.testing.assert_allclose(sq.inside_outside(sq.sample_surface(500, rng)), 1.0, atol=1e-9)
    eta = rng.uniform(-np.pi / 2, np.pi / 2, 300)
    omega = rng.uniform(-np.pi, np.pi, 300)
    np.testing.assert_allclose(sq.inside_outside(sq.surface_points(eta, omega)), 1.0, atol=1e-9)


@pytest.mark.parametrize("name", list(SHAPES))
def test_canonical_frame_round_trip(name):
    sq = SHAPES[name]
    q = np.random.default_rng(4).normal(scale=0.01, size=(100, 3))
    np.testing.assert_allclose(sq.to_canonical(sq.from_canonical(q)), q, atol=1e-12)


def test_box_faces_get_points_in_proportion_to_their_area():
    a = np.array([0.02, 0.05, 0.08])
    pts = Superquadric(a, [0.1, 0.1]).sample_surface(20000, np.random.default_rng(5))
    face = np.argmax(np.abs(pts) / a, axis=1)
    areas = np.array([a[1] * a[2], a[0] * a[2], a[0] * a[1]])
    np.testing.assert_allclose(np.bincount(face) / len(pts), areas / areas.sum(), atol=0.02)


def test_sampling_spacing_matches_an_area_uniform_reference():
    # Nearest-neighbour spacing of area-uniform points has a known spread; sampling uniformly in the
    # parameters (eta, omega) crowds the poles and the edges and spreads far more.
    import trimesh

    sq = Superquadric([0.02, 0.03, 0.08], [0.3, 0.6])
    rng = np.random.default_rng(6)

    def spread(pts):
        d, _ = cKDTree(pts).query(pts, k=2)
        return np.std(d[:, 1]) / np.mean(d[:, 1])

    vertices, faces = sq.mesh(200, 400)
    reference, _ = trimesh.sample.sample_surface(trimesh.Trimesh(vertices, faces), 3000, seed=7)
    ours = spread(sq.sample_surface(3000, rng))
    parametric = spread(
        sq.surface_points(rng.uniform(-np.pi / 2, np.pi / 2, 3000), rng.uniform(-np.pi, np.pi, 3000))
    )
    assert abs(ours - spread(reference)) < 0.05
    assert parametric > ours + 0.15


def test_volume_closed_form():
    assert Superquadric([0.03] * 3, [1.0, 1.0]).volume() == pytest.approx(4 / 3 * np.pi * 0.03**3, rel=1e-12)
    assert Superquadric([0.01, 0.02, 0.03], [1e-3, 1e-3]).volume() == pytest.approx(8 * 6e-6, rel=1e-2)
    assert Superquadric([0.01, 0.02, 0.03], [1.0, 1e-3]).volume() == pytest.approx(
        np.pi * 0.01 * 0.02 * 0.03 * 4 / 3 * 4 / np.pi * 1.0, rel=1e-2
    )  # square cross-sections under a round z profile: 4/pi times the ellipsoid's volume


@pytest.mark.parametrize("name", list(SHAPES))
def test_volume_against_monte_carlo(name):
    sq = SHAPES[name]
    rng = np.random.default_rng(8)
    verts, _ = sq.mesh(64, 128)
    lo, hi = verts.min(axis=0) - 1e-3, verts.max(axis=0) + 1e-3
    n = 400_000
    inside = sq.inside_outside(rng.uniform(lo, hi, size=(n, 3))) < 1.0
    box = float(np.prod(hi - lo))
    frac = inside.mean()
    mc, se = frac * box, np.sqrt(frac * (1 - frac) / n) * box
    assert abs(sq.volume() - mc) < 4 * se + 1e-3 * mc


def test_radial_distance_is_exact_on_a_sphere():
    sq = Superquadric([0.04] * 3, [1.0, 1.0], ROT, [0.1, 0.0, 0.0])
    p = np.random.default_rng(9).normal(scale=0.05, size=(100, 3)) + sq.translation
    np.testing.assert_allclose(
        sq.radial_distance(p), np.linalg.norm(p - sq.translation, axis=1) - 0.04, atol=1e-12
    )


@pytest.mark.parametrize("shape", [(0.4, 1.3), (0.1, 0.1), (1.9, 1.9), (1.0, 0.15)])
def test_surface_distance_is_exact_along_normals_of_convex_shapes(shape):
    # Outside a convex solid, a point offset by d along the outward normal is exactly d away.
    sq = Superquadric([0.03, 0.05, 0.07], shape, ROT, [0.01, 0.02, -0.03])
    rng = np.random.default_rng(10)
    s = sq.sample_surface(1000, rng)
    d = rng.uniform(0.0, 3e-3, 1000)
    err = surface_distance(s + d[:, None] * sq.normals(s), sq) - d
    assert np.median(np.abs(err)) < 1e-7
    assert np.quantile(np.abs(err), 0.99) < 5e-6
    assert np.all(err > -1e-9)  # distances to surface points: never below the true distance


@pytest.mark.parametrize("shape", [(0.4, 1.3), (0.1, 0.1), (1.9, 1.9), (1.0, 0.15)])
def test_undeformed_distance_from_radial_feet_is_the_general_one(shape):
    """From radial foot points, an undeformed superquadric's distances are computed in its canonical
    frame; a taper of 1e-12 (deformed, so the general path) gives the same distances."""
    sq = Superquadric([0.03, 0.05, 0.07], shape, ROT, [0.01, 0.02, -0.03])
    near = Superquadric(sq.scale, sq.shape, sq.rotation, sq.translation, taper=[1e-12, 0.0])
    rng = np.random.default_rng(12)
    p = sq.sample_surface(400, rng) + rng.normal(scale=4e-3, size=(400, 3))
    fast = surface_distance(p, sq, resolution=None, iterations=3)
    general = surface_distance(p, near, resolution=None, iterations=3)
    assert near.is_deformed and not sq.is_deformed
    np.testing.assert_allclose(fast, general, rtol=0, atol=1e-9)


def test_surface_distance_is_signed_and_beats_radial_distance():
    sq = Superquadric([0.01, 0.02, 0.06], [0.5, 1.0])
    rng = np.random.default_rng(11)
    s = sq.sample_surface(500, rng)
    d = rng.uniform(-2e-3, 2e-3, 500)
    p = s + d[:, None] * sq.normals(s)
    dist = surface_distance(p, sq)
    assert np.all(np.sign(dist) == np.sign(d))
    # Inside, the nearest point is not always along the normal, but never farther.
    assert np.all(np.abs(dist) <= np.abs(d) + 1e-9)
    assert np.median(np.abs(np.abs(sq.radial_distance(p)) - np.abs(d))) > 10 * np.median(
        np.abs(np.abs(dist) - np.abs(d))
    )


@pytest.mark.parametrize("name", list(SHAPES))
def test_dict_round_trip(name):
    sq = SHAPES[name]
    back = Superquadric.from_dict(json.loads(json.dumps(sq.to_dict())))
    for field in ("scale", "shape", "rotation", "translation", "taper", "bend"):
        np.testing.assert_array_equal(getattr(back, field), getattr(sq, field))
    d = sq.to_dict()
    del d["rotation"]
    np.testing.assert_allclose(Superquadric.from_dict(d).rotation, sq.rotation, atol=1e-12)


def test_from_dict_defaults_and_errors():
    sq = Superquadric.from_dict({"scale": [0.01, 0.02, 0.03], "shape": [1, 1]})
    np.testing.assert_array_equal(sq.rotation, np.eye(3))
    assert not sq.is_deformed
    with pytest.raises(InputError, match="scale"):
        Superquadric.from_dict({"shape": [1, 1]})


@pytest.mark.parametrize(
    "kwargs",
    [
        {"scale": [0.01, -0.02, 0.03]},
        {"scale": [0.01, 0.02]},
        {"shape": [0.0, 1.0]},
        {"shape": [1.0, np.nan]},
        {"rotation": np.diag([1.0, 1.0, -1.0])},
        {"rotation": 2 * np.eye(3)},
        {"taper": [1.5, 0.0]},
    ],
)
def test_invalid_parameters_are_refused(kwargs):
    args = {"scale": [0.01, 0.02, 0.03], "shape": [1.0, 1.0]} | kwargs
    with pytest.raises(InputError):
        Superquadric(**args)


def test_frozen_and_read_only():
    sq = SHAPES["plain"]
    with pytest.raises(AttributeError):
        sq.scale = np.ones(3)
    with pytest.raises(ValueError):
        sq.scale[0] = 1.0


@pytest.mark.parametrize("name", sorted(SHAPES))
def test_value_only_paths_give_the_same_values(name):
    """log F without its gradient and the inverse deformations without their Jacobians (the fast
    paths of distances and sampling) are the same numbers as the full evaluations."""
    sq = SHAPES[name]
    p = np.random.default_rng(3).normal(0, 0.05, (200, 3)) + sq.translation
    d = (p - sq.translation) @ sq.rotation
    q_full, _ = sq._bend_inv(d)
    if np.any(sq.taper != 0):
        q_full, _ = sq._taper_inv(q_full)
    np.testing.assert_array_equal(sq.to_canonical(p), q_full)
    lf, grad = sq._log_f(q_full)
    lf_only, none = sq._log_f(q_full, gradient=False)
    np.testing.assert_array_equal(lf_only, lf)
    assert none is None and grad.shape == (200, 3)


def test_sampling_tables_are_shared_and_read_only():
    from planner.perception import superquadric as S

    sq = SHAPES["boxy"]
    a = sq.sample_surface(500, np.random.default_rng(4))
    b = sq.sample_surface(500, np.random.default_rng(4))
    np.testing.assert_array_equal(a, b)
    faces = S._shared_grid_faces(64, 128)
    np.testing.assert_array_equal(faces, S._grid_faces(64, 128))
    with pytest.raises(ValueError):
        faces[0, 0] = 1
    _, faces_of_mesh = sq.mesh(8, 16)
    faces_of_mesh[0, 0] = 1  # mesh() hands out its own array


def test_compiled_radial_distance_is_the_numpy_refinement():
    """``surface_distance(resolution=None)`` of an undeformed superquadric runs compiled; it gives,
    to rounding, what the numpy refinement (``_refined_distance`` in the canonical frame from the radial
    foot points, the side from log F) gives."""
    from planner.perception.superquadric import _refined_distance

    rng = np.random.default_rng(31)
    for t in range(12):
        sq = Superquadric(
            rng.uniform(0.01, 0.08, 3),
            rng.uniform(0.1, 1.9, 2),
            Rotation.random(random_state=t).as_matrix(),
            rng.normal(0, 0.02, 3),
        )
        p = rng.normal(0, 0.05, (300, 3))
        q = (p - sq.translation) @ sq.rotation
        e1 = sq.shape[0]
        lf_p, _ = sq._log_f(q, gradient=False)
        start = q * np.exp(-0.5 * e1 * lf_p)[:, None]

        def project_c(x, sq=sq, e1=e1):
            return x * np.exp(-0.5 * e1 * sq._log_f(x, gradient=False)[0])[:, None]

        def normals_c(s, sq=sq):
            g = sq._log_f(s)[1]
            return g / np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-300)

        dist = _refined_distance(q, start, np.linalg.norm(q - start, axis=1), normals_c, project_c, 3)
        # Two computations of one distance: equal to rounding (1e-12 m), not bit for bit (another CPU
        # fuses or orders the float operations differently).
        np.testing.assert_allclose(
            surface_distance(p, sq, resolution=None, iterations=3),
            np.where(lf_p > 0, dist, -dist),
            rtol=0,
            atol=1e-12,
        )


@pytest.mark.parametrize("e", [0.1, 0.37, 0.5, 1.0, 1.5, 1.9, 2.0, 4.0])
def test_compiled_arc_length_table_is_the_numpy_one(e):
    """The surface sampling's arc-length table runs compiled (the superellipse's radius by exp and
    log); it is the numpy formula (the radius at every tabulated polar angle by powers, chord
    lengths, cumulative sum) to 1e-13 relative."""
    from planner.perception._sq_kernels import arc_lengths
    from planner.perception.superquadric import _arc_table

    for lo, hi in ((-np.pi / 2, np.pi / 2), (-np.pi, np.pi)):
        phi, c, s, log_c, log_s = _arc_table(lo, hi)
        np.testing.assert_allclose(np.exp(log_c), np.abs(c), rtol=1e-14, atol=0)
        for ax, ay in ((1.0, 1.0), (0.03, 0.07), (2.0, 0.5)):
            rad = (np.abs(c) ** (2.0 / e) + np.abs(s) ** (2.0 / e)) ** (-0.5 * e)
            ux, uy = c * rad, s * rad
            expected = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(ax * ux), np.diff(ay * uy)))])
            got = arc_lengths(c, s, log_c, log_s, e, ax, ay)
            np.testing.assert_allclose(got, expected, rtol=1e-13, atol=1e-13 * expected[-1])
