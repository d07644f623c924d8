"""Recurrent IQL (`iql.Config(recurrent=True)`) and the pieces it adds,
shared with recurrent QMIX: the sequence replay buffer on hand-made data,
`networks.unroll` (state reset at episode starts, by hand; equal to a plain
loop of the real GRU network), the chunk TD loss on hand-worked values,
the learner's runner (chunks and their stored states across an episode
start, vmapped over seeds, a checkpoint round trip), `act` threading its
carry, config checks, and a learning test (slow)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import learning
import runs
from algorithms import common, iql, networks, replay
from mamujoco_tasks import make

TINY = iql.Config(
    recurrent=True,
    num_envs=2,
    rnn_hidden=8,
    seq_len=4,
    batch_size=8,
    buffer_size=64,
    learning_starts=4,
    target_update_interval=8,
    updates_per_iteration=1,
)


@pytest.fixture(scope="module")
def env():
    return make("navigation-2", backend="native", episode_length=8)


@pytest.fixture(scope="module")
def learner(env):
    return iql.make_learner(TINY, env)


@pytest.fixture(scope="module")
def trained(learner):
    """Two seeds vmapped, 16 iterations of 2 envs: 16 steps per env, two 8-step episodes."""
    runner = jax.jit(jax.vmap(learner.init))(jax.random.split(jax.random.key(0), 2))
    after, metrics = common.chunk_runner(learner)(runner, 16)
    return runner, after, metrics


# -- the sequence buffer on hand-made data --------------------------------------


def test_sequence_buffer_writes_wraps_and_samples():
    # 2 streams, chunks of 3 steps, a ring of 5 chunks. Step k of stream e holds 100 e + k,
    # its carry 1000 e + k; a chunk keeps the carry of its first step.
    buf = replay.sequence_init(jnp.zeros(()), jnp.zeros(()), chunks=5, seq_len=3, streams=2)
    add = jax.jit(replay.sequence_add)
    written = []
    for k in range(9):
        buf = add(buf, jnp.array([k, 100 + k], jnp.float32), jnp.array([k, 1000 + k], jnp.float32))
        written.append((int(buf.size), int(buf.pos), int(buf.t)))
    # (size, pos, t): nothing completes until 3 steps; then 2 chunks per 3 steps, the ring full at 5.
    assert written == [
        (0, 0, 1),
        (0, 0, 2),
        (2, 2, 0),
        (2, 2, 1),
        (2, 2, 2),
        (4, 4, 0),
        (4, 4, 1),
        (4, 4, 2),
        (5, 1, 0),
    ]
    # Slots 0, 1: steps 0-2 of streams 0, 1; 2, 3: steps 3-5; 4 and (wrapped) 0: steps 6-8.
    np.testing.assert_array_equal(buf.data, [[106, 107, 108], [100, 101, 102], [3, 4, 5], [103, 104, 105], [6, 7, 8]])
    np.testing.assert_array_equal(buf.start, [1006, 1000, 3, 1003, 6])
    steps, start = jax.jit(replay.sequence_sample, static_argnums=2)(buf, jax.random.key(0), 200)
    assert steps.shape == (200, 3) and start.shape == (200,)
    pairs = {(tuple(r), s) for r, s in zip(np.asarray(buf.data).tolist(), np.asarray(buf.start).tolist())}
    # Every draw is a stored chunk with its own start carry, and all 5 are drawn.
    assert len(pairs) == 5
    assert {(tuple(r), s) for r, s in zip(np.asarray(steps).tolist(), np.asarray(start).tolist())} == pairs


def test_sequence_buffer_samples_only_completed_chunks():
    buf = replay.sequence_init({"x": jnp.zeros(2)}, jnp.zeros(()), chunks=4, seq_len=2, streams=1)
    buf = replay.sequence_add(buf, {"x": jnp.ones((1, 2))}, jnp.ones(1))
    steps, start = replay.sequence_sample(buf, jax.random.key(0), 8)
    assert int(buf.size) == 0 and float(jnp.abs(steps["x"]).max()) == 0.0  # the open chunk is not drawn
    buf = replay.sequence_add(buf, {"x": 2 * jnp.ones((1, 2))}, 2 * jnp.ones(1))
    steps, start = replay.sequence_sample(buf, jax.random.key(0), 8)
    np.testing.assert_array_equal(steps["x"][0], [[1, 1], [2, 2]])
    np.testing.assert_array_equal(start, np.ones(8))  # the carry entering the chunk's first step


@pytest.mark.parametrize(
    "kw, match", [({"chunks": 1, "streams": 2}, "chunks"), ({"seq_len": 0}, "seq_len"), ({"streams": 0}, "streams")]
)
def test_sequence_buffer_bad_sizes(kw, match):
    args = {"chunks": 4, "seq_len": 2, "streams": 1, **kw}
    with pytest.raises(ValueError, match=match):
        replay.sequence_init(jnp.zeros(()), jnp.zeros(()), **args)


# -- unrolling -----------------------------------------------------------------


def test_unroll_resets_the_state_at_episode_starts_by_hand():
    # A running sum as the "network": step(h, x) = (h + x, h + x).
    step = lambda h, x: (h + x, h + x)
    x = jnp.array([1.0, 2.0, 3.0, 4.0])
    next_x = jnp.array([10.0, 20.0, 30.0, 40.0])
    first = jnp.array([False, False, True, False])  # step 2 opens an episode
    q, q_next = networks.unroll(step, jnp.array(5.0), x, next_x, first)
    # h: 5 + 1 = 6, 6 + 2 = 8, reset: 0 + 3 = 3, 3 + 4 = 7
    np.testing.assert_array_equal(q, [6.0, 8.0, 3.0, 7.0])
    # q_next[t] = h_t + next_x[t]: 6 + 10, 8 + 20, 3 + 30, 7 + 40
    np.testing.assert_array_equal(q_next, [16.0, 28.0, 33.0, 47.0])
    # The reset zeroes per batch entry: only entry 1 restarts at step 0.
    h = networks.reset_where(jnp.ones((2, 3, 4)), jnp.array([False, True]))
    np.testing.assert_array_equal(h.sum(axis=(1, 2)), [12.0, 0.0])


def test_unroll_equals_a_plain_loop_of_the_gru(learner, env, trained):
    a, o = env.num_agents, env.observation_size
    params = common.seed_slice(trained[0].params, 0)
    b, t = 3, 5
    ks = jax.random.split(jax.random.key(1), 4)
    tr = iql.Transition(
        obs=jax.random.normal(ks[0], (b, t, a, o)),
        action=jnp.zeros((b, t, a), jnp.int32),
        reward=jnp.zeros((b, t, a)),
        next_obs=jax.random.normal(ks[1], (b, t, a, o)),
        terminated=jnp.zeros((b, t), bool),
    )
    first = jax.random.uniform(ks[2], (b, t)) < 0.3
    chunk = replay.SequenceStep(transition=tr, first=first)
    h0 = jax.random.normal(ks[3], (b, a, TINY.rnn_hidden))
    q, q_next = learner.unroll_q(params, chunk, h0)
    for i in range(b):
        h = h0[i]
        for s in range(t):
            if first[i, s]:
                h = jnp.zeros_like(h)
            h, q_is = learner.q_step(params, h, tr.obs[i, s])
            _, q_next_is = learner.q_step(params, h, tr.next_obs[i, s])
            np.testing.assert_allclose(q[i, s], q_is, rtol=1e-5, atol=1e-6)
            np.testing.assert_allclose(q_next[i, s], q_next_is, rtol=1e-5, atol=1e-6)


def test_sequence_td_loss_is_td_loss_of_every_step():
    # Hand-made utilities [B=2, T=2, A=1, n=2]; double-Q target per step, then the mean over all.
    q = jnp.array([[[[1.0, 2.0]], [[0.0, 3.0]]], [[[4.0, 0.0]], [[1.0, 1.0]]]])
    q_next_online = jnp.array([[[[0.0, 1.0]], [[1.0, 0.0]]], [[[2.0, 0.0]], [[0.0, 5.0]]]])
    q_next_target = jnp.array([[[[9.0, 2.0]], [[4.0, 8.0]]], [[[6.0, 7.0]], [[3.0, 1.0]]]])
    tr = iql.Transition(
        obs=jnp.zeros((2, 2, 1, 1)),
        action=jnp.array([[[1], [0]], [[0], [1]]], jnp.int32),
        reward=jnp.array([[[1.0], [0.0]], [[0.0], [2.0]]]),
        next_obs=jnp.zeros((2, 2, 1, 1)),
        terminated=jnp.array([[False, True], [False, False]]),
    )
    chunk = replay.SequenceStep(transition=tr, first=jnp.zeros((2, 2), bool))

    def unroll_fn(params, chunk, h0):
        return (q, q_next_online) if params == "online" else (q, q_next_target)

    loss, aux = iql.sequence_td_loss(unroll_fn, "online", "target", chunk, jnp.zeros((2, 1, 1)), 0.5)
    # (b, t): taken Q; online argmax -> target value; y = r + 0.5 (1 - term) value
    # (0, 0): 2; argmax 1 -> 2; y = 1 + 1 = 2; td 0
    # (0, 1): 0; terminated; y = 0; td 0
    # (1, 0): 4; argmax 0 -> 6; y = 0 + 3 = 3; td 1
    # (1, 1): 1; argmax 1 -> 1; y = 2 + 0.5 = 2.5; td -1.5
    np.testing.assert_allclose(loss, (0 + 0 + 1 + 2.25) / 4, rtol=1e-6)  # 0.8125
    np.testing.assert_allclose(aux["train/td_abs"], (1 + 1.5) / 4, rtol=1e-6)
    np.testing.assert_allclose(aux["train/q_mean"], (2 + 0 + 4 + 1) / 4, rtol=1e-6)


# -- the learner -----------------------------------------------------------------


def test_chunks_and_stored_states_across_episode_starts(trained):
    _, after, _ = trained
    buf = common.seed_slice(after.buffer, 0)
    # 4 rounds of 2 chunks of 4 steps, in slots 0-7; env e's round r in slot 2 r + e.
    assert (int(buf.size), int(buf.pos), int(buf.t)) == (8, 8, 0)
    # Episodes of 8 steps start at steps 0 and 8 of each env: the first step of rounds 0 and 2.
    opens = np.array([[True, False, False, False]] * 2 + [[False] * 4] * 2)
    np.testing.assert_array_equal(buf.data.first[:8], np.concatenate([opens, opens]))
    assert not bool(buf.data.transition.terminated.any())  # truncations only: the bootstrap stays
    # The stored state entering a chunk is zero where the chunk opens an episode, the GRU's elsewhere.
    norms = np.abs(np.asarray(buf.start[:8])).sum(axis=(1, 2))
    assert np.all(norms[[0, 1, 4, 5]] == 0.0) and np.all(norms[[2, 3, 6, 7]] > 0.0)
    # Chunks of one env follow each other: the last step's next_obs is the next chunk's first obs.
    tr = buf.data.transition
    np.testing.assert_array_equal(tr.next_obs[0, -1], tr.obs[2, 0])
    np.testing.assert_array_equal(tr.next_obs[1, 1], tr.obs[1, 2])


def test_smoke_vmapped_losses_finite_and_params_move(trained):
    runner, after, metrics = trained
    assert after.hidden.shape == (2, TINY.num_envs, 2, TINY.rnn_hidden)
    for k, v in metrics.items():
        assert bool(jnp.all(jnp.isfinite(v))), k
    # Learning waits for 2 completed chunks (batch 8 // seq_len 4): the first round, at iteration 4.
    assert float(np.abs(metrics["train/loss"][:, :3]).max()) == 0.0
    assert float(metrics["train/loss"][:, -1].min()) > 0.0
    assert all(
        float(jnp.abs(a - b).max()) > 0 for a, b in zip(jax.tree.leaves(runner.params), jax.tree.leaves(after.params))
    )
    assert not runs.leaves_equal(common.seed_slice(after.params, 0), common.seed_slice(after.params, 1))


def test_runner_checkpoint_round_trip(trained, tmp_path):
    _, after, _ = trained
    ckpt = common.Checkpointer(str(tmp_path / "ckpt"))
    ckpt.save(16, after)
    ckpt.wait()
    restored, it = ckpt.restore(jax.eval_shape(lambda: after))
    ckpt.close()
    assert it == 16 and runs.leaves_equal(restored, after)


def test_seed_vmapped_init_runs_no_lapack_factorisation(learner):
    # Orthogonal GRU init (a QR) vmapped over seeds deadlocked jaxlib's CPU LAPACK (networks.RecurrentQ).
    assert not runs.seed_vmapped_init_calls_lapack(learner)


def test_act_threads_the_carry(learner, env, trained):
    params = common.seed_slice(trained[0].params, 0)
    state = jax.jit(env.reset)(jax.random.key(1))
    act = jax.jit(learner.act, static_argnums=4)
    o1, o2, o3 = (jax.random.normal(k, state.obs.shape) for k in jax.random.split(jax.random.key(2), 3))
    at = lambda obs, t: state.replace(obs=obs, step_count=jnp.asarray(t, jnp.int32))
    carry0 = learner.policy_init(params, state, jax.random.key(3))
    assert float(jnp.abs(carry0["hidden"]).max()) == 0.0 and carry0["hidden"].shape == (2, TINY.rnn_hidden)
    key = jax.random.key(4)
    _, carry_a = act(params, carry0, at(o1, 0), key, True)
    _, carry_b = act(params, carry0, at(o2, 0), key, True)
    # Two histories that end in the same observation o3:
    actions_a, end_a = act(params, carry_a, at(o3, 1), key, True)
    actions_b, end_b = act(params, carry_b, at(o3, 1), key, True)
    _, q_a = learner.q_step(params, carry_a["hidden"], o3)
    _, q_b = learner.q_step(params, carry_b["hidden"], o3)
    assert float(jnp.abs(q_a - q_b).max()) > 1e-3  # the history, not only o3, sets the values
    np.testing.assert_array_equal(actions_a, jnp.argmax(q_a, axis=-1))
    np.testing.assert_array_equal(actions_b, jnp.argmax(q_b, axis=-1))
    np.testing.assert_allclose(end_a["hidden"], learner.q_step(params, carry_a["hidden"], o3)[0], rtol=1e-5, atol=1e-6)
    # Where an episode starts (step_count 0) the history is forgotten: both equal a fresh carry.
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
        iql.make_learner(dataclasses.replace(TINY, **override), env)


def test_defaults_stay_feed_forward():
    c = iql.Config()
    assert (c.recurrent, c.rnn_hidden, c.seq_len) == (False, 64, 8)


# -- learning ----------------------------------------------------------------------


LEARN_RECURRENT = iql.Config(recurrent=True, lr=3e-4)


@pytest.mark.slow
@learning.BOTH_SEED_SETS
def test_recurrent_iql_learns_navigation_2(tmp_path, seeds):
    """Each seed set (tests/learning.py) vmapped, 200k env steps per seed,
    the default Config with recurrent=True (GRU 64, chunks of 8, 16 chunks
    per gradient step, the feed-forward learner's 4 gradient steps per 16
    env steps) at lr 3e-4, the best rate of the recurrent options' grid
    (`experiments/run.py tune-nav2-recurrent`, experiments/TUNING.md), each
    seed's greedy policy scored on 64 fresh episodes against random (0) and
    the scripted controller (1). Pass: mean normalised score >= 0.4.

    Measured 2026-12-21 at lr 3e-4: seeds 0-4 mean 0.705 (worst 0.698), the
    grid's run on this test's measure; the second set 0.702 (worst 0.652),
    this test's body (635 s of train.py beside two grid runs); on 20 more
    seeds drawn by the second set's rule (2026-12-24, experiments/LEARNING.md)
    0.736 [0.721, 0.752] (95% bootstrap), worst seed 0.673. At the default
    lr 1e-4: seeds 0-4 (2026-12-14 16:39 UTC, load 1-1.4) mean 0.494, worst
    seed 0.382, train.py 490 s; the second set (2026-12-18, mujoco 4.1.0,
    load 1-2.7) mean 0.484, worst 0.396, train.py 703 s."""
    out = learning.train_and_score("iql", LEARN_RECURRENT, "navigation-2", 200_000, seeds, tmp_path)
    assert out["normalised_score"].mean() >= 0.4, out
