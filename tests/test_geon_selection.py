"""Tests of one-vs-two superquadric model selection between neighbouring segments."""

from __future__ import annotations

import numpy as np
from shapes import box_surface_points

from planner.perception.fitting import fit_superquadric_result
from planner.perception.geon_selection import TOLERANCE, _Fits, merge_geons, union_excess

SIGMA = 0.001


def _box(rng, n, half, centre=(0.0, 0.0, 0.0)):
    """Area-uniform points on a box surface, with Gaussian noise SIGMA."""
    p = box_surface_points(rng, n, half, centre)
    return p + rng.normal(0.0, SIGMA, p.shape)


def _sphere(rng, n, r, centre):
    v = rng.normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    p = v * r + centre
    return p + rng.normal(0.0, SIGMA, p.shape)


def _halves_of_a_box(rng):
    p = _box(rng, 3000, [0.06, 0.03, 0.015])
    return p, (p[:, 0] > 0.01).astype(np.int64)


def _stick_and_ball(rng):
    """A thin box (a handle) and a ball at its end: two geons."""
    stick = _box(rng, 1500, [0.06, 0.01, 0.01])
    ball = _sphere(rng, 1500, 0.03, [0.085, 0.0, 0.0])
    stick = stick[np.linalg.norm(stick - [0.085, 0, 0], axis=1) > 0.03]
    ball = ball[~np.all(np.abs(ball) <= [0.06, 0.01, 0.01], axis=1)]
    return np.vstack([stick, ball]), np.r_[np.zeros(len(stick), np.int64), np.ones(len(ball), np.int64)]


def test_one_superquadric_explains_two_halves_of_a_box():
    for seed in range(3):
        pts, labels = _halves_of_a_box(np.random.default_rng(seed))
        excess, own = union_excess(pts, labels, SIGMA, np.random.default_rng(seed))
        assert excess <= TOLERANCE, (seed, excess)
        assert own < 3.0  # each half is itself a box: fitted near the noise (1.645 sigma is perfect)


def test_one_superquadric_does_not_explain_a_stick_and_a_ball():
    for seed in range(3):
        pts, labels = _stick_and_ball(np.random.default_rng(seed))
        excess, _ = union_excess(pts, labels, SIGMA, np.random.default_rng(seed))
        assert excess > 3 * TOLERANCE, (seed, excess)


def test_merge_geons_merges_box_pieces_and_keeps_the_ball():
    rng = np.random.default_rng(4)
    box = _box(rng, 3000, [0.06, 0.03, 0.015])
    ball = _sphere(rng, 1200, 0.025, [0.0, 0.0, 0.015 + 0.025])
    pts = np.vstack([box, ball])
    labels = np.r_[(box[:, 0] > 0).astype(np.int64), np.full(len(ball), 2)]
    mapping, merged = merge_geons(pts, labels, {(0, 1), (0, 2), (1, 2)}, SIGMA, np.random.default_rng(0))
    assert mapping[0] == mapping[1] != mapping[2]
    assert len(merged) == 1 and merged[0] <= TOLERANCE


def test_merge_geons_same_seed_same_result():
    pts, labels = _halves_of_a_box(np.random.default_rng(5))
    a = merge_geons(pts, labels, {(0, 1)}, SIGMA, np.random.default_rng(3))
    b = merge_geons(pts, labels, {(0, 1)}, SIGMA, np.random.default_rng(3))
    assert a == b


def test_refine_boundaries_moves_a_misassigned_rim_back_to_its_part():
    from scipy.spatial import cKDTree

    from planner.perception.geon_selection import refine_boundaries

    rng = np.random.default_rng(6)
    box = _box(rng, 600, [0.06, 0.03, 0.015])
    ball = _sphere(rng, 300, 0.02, [0.0, 0.0, 0.015 + 0.02])
    ball = ball[ball[:, 2] > 0.016]  # the ball sits on the box's top face
    reps = np.vstack([box, ball])
    true = np.r_[np.zeros(len(box), np.int64), np.ones(len(ball), np.int64)]
    labels = true.copy()
    rim = (true == 1) & (reps[:, 2] < 0.015 + 0.006)  # the ball's lowest 6 mm given to the box
    labels[rim] = 0
    _, nb = cKDTree(reps).query(reps, k=9)
    out, moved = refine_boundaries(reps, labels, nb, SIGMA, np.random.default_rng(0))
    wrong_before, wrong_after = np.sum(labels != true), np.sum(out != true)
    assert rim.sum() >= 20 and moved > 0
    assert wrong_after < 0.5 * wrong_before, (wrong_before, wrong_after)
    # the box's own top face stays with the box
    assert np.all(
        out[(true == 0) & (np.abs(reps[:, 2] - 0.015) < 0.003) & (np.hypot(*reps[:, :2].T) > 0.03)] == 0
    )


