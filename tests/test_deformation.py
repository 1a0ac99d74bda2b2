"""Deformation fits (``deformation`` and its kernels ``_deformed``): the residual's Jacobian, the
score test, the starts, recovery of bent and tapered shapes, and the handles of the built-in objects."""

from dataclasses import replace

import numpy as np
import oracles
import pytest
from scipy.spatial.transform import Rotation

from planner.perception import _deformed as M
from planner.perception import deformation as D
from planner.perception.fitting import fit_error, fit_superquadric_result
from planner.perception.superquadric import Superquadric


def _score_test(points, sq):
    """``deformation._evidence`` at an undeformed fit ``sq`` of ``points`` (N, 3) metres, all points
    weighted 1: one ``DeformationEvidence`` per fitted mode (bend coefficients in 1/m)."""
    origin, unit = D._normalisation(points)
    evidence = D._evidence((points - origin) / unit, np.ones(len(points)), D._to_state(sq, origin, unit))
    return [
        replace(ev, coefficients=ev.coefficients / unit if ev.mode == "bend" else ev.coefficients)
        for ev in evidence
    ]


def _state(mode):
    deform = {"bend": [0.7, 0.4], "strong_bend": [2.2, -2.5], "taper": [0.3, -0.2]}[mode]
    mode = "bend" if mode == "strong_bend" else mode
    return M._State(
        scale=np.array([0.3, 0.25, 1.2]),
        shape=np.array([0.4, 0.9]),
        rotation=Rotation.random(random_state=7).as_matrix(),
        centre=np.array([0.1, -0.05, 0.02]),
        deform=np.array(deform),
    )


@pytest.mark.parametrize("residuals", [M._residuals, oracles.deformed_residual], ids=["compiled", "numpy"])
@pytest.mark.parametrize("mode", ["bend", "strong_bend", "taper"])
def test_residual_jacobian_matches_finite_differences(mode, residuals):
    """All 13 columns, the deformation's own closed-form derivatives included; "strong_bend" turns the
    tube's axis by more than 2.5 rad over its length."""
    st = _state(mode)
    mode = "bend" if mode == "strong_bend" else mode
    rng = np.random.default_rng(0)
    sq = Superquadric(st.scale, st.shape, st.rotation, st.centre, **{mode: st.deform})
    p = sq.sample_surface(80, rng) + rng.normal(scale=0.05, size=(80, 3))
    r, jac, gnorm = residuals(p, st, mode)
    np.testing.assert_allclose(r, sq.radial_distance(p), atol=1e-10)  # the model is superquadric.py's
    h = 1e-6
    for k in range(13):
        step = np.zeros(13)
        step[k] = h
        plus = residuals(p, oracles.apply_step(st, step, mode, (1e-9, 1e9)), mode)[0]
        minus = residuals(p, oracles.apply_step(st, -step, mode, (1e-9, 1e9)), mode)[0]
        np.testing.assert_allclose(jac[:, k], (plus - minus) / (2 * h), rtol=1e-4, atol=1e-6)
    # the gradient norm is that of the residual in space
    e = np.eye(3) * h
    grad = np.stack(
        [(sq.radial_distance(p + e[i]) - sq.radial_distance(p - e[i])) / (2 * h) for i in range(3)], 1
    )
    np.testing.assert_allclose(gnorm, np.linalg.norm(grad, axis=1), rtol=1e-4)


