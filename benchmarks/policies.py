"""Grasp-region policies for ``geongrasp/GraspRegion-v0``: random, the Bayesian MAP policy, and a
contextual bandit learned from simulated outcomes alone.

A policy maps ``(obs, info, env)`` to an action ``part * 3 + type`` within ``info["action_mask"]``.

* :class:`RandomPolicy`: uniform over the mask.
* :class:`MapPolicy`: the paper's rule: the part of highest P(part | task) under a knowledge base, and
  on it the grasp type of highest P(type | part, task) (it reads the perceived model, ``env.model``).
* :class:`BanditPolicy`: LinUCB over the observation's part slots: one linear arm per (task, grasp
  type) whose context is the part's features (primitive one-hot, relative size, shape, position,
  share of the points, and a constant); it scores every valid (part, type) by ``theta . x + alpha
  sqrt(x' A^-1 x)`` and learns from the reward alone: it never sees a knowledge base, a
  demonstration or a part name. Saved and loaded as JSON.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from planner.errors import InputError
from sim.env import MAX_PARTS, PART_FEATURES

__all__ = ["RandomPolicy", "MapPolicy", "BanditPolicy"]

N_TYPES = 3


class RandomPolicy:
    name = "random"

    def __init__(self, rng=None):
        self.rng = np.random.default_rng(rng)

    def act(self, obs, info, env=None) -> int:
        return int(self.rng.choice(np.flatnonzero(info["action_mask"])))


class MapPolicy:
    name = "map"

    def __init__(self, knowledge):
        from planner.grasping.plan import _knowledge

        self.kb = _knowledge(knowledge)

    def act(self, obs, info, env) -> int:
        from planner.learning.inference import part_posterior

        post = part_posterior(env.unwrapped.model, info["task"], self.kb)
        valid = info["action_mask"].reshape(MAX_PARTS, N_TYPES)
        k = min(len(post.probabilities), MAX_PARTS)
        part = int(np.argmax(post.probabilities[:k]))
        types = post.part_grasp_types[part] if post.part_grasp_types is not None else np.ones(N_TYPES)
        gtype = int(np.argmax(np.where(valid[part] > 0, types, -1.0)))
        return part * N_TYPES + gtype


class BanditPolicy:
    """LinUCB with one arm per (task, grasp type) over the part features (module doc)."""

    name = "bandit"

    def __init__(self, n_tasks: int, alpha: float = 0.5, ridge: float = 1.0):
        self.n_tasks, self.alpha = int(n_tasks), float(alpha)
        d = PART_FEATURES + 1
        self.A = np.stack([np.eye(d) * ridge for _ in range(n_tasks * N_TYPES)])
        self.b = np.zeros((n_tasks * N_TYPES, d))

    @staticmethod
    def _context(obs: np.ndarray, part: int) -> np.ndarray:
        return np.append(obs[part * PART_FEATURES : (part + 1) * PART_FEATURES], 1.0)

    @staticmethod
    def _task(obs: np.ndarray) -> int:
        return int(np.argmax(obs[MAX_PARTS * PART_FEATURES :]))

    def scores(self, obs, mask, explore: bool) -> np.ndarray:
        t = self._task(obs)
        out = np.full(MAX_PARTS * N_TYPES, -np.inf)
        for a in np.flatnonzero(mask):
            part, g = divmod(int(a), N_TYPES)
            arm = t * N_TYPES + g
            x = self._context(obs, part)
            a_inv = np.linalg.inv(self.A[arm])
            theta = a_inv @ self.b[arm]
            out[a] = theta @ x + (self.alpha * np.sqrt(x @ a_inv @ x) if explore else 0.0)
        return out

    def act(self, obs, info, env=None, *, explore: bool = False) -> int:
        s = self.scores(obs, info["action_mask"], explore)
        return int(np.flatnonzero(s == s.max())[0])

    def update(self, obs, action: int, reward: float) -> None:
        part, g = divmod(int(action), N_TYPES)
        arm = self._task(obs) * N_TYPES + g
        x = self._context(obs, part)
        self.A[arm] += np.outer(x, x)
        self.b[arm] += reward * x

    def to_dict(self) -> dict:
        return {"schema": "geongrasp.bandit/1", "n_tasks": self.n_tasks, "alpha": self.alpha,
                "A": self.A.tolist(), "b": self.b.tolist()}  # fmt: skip

    def save(self, path) -> None:
        Path(path).write_text(json.dumps(self.to_dict()))

    @classmethod
    def load(cls, path) -> BanditPolicy:
        try:
            d = json.loads(Path(path).read_text())
            pol = cls(d["n_tasks"], d["alpha"])
            pol.A, pol.b = np.asarray(d["A"], dtype=float), np.asarray(d["b"], dtype=float)
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise InputError(f"{path}: not a bandit policy ({exc})") from None
        if pol.A.shape != (pol.n_tasks * N_TYPES, PART_FEATURES + 1, PART_FEATURES + 1):
            raise InputError(f"{path}: the policy's shapes do not fit this environment")
        return pol
