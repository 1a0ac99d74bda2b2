"""The deformed superquadric in normalised units at the compiled kernels' boundary: its radial
residuals with their Jacobian in all 13 parameters, and a weighted Levenberg-Marquardt on them.

Model (see :mod:`planner.perception.superquadric`): ``p = R bend(taper(q)) + t``, deformed about the
canonical z axis; one mode at a time. Parameters at the optimiser boundary: scale (3), shape (2),
local rotation vector (3), centre (3), deformation (2): (kx, ky) or (k, alpha).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planner.perception._batch import EPS_BOUNDS
from planner.perception._deformed_kernels import _deformed_eval, deformed_lm

#: Parameters of the undeformed model; each deformation adds two.
_N_BASE = 11
#: Largest |k| times the in-plane semi-axis: the arc's centre stays outside the cross-section.
_MAX_BEND = 0.9
#: Bounds of the divisor that turns a radial residual into a first-order Euclidean one.
_GRAD_BOUNDS = (0.05, 20.0)
#: The LM stops once a step lowers its cost by less than this share of it.
_TOL = 1e-4


@dataclass(frozen=True)
class _State:
    """One deformed superquadric in normalised units; ``deform`` is (kx, ky) or (k, alpha)."""

    scale: np.ndarray
    shape: np.ndarray
    rotation: np.ndarray
    centre: np.ndarray
    deform: np.ndarray


def _residuals(p: np.ndarray, st: _State, mode: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Radial residuals (N,) of normalised points p (N, 3), their Jacobian (N, 13) [scale (3), shape (2),
    local rotation vector (3), centre (3), deformation (2)] and the norms (N,) of their gradients in
    space (compiled: ``_deformed_kernels._deformed_eval``; ``tests/oracles.py`` states it in numpy)."""
    n = len(p)
    r, gnorm, jac = np.empty(n), np.empty(n), np.empty((n, _N_BASE + 2))
    _deformed_eval(
        np.ascontiguousarray(p, dtype=np.float64),
        *(np.ascontiguousarray(x, dtype=np.float64) for x in (st.scale, st.shape, st.rotation, st.centre)),
        np.ascontiguousarray(st.deform, dtype=np.float64),
        mode == "bend",
        r,
        gnorm,
        jac,
    )
    return r, jac, gnorm


# --------------------------------------------------------------------------------------------------
# Levenberg-Marquardt


@dataclass(frozen=True)
class _Noise:
    """Gaussian-uniform mixture for one fit: sigma (normalised units), outlier fraction, box volume."""

    sigma: float
    w0: float
    box_volume: float
    enabled: bool


def _lm(
    p: np.ndarray,
    st: _State,
    noise: _Noise,
    mode: str,
    scale_bounds: tuple[float, float],
    iterations: int,
    bias: np.ndarray | float = 0.0,
    first_order: bool = True,
) -> tuple[_State, _Noise, np.ndarray]:
    """Weighted LM with EM re-weighting (compiled: ``_deformed_kernels.deformed_lm``); returns the
    state, the noise model and the final residuals (N,).

    Residuals: first-order Euclidean distances (radial ones over their gradient's norm) if
    ``first_order``, else radial distances; less ``bias`` (N,), normalised units. The step is kept
    feasible (scale and shape within bounds, a bend's curvature positive and below ``_MAX_BEND`` over
    the cross-section, a taper within [-1, 1]); it stops once an accepted step lowers the cost by less than
    ``_TOL`` of it. ``tests/oracles.py`` holds the numpy statement of the same steps."""
    n = len(p)
    fields = [np.array(x, dtype=np.float64, order="C") for x in (st.scale, st.shape, st.rotation, st.centre)]
    deform = np.array(st.deform, dtype=np.float64)
    model = np.array([noise.sigma, noise.w0], dtype=np.float64)
    grad_lo, grad_hi = _GRAD_BOUNDS if first_order else (1.0, 1.0)
    out = np.empty(n)
    deformed_lm(
        np.ascontiguousarray(p, dtype=np.float64),
        (*fields, deform, mode == "bend"),
        (model, float(noise.box_volume), bool(noise.enabled)),
        (
            float(scale_bounds[0]),
            float(scale_bounds[1]),
            float(EPS_BOUNDS[0]),
            float(EPS_BOUNDS[1]),
            _MAX_BEND,
        ),
        (
            int(iterations),
            _TOL,
            np.ascontiguousarray(np.broadcast_to(np.asarray(bias, dtype=np.float64), (n,))),
            float(grad_lo),
            float(grad_hi),
            bool(first_order),
        ),
        out,
    )
    state = _State(scale=fields[0], shape=fields[1], rotation=fields[2], centre=fields[3], deform=deform)
    return state, _Noise(float(model[0]), float(model[1]), noise.box_volume, noise.enabled), out
