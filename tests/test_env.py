"""The Gymnasium environment: Gymnasium's own checker, seeded rollouts repeated (also vectorised),
pickling, closing twice, and bad options or actions refused."""

from __future__ import annotations

import pickle
import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import sim  # noqa: F401  (registers the environment)
from planner.errors import InputError
from sim.env import ENV_ID, MAX_PARTS, GraspRegionEnv

SMALL = dict(categories=("sponge", "mug"), tasks=("lift", "pour"))


def _rollout(env, seed):
    obs, info = env.reset(seed=seed)
    action = int(np.flatnonzero(info["action_mask"])[0])
    obs2, reward, terminated, truncated, info2 = env.step(action)
    return obs, info["object"], info["task"], action, reward, terminated, truncated, info2["trial"]


@pytest.mark.parametrize(
    ("env_id", "options"),
    # the checker samples actions without the mask: on GraspRegion-v0, an action on a missing part
    # ends the episode; every action of the continuous GraspPose-v0 is valid
    [
        (ENV_ID, {"invalid_action": "end"}),
        (ENV_ID, {"invalid_action": "end", "prefetch": True}),
        ("geongrasp/GraspPose-v0", {}),
    ],
)
def test_gymnasium_checker_passes_without_warnings(env_id, options):
    env = gymnasium.make(env_id, **SMALL, **options).unwrapped
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env)
    assert [str(w.message) for w in caught] == []
    env.close()
    env.close()  # twice is fine


def test_a_seeded_rollout_repeats_and_the_env_pickles():
    env = GraspRegionEnv(**SMALL)
    a, b = _rollout(env, 3), _rollout(env, 3)
    np.testing.assert_array_equal(a[0], b[0])
    assert a[1:7] == b[1:7] and a[7] == b[7]  # the whole trial, as JSON, repeats
    assert a[5] is True and a[6] is False and a[4] in (0.0, 1.0)
    copy = pickle.loads(pickle.dumps(env))
    c = _rollout(copy, 3)
    np.testing.assert_array_equal(a[0], c[0])
    assert a[1:7] == c[1:7]
    env.close()


def test_observation_and_mask_describe_the_parts():
    env = GraspRegionEnv(**SMALL)
    obs, info = env.reset(seed=1)
    assert env.observation_space.contains(obs)
    k = len(info["parts"])
    assert 1 <= k <= MAX_PARTS
    assert info["action_mask"].dtype == np.int8 and info["action_mask"].sum() == 3 * k
    task_hot = obs[-len(env.tasks) :]
    assert task_hot.sum() == 1.0 and env.tasks[int(np.argmax(task_hot))] == info["task"]


@pytest.mark.parametrize("mode", ["sync", "async"])
def test_vector_env_repeats_the_single_env(mode):
    single = GraspRegionEnv(**SMALL)
    want = [_rollout(single, s) for s in (5, 6)]
    vec = gymnasium.make_vec(ENV_ID, num_envs=2, vectorization_mode=mode, **SMALL)
    obs, info = vec.reset(seed=[5, 6])
    np.testing.assert_array_equal(obs, np.stack([w[0] for w in want]))
    _, reward, terminated, _, step = vec.step(np.array([w[3] for w in want]))
    assert reward.tolist() == [w[4] for w in want] and terminated.all()
    assert list(step["trial"]) == [w[7] for w in want]
    vec.close()


def _episodes(env, n, seed):
    """n episodes after reset(seed=seed), each reset without a seed: (obs, object, task, reward, trial)."""
    out, (obs, info) = [], env.reset(seed=seed)
    for _ in range(n):
        _, reward, _, _, step = env.step(int(np.flatnonzero(info["action_mask"])[-1]))
        out.append((obs.tolist(), info["object"], info["task"], reward, step["trial"]))
        obs, info = env.reset()
    return out


def test_prefetching_the_next_episode_changes_no_episode():
    """With ``prefetch``, the next episode is perceived in a thread while the step runs: the same
    episodes as without, also after a reseed drops the one being perceived, in a copy made mid-way
    (the pending episode travels as its result) and in an async vector env."""
    plain = _episodes(GraspRegionEnv(**SMALL), 3, 11) + _episodes(GraspRegionEnv(**SMALL), 2, 12)
    env = GraspRegionEnv(**SMALL, prefetch=True)
    got = _episodes(env, 3, 11)
    assert env._pending is not None  # the fourth episode was being perceived: reset(seed=) drops it
    assert got + _episodes(env, 2, 12) == plain
    env.reset(seed=11)
    env.step(int(np.flatnonzero(env.action_mask())[-1]))
    copy = pickle.loads(pickle.dumps(env))  # with the second episode pending
    for e in (env, copy):
        obs, info = e.reset()
        assert (obs.tolist(), info["object"], info["task"]) == plain[1][:3]
    env.close()
    env.close()  # twice is fine, with an episode pending or not
    copy.close()
    vec = gymnasium.make_vec(ENV_ID, num_envs=2, vectorization_mode="async", prefetch=True, **SMALL)
    _, info = vec.reset(seed=[11, 12])
    _, reward, _, _, step = vec.step(np.array([int(np.flatnonzero(m)[-1]) for m in info["action_mask"]]))
    assert list(step["trial"]) == [plain[0][4], plain[3][4]] and reward.tolist() == [plain[0][3], plain[3][3]]
    vec.close()
    with pytest.raises(InputError, match="prefetch must be True or False"):
        GraspRegionEnv(**SMALL, prefetch="yes")


