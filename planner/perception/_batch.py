"""A batch of undeformed superquadric hypotheses in normalised units.

A :class:`_Batch` holds H hypotheses; the fits' LMs run on it compiled (``_lm_kernels``, through
``_lm``). The numpy statement of the batch's residuals, Jacobians and LM, which the compiled kernels
are held to, is the tests' oracle (``tests/oracles.py``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Bounds of the shape exponents while fitting.
EPS_BOUNDS = (0.1, 2.0)


@dataclass
class _Batch:
    """H hypotheses in normalised units: scale (H, 3), shape (H, 2), rotation (H, 3, 3), centre (H, 3),
    and each one's noise model: inlier residual sigma (H,) and outlier fraction w0 (H,), NaN if unknown."""

    scale: np.ndarray
    shape: np.ndarray
    rotation: np.ndarray
    centre: np.ndarray
    sigma: np.ndarray
    w0: np.ndarray

    def take(self, idx) -> _Batch:
        return _Batch(*(x[idx] for x in _fields(self)))

    def where(self, mask: np.ndarray, other: _Batch) -> _Batch:
        """Hypotheses of ``other`` where mask (H,) is True, of self elsewhere."""
        return _Batch(
            *(
                np.where(mask.reshape((-1,) + (1,) * (x.ndim - 1)), y, x)
                for x, y in zip(_fields(self), _fields(other), strict=True)
            )
        )


def _normalisation(pts: np.ndarray) -> tuple[np.ndarray, float]:
    """The normalised units of points (N, 3) metres: their centroid (3,) and RMS radius about it, m."""
    origin = pts.mean(axis=0)
    return origin, float(np.sqrt(np.mean(np.sum((pts - origin) ** 2, axis=1))))


def _canonical(p: np.ndarray, b: _Batch) -> np.ndarray:
    """Points (N, 3), or each hypothesis' own (H, N, 3), in each hypothesis' canonical frame, (H, N, 3)."""
    return ((p[None] if p.ndim == 2 else p) - b.centre[:, None, :]) @ b.rotation


def _concat(*batches: _Batch) -> _Batch:
    return _Batch(*(np.concatenate(parts) for parts in zip(*(_fields(x) for x in batches), strict=True)))


def _fields(b: _Batch) -> tuple[np.ndarray, ...]:
    return b.scale, b.shape, b.rotation, b.centre, b.sigma, b.w0
