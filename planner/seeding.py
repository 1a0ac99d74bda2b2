"""The package's one rule for randomness: ``rng`` is a ``numpy.random.Generator`` (drawn from as it
is), an int seed, or None, which is seed 0 — the same input gives the same output unless a caller
asks for other draws. (The simulated sensors take no None: every scan names its seed.)"""

from __future__ import annotations

import numpy as np

from planner.errors import InputError

__all__ = ["generator", "own_generator"]


def generator(rng: np.random.Generator | int | None) -> np.random.Generator:
    """``rng`` as a Generator: itself, one seeded by the int, or seed 0 for None.

    Raises:
        InputError: anything else (a float, a negative int, a bool).
    """
    if isinstance(rng, np.random.Generator):
        return rng
    if rng is None:
        return np.random.default_rng(0)
    if isinstance(rng, (int, np.integer)) and not isinstance(rng, bool) and rng >= 0:
        return np.random.default_rng(int(rng))
    raise InputError(f"rng must be a numpy.random.Generator, a non-negative int seed or None; got {rng!r}")


def own_generator(rng: np.random.Generator) -> np.random.Generator:
    """A generator of a step's own, spawned from ``rng`` without drawing from it, so that what
    ``rng`` draws next does not depend on whether the step ran (one draw where ``rng`` has no seed
    sequence to spawn from)."""
    try:
        return rng.spawn(1)[0]
    except (TypeError, ValueError):
        return np.random.default_rng(int(rng.integers(2**63)))
