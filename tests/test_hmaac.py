"""HMaAC: the losses on hand-worked values, the masked replay write, the
sub-task hand-back rule, config validation, a smoke run, and (slow) a
learning run on navigation-2 against a random policy."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import learning
from algorithms import hmaac, replay
from mamujoco_tasks import registry

LN2 = np.log(2.0)  # 0.693147
H_1 = -(0.75 * np.log(0.75) + 0.25 * np.log(0.25))  # entropy of (0.75, 0.25): 0.562335


def _two_agents():
    """B=1, A=2, S=2: agent 0 plays (0.5, 0.5), agent 1 (0.75, 0.25); min of the twins [[1, 1], [3, -1]]."""
    log_probs = jnp.log(jnp.array([[[0.5, 0.5], [0.75, 0.25]]]))
    q1 = jnp.array([[[1.0, 2.0], [3.0, 0.0]]])
    q2 = jnp.array([[[2.0, 1.0], [4.0, -1.0]]])
    return log_probs, q1, q2


def test_soft_target_eq5():
    log_probs, q1, q2 = _two_agents()
    rep = lambda x: jnp.concatenate([x] * 3)
    y = hmaac.soft_target(
        reward=jnp.array([1.0, -2.0, 0.0]),
        discount=jnp.array([0.9, 0.9, 0.5]),
        terminated=jnp.array([0.0, 1.0, 0.0]),
        next_log_probs=rep(log_probs),
        next_q1=rep(q1),
        next_q2=rep(q2),
        alpha=0.5,
        next_due=jnp.array([[True, True], [True, True], [True, False]]),
        next_subtask=jnp.array([[0, 0], [0, 0], [0, 1]]),
    )
    # Row 0, both agents pick anew: E_pi min Q = 0.5*1 + 0.5*1 = 1 and 0.75*3 + 0.25*(-1) = 2;
    # alpha * (H_0 + H_1) = 0.5 * (0.693147 + 0.562335) = 0.627741;
    # y = 1 + 0.9 * (1 + 0.627741) = 2.464967 and 1 + 0.9 * (2 + 0.627741) = 3.364967.
    np.testing.assert_allclose(y[0], [2.464967, 3.364967], atol=1e-5)
    # Row 1, terminated: y = r = -2 for both agents.
    np.testing.assert_allclose(y[1], [-2.0, -2.0], atol=1e-6)
    # Row 2, agent 1 holds sub-task 1 (min Q = -1, no entropy of its own); alpha H_0 = 0.346574;
    # y = 0 + 0.5 * (1 + 0.346574) = 0.673287 and 0.5 * (-1 + 0.346574) = -0.326713.
    np.testing.assert_allclose(y[2], [0.673287, -0.326713], atol=1e-5)
    assert abs(0.5 * (LN2 + H_1) - 0.627741) < 1e-6


def test_twin_critic_loss_eq6():
    # mean((1-1)^2, (2-3)^2) = 0.5 plus mean((0-1)^2, (4-3)^2) = 1: 1.5
    loss = hmaac.twin_critic_loss(jnp.array([1.0, 2.0]), jnp.array([0.0, 4.0]), jnp.array([1.0, 3.0]))
    np.testing.assert_allclose(loss, 1.5, atol=1e-6)


def test_high_actor_loss_eq7():
    log_probs, q1, q2 = _two_agents()
    loss = hmaac.high_actor_loss(log_probs, q1, q2, 0.5)
    # agent 0: 2 * 0.5 * (0.5 ln 0.5 - 1) = -1.346574
    # agent 1: 0.75 (0.5 ln 0.75 - 3) + 0.25 (0.5 ln 0.25 + 1) = -2.357881 + 0.076713 = -2.281168
    # mean over agents: -1.813871
    np.testing.assert_allclose(loss, -1.813871, atol=1e-5)
    # The critics are constants of the actor loss.
    g = jax.grad(lambda q: hmaac.high_actor_loss(log_probs, q, q2, 0.5))(q1)
    np.testing.assert_array_equal(g, 0.0)


def test_alpha_loss_gradient():
    log_probs, _, _ = _two_agents()
    # d/dlog_alpha = mean H - target = (0.693147 + 0.562335) / 2 - 0.5 = 0.127741: alpha falls.
    g = jax.grad(hmaac.alpha_loss)(jnp.zeros(()), log_probs, 0.5)
    np.testing.assert_allclose(g, 0.127741, atol=1e-5)


def test_maddpg_target_eq3():
    y = hmaac.maddpg_target(
        reward=jnp.array([[1.0, -1.0], [0.5, 0.0]]),
        terminated=jnp.array([0.0, 1.0]),
        next_q=jnp.array([[2.0, 4.0], [10.0, 10.0]]),
        gamma=0.9,
    )
    # [1 + 0.9*2, -1 + 0.9*4] = [2.8, 2.6]; terminated row: the rewards [0.5, 0]
    np.testing.assert_allclose(y, [[2.8, 2.6], [0.5, 0.0]], atol=1e-6)


def test_expected_pg_loss():
    # logits (0, ln 3): pi = (0.25, 0.75); -E_pi Q = -(0.25*4 + 0.75*0) = -1;
    # entropy 0.562335, coef 0.1: loss = -1 - 0.0562335 = -1.0562335
    loss = hmaac.expected_pg_loss(jnp.array([[[0.0, np.log(3.0)]]]), jnp.array([[[4.0, 0.0]]]), 0.1)
    np.testing.assert_allclose(loss, -1.0562335, atol=1e-5)


def test_add_masked_writes_only_masked_rows():
    buf = replay.init(jnp.zeros(()), 4)
    buf = hmaac._add_masked(buf, jnp.array([10.0, 11.0, 12.0]), jnp.array([True, False, True]))
    np.testing.assert_array_equal(buf.data, [10, 12, 0, 0])
    assert int(buf.pos) == 2 and int(buf.size) == 2
    buf = hmaac._add_masked(buf, jnp.array([20.0, 21.0, 22.0]), jnp.array([True, True, True]))
    np.testing.assert_array_equal(buf.data, [22, 12, 20, 21])  # wraps around
    assert int(buf.pos) == 1 and int(buf.size) == 4


@pytest.fixture(scope="module")
def env():
    return registry.make("navigation-2", backend="native", episode_length=8)


def test_due_rule(env):
    learner = hmaac.make_learner(hmaac.Config(high_level_period=3, smdp=True), env)
    state = env.reset(jax.random.key(0))
    # Put landmark 0 under robot 0, so robot 0's sub-task 0 is done and robot 1's is not.
    pos = learner.env.team.pos(state.physics)
    state = state.replace(task=state.task.replace(landmarks=state.task.landmarks.at[0].set(pos[0])))
    carry = hmaac.PolicyCarry(subtask=jnp.array([0, 0]), age=jnp.array([1, 1]))
    assert learner._due(state, carry).tolist() == [True, True]  # a new episode: everyone picks
    mid = state.replace(step_count=jnp.array(5))
    assert learner._due(mid, carry).tolist() == [True, False]  # SMDP: robot 0 is on its landmark
    assert learner._due(mid, carry._replace(age=jnp.array([0, 3]))).tolist() == [False, True]  # period over
    fixed = hmaac.make_learner(hmaac.Config(high_level_period=3), env)
    assert fixed._due(mid, carry).tolist() == [False, False]  # without smdp only the period counts


class _NoSubtasks:
    num_agents, action_size, observation_size = 2, 5, 4


@pytest.mark.parametrize(
    "overrides, field",
    [
        (dict(num_envs=0), "num_envs"),
        (dict(high_level_period=0), "high_level_period"),
        (dict(high_updates_per_iteration=0), "high_updates_per_iteration"),
        (dict(batch_size=20000), "batch_size"),
        (dict(buffer_size=64, num_envs=16, rollout_steps=10, batch_size=32), "buffer_size"),
        (dict(gamma=1.5), "gamma"),
        (dict(lr=0.0), "lr"),
        (dict(tau=0.0), "tau"),
        (dict(hidden=()), "hidden"),
        (dict(target_entropy_scale=1.0), "target_entropy_scale"),
    ],
)
def test_make_learner_rejects_bad_config(env, overrides, field):
    with pytest.raises(ValueError, match=field):
        hmaac.make_learner(dataclasses.replace(hmaac.Config(), **overrides), env)


def test_make_learner_needs_subtask_api():
    with pytest.raises(ValueError, match="sub-task API"):
        hmaac.make_learner(hmaac.Config(), _NoSubtasks())


def test_smoke_losses_finite_and_params_change(env):
    # c = 2 and 8-step episodes: each env makes a decision at steps 0, 2, 4, 6 of every episode.
    cfg = hmaac.Config(
        num_envs=4,
        rollout_steps=5,
        updates_per_iteration=2,
        high_updates_per_iteration=1,
        high_level_period=2,
        batch_size=16,
        buffer_size=200,
        lr=1e-3,
    )
    learner = hmaac.make_learner(cfg, env)
    assert learner.steps_per_iteration == 20
    runner0 = jax.jit(learner.init)(jax.random.key(0))
    iterate = jax.jit(learner.iterate)
    runner = runner0
    for _ in range(4):
        runner, metrics = iterate(runner)
    for k, v in metrics.items():
        assert np.isfinite(v), k
    for k in ("train/episode_return", "train/high_critic_loss", "train/high_actor_loss", "train/low_critic_loss"):
        assert k in metrics
    for name in ("high_actor", "high_critic", "high_critic_target", "log_alpha", "low_actor", "low_critic"):
        before, after = getattr(runner0.params, name), getattr(runner.params, name)
        moved = max(float(jnp.abs(a - b).max()) for a, b in zip(jax.tree.leaves(after), jax.tree.leaves(before)))
        assert moved > 0, name
    # 4 iterations x 5 steps x 4 envs / c = 40 decisions, all of length 2, none terminated
    # (truncations bootstrap), and everyone picks anew at the next decision.
    hb = runner.high_buffer
    assert int(hb.size) == 40
    # Each level updates once its buffer holds a batch: the high level from the second
    # iteration (10 decisions an iteration), once each; the low level from the first, twice.
    count = lambda opt: int(optax.tree_utils.tree_get(opt, "count"))
    assert count(runner.opt.high_critic) == count(runner.opt.high_actor) == 3
    assert count(runner.opt.low_critic) == count(runner.opt.low_actor) == 8
    np.testing.assert_allclose(hb.data.discount[:40], cfg.gamma**2, rtol=1e-6)
    assert not hb.data.terminated[:40].any()
    assert hb.data.next_due[:40].all()
    # 8-step episodes ended twice per env: the intrinsic reward of those steps is computed
    # on the pre-reset state (a post-reset one would jump by up to 10 per metre moved).
    lb = runner.low_buffer
    assert int(lb.size) == 80
    assert float(jnp.abs(lb.data.reward[:80]).max()) < 1.5
    # The policy runs the hierarchy: sub-tasks are valid and held between decisions.
    params = learner.policy_params(runner)
    state = env.reset(jax.random.key(3))
    carry = learner.policy_init(params, state, jax.random.key(4))
    actions, carry = learner.act(params, carry, state, jax.random.key(5), True)
    assert actions.shape == (2,) and actions.dtype == jnp.int32
    assert carry.age.tolist() == [1, 1] and set(carry.subtask.tolist()) <= {0, 1}


def test_flat_ablation_trains_the_low_level_on_the_env_reward(env):
    cfg = hmaac.Config(
        num_envs=4, rollout_steps=5, updates_per_iteration=2, batch_size=16, buffer_size=200, lr=1e-3, flat=True
    )
    learner = hmaac.make_learner(cfg, env)
    runner0 = jax.jit(learner.init)(jax.random.key(0))
    iterate = jax.jit(learner.iterate)
    runner = runner0
    for _ in range(4):
        runner, metrics = iterate(runner)
    assert "train/high_critic_loss" not in metrics and np.isfinite(metrics["train/low_critic_loss"])
    for name, moves in (("high_actor", False), ("high_critic", False), ("low_actor", True), ("low_critic", True)):
        before, after = getattr(runner0.params, name), getattr(runner.params, name)
        moved = max(float(jnp.abs(a - b).max()) for a, b in zip(jax.tree.leaves(after), jax.tree.leaves(before)))
        assert (moved > 0) == moves, name
    lb = runner.low_buffer
    # no goal reaches the low level, and its reward is the env's (navigation's distance
    # penalty: negative, where the intrinsic reward of eqs. 1-2 would be a progress term)
    assert not lb.data.goal[:80].any() and not lb.data.next_goal[:80].any()
    assert float(lb.data.reward[:80].max()) < 0


LEARN_NAV2 = hmaac.Config(lr=3e-4)
"""tune-nav2's best rate for HMaAC (experiments/TUNING.md), the rule every learner's test follows."""
LEARN_COV = hmaac.Config(lr=1e-3)
"""tune-cov2x5's best rate for HMaAC, the same rule (flat there: 0.65-0.66 at every rate)."""


