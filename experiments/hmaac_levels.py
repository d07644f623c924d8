"""Which of HMaAC's two levels holds a trained run back.

    python experiments/hmaac_levels.py runs/<name>                 # the newest checkpoint
    python experiments/hmaac_levels.py runs/<name> --step 180000 --episodes 32

For each seed of the run, on the same fresh episodes (`common.score_returns`
with one key per seed, as the learning tests score), it prints the
normalised score (0 the uniform random policy, 1 the task's scripted
controller) of:

- `learned`: the greedy hierarchy as trained;
- `fixed`: the learned low level with the high level replaced by a fixed
  assignment, agent i to sub-task i mod S (on navigation, robot i to
  landmark i: the scripted controller's assignment).

And how spread the greedy high level's assignment is: the mean number of
distinct sub-tasks its argmax gives the agents on reset states, of
min(A, S). Where `fixed` scores well above `learned`, the low level can
reach goals the high level does not hand out; where the spread is near 1,
the high level sends every agent to one sub-task.
"""

from __future__ import annotations

import argparse
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import eval as eval_script  # noqa: E402
from algorithms import common  # noqa: E402


class FixedAssignment:
    """HMaAC's learned low level under a fixed assignment, agent i to sub-task
    i mod S, with the `policy_init`/`act` interface of the learners."""

    def __init__(self, learner):
        self.learner = learner
        self.subtask = jnp.arange(learner.n, dtype=jnp.int32) % learner.s

    def policy_init(self, params, env_state, key):
        return self.learner.policy_init(params, env_state, key)

    def act(self, params, carry, env_state, key, greedy):
        actions, _ = self.learner._low_act(params.low_actor, env_state, self.subtask, key, greedy)
        return actions, carry


def assignment_spread(learner, params, env, key: jax.Array, states: int) -> jax.Array:
    """`[]` mean number of distinct sub-tasks the greedy high level assigns the
    agents on `states` reset states."""

    def one(k):
        s = env.reset(k)
        logits = learner.high_actor.apply(params.high_actor, learner._high_actor_in(env.global_state(s)))
        return (jax.nn.one_hot(logits.argmax(-1), learner.s).sum(0) > 0).sum()

    return jax.vmap(one)(jax.random.split(key, states)).mean()


def levels(learner, params, env, key: jax.Array, episodes: int) -> dict[str, jax.Array]:
    """For one seed: `{"learned", "fixed"}` normalised scores on the same
    episodes and the greedy assignment's `"spread"`. Jittable; vmap over seeds."""
    k_score, k_spread = jax.random.split(key)
    return {
        "learned": common.score_returns(learner, params, env, k_score, episodes)["normalised_score"],
        "fixed": common.score_returns(FixedAssignment(learner), params, env, k_score, episodes)["normalised_score"],
        "spread": assignment_spread(learner, params, env, k_spread, episodes),
    }


def main(argv=None) -> dict[str, np.ndarray]:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run_dir")
    p.add_argument("--step", type=int, help="env steps of the checkpoint (default: the newest)")
    p.add_argument("--episodes", type=int, default=32, help="episodes (and reset states) per seed")
    p.add_argument("--key", type=int, default=123, help="seed of the episodes' keys")
    args = p.parse_args(argv)
    cfg, _, learner, env, runner, iteration = eval_script.load(args.run_dir, step=args.step)
    if cfg.algo != "hmaac" or learner.config.flat:
        p.error(f"run_dir: {args.run_dir} is not a hierarchical HMaAC run (algo {cfg.algo})")
    seeds = list(cfg.seeds or (cfg.seed,))
    params = jax.vmap(learner.policy_params)(runner)
    keys = jax.random.split(jax.random.key(args.key), len(seeds))
    out = jax.jit(jax.vmap(lambda q, k: levels(learner, q, env, k, args.episodes)))(params, keys)
    out = {k: np.asarray(v) for k, v in out.items()}
    steps = iteration * learner.steps_per_iteration
    print(f"{cfg.task}, {steps} env steps per seed, {args.episodes} episodes per seed")
    print(f"seed     learned   fixed    spread (of {min(learner.n, learner.s)})")
    for i, s in enumerate(seeds):
        print(f"{s:<8} {out['learned'][i]:7.3f} {out['fixed'][i]:7.3f} {out['spread'][i]:8.2f}")
    print(f"mean     {out['learned'].mean():7.3f} {out['fixed'].mean():7.3f} {out['spread'].mean():8.2f}")
    return out


if __name__ == "__main__":
    main()
