"""Fitting superquadrics: recovery of known shapes (clean, noisy, outliers, half views, deformed),
flat clouds, quality figures, determinism and bad input."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from planner.errors import InputError, PointCloudError, UnitsError
from planner.perception.fitting import (
    fit_error,
    fit_superquadric,
    fit_superquadric_result,
    pack_params,
    unpack_params,
)
from planner.perception.superquadric import Superquadric, surface_distance


def random_superquadric(rng):
    return Superquadric(
        scale=rng.uniform(0.02, 0.08, 3),
        shape=rng.uniform(0.1, 1.9, 2),
        rotation=Rotation.random(random_state=rng).as_matrix(),
        translation=rng.uniform(-0.05, 0.05, 3),
    )


def surface_error(a, b, rng, n=1000):
    """Symmetric mean surface-to-surface distance, metres."""
    return 0.5 * (
        np.abs(surface_distance(a.sample_surface(n, rng), b)).mean()
        + np.abs(surface_distance(b.sample_surface(n, rng), a)).mean()
    )


def test_recovers_random_superquadrics_from_clean_points():
    rng = np.random.default_rng(100)
    errors = []
    for _ in range(6):
        truth = random_superquadric(rng)
        fit = fit_superquadric(truth.sample_surface(1000, rng))
        errors.append(surface_error(truth, fit, rng))
    assert max(errors) < 2e-5  # 0.02 mm on 2-8 cm shapes


def test_recovers_random_superquadrics_from_noisy_points_with_outliers():
    rng = np.random.default_rng(101)
    errors = []
    for _ in range(6):
        truth = random_superquadric(rng)
        pts = truth.sample_surface(1000, rng) + rng.normal(scale=1e-3, size=(1000, 3))
        half = 1.5 * truth.scale.max()
        pts = np.concatenate([pts, truth.translation + rng.uniform(-half, half, (250, 3))])
        res = fit_superquadric_result(pts)
        errors.append(surface_error(truth, res.superquadric, rng))
        assert 0.7 < res.inlier_fraction < 0.85  # 1000 of 1250 are inliers, a few outliers touch the surface
        assert res.noise_sigma == pytest.approx(1e-3, rel=0.25)
    assert np.median(errors) < 1.5e-4


def test_outliers_cost_a_diamond_section_little_over_its_noise_only_fit():
    """Same shape, same noisy points, with and without 250 outliers: the outliers may cost a few per
    cent (some land on the surface), not a different fit. A diamond-like section (eps2 ~ 1.8) has sharp
    edges, where a far outlier's distance to the tangent plane at an unconverged foot point can be near
    zero, so that it passed for an inlier and pinned the fit (1.4-2.7 times the noise-only error)."""
    ratios = []
    for k in range(4):
        rng = np.random.default_rng(200 + k)
        rot = Rotation.random(random_state=rng).as_matrix()
        truth = Superquadric([0.039, 0.051, 0.052], [0.35, 1.82], rot, [0.01, -0.02, 0.0])
        pts = truth.sample_surface(1000, rng) + rng.normal(scale=1e-3, size=(1000, 3))
        outliers = truth.translation + rng.uniform(-0.078, 0.078, (250, 3))
        noise_only = surface_error(truth, fit_superquadric(pts), np.random.default_rng(k))
        cluttered = surface_error(truth, fit_superquadric(np.r_[pts, outliers]), np.random.default_rng(k))
        ratios.append(cluttered / noise_only)
    assert max(ratios) < 1.25


def test_half_view_is_completed_plausibly():
    rng = np.random.default_rng(102)
    errors = []
    for _ in range(6):
        truth = random_superquadric(rng)
        pts = truth.sample_surface(1000, rng)
        pts = pts[(pts - truth.translation) @ rng.normal(size=3) > 0]
        fit = fit_superquadric(pts + rng.normal(scale=1e-3, size=pts.shape))
        errors.append(surface_error(truth, fit, rng))
    assert np.median(errors) < 1e-3


def test_outlier_model_is_what_handles_outliers():
    rng = np.random.default_rng(103)
    truth = Superquadric([0.03, 0.04, 0.05], [0.5, 0.8], Rotation.random(random_state=3).as_matrix())
    pts = truth.sample_surface(1000, rng) + rng.normal(scale=1e-3, size=(1000, 3))
    pts = np.concatenate([pts, rng.uniform(-0.075, 0.075, (250, 3))])
    robust = surface_error(truth, fit_superquadric(pts), rng)
    plain = surface_error(truth, fit_superquadric(pts, outliers=False), rng)
    assert robust < 2e-4
    assert plain > 5 * robust


def bent_cylinder():
    rot = Rotation.random(random_state=0).as_matrix()
    return Superquadric([0.008, 0.008, 0.04], [0.2, 1.0], rot, [0.01, 0.0, 0.02], bend=[15.0, 0.5])


def test_bent_cylinder_needs_and_gets_bending():
    truth = bent_cylinder()
    rng = np.random.default_rng(104)
    pts = truth.sample_surface(800, rng) + rng.normal(scale=5e-4, size=(800, 3))
    straight = fit_superquadric(pts)
    bent = fit_superquadric_result(pts, deform="bend")
    auto = fit_superquadric_result(pts, deform="auto")
    assert bent.deform == "bend" and auto.deform == "bend"
    assert surface_error(truth, straight, rng) > 1e-3
    assert surface_error(truth, bent.superquadric, rng) < 2e-4
    assert abs(bent.superquadric.bend[0]) == pytest.approx(15.0, rel=0.1)
    assert bent.median_abs_distance == pytest.approx(0.6745 * 5e-4, rel=0.2)


def test_taper_is_recovered_and_auto_leaves_plain_shapes_plain():
    rng = np.random.default_rng(105)
    rot = Rotation.random(random_state=1).as_matrix()
    tapered = Superquadric([0.03, 0.03, 0.06], [0.2, 1.0], rot, [0.0, 0.0, 0.02], taper=[0.4, 0.3])
    pts = tapered.sample_surface(800, rng) + rng.normal(scale=5e-4, size=(800, 3))
    res = fit_superquadric_result(pts, deform="auto")
    assert res.deform == "taper"
    assert surface_error(tapered, res.superquadric, rng) < 2e-4
    assert np.sort(np.abs(res.superquadric.taper)) == pytest.approx([0.3, 0.4], abs=0.05)

    plain = Superquadric([0.03, 0.02, 0.05], [0.5, 0.5], rot)
    pts = plain.sample_surface(800, rng) + rng.normal(scale=5e-4, size=(800, 3))
    assert fit_superquadric_result(pts, deform="auto").deform == "none"


@pytest.mark.parametrize("noise", [0.0, 3e-4])
def test_flat_cloud_fits_a_flat_box(noise):
    rng = np.random.default_rng(106)
    rot = Rotation.random(random_state=2).as_matrix()
    local = np.column_stack([rng.uniform(-0.05, 0.05, 500), rng.uniform(-0.03, 0.03, 500), np.zeros(500)])
    pts = (local + rng.normal(scale=noise, size=local.shape)) @ rot.T + [0.1, 0.0, 0.2]
    res = fit_superquadric_result(pts)
    sq = res.superquadric
    order = np.argsort(sq.scale)[::-1]
    assert sq.scale[order] == pytest.approx([0.05, 0.03, 1e-3], abs=2e-3)
    assert abs(sq.rotation[:, order[2]] @ rot[:, 2]) > 0.999  # thin along the plane's normal
    assert sq.shape[0] <= 0.2  # flat faces
    assert np.quantile(sq.inside_outside(pts), 0.98) <= 1.0  # the box holds the points
    assert np.max(np.abs(surface_distance(pts, sq, resolution=64))) < 2e-3


def test_fit_quality_figures():
    rng = np.random.default_rng(107)
    truth = Superquadric([0.04, 0.03, 0.05], [0.7, 0.6])
    pts = truth.sample_surface(1000, rng) + rng.normal(scale=1e-3, size=(1000, 3))
    res = fit_superquadric_result(pts)
    assert res.median_abs_distance == pytest.approx(0.6745e-3, rel=0.1)
    assert res.inlier_fraction > 0.98
    assert fit_error(pts, res.superquadric) == pytest.approx(res.median_abs_distance, rel=0.05)


def test_same_seed_same_fit():
    rng = np.random.default_rng(108)
    truth = random_superquadric(rng)
    pts = truth.sample_surface(1000, rng) + rng.normal(scale=1e-3, size=(1000, 3))
    a = fit_superquadric(pts, rng=5).to_dict()
    b = fit_superquadric(pts, rng=np.random.default_rng(5)).to_dict()
    assert a == b
    assert fit_superquadric(pts).to_dict() == fit_superquadric(pts).to_dict()


@pytest.mark.parametrize("deform", ["none", "taper", "bend"])
def test_pack_unpack_round_trip(deform):
    sq = Superquadric(
        [0.01, 0.02, 0.03],
        [0.4, 1.2],
        Rotation.random(random_state=4).as_matrix(),
        [0.1, 0.2, 0.3],
        taper=[0.2, -0.1] if deform == "taper" else [0, 0],
        bend=[5.0, 1.0] if deform == "bend" else [0, 0],
    )
    base = Rotation.random(random_state=5).as_matrix()
    x = pack_params(sq, deform, base)
    assert x.shape == ((11,) if deform == "none" else (13,))
    back = unpack_params(x, deform, base)
    np.testing.assert_allclose(back.rotation, sq.rotation, atol=1e-12)
    np.testing.assert_allclose(
        np.r_[back.scale, back.shape, back.taper, back.bend], np.r_[sq.scale, sq.shape, sq.taper, sq.bend]
    )


@pytest.mark.parametrize(
    "points, error",
    [
        (np.zeros((0, 3)), PointCloudError),
        (np.full((50, 3), np.nan), PointCloudError),
        (np.ones((50, 2)), PointCloudError),
        (np.ones((50, 3)), PointCloudError),  # all duplicates
        (np.outer(np.linspace(0, 0.1, 50), [1.0, 2.0, 3.0]), PointCloudError),  # collinear
        (np.random.default_rng(0).normal(size=(5, 3)) * 0.01, PointCloudError),  # too few
        (np.random.default_rng(0).normal(size=(200, 3)) * 30.0, UnitsError),  # millimetres
    ],
)
def test_bad_points_raise_typed_errors(points, error):
    with pytest.raises(error):
        fit_superquadric(points)


def test_unknown_deformation_is_refused():
    pts = Superquadric([0.02, 0.03, 0.04], [1.0, 1.0]).sample_surface(200, np.random.default_rng(0))
    with pytest.raises(InputError, match="deform"):
        fit_superquadric(pts, deform="twist")


@pytest.mark.parametrize("which", ["radial", "euclidean"])
@pytest.mark.parametrize("shape", [(0.5, 1.4), (0.2, 0.9), (1.0, 1.0)])
def test_residual_jacobians_match_finite_differences(which, shape):
    import oracles

    from planner.perception import _batch as F

    rng = np.random.default_rng(109)
    batch = F._Batch(
        np.array([[0.8, 1.2, 1.5]]),
        np.array([shape]),
        Rotation.random(1, random_state=6).as_matrix(),
        np.array([[0.1, -0.2, 0.05]]),
        np.full(1, 0.01),
        np.full(1, 0.1),
    )
    sq = Superquadric(batch.scale[0], batch.shape[0], batch.rotation[0], batch.centre[0])
    # Points near the surface, as where the fit uses the residuals (about 3 mm on a 5 cm part).
    p = sq.sample_surface(60, rng) + rng.normal(scale=0.06, size=(60, 3))

    def fn(b, jacobian):  # closest points converged, so that the residual is smooth in the parameters
        if which == "radial":
            return oracles.radial_residual(p, b, jacobian=jacobian)
        return oracles.euclidean_residual(p, b, jacobian=jacobian, iterations=10)

    _, jac = fn(batch, True)
    h = 1e-6
    for k in range(11):
        step = np.zeros((1, 11))
        step[:, k] = h
        plus, _ = fn(oracles.step(batch, step, (1e-9, 1e9)), False)
        minus, _ = fn(oracles.step(batch, -step, (1e-9, 1e9)), False)
        np.testing.assert_allclose(jac[..., k], (plus - minus) / (2 * h), rtol=1e-4, atol=1e-6)


def test_validated_entry_point_gives_the_public_fit_and_options_are_checked():
    """``perceive`` skips re-validating its parts through ``_fit_points``: the same fit. Options are
    one ``FitOptions``, by name or whole; a bad one is refused with its name."""
    from planner import FitOptions
    from planner.perception.fitting import _fit_points

    rng = np.random.default_rng(31)
    sq = random_superquadric(rng)
    pts = sq.sample_surface(600, rng) + rng.normal(0, 0.001, (600, 3))
    a, b = fit_superquadric_result(pts, rng=2), _fit_points(pts, rng=2)
    assert a.superquadric.to_dict() == b.superquadric.to_dict()
    assert a.median_abs_distance == b.median_abs_distance
    c = fit_superquadric_result(pts, rng=2, options=FitOptions(keep=1, subsample=200))  # the defaults
    assert c.superquadric.to_dict() == a.superquadric.to_dict()
    d = fit_superquadric_result(pts, rng=2, options=FitOptions(deform="taper"), deform="none")  # by name wins
    assert d.superquadric.to_dict() == a.superquadric.to_dict()
    for bad in (dict(deform="twist"), dict(keep=0), dict(subsample=2.5), dict(min_scale=-1.0)):
        field = next(iter(bad))
        with pytest.raises(InputError, match=field if field != "deform" else "deform"):
            fit_superquadric_result(pts, **bad)
    with pytest.raises(TypeError):
        fit_superquadric_result(pts, search_iteration=3)  # a misspelt option


@pytest.mark.parametrize("thickness, flat", [(0.0, True), (0.0012, True), (0.002, False), (0.01, False)])
def test_flat_box_decision_at_the_threshold(thickness, flat):
    """The cheap eigenvalue test in front of the SVD only ever rules out clouds well above the
    flatness threshold (spread 1.5 min_scale = 1.5 mm): near it the SVD decides."""
    from planner.perception._fit_steps import _flat_box

    rng = np.random.default_rng(32)
    pts = np.c_[rng.uniform(-0.05, 0.05, (800, 2)), rng.normal(0, 1.0, 800) * thickness]
    assert (_flat_box(pts, 1e-3) is not None) == flat


def test_close_twins_are_told_apart_on_all_points():
    """Only a runner-up within the margin of the subsample's best goes on to the all-points decision."""
    from planner.perception._fit_steps import _TWIN_MARGIN, _contenders

    m = _TWIN_MARGIN
    assert list(_contenders(np.array([3.0 + 1.5 * m, 3.0, 3.0 + 0.5 * m, 90.0]))) == [1, 2]
    assert list(_contenders(np.array([3.0 + 1.5 * m, 3.0, 3.0 + 2.0 * m]))) == [1]
    assert list(_contenders(np.array([1.0]))) == [0]


