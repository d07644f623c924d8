"""Recurrent R-PS (`rps.Config(recurrent=True)`, seed eq. 13 on the
observation history): the chunk loss equals a plain loop of per-step losses,
the runner's chunks and stored GRU states of both heads, a smoke run through
the first role assignment, `act` threading its carry, config checks, train.py
resume (slow) and a learning test (slow). The sequence buffer and
`networks.unroll` are tested in test_iql_recurrent.py, recurrent QMIX's
mixing in test_qmix_recurrent.py."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import learning
import runs
import train
from algorithms import common, replay, rps
from algorithms.qmix import Transition
from mamujoco_tasks import make

# 8 iterations of 2 envs x 4 steps (64 env steps): roles first assigned at 24 env steps
# (the start of iteration 3), updates from 16 env steps on.
TINY = rps.Config(
    recurrent=True,
    num_envs=2,
    rollout_len=4,
    updates_per_iteration=2,
    rnn_hidden=8,
    individual_hidden=(4,),
    vae_hidden=(8,),
    seq_len=4,
    batch_size=8,
    buffer_size=64,
    learning_starts=16,
    mixer_embed=8,
    mixer_hyper_hidden=8,
    pretrain_steps=24,
    role_interval=2,
    num_roles=2,
)
ITERATIONS = 8


@pytest.fixture(scope="module")
def env():
    return make("navigation-2", backend="native", episode_length=8)


@pytest.fixture(scope="module")
def learner(env):
    return rps.make_learner(TINY, env)


@pytest.fixture(scope="module")
def trained(learner):
    """Two seeds vmapped, `ITERATIONS` iterations."""
    runner = jax.jit(jax.vmap(learner.init))(jax.random.split(jax.random.key(0), 2))
    after, metrics = common.chunk_runner(learner)(runner, ITERATIONS)
    return runner, after, metrics


def _random_chunk(env, key, b: int, t: int) -> replay.SequenceStep:
    a, o, s = env.num_agents, env.observation_size, env.global_state_size
    ks = jax.random.split(key, 7)
    tr = Transition(
        obs=jax.random.normal(ks[0], (b, t, a, o)),
        action=jax.random.randint(ks[1], (b, t, a), 0, env.action_size),
        reward=jax.random.normal(ks[2], (b, t, a)),
        terminated=jax.random.uniform(ks[3], (b, t)) < 0.3,
        next_obs=jax.random.normal(ks[4], (b, t, a, o)),
        state=jax.random.normal(ks[5], (b, t, s)),
        next_state=jax.random.normal(ks[6], (b, t, s)),
    )
    first = jnp.array([[False, True, False, False], [False, False, False, True]])
    return replay.SequenceStep(transition=tr, first=first)


def test_sequence_loss_equals_a_plain_loop_of_step_losses(learner, env, trained):
    # alpha = 0: the TD target then does not depend on the VAE's noise, which the
    # chunk loss draws for all steps at once and a loop would draw step by step.
    lrn = rps.make_learner(dataclasses.replace(TINY, alpha=0.0), env)
    runner = common.seed_slice(trained[1], 0)  # after the first assignment: Q^I is on
    assert bool(runner.assigned)
    params, target = runner.params, common.seed_slice(trained[0].params, 0)
    b, t = 2, 4
    chunk = _random_chunk(env, jax.random.key(1), b, t)
    h0 = jax.tree.map(lambda x: jax.random.normal(jax.random.key(2), (b,) + x.shape), lrn.zero_hidden())
    key = jax.random.key(3)
    _, metrics = jax.jit(lrn.sequence_loss)(params, target, runner, chunk, h0, key)
    online, tgt = lrn._policy(params, runner), lrn._policy(target, runner)
    n = runner.buffer.size * TINY.seq_len
    tds, l1s, q_tots = [], [], []
    for i in range(b):
        h_on = h_tg = common.seed_slice(h0, i)
        for j in range(t):
            if chunk.first[i, j]:
                h_on, h_tg = lrn.zero_hidden(), lrn.zero_hidden()
            step = Transition(*(x[i, j] for x in chunk.transition))
            h_on, (q, q_ind) = lrn.agent_step(online, h_on, step.obs)
            h_tg, _ = lrn.agent_step(tgt, h_tg, step.obs)
            _, (next_on, _) = lrn.agent_step(online, h_on, step.next_obs)
            _, (next_tg, _) = lrn.agent_step(tgt, h_tg, step.next_obs)
            _, m = lrn._loss_terms(params, target, step, q, q_ind, next_on, next_tg, key, n)
            tds.append(float(m["loss/td"]))
            l1s.append(float(m["loss/l1"]))
            q_tots.append(float(m["train/q_tot"]))
    np.testing.assert_allclose(metrics["loss/td"], np.mean(tds), rtol=1e-4)
    np.testing.assert_allclose(metrics["loss/l1"], np.mean(l1s), rtol=1e-4)
    np.testing.assert_allclose(metrics["train/q_tot"], np.mean(q_tots), rtol=1e-4, atol=1e-5)
    assert float(metrics["loss/td"]) > 0.0 and float(metrics["loss/l1"]) > 0.0
    # The intrinsic reward enters the target where alpha > 0.
    _, with_alpha = jax.jit(learner.sequence_loss)(params, target, runner, chunk, h0, key)
    assert float(with_alpha["train/intrinsic_reward"]) > 0.0
    assert float(with_alpha["loss/td"]) != pytest.approx(float(metrics["loss/td"]), rel=1e-6)


def test_history_sets_both_heads_utilities(learner, trained, env):
    runner = common.seed_slice(trained[1], 0)
    p = learner.policy_params(runner)
    obs = jax.random.normal(jax.random.key(4), (env.num_agents, env.observation_size))
    h1 = jax.tree.map(lambda x: jax.random.normal(jax.random.key(5), x.shape), learner.zero_hidden())
    _, (q0, ind0) = learner.agent_step(p, learner.zero_hidden(), obs)
    _, (q1, ind1) = learner.agent_step(p, h1, obs)
    assert float(jnp.abs(q0 - q1).max()) > 1e-3
    assert float(jnp.abs(ind0 - ind1).max()) > 0.0  # the individual heads are recurrent too
    # During pre-training Q^I is off: the utilities are the role head's alone.
    before = learner.policy_params(common.seed_slice(trained[0], 0))
    _, (_, ind_pre) = learner.agent_step(before, h1, obs)
    assert float(jnp.abs(ind_pre).max()) == 0.0


def test_chunks_hold_episode_starts_and_both_heads_stored_states(trained):
    _, after, _ = trained
    buf = common.seed_slice(after.buffer, 0)
    # One round of 2 chunks per iteration (4 steps per env), env e's round r in slot 2 r + e;
    # the ring of 64 // 4 = 16 chunks has just filled.
    assert (int(buf.size), int(buf.pos), int(buf.t)) == (2 * ITERATIONS, 0, 0)
    first = np.asarray(buf.data.first[: 2 * ITERATIONS])
    opens = np.array([r % 2 == 0 for r in range(ITERATIONS) for _ in range(2)])  # episodes of 8 steps
    np.testing.assert_array_equal(first[:, 0], opens)
    assert not first[:, 1:].any()
    for head in ("role", "individual"):
        norms = np.abs(np.asarray(buf.start[head][: 2 * ITERATIONS])).sum(axis=(1, 2))
        assert np.all(norms[opens] == 0.0) and np.all(norms[~opens] > 0.0), head
    assert after.hidden["role"].shape == (2, TINY.num_envs, 2, TINY.rnn_hidden)
    assert after.hidden["individual"].shape == (2, TINY.num_envs, 2, TINY.individual_hidden[0])


def test_smoke_roles_assigned_losses_finite_and_params_move(trained):
    runner, after, metrics = trained
    for k, v in metrics.items():
        assert bool(jnp.all(jnp.isfinite(v))), k
    np.testing.assert_array_equal(after.updates, [2 * (ITERATIONS - 1)] * 2)  # from iteration 1 on
    assert bool(after.assigned.all())
    np.testing.assert_array_equal(np.sort(np.asarray(after.roles), axis=-1), [[0, 1], [0, 1]])
    moved = jax.tree.map(lambda a, b: float(jnp.abs(a - b).max()), runner.params, after.params)
    assert all(v > 0 for v in jax.tree.leaves(moved)), moved  # the individual heads' too
    assert float(metrics["loss/l1"][:, -1].min()) > 0.0
    assert not runs.leaves_equal(common.seed_slice(after.params, 0), common.seed_slice(after.params, 1))


def test_act_threads_the_carry(learner, env, trained):
    params = learner.policy_params(common.seed_slice(trained[1], 0))
    state = jax.jit(env.reset)(jax.random.key(1))
    act = jax.jit(learner.act, static_argnums=4)
    o1, o2, o3 = (jax.random.normal(k, state.obs.shape) for k in jax.random.split(jax.random.key(2), 3))
    at = lambda obs, t: state.replace(obs=obs, step_count=jnp.asarray(t, jnp.int32))
    carry0 = learner.policy_init(params, state, jax.random.key(3))
    assert all(float(jnp.abs(x).max()) == 0.0 for x in jax.tree.leaves(carry0))
    key = jax.random.key(4)
    _, carry_a = act(params, carry0, at(o1, 0), key, True)
    _, carry_b = act(params, carry0, at(o2, 0), key, True)
    actions_a, end_a = act(params, carry_a, at(o3, 1), key, True)
    h_a, (q_a, _) = learner.agent_step(params, carry_a["hidden"], o3)
    _, (q_b, _) = learner.agent_step(params, carry_b["hidden"], o3)
    assert float(jnp.abs(q_a - q_b).max()) > 1e-3  # the history, not only o3, sets the utilities
    np.testing.assert_array_equal(actions_a, jnp.argmax(q_a, axis=-1))
    for head in ("role", "individual"):
        np.testing.assert_allclose(end_a["hidden"][head], h_a[head], rtol=1e-5, atol=1e-6)
    # Where an episode starts (step_count 0) the history is forgotten.
    _, fresh = act(params, carry0, at(o3, 0), key, True)
    for carry in (carry_a, carry_b):
        assert runs.leaves_equal(act(params, carry, at(o3, 0), key, True)[1], fresh)


@pytest.mark.parametrize(
    "override, field",
    [
        ({"individual_hidden": (4, 4)}, "individual_hidden"),
        ({"batch_size": 2, "seq_len": 4}, "batch_size"),
        ({"rnn_hidden": 0}, "rnn_hidden"),
    ],
)
def test_recurrent_config_errors(env, override, field):
    with pytest.raises(ValueError, match=field):
        rps.make_learner(dataclasses.replace(TINY, **override), env)


def test_defaults_stay_feed_forward():
    c = rps.Config()
    assert (c.recurrent, c.rnn_hidden, c.seq_len, c.individual_hidden) == (False, 64, 8, (32,))


@pytest.mark.slow  # the feed-forward resume is in the default suite (tests/test_train.py)
def test_train_py_resume_gives_the_same_run(tmp_path, monkeypatch):
    algo_cfg = dataclasses.replace(TINY, pretrain_steps=16)  # roles assigned in the first chunk
    cfg = lambda name: runs.tiny_config(tmp_path, name, "rps")
    whole = train.main(cfg("whole"), algo_cfg)
    _, saved = train.load_config(whole.run_dir)
    assert saved == algo_cfg and np.all(np.isfinite(whole.eval["eval/return"]))
    assert bool(whole.runner.assigned.all())
    saves = runs.kill_at_second_save(monkeypatch, cfg("killed"), algo_cfg)
    assert len(saves) == 1
    resumed = train.main(train.TrainConfig(resume=str(tmp_path / "killed"), progress=False))
    assert resumed.iteration == whole.iteration
    assert runs.leaves_equal(resumed.runner, whole.runner)  # both heads' GRU states included


# -- learning -----------------------------------------------------------------------

# R-PS's learning test's settings (tests/test_rps.py: num_roles 2, lr 3e-4, its rate grid's
# best) with the GRU heads, on the task and budget of the other recurrent options' tests.
# 3e-4 is the best rate of the recurrent grid too (tune-nav2-recurrent, 2026-12-22: 0.64 on
# its table against 0.50, 0.61 and 0.42 at 1e-4, 1e-3 and 3e-3; experiments/TUNING.md).
LEARN_RECURRENT = rps.Config(num_roles=2, lr=3e-4, recurrent=True)


@pytest.mark.slow
@learning.BOTH_SEED_SETS
def test_recurrent_rps_learns_navigation_2(tmp_path, seeds):
    """Each seed set vmapped in one train.py run, 200k env steps per seed on
    navigation-2, at LEARN_RECURRENT (fixed before the first run), each seed's
    greedy policy scored on 64 fresh episodes against random (0) and the
    scripted controller (1). Pass: mean normalised score >= 0.4, every seed >= 0.2.
    Measured 2026-12-21 18:00-18:29 UTC, the two sets side by side (train.py 1718 s
    and 1693 s, the default tests of this file beside them part of the time):
    seeds 0-4 mean 0.614 (worst 0.594), the second set 0.608 (worst 0.570); on 20
    more seeds drawn by the second set's rule (2026-12-24, experiments/LEARNING.md)
    0.621 [0.600, 0.641] (95% bootstrap), worst seed 0.531. The
    feed-forward heads at the same settings and measure: 0.631 (0.565) and 0.612
    (0.539), train.py 468 s and 483 s side by side; on the 20 more seeds 0.616 [0.594,
    0.638], 0.004 [-0.022, 0.031] below the GRU heads seed by seed."""
    out = learning.train_and_score("rps", LEARN_RECURRENT, "navigation-2", 200_000, seeds, tmp_path)
    s = out["normalised_score"]
    assert s.mean() >= 0.4 and s.min() >= 0.2, out
