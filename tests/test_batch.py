"""Batched superquadric kernels: the compiled LM, foot points and EM take the steps of their numpy
statements in ``tests/oracles.py``."""

from __future__ import annotations

import numpy as np
import oracles
import pytest
from scipy.spatial.transform import Rotation

from planner.perception import _batch as B
from planner.perception._lm import _Euclidean, _feet, _lm
from planner.perception.outliers import _OutlierModel


def _random_batch(rng, h=4):
    return B._Batch(
        scale=rng.uniform(0.3, 1.2, (h, 3)),
        shape=rng.uniform(0.2, 1.8, (h, 2)),
        rotation=Rotation.random(h, random_state=rng).as_matrix(),
        centre=rng.normal(0, 0.1, (h, 3)),
        sigma=np.full(h, 0.05),
        w0=np.full(h, 0.1),
    )


@pytest.mark.parametrize("shape", [(0.35, 1.85), (1.9, 0.3), (0.1, 0.1), (0.5, 1.4)])
def test_euclidean_residual_never_undershoots_the_true_distance(shape):
    """Points all around sharp-edged shapes, the (compiled) Euclidean residual of the final fits: the
    distance to the tangent plane at a foot point that has not converged can be centimetres short (an
    outlier passing for an inlier); the distance to the foot point, a surface point, cannot. The side
    is that of F (+ outside)."""
    from planner.perception.superquadric import Superquadric, surface_distance

    rng = np.random.default_rng(6)
    rot = Rotation.random(random_state=1).as_matrix()
    sq = Superquadric([0.04, 0.05, 0.03], shape, rot, [0.01, 0.0, -0.02])
    b = B._Batch(sq.scale[None], sq.shape[None], rot[None], sq.translation[None], np.ones(1), np.ones(1))
    p = rng.uniform(-0.08, 0.08, (2000, 3))
    r = _feet(p, b)[0]
    d = surface_distance(p, sq, resolution=256)
    assert np.all(np.abs(r[0]) >= np.abs(d) - 5e-5)  # 0.05 mm: the reference's own error
    np.testing.assert_array_equal(r[0] > 0, sq.inside_outside(p) > 1.0)