@pytest.mark.slow
@learning.BOTH_SEED_SETS
def test_learns_navigation_2(tmp_path, seeds):
    """5 seeds vmapped (the first set fixed before the first run, the second
    drawn by rule: tests/learning.py), 200k env steps each, the default
    Config (gamma 0.95, buffers of 10,000; 40 updates per 160 env steps) at
    LEARN_NAV2's lr 3e-4, each seed's greedy hierarchy scored on 64 fresh
    episodes against random (0) and the scripted controller (1). Pass: mean
    >= 0.7 and every seed >= 0.4. Measured at lr 3e-4 (2026-12-21, both sets side by
    side, 1640 s of pytest each, load 2-3): seeds 0-4 mean 0.867, worst 0.752; second
    seeds mean 0.855, worst 0.793; on 20 more seeds drawn by the second set's rule
    (2026-12-24, experiments/LEARNING.md) 0.850 [0.819, 0.880] (95% bootstrap), worst
    seed 0.723, 0.053 [0.021, 0.087] below MAAC's test on the same seeds. At the
    paper's lr 1e-4, the default, until then (2026-12-14 15:20-15:48 UTC, load
    1.6-4): seeds 0-4 mean 0.745, worst 0.700 (train.py 801 s); second seeds
    mean 0.768, worst 0.698 (1442 s for both). On 2026-12-18 (a new machine, mujoco
    4.1.0, load 3.7-5.7): seeds 0-4 0.759, worst 0.735 (1488 s); second seeds 0.747,
    worst 0.668 (1771 s)."""
    out = learning.train_and_score("hmaac", LEARN_NAV2, "navigation-2", 200_000, seeds, tmp_path)
    assert out["normalised_score"].mean() >= 0.7, out
    assert out["normalised_score"].min() >= 0.4, out


