"""Cross-section profiles along a segment's main axis and their steps.

A part stacked on another along a common axis (a bottle's neck on its shoulder, a cap on the neck, a
spray head on its neck, a hammer's head at the end of its handle) shows in the cross-section profile
along that axis: the distance of the side surface from the axis (or either half-width across it)
changes abruptly where one part ends and the next begins, while within a part it is constant or
tapers steadily. :func:`best_step` finds the strongest such change in a set of points.

The cuts at the junction of two stacked segments (a neck) are :mod:`planner.perception.junctions`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "best_step",
    "StepSearch",
    "main_axis",
    "side_axis",
    "taper_axis",
    "STEP_PROPOSE",
]

#: Shortest side of a step cut, as a fraction of the segment's length.
_STEP_MIN_SIDE = 0.1
#: Normals this much more spread across than along a direction make it a segment's axis (see main_axis).
_SIDE_SURFACE = 0.2
#: Length of the profile window fitted either side of a candidate cut, as a fraction of the segment.
_STEP_WINDOW = 0.25
#: A step must exceed this fraction of the cross-section (and ``min_jump`` sigmas) ...
_STEP_MIN_RELATIVE = 0.05
#: ... and this many times the scatter of the profile about its two side lines.
_STEP_Z = 3.0
#: A weaker step (down to this) is a candidate cut that another test must confirm.
STEP_PROPOSE = 0.4
#: Bins either side of a given position searched for a step there (``best_step``'s ``only``).
_NEAR_BINS = 3


def main_axis(centred: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """(3,) unit axis of a segment: the direction most perpendicular to its normals when the segment is
    mostly a side surface (a surface of revolution or an extrusion, however short), else the axis its
    outward normals keep a constant angle to (a tapered side: a cone, a pyramid; see
    :func:`taper_axis`), else its longest principal direction.

    Args:
        centred: (M, 3) points minus their mean, metres.
        normals: (M, 3) unit normals (unoriented).
    """
    axis = side_axis(normals)
    if axis is None:
        axis = taper_axis(centred, normals)
    return np.linalg.eigh(np.cov(centred.T))[1][:, -1] if axis is None else axis


def taper_axis(centred: np.ndarray, normals: np.ndarray, ratio: float = _SIDE_SURFACE) -> np.ndarray | None:
    """(3,) unit axis that the outward normals of a tapered side surface keep a constant angle to, or None.

    The side of a cone or a pyramid is no side surface for :func:`side_axis` (its normals tilt towards
    the apex), and its principal directions need not follow its axis (a squat cone is widest across),
    so a profile read along them sees steps in a steady taper. Oriented outward (away from the
    centroid), the side normals all make the same angle with the axis: their spread along it, about
    their mean, is nil. The search starts from each principal direction of the oriented normals;
    normals within 45 degrees of the axis (end faces) are left out; the axis is accepted when the
    spread along it is under ``ratio`` times the smaller spread across it.

    Args:
        centred: (M, 3) points minus their mean, metres.
        normals: (M, 3) unit normals (unoriented).
        ratio: largest spread ratio, as in :func:`side_axis`.
    """
    outward = np.where(np.sum(centred * normals, axis=1) < 0.0, -1.0, 1.0)[:, None] * normals
    return _least_spread_axis(outward, np.linalg.eigh(np.cov(outward.T))[1].T, ratio, lambda x: np.cov(x.T))


def side_axis(
    normals: np.ndarray, ratio: float = _SIDE_SURFACE, every_start: bool = False
) -> np.ndarray | None:
    """(3,) unit axis that the normals (M, 3) are perpendicular to, if the surface is mostly a side
    surface around one (the normals' spread along it under ``ratio`` times their spread across it,
    end faces left out), else None.

    The search starts from the direction the normals spread least along; with ``every_start``, from
    each principal direction of the normals, keeping the best (a short side surface under a large end
    face, such as a neck under a shoulder's top, spreads its normals least across the axis).
    """
    starts = np.linalg.eigh(normals.T @ normals)[1].T
    return _least_spread_axis(normals, starts if every_start else starts[:1], ratio, lambda x: x.T @ x)


def _least_spread_axis(dirs: np.ndarray, starts, ratio: float, moments) -> np.ndarray | None:
    """From each start axis (3,), twice: the direction that ``dirs`` (M, 3) more than 45 degrees from
    the axis spread least along (the smallest eigenvector of ``moments(those)`` (3, 3)); the result
    whose spread along it is least against the smaller one across, if under ``ratio``, else None."""
    best, best_ratio = None, ratio
    for axis in starts:
        for _ in range(2):  # end faces (normals along the axis) would tilt it: fit to the side only
            side = dirs[np.abs(dirs @ axis) < np.sqrt(0.5)]
            if len(side) < 10:
                break
            evals, evecs = np.linalg.eigh(moments(side))
            axis = evecs[:, 0]
        else:
            if evals[0] < best_ratio * evals[1]:
                best, best_ratio = axis, evals[0] / evals[1]
    return best


@dataclass(frozen=True, eq=False)
class StepSearch:
    """How :func:`best_step` reads a segment's profile; the defaults: the segment alone, about its
    own main axis.

    Attributes:
        axis: (3,) unit axis to use instead of the segment's own main axis.
        centre: (3,) origin of t instead of the points' mean, metres.
        min_jump: smallest step, in sigmas.
        at_cut: measure the step as the mismatch of the two lines at the cut itself, with no test
            of the window mismatches' signs: a step next to a slope (a neck above a sloping
            shoulder), where the two lines cross within a window. A steady taper still matches at
            the cut.
        place: move the cut to the threshold that best separates the points of the two sides (see
            ``_place_cut``) instead of the bin edge.
        side_cos: largest |cos| between a side point's normal and the axis.
        anchor: an offset along the axis (metres) that falls on a bin edge.
    """

    axis: np.ndarray | None = None
    centre: np.ndarray | None = None
    min_jump: float = 1.0
    at_cut: bool = False
    place: bool = False
    side_cos: float = float(np.sqrt(0.5))
    anchor: float | None = None


def best_step(
    x: np.ndarray,
    normals: np.ndarray,
    sigma: float,
    search: StepSearch | None = None,
    *,
    only: float | None = None,
) -> tuple[float, tuple | None]:
    """The strongest cross-section step along a segment's main axis: at each candidate cut, the side
    surface's profiles (distance from the axis, the two half-widths) on either side are fitted by
    lines and extrapolated across the cut; the step is the smaller mismatch, so a steady taper is no
    step (sides at least ``_STEP_MIN_SIDE`` long, steps at least ``_STEP_MIN_RELATIVE`` of the
    cross-section and ``min_jump`` sigmas).

    Args:
        x: (M, 3) points of the segment, metres.
        normals: (M, 3) their unit normals (unoriented).
        sigma: noise, metres.
        search: how to read the profile (:class:`StepSearch`; None: its defaults).
        only: score only cuts within ``_NEAR_BINS`` bins of this offset along the axis (metres).

    Returns:
        (step over ``_STEP_Z`` times the profiles' scatter about the side lines, so > 1 is a cut;
        the cut plane as (point, unit axis, offset along the axis, rise: the profile after the cut
        minus before it, metres)) — or (0, None) if there is none.
    """
    return _best_steps(x, normals, sigma, (only,), StepSearch() if search is None else search)[0]


@dataclass(frozen=True, eq=False)
class _Bins:
    """A segment's side points binned along an axis: offsets t of the side points, their offsets
    across (the distance from the axis and the two half-widths), the bins (edges at ``lo + k width``)
    and the candidate cuts (between bins c-1 and c) with each one's windows [lo_b, hi_b)."""

    t: np.ndarray
    profiles: tuple
    b: np.ndarray
    count: np.ndarray
    centres: np.ndarray
    width: float
    cuts: np.ndarray
    t_cut: np.ndarray
    lo_b: np.ndarray
    hi_b: np.ndarray