def test_a_prefetched_perception_that_fails_raises_in_the_reset_that_needs_it(monkeypatch):
    import sim.env as env_module

    real, calls = env_module._perceive_episode, []

    def failing_second(episode):
        calls.append(episode.obj.name)
        if len(calls) == 2:
            raise InputError("a cloud the perception refuses")
        return real(episode)

    monkeypatch.setattr(env_module, "_perceive_episode", failing_second)
    env = GraspRegionEnv(**SMALL, prefetch=True)
    obs, info = env.reset(seed=2)  # the first episode; the second is perceived in the thread
    env.step(int(np.flatnonzero(info["action_mask"])[0]))
    copy = pickle.loads(pickle.dumps(env))  # the failed perception travels as its error
    for e in (copy, env):
        with pytest.raises(InputError, match="the perception refuses"):
            e.reset()
    obs, info = env.reset()  # the next episode, as after a reset that failed without prefetch
    env.close()  # waits for the fourth episode's perception
    assert env.observation_space.contains(obs) and len(calls) == 4


def test_bad_options_and_masked_actions_are_refused():
    for kw, needle in [
        (dict(objects="nowhere"), "not 'rings' and not a folder"),
        (dict(tasks=("juggle",)), "unknown task 'juggle'"),
        (dict(hand="claw"), "unknown hand 'claw'"),
        (dict(categories=("teapot",)), "unknown category 'teapot'"),
        (dict(render_mode="human"), "render_mode"),
    ]:
        with pytest.raises(InputError, match=needle):
            GraspRegionEnv(**kw)
    env = GraspRegionEnv(**SMALL)
    with pytest.raises(InputError, match="before reset"):
        env.step(0)
    obs, info = env.reset(seed=0)
    masked = np.flatnonzero(info["action_mask"] == 0)
    if len(masked):
        with pytest.raises(InputError, match="outside the mask"):
            env.step(int(masked[0]))
    with pytest.raises(InputError, match="outside the mask"):
        env.step(99)


def test_rgb_array_render_shows_the_trial_and_then_the_next_episode_at_rest():
    """After a step that ran a trial, render() shows its end; after the next reset, the object at rest
    again (the object's scene is shared by its episodes), as after the first reset."""
    env = GraspRegionEnv(categories=("sponge",), tasks=("lift",), render_mode="rgb_array")
    _, info = env.reset(seed=0)
    rest = env.render().astype(float)
    assert rest.dtype == float and rest.ndim == 3 and rest.shape[2] == 3 and rest.std() > 0
    _, _, _, _, step = env.step(int(np.flatnonzero(info["action_mask"])[0]))
    assert step["trial"], step["reason"]
    assert np.abs(env.render() - rest).mean() > 1.0  # the hand came down, the object moved
    env.reset(seed=0)
    assert np.abs(env.render() - rest).mean() < 0.5


def test_a_depth_camera_env_perceives_with_its_views_and_table():
    """``sensor="depth"``: each episode's cloud is what ``views`` cameras see, and perception holds its
    fits to their free space and the table, as ``plan`` does; views need the depth sensor."""
    env = gymnasium.make(ENV_ID, **SMALL, sensor="depth", views=2).unwrapped
    obs, info = env.reset(seed=2)
    model = env._model
    assert model.origins is not None and len(model.evidence.views) == 2
    assert env._support_z is not None and model.evidence.support_z == env._support_z
    assert env.observation_space.contains(obs)
    _, _, terminated, _, step_info = env.step(int(np.flatnonzero(info["action_mask"])[0]))
    assert terminated and isinstance(step_info["is_success"], bool)
    again = pickle.loads(pickle.dumps(env))
    assert again.sensor == "depth" and again.views == 2
    with pytest.raises(InputError, match="views"):
        gymnasium.make(ENV_ID, **SMALL, views=2)  # laser
    with pytest.raises(InputError, match="views"):
        gymnasium.make(ENV_ID, **SMALL, sensor="depth", views=0)
    env.close()


def test_the_speed_benchmark_times_the_same_episodes_in_both_envs(monkeypatch):
    """``bench_env.speed`` runs one env over the episodes its vector envs and its two envs apart run
    (it raises if any episode's object, task or reward differs) and reports the rates and their
    ratios."""
    from benchmarks import bench_env

    monkeypatch.setattr(bench_env, "WARMUP", 1)
    res = bench_env.speed(episodes=4, seed=3, rounds=1)
    assert res["episodes_per_block"] == 4 and res["rounds"] == 1
    assert res["episodes_per_s_1"] > 0 and res["episodes_per_s_vec2"] > 0 and res["speedup"] > 0
    assert res["episodes_per_s_vec2_prefetch"] > 0 and res["speedup_prefetch"] > 0
    assert res["episodes_per_s_apart2"] > 0 and res["speedup_apart"] > 0  # two envs that never wait