def test_refine_boundaries_leaves_one_segment_alone():
    from planner.perception.geon_selection import refine_boundaries

    pts, _ = _halves_of_a_box(np.random.default_rng(7))
    labels = np.zeros(len(pts), np.int64)
    out, moved = refine_boundaries(
        pts, labels, np.zeros((len(pts), 1), np.int64), SIGMA, np.random.default_rng(0)
    )
    assert moved == 0 and np.array_equal(out, labels)


def _noisy_halves_of_a_box(rng, noise):
    p = box_surface_points(rng, 3000, [0.04, 0.02, 0.015])
    p = p + rng.normal(0.0, noise, p.shape)
    return p, (p[:, 0] > 0.01).astype(np.int64)


def test_residual_noise_reads_the_noise_off_the_segments_fits():
    """1.4826 x the median distance to each segment's own fit is the sigma of the noise about it."""
    for noise in (0.001, 0.003):
        for seed in range(2):
            pts, labels = _noisy_halves_of_a_box(np.random.default_rng(seed), noise)
            got = _Fits(pts, labels, np.random.default_rng(seed)).residual_noise()
            assert abs(got / noise - 1.0) < 0.15, (noise, seed, got)


def test_noise_from_fits_still_keeps_a_stick_and_a_ball_apart():
    for seed in range(3):
        pts, labels = _stick_and_ball(np.random.default_rng(seed))
        pts = pts + np.random.default_rng(seed).normal(0.0, 0.002, pts.shape)  # 3 mm in all
        mapping, _ = merge_geons(
            pts, labels, {(0, 1)}, SIGMA, np.random.default_rng(seed), noise_from_fits=True
        )
        assert mapping[0] != mapping[1], seed


def test_fits_of_several_groups_at_once_are_those_of_one_at_a_time():
    """``_Fits.fit_many`` fits side by side, with the draws and results (to rounding) of
    :meth:`_Fits.fit` in turn (evaluation subsets drawn where ``error`` would draw them)."""
    from planner.perception.geon_selection import _Fits

    rng = np.random.default_rng(40)
    p, labels = _stick_and_ball(rng)
    labels = labels + 2 * (p[:, 2] > 0.005)  # four segments
    groups = [frozenset([s]) for s in range(4)] + [frozenset([0, 1])]
    one, many = _Fits(p, labels, np.random.default_rng(3)), _Fits(p, labels, np.random.default_rng(3))
    for g, s in zip(groups, [0, 1, 2, 3, None], strict=True):
        if s is not None:
            one.error(g, s)
        one.fit(g)
    many.fit_many(groups, evals=[0, 1, 2, 3, None])
    # batched (``_fit_many``) vs one at a time: the same fits, but numpy's parts run on arrays of other
    # shapes (a few ulp apart on another CPU), which the LMs carry on: semi-axes to 1e-9 m, rotations
    # to 1e-8 (as ``test_fitting._same_fit``; another group's fit is off by millimetres)
    for g in groups:
        np.testing.assert_allclose(many.sq[g].scale, one.sq[g].scale, rtol=0, atol=1e-9)
        np.testing.assert_allclose(many.sq[g].rotation, one.sq[g].rotation, rtol=0, atol=1e-8)
    assert one.gen.integers(1 << 30) == many.gen.integers(1 << 30)  # the same draws: exact


def test_ranking_fits_draw_nothing_of_their_own():
    """``_Fits.fit_many`` draws every group's subsample first; that gives the draws of one fit at a
    time only while a ranking fit of ``FIT_POINTS`` points draws nothing itself (its dense subsample,
    its twins' points and its final points are then all of them)."""
    from planner.perception.geon_selection import _FIT_OPTIONS, FIT_POINTS

    assert FIT_POINTS <= int(1.5 * _FIT_OPTIONS.subsample) and _FIT_OPTIONS.max_points == FIT_POINTS
    rng = np.random.default_rng(41)
    p = _box(rng, FIT_POINTS, [0.03, 0.02, 0.01])
    gen = np.random.default_rng(5)
    state = gen.bit_generator.state
    fit_superquadric_result(p, rng=gen, options=_FIT_OPTIONS)
    assert gen.bit_generator.state == state
