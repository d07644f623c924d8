"""HiT-MAC: the assignment and how long it is held, the coordinator's and the
executor's losses on hand-worked values, the approximate-marginal-
contribution pool, config and task checks, a smoke run on coverage-2x1,
train.py / --resume / eval.py, and (slow) a five-seed learning run on
coverage-2x5 scored against random and scripted policies."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import eval as eval_script
import learning
import runs
import train
from algorithms import hitmac, mappo
from mamujoco_tasks import registry, wrappers

LN2 = np.log(2.0)  # 0.693147
H_1 = -(0.75 * np.log(0.75) + 0.25 * np.log(0.25))  # entropy of (0.75, 0.25): 0.562335

# 20-step episodes, k = 5: four decisions an episode; one iteration is 2 envs x 2 decisions x 5 steps.
TINY = hitmac.Config(num_envs=2, decisions_per_iteration=2, period=5, hidden=8, lr=1e-3)
TINY_TASK = dict(episode_length=20)
LEARN = hitmac.Config(lr=1e-3)
"""The learning test's settings: the defaults at tune-cov2x5-hitmac's best rate
(experiments/TUNING.md); until 2026-12-21 lr 1e-3 with hidden 64, found by hand."""


# -- the assignment ------------------------------------------------------------


def test_assign_from_scores():
    # Sensor 0: target 0 scores (0, 1) -> tracked, target 1 (2, 0) -> not;
    # sensor 1: target 0 ties (0, 0) -> not, target 1 (-1, 3) -> tracked.
    logits = jnp.array([[[0.0, 1.0], [2.0, 0.0]], [[0.0, 0.0], [-1.0, 3.0]]])
    got = hitmac.assign(logits, jax.random.key(0), True)
    assert got.tolist() == [[True, False], [False, True]]
    # Sampled: near-certain scores are followed, whatever the key.
    sure = jnp.array([[[0.0, 30.0], [30.0, 0.0]]])
    for seed in range(3):
        assert hitmac.assign(sure, jax.random.key(seed), False).tolist() == [[True, False]]


@pytest.fixture(scope="module")
def env():
    return registry.make("coverage-2x1", backend="native", **TINY_TASK)


@pytest.fixture(scope="module")
def learner(env):
    return hitmac.make_learner(TINY, env)


def _scored_params(learner, env, bias):
    """Coordinator weights all zero but the logit head's bias: every pair scores `bias`."""
    one = env.reset(jax.random.key(0))
    p = learner.coordinator.init(jax.random.key(1), learner.coordinator_rows(one))
    p = jax.tree.map(jnp.zeros_like, p)
    p["params"]["Dense_0"]["bias"] = jnp.asarray(bias)
    mask = jnp.ones((2, 1), bool)
    e = learner.executor.init(jax.random.key(2), learner.executor_rows(one, mask)[0], mask[0])
    return hitmac.Params(coordinator=p, executor=e)


def test_assignment_is_held_for_k_steps(learner, env):
    # Every pair scores (0, 1): a new assignment is "all tracked". Start from "none tracked", 3
    # steps old, mid-episode: steps with age 3 and 4 keep it; at age k = 5 it is redrawn.
    params = _scored_params(learner, env, [0.0, 1.0])
    state = env.reset(jax.random.key(3)).replace(step_count=jnp.array(7))
    carry = hitmac.PolicyCarry(jnp.zeros((2, 1), bool), jnp.array(3))
    act = jax.jit(lambda c, s, k: learner.act(params, c, s, k, True))
    held = []
    for t in range(4):
        _, carry = act(carry, state, jax.random.key(t))
        held.append((bool(carry.assign.any()), int(carry.age)))
    assert held == [(False, 4), (False, 5), (True, 1), (True, 2)]
    # An episode's first step draws a new one, whatever the age.
    fresh = hitmac.PolicyCarry(jnp.zeros((2, 1), bool), jnp.array(1))
    _, fresh = act(fresh, state.replace(step_count=jnp.array(0)), jax.random.key(9))
    assert fresh.assign.all() and int(fresh.age) == 1