def test_a_tie_between_twins_goes_to_the_smaller():
    from planner.perception._fit_steps import _TIE_NATS, _likelier_or_smaller

    small, big = [0.02, 0.03, 0.04], [0.03, 0.03, 0.04]
    assert _likelier_or_smaller(np.array([10.0, 10.0 + 0.5 * _TIE_NATS]), np.array([big, small])) == 1
    assert _likelier_or_smaller(np.array([10.0, 10.0 + 2.0 * _TIE_NATS]), np.array([big, small])) == 0


def test_distances_filled_in_from_known_ones_are_the_distances():
    from planner.perception.fitting import _distances

    rng = np.random.default_rng(21)
    sq = Superquadric([0.01, 0.012, 0.05], [0.4, 0.9], translation=[0.0, 0.01, 0.0], bend=[15.0, 0.4])
    pts = sq.sample_surface(400, rng) + rng.normal(scale=1e-3, size=(400, 3))
    direct = surface_distance(pts, sq, resolution=None, iterations=3)
    idx = np.sort(rng.choice(400, 300, replace=False))
    known = (idx, surface_distance(pts[idx], sq, resolution=None, iterations=3))
    np.testing.assert_allclose(_distances(pts, sq, known), direct, rtol=0, atol=1e-15)
    np.testing.assert_allclose(_distances(pts, sq, (np.arange(400), direct)), direct, rtol=0, atol=0)
    np.testing.assert_array_equal(_distances(pts, sq, None), direct)


