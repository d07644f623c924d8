"""Time to a competent policy: wall-clock seconds of training until the mean
normalised score over seeds first reaches a threshold.

    python benchmarks/time_to_competence.py --algos iql hmaac --task navigation-2 --threshold 0.7 --budget 400000
    python benchmarks/time_to_competence.py --algos rps --task foraging-small-2 --threshold 0.5
    python benchmarks/time_to_competence.py --algos iql --config num_envs=64 updates_per_iteration=16

Env steps per second alone can be bought with too few updates; this is what
a user waits for. Each learner trains `--seeds` vmapped (its default Config,
`train.py`'s chunked scan), and every `--every` env steps each seed's greedy
policy is scored on `--episodes` episodes against the uniform random policy
(0) and the task's scripted controller (1), all on the same episodes
(`common.score_returns`). Only training time counts: compilation (the first
chunk is run once untimed beforehand, on a copy) and the evaluations are left
out. Each row also gives the training env-steps/s (summed over seeds) and the
bare batched env's rate at the learner's batch, measured in the same run.
"""

from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass, field

import jax
import numpy as np
import tyro

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import algorithms  # noqa: E402
from algorithms import common  # noqa: E402
from mamujoco_tasks import registry, wrappers  # noqa: E402


@dataclass(frozen=True)
class Args:
    algos: tuple[str, ...] = ("iql",)
    """Learners, keys of algorithms.ALGORITHMS, each with its default Config."""
    task: str = "navigation-2"
    threshold: float = 0.7
    """Mean normalised score over seeds that counts as competent."""
    budget: int = 400_000
    """Env steps per seed before giving up."""
    every: int = 25_000
    """Env steps per seed between evaluations."""
    seeds: tuple[int, ...] = field(default=(0, 1, 2, 3, 4))
    episodes: int = 32
    config: tuple[str, ...] = ()
    """Config overrides `field=value` (Python literals, else strings) for every learner in `--algos`."""


def overrides(items: tuple[str, ...]) -> dict:
    try:
        return algorithms.parse_overrides(items)
    except ValueError as e:
        raise SystemExit(f"--config: {e}") from None


def bare_rate(env, num_envs: int, seeds: int) -> float:
    """Env steps/s of the batched env alone, random actions, batch num_envs x seeds."""
    benv = wrappers.batched(env, num_envs * seeds)
    shape = (num_envs * seeds, env.num_agents)

    def run(state, key):
        def body(s, k):
            return benv.step(s, jax.random.randint(k, shape, 0, env.action_size)), None

        return jax.lax.scan(body, state, jax.random.split(key, 20))[0]

    run = jax.jit(run)
    state = jax.block_until_ready(run(benv.reset(jax.random.key(0)), jax.random.key(1)))
    t0 = time.perf_counter()
    jax.block_until_ready(run(state, jax.random.key(2)))
    return 20 * num_envs * seeds / (time.perf_counter() - t0)


def measure(algo: str, a: Args) -> dict:
    env = registry.make(a.task, backend="native")
    module = algorithms.get(algo)
    learner = module.make_learner(module.Config(**overrides(a.config)), env)
    init_keys, eval_keys = common.seed_keys(a.seeds)
    run = common.chunk_runner(learner)
    score = jax.jit(jax.vmap(lambda p, k: common.score_returns(learner, p, env, k, a.episodes)))
    per = max(1, a.every // learner.steps_per_iteration)
    runner = jax.jit(jax.vmap(learner.init))(init_keys)
    jax.block_until_ready(run(runner, per))  # compile, untimed, on a copy
    trained, steps, curve, reached = 0.0, 0, [], None
    spi = learner.steps_per_iteration
    while steps < a.budget:
        n = min(per, -(-(a.budget - steps) // spi))  # the last chunk stops at the budget
        t0 = time.perf_counter()
        runner, _ = jax.block_until_ready(run(runner, n, per))  # a shorter chunk in the same program
        trained += time.perf_counter() - t0
        steps += n * spi
        s = np.asarray(score(learner.policy_params(runner), eval_keys)["normalised_score"])
        curve.append((steps, trained, float(s.mean()), float(s.min())))
        print(f"  {algo}: {steps:,} env steps, {trained:.0f} s, score {s.mean():.2f} (worst {s.min():.2f})", flush=True)
        if s.mean() >= a.threshold:
            reached = (steps, trained)
            break
    return {
        "reached": reached,
        "curve": curve,
        "train_sps": steps * len(a.seeds) / trained,
        "bare_sps": bare_rate(env, getattr(learner.config, "num_envs", 16), len(a.seeds)),
    }


def main(a: Args) -> None:
    print(f"# {' '.join(sys.argv)}")
    print(f"# {time.strftime('%Y-%m-%d %H:%M')}, load {os.getloadavg()[0]:.1f}, {registry.resolve(a.task)}")
    print(f"# Config overrides: {overrides(a.config) or 'none'}")
    rows = [(algo, measure(algo, a)) for algo in a.algos]
    head = f"time to mean score {a.threshold} | env steps | best score (worst seed) | train env-steps/s"
    print(f"\n| algo | {head} | bare env-steps/s |")
    print("|---|---|---|---|---|---|")
    for algo, r in rows:
        best = max(r["curve"], key=lambda c: c[2])
        when = f"{r['reached'][1]:.0f} s" if r["reached"] else f"not reached in {r['curve'][-1][1]:.0f} s"
        steps = f"{r['reached'][0]:,}" if r["reached"] else f"> {r['curve'][-1][0]:,}"
        print(
            f"| {algo} | {when} | {steps} | {best[2]:.2f} ({best[3]:.2f}) at {best[0]:,} | "
            f"{r['train_sps']:,.0f} | {r['bare_sps']:,.0f} |"
        )
    print(f"# load at end {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main(tyro.cli(Args))