# -- the losses on hand-worked values ---------------------------------------------


def test_joint_log_prob_sums_over_pairs():
    # pair 0 logits (0, 0), not assigned: ln 0.5; pair 1 (0, ln 3), assigned: ln 0.75.
    logp, ent = hitmac.joint_log_prob(jnp.array([[[0.0, 0.0], [0.0, np.log(3.0)]]]), jnp.array([[False, True]]))
    np.testing.assert_allclose(logp, [np.log(0.5) + np.log(0.75)], atol=1e-6)  # -0.980829
    np.testing.assert_allclose(ent, [LN2 + H_1], atol=1e-6)  # 1.255482


def test_a2c_loss():
    args = dict(
        log_prob=jnp.array([-1.0, -2.0]),
        entropy=jnp.array([0.5, 1.0]),
        value=jnp.array([1.0, 0.0]),
        returns=jnp.array([2.0, 1.0]),
        advantage=jnp.array([1.0, -1.0]),
        entropy_coef=0.1,
        value_coef=0.5,
    )
    total, policy, value = hitmac.a2c_loss(**args)
    # policy: -mean(-1 * 1, -2 * -1) - 0.1 * mean(0.5, 1) = -0.5 - 0.075 = -0.575
    np.testing.assert_allclose(policy, -0.575, atol=1e-6)
    # value: mean(0.5 * 1^2, 0.5 * 1^2) = 0.5; total = -0.575 + 0.5 * 0.5 = -0.325
    np.testing.assert_allclose(value, 0.5, atol=1e-6)
    np.testing.assert_allclose(total, -0.325, atol=1e-6)
    # Advantages and returns are constants of the loss.
    g = jax.grad(lambda a: hitmac.a2c_loss(**{**args, "advantage": a})[0])(args["advantage"])
    np.testing.assert_array_equal(g, 0.0)


def test_coordinator_loss_on_a_toy():
    # Two decisions of k = 2 steps, gamma 0.9: a decision is discounted by 0.81; lambda 1.
    # A_1 = 1 + 0.81 * 3 - 2 = 1.43
    # A_0 = 0.5 + 0.81 * 2 - 1 + 0.81 * 1.43 = 1.12 + 1.1583 = 2.2783
    adv, ret = hitmac.decision_gae(
        reward=jnp.array([0.5, 1.0]),
        value=jnp.array([1.0, 2.0]),
        next_value=jnp.array([2.0, 3.0]),
        terminated=jnp.array([False, False]),
        done=jnp.array([False, False]),
        gamma=0.9,
        period=2,
        lam=1.0,
    )
    np.testing.assert_allclose(adv, [2.2783, 1.43], atol=1e-5)
    np.testing.assert_allclose(ret, [3.2783, 3.43], atol=1e-5)
    # Both decisions assign one sensor, one target (logits (0, ln 3), tracked: log pi = ln 0.75,
    # H = 0.562335). Policy: -mean(ln 0.75 * A) - 0.01 H = 0.287682 * 1.85415 - 0.005623 = 0.527782;
    # value: mean(0.5 * 2.2783^2, 0.5 * 1.43^2) = (2.595325 + 1.02245) / 2 = 1.808887;
    # total = 0.527782 + 0.5 * 1.808887 = 1.432226.
    logits = jnp.array([[[0.0, np.log(3.0)]]] * 2)
    logp, ent = hitmac.joint_log_prob(logits, jnp.array([[True], [True]]))
    total, policy, value = hitmac.a2c_loss(logp, ent, jnp.array([1.0, 2.0]), ret, adv, 0.01, 0.5)
    np.testing.assert_allclose(policy, 0.527782, atol=1e-5)
    np.testing.assert_allclose(value, 1.808887, atol=1e-5)
    np.testing.assert_allclose(total, 1.432226, atol=1e-5)