def test_final_distances_of_a_large_cloud_are_those_of_every_point():
    """Above ``max_points`` the final fit sees a subset; the report's distances and inlier fraction
    are of all points (the subset's own, the rest's computed): the same as fitting them all would
    report for that surface."""
    rng = np.random.default_rng(22)
    truth = random_superquadric(rng)
    pts = truth.sample_surface(3000, rng) + rng.normal(scale=1e-3, size=(3000, 3))
    res = fit_superquadric_result(pts, max_points=1000)
    d = surface_distance(pts, res.superquadric, resolution=None, iterations=3)
    assert res.inlier_fraction > 0.95
    assert res.median_abs_distance == pytest.approx(np.median(np.abs(d)), rel=0.02)


def _tube_wall(rng: np.random.Generator, radii, length: float, n: int = 1500) -> np.ndarray:
    """Points on the side wall of an elliptic tube along z (no caps), 1 mm noise, metres."""
    theta, z = rng.uniform(0, 2 * np.pi, n), rng.uniform(-length / 2, length / 2, n)
    wall = np.column_stack([radii[0] * np.cos(theta), radii[1] * np.sin(theta), z])
    turn = Rotation.random(random_state=rng).as_matrix()
    return (wall + rng.normal(scale=1e-3, size=(n, 3))) @ turn.T


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_a_tube_seen_without_caps_is_as_long_as_its_points(seed):
    """Nothing in the residuals of a capless wall bounds its length; the fit is cut to the points'
    reach (flat ends) and fits the wall as closely."""
    rng = np.random.default_rng(seed)
    radii = (0.03, 0.03) if seed % 2 == 0 else (0.03, 0.018)
    pts = _tube_wall(rng, radii, 0.10)
    res = fit_superquadric_result(pts, rng=seed)
    sq = res.superquadric
    assert 2 * sq.scale.max() == pytest.approx(0.10, rel=0.25)
    np.testing.assert_allclose(np.sort(sq.scale)[:2], np.sort(radii), rtol=0.1)
    assert res.median_abs_distance < 1e-3  # 1 mm noise: a median |distance| of about 0.67 mm


