"""A learning probe: train one algorithm on one task, seeds vmapped, and print
the greedy curve at equal env steps with the normalised score of each seed.

    python experiments/probe.py hmaac navigation-2 200000 updates_per_iteration=10
    python experiments/probe.py iql navigation-2 200000 --seeds 0 1 2 3 4 --points 4

Every `steps / points` env steps, each seed's greedy policy plays `--episodes`
fresh episodes, and the uniform random policy and the task's scripted
controller play the same ones (`common.score_returns`): the line shows the
greedy return summed over agents per seed, and the normalised score (0
random, 1 scripted), its mean and its worst seed. `key=value` pairs override
fields of the algorithm's Config (values are Python literals, else strings).
The curves in experiments/LEARNING.md were made with it.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import jax
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import algorithms  # noqa: E402
from algorithms import common  # noqa: E402
from mamujoco_tasks import registry  # noqa: E402


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("algo", choices=sorted(algorithms.ALGORITHMS))
    p.add_argument("task")
    p.add_argument("steps", type=int, help="env steps per seed")
    p.add_argument("overrides", nargs="*", help="Config field=value pairs")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    p.add_argument("--points", type=int, default=4, help="evaluations along the run")
    p.add_argument("--episodes", type=int, default=32, help="evaluation episodes per seed and point")
    args = p.parse_args(argv)
    try:
        overrides = algorithms.parse_overrides(args.overrides)
    except ValueError as e:
        p.error(str(e))

    env = registry.make(args.task, backend="native")
    module = algorithms.get(args.algo)
    learner = module.make_learner(module.Config(**overrides), env)
    init_keys, eval_keys = common.seed_keys(args.seeds)
    run = common.chunk_runner(learner)
    score = jax.jit(jax.vmap(lambda prm, k: common.score_returns(learner, prm, env, k, args.episodes)))
    per_point = max(1, -(-args.steps // learner.steps_per_iteration) // args.points)
    print(f"{args.algo} on {registry.resolve(args.task)}, seeds {args.seeds}, overrides {overrides}")
    t0 = time.perf_counter()
    runner = jax.jit(jax.vmap(learner.init))(init_keys)
    for point in range(1, args.points + 1):
        runner, _ = run(runner, per_point)
        out = {k: np.asarray(v) for k, v in score(learner.policy_params(runner), eval_keys).items()}
        s = out["normalised_score"]
        print(
            f"{point * per_point * learner.steps_per_iteration:>9,d} env steps {time.perf_counter() - t0:6.0f} s | "
            f"greedy {np.round(out['return'], 1)} | score {np.round(s, 2)} mean {s.mean():.2f} worst {s.min():.2f}"
            f" | random {out['random_return'].mean():.1f} scripted {out['scripted_return'].mean():.1f}",
            flush=True,
        )


if __name__ == "__main__":
    main()