@pytest.mark.slow
@learning.BOTH_SEED_SETS
def test_learns_coverage_2x5(tmp_path, seeds):
    """The same measure on coverage-2x5 (2 pan-tilt sensors, 5 moving
    targets; latest version): 5 seeds vmapped, 200k env steps each,
    LEARN_COV, 64 fresh episodes per seed. Pass: mean >= 0.5.
    Measured (2026-12-14 18:16-18:43 UTC, both sets side by side with a
    third run, load 4-5; train.py about 1550 s each): seeds 0-4 mean 0.655,
    worst 0.584 (greedy 100-111, random 42-54, scripted 133-138); second
    set mean 0.662, worst 0.637. Rerun on a new machine with mujoco 4.2.0
    (2026-12-20 23:56-00:25 UTC, both sets side by side, train.py 1730 s
    each): the same per-seed scores to three digits. All of that at the defaults' lr 1e-4;
    since 2026-12-21 at LEARN_COV's 1e-3: second set 0.658 (worst 0.641), train.py 1112 s
    beside two training runs; seeds 0-4 0.650 (worst 0.575), train.py 1070 s alone, the
    figures tune-cov2x5's run of this setting gives on this measure. On 20 more seeds
    drawn by the second set's rule (2026-12-24, experiments/LEARNING.md) 0.665 [0.652,
    0.679] (95% bootstrap), worst seed 0.614, 0.143 [0.062, 0.240] above HiT-MAC's
    900k test on the same seeds."""
    out = learning.train_and_score("hmaac", LEARN_COV, "coverage-2x5", 200_000, seeds, tmp_path)
    assert out["normalised_score"].mean() >= 0.5, out


