"""The grasp-region environment measured: episodes per second, vectorised speed-up, and the random,
MAP and learned policies' task-correct rates on unseen objects with a learning curve.

    MUJOCO_GL=egl python -m benchmarks.bench_env [--train 160] [--eval-every 40] [--seed 0]
        [--out out/bench_env] [--json]
    MUJOCO_GL=egl python -m benchmarks.bench_env --pose 200     # the continuous GraspPose-v0, random

Speed: a random policy for ``--speed-episodes`` episodes in one env (one core) and the same
episodes in Gymnasium ``AsyncVectorEnv`` s of 2 envs, plain and with ``prefetch=True``, and in two
envs in two processes that never wait for each other (the machine's ceiling for a vector env), in
:data:`ROUNDS` alternating blocks after :data:`WARMUP` untimed episodes each (:func:`speed`); the
medians of each one's episodes/s and of the blocks' ratios to the one env's. Policies: the bandit
(``benchmarks.policies.BanditPolicy``) learns on the built-in categories' variants 0 and 1 (the
episodes' objects and tasks drawn by the env from the training seed) and is evaluated greedily, every
``--eval-every`` episodes, on the unseen variant 2 of every category x every task (fixed seeds, the
same episodes for every policy); the MAP policy (the shipped knowledge base, learned on variants 0 and
1) and the random policy are evaluated on the same episodes. Writes ``learning_curve.png`` (the
bandit's rate against training episodes, MAP and random as lines), ``bandit.json`` and the per-episode
results of the final evaluation to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from functools import partial
from pathlib import Path

import numpy as np

from benchmarks import run_script


def _eval_episodes(env, policy, cases) -> list[dict]:
    """Run ``policy`` on the fixed test cases (seed, object, task): returns one record each."""
    out = []
    for seed, _name, _task in cases:
        obs, info = env.reset(seed=seed)
        action = policy.act(obs, info, env)
        _, reward, _, _, step = env.step(action)
        out.append({"seed": seed, "object": info["object"], "task": info["task"], "action": action,
                    "reward": reward, "reason": step.get("reason")})  # fmt: skip
    return out


def _test_cases(env_kwargs, n: int, seed: int):
    """Seeds whose reset draws every (object, task) of the test set once (searched from ``seed``)."""
    from gymnasium.utils.seeding import np_random

    from sim.env import GraspRegionEnv

    env = GraspRegionEnv(**env_kwargs)
    want = {(o.name, t) for o in env._objects for t in env.tasks}
    found, s = {}, seed
    rng = np.random.default_rng(seed)
    while len(found) < min(n, len(want)) and s < seed + 20000:
        g, _ = np_random(s)  # the generator reset(seed=s) draws the object and task from
        key = (
            env._objects[int(g.integers(len(env._objects)))].name,
            env.tasks[int(g.integers(len(env.tasks)))],
        )
        if key in want and key not in found:
            found[key] = s
        s += int(rng.integers(1, 3))
    env.close()
    return sorted((v, k[0], k[1]) for k, v in found.items())


#: Episodes (and vector steps) run before the clock starts: the compiled kernels load from their
#: caches on first use, and a kernel that only some objects need (a refit, a deformation) may first run
#: several episodes in.
WARMUP = 5
#: Alternating blocks of the speed measurement (one env, then the vector env, each round).
ROUNDS = 6


def _pick(rng: np.random.Generator, mask) -> int:
    """A random valid action."""
    return int(rng.choice(np.flatnonzero(mask)))


def speed(episodes: int, seed: int, rounds: int = ROUNDS) -> dict:
    """Episodes/s of one env and of async vector envs of 2 (plain, and with ``prefetch``: each env
    perceives its next episode in a thread while it waits) on the same episodes, measured in
    alternating blocks (``rounds`` of each, ``episodes`` in all for each).

    Each block's episodes are two seeded sequences: a vector env's reset(seed=s) seeds its envs s and
    s + 1, and each resets itself after each episode (same-step autoreset) from its own generator; one
    env runs the sequence of s and then that of s + 1 the same way (reset after each step, the last
    one's unused as in the vector env), and each sequence's random actions come from a generator of its
    own seed, so all do the same work (each episode's object, task and reward are checked equal). A
    third kind of block runs the two sequences at once in two processes that never wait for each other
    (:class:`_ApartPair`, ``speedup_apart``): what two cores give this workload now, the ceiling of a
    vector env's speed-up (a lockstep vector env waits for its slower env each step). A drift of the
    machine's speed moves them alike: the medians over the blocks, and the medians of the blocks'
    ratios to the one env's."""
    import gymnasium

    import sim  # noqa: F401
    from planner.errors import SimulationError
    from sim.env import ENV_ID

    env = gymnasium.make(ENV_ID)
    rng = np.random.default_rng(seed)
    for i in range(WARMUP):  # compiled kernels are loaded on first use, some only by a few episodes
        obs, info = env.reset(seed=seed + 100_000 + i)  # not among the timed episodes
        env.step(_pick(rng, info["action_mask"]))
    vecs = {"vec2": _vector_env(False, seed, rng), "vec2_prefetch": _vector_env(True, seed, rng)}
    pair = _ApartPair(seed, WARMUP)
    blocks = {**{name: partial(_vector_block, vec) for name, vec in vecs.items()}, "apart2": pair.block}
    per = max(1, episodes // (2 * rounds))  # episodes of each of a block's two sequences
    rates: dict[str, list[float]] = {"1": [], **{k: [] for k in blocks}}
    for r in range(rounds):
        s = seed + 1 + 2 * r
        t0 = time.perf_counter()
        one_episodes = [_sequence(env, s + k, per) for k in (0, 1)]
        rates["1"].append(2 * per / (time.perf_counter() - t0))
        for name, runner in blocks.items():
            rate, their_episodes = runner(s, per)
            rates[name].append(rate)
            if their_episodes != one_episodes:
                raise SimulationError(f"the {name} env's episodes differ from the single env's (same seeds)")
    env.close()
    for vec in vecs.values():
        vec.close()
    pair.close()
    out = {f"episodes_per_s_{k}": round(float(np.median(v)), 3) for k, v in rates.items()}
    for name, key in (
        ("vec2", "speedup"),
        ("vec2_prefetch", "speedup_prefetch"),
        ("apart2", "speedup_apart"),
    ):
        ratio = np.array(rates[name]) / np.array(rates["1"])
        out[key] = round(float(np.median(ratio)), 3)
    return {**out, "rounds": rounds, "episodes_per_block": 2 * per}


def _sequence(env, s: int, per: int) -> list[tuple[str, str, float]]:
    """``per`` episodes of one env from reset(seed=s), random actions from a generator of seed s:
    each episode's step, then the next one's reset, as a vector env's same-step autoreset does; each
    episode's (object, task, reward)."""
    choose = np.random.default_rng(s)
    episodes = []
    obs, info = env.reset(seed=s)
    for _ in range(per):
        _, reward, _, _, done = env.step(_pick(choose, info["action_mask"]))
        episodes.append((done["object"], done["task"], float(reward)))
        obs, info = env.reset()
    return episodes


class _ApartPair:
    """Two envs in two processes of their own that run their sequences at once and never wait for
    each other (what a vector env of 2 would reach without its lockstep, on this machine now): the
    ceiling the vector envs' speed-up is read against."""

    def __init__(self, seed: int, warmup: int) -> None:
        import multiprocessing as mp

        self._pipes, self._procs = [], []
        for k in (0, 1):
            here, there = mp.Pipe()
            proc = mp.Process(
                target=_apart_worker, args=(there, seed + 300_000 + 100 * k, warmup), daemon=True
            )
            proc.start()
            self._pipes.append(here)
            self._procs.append(proc)
        for pipe in self._pipes:
            pipe.recv()  # warmed up

    def block(self, s: int, per: int) -> tuple[float, list]:
        """Episodes/s of the two sequences of seeds s and s + 1 run at once, and their episodes."""
        t0 = time.perf_counter()
        for k, pipe in enumerate(self._pipes):
            pipe.send((s + k, per))
        episodes = [pipe.recv() for pipe in self._pipes]
        return 2 * per / (time.perf_counter() - t0), episodes

    def close(self) -> None:
        for pipe in self._pipes:
            pipe.send(None)
        for proc in self._procs:
            proc.join()


def _apart_worker(pipe, seed: int, warmup: int) -> None:
    import gymnasium

    import sim  # noqa: F401
    from sim.env import ENV_ID

    env = gymnasium.make(ENV_ID)
    rng = np.random.default_rng(seed)
    for i in range(warmup):
        obs, info = env.reset(seed=seed + i)
        env.step(_pick(rng, info["action_mask"]))
    pipe.send("ready")
    while (job := pipe.recv()) is not None:
        pipe.send(_sequence(env, *job))
    env.close()


def _vector_env(prefetch: bool, seed: int, rng: np.random.Generator):
    """An async vector env of 2 (same-step autoreset), warmed up: each worker loads its own kernels."""
    import gymnasium
    from gymnasium.vector import AutoresetMode

    from sim.env import ENV_ID

    vec = gymnasium.make_vec(
        ENV_ID,
        num_envs=2,
        vectorization_mode="async",
        vector_kwargs={"autoreset_mode": AutoresetMode.SAME_STEP},
        prefetch=prefetch,
    )
    _, vinfo = vec.reset(seed=seed + 200_000)
    for _ in range(WARMUP):
        _, _, _, _, vinfo = vec.step(np.array([_pick(rng, m) for m in vinfo["action_mask"]]))
    return vec


def _vector_block(vec, s: int, per: int) -> tuple[float, list]:
    """Episodes/s of ``per`` vector steps from reset(seed=s), random actions drawn as the one env's
    are, and each sub-env's episodes (object, task, reward)."""
    choosers = [np.random.default_rng(s), np.random.default_rng(s + 1)]
    t0, episodes = time.perf_counter(), [[], []]
    _, vinfo = vec.reset(seed=s)
    for _ in range(per):  # same-step autoreset: the next episodes start inside each step
        actions = np.array([_pick(g, m) for g, m in zip(choosers, vinfo["action_mask"], strict=True)])
        _, reward, _, _, vinfo = vec.step(actions)
        done = vinfo["final_info"]
        for k in (0, 1):
            episodes[k].append((str(done["object"][k]), str(done["task"][k]), float(reward[k])))
    return 2 * per / (time.perf_counter() - t0), episodes


def pose_random(episodes: int, seed: int) -> dict:
    """Uniformly random actions in ``geongrasp/GraspPose-v0`` on the unseen variants: the task-correct
    rate, how many actions placed a grasp the hand could take (a trial ran), why the others did not,
    and episodes/s (one env, one core)."""
    import gymnasium

    import sim  # noqa: F401
    from sim.pose_env import POSE_ENV_ID

    env = gymnasium.make(POSE_ENV_ID)
    env.action_space.seed(seed)
    rewards, executed, why = [], 0, {}
    t0 = time.perf_counter()
    for i in range(episodes):
        env.reset(seed=seed + i)
        _, reward, _, _, info = env.step(env.action_space.sample())
        rewards.append(float(reward))
        executed += info["trial"] != ""
        if info["reason"]:
            why[info["reason"]] = why.get(info["reason"], 0) + 1
    wall = time.perf_counter() - t0
    env.close()
    rate = round(float(np.mean(rewards)), 3)
    return {"episodes": episodes, "task_correct": rate, "executed": int(executed), "not_executed": why,
            "episodes_per_s": round(episodes / wall, 2)}  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--train", type=int, default=160, help="training episodes of the bandit")
    ap.add_argument("--eval-every", type=int, default=40)
    ap.add_argument("--speed-episodes", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--out", type=Path, default=Path("out/bench_env"), help="results folder (made if missing)"
    )
    ap.add_argument("--no-speed", action="store_true")
    ap.add_argument("--speed-only", action="store_true", help="only the episodes/s figures")
    ap.add_argument(
        "--pose", type=int, default=0, metavar="N",
        help="only N episodes of uniformly random actions in the continuous GraspPose-v0",
    )  # fmt: skip
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)

    from benchmarks.cli import DEFAULT_KB
    from benchmarks.policies import BanditPolicy, MapPolicy, RandomPolicy
    from sim.env import GraspRegionEnv

    args.out.mkdir(parents=True, exist_ok=True)
    doc: dict = {}
    if args.pose:
        r = pose_random(args.pose, args.seed)
        why = sorted(r["not_executed"].items(), key=lambda kv: -kv[1])
        print(json.dumps(r) if args.json else
              f"GraspPose-v0, random actions: task-correct {r['task_correct']:.3f} over {r['episodes']} "
              f"episodes, {r['executed']} executed, {r['episodes_per_s']:.1f} episodes/s; not executed: "
              + ", ".join(f"{n} {w}" for w, n in why))  # fmt: skip
        return 0
    if not args.no_speed:
        doc["speed"] = speed(args.speed_episodes, args.seed)
        print(f"speed: {doc['speed']}", file=sys.stderr)
        if args.speed_only:
            print(_speed_line(doc["speed"]))
            return 0
    test_kw = dict(variants=(2,))
    cases = _test_cases(test_kw, 10_000, args.seed + 100_000)
    test_env = GraspRegionEnv(**test_kw)
    rates = {}
    for pol in (RandomPolicy(args.seed), MapPolicy(DEFAULT_KB)):
        res = _eval_episodes(test_env, pol, cases)
        rates[pol.name] = float(np.mean([r["reward"] for r in res]))
        doc[f"{pol.name}_episodes"] = res
        print(
            f"{pol.name}: task-correct {rates[pol.name]:.3f} over {len(res)} test episodes", file=sys.stderr
        )
    train_env = GraspRegionEnv(variants=(0, 1))
    bandit = BanditPolicy(len(train_env.tasks))
    curve = [(0, float(np.mean([r["reward"] for r in _eval_episodes(test_env, bandit, cases)])))]
    obs, info = train_env.reset(seed=args.seed)
    for ep in range(1, args.train + 1):
        action = bandit.act(obs, info, train_env, explore=True)
        _, reward, _, _, _ = train_env.step(action)
        bandit.update(obs, action, reward)
        obs, info = train_env.reset()
        if ep % args.eval_every == 0 or ep == args.train:
            res = _eval_episodes(test_env, bandit, cases)
            curve.append((ep, float(np.mean([r["reward"] for r in res]))))
            print(f"bandit after {ep} episodes: task-correct {curve[-1][1]:.3f}", file=sys.stderr)
    doc["bandit_episodes"] = res
    doc["curve"] = curve
    doc["rates"] = {**rates, "bandit": curve[-1][1]}
    doc["test_episodes"] = len(cases)
    bandit.save(args.out / "bandit.json")
    _plot(args.out / "learning_curve.png", curve, rates, len(cases))
    (args.out / "results.json").write_text(json.dumps(doc, indent=1))
    # where the bandit and MAP disagree in outcome, per object and task
    by = {}
    for m, b in zip(doc["map_episodes"], doc["bandit_episodes"], strict=True):
        if m["reward"] != b["reward"]:
            by.setdefault("bandit_better" if b["reward"] > m["reward"] else "map_better", []).append(
                f"{m['object']}/{m['task']}"
            )
    doc["differences"] = by
    if args.json:
        print(json.dumps({k: v for k, v in doc.items() if not k.endswith("_episodes")}))
    else:
        s = doc.get("speed")
        if s:
            print(_speed_line(s))
        print(f"task-correct on {len(cases)} unseen (object, task) episodes: random {rates['random']:.3f}, "
              f"MAP {rates['map']:.3f}, bandit after {args.train} {curve[-1][1]:.3f}")  # fmt: skip
        print(f"bandit better on: {', '.join(by.get('bandit_better', [])) or '-'}")
        print(f"MAP better on: {', '.join(by.get('map_better', [])) or '-'}")
    return 0


def _speed_line(s: dict) -> str:
    return (
        f"episodes/s: {s['episodes_per_s_1']:.2f} one env, {s['episodes_per_s_vec2']:.2f} async x2 "
        f"(x{s['speedup']:.2f}), {s['episodes_per_s_vec2_prefetch']:.2f} async x2 with prefetch "
        f"(x{s['speedup_prefetch']:.2f}); {s['episodes_per_s_apart2']:.2f} two envs apart in two processes "
        f"(x{s['speedup_apart']:.2f}: the machine's ceiling now)"
    )


def _plot(path: Path, curve, rates, n: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2))
    x, y = zip(*curve, strict=True)
    ax.plot(x, y, "o-", label="bandit (learned from outcomes)")
    ax.axhline(rates["map"], color="tab:green", ls="--", label=f"MAP (knowledge base) {rates['map']:.2f}")
    ax.axhline(rates["random"], color="tab:red", ls=":", label=f"random {rates['random']:.2f}")
    ax.set_xlabel("training episodes (variants 0, 1)")
    ax.set_ylabel(f"task-correct, {n} unseen episodes")
    ax.set_ylim(0, 1)
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(run_script(main))