def test_executor_reward_and_loss_on_a_toy():
    # Sensor 0 tracks targets 0 and 2: (1 + 5) / 2 = 3; sensor 1 tracks none: 0.
    r = hitmac.mean_over_assigned(
        jnp.array([[1.0, 3.0, 5.0], [2.0, 2.0, 2.0]]), jnp.array([[True, False, True], [False, False, False]])
    )
    np.testing.assert_allclose(r, [3.0, 0.0])
    # One sensor, two steps, gamma 0.5, lambda 1; step 1 ends the episode by truncation
    # (bootstraps from V(s'_1) = 4) and step 0's recursion continues into it:
    # A_1 = 0 + 0.5 * 4 - 1 = 1; A_0 = 3 + 0.5 * 1 - 2 + 0.5 * 1 = 2.
    adv, ret = mappo.gae(
        jnp.array([3.0, 0.0]),
        jnp.array([2.0, 1.0]),
        jnp.array([1.0, 4.0]),
        jnp.array([False, False]),
        jnp.array([False, True]),
        0.5,
        1.0,
    )
    np.testing.assert_allclose(adv, [2.0, 1.0], atol=1e-6)
    # Actions from logits (0, 0, ln 2): pi = (0.25, 0.25, 0.5); took 2 then 0:
    # policy = -(ln 0.5 * 2 + ln 0.25 * 1) / 2 - 0 = (1.386294 + 1.386294) / 2 = 1.386294;
    # value = mean(0.5 (4 - 2)^2, 0.5 (2 - 1)^2) = (2 + 0.5) / 2 = 1.25.
    logits = jnp.array([[[0.0, 0.0, np.log(2.0)]]] * 2)
    logp, ent = hitmac.joint_log_prob(logits, jnp.array([[2], [0]]))
    _, policy, value = hitmac.a2c_loss(logp, ent, jnp.array([2.0, 1.0]), ret, adv, 0.0, 0.5)
    np.testing.assert_allclose(policy, 1.386294, atol=1e-5)
    np.testing.assert_allclose(value, 1.25, atol=1e-6)


def test_coalition_pool():
    # W = 1, q = k = (0, 1, 2), v = (1, 3, 5).
    q = jnp.array([[0.0], [1.0], [2.0]])
    v = jnp.array([[1.0], [3.0], [5.0]])
    pool = hitmac.coalition_pool(q, q, v)
    # p = 0: empty coalition, 0. p = 1: {0} attends to itself: v_0 = 1.
    # p = 2: {0, 1}: row 0 scores (0, 0) -> (1 + 3) / 2 = 2; row 1 scores (0, 1) ->
    # (1 + 3e) / (1 + e) = 9.154845 / 3.718282 = 2.462117; summed 4.462117.
    np.testing.assert_allclose(pool[:, 0], [0.0, 1.0, 4.462117], atol=1e-5)
    # A pair's contribution never depends on the pairs after it.
    jac = jax.jacobian(lambda x: hitmac.coalition_pool(x, x, x)[:, 0])(jnp.array([[0.3], [-0.2], [0.7]]))[..., 0]
    assert np.all(np.triu(np.asarray(jac)) == 0.0)


# -- checks ------------------------------------------------------------------------------


class _NoSubtasks:
    num_agents, action_size = 2, 5


@pytest.mark.parametrize(
    "overrides, field",
    [
        ({"num_envs": 0}, "num_envs"),
        ({"period": 0}, "period"),
        ({"gamma": 1.5}, "gamma"),
        ({"lr": 0.0}, "lr"),
        ({"executor_batch_envs": 3}, "executor_batch_envs .3. must divide num_envs .2."),
        ({"executor_pretrain_steps": -1}, "executor_pretrain_steps"),
    ],
)
def test_make_learner_rejects_bad_config(env, overrides, field):
    with pytest.raises(ValueError, match=field):
        hitmac.make_learner(dataclasses.replace(TINY, **overrides), env)


