"""How fast can an update-bound learner train on this machine at all? Each
learner's gradient step against the machine's own matrix-product rate.

    python benchmarks/update_limit.py                          # maac, qmix, rps, hmaac on navigation-6, 5 seeds
    python benchmarks/update_limit.py --algos maac --tasks navigation-6 foraging-10

Per (algo, task), at the learner's default `Config` with `--seeds` seeds
vmapped (as train.py runs them), after `--warmup-iterations` iterations of
training (so the replay holds data and updates have started):

- update GFLOP: XLA's cost analysis of one compiled gradient step of all
  seeds (`experiments/update_time.py`'s `UPDATE_STEPS`: batch sampling,
  loss, gradients, optimiser, targets; no loop inside, so the count is
  whole);
- update ms: the median of `--trials` timed `lax.scan`s of `--repeats` such
  steps, per step;
- the machine's rate: the median GFLOP/s of a float32 product `[rows, 128] x
  [128, 128]`, rows = the update's batch times agents times seeds (the
  widest layer shape these learners share), timed the same way;
- the bare env's steps/s at the learner's batch (all seeds), random actions,
  as `benchmarks/train_speed.py` times it;
- the ceiling on train.py's ratio to the bare env if collection cost
  nothing but the env and the updates ran at the product's rate:
  `1 / (1 + env_sps * update_s_at_peak * updates_per_env_step)`.

A ceiling below 0.5 says that no implementation of that update at that
update ratio reaches `train_speed.py`'s 0.5 target on this machine; only
fewer or cheaper updates (a learning change) or faster hardware would.
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys

import tyro

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@dataclasses.dataclass(frozen=True)
class Args:
    algos: tuple[str, ...] = ("maac", "qmix", "rps", "hmaac")
    """Learners to measure (those with an update step in experiments/update_time.py)."""
    tasks: tuple[str, ...] = ("navigation-6",)
    seeds: int = 5
    warmup_iterations: int = 80
    repeats: int = 10
    trials: int = 5
    backend: str = "native"


def measure(algo: str, task: str, a: Args) -> dict:
    import jax
    import jax.numpy as jnp

    import algorithms
    from algorithms import common
    from benchmarks import train_speed
    from experiments import update_time
    from mamujoco_tasks import registry

    env = registry.make(task, backend=a.backend)
    learner = algorithms.get(algo).make_learner(algorithms.get(algo).Config(), env)
    runner = jax.jit(jax.vmap(learner.init))(common.seed_keys(list(range(a.seeds)))[0])
    runner, _ = common.chunk_runner(learner)(runner, a.warmup_iterations)
    update, per_iteration = update_time.UPDATE_STEPS[algo](learner)
    keys = jax.random.split(jax.random.key(0), a.seeds)
    step = jax.vmap(update)
    flops = jax.jit(step).lower(runner, keys).compile().cost_analysis()["flops"]

    def scan(r, k):
        return jax.lax.scan(lambda c, kk: (step(c, jax.random.split(kk, a.seeds))[0], None), r, k)[0]

    scan_keys = jax.random.split(jax.random.key(1), a.repeats)
    update_s = update_time.median_time(jax.jit(scan), (runner, scan_keys), a.trials)
    update_s /= a.repeats

    rows = learner.config.batch_size * env.num_agents * a.seeds
    x, w = jnp.ones((rows, 128)), jnp.ones((128, 128)) / 128
    prod = jax.jit(lambda x, w: jax.lax.fori_loop(0, a.repeats, lambda _, y: y @ w, x))
    peak = 2.0 * rows * 128 * 128 * a.repeats / update_time.median_time(prod, (x, w), a.trials)

    num_envs = learner.config.num_envs * a.seeds
    n_steps = max(1, math.ceil(4000 / num_envs))
    env_scan, state = train_speed.bare_env_scan(env, num_envs, n_steps)
    env_sps = n_steps * num_envs / update_time.median_time(env_scan, (state, jax.random.key(3)), a.trials)

    updates_per_env_step = per_iteration / (learner.steps_per_iteration * a.seeds)  # all seeds' updates at once
    at_peak = flops / peak
    ceiling = lambda s: 1.0 / (1.0 + env_sps * s * updates_per_env_step)
    return {
        "algo": algo,
        "task": task,
        "update_gflop": flops / 1e9,
        "update_ms": 1e3 * update_s,
        "achieved": flops / update_s / 1e9,
        "peak": peak / 1e9,
        "env_sps": env_sps,
        "env_steps_per_update": 1.0 / (updates_per_env_step * a.seeds),
        "ceiling_measured": ceiling(update_s),
        "ceiling_peak": ceiling(at_peak),
    }


def table(rows: list[dict], seeds: int) -> str:
    cols = [
        "algo",
        "task",
        f"update GFLOP ({seeds} seeds)",
        "update ms",
        "update GFLOP/s",
        "product GFLOP/s",
        "env steps per update, per seed",
        "bare env steps/s",
        "ratio ceiling, updates as timed",
        "ratio ceiling, updates at the product's rate",
    ]
    lines = ["| " + " | ".join(cols) + " |", "|" + " --- |" * len(cols)]
    for r in rows:
        lines.append(
            f"| {r['algo']} | {r['task']} | {r['update_gflop']:.2f} | {r['update_ms']:.1f} | {r['achieved']:.0f} | "
            f"{r['peak']:.0f} | {r['env_steps_per_update']:.0f} | {r['env_sps']:,.0f} | "
            f"{r['ceiling_measured']:.2f} | {r['ceiling_peak']:.2f} |"
        )
    return "\n".join(lines)


def main(a: Args) -> None:
    sys.path.insert(0, ROOT)
    from experiments import update_time

    for algo in a.algos:
        if algo not in update_time.UPDATE_STEPS:
            known = sorted(update_time.UPDATE_STEPS)
            raise SystemExit(f"error: algos: no update step known for {algo!r} (known: {known})")
    rows = []
    for task in a.tasks:
        for algo in a.algos:
            rows.append(measure(algo, task, a))
            print(table(rows[-1:], a.seeds).splitlines()[-1], flush=True)
    print(table(rows, a.seeds))


if __name__ == "__main__":
    main(tyro.cli(Args))
