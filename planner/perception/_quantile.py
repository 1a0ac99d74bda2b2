"""``np.quantile`` (method "linear") without its generic machinery, for perception's small arrays.

numpy's quantile costs some 40 us a call in argument handling, more than the partition itself on the
few hundred values the fits and the segmentation ask about, dozens of times a cloud. This is its
arithmetic, step for step (the virtual index ``(n - 1) q``, its floor and the next index,
clamped at the ends; the partition; the lerp, taken from the upper value where the weight is at
least one half), so that it returns the same values for finite input; a test holds it to
``np.quantile``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["quantile"]


def quantile(x: np.ndarray, q, axis: int | None = None):
    """``np.quantile(x, q, axis=axis)`` of a finite float array ``x``: q a float or a sequence of them;
    the result's first axis runs over the quantiles (when q is a sequence), as numpy's does."""
    arr = np.asarray(x, dtype=np.float64)
    if axis is None:
        arr, axis = arr.reshape(-1), 0
    qs = np.asarray(q, dtype=np.float64)
    n = arr.shape[axis]
    virtual = np.atleast_1d((n - 1) * qs)
    previous = np.floor(virtual)
    following = previous + 1
    above = virtual >= n - 1
    previous[above] = following[above] = -1
    below = virtual < 0
    previous[below] = following[below] = 0
    gamma = virtual - previous
    lo, hi = previous.astype(np.intp), following.astype(np.intp)
    kth = sorted(set(lo.tolist()) | set(hi.tolist()))
    part = np.partition(np.moveaxis(arr, axis, 0), kth, axis=0)
    a, b = part[lo], part[hi]
    t = gamma.reshape((-1,) + (1,) * (arr.ndim - 1))
    diff = b - a
    out = np.where(t >= 0.5, b - diff * (1 - t), a + diff * t)
    return out if qs.ndim else out[0]
