"""Every task family jits reset and step with the right shapes and no NaN
(the smallest scene and a mid-size one of each registered family)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mamujoco_tasks as mt


def _scenes():
    names = ["navigation-2", "navigation-6", "coverage-2x2", "coverage-4x5", "foraging-2", "foraging-6"]
    names += ["navigation-paper-2", "navigation-hetero-3", "foraging-hetero-3", "foraging-small-2"]
    return [pytest.param(name, id=name) for name in names]


@pytest.mark.parametrize("name", _scenes())
def test_reset_and_step_shapes(name):
    env = mt.make(name, backend="native")
    a = env.num_agents
    state = jax.jit(env.reset)(jax.random.key(0))
    assert state.obs.shape == (a, env.observation_size)
    assert state.reward.shape == (a,)
    assert env.global_state(state).shape == (env.global_state_size,)

    def body(s, k):
        s = env.step(s, jax.random.randint(k, (a,), 0, env.action_size))
        return s, (s.obs, s.reward)

    keys = jax.random.split(jax.random.key(1), 30)
    state, (obs, rew) = jax.jit(lambda s: jax.lax.scan(body, s, keys))(state)
    assert obs.shape == (30, a, env.observation_size)
    assert np.all(np.isfinite(obs)) and np.all(np.isfinite(rew))
    assert int(state.step_count) == 30
    assert not bool(state.info["physics_failure"])
    for k, v in state.metrics.items():
        assert jnp.shape(v) == (), k
        assert np.isfinite(v), k