def test_surfaces_whose_ends_are_seen_are_not_trimmed():
    """A closed cylinder, and the same seen from one side (half view), keep the plain fit."""
    rng = np.random.default_rng(5)
    sq = Superquadric([0.02, 0.03, 0.06], [0.2, 1.0], Rotation.random(random_state=rng).as_matrix())
    whole = sq.sample_surface(1000, rng) + rng.normal(scale=1e-3, size=(1000, 3))
    half = whole[whole @ sq.rotation[:, 2] > 0]
    for pts in (whole, half):
        trimmed = fit_superquadric_result(pts, rng=0).superquadric
        plain = fit_superquadric_result(pts, rng=0, trim_unseen=False).superquadric
        np.testing.assert_array_equal(trimmed.scale, plain.scale)


@pytest.mark.parametrize("seed", [0, 2, 4])
def test_a_curved_sheet_is_not_cut_along_its_arc(seed):
    """A 60 degree patch of a cylinder wall reaches no end of two axes; cutting it along its arc would
    call a fifth of it outliers, and is refused: the fit is the one without the trim."""
    rng = np.random.default_rng(seed)
    t, z = rng.uniform(-np.pi / 6, np.pi / 6, 1500), rng.uniform(-0.02, 0.02, 1500)
    sheet = np.column_stack([0.05 * np.cos(t), 0.05 * np.sin(t), z]) + rng.normal(scale=1e-3, size=(1500, 3))
    sheet = sheet @ Rotation.random(random_state=seed).as_matrix().T
    trimmed = fit_superquadric_result(sheet, rng=0).superquadric
    plain = fit_superquadric_result(sheet, rng=0, trim_unseen=False).superquadric
    np.testing.assert_array_equal(trimmed.scale, plain.scale)


