"""Grasp-region policies: random within the mask, MAP = the posterior's part, the bandit learns from
rewards and survives a JSON round trip."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks.cli import DEFAULT_KB
from benchmarks.policies import BanditPolicy, MapPolicy, RandomPolicy
from planner.errors import InputError
from planner.learning.inference import part_posterior
from sim.env import GraspRegionEnv


@pytest.fixture(scope="module")
def episode():
    env = GraspRegionEnv(categories=("mug",), tasks=("pour",))
    obs, info = env.reset(seed=0)
    return env, obs, info


def test_random_stays_in_the_mask(episode):
    env, obs, info = episode
    pol = RandomPolicy(0)
    assert all(info["action_mask"][pol.act(obs, info)] == 1 for _ in range(50))


def test_map_policy_takes_the_posteriors_part_and_type(episode):
    env, obs, info = episode
    post = part_posterior(env.model, "pour", MapPolicy(DEFAULT_KB).kb)
    part, gtype = divmod(MapPolicy(DEFAULT_KB).act(obs, info, env), 3)
    assert part == post.map_part
    assert gtype == int(np.argmax(post.part_grasp_types[part]))


def test_bandit_learns_the_rewarded_arm_and_round_trips(episode, tmp_path):
    env, obs, info = episode
    pol = BanditPolicy(len(env.tasks), alpha=0.0)
    valid = np.flatnonzero(info["action_mask"])
    good, bad = int(valid[-1]), int(valid[0])
    for _ in range(5):
        pol.update(obs, good, 1.0)
        pol.update(obs, bad, 0.0)
    assert pol.act(obs, info) == good
    pol.save(tmp_path / "b.json")
    again = BanditPolicy.load(tmp_path / "b.json")
    np.testing.assert_allclose(
        again.scores(obs, info["action_mask"], False),
        pol.scores(obs, info["action_mask"], False),
        rtol=0,
        atol=1e-12,
    )
    (tmp_path / "bad.json").write_text("{}")
    with pytest.raises(InputError, match="not a bandit policy"):
        BanditPolicy.load(tmp_path / "bad.json")
