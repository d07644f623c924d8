"""Seeding: the same seed gives the same episode, bit for bit on the C
engine, whatever its thread count; seed 0 is an ordinary seed; different
seeds give different initial scenes."""

import threading

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mamujoco_tasks as mt
from golden import regenerate as golden
from mamujoco_tasks import physics as physics_lib

SMALLEST = ["navigation-2", "coverage-2x1", "foraging-2"]


@pytest.mark.parametrize("task", SMALLEST)
def test_same_seed_same_episode_bit_identical(task):
    stored = golden.load(task)
    # A fresh env, a fresh compilation: nothing shared with the cached replay.
    again = golden.rollout(mt.make(task, backend="native"), stored["actions"], int(stored["env_seed"]))
    first = golden.replay(task, "native")
    for k in first:
        np.testing.assert_array_equal(first[k], again[k], err_msg=f"{task}: {k}")


def test_thread_count_does_not_change_the_batch():
    """mujoco.rollout spreads a batch over threads; each env's result must
    not depend on which thread stepped it, or next to whom."""
    task, batch, steps = "navigation-3", 5, 15
    envs = {}
    for nthread in (1, 2):
        env = mt.make(task, backend="native")
        env.backend = physics_lib.NativeBackend(env.mj_model, env.n_substeps, nthread=nthread)
        envs[nthread] = env
    actions = jax.random.randint(jax.random.key(3), (steps, batch, 3), 0, 5)
    out = {}
    for nthread, env in envs.items():

        def run(keys, actions, env=env):
            def body(s, a):
                s = jax.vmap(env.step)(s, a)
                return s, (s.physics.qpos, s.obs, s.reward)

            return jax.lax.scan(body, jax.vmap(env.reset)(keys), actions)[1]

        out[nthread] = jax.jit(run)(jax.random.split(jax.random.key(0), batch), actions)
    for a, b in zip(out[1], out[2]):
        np.testing.assert_array_equal(a, b)
    assert float(jnp.abs(out[1][0][-1] - out[1][0][0]).max()) > 0.01  # the robots moved


def test_one_env_stepped_from_several_threads_at_once():
    """Python threads (or programs JAX runs at once) may call one env's C
    engine together; MuJoCo's rollout pool is not thread-safe, and before the
    backend's lock this crashed in `_rollout` with a segfault. Each thread
    must get the single-threaded result, bit for bit."""
    env = mt.make("navigation-2", backend="native", check_actions=False)
    batch = mt.wrappers.batched(env, 8)

    def run(key):
        def body(s, k):
            return batch.step(s, jax.random.randint(k, (8, 2), 0, 5)), None

        return jax.lax.scan(body, batch.reset(key), jax.random.split(key, 50))[0].physics.qpos

    run = jax.jit(run)
    want = np.asarray(run(jax.random.key(0)))
    got = []

    def worker():
        got.extend(np.asarray(run(jax.random.key(0))) for _ in range(8))

    threads = [threading.Thread(target=worker) for _ in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(got) == 24
    for g in got:
        np.testing.assert_array_equal(g, want)


@pytest.mark.parametrize("task", SMALLEST)
def test_seed_zero_is_an_ordinary_seed(task):
    env = mt.make(task, backend="native")
    reset = jax.jit(env.reset)
    s0 = reset(jax.random.key(0))
    for leaf in jax.tree.leaves((s0.physics, s0.task, s0.obs)):
        assert np.all(np.isfinite(np.asarray(leaf, np.float64)))
    assert np.abs(s0.obs).max() > 0  # not an all-zero placeholder
    if hasattr(env, "team"):
        pos = np.asarray(env.team.pos(s0.physics))
        assert np.abs(pos).max() < env.config.scene.half_width - env.team.bumper_radius
    # Resetting twice from seed 0 gives the same scene (and seed 0 differs
    # from seeds 1..3: test_different_seeds_give_different_scenes).
    same = reset(jax.random.key(0))
    for a, b in zip(jax.tree.leaves((s0.physics, s0.task)), jax.tree.leaves((same.physics, same.task))):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("task", SMALLEST)
def test_different_seeds_give_different_scenes(task):
    env = mt.make(task, backend="native")
    reset = jax.jit(env.reset)
    scenes = [reset(jax.random.key(seed)) for seed in range(4)]
    for i in range(4):
        for j in range(i + 1, 4):
            a, b = scenes[i], scenes[j]
            assert not np.array_equal(a.physics.qpos, b.physics.qpos), (task, i, j)
            fields = zip(jax.tree.leaves(a.task), jax.tree.leaves(b.task))
            assert any(not np.array_equal(x, y) for x, y in fields), (task, i, j)