def _bins(x, normals, sigma, c, axis, search: StepSearch) -> tuple[_Bins | None, np.ndarray, np.ndarray]:
    """The :class:`_Bins` of a segment (None when too few side points or bins), with every point's
    offset t along the axis and which points are side points."""
    t_all = (x - c) @ axis
    side = np.abs(normals @ axis) < search.side_cos
    if side.sum() < 30:
        return None, t_all, side
    t = t_all[side]
    across = (x[side] - c) - t[:, None] * axis
    uv = across @ np.linalg.eigh(across.T @ across)[1][:, 1:]  # the two directions across the axis
    lo, hi = float(t_all.min()), float(t_all.max())
    width = max(sigma, (hi - lo) / 60.0)
    if search.anchor is not None:  # a bin edge on the anchor: the same bins whichever way the axis points
        lo = search.anchor - np.ceil((search.anchor - lo) / width) * width
    n_bins = max(1, int(np.ceil((hi - lo) / width)))
    side_bins = max(3, int(np.ceil(_STEP_MIN_SIDE * n_bins)))
    win_bins = max(side_bins, int(np.ceil(_STEP_WINDOW * n_bins)))
    if n_bins < 2 * side_bins:
        return None, t_all, side
    b = np.minimum(((t - lo) / width).astype(np.int64), n_bins - 1)
    cuts = np.arange(side_bins, n_bins - side_bins + 1)  # cut c lies between bins c-1 and c
    out = _Bins(
        t=t,
        profiles=(np.linalg.norm(across, axis=1), np.abs(uv[:, 0]), np.abs(uv[:, 1])),
        b=b,
        count=np.bincount(b, minlength=n_bins),
        centres=lo + (np.arange(n_bins) + 0.5) * width,
        width=width,
        cuts=cuts,
        t_cut=lo + cuts * width,
        lo_b=np.maximum(0, cuts - win_bins),
        hi_b=np.minimum(n_bins, cuts + win_bins),
    )
    return out, t_all, side