def test_levels_probe_fixes_the_assignment_and_counts_its_spread(env):
    from experiments import hmaac_levels

    learner = hmaac.make_learner(hmaac.Config(hidden=(8,)), env)
    runner = jax.jit(learner.init)(jax.random.key(0))
    params = learner.policy_params(runner)
    key = jax.random.key(1)
    state = env.reset(key)
    fixed = hmaac_levels.FixedAssignment(learner)
    actions, _ = fixed.act(params, fixed.policy_init(params, state, key), state, key, True)
    want, _ = learner._low_act(params.low_actor, state, jnp.arange(2, dtype=jnp.int32), key, True)
    np.testing.assert_array_equal(actions, want)  # robot i is sent to landmark i
    out = jax.jit(lambda k: hmaac_levels.levels(learner, runner, env, k, 4))(key)
    assert np.isfinite(out["learned"]) and np.isfinite(out["fixed"])
    assert 1.0 <= float(out["spread"]) <= 2.0 and 0.0 <= float(out["follows_q"]) <= 1.0
    assert float(out["q_range"]) >= 0.0


def test_own_view_gives_each_agent_its_row_of_the_subtasks(env):
    learner = hmaac.make_learner(hmaac.Config(high_own_view=True, hidden=(8,)), env)
    state = env.reset(jax.random.key(2))
    rows = learner._high_actor_in(learner._high_state(state))  # [A, G + S K + A]
    g, s, k = env.global_state_size, env.num_subtasks, 2
    assert rows.shape == (2, g + s * k + 2)
    for landmark in range(s):  # agent i's block: every landmark in its own body frame
        want = env.subtask_obs(state, jnp.full(2, landmark, jnp.int32))  # [A, K]
        np.testing.assert_allclose(rows[:, g + landmark * k : g + (landmark + 1) * k], want)
    np.testing.assert_array_equal(rows[0, :g], rows[1, :g])
    assert not np.allclose(rows[0, g : g + s * k], rows[1, g : g + s * k])
    small = dict(
        num_envs=2,
        rollout_steps=5,
        batch_size=8,
        buffer_size=64,
        high_level_period=2,
        updates_per_iteration=1,
        high_updates_per_iteration=1,
    )
    learner = hmaac.make_learner(dataclasses.replace(learner.config, **small), env)
    runner = jax.jit(learner.init)(jax.random.key(0))
    iterate = jax.jit(learner.iterate)
    for _ in range(3):
        runner, metrics = iterate(runner)
    assert int(runner.high_buffer.size) >= 8 and np.isfinite(float(metrics["train/high_critic_loss"]))


