"""Tests of cross-section profiles: axes, steps, and re-cutting the junction of stacked segments."""

from __future__ import annotations

import numpy as np
import pytest

from planner.perception.junctions import waist_cuts
from planner.perception.profiles import StepSearch, best_step, main_axis, side_axis, taper_axis

SIGMA = 0.001
Z = np.array([0.0, 0.0, 1.0])


def stack(rng, n, radii, z, with_parts=False):
    """Closed stack of coaxial cylinders about z (radius ``radii[i]`` over ``z[i]..z[i+1]``, metres), with
    the annular risers between them and the end discs: area-uniform noisy points and exact normals (and,
    ``with_parts``, the cylinder every point belongs to: a riser to the wider cylinder, whose end it is)."""
    radii, z = np.asarray(radii, float), np.asarray(z, float)
    ring_r = np.r_[0.0, radii, 0.0]
    areas = np.r_[2 * np.pi * radii * np.diff(z), np.pi * np.abs(np.diff(ring_r**2))]
    k = rng.multinomial(n, areas / areas.sum())
    pts, nrm, parts = [], [], []
    for i, m in enumerate(k[: len(radii)]):
        th = rng.uniform(0, 2 * np.pi, m)
        pts.append(np.c_[radii[i] * np.cos(th), radii[i] * np.sin(th), rng.uniform(z[i], z[i + 1], m)])
        nrm.append(np.c_[np.cos(th), np.sin(th), np.zeros(m)])
        parts.append(np.full(m, i))
    for j, m in enumerate(k[len(radii) :]):
        a, b = sorted((ring_r[j], ring_r[j + 1]))
        rr, th = np.sqrt(rng.uniform(a * a, b * b, m)), rng.uniform(0, 2 * np.pi, m)
        pts.append(np.c_[rr * np.cos(th), rr * np.sin(th), np.full(m, z[j])])
        nrm.append(np.tile(Z, (m, 1)))
        parts.append(np.full(m, j - 1 if ring_r[j] > ring_r[j + 1] else j))
    p = np.vstack(pts) + rng.normal(0.0, SIGMA, (n, 3))
    return (p, np.vstack(nrm), np.concatenate(parts)) if with_parts else (p, np.vstack(nrm))


def cone_then_cylinder(rng, n):
    """A cone narrowing from 30 mm to 16 mm radius over z = 0..40 mm, then a 12 mm cylinder up to 70 mm:
    a step next to a slope (a neck above a sloping shoulder). Side surfaces only, exact normals."""
    length = np.hypot(0.014, 0.04)
    areas = np.array([np.pi * (0.030 + 0.016) * length, 2 * np.pi * 0.012 * 0.03])
    m1, m2 = rng.multinomial(n, areas / areas.sum())
    u = rng.uniform(0, 1, m1)
    s = (0.030 - np.sqrt(0.030**2 - u * (0.030**2 - 0.016**2))) / 0.014  # density along the slope ~ radius
    r, th, tilt = 0.030 - 0.014 * s, rng.uniform(0, 2 * np.pi, m1), np.arctan2(0.014, 0.04)
    cone = np.c_[r * np.cos(th), r * np.sin(th), 0.04 * s]
    cone_n = np.c_[np.cos(tilt) * np.cos(th), np.cos(tilt) * np.sin(th), np.full(m1, np.sin(tilt))]
    th = rng.uniform(0, 2 * np.pi, m2)
    cyl = np.c_[0.012 * np.cos(th), 0.012 * np.sin(th), rng.uniform(0.04, 0.07, m2)]
    cyl_n = np.c_[np.cos(th), np.sin(th), np.zeros(m2)]
    p = np.vstack([cone, cyl])
    return p + rng.normal(0.0, SIGMA, p.shape), np.vstack([cone_n, cyl_n])


def heights(cuts) -> np.ndarray:
    """z (metres) of the cut planes of a :class:`WaistCuts` about z."""
    return cuts.centre[2] + np.array(cuts.cuts) * cuts.axis[2]


def test_side_axis_of_a_cylinder_stack_and_none_for_a_ball():
    rng = np.random.default_rng(0)
    _, normals = stack(rng, 3000, [0.03, 0.012], [0.0, 0.1, 0.13])
    assert abs(side_axis(normals) @ Z) > 0.999
    ball = rng.normal(size=(2000, 3))
    assert side_axis(ball / np.linalg.norm(ball, axis=1, keepdims=True)) is None


def test_best_step_finds_a_cap_on_a_neck():
    rng = np.random.default_rng(1)
    p, n = stack(rng, 3000, [0.0125, 0.015], [0.0, 0.03, 0.05])
    step, plane = best_step(p, n, SIGMA)
    assert step > 1.0
    centre, axis, t_cut, rise = plane
    assert (centre + t_cut * axis)[2] == pytest.approx(0.03, abs=0.003)
    assert rise * axis[2] > 0  # wider after the cut, going up


@pytest.mark.parametrize("seed", range(3))
def test_a_step_next_to_a_slope_needs_the_mismatch_at_the_cut(seed):
    """The window lines of a sloping shoulder and a neck cross: their mismatches at the two windows have
    opposite signs, which the plain step test takes for a taper; the mismatch at the cut sees the step."""
    p, n = cone_then_cylinder(np.random.default_rng(seed), 3000)
    plain, _ = best_step(p, n, SIGMA, StepSearch(axis=Z, centre=np.zeros(3)))
    step, plane = best_step(p, n, SIGMA, StepSearch(axis=Z, centre=np.zeros(3), at_cut=True))
    assert plain < 1.0 < step
    assert plane[2] == pytest.approx(0.04, abs=0.002)