def test_make_learner_needs_subtasks_and_whole_decisions(env):
    with pytest.raises(ValueError, match="sub-task API.*num_subtasks"):
        hitmac.make_learner(hitmac.Config(), _NoSubtasks())
    nav = registry.make("navigation-2", backend="native")
    with pytest.raises(ValueError, match="coordinator_pair_state needs env.subtask_state"):
        hitmac.make_learner(dataclasses.replace(TINY, coordinator_pair_state=True), nav)
    with pytest.raises(ValueError, match="period .3. must divide the env's episode_length .20."):
        hitmac.make_learner(dataclasses.replace(TINY, period=3), env)


def test_coordinator_pair_state_rows_see_unmasked_pairs(learner, env):
    """With `coordinator_pair_state` the coordinator's pair block is the task's unmasked
    `subtask_state`; without it, the sensors' own observation blocks, zero where a target
    is unseen. Everything before the block (global state, ids) is the same."""
    paired = hitmac.make_learner(dataclasses.replace(TINY, coordinator_pair_state=True), env)
    states = jax.vmap(env.reset)(jax.random.split(jax.random.key(0), 8))
    pair = jax.vmap(env.subtask_state)(states)  # [8, 2, 1, K]: coverage-2x1
    k = pair.shape[-1]
    rows = jax.vmap(paired.coordinator_rows)(states).reshape(pair.shape[:-1] + (-1,))
    masked = jax.vmap(learner.coordinator_rows)(states).reshape(pair.shape[:-1] + (-1,))
    np.testing.assert_array_equal(rows[..., -k:], pair)
    np.testing.assert_array_equal(masked[..., -k:], jax.vmap(learner.target_obs)(states))
    np.testing.assert_array_equal(rows[..., :-k], masked[..., :-k])
    # Some sensor does not perceive the target in some of the 8 resets: the two blocks differ.
    assert not np.array_equal(rows[..., -k:], masked[..., -k:])


# -- runs ------------------------------------------------------------------------------------


def _moved(before, after) -> float:
    """The largest change of any leaf between two parameter trees."""
    return max(float(jnp.abs(a - b).max()) for a, b in zip(jax.tree.leaves(after), jax.tree.leaves(before)))


def test_collection_bootstraps_from_the_next_step_and_the_pre_reset_state():
    # One executor pass per env step: inside a decision a step's bootstrap value is the next
    # step's value under the same mask; on the decision's last step, where the 20-step episode
    # is truncated here, it is the pass on the pre-reset state, not on the state reset to.
    # Navigation-2: every robot sees every landmark, so the rows tell the states apart.
    learner = hitmac.make_learner(TINY, registry.make("navigation-2", backend="native", **TINY_TASK))
    runner = jax.jit(learner.init)(jax.random.key(0))
    decide = jax.jit(lambda s, k: learner._decision(runner.params, s, k, jnp.array(False)))
    state = runner.env_state
    for d in range(4):  # the episode's four decisions of k = 5 steps
        state, (_, steps) = decide(state, jax.random.key(d))
    assert bool(steps.done[-1].all()) and not bool(steps.done[:-1].any())
    np.testing.assert_array_equal(steps.next_value[:-1], steps.value[1:])
    _, _, pre_reset = learner._executor_pass(runner.params, wrappers.final_state(state), steps.mask[-1])
    _, _, reset = learner._executor_pass(runner.params, state, steps.mask[-1])
    np.testing.assert_allclose(steps.next_value[-1], pre_reset, rtol=1e-6, atol=1e-7)
    assert not np.allclose(pre_reset, reset)
    # Where an episode terminates inside a decision (env 1 blows up), the next step acts from
    # the state reset to; only the decision's last step takes the pre-reset one.
    start = runner.env_state
    start = start.replace(physics=start.physics.replace(qvel=start.physics.qvel.at[1].set(1e6)))
    mask = jnp.ones_like(steps.mask[0])  # every landmark assigned: no row is masked to zero
    carry = (start, *learner._executor_pass(runner.params, start, mask))
    env_step = jax.jit(learner._env_step)
    env_1_rows = lambda s: learner.executor_rows(jax.tree.map(lambda x: x[1], s), mask[1])
    for last in (False, True):
        (nxt, rows, _, _), (step, _) = env_step(runner.params, mask, carry, (jax.random.key(5), jnp.array(last)))
        assert step.terminated.tolist() == [False, True]
        pre_reset_rows, reset_rows = env_1_rows(wrappers.final_state(nxt)), env_1_rows(nxt)
        want, other = (pre_reset_rows, reset_rows) if last else (reset_rows, pre_reset_rows)
        np.testing.assert_array_equal(rows[1], want)
        assert not np.allclose(rows[1], other)


