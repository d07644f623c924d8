"""QMIX: the loss on a hand-worked toy batch, transitions through auto-reset,
config checks, and a short smoke run (losses finite, parameters move)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import algorithms
import learning
from algorithms import qmix
from mamujoco_tasks import make

SMOKE = qmix.Config(
    num_envs=4, rollout_len=4, updates_per_iteration=1, batch_size=16, buffer_size=256, learning_starts=32, hidden=(16,)
)


@pytest.fixture(scope="module")
def env():
    return make("navigation-2", backend="native", episode_length=6)


@pytest.fixture(scope="module")
def learner(env):
    return qmix.make_learner(SMOKE, env)


def test_registered():
    assert algorithms.get("qmix") is qmix


def test_team_reward_is_the_agent_mean():
    assert float(qmix.team_reward(jnp.array([1.0, -3.0]))) == pytest.approx(-1.0)  # (1 - 3) / 2


def test_loss_on_a_toy_batch_by_hand(learner):
    """A mixer that just sums (hypernetworks zeroed to weights 1, biases 0)
    and an agent net whose output bias alone sets the utilities, so every
    number can be followed by hand."""
    a = learner.num_agents
    o, s = learner.env.observation_size, learner.env.global_state_size
    agent = jax.tree.map(np.zeros_like, learner.agent_net.init(jax.random.key(0), jnp.zeros((a, o + a))))
    agent["params"]["Dense_1"]["bias"] = np.array([0.0, 1.0, 3.0, 0.0, 0.0], np.float32)  # Q(., a) for every o
    mixer = jax.tree.map(np.zeros_like, learner.mixer.init(jax.random.key(1), jnp.zeros(a), jnp.zeros(s)))
    p = mixer["params"]
    # w1 = |bias| = 1 for embed 0 (0 elsewhere), w2 = 1 for embed 0, b1 = b2 = 0: Q_tot = elu(q_1 + q_2).
    w1 = np.zeros((2, learner.config.mixer_embed), np.float32)
    w1[:, 0] = 1.0
    p["hyper_w1_1"]["bias"] = w1.ravel()
    p["hyper_w2_1"]["bias"][0] = 1.0
    online = qmix.Params(agent=agent, mixer=mixer)
    target = online
    batch = qmix.Transition(
        obs=jnp.zeros((2, a, o)),
        action=jnp.array([[1, 2], [0, 0]], jnp.int32),
        reward=jnp.array([[1.0, 3.0], [0.0, 0.0]]),
        terminated=jnp.array([False, True]),
        next_obs=jnp.zeros((2, a, o)),
        state=jnp.zeros((2, s)),
        next_state=jnp.zeros((2, s)),
    )
    loss, metrics = jax.jit(learner.loss)(online, target, batch)
    # Q_tot(s, a): transition 0 picks actions 1, 2 -> 1 + 3 = 4; transition 1 picks 0, 0 -> 0.
    # Greedy next utilities: 3 each -> Q_tot' = 6.
    # y_0 = mean(1, 3) + 0.95 * 6 = 7.7, y_1 = 0 (terminal).
    # loss = ((4 - 7.7)^2 + (0 - 0)^2) / 2 = 6.845
    assert float(loss) == pytest.approx(6.845, abs=1e-4)
    assert float(metrics["train/q_tot"]) == pytest.approx(2.0, abs=1e-5)


def test_collect_bootstraps_through_truncation(learner, env):
    benv = learner.benv
    state = jax.jit(benv.reset)(jax.random.key(1))

    def policy(obs, k):
        return jax.random.randint(k, obs.shape[:-1], 0, env.action_size)

    _, traj = jax.jit(lambda s, k: qmix.collect(benv, s, k, policy, 8))(state, jax.random.key(2))
    n = SMOKE.num_envs
    # Episodes of 6 steps: step index 5 of each env is the truncation.
    last = traj.next_obs.reshape(8, n, *traj.next_obs.shape[1:])[5]
    first_of_next = traj.obs.reshape(8, n, *traj.obs.shape[1:])[6]
    assert not bool(traj.terminated.any())  # truncation does not cut the bootstrap
    # The stored next_obs is the pre-reset observation, not the new episode's first one.
    assert not np.allclose(last, first_of_next)
    # Elsewhere next_obs is the following step's obs.
    nxt = traj.next_obs.reshape(8, n, -1)[:5]
    assert np.allclose(nxt[:4], traj.obs.reshape(8, n, -1)[1:5])


@pytest.mark.parametrize(
    "field, value, match",
    [
        ("num_envs", 0, "num_envs"),
        ("batch_size", 512, "batch_size"),
        ("lr", 0.0, "lr"),
        ("gamma", 1.0, "gamma"),
        ("tau", 0.0, "tau"),
        ("hidden", (0,), "hidden"),
    ],
)
def test_bad_config(env, field, value, match):
    with pytest.raises(ValueError, match=match):
        qmix.make_learner(dataclasses.replace(SMOKE, **{field: value}), env)


def test_smoke(learner, env):
    """A few iterations: the update runs once learning starts, losses are
    finite, parameters change, and greedy acting gives valid actions."""
    runner = jax.jit(learner.init)(jax.random.key(0))
    before = runner.params
    run = jax.jit(lambda r: jax.lax.scan(lambda r, _: learner.iterate(r), r, None, length=6))
    runner, metrics = run(runner)
    assert int(runner.step) == 6 * learner.steps_per_iteration
    assert int(runner.updates) == 5  # updates start after 32 env steps (iteration 2 of 16 steps each)
    for k in ("loss/td", "train/episode_return", "train/q_tot", "train/epsilon"):
        assert bool(jnp.all(jnp.isfinite(metrics[k]))), k
    assert float(metrics["loss/td"][-1]) > 0.0
    moved = jax.tree.map(lambda a, b: float(jnp.abs(a - b).max()), before, runner.params)
    assert all(v > 0 for v in jax.tree.leaves(moved))
    params = learner.policy_params(runner)
    state = jax.jit(env.reset)(jax.random.key(3))
    carry = learner.policy_init(params, state, jax.random.key(4))
    actions, _ = jax.jit(learner.act, static_argnums=4)(params, carry, state, jax.random.key(5), True)
    assert actions.shape == (env.num_agents,) and actions.dtype == jnp.int32


@pytest.mark.slow
@learning.BOTH_SEED_SETS
def test_qmix_learns_navigation_2(tmp_path, seeds):
    """5 seeds vmapped (the first set fixed before the first run, the second
    drawn by rule: tests/learning.py), 200k env steps each, the default
    Config (16 updates per 64 env steps, a target copy every 1000 env steps)
    at lr 1e-3, the best rate of the tuning grid (experiments/TUNING.md: 0.76
    against 0.57 at the paper's 1e-4), each seed's greedy policy scored on 64
    fresh episodes against random (0) and the scripted controller (1). Pass:
    mean normalised score >= 0.5, every seed >= 0.3. Measured (2026-12-20
    22:31-22:54 UTC, load 4-5, beside two training runs): seeds 0-4 mean
    0.740, worst 0.721 (629 s); second seeds mean 0.747, worst 0.615 (650 s); on 20
    more seeds drawn by the second set's rule (2026-12-24, experiments/LEARNING.md)
    0.754 [0.729, 0.777] (95% bootstrap), worst seed 0.612. At lr 1e-4: 0.544
    (worst 0.475) and 0.573 (worst 0.505)."""
    out = learning.train_and_score("qmix", qmix.Config(lr=1e-3), "navigation-2", 200_000, seeds, tmp_path)
    assert out["normalised_score"].mean() >= 0.5, out
    assert out["normalised_score"].min() >= 0.3, out