@pytest.mark.parametrize("which", ["radial", "euclidean", "euclidean_bias"])
@pytest.mark.parametrize("side_by_side", [False, True])
def test_compiled_lm_is_the_numpy_lm(which, side_by_side):
    """The compiled LM (``_lm_kernels.lm``) takes the numpy LM's steps (``oracles.batch_lm``): the same
    iterates, noise model, weights and NLLs to rounding (summed in another order, which eight steps
    from random starts amplify to ~1e-9), on either residual, one cloud or several side by side
    (per-row points, owners that stop at different iterations)."""
    rng = np.random.default_rng(11)
    h = 6
    b = _random_batch(rng, h=h)
    b.sigma, b.w0 = np.full(h, np.nan), np.full(h, np.nan)
    if side_by_side:
        p = rng.normal(0, 0.8, (h, 90, 3))
        owner = np.repeat(np.arange(3), 2)
        model = _OutlierModel(
            box_volume=np.full(h, 8.0), surface_area=np.linspace(3.0, 5.0, h), sigma_min=2e-3, enabled=True
        )
        bounds = (1e-3, np.full((h, 1), 10.0))
    else:
        p = rng.normal(0, 0.8, (90, 3))
        owner = None
        model = _OutlierModel(box_volume=8.0, surface_area=4.0, sigma_min=2e-3, enabled=True)
        bounds = (1e-3, 10.0)
    bias = {"radial": None, "euclidean": 0.0, "euclidean_bias": rng.normal(0, 0.01, (h, p.shape[-2]))}[which]
    kw = dict(iterations=8, scale_bounds=bounds, tol=1e-6, owner=owner)
    b0, nll0, w0, r0 = oracles.batch_lm(p, b, model, bias=bias, **kw)
    b1, nll1, w1, r1 = _lm(p, b, model, euclidean=None if bias is None else _Euclidean(bias), **kw)
    for x, y in zip(B._fields(b0), B._fields(b1), strict=True):
        np.testing.assert_allclose(y, x, rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(nll1, nll0, rtol=1e-6)
    np.testing.assert_allclose(w1, w0, rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(r1, r0, rtol=1e-6, atol=1e-8)
    assert not np.allclose(b1.scale, b.scale)  # the LM moved


@pytest.mark.parametrize("side_by_side", [False, True])
def test_compiled_euclidean_lm_from_foot_records(side_by_side):
    """The compiled Euclidean LM started from the foot records of ``_lm._feet`` (its first system
    built from them, not from new foot points), with its noise model known (no start residuals), takes
    the steps it takes without them, and the numpy LM's, to rounding."""
    rng = np.random.default_rng(17)
    h = 4
    b = _random_batch(rng, h=h)
    b.sigma, b.w0 = np.full(h, 0.05), np.full(h, 0.1)
    p = rng.normal(0, 0.8, (h, 120, 3)) if side_by_side else rng.normal(0, 0.8, (120, 3))
    owner = np.repeat(np.arange(2), 2) if side_by_side else None
    model = _OutlierModel(box_volume=8.0, surface_area=4.0, sigma_min=2e-3, enabled=True)
    bias = rng.normal(0, 0.01, (h, 120))
    kw = dict(iterations=6, scale_bounds=(1e-3, 10.0), tol=1e-6, owner=owner)
    records = _feet(p, b, records=True)[2]
    assert records.shape == (h, 120, 13)
    plain = _lm(p, b, model, euclidean=_Euclidean(bias), **kw)
    started = _lm(p, b, model, euclidean=_Euclidean(bias, records), **kw)
    # The records come from another compiled kernel (``euclidean_feet``) than the LM's own foot
    # points: the same formula, but possibly a few ulp apart on another CPU (vectorised exp/log), and
    # six LM steps from random starts (accept/reject and the noise model's EM follow the costs) carry
    # 2 ulp in the records to ~7e-9 here (measured); a wrong record field moves them by 1e-3 and more.
    for x, y in zip(B._fields(plain[0]), B._fields(started[0]), strict=True):
        np.testing.assert_allclose(y, x, rtol=1e-7, atol=1e-8)
    for x, y in zip(plain[1:], started[1:], strict=True):
        np.testing.assert_allclose(y, x, rtol=1e-7, atol=1e-8)
    reference = oracles.batch_lm(p, b, model, bias=bias, **kw)
    for x, y in zip(B._fields(reference[0]), B._fields(started[0]), strict=True):
        np.testing.assert_allclose(y, x, rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(started[3], reference[3], rtol=1e-6, atol=1e-8)
    assert not np.allclose(started[0].scale, b.scale)


@pytest.mark.parametrize("enabled", [True, False])
def test_compiled_mixture_em_is_the_numpy_em(enabled):
    """``_OutlierModel.em`` and ``.score`` run compiled (``outliers.mixture_em``): the numpy rounds'
    (``oracles.outlier_em``, ``outlier_score``) noise model and NLL, to rounding, with per-row areas
    and volumes."""
    rng = np.random.default_rng(12)
    r = np.vstack([rng.normal(0, 0.02, 300), np.r_[rng.normal(0, 0.01, 240), rng.uniform(-1, 1, 60)]])
    model = _OutlierModel(
        box_volume=np.array([8.0, 5.0]), surface_area=np.array([4.0, 3.0]), sigma_min=2e-3, enabled=enabled
    )
    start = (np.array([0.05, 0.05]), np.array([0.1, 0.1]))
    compiled = (*model.em(r, *start, 4), model.score(r))
    numpy = (*oracles.outlier_em(model, r, *start, 4), oracles.outlier_score(model, r))
    for x, y in zip(numpy, compiled, strict=True):
        np.testing.assert_allclose(y, x, rtol=1e-10, atol=1e-14)
    if enabled:
        assert compiled[1][1] > compiled[1][0]  # the second row's uniform tail is seen as outliers