def test_smoke_losses_finite_and_params_change(learner):
    assert learner.steps_per_iteration == 20
    runner0 = jax.jit(learner.init)(jax.random.key(0))
    iterate = jax.jit(learner.iterate)
    runner = runner0
    for _ in range(3):  # 60 steps: the 20-step episodes end three times, at decision boundaries
        runner, metrics = iterate(runner)
    for k, v in metrics.items():
        assert np.isfinite(v), k
    for k in ("train/coordinator_loss", "train/executor_loss", "train/team_reward", "train/tracking_reward"):
        assert k in metrics
    for name in ("coordinator", "executor"):
        assert _moved(getattr(runner0.params, name), getattr(runner.params, name)) > 0, name
    assert 0.0 <= float(metrics["train/targets_per_sensor"]) <= 1.0  # coverage-2x1: one target


@pytest.mark.parametrize("batch_envs, steps", [(1, 2), (2, 1)])
def test_executor_takes_one_step_per_env_group(env, batch_envs, steps):
    # TINY's 2 envs: one executor gradient step per env's rollout (the reference's
    # ratio), or one on both; the coordinator takes one step per iteration either way.
    learner = hitmac.make_learner(dataclasses.replace(TINY, executor_batch_envs=batch_envs), env)
    runner, metrics = jax.jit(learner.iterate)(jax.jit(learner.init)(jax.random.key(0)))
    assert int(optax.tree_utils.tree_get(runner.opt.executor, "count")) == steps
    assert int(optax.tree_utils.tree_get(runner.opt.coordinator, "count")) == 1
    assert np.isfinite(metrics["train/executor_loss"])


def test_two_stages_train_one_level_each(env):
    # Stage 1 is one iteration (20 env steps): the executors alone, on the reference's
    # goals; from the second iteration on, the coordinator alone.
    learner = hitmac.make_learner(dataclasses.replace(TINY, executor_pretrain_steps=20), env)
    iterate = jax.jit(learner.iterate)
    r0 = jax.jit(learner.init)(jax.random.key(0))
    r1, m1 = iterate(r0)
    r2, m2 = iterate(r1)
    assert int(r1.steps) == 20 and int(r2.steps) == 40
    assert float(m1["train/pretraining"]) == 1.0 and float(m2["train/pretraining"]) == 0.0
    assert _moved(r0.params.executor, r1.params.executor) > 0
    assert _moved(r0.params.coordinator, r1.params.coordinator) == 0
    assert _moved(r1.params.executor, r2.params.executor) == 0
    assert _moved(r1.params.coordinator, r2.params.coordinator) > 0


def test_stage_one_goals_are_every_target_then_those_in_range():
    env = registry.make("coverage-2x5", backend="native")
    learner = hitmac.make_learner(dataclasses.replace(TINY, period=10), env)
    state = env.reset(jax.random.key(3))
    _, dist, _ = env.view(state.physics, state.task)
    assert learner.pretrain_goals(state).all()  # an episode's first step
    later = state.replace(step_count=state.step_count + 10)
    np.testing.assert_array_equal(learner.pretrain_goals(later), dist <= env.config.sensor_range)
    # The coordinator's unmasked pair state agrees with the sensor's own block where it perceives.
    full, seen = env.subtask_state(state), jnp.stack([env.subtask_obs(state, jnp.full(2, j)) for j in range(5)], 1)
    visible = full[..., 3] > 0
    np.testing.assert_allclose(jnp.where(visible[..., None], full, 0.0), seen, atol=1e-6)