@pytest.mark.parametrize("mode", ["bend", "strong_bend", "taper", "tiny_bend", "unbent"])
def test_compiled_residuals_are_the_numpy_ones(mode):
    """The compiled residuals, Jacobian and gradient norms (``_deformed_kernels._deformed_eval``) are
    the numpy statement's (``oracles.deformed_residual``) to rounding, on both sides of the small
    curvature's series switch (1e-6) and unbent."""
    k = {"tiny_bend": 5e-7, "unbent": 0.0}.get(mode)
    st = _state("bend" if k is not None else mode)
    if k is not None:
        st = M._State(st.scale, st.shape, st.rotation, st.centre, np.array([k, 0.4]))
    mode = "taper" if mode == "taper" else "bend"
    p = np.random.default_rng(1).normal(0, 0.6, (70, 3))
    for got, want in zip(M._residuals(p, st, mode), oracles.deformed_residual(p, st, mode), strict=True):
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("mode", ["bend", "taper"])
@pytest.mark.parametrize("axis", [0, 1, 2])
def test_displacement_fields_are_the_first_order_deformation(mode, axis):
    rng = np.random.default_rng(1)
    q = rng.normal(size=(50, 3)) * 0.3
    scale = np.array([0.5, 0.6, 0.7])
    coef = np.array([1e-4, -2e-4])
    order = [(axis + 1) % 3, (axis + 2) % 3, axis]
    if mode == "bend":
        deform = {"bend": [float(np.hypot(*coef)), float(np.arctan2(coef[1], coef[0]))]}
    else:
        deform = {"taper": coef}
    sq = Superquadric(scale[order], [1.0, 1.0], **deform)  # deformed about its z = our ``axis``
    moved = sq._bend_fwd(sq._taper_fwd(q[:, order]))
    inverse = np.argsort(order)
    predicted = q + D._displacements(q, scale, mode, axis) @ coef
    np.testing.assert_allclose(moved[:, inverse], predicted, atol=1e-7)


def handle(k=33.0, noise=1e-3, n=500, seed=0):
    """A mug-handle-like torus arc: 5 mm tube radius, arc radius 1/k, about 200 degrees."""
    rot = Rotation.random(random_state=seed).as_matrix()
    truth = Superquadric([0.005, 0.005, 3.4 / (2 * k)], [0.3, 1.0], rot, [0.02, 0.0, 0.05], bend=[k, 0.3])
    rng = np.random.default_rng(seed)
    return truth, truth.sample_surface(n, rng) + rng.normal(scale=noise, size=(n, 3))


def test_score_test_wants_bending_for_a_handle_and_nothing_for_plain_shapes():
    truth, pts = handle()
    res = fit_superquadric_result(pts)
    ev = {e.mode: e for e in _score_test(pts, res.superquadric)}
    assert ev["bend"].bic_gain > 0
    rng = np.random.default_rng(2)
    for seed in range(3):
        plain = Superquadric(
            rng.uniform(0.02, 0.06, 3),
            rng.uniform(0.3, 1.5, 2),
            Rotation.random(random_state=seed).as_matrix(),
        )
        cloud = plain.sample_surface(800, rng) + rng.normal(scale=1e-3, size=(800, 3))
        fit = fit_superquadric_result(cloud)
        gains = [e.bic_gain for e in _score_test(cloud, fit.superquadric)]
        assert max(gains) < 0


def test_circle_start_reads_the_arc():
    truth, pts = handle(k=30.0, noise=5e-4)
    unit = float(np.sqrt(np.mean(np.sum((pts - pts.mean(0)) ** 2, axis=1))))
    st = D._circle_start((pts - pts.mean(0)) / unit)
    assert st.deform[0] / unit == pytest.approx(30.0, rel=0.1)
    assert st.scale[2] * unit == pytest.approx(truth.scale[2], rel=0.15)
    rod = Superquadric([0.005, 0.005, 0.06], [0.3, 1.0]).sample_surface(400, np.random.default_rng(1))
    assert D._circle_start(rod / 0.03) is None  # a straight rod does not curve


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_handle_bend_is_recovered(seed):
    truth, pts = handle(seed=seed)
    straight = fit_superquadric_result(pts)
    bent = fit_superquadric_result(pts, deform="bend", rng=seed)
    auto = fit_superquadric_result(pts, deform="auto", rng=seed)
    assert auto.deform == "bend"
    assert bent.superquadric.bend[0] == pytest.approx(33.0, rel=0.1)
    # the true surface's own error is the noise's (about 0.66 mm): the bent fit comes within 15 % of
    # it (measured 7-8 %), the straight one stays more than 30 % above it (measured 35-60 %)
    floor = fit_error(pts, truth)
    assert fit_error(pts, bent.superquadric) < 1.15 * floor
    assert fit_error(pts, straight.superquadric) > 1.3 * floor


