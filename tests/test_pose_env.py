"""The continuous environment ``geongrasp/GraspPose-v0``: seeded rollouts repeated (also vectorised),
pickling, grasps placed where the action says, and bad actions refused (Gymnasium's checker runs in
``test_env.py``, on both environments)."""

from __future__ import annotations

import pickle

import gymnasium
import numpy as np
import pytest

import sim  # noqa: F401  (registers the environments)
from planner.errors import InputError
from sim.pose_env import POSE_ENV_ID, GraspPoseEnv, place_grasp

SMALL = dict(categories=("sponge", "bottle"), tasks=("lift",))
SIDE = np.array([-1.0, 0.0, 0.0, 0.0], dtype=np.float32)  # the largest part, from the side
UNDER = np.array([-1.0, -1.0, 0.0, 0.0], dtype=np.float32)  # the largest part, from below


def _rollout(env, seed, action):
    obs, info = env.reset(seed=seed)
    obs2, reward, terminated, truncated, info2 = env.step(action)
    return info["object"], reward, terminated, info2["trial"], info2["grasp_pose"].tolist()


def test_a_seeded_rollout_repeats_vectorised_too_and_the_env_pickles():
    env = GraspPoseEnv(**SMALL)
    actions = [SIDE, np.array([-1.0, 0.0, 0.3, 0.5], dtype=np.float32)]
    first = [_rollout(env, s, a) for s, a in zip((3, 4), actions, strict=True)]
    copy = pickle.loads(pickle.dumps(env))
    assert [_rollout(copy, s, a) for s, a in zip((3, 4), actions, strict=True)] == first
    vec = gymnasium.make_vec(POSE_ENV_ID, num_envs=2, vectorization_mode="sync", **SMALL)
    _, vinfo = vec.reset(seed=3)  # seeds its envs 3 and 4
    _, reward, terminated, _, vinfo = vec.step(np.stack(actions))
    assert terminated.all()
    assert reward.tolist() == [r for _, r, _, _, _ in first]
    np.testing.assert_allclose(vinfo["grasp_pose"], [p for *_, p in first], atol=1e-8)
    vec.close()


def test_a_side_grasp_of_the_bottle_lifts_it_and_one_from_below_never_runs():
    """The action places the grasp: from the side of the bottle's body, the jaws close horizontally
    across it and lift it; from below, the hand would go through the table, and no trial runs."""
    from sim.poses import quat_to_mat

    env = GraspPoseEnv(categories=("bottle",), tasks=("lift",))
    env.reset(seed=0)
    _, reward, _, _, info = env.step(SIDE)
    assert info["grasp_type"] == "side" and info["lifted"] and reward == 1.0, info["reason"]
    frame = quat_to_mat(info["grasp_pose"][3:])
    assert abs(frame[2, 2]) < 0.1 and abs(frame[2, 0]) < 0.1  # approach and closing horizontal
    assert info["epsilon"] > 0.0  # the contacts resist some wrench
    env.reset(seed=0)
    _, reward, _, _, info = env.step(UNDER)
    assert reward == 0.0 and info["trial"] == "" and "below the table" in info["reason"]


def test_the_grasp_closes_across_the_widest_section_in_reach():
    """On an upright cylinder (radius 30 mm) approached from the side (elevation 0, azimuth 0), the
    jaws close on its axis: the section 60 mm wide, not a shallower chord; horizontally (psi 0)."""
    from planner.perception.superquadric import Superquadric
    from sim.hands import load_hand

    sq = Superquadric(scale=(0.03, 0.03, 0.05), shape=(0.1, 1.0), translation=(0.0, 0.0, 0.05))
    cand, _, reason = place_grasp(sq, load_hand("robotiq_2f85").gripper_spec(), 0.0, 0.0, 0.0)
    assert cand is not None, reason
    assert abs(float(cand.width[0]) - 0.06) < 0.002
    np.testing.assert_allclose(cand.rotation[0][:, 2], [-1.0, 0.0, 0.0], atol=1e-9)  # against the normal
    assert abs(cand.rotation[0][2, 0]) < 1e-9  # the closing direction is horizontal


@pytest.mark.parametrize("action", [np.array([0.0, 0.0, 0.0]), np.array([0.0, np.nan, 0.0, 0.0])])
def test_a_bad_action_is_refused(action):
    env = GraspPoseEnv(**SMALL)
    env.reset(seed=0)
    with pytest.raises(InputError, match="4 finite numbers"):
        env.step(action)


def test_the_benchmark_counts_every_random_episode_once():
    """``bench_env --pose``: every episode either ran a trial or says why it did not."""
    from benchmarks.bench_env import pose_random

    r = pose_random(4, 0)
    assert r["episodes"] == 4 and r["executed"] + sum(r["not_executed"].values()) == 4
    assert 0.0 <= r["task_correct"] <= r["executed"] / 4
