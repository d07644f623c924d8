"""The learning tests' shared measure: train seeds vmapped in one train.py
run, then score each seed's greedy policy on fresh episodes against the
uniform random policy (0) and the task's scripted controller (1), all three
on the same episodes (`common.score_returns`)."""

from __future__ import annotations

import time

import jax
import numpy as np
import pytest

import train
from algorithms import common

FRESH = 10**6
"""Folded into each seed's evaluation key: episodes no train.py evaluation played."""

SEEDS = (0, 1, 2, 3, 4)
"""The first seed set of every learning test, fixed before the first run."""
SECOND_SEEDS = (918392, 585097, 532485, 905023, 473402)
"""The check on seeds nobody picked: `np.random.default_rng(20261214).integers(100, 10**6, 5)`,
drawn once (the date the rule was written) before any learner ran on them."""
BOTH_SEED_SETS = pytest.mark.parametrize("seeds", [SEEDS, SECOND_SEEDS], ids=["seeds-0-4", "second-seeds"])
"""A learning test's `seeds` argument: each test runs once on each set."""


def train_and_score(algo: str, algo_cfg, task: str, steps: int, seeds, runs_dir, episodes: int = 64) -> dict:
    """`{"return", "random_return", "scripted_return", "normalised_score"}` as
    `[S]` arrays, and `"wall"`, train.py's seconds."""
    cfg = train.TrainConfig(
        task=task,
        algo=algo,
        seeds=tuple(seeds),
        total_steps=steps,
        backend="native",
        eval_every=0,
        eval_episodes=8,
        checkpoint_every=0,
        log_every=max(steps // 10, 1),
        runs_dir=str(runs_dir),
        run_name="learn",
        progress=False,
    )
    t0 = time.perf_counter()
    result = train.main(cfg, algo_cfg)
    wall = time.perf_counter() - t0
    learner, env = result.learner, result.learner.env
    _, eval_keys = common.seed_keys(seeds)
    keys = jax.vmap(jax.random.fold_in, in_axes=(0, None))(eval_keys, FRESH)
    score = jax.jit(jax.vmap(lambda p, k: common.score_returns(learner, p, env, k, episodes)))
    out = {k: np.asarray(v) for k, v in score(learner.policy_params(result.runner), keys).items()}
    s = out["normalised_score"]
    print(
        f"{algo} on {task}, seeds {list(seeds)} x {steps:,} env steps, train.py {wall:.0f} s\n"
        f"  greedy   {np.round(out['return'], 1)}\n  random   {np.round(out['random_return'], 1)}\n"
        f"  scripted {np.round(out['scripted_return'], 1)}\n"
        f"  score    {np.round(s, 3)} mean {s.mean():.3f} worst seed {seeds[int(np.argmin(s))]} ({s.min():.3f})"
    )
    return {**out, "wall": wall}
