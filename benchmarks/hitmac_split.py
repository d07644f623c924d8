"""Where one HiT-MAC iteration's time goes: the bare env, the rollout's
networks and book-keeping, and the updates.

    python benchmarks/hitmac_split.py                      # coverage-4x5, 5 seeds, the default Config
    python benchmarks/hitmac_split.py --task coverage-2x5 --seeds 1

Three jitted functions, each vmapped over `--seeds` seeds as train.py runs
them, each the median of `--trials` timed calls after a compiling one:
`iterate` (rollout and updates), the rollout alone (`iterate`'s scan of
coordinator decisions, each with its executor steps, outside stage 1's
pre-training), and the bare batched env for as many env steps with uniform
random actions. updates = iterate - rollout; the rollout's networks =
rollout - bare env. The last line is the most train.py's ratio to the bare
env could be with the rollout's networks free.
"""

from __future__ import annotations

import dataclasses
import os
import sys

import tyro

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@dataclasses.dataclass(frozen=True)
class Args:
    task: str = "coverage-4x5"
    seeds: int = 5
    trials: int = 7
    backend: str = "native"


def main(a: Args) -> None:
    sys.path.insert(0, ROOT)
    import jax
    import jax.numpy as jnp

    from algorithms import common, hitmac
    from benchmarks import train_speed
    from experiments import update_time
    from mamujoco_tasks import registry

    env = registry.make(a.task, backend=a.backend)
    learner = hitmac.make_learner(hitmac.Config(), env)
    cfg = learner.config
    runner = jax.jit(jax.vmap(learner.init))(common.seed_keys(list(range(a.seeds)))[0])

    def rollout(r):
        k_roll = jax.random.split(r.key)[1]
        decide = lambda c, k: learner._decision(r.params, c, k, jnp.array(False))
        return jax.lax.scan(decide, r.env_state, jax.random.split(k_roll, cfg.decisions_per_iteration))

    steps = learner.steps_per_iteration // cfg.num_envs
    bare, bare_state = train_speed.bare_env_scan(env, cfg.num_envs * a.seeds, steps)
    t_iterate = update_time.median_time(jax.jit(jax.vmap(learner.iterate)), (runner,), a.trials)
    t_rollout = update_time.median_time(jax.jit(jax.vmap(rollout)), (runner,), a.trials)
    t_env = update_time.median_time(bare, (bare_state, jax.random.key(2)), a.trials)
    print(f"hitmac on {a.task}: {a.seeds} seeds x {cfg.num_envs} envs x {steps} env steps per iteration")
    print("| part | ms per iteration | share |")
    print("| --- | --- | --- |")
    for name, t in (
        ("bare env", t_env),
        ("rollout's networks and book-keeping", t_rollout - t_env),
        ("updates (coordinator, executors)", t_iterate - t_rollout),
        ("iterate", t_iterate),
    ):
        print(f"| {name} | {1e3 * t:.1f} | {t / t_iterate:.2f} |")
    free = t_env / (t_iterate - t_rollout + t_env)
    print(f"ratio to the bare env {t_env / t_iterate:.2f}; with the rollout's networks free {free:.2f}")


if __name__ == "__main__":
    main(tyro.cli(Args))
