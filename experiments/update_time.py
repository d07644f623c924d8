"""Policy-update time of a trained learner, timed apart from env stepping
and evaluation (the measure of the paper's Fig. 12).

What is timed, per seed of a finished run: the learner's gradient-update
step on the run's own final runner (its replay buffer filled by training,
R-PS past its pre-training), alone, jitted, as a `lax.scan` of `repeats`
updates so that dispatch overhead is spread out; the median of `trials`
timed scans after one compiling call. Per iteration a learner does
`updates_per_iteration` such updates; R-PS also re-assigns roles (VAE
latents and K-means) every `role_interval` iterations, which is timed the
same way and amortised. The result is seconds of updating per 1000 env
steps of training:

    (updates_per_iteration * t_update + t_assign / role_interval) * 1000 / steps_per_iteration

Env stepping, replay insertion, exploration and evaluation are not in it.
The wall clock of a shared machine moves with its load: compare
algorithms measured in one grid, not across days.

Learners share no update-step interface, so `UPDATE_STEPS` names each
one's; an algorithm without an entry is not run by an update-time preset
(its status says so) and an error here (never a NaN in a figure).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

import jax
import numpy as np

from algorithms import common


def _qmix_family(learner) -> tuple[Callable, int]:
    # QMIX and R-PS: `_update(runner, key) -> (runner, metrics)`, called
    # `updates_per_iteration` times per iteration by `qmix.update_phase`.
    return learner._update, learner.config.updates_per_iteration


def _maac(learner) -> tuple[Callable, int]:
    # MAAC: `update(params, target, critic_opt, policy_opt, batch, key)`, on a
    # batch sampled as its `iterate` samples one (sampling is in QMIX's `_update` too).
    from algorithms import replay

    def step(runner, key):
        k_sample, k_loss = jax.random.split(key)
        batch = replay.sample(runner.buffer, k_sample, learner.config.batch_size)
        params, target, critic_opt, policy_opt, metrics = learner.update(
            runner.params, runner.target_params, runner.critic_opt, runner.policy_opt, batch, k_loss
        )
        runner = runner.replace(params=params, target_params=target, critic_opt=critic_opt, policy_opt=policy_opt)
        return runner, metrics

    return step, learner.config.updates_per_iteration


def _hmaac(learner) -> tuple[Callable, int]:
    # HMaAC: one high-level and one low-level update, each on its own sampled
    # batch, as one step of `iterate`'s two update scans (the high level's
    # skipped with `flat`); iterate runs as many of each per iteration.
    from algorithms import replay

    cfg = learner.config
    if not cfg.flat and cfg.high_updates_per_iteration != cfg.updates_per_iteration:
        raise ValueError(
            "update time: hmaac's high_updates_per_iteration and updates_per_iteration differ "
            f"({cfg.high_updates_per_iteration}, {cfg.updates_per_iteration}); one step times one of each"
        )

    def step(runner, key):
        k_hs, k_hu, k_ls = jax.random.split(key, 3)
        params, opt = runner.params, runner.opt
        if not cfg.flat:
            batch = replay.sample(runner.high_buffer, k_hs, cfg.batch_size)
            params, opt, _ = learner._high_update(params, opt, batch, k_hu)
        params, opt, metrics = learner._low_update(params, opt, replay.sample(runner.low_buffer, k_ls, cfg.batch_size))
        return runner.replace(params=params, opt=opt), metrics

    return step, cfg.updates_per_iteration


UPDATE_STEPS: dict[str, Callable[[Any], tuple[Callable, int]]] = {
    "qmix": _qmix_family,
    "rps": _qmix_family,
    "maac": _maac,
    "hmaac": _hmaac,
}
"""algo -> (learner -> (update(runner, key) -> (runner, metrics), updates per iteration))."""

PERIODIC_STEPS: dict[str, Callable[[Any], tuple[Callable, int]]] = {
    "rps": lambda learner: (learner._assign_roles, learner.config.role_interval),
}
"""algo -> (learner -> (step(runner) -> runner, iterations between calls)): work
done every few iterations besides the gradient steps (R-PS's role assignment)."""


def median_time(fn: Callable, args: tuple, trials: int) -> float:
    """Median seconds of `trials` calls of `fn(*args)` after one compiling call."""
    jax.block_until_ready(fn(*args))  # compiles
    times = []
    for _ in range(trials):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def seconds_per_1000_steps(algo: str, learner, runner: Any, repeats: int = 20, trials: int = 3) -> float:
    """Policy-update seconds per 1000 env steps of `learner` (one seed's
    unbatched `runner`); see the module docstring. Raises ValueError for an
    algorithm without an entry in `UPDATE_STEPS`, RuntimeError for a
    non-finite result."""
    if algo not in UPDATE_STEPS:
        raise ValueError(f"update time: no update step known for algo {algo!r} (known: {sorted(UPDATE_STEPS)})")
    update, per_iteration = UPDATE_STEPS[algo](learner)

    def scan_updates(r, keys):
        return jax.lax.scan(lambda c, k: update(c, k), r, keys)[0]

    keys = jax.random.split(jax.random.key(0), repeats)
    t_update = median_time(jax.jit(scan_updates), (runner, keys), trials) / repeats
    per_iter = per_iteration * t_update
    if algo in PERIODIC_STEPS:
        step, every = PERIODIC_STEPS[algo](learner)
        per_iter += median_time(jax.jit(step), (runner,), trials) / every
    out = per_iter * 1000.0 / learner.steps_per_iteration
    if not math.isfinite(out) or out <= 0:
        raise RuntimeError(f"update time of {algo}: measured {out!r} s per 1000 env steps")
    return out


def per_seed(algo: str, learner, runner: Any, seeds: tuple[int, ...], **kw) -> list[float]:
    """`seconds_per_1000_steps` of each seed of a seed-vmapped runner."""
    return [seconds_per_1000_steps(algo, learner, common.seed_slice(runner, i), **kw) for i in range(len(seeds))]