#: A cloud's fit batched with others vs alone: the same steps, but numpy's vectorised parts (noise
#: model, areas, scores) run on arrays of other shapes, a few ulp apart on another CPU. The LMs and
#: the twin and deformation choices follow the costs, so ulps grow; clouds perturbed by 2 ulp moved
#: the fits by at most 1e-12 m in lengths and 6e-11 in shape exponents and rotations (measured).
#: Lengths (m) to 1e-9, dimensionless parameters to 1e-8 (curvature, 1/m, relative 1e-8): a fit of
#: another cloud, another generator or other options is off by 1e-5 and more.
SAME_FIT_M = 1e-9
SAME_FIT_PARAM = 1e-8


def _same_fit(a, b) -> None:
    sa, sb = a.superquadric, b.superquadric
    for name, atol in (("scale", SAME_FIT_M), ("translation", SAME_FIT_M), ("shape", SAME_FIT_PARAM),
                       ("rotation", SAME_FIT_PARAM), ("taper", SAME_FIT_PARAM)):  # fmt: skip
        np.testing.assert_allclose(getattr(sb, name), getattr(sa, name), rtol=0, atol=atol, err_msg=name)
    np.testing.assert_allclose(sb.bend, sa.bend, rtol=SAME_FIT_PARAM, atol=SAME_FIT_PARAM)
    assert b.median_abs_distance == pytest.approx(a.median_abs_distance, rel=0, abs=SAME_FIT_M)
    # a count (weights > 0.5) and a label: exact
    assert (a.inlier_fraction, a.deform) == (b.inlier_fraction, b.deform)


