"""Cuts at the junction of two stacked segments: a waist (a neck) between a body and a cap.

:func:`waist_cuts` serves two neighbouring segments that are *stacked* (they occupy disjoint stretches
of their union's axis, as a body and a neck do; a handle beside a body does not) and coaxial. The
convexity cue cuts such an object somewhere at the concave junction, often halfway down a thin neck
(a bottle splits into body + lower neck and upper neck + cap), and a short neck and its cap (a step
of a couple of millimetres) are rarely told apart by it. The profile of the junction region (the
shorter segment and as long a stretch of the other) is searched for a *waist*: a step down into a
thinner stretch and a step back out of it. A step next to a slope (a neck above a sloping shoulder,
where the two window lines cross) is scored by the mismatch of the lines at the cut itself. The
windows either side of a candidate cut are a quarter of that region rather than of the whole
object, so that they do not straddle the next junction. The waist becomes a segment of its own.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from planner.perception.profiles import StepSearch, _best_steps, best_step, side_axis

__all__ = ["waist_cuts", "WaistCuts"]

#: Two segments are stacked when at most this share of either lies within the other's stretch of the axis.
_STACK_OVERLAP = 0.15
#: ... and coaxial when each wraps around their union's axis: the mean of the unit vectors from the axis
#: to its points is at most this long (0 all around, 1 to one side).
_WRAP = 0.5
#: Side-surface ratio (see side_axis) of the union of two segments whose junction is re-cut: looser
#: than for a segment's own axis (a neck's few side normals beside a shoulder's sloping ones).
_JUNCTION_SIDE = 0.3
#: Quantile that bounds a segment's stretch of the axis (and 1 - it the other end).
_STRETCH_QUANTILE = 0.02
#: A junction on a step this strong relative to the strongest step near it is not moved.
_JUNCTION_HOLD = 0.5
#: Step score enough for a waist's second cut if it is a plain step (see ``best_step``'s ``at_cut``):
#: the step down into a waist and the step up out of it are evidence together, so the second needs
#: less on its own.
_WAIST_STEP = 0.7
#: Shortest waist, in noise sigmas.
_MIN_WAIST = 4.0
#: Largest |cos| between a side point's normal and the axis in a junction's profile: looser than for
#: a segment's steps (the normals of a thin neck, estimated from few neighbours, tilt).
_JUNCTION_SIDE_COS = 0.8
#: Smallest step at a junction, in noise sigmas (a median over a bin of many points is far less noisy
#: than one point; the scatter test still guards against noise).
_JUNCTION_MIN_JUMP = 0.5


@dataclass(frozen=True)
class WaistCuts:
    """The two cut planes across a waist, on the shared axis of two stacked segments (see :func:`waist_cuts`).

    Attributes:
        centre: (3,) origin of the offsets, metres.
        axis: (3,) unit axis, pointing from the first segment to the second.
        cuts: offsets of the two cut planes along the axis, ascending, metres.
        scores: step score of each cut, in the order of ``cuts``.
    """

    centre: np.ndarray
    axis: np.ndarray
    cuts: tuple[float, float]
    scores: tuple[float, float]


def _stacked(x: np.ndarray, normals: np.ndarray, upper: np.ndarray):
    """Two segments (``upper``: the second's points) stacked on one side-surface axis, each wrapping
    around it: (their mean c, the axis oriented from the first to the second, every point's offset t
    along it, the first's and the second's stretch (low, high) of t), else None (see
    :func:`waist_cuts`)."""
    if min(upper.sum(), len(upper) - upper.sum()) < 20:
        return None
    c = x.mean(axis=0)
    axis = side_axis(normals, _JUNCTION_SIDE, every_start=True)
    if axis is None:
        return None  # not a surface of revolution or an extrusion: no profile to read
    t = (x - c) @ axis
    if np.median(t[upper]) < np.median(t[~upper]):
        axis, t = -axis, -t
    q = _STRETCH_QUANTILE
    lo_a, hi_a = np.quantile(t[~upper], [q, 1.0 - q])
    lo_b, hi_b = np.quantile(t[upper], [q, 1.0 - q])
    if max(np.mean(t[~upper] > lo_b), np.mean(t[upper] < hi_a)) > _STACK_OVERLAP:
        return None  # side by side (a handle along a body), not one after the other
    across = (x - c) - t[:, None] * axis
    across /= np.maximum(np.linalg.norm(across, axis=1, keepdims=True), 1e-12)
    for part in (~upper, upper):  # each wraps around the axis (a handle or a spout to one side does not)
        if np.linalg.norm(across[part].mean(axis=0)) > _WRAP:
            return None
    return c, axis, t, (lo_a, hi_a), (lo_b, hi_b)


def _junction_region(stacked: tuple, x: np.ndarray, normals: np.ndarray, context):
    """The junction region of two stacked segments (:func:`waist_cuts`): the points (with ``context``'s
    that fall in it appended), their normals and offsets t along the axis, which of them lie in the
    region, and the junction's offset."""
    c, axis, t, (lo_a, hi_a), (lo_b, hi_b) = stacked
    junction = 0.5 * (hi_a + lo_b)
    reach = min(hi_a - lo_a, hi_b - lo_b)
    if hi_a - lo_a <= hi_b - lo_b:
        lo_r, hi_r = lo_a - 0.5 * reach, junction + reach
    else:
        lo_r, hi_r = junction - reach, hi_b + 0.5 * reach
    if context is not None and len(context[0]):
        t_ctx = (context[0] - c) @ axis
        near = (t_ctx >= lo_r) & (t_ctx <= hi_r)
        x, normals, t = (
            np.vstack([x, context[0][near]]),
            np.vstack([normals, context[1][near]]),
            np.r_[t, t_ctx[near]],
        )
    return x, normals, t, (t >= lo_r) & (t <= hi_r), junction


def waist_cuts(
    x: np.ndarray,
    normals: np.ndarray,
    upper: np.ndarray,
    sigma: float,
    context: tuple[np.ndarray, np.ndarray] | None = None,
) -> WaistCuts | None:
    """Both ends of a waist (a neck) near the junction of two stacked segments, if their profile has one.

    The segments' union must be a side surface about one axis (see :func:`side_axis`), the two must
    occupy disjoint stretches of it (a handle along a body does not) and each must wrap around it (a
    spout at one side of a rim does not). The junction region is the shorter segment whole, as long a
    stretch of the other next to the junction, and half as long beyond the shorter one's far end
    (where only ``context`` has points). Its first cut is the junction itself if that is
    on a step (scored by the mismatch at the cut: a step next to a sloping shoulder), else the
    strongest step in the region; the second is the strongest step on the side the profile narrows
    to, and it must step back out (a waist is thinner than both neighbours, so the far end of a
    part, a hammer's head or a rounded end, is never cut off) at least ``_MIN_WAIST`` sigmas away.

    Args:
        x: (M, 3) points of both segments, metres.
        normals: (M, 3) their unit normals (unoriented).
        upper: (M,) bool, the points of the second segment.
        sigma: noise, metres.
        context: points (K, 3) and normals (K, 3) of neighbouring segments, read in the profile of the
            junction region (not in the tests of stacking): a waist that reaches the next junction (a
            ring of shoulder and lower neck between body and cap) shows its far step there.

    Returns:
        The cuts (the axis oriented from the first segment to the second), or None.
    """
    stacked = _stacked(x, normals, upper)
    if stacked is None:
        return None
    c, axis = stacked[0], stacked[1]
    x, normals, t, region, junction = _junction_region(stacked, x, normals, context)
    search = StepSearch(
        axis=axis,
        centre=c,
        min_jump=_JUNCTION_MIN_JUMP,
        at_cut=True,
        place=True,
        side_cos=_JUNCTION_SIDE_COS,
        anchor=junction,
    )
    first = _first_cut(x[region], normals[region], sigma, search)
    if first is None:
        return None
    step_1, (_, _, at_1, rise_1) = first
    piece = region & ((t >= at_1) if rise_1 < 0 else (t < at_1))  # the side the profile narrows to
    second = _second_cut(x[piece], normals[piece], sigma, search)
    if second is None:
        return None
    step_2, (_, _, at_2, rise_2) = second
    if np.sign(rise_2) != -np.sign(rise_1) or abs(at_2 - at_1) < _MIN_WAIST * sigma:
        return None
    (lo, s_lo), (hi, s_hi) = sorted([(at_1, round(step_1, 2)), (at_2, round(step_2, 2))])
    return WaistCuts(c, axis, (lo, hi), (s_lo, s_hi))


def _first_cut(x: np.ndarray, normals: np.ndarray, sigma: float, search: StepSearch):
    """A waist's first cut in the junction region's points (:func:`waist_cuts`): the junction
    (``search.anchor``) if it is on a step, else the strongest step; (score, plane) or None."""
    (held, plane_held), (step, plane) = _best_steps(x, normals, sigma, (search.anchor, None), search)
    if held > 1.0 and held >= _JUNCTION_HOLD * step:
        return held, plane_held
    return (step, plane) if step > 1.0 else None


def _second_cut(x: np.ndarray, normals: np.ndarray, sigma: float, search: StepSearch):
    """A waist's second cut, the strongest step on the side its profile narrows to (points x (M, 3));
    (score, plane) or None."""
    step, plane = best_step(x, normals, sigma, search)
    if step <= 1.0:  # weaker: only a step that both window lines see (not a taper's end) will do
        step, plane = best_step(x, normals, sigma, replace(search, at_cut=False))
        if step <= _WAIST_STEP:
            return None
    return step, plane
