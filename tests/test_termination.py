"""Termination vs truncation, per family: the time limit truncates only; a
physics blow-up terminates that episode only, flagged in info, while the
rest of the batch steps on untouched; AutoResetWrapper keeps the two apart
and each batch member's episode clock its own."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mamujoco_tasks as mt
from mamujoco_tasks import wrappers

SMALLEST = ["navigation-2", "coverage-2x1", "foraging-2"]
BATCH, LIMIT, BAD = 3, 3, 1  # three envs, a 3-step time limit, member 1 blows up


class Rig:
    """A batch of one task with a short time limit, plain and auto-reset."""

    def __init__(self, task):
        self.env = mt.make(task, backend="native", episode_length=LIMIT)
        self.auto = wrappers.AutoResetWrapper(self.env)
        self.step = jax.jit(jax.vmap(self.env.step))
        self.auto_step = jax.jit(jax.vmap(self.auto.step))
        keys = jax.random.split(jax.random.key(0), BATCH)
        self.states = jax.vmap(self.env.reset)(keys)
        self.auto_states = jax.vmap(self.auto.reset)(keys)
        n = self.env.num_agents
        self.actions = jax.random.randint(jax.random.key(1), (LIMIT, BATCH, n), 0, self.env.action_size)


def blow_up(states):
    """Member BAD gets an absurd velocity (1e6 on every dof)."""
    qvel = states.physics.qvel.at[BAD].set(1e6)
    return states.replace(physics=states.physics.replace(qvel=qvel))


@pytest.fixture(scope="module", params=SMALLEST)
def rig(request):
    return Rig(request.param)


def test_time_limit_truncates_only(rig):
    s = rig.states
    for t in range(LIMIT):
        s = rig.step(s, rig.actions[t])
        last = t == LIMIT - 1
        np.testing.assert_array_equal(s.truncated, np.full(BATCH, last))
        np.testing.assert_array_equal(s.terminated, np.zeros(BATCH, bool))
        np.testing.assert_array_equal(s.info["physics_failure"], np.zeros(BATCH, bool))


def test_blow_up_ends_only_that_episode(rig):
    good = rig.step(rig.states, rig.actions[0])
    bad_in = blow_up(rig.states)
    bad = rig.step(bad_in, rig.actions[0])
    hit = np.arange(BATCH) == BAD
    np.testing.assert_array_equal(bad.terminated, hit)
    np.testing.assert_array_equal(bad.info["physics_failure"], hit)
    np.testing.assert_array_equal(bad.truncated, np.zeros(BATCH, bool))
    # The failed member keeps its last physics (no NaN, no inf) and earns nothing;
    # its task state (targets, pan targets, food) rolls back with the physics.
    np.testing.assert_array_equal(bad.physics.qpos[BAD], bad_in.physics.qpos[BAD])
    for x, y in zip(jax.tree.leaves(bad.task), jax.tree.leaves(bad_in.task)):
        np.testing.assert_array_equal(np.asarray(x)[BAD], np.asarray(y)[BAD], err_msg="task")
    assert np.all(np.isfinite(bad.obs[BAD])) and np.all(bad.reward[BAD] == 0)
    # The others stepped exactly as they would have without it, bit for bit.
    for name, g, b in [("physics", good.physics, bad.physics), ("obs", good.obs, bad.obs)]:
        for x, y in zip(jax.tree.leaves(g), jax.tree.leaves(b)):
            np.testing.assert_array_equal(np.asarray(x)[~hit], np.asarray(y)[~hit], err_msg=name)
    np.testing.assert_array_equal(good.reward[~hit], bad.reward[~hit])
    assert np.all(np.isfinite(np.asarray(bad.physics.qpos)))


def test_auto_reset_keeps_termination_and_truncation_apart(rig):
    s = rig.auto_step(blow_up(rig.auto_states), rig.actions[0])
    hit = np.arange(BATCH) == BAD
    # The failed member is terminated (not truncated) and restarted at once ...
    np.testing.assert_array_equal(s.terminated, hit)
    np.testing.assert_array_equal(s.truncated, np.zeros(BATCH, bool))
    np.testing.assert_array_equal(s.info["physics_failure"], hit)
    np.testing.assert_array_equal(s.step_count, np.where(hit, 0, 1))
    assert float(jnp.abs(s.physics.qvel[BAD]).max()) == 0.0  # a fresh episode, at rest
    # ... with the finished step's observation kept for bootstrapping.
    np.testing.assert_array_equal(s.info["final_obs"][~hit], s.obs[~hit])
    assert not np.array_equal(s.info["final_obs"][BAD], s.obs[BAD])
    for t in range(1, LIMIT):
        s = rig.auto_step(s, rig.actions[t])
    # The others reach the time limit: truncated, not terminated, restarted;
    # the restarted member is two steps into its new episode and runs on.
    np.testing.assert_array_equal(s.truncated, ~hit)
    np.testing.assert_array_equal(s.terminated, np.zeros(BATCH, bool))
    np.testing.assert_array_equal(s.info["physics_failure"], np.zeros(BATCH, bool))
    np.testing.assert_array_equal(s.step_count, np.where(hit, LIMIT - 1, 0))