def tiny_train(runs_dir, name, **kw) -> train.TrainConfig:
    """Two chunks of one iteration (20 env steps each), evaluated and checkpointed after each."""
    return runs.tiny_config(runs_dir, name, "hitmac", task="coverage-2x1", task_overrides=("episode_length=20",), **kw)


@pytest.fixture(scope="module")
def whole(tmp_path_factory):
    return train.main(tiny_train(tmp_path_factory.mktemp("runs"), "whole"), TINY)


def test_trains_resumes_exactly_and_evaluates(whole, tmp_path, monkeypatch):
    assert whole.iteration == 2 and np.isfinite(whole.eval["eval/return"]).all()
    # Kill the run while it saves its second checkpoint; the resumed run redoes chunk 2.
    saves = runs.kill_at_second_save(monkeypatch, tiny_train(tmp_path, "killed"), TINY)
    run_dir = str(tmp_path / "killed")
    assert saves == [1]
    resumed = train.main(train.TrainConfig(resume=run_dir, progress=False))
    assert resumed.iteration == 2
    assert runs.leaves_equal(resumed.runner, whole.runner)  # params, optimiser states, env states, key
    assert runs.same_logs(run_dir, whole.run_dir)
    out = eval_script.main(eval_script.EvalConfig(checkpoint=whole.run_dir, episodes=2))
    assert out["return"].shape == (1, 2) and np.all(np.isfinite(out["return"]))


@pytest.mark.slow
@learning.BOTH_SEED_SETS
def test_learns_coverage_2x5(tmp_path, seeds):
    """Each seed set (tests/learning.py) vmapped in one train.py run on coverage-2x5,
    900k env steps per seed (7500 iterations x 6 envs x 20 steps), then the greedy
    hierarchy scored on 64 fresh episodes per seed against the uniform random policy (0)
    and the scripted controller (1). Margin: mean normalised score >= 0.3.

    At the earlier budget, 180k, HiT-MAC sat at random level (2026-12-18: seeds 0-4 mean
    -0.005, second set 0.105). Its curve on this test's measure, each budget a train.py run
    resumed from the previous one (2026-12-18, load 4-8; experiments/LEARNING.md), mean
    over seeds at 180k, 360k, 540k, 720k, 900k: seeds 0-4 -0.005, 0.099, 0.284, 0.272, 0.360
    (worst -0.004: seed 3's greedy coordinator mostly assigns no target); second set 0.105, 0.173,
    0.193, 0.388, 0.554 (worst 0.316). 900k was the end of that run, fixed before it
    started. Seeds 0-4 went on to 0.303, 0.381, 0.244 at 1.08M, 1.26M, 1.44M: the greedy
    hierarchy swings by up to 0.5 per seed between budgets, so the margin over 0.3 on seeds
    0-4 is thin, and the greedy coordinator is still all or none at 900k: what passes is the
    executors tracking every target. This test on seeds 0-4 (2026-12-18, train.py 1700 s at load 8-9) gave
    the resumed run's figures to the last digit. All of that at lr 1e-3 with hidden 64.

    Since 2026-12-21 the defaults (hidden 128) at lr 1e-3, tune-cov2x5-hitmac's best rate:
    second set mean 0.614 (worst 0.426), train.py 1778 s beside two training runs; seeds
    0-4 0.416 (worst -0.096, seed 4), train.py 1442 s beside two runs, the figures the
    grid's run of this setting gives on this measure. On 20 more seeds drawn by the second
    set's rule (2026-12-23, experiments/LEARNING.md): 0.522 [0.421, 0.607] (95% bootstrap),
    every set of five >= 0.46, worst seed -0.091: the bar holds in expectation.
    About 20-30 minutes of train.py per seed set on this machine."""
    out = learning.train_and_score("hitmac", LEARN, "coverage-2x5", 900_000, seeds, tmp_path)
    assert out["normalised_score"].mean() >= 0.3, out