def test_same_seed_same_deformed_fit():
    _, pts = handle(seed=4)
    a = fit_superquadric_result(pts, deform="auto", rng=3).superquadric.to_dict()
    b = fit_superquadric_result(pts, deform="auto", rng=np.random.default_rng(3)).superquadric.to_dict()
    assert a == b


def test_auto_does_not_fit_deformations_a_plain_shape_does_not_need(monkeypatch):
    def no_fit(*args, **kwargs):
        raise AssertionError("a deformed LM was run")

    monkeypatch.setattr(D, "_start_runs", no_fit)
    rng = np.random.default_rng(5)
    for seed in range(3):
        plain = Superquadric(
            rng.uniform(0.02, 0.08, 3),
            rng.uniform(0.1, 1.9, 2),
            Rotation.random(random_state=seed).as_matrix(),
        )
        cloud = plain.sample_surface(1000, rng) + rng.normal(scale=1e-3, size=(1000, 3))
        assert fit_superquadric_result(cloud, deform="auto").deform == "none"


def test_taper_axis_and_coefficients_come_from_the_score_test():
    rng = np.random.default_rng(6)
    rot = Rotation.random(random_state=8).as_matrix()
    truth = Superquadric([0.03, 0.035, 0.06], [0.4, 1.0], rot, taper=[0.3, -0.25])
    pts = truth.sample_surface(1000, rng) + rng.normal(scale=5e-4, size=(1000, 3))
    straight = fit_superquadric_result(pts).superquadric
    ev = {e.mode: e for e in _score_test(pts, straight)}["taper"]
    assert ev.bic_gain > 0
    assert abs(straight.rotation[:, ev.axis] @ rot[:, 2]) > 0.95  # tapered along the true z
    res = fit_superquadric_result(pts, deform="auto")
    assert res.deform == "taper"
    assert np.sort(np.abs(res.superquadric.taper)) == pytest.approx([0.25, 0.3], abs=0.05)


def test_mug_handle_scan_is_fitted_as_a_bent_tube():
    """Three laser scans of the (open) mug: its handle comes out bent every time, on the true surface
    (within the 1 mm noise), clearly nearer it than the straight fit (measured 0.27-0.47 mm nearer;
    the ratio of the two errors ranges 1.3-3.4 over seeds, so the margin is stated in millimetres),
    with the handle's arc radius."""
    from sim.objects import make_object
    from sim.sensors import laser

    obj = make_object("mug")
    part = obj.part_names.index("handle")
    clean = laser(obj, 20000, sigma=1e-9, rng=1)
    truth = clean.points[clean.labels == part]
    for seed in range(3):
        cloud = laser(obj, 5000, rng=seed)
        pts = cloud.points[cloud.labels == part]
        straight = fit_superquadric_result(pts).superquadric
        auto = fit_superquadric_result(pts, deform="auto")
        assert auto.deform == "bend"
        bent_error = fit_error(truth, auto.superquadric)
        assert bent_error < 0.5e-3
        assert fit_error(truth, straight) > bent_error + 0.15e-3
        # the handle's arc: radius handle_span / 2 = 30 mm (the tube runs along its centre line)
        assert 1.0 / auto.superquadric.bend[0] == pytest.approx(0.030, rel=0.15)


def test_deformation_fit_reports_the_distances_it_measured():
    """``_fit_deformation`` hands back the distances its BIC measured to the chosen surface, which the
    fit reuses: they are the points' distances to it (to rounding). A tapered shape: its BIC runs
    (the taper's fit and the undeformed one are both well supported)."""
    from planner.perception.superquadric import surface_distance

    rng = np.random.default_rng(0)
    tapered = Superquadric([0.02, 0.03, 0.05], [0.5, 0.8], taper=[0.4, -0.3])
    pts = tapered.sample_surface(800, rng) + rng.normal(scale=1e-3, size=(800, 3))
    straight = fit_superquadric_result(pts).superquadric
    w = np.ones(len(pts))
    sq, mode, known = D._fit_deformation(pts, straight, w, "auto", 1e-3, True, np.random.default_rng(0))
    assert known is not None
    idx, d = known
    assert len(idx) > 100
    np.testing.assert_allclose(d, surface_distance(pts[idx], sq, resolution=None, iterations=3), atol=1e-12)