def _profile_steps(bins: _Bins, values: np.ndarray, sigma: float, search: StepSearch):
    """The step score of every candidate cut (0 where invalid) in one profile, and the side lines
    (slope, intercept) of both windows at every cut; None when no cut is valid."""
    prof = _bin_medians(values, bins.b, bins.count)
    centres, t_cut, lo_b, hi_b = bins.centres, bins.t_cut, bins.lo_b, bins.hi_b
    (sl, il, el, okl) = _window_lines(centres, prof, bins.count, lo_b, bins.cuts)
    (sr, ir, er, okr) = _window_lines(centres, prof, bins.count, bins.cuts, hi_b)
    t_l, t_r = 0.5 * (centres[lo_b] + t_cut), 0.5 * (t_cut + centres[hi_b - 1])
    jump_lr = (sr * t_r + ir) - (sl * t_r + il)  # right line vs left line, at the right window
    jump_rl = (sr * t_l + ir) - (sl * t_l + il)  # ... and at the left window
    if search.at_cut:
        jump = np.abs((sr * t_cut + ir) - (sl * t_cut + il))
        same_sign = True
    else:
        jump = np.minimum(np.abs(jump_lr), np.abs(jump_rl))
        same_sign = np.sign(jump_lr) == np.sign(jump_rl)
    size = np.maximum(sl * t_cut + il, sr * t_cut + ir)
    valid = okl & okr & same_sign & (jump >= np.maximum(search.min_jump * sigma, _STEP_MIN_RELATIVE * size))
    if not valid.any():
        return None
    return np.where(valid, jump / (_STEP_Z * np.hypot(el, er) + 1e-12), 0.0), (sl, il, sr, ir)


def _best_steps(
    x: np.ndarray, normals: np.ndarray, sigma: float, targets: tuple, search: StepSearch
) -> list[tuple[float, tuple | None]]:
    """:func:`best_step` for several ``only`` targets at once (None: anywhere), one result each."""
    none = [(0.0, None)] * len(targets)
    if len(x) < 40:
        return none
    c = x.mean(axis=0) if search.centre is None else search.centre
    axis = main_axis(x - x.mean(axis=0), normals) if search.axis is None else search.axis
    bins, t_all, side = _bins(x, normals, sigma, c, axis, search)
    if bins is None:
        return none
    t_cut, width = bins.t_cut, bins.width
    allowed = [
        np.ones(len(bins.cuts), bool) if only is None else np.abs(t_cut - only) <= _NEAR_BINS * width
        for only in targets
    ]
    found = [[0.0, None, 0.0, None] for _ in targets]  # score, cut, rise, lines
    for values in bins.profiles:
        scored = _profile_steps(bins, values, sigma, search)
        if scored is None:
            continue
        step, (sl, il, sr, ir) = scored
        for mask, best in zip(allowed, found, strict=True):
            if not mask.any():
                continue
            j = int(np.argmax(np.where(mask, step, -1.0)))
            if step[j] > best[0]:
                rise = (sr[j] - sl[j]) * t_cut[j] + ir[j] - il[j]
                best[:] = (
                    float(step[j]),
                    float(t_cut[j]),
                    float(rise),
                    (values, (sl[j], il[j]), (sr[j], ir[j])),
                )
    out = []
    for score, cut, rise, lines in found:
        if cut is None:
            out.append((0.0, None))
            continue
        if search.place:  # within a few bins: a window's line may straddle the next step
            cut = _place_cut(bins.t, lines, t_all[~side], cut, rise, _NEAR_BINS * width)
        out.append((score, (c, axis, cut, rise)))
    return out


