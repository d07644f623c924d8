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

And, on reset states, how spread the greedy high level's assignment is
(the mean number of distinct sub-tasks its argmax gives the agents, of
min(A, S)) and what its critic says about it: with the others held at that
assignment, the range of agent i's value over its own sub-tasks (the
smaller of the twin critics, `Q range`), and how often agent i's greedy
pick is that value's argmax (`follows Q`). Where `fixed` scores well above
`learned`, the low level can reach goals the high level does not hand out;
where the spread is near 1, the high level sends every agent to one
sub-task; where the actor does not follow its critic and the range is
small next to the critic's TD error (train.csv, `train/high_critic_loss`),
the critic does not tell the sub-tasks apart.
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


def high_level_on_resets(learner, runner, env, key: jax.Array, states: int) -> dict[str, jax.Array]:
    """On `states` reset states, means of: `"spread"`, the distinct sub-tasks the
    greedy high level assigns the agents; `"q_range"`, max - min over agent i's
    own sub-tasks of the smaller twin critic, the others at the greedy assignment;
    `"follows_q"`, the fraction of agents whose greedy pick is that critic's argmax."""
    params = runner.params

    def one(k):
        hstate = learner._high_state(env.reset(k))
        pick = learner.high_actor.apply(params.high_actor, learner._high_actor_in(hstate)).argmax(-1)
        q = learner._twin(params.high_critic, learner._high_critic_in(hstate, pick)).min(0)  # [A, S]
        return {
            "spread": (jax.nn.one_hot(pick, learner.s).sum(0) > 0).sum().astype(jnp.float32),
            "q_range": (q.max(-1) - q.min(-1)).mean(),
            "follows_q": (pick == q.argmax(-1)).mean(),
        }

    return jax.tree.map(jnp.mean, jax.vmap(one)(jax.random.split(key, states)))


def levels(learner, runner, env, key: jax.Array, episodes: int) -> dict[str, jax.Array]:
    """For one seed's runner: `{"learned", "fixed"}` normalised scores on the
    same episodes, and `high_level_on_resets` on as many reset states.
    Jittable; vmap over seeds."""
    k_score, k_resets = jax.random.split(key)
    params = learner.policy_params(runner)
    return {
        "learned": common.score_returns(learner, params, env, k_score, episodes)["normalised_score"],
        "fixed": common.score_returns(FixedAssignment(learner), params, env, k_score, episodes)["normalised_score"],
        **high_level_on_resets(learner, runner, env, k_resets, episodes),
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
    keys = jax.random.split(jax.random.key(args.key), len(seeds))
    out = jax.jit(jax.vmap(lambda r, k: levels(learner, r, env, k, args.episodes)))(runner, keys)
    out = {k: np.asarray(v) for k, v in out.items()}
    steps = iteration * learner.steps_per_iteration
    print(f"{cfg.task}, {steps} env steps per seed, {args.episodes} episodes (and reset states) per seed")
    print(f"seed     learned   fixed  spread (of {min(learner.n, learner.s)})  Q range  follows Q")
    for label, row in [*((str(s), {k: v[i] for k, v in out.items()}) for i, s in enumerate(seeds)), ("mean", None)]:
        row = row or {k: v.mean() for k, v in out.items()}
        print(
            f"{label:<8} {row['learned']:7.3f} {row['fixed']:7.3f} {row['spread']:13.2f} "
            f"{row['q_range']:8.2f} {row['follows_q']:10.2f}"
        )
    return out


if __name__ == "__main__":
    main()