def test_single_rotation_matches_scipy():
    """The single-state LM's own small kernel: Rodrigues for one vector."""
    from planner.perception._sq_kernels import exp_rotation_one

    rng = np.random.default_rng(4)
    for w in [*rng.normal(size=(5, 3)), np.array([1e-10, 0.0, 0.0]), np.zeros(3)]:
        np.testing.assert_allclose(exp_rotation_one(*w), Rotation.from_rotvec(w).as_matrix(), atol=1e-15)


def test_bend_derivative_in_curvature_is_continuous_at_tiny_curvature():
    """d(unbent point)/dk has a cancelling difference at small k, replaced by its series below 1e-6:
    both sides of the switch agree with the k -> 0 limit (-z^2 / 2 across, u z along the axis)."""
    rng = np.random.default_rng(8)
    d = rng.normal(0.0, 0.5, (50, 3))
    g = rng.normal(size=(50, 3))
    rows = {}
    for k in (1e-7, 2e-6, 1e-5):
        q, parts = oracles._unbend(d, k, 0.3)
        rows[k] = oracles._bend_gradients(g, k, parts)[1][:, 0]
    u, z = (d @ oracles._bend_basis(0.3).T)[:, [0, 2]].T
    g_local = g @ oracles._bend_basis(0.3).T
    limit = g_local[:, 0] * (-0.5 * z**2) + g_local[:, 2] * u * z
    for k, dk in rows.items():
        np.testing.assert_allclose(dk, limit, atol=20 * k + 1e-9)


@pytest.mark.parametrize("mode", ["bend", "strong_bend", "taper"])
@pytest.mark.parametrize("first_order", [True, False])
@pytest.mark.parametrize("outliers", [True, False])
def test_compiled_deformed_lm_takes_the_numpy_steps(mode, first_order, outliers):
    """The deformation fits' LM runs compiled (``_deformed_kernels.deformed_lm``); from a perturbed start on
    noisy points of a deformed shape (some of them outliers) it ends where the numpy LM
    (``oracles.deformed_lm``) ends, with the same noise model and residuals, to rounding; a zero bend (the
    unbent limit) too."""
    rng = np.random.default_rng(5)
    st = _state(mode)
    mode = "bend" if mode == "strong_bend" else mode
    sq = Superquadric(st.scale, st.shape, st.rotation, st.centre, **{mode: st.deform})
    surface = sq.sample_surface(400, rng) + rng.normal(0, 0.01, (400, 3))
    p = np.vstack([surface, rng.uniform(-1.5, 1.5, (40, 3))])
    bias = rng.normal(0.0, 2e-3, len(p)) if not first_order else 0.0
    noise = M._Noise(sigma=0.03, w0=0.1, box_volume=27.0, enabled=outliers)
    unbent = np.array([0.0, 0.4])
    starts = [
        M._State(st.scale * 1.15, st.shape * 0.8, st.rotation, st.centre + 0.03, st.deform * 0.7),
        M._State(st.scale, st.shape, st.rotation, st.centre, unbent if mode == "bend" else st.deform),
    ]
    for start in starts:
        kw = dict(bias=bias, first_order=first_order)
        a, na, ra = oracles.deformed_lm(p, start, noise, mode, (1e-3, 5.0), 10, **kw)
        b, nb, rb = M._lm(p, start, noise, mode, (1e-3, 5.0), 10, **kw)
        assert not np.allclose(a.scale, start.scale)  # it moved
        for x, y in ((a.scale, b.scale), (a.shape, b.shape), (a.rotation, b.rotation), (a.centre, b.centre)):
            np.testing.assert_allclose(y, x, rtol=1e-7, atol=1e-9)
        np.testing.assert_allclose(b.deform, a.deform, rtol=1e-7, atol=1e-9)
        np.testing.assert_allclose([nb.sigma, nb.w0], [na.sigma, na.w0], rtol=1e-7, atol=1e-10)
        np.testing.assert_allclose(rb, ra, rtol=1e-6, atol=1e-9)