@pytest.mark.parametrize("split", [0.105, 0.112, 0.118])
def test_waist_cuts_find_a_neck_wherever_it_was_split(split):
    """Body (30 mm radius) | neck (12 mm, z 100..125 mm) | cap (15 mm): two segments meeting anywhere in
    the neck are re-cut at both ends of the neck."""
    rng = np.random.default_rng(2)
    p, n = stack(rng, 4000, [0.03, 0.012, 0.015], [0.0, 0.10, 0.125, 0.145])
    cuts = waist_cuts(p, n, p[:, 2] > split, SIGMA)
    assert cuts is not None
    assert heights(cuts) == pytest.approx([0.10, 0.125], abs=0.003)


def test_a_riser_goes_with_the_wider_side():
    """The shoulder's top (an annulus facing up at z = 100 mm) is the body's: the cut lies above it."""
    rng = np.random.default_rng(3)
    p, n = stack(rng, 4000, [0.03, 0.012, 0.015], [0.0, 0.10, 0.125, 0.145])
    low = heights(waist_cuts(p, n, p[:, 2] > 0.112, SIGMA))[0]
    riser = (np.hypot(p[:, 0], p[:, 1]) > 0.014) & (np.abs(p[:, 2] - 0.10) < 0.005)
    assert np.mean(p[riser, 2] < low) > 0.9


def test_no_waist_at_a_single_step():
    """A wide head at the end of a thin handle steps up only (its far end, rounded or flat, is no step
    back down): no waist, no cut, although the step itself is strong."""
    rng = np.random.default_rng(4)
    p, n = stack(rng, 4000, [0.012, 0.03, 0.028], [0.0, 0.2, 0.225, 0.245])
    assert best_step(p, n, SIGMA)[0] > 1.0
    assert waist_cuts(p, n, p[:, 2] > 0.19, SIGMA) is None


def test_side_by_side_segments_are_not_stacked():
    """A handle to one side of a body, over the same heights, is no stack: no cut."""
    rng = np.random.default_rng(5)
    p, n = stack(rng, 4000, [0.03, 0.012, 0.015], [0.0, 0.10, 0.125, 0.145])
    beside = p[:, 0] > 0.02  # one side of the body, all along it
    assert waist_cuts(p, n, beside, SIGMA) is None


def test_a_part_to_one_side_of_the_axis_is_not_stacked():
    """The same waist, but the second segment (the neck's upper half and the cap) only on one side of the
    axis, as a spout stands at one side of a rim: it does not wrap around the axis, so no cut."""
    rng = np.random.default_rng(7)
    p, n = stack(rng, 4000, [0.03, 0.012, 0.015], [0.0, 0.10, 0.125, 0.145])
    upper = p[:, 2] > 0.118
    keep = ~upper | (p[:, 0] > 0.0)
    p, n, upper = p[keep], n[keep], upper[keep]
    assert waist_cuts(p, n, upper, SIGMA) is None


def _cone(rng, n, radius, height):
    """Side of a cone about z (apex up) and its base disc: area-uniform noisy points and exact normals."""
    slant = np.hypot(radius, height)
    n_side = int(n * slant / (slant + radius))
    s = np.sqrt(rng.uniform(0, 1, n_side))  # distance from the apex, as a fraction: area-uniform
    th = rng.uniform(0, 2 * np.pi, n_side)
    side = np.c_[s * radius * np.cos(th), s * radius * np.sin(th), height * (1 - s)]
    side_n = np.c_[height * np.cos(th), height * np.sin(th), np.full(n_side, radius)] / slant
    rr, th = radius * np.sqrt(rng.uniform(0, 1, n - n_side)), rng.uniform(0, 2 * np.pi, n - n_side)
    base = np.c_[rr * np.cos(th), rr * np.sin(th), np.zeros(n - n_side)]
    pts, nrm = np.vstack([side, base]), np.vstack([side_n, np.tile(-Z, (n - n_side, 1))])
    return pts + rng.normal(0, SIGMA, pts.shape), nrm * rng.choice([-1.0, 1.0], (n, 1))  # unoriented


def test_taper_axis_of_a_squat_cone_is_its_axis_where_side_axis_and_pca_fail():
    rng = np.random.default_rng(0)
    pts, nrm = _cone(rng, 4000, 0.04, 0.06)  # squat: its longest principal direction is across
    centred = pts - pts.mean(axis=0)
    assert side_axis(nrm) is None  # the side normals tilt towards the apex
    assert abs(np.linalg.eigh(np.cov(centred.T))[1][:, -1] @ Z) < 0.5
    assert abs(taper_axis(centred, nrm) @ Z) > 0.99
    assert abs(main_axis(centred, nrm) @ Z) > 0.99


def test_taper_axis_is_none_for_a_ball():
    rng = np.random.default_rng(2)
    ball = rng.normal(size=(2000, 3))
    ball /= np.linalg.norm(ball, axis=1, keepdims=True)
    assert taper_axis(ball - ball.mean(axis=0), ball) is None