def test_clouds_fitted_side_by_side_get_the_fits_they_get_alone():
    """``_fit_many`` runs one LM over the hypotheses of several clouds: each cloud's fit, deformed or
    not, is its own fit with the same generator (to rounding: ``_same_fit``), whatever it is batched
    with (clouds of other sizes are fitted in their own batches)."""
    from planner.perception.fitting import _fit_many, _fit_points

    rng = np.random.default_rng(30)
    clouds = []
    for n in (400, 400, 1200, 150, 400):
        truth = random_superquadric(rng)
        clouds.append(truth.sample_surface(n, rng) + rng.normal(scale=1e-3, size=(n, 3)))
    clouds.append(_tube_wall(rng, (0.03, 0.02), 0.08, n=400))  # the capless cut, in a batch
    modes = ["none", "auto", "none", "taper", "auto", "none"]
    alone = [
        _fit_points(c, rng=np.random.default_rng(i), deform=m)
        for i, (c, m) in enumerate(zip(clouds, modes, strict=True))
    ]
    batched = _fit_many(clouds, rng=[np.random.default_rng(i) for i in range(len(clouds))], deform=modes)
    for a, b in zip(alone, batched, strict=True):
        _same_fit(a, b)
    # One shared generator, in the clouds' order (undeformed fits only).
    shared_alone = np.random.default_rng(7)
    alone = [fit_superquadric_result(c, rng=shared_alone) for c in clouds]
    shared = np.random.default_rng(7)
    for a, b in zip(alone, _fit_many(clouds, rng=shared), strict=True):
        _same_fit(a, b)
    assert shared.integers(1 << 30) == shared_alone.integers(1 << 30)  # the same draws
    with pytest.raises(InputError):
        _fit_many(clouds, rng=shared, deform="auto")
    with pytest.raises(TypeError):
        _fit_many(clouds, rng=shared, search_iteration=3)  # a misspelt option


