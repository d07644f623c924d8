"""The interface every learner implements, so `train.py` and `eval.py` drive
all of them the same way (after PureJaxRL's `make_train`, split in steps so
the host can log, checkpoint and resume between chunks):

    learner = module.make_learner(config, env)      # env: a MultiAgentEnv
    runner = learner.init(key)                      # a pytree: params, opt states,
                                                    # buffers, env states, key
    runner, metrics = learner.iterate(runner)       # one iteration: collect
                                                    # `steps_per_iteration` env steps
                                                    # (summed over the env batch)
                                                    # and update; pure, jittable
    params = learner.policy_params(runner)
    carry = learner.policy_init(params, env_state, key)          # unbatched env state
    actions, carry = learner.act(params, carry, env_state, key, greedy)

`iterate` returns scalar metrics (dict of [] arrays); `train.py` scans it with
`jax.lax.scan` in chunks. `policy_init`/`act` work on one unbatched env state
and are vmapped by the caller; `carry` holds whatever a policy needs between
steps (the current sub-tasks of a hierarchical policy, a recurrent state),
and is an empty dict for memoryless policies.
"""

from __future__ import annotations

from typing import Any, Protocol

import jax


class Learner(Protocol):
    config: Any
    env: Any
    steps_per_iteration: int

    def init(self, key: jax.Array) -> Any: ...

    def iterate(self, runner: Any) -> tuple[Any, dict[str, jax.Array]]: ...

    def policy_params(self, runner: Any) -> Any: ...

    def policy_init(self, params: Any, env_state: Any, key: jax.Array) -> Any: ...

    def act(self, params: Any, carry: Any, env_state: Any, key: jax.Array, greedy: bool) -> tuple[jax.Array, Any]: ...