def test_soft_target_takes_a_per_agent_reward():
    log_probs, q1, q2 = _two_agents()
    args = (
        jnp.array([0.5]),
        jnp.array([0.0]),
        log_probs,
        q1,
        q2,
        0.0,
        jnp.array([[True, True]]),
        jnp.zeros((1, 2), int),
    )
    team = hmaac.soft_target(jnp.array([1.0]), *args)
    per_agent = hmaac.soft_target(jnp.array([[1.0, -2.0]]), *args)
    np.testing.assert_allclose(per_agent, team + jnp.array([[0.0, -3.0]]), atol=1e-6)


def test_shared_subtask():
    got = hmaac.shared_subtask(jnp.array([[2, 0, 2], [0, 1, 2], [1, 1, 1]]))
    np.testing.assert_array_equal(got, [[1, 0, 1], [0, 0, 0], [1, 1, 1]])


def test_conflict_penalty_is_charged_to_each_agent_that_shares_its_subtask(env):
    """One iteration from the same key, penalty 0 and 1: the decisions are the same, and each
    agent's high-level reward differs by the discounted count of the steps it shared its landmark."""
    small = dict(num_envs=8, rollout_steps=6, batch_size=8, buffer_size=64, high_level_period=3, hidden=(8,))
    bufs = []
    for penalty in (0.0, 1.0):
        learner = hmaac.make_learner(hmaac.Config(high_conflict_penalty=penalty, **small), env)
        runner, _ = jax.jit(learner.iterate)(jax.jit(learner.init)(jax.random.key(3)))
        bufs.append(runner.high_buffer)
    team, own = bufs
    n = int(team.size)
    assert n == int(own.size) >= 8 and team.data.reward.shape == (64,) and own.data.reward.shape == (64, 2)
    np.testing.assert_array_equal(team.data.subtask[:n], own.data.subtask[:n])
    sub = np.asarray(own.data.subtask[:n])
    shared = (sub[:, 0] == sub[:, 1])[:, None].astype(np.float32)  # [n, 1]: both agents or neither
    steps = (1.0 - np.asarray(own.data.discount[:n])) / (1.0 - 0.95)  # sum_j gamma**j over the decision
    want = np.asarray(team.data.reward[:n])[:, None] - shared * steps[:, None]
    np.testing.assert_allclose(np.asarray(own.data.reward[:n]), np.broadcast_to(want, (n, 2)), rtol=1e-5, atol=1e-5)
    assert 0 < shared.sum() < n  # both cases occur
    with pytest.raises(ValueError, match="high_conflict_penalty"):
        hmaac.make_learner(hmaac.Config(high_conflict_penalty=-1.0), env)


def test_local_low_critic_sees_only_the_agents_own_row(env):
    learner = hmaac.make_learner(hmaac.Config(low_critic_local=True, hidden=(8,)), env)
    state = env.reset(jax.random.key(4))
    sub = jnp.array([1, 0], jnp.int32)
    goal = env.subtask_obs(state, sub)
    rows = learner._low_critic_in(env.global_state(state), state.obs, goal, jnp.array([3, 1], jnp.int32))
    np.testing.assert_array_equal(rows, learner._low_actor_in(state.obs, goal))  # no state, no actions
    small = dict(num_envs=2, rollout_steps=5, batch_size=8, buffer_size=64, updates_per_iteration=1)
    learner = hmaac.make_learner(dataclasses.replace(learner.config, **small), env)
    runner, metrics = jax.jit(learner.iterate)(jax.jit(learner.init)(jax.random.key(0)))
    runner, metrics = jax.jit(learner.iterate)(runner)
    assert np.isfinite(float(metrics["train/low_critic_loss"]))