def test_compiled_foot_points_and_noise_bias_are_the_numpy_ones():
    """The compiled Euclidean residuals, foot points and noise bias of the final fit (``_lm._feet``,
    ``_feet_noise_bias``) are the numpy ones (``oracles.foot_points``, ``euclidean_residual``,
    ``noise_bias``) to rounding, on shared points and on per-hypothesis points."""
    import oracles

    from planner.perception._batch import _Batch, _canonical
    from planner.perception._lm import _feet, _feet_noise_bias

    rng = np.random.default_rng(41)
    h = 5
    b = _Batch(
        rng.uniform(0.3, 1.5, (h, 3)),
        rng.uniform(0.1, 1.9, (h, 2)),
        Rotation.random(h, random_state=2).as_matrix(),
        rng.normal(0, 0.2, (h, 3)),
        rng.uniform(0.01, 0.05, h),
        np.full(h, 0.1),
    )
    for p in (rng.normal(0, 1.0, (200, 3)), rng.normal(0, 1.0, (h, 200, 3))):
        r, s = _feet(p, b)
        compiled = (r, s, _feet_noise_bias(s, b))
        s_ref = oracles.foot_points(_canonical(p, b), b)[0]
        numpy = (oracles.euclidean_residual(p, b)[0], s_ref, oracles.noise_bias(s_ref, b))
        for x, y in zip(numpy, compiled, strict=True):
            np.testing.assert_allclose(y, x, rtol=1e-9, atol=1e-12)
        assert np.abs(compiled[2]).max() > 0  # curved surfaces: a bias


def test_compiled_neighbour_distances_are_the_k_d_trees():
    """The dense subsample's k-th neighbour distances (compiled, a grid search): the k-d tree's values
    (to rounding), on small and large clouds, flat and elongated ones, with duplicates, and with fewer
    points than neighbours asked for."""
    from scipy.spatial import cKDTree

    from planner.perception._neighbours import kth_neighbour_distance

    rng = np.random.default_rng(12)
    for t in range(40):
        n = int(rng.integers(3, 300)) if t % 2 else int(rng.integers(300, 6000))
        p = rng.normal(size=(n, 3)) * rng.uniform(0.001, 0.1, 3)
        if t % 3 == 0:
            p[: n // 3] = p[0]  # duplicates
        if t % 5 == 0:
            p[:, 2] = 0.0  # flat
        pool = p[rng.choice(n, min(n, 300), replace=False)]
        expected = cKDTree(p).query(pool, k=7)[0][:, -1]
        # compiled vs scipy: the root of a sum of three squares each, a few ulp apart at most if
        # summed in another order (duplicates: 0 either way)
        np.testing.assert_allclose(kth_neighbour_distance(pool, p, 6), expected, rtol=1e-13, atol=0)
    same = np.zeros((4, 3))
    # fewer points than neighbours: inf by construction
    np.testing.assert_array_equal(kth_neighbour_distance(same, same, 6), np.full(4, np.inf))


def test_the_grid_search_finds_the_nearest_point_from_far_away_too():
    """``_nearest`` (which skips cells farther than the best so far): the k-d tree's nearest point for
    queries inside the cloud and up to ten times its size away; with ``enough``, any point within
    that distance where the nearest is, and the nearest where it is not."""
    from scipy.spatial import cKDTree

    from planner.perception._neighbours import _nearest, _point_grid

    rng = np.random.default_rng(3)
    for t in range(12):
        n = int(rng.integers(5, 4000))
        p = rng.normal(size=(n, 3)) * rng.uniform(0.005, 0.1, 3)
        if t % 3 == 0:
            p[:, 2] = 0.0  # flat
        grid = _point_grid(p, 2.0)
        span = float(np.ptp(p, axis=0).max())
        far = rng.normal(size=(200, 3)) * span * rng.uniform(0.1, 10.0, (200, 1))
        queries = np.vstack([p[:50] + 1e-4, far])
        d_true, i_true = cKDTree(p).query(queries)
        best_d, best_i = np.empty(1), np.empty(1, dtype=np.int64)
        enough = (0.5 * np.median(d_true)) ** 2
        for q, x in enumerate(queries):
            _nearest(p, grid, x[0], x[1], x[2], best_d, best_i, -1.0)
            np.testing.assert_allclose(np.sqrt(best_d[0]), d_true[q], rtol=1e-12, atol=1e-15)
            _nearest(p, grid, x[0], x[1], x[2], best_d, best_i, enough)
            if d_true[q] ** 2 <= enough:
                assert best_d[0] <= enough
                assert np.isclose(best_d[0], np.sum((p[best_i[0]] - x) ** 2), rtol=1e-12)
            else:
                np.testing.assert_allclose(np.sqrt(best_d[0]), d_true[q], rtol=1e-12, atol=1e-15)
