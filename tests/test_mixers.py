"""The QMIX mixer, double-Q TD target and epsilon-greedy, on hand-worked values."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from algorithms import mixers


def _constant_mixer_params(w1, b1, w2, b2, num_agents, embed, state_dim, hidden=4):
    """Mixer params whose hypernetworks ignore the state: every last-layer
    kernel is zero, so each hypernetwork outputs its bias."""
    mixer = mixers.QMixer(embed_dim=embed, hyper_hidden=hidden)
    params = mixer.init(jax.random.key(0), jnp.zeros(num_agents), jnp.zeros(state_dim))
    p = jax.tree.map(np.array, params)["params"]
    for name, bias in (("hyper_w1_1", w1), ("hyper_w2_1", w2), ("hyper_b2_1", b2)):
        p[name]["kernel"][:] = 0.0
        p[name]["bias"][:] = np.ravel(bias)
    p["hyper_b1"]["kernel"][:] = 0.0
    p["hyper_b1"]["bias"][:] = b1
    return mixer, {"params": p}


def test_mixer_forward_by_hand():
    # 2 agents, embed 2: W1 = |[[1, -2], [0.5, 1]]| = [[1, 2], [0.5, 1]], b1 = [0, -3],
    # w2 = |[1, -1]| = [1, 1], b2 = 0.5.
    mixer, params = _constant_mixer_params([1, -2, 0.5, 1], [0.0, -3.0], [1.0, -1.0], [0.5], 2, 2, 3)
    qs = jnp.array([1.0, 2.0])
    # hidden pre-activation = [1*1 + 2*0.5 + 0, 1*2 + 2*1 - 3] = [2, 1]; elu keeps positives.
    # Q_tot = 2*1 + 1*1 + 0.5 = 3.5
    assert float(mixer.apply(params, qs, jnp.ones(3))) == pytest.approx(3.5, abs=1e-6)
    qs = jnp.array([-1.0, -1.0])
    # pre-activation = [-1 - 0.5, -2 - 1 - 3] = [-1.5, -6]; elu = [e^-1.5 - 1, e^-6 - 1]
    expected = (math.exp(-1.5) - 1) + (math.exp(-6) - 1) + 0.5  # = -0.7256
    assert float(mixer.apply(params, qs, jnp.ones(3))) == pytest.approx(expected, abs=1e-6)


@pytest.mark.parametrize("seed", range(4))
def test_mixer_is_monotone_for_random_params(seed):
    a, s = 4, 7
    mixer = mixers.QMixer(embed_dim=8, hyper_hidden=16)
    kp, kq, ks = jax.random.split(jax.random.key(seed), 3)
    params = mixer.init(kp, jnp.zeros(a), jnp.zeros(s))
    qs = 5.0 * jax.random.normal(kq, (64, a))
    states = 3.0 * jax.random.normal(ks, (64, s))
    grads = jax.vmap(jax.grad(lambda q, st: mixer.apply(params, q, st)))(qs, states)
    assert grads.shape == (64, a)
    assert bool(jnp.all(grads >= 0.0)), float(grads.min())
    # Not trivially constant: the mixer does depend on the utilities.
    assert float(grads.max()) > 0.0


def test_mixer_batch_shapes():
    mixer = mixers.QMixer(embed_dim=4, hyper_hidden=8)
    params = mixer.init(jax.random.key(0), jnp.zeros(3), jnp.zeros(5))
    assert mixer.apply(params, jnp.zeros((2, 6, 3)), jnp.zeros((2, 6, 5))).shape == (2, 6)


def test_double_q_target_two_agent_toy_batch():
    reward = jnp.array([1.0, 2.0])
    terminated = jnp.array([False, True])
    # Online utilities pick action 1 for agent 0 and action 0 for agent 1 in
    # both transitions; the target's own argmax differs, so a plain max would give other numbers.
    online = jnp.array([[[0.0, 1.0], [3.0, 2.0]], [[0.0, 1.0], [3.0, 2.0]]])
    target = jnp.array([[[10.0, 4.0], [5.0, 9.0]], [[10.0, 4.0], [5.0, 9.0]]])
    y = mixers.double_q_target(reward, terminated, 0.9, online, target, lambda qs: qs.sum(-1))
    # transition 0: 1 + 0.9 * (4 + 5) = 9.1; transition 1 is terminal: 2.
    np.testing.assert_allclose(y, [9.1, 2.0], atol=1e-6)


def test_linear_epsilon():
    assert float(mixers.linear_epsilon(0, 1.0, 0.1, 100)) == pytest.approx(1.0)
    assert float(mixers.linear_epsilon(50, 1.0, 0.1, 100)) == pytest.approx(0.55)  # halfway
    assert float(mixers.linear_epsilon(500, 1.0, 0.1, 100)) == pytest.approx(0.1)


def test_epsilon_greedy():
    q = jnp.broadcast_to(jnp.array([0.0, 3.0, 1.0]), (2000, 3))
    greedy = mixers.epsilon_greedy(jax.random.key(0), q, 0.0)
    assert greedy.dtype == jnp.int32 and bool(jnp.all(greedy == 1))
    explore = mixers.epsilon_greedy(jax.random.key(1), q, 1.0)
    freq = np.bincount(np.asarray(explore), minlength=3) / 2000
    np.testing.assert_allclose(freq, [1 / 3] * 3, atol=0.05)