def _place_cut(
    t_side: np.ndarray, lines: tuple, t_riser: np.ndarray, t_cut: float, rise: float, reach: float
) -> float:
    """The cut within ``reach`` of ``t_cut`` that best separates the points of the two side lines.

    A side point belongs to the side whose line passes nearer its profile value; a riser point (normal
    along the axis: the face where the profile steps) belongs to the wider side, whose end face it
    is. The cut is the threshold in t with fewest points on the wrong side (the bins of the step
    search put it anywhere within the riser's stretch, a shoulder's top then going with the neck).

    Args:
        t_side: (S,) offsets of the side points along the axis, metres.
        lines: (values (S,) of the side points' profile, (slope, intercept) before, ... after the cut).
        t_riser: (Q,) offsets of the other points, metres.
        t_cut: the step's cut, metres.
        rise: profile after the cut minus before it, metres.
        reach: how far the cut may move, metres.
    """
    values, (sl, il), (sr, ir) = lines
    near = np.abs(t_side - t_cut) <= reach
    ts, v = t_side[near], values[near]
    after = np.abs(v - (sr * ts + ir)) < np.abs(v - (sl * ts + il))
    tr = t_riser[np.abs(t_riser - t_cut) <= reach]
    t = np.concatenate([ts, tr])
    is_after = np.concatenate([after, np.full(len(tr), rise > 0)])  # a riser goes with the wider side
    if len(t) == 0:
        return t_cut
    order = np.argsort(t, kind="stable")
    t, is_after = t[order], is_after[order]
    # wrong if a cut at gap i (before point i) leaves an "after" point before it or a "before" one after it
    wrong = np.concatenate([[0], np.cumsum(is_after)]) + np.concatenate(
        [np.cumsum((~is_after)[::-1])[::-1], [0]]
    )
    i = int(np.argmin(wrong))
    if i == 0:
        return float(t[0]) - 1e-9
    if i == len(t):
        return float(t[-1]) + 1e-9
    return float(0.5 * (t[i - 1] + t[i]))


def _bin_medians(values: np.ndarray, bins: np.ndarray, count: np.ndarray) -> np.ndarray:
    """(B,) median of ``values`` (>= 0) per bin (0 for an empty bin, which the line fits skip)."""
    # one float sort on bin + value scaled into [0, 0.5): the order of np.lexsort((values, bins)), at a
    # seventh of its cost (values closer than ~1e-14 of the largest may swap, which no median notices)
    top = float(values.max(initial=0.0))
    order = np.argsort(bins + values / (2.0 * top) if top > 0 else bins)
    starts = np.concatenate([[0], np.cumsum(count)])
    last = len(values) - 1
    lower = values[order[np.clip(starts[:-1] + (count - 1) // 2, 0, last)]]
    upper = values[order[np.clip(starts[:-1] + count // 2, 0, last)]]
    return np.where(count > 0, 0.5 * (lower + upper), 0.0)


def _window_lines(t: np.ndarray, r: np.ndarray, count: np.ndarray, a: np.ndarray, b: np.ndarray):
    """Least-squares lines r = s t + i through the occupied bins of windows [a, b), all at once.

    Returns (slope, intercept, RMS residual of the bins about the line, valid) per window; a window
    is valid with at least 3 occupied bins and 10 points.
    """
    ok = (count > 0).astype(np.float64)
    sums = [
        np.concatenate([[0.0], np.cumsum(v)])
        for v in (ok, ok * t, ok * t * t, ok * r, ok * t * r, ok * r * r)
    ]
    n, st, stt, sr, str_, srr = (s[b] - s[a] for s in sums)
    points = np.concatenate([[0], np.cumsum(count)])
    valid = (n >= 3) & (points[b] - points[a] >= 10)
    n_ = np.maximum(n, 1.0)
    den = n_ * stt - st * st
    slope = np.where(np.abs(den) > 1e-30, (n_ * str_ - st * sr) / np.where(den == 0, 1.0, den), 0.0)
    icpt = (sr - slope * st) / n_
    sse = srr - 2 * slope * str_ - 2 * icpt * sr + slope**2 * stt + 2 * slope * icpt * st + n_ * icpt**2
    rms = np.sqrt(np.maximum(sse, 0.0) / np.maximum(n_ - 2, 1.0))
    return slope, icpt, rms, valid
