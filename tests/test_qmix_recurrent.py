"""Recurrent QMIX (`qmix.Config(recurrent=True)`): the chunk loss equals a
plain loop of per-step losses on random data, the runner's chunks (global
states, episode starts, the stored GRU states) vmapped over seeds, a smoke
run, `act` threading its carry, config checks, and a learning test (slow).
The sequence buffer and `networks.unroll` are tested on hand-made data in
test_iql_recurrent.py; recurrent R-PS in test_rps_recurrent.py."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import learning
import runs
from algorithms import common, qmix, replay
from mamujoco_tasks import make

TINY = qmix.Config(
    recurrent=True,
    num_envs=2,
    rollout_len=4,
    updates_per_iteration=2,
    rnn_hidden=8,
    seq_len=4,
    batch_size=8,
    buffer_size=64,
    learning_starts=16,
    mixer_embed=8,
    mixer_hyper_hidden=8,
)
ITERATIONS = 6  # 24 steps per env: three 8-step episodes, six chunks of 4 steps


@pytest.fixture(scope="module")
def env():
    return make("navigation-2", backend="native", episode_length=8)


@pytest.fixture(scope="module")
def learner(env):
    return qmix.make_learner(TINY, env)


@pytest.fixture(scope="module")
def trained(learner):
    """Two seeds vmapped, `ITERATIONS` iterations."""
    runner = jax.jit(jax.vmap(learner.init))(jax.random.split(jax.random.key(0), 2))
    after, metrics = common.chunk_runner(learner)(runner, ITERATIONS)
    return runner, after, metrics


def test_sequence_loss_equals_a_plain_loop_of_step_losses(learner, env, trained):
    a, o, s = env.num_agents, env.observation_size, env.global_state_size
    params = common.seed_slice(trained[1].params, 0)
    target = common.seed_slice(trained[0].params, 0)  # differs from the online params after training
    b, t = 2, 4
    ks = jax.random.split(jax.random.key(1), 9)
    tr = qmix.Transition(
        obs=jax.random.normal(ks[0], (b, t, a, o)),
        action=jax.random.randint(ks[1], (b, t, a), 0, env.action_size),
        reward=jax.random.normal(ks[2], (b, t, a)),
        terminated=jax.random.uniform(ks[3], (b, t)) < 0.3,
        next_obs=jax.random.normal(ks[4], (b, t, a, o)),
        state=jax.random.normal(ks[5], (b, t, s)),
        next_state=jax.random.normal(ks[6], (b, t, s)),
    )
    first = jnp.array([[False, True, False, False], [False, False, False, True]])
    h0 = jax.random.normal(ks[7], (b, a, TINY.rnn_hidden))
    loss, metrics = jax.jit(learner.sequence_loss)(params, target, replay.SequenceStep(transition=tr, first=first), h0)
    losses, q_tots = [], []
    for i in range(b):
        h_online = h_target = h0[i]
        for j in range(t):
            if first[i, j]:
                h_online, h_target = jnp.zeros_like(h_online), jnp.zeros_like(h_target)
            h_online, q = learner.agent_step(params.agent, h_online, tr.obs[i, j])
            h_target, _ = learner.agent_step(target.agent, h_target, tr.obs[i, j])
            _, next_online = learner.agent_step(params.agent, h_online, tr.next_obs[i, j])
            _, next_target = learner.agent_step(target.agent, h_target, tr.next_obs[i, j])
            step = qmix.Transition(*(x[i, j] for x in tr))
            l_ij, m_ij = learner._mixed_td(params, target, step, q, next_online, next_target)
            losses.append(float(l_ij))
            q_tots.append(float(m_ij["train/q_tot"]))
    np.testing.assert_allclose(loss, np.mean(losses), rtol=1e-4)
    np.testing.assert_allclose(metrics["train/q_tot"], np.mean(q_tots), rtol=1e-4, atol=1e-5)
    assert float(loss) > 0.0


def test_chunks_hold_global_states_episode_starts_and_stored_states(trained, env):
    _, after, _ = trained
    buf = common.seed_slice(after.buffer, 0)
    # One round of 2 chunks per iteration (4 steps per env), env e's round r in slot 2 r + e.
    assert (int(buf.size), int(buf.pos), int(buf.t)) == (2 * ITERATIONS, 2 * ITERATIONS, 0)
    first = np.asarray(buf.data.first[: 2 * ITERATIONS])
    opens = np.array([r % 2 == 0 for r in range(ITERATIONS) for _ in range(2)])  # steps 0, 8, 16 open episodes
    np.testing.assert_array_equal(first[:, 0], opens)
    assert not first[:, 1:].any()
    norms = np.abs(np.asarray(buf.start[: 2 * ITERATIONS])).sum(axis=(1, 2))
    assert np.all(norms[opens] == 0.0) and np.all(norms[~opens] > 0.0)
    tr = buf.data.transition
    # Within an episode the next state and observation are the following step's.
    np.testing.assert_array_equal(tr.next_state[0, :3], tr.state[0, 1:])
    np.testing.assert_array_equal(tr.next_obs[0, 3], tr.obs[2, 0])  # across chunks of env 0
    np.testing.assert_array_equal(tr.next_state[0, 3], tr.state[2, 0])
    # Step 7 truncates: its next state is the pre-reset one, not the next episode's first.
    assert not np.allclose(tr.next_state[2, 3], tr.state[4, 0])
    assert not bool(tr.terminated.any())
    assert tr.state.shape[-1] == env.global_state_size


def test_smoke_vmapped_losses_finite_and_params_move(trained):
    runner, after, metrics = trained
    for k, v in metrics.items():
        assert bool(jnp.all(jnp.isfinite(v))), k
    # Updates wait for learning_starts (16 env steps: iteration 1); then 2 per iteration.
    np.testing.assert_array_equal(after.updates, [2 * (ITERATIONS - 1)] * 2)
    assert float(np.abs(metrics["loss/td"][:, 0]).max()) == 0.0
    assert float(metrics["loss/td"][:, -1].min()) > 0.0
    moved = jax.tree.map(lambda a, b: float(jnp.abs(a - b).max()), runner.params, after.params)
    assert all(v > 0 for v in jax.tree.leaves(moved)), moved
    assert not runs.leaves_equal(common.seed_slice(after.params, 0), common.seed_slice(after.params, 1))
    assert after.hidden.shape == (2, TINY.num_envs, 2, TINY.rnn_hidden)


def test_seed_vmapped_init_runs_no_lapack_factorisation(learner):
    # Orthogonal GRU init (a QR) vmapped over seeds deadlocked jaxlib's CPU LAPACK (networks.RecurrentQ).
    assert not runs.seed_vmapped_init_calls_lapack(learner)


def test_act_threads_the_carry(learner, env, trained):
    params = common.seed_slice(trained[0].params, 0).agent  # what policy_params gives
    state = jax.jit(env.reset)(jax.random.key(1))
    act = jax.jit(learner.act, static_argnums=4)
    o1, o2, o3 = (jax.random.normal(k, state.obs.shape) for k in jax.random.split(jax.random.key(2), 3))
    at = lambda obs, t: state.replace(obs=obs, step_count=jnp.asarray(t, jnp.int32))
    carry0 = learner.policy_init(params, state, jax.random.key(3))
    assert float(jnp.abs(carry0["hidden"]).max()) == 0.0
    key = jax.random.key(4)
    _, carry_a = act(params, carry0, at(o1, 0), key, True)
    _, carry_b = act(params, carry0, at(o2, 0), key, True)
    # Two histories that end in the same observation o3:
    actions_a, end_a = act(params, carry_a, at(o3, 1), key, True)
    actions_b, _ = act(params, carry_b, at(o3, 1), key, True)
    h_a, q_a = learner.agent_step(params, carry_a["hidden"], o3)
    _, q_b = learner.agent_step(params, carry_b["hidden"], o3)
    assert float(jnp.abs(q_a - q_b).max()) > 1e-3  # the history, not only o3, sets the utilities
    np.testing.assert_array_equal(actions_a, jnp.argmax(q_a, axis=-1))
    np.testing.assert_array_equal(actions_b, jnp.argmax(q_b, axis=-1))
    np.testing.assert_allclose(end_a["hidden"], h_a, rtol=1e-5, atol=1e-6)
    # Where an episode starts (step_count 0) the history is forgotten.
    _, fresh = act(params, carry0, at(o3, 0), key, True)
    for carry in (carry_a, carry_b):
        np.testing.assert_array_equal(act(params, carry, at(o3, 0), key, True)[1]["hidden"], fresh["hidden"])


@pytest.mark.parametrize(
    "override, field",
    [
        ({"batch_size": 4, "seq_len": 8}, "batch_size"),
        ({"buffer_size": 64, "seq_len": 8, "num_envs": 16, "batch_size": 8}, "buffer_size"),
        ({"rnn_hidden": 0}, "rnn_hidden"),
        ({"seq_len": 0}, "seq_len"),
    ],
)
def test_recurrent_config_errors(env, override, field):
    with pytest.raises(ValueError, match=field):
        qmix.make_learner(dataclasses.replace(TINY, **override), env)


def test_defaults_stay_feed_forward():
    c = qmix.Config()
    assert (c.recurrent, c.rnn_hidden, c.seq_len) == (False, 64, 8)


# -- learning ----------------------------------------------------------------------


LEARN_RECURRENT = qmix.Config(recurrent=True, lr=1e-3)


@pytest.mark.slow
@learning.BOTH_SEED_SETS
def test_recurrent_qmix_learns_navigation_2(tmp_path, seeds):
    """Each seed set (tests/learning.py) vmapped, 200k env steps per seed,
    the default Config with recurrent=True (GRU 64, chunks of 8, 16 chunks
    per gradient step, the feed-forward learner's 16 gradient steps per 64
    env steps) at lr 1e-3, the best rate of the recurrent options' grid
    (`experiments/run.py tune-nav2-recurrent`, experiments/TUNING.md), each
    seed's greedy policy scored on 64 fresh episodes against random (0) and
    the scripted controller (1). Pass: mean normalised score >= 0.4.

    Measured 2026-12-21 at lr 1e-3: seeds 0-4 mean 0.727 (worst 0.689), the
    grid's run on this test's measure; the second set 0.686 (worst 0.577),
    this test's body (847 s of train.py beside two grid runs); on 20 more
    seeds drawn by the second set's rule (2026-12-24, experiments/LEARNING.md)
    0.682 [0.659, 0.705] (95% bootstrap), worst seed 0.591. At the
    default lr 1e-4 (2026-12-14, 560-606 s per set, load 1 to 4): 0.512
    (worst 0.489) and 0.543 (worst 0.485); the feed-forward learner's test
    (at its own grid's best, also 1e-3) gets 0.740 and 0.747."""
    out = learning.train_and_score("qmix", LEARN_RECURRENT, "navigation-2", 200_000, seeds, tmp_path)
    assert out["normalised_score"].mean() >= 0.4, out
