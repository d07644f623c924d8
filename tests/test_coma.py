"""COMA: the counterfactual advantage and the TD(lambda) targets on hand-worked
inputs, the critic's input layout, collection through truncations, the target
critic's schedule, config checks, a train.py run that resumes exactly and
evaluates with eval.py, and (slow) learning on navigation-2 over five seeds."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import algorithms
import eval as eval_script
import learning
import runs
import train
from algorithms import coma
from mamujoco_tasks import make

# -- the counterfactual advantage ----------------------------------------------

# A 2-agent, 2-action toy: the team's Q(s, u_0, u_1) as a table, rows u_0, columns u_1.
Q_JOINT = np.array([[1.0, 3.0], [5.0, 2.0]], np.float32)
TAKEN = np.array([0, 1])  # the joint action u = (0, 1): Q(s, u) = 3
PI = np.array([[0.25, 0.75], [0.6, 0.4]], np.float32)  # pi_0, pi_1


def test_counterfactual_advantage_hand_worked():
    # The critic's output for agent i: Q of each own action, the other's kept as taken.
    #   agent 0 (u_1 = 1 fixed): Q(s, (a, 1)) = column 1 = [3, 2]
    #   agent 1 (u_0 = 0 fixed): Q(s, (0, a)) = row 0    = [1, 3]
    q = jnp.array([Q_JOINT[:, TAKEN[1]], Q_JOINT[TAKEN[0], :]])
    np.testing.assert_array_equal(q, [[3.0, 2.0], [1.0, 3.0]])
    adv, baseline = coma.counterfactual_advantage(q, PI, jnp.asarray(TAKEN))
    # agent 0: baseline 0.25 * 3 + 0.75 * 2 = 2.25, A = Q(s, u) - 2.25 = 3 - 2.25 = 0.75
    # agent 1: baseline 0.6 * 1 + 0.4 * 3 = 1.8,   A = 3 - 1.8 = 1.2
    np.testing.assert_allclose(baseline, [2.25, 1.8], rtol=1e-6)
    np.testing.assert_allclose(adv, [0.75, 1.2], rtol=1e-6)
    # Had agent 0 taken action 1 instead (Q(s, (1, 1)) = 2): A = 2 - 2.25 = -0.25. The baseline
    # does not depend on the agent's own action, so its advantage averages to zero under its
    # policy: 0.25 * 0.75 + 0.75 * -0.25 = 0.
    adv1, _ = coma.counterfactual_advantage(q, PI, jnp.array([1, 1]))
    np.testing.assert_allclose(adv1[0], -0.25, rtol=1e-6)
    np.testing.assert_allclose(PI[0, 0] * adv[0] + PI[0, 1] * adv1[0], 0.0, atol=1e-7)


def test_critic_inputs_hand_worked():
    # G = 1 (state 9), O = 1 (obs 7 and 8), A = 2, n = 2, u = (0, 1):
    # per agent [state, o_i, one-hot u_0 (zero for agent 0), one-hot u_1 (zero for agent 1), id]
    x = coma.critic_inputs(jnp.array([9.0]), jnp.array([[7.0], [8.0]]), jnp.asarray(TAKEN), 2)
    np.testing.assert_array_equal(
        x,
        [
            [9, 7, 0, 0, 0, 1, 1, 0],  # agent 0 sees u_1 = 1 only
            [9, 8, 1, 0, 0, 0, 0, 1],  # agent 1 sees u_0 = 0 only
        ],
    )
    # Agent i's input does not depend on its own action (its Q covers every own action).
    np.testing.assert_array_equal(
        coma.critic_inputs(jnp.array([9.0]), jnp.array([[7.0], [8.0]]), jnp.array([1, 1]), 2)[0], x[0]
    )


def test_epsilon_floor_hand_worked():
    # (1 - 0.2) [0.25, 0.75] + 0.2 / 2 = [0.3, 0.7]
    np.testing.assert_allclose(coma.epsilon_floor(jnp.asarray(PI[0]), 0.2), [0.3, 0.7], rtol=1e-6)


# -- TD(lambda) targets ---------------------------------------------------------

REWARD = jnp.array([[1.0, 1.0], [2.0, 2.0], [3.0, 3.0]])
NEXT_Q = jnp.array([[4.0, 4.0], [6.0, 2.0], [7.0, 5.0]])
TERMINATED = jnp.array([[False, False], [False, False], [True, False]])
DONE = jnp.array([[False, False], [True, False], [True, False]])


def test_td_lambda_targets_three_steps_with_truncation_and_termination():
    """Two envs (columns), gamma 0.9, lambda 0.5. Env 0: step 1 is truncated (it bootstraps
    from Q = 6 of its pre-reset state, and the next episode's G_2 does not leak back), step 2
    terminated (Q = 7 ignored). Env 1: no episode end; the rollout's last step bootstraps
    from Q = 5."""
    g = coma.td_lambda_targets(REWARD, NEXT_Q, TERMINATED, DONE, 0.9, 0.5)
    # env 0: G_2 = 3
    #        G_1 = 2 + 0.9 * 6 = 7.4
    #        G_0 = 1 + 0.9 * (0.5 * 4 + 0.5 * 7.4) = 1 + 0.9 * 5.7 = 6.13
    # env 1: G_2 = 3 + 0.9 * 5 = 7.5
    #        G_1 = 2 + 0.9 * (0.5 * 2 + 0.5 * 7.5) = 2 + 0.9 * 4.75 = 6.275
    #        G_0 = 1 + 0.9 * (0.5 * 4 + 0.5 * 6.275) = 1 + 0.9 * 5.1375 = 5.62375
    np.testing.assert_allclose(g, [[6.13, 5.62375], [7.4, 6.275], [3.0, 7.5]], rtol=1e-6)
    # lambda 0: one-step TD targets r + 0.9 (1 - terminated) next_q
    g0 = coma.td_lambda_targets(REWARD, NEXT_Q, TERMINATED, DONE, 0.9, 0.0)
    np.testing.assert_allclose(g0, [[4.6, 4.6], [7.4, 3.8], [3.0, 7.5]], rtol=1e-6)
    # lambda 1: discounted rewards to the episode's end, bootstrapped there unless terminated
    # env 0: G_0 = 1 + 0.9 * 7.4 = 7.66; env 1: G_1 = 2 + 0.9 * 7.5 = 8.75, G_0 = 1 + 0.9 * 8.75 = 8.875
    g1 = coma.td_lambda_targets(REWARD, NEXT_Q, TERMINATED, DONE, 0.9, 1.0)
    np.testing.assert_allclose(g1, [[7.66, 8.875], [7.4, 8.75], [3.0, 7.5]], rtol=1e-6)


def td_lambda_loop(r, nq, term, done, gamma, lam):
    out = np.zeros_like(r)
    g = np.zeros(r.shape[1:])
    for t in reversed(range(len(r))):
        c = 0.0 if t == len(r) - 1 else 1.0 - done[t]
        g = r[t] + gamma * (1 - term[t]) * ((1 - lam * c) * nq[t] + lam * c * g)
        out[t] = g
    return out


def test_td_lambda_scan_equals_a_plain_loop():
    rng = np.random.default_rng(0)
    t, e = 12, 3
    r, nq = (rng.normal(size=(t, e)).astype(np.float32) for _ in range(2))
    term = rng.random((t, e)) < 0.1
    done = term | (rng.random((t, e)) < 0.2)
    g = coma.td_lambda_targets(jnp.asarray(r), jnp.asarray(nq), jnp.asarray(term), jnp.asarray(done), 0.95, 0.8)
    np.testing.assert_allclose(g, td_lambda_loop(r, nq, term, done, 0.95, 0.8), rtol=1e-5, atol=1e-5)


# -- the learner on an env ----------------------------------------------------

SMOKE = coma.Config(num_envs=2, rollout_len=8, target_update_interval=16, actor_hidden=(16,), critic_hidden=(16,))


@pytest.fixture(scope="module")
def env():
    return make("navigation-2", backend="native", episode_length=6)


@pytest.fixture(scope="module")
def learner(env):
    return coma.make_learner(SMOKE, env)


@pytest.fixture(scope="module")
def rollout(learner):
    runner = jax.jit(learner.init)(jax.random.key(1))
    _, traj = jax.jit(learner.collect)(runner.params.actor, 0.5, runner.env_state, jax.random.key(2))
    return runner, traj


def test_registered():
    assert algorithms.get("coma") is coma


def test_collect_bootstraps_through_truncation(learner, env, rollout):
    _, traj = rollout
    g = env.global_state_size
    # Episodes of 6 steps: step index 5 ends each env's first episode, by truncation.
    assert traj.done.shape == (8, 2) and bool(traj.done[5].all()) and not bool(traj.done[:5].any())
    assert not bool(traj.terminated.any())
    assert traj.critic_in.shape == (8, 2, 2, g + env.observation_size + 2 * env.action_size + 2)
    # The bootstrap input's state is the state reached: the next step's state inside an episode ...
    np.testing.assert_allclose(traj.boot_in[:5, ..., :g], traj.critic_in[1:6, ..., :g], rtol=1e-6)
    # ... the pre-reset state at the truncation, not the next episode's first state.
    assert not np.allclose(traj.boot_in[5, ..., :g], traj.critic_in[6, ..., :g], atol=1e-4)
    assert traj.reward.shape == (8, 2)  # [T, E]: one team reward per env step


def test_targets_bootstrap_from_the_next_taken_action(learner, rollout):
    """The targets of `learner.targets` equal a plain loop over the target critic's Q of the
    next taken joint action inside episodes and of the sampled one where an episode ends."""
    runner, traj = rollout
    c = learner.config
    q = np.asarray(learner.q_values(runner.target_critic, traj.critic_in))
    qb = np.asarray(learner.q_values(runner.target_critic, traj.boot_in))
    a, ab = np.asarray(traj.action), np.asarray(traj.boot_action)
    q_taken = np.take_along_axis(q, a[..., None], -1)[..., 0]
    q_boot = np.take_along_axis(qb, ab[..., None], -1)[..., 0]
    done = np.asarray(traj.done)
    next_q = q_boot.copy()
    for t in range(len(done) - 1):
        next_q[t] = np.where(done[t][:, None], q_boot[t], q_taken[t + 1])
    reward = np.broadcast_to(np.asarray(traj.reward)[..., None], q_taken.shape)
    term = np.asarray(traj.terminated)[..., None]
    expected = td_lambda_loop(reward, next_q, term, done[..., None], c.gamma, c.td_lambda)
    np.testing.assert_allclose(learner.targets(runner.target_critic, traj), expected, rtol=1e-5, atol=1e-5)


def test_epsilon_schedule(env):
    learner = coma.make_learner(coma.Config(epsilon_anneal_steps=1000), env)
    # halfway through the anneal: 0.5 + 0.5 (0.01 - 0.5) = 0.255; constant after it
    np.testing.assert_allclose(learner.epsilon(jnp.array(500)), 0.255, rtol=1e-6)
    np.testing.assert_allclose(learner.epsilon(jnp.array(5000)), 0.01, rtol=1e-6)


@pytest.mark.parametrize(
    "field, value, match",
    [
        ("num_envs", 0, "num_envs"),
        ("rollout_len", 0, "rollout_len"),
        ("lr", 0.0, "lr"),
        ("critic_lr", -1.0, "critic_lr"),
        ("gamma", 1.5, "gamma"),
        ("td_lambda", -0.1, "td_lambda"),
        ("target_update_interval", 0, "target_update_interval"),
        ("epsilon_start", 2.0, "epsilon_start"),
        ("critic_hidden", (0,), "critic_hidden"),
        ("rms_decay", 1.0, "rms_decay"),
    ],
)
def test_bad_config(env, field, value, match):
    with pytest.raises(ValueError, match=match):
        coma.make_learner(dataclasses.replace(SMOKE, **{field: value}), env)


def test_smoke_and_target_schedule(learner, env):
    """Three iterations of 8 critic steps with a copy every 16: losses finite, parameters
    move, the target critic is copied after the second iteration only, acting is valid."""
    runner = jax.jit(learner.init)(jax.random.key(0))
    iterate = jax.jit(learner.iterate)
    r1, m1 = iterate(runner)
    r2, m2 = iterate(r1)
    r3, _ = iterate(r2)
    assert int(r3.step) == 3 * 16 and int(r3.critic_steps) == 24
    for k, v in {**m1, **m2}.items():
        assert bool(jnp.isfinite(v)), k
    assert float(m1["loss/critic"]) > 0
    # 8 critic steps: no copy yet (the target is still the initial critic) ...
    assert runs.leaves_equal(r1.target_critic, runner.target_critic) and int(r1.last_target_update) == 0
    # ... 16: copied; 24: 8 since the copy, kept.
    assert runs.leaves_equal(r2.target_critic, r2.params.critic) and int(r2.last_target_update) == 16
    assert runs.leaves_equal(r3.target_critic, r2.params.critic) and not runs.leaves_equal(
        r3.target_critic, r3.params.critic
    )
    moved = jax.tree.map(lambda a, b: float(jnp.abs(a - b).max()), runner.params, r3.params)
    assert all(v > 0 for v in jax.tree.leaves(moved))
    params = learner.policy_params(r3)
    state = jax.jit(env.reset)(jax.random.key(3))
    carry = learner.policy_init(params, state, jax.random.key(4))
    for greedy in (True, False):
        actions, _ = jax.jit(learner.act, static_argnums=4)(params, carry, state, jax.random.key(5), greedy)
        assert actions.shape == (env.num_agents,) and actions.dtype == jnp.int32
        assert bool(((actions >= 0) & (actions < env.action_size)).all())


# -- train.py: a run, its resume, eval.py ---------------------------------------

TINY = coma.Config(num_envs=2, rollout_len=10, target_update_interval=10, actor_hidden=(8,), critic_hidden=(8,))


def tiny_cfg(runs_dir, name, **kw) -> train.TrainConfig:
    """Two chunks of one iteration (2 envs x 10 steps), each evaluated and checkpointed."""
    return runs.tiny_config(runs_dir, name, "coma", **kw)


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    return train.main(tiny_cfg(tmp_path_factory.mktemp("runs"), "whole"), TINY)


def test_trains_from_train_py(uninterrupted):
    assert uninterrupted.iteration == 2
    cfg, algo_cfg = train.load_config(uninterrupted.run_dir)
    assert cfg.algo == "coma" and algo_cfg == TINY
    assert np.all(np.isfinite(uninterrupted.eval["eval/return"]))
    assert int(uninterrupted.runner.step[0]) == 40 and int(uninterrupted.runner.critic_steps[0]) == 20


def test_resume_after_a_kill_gives_the_same_run(uninterrupted, tmp_path, monkeypatch):
    # Killed while saving its second checkpoint: the resumed run redoes chunk 2
    # and ends exactly as the run that was never stopped.
    saves = runs.kill_at_second_save(monkeypatch, tiny_cfg(tmp_path, "killed"), TINY)
    run_dir = str(tmp_path / "killed")
    assert saves == [1]
    resumed = train.main(train.TrainConfig(resume=run_dir, progress=False))
    assert resumed.iteration == uninterrupted.iteration == 2
    # params, target critic, RMSprop states, critic-step counters, envs, keys
    assert runs.leaves_equal(resumed.runner, uninterrupted.runner)
    assert runs.same_logs(run_dir, uninterrupted.run_dir)


def test_eval_script(uninterrupted, capsys):
    out = eval_script.main(eval_script.EvalConfig(checkpoint=uninterrupted.run_dir, episodes=4))
    text = capsys.readouterr().out
    assert "coma on navigation-2" in text and "95% bootstrap CI over episodes" in text
    assert out["return"].shape == (1, 4) and np.all(np.isfinite(out["return"]))


# -- COMA learns ----------------------------------------------------------------

LEARN = coma.Config(lr=1e-3, critic_lr=1e-3)
"""tune-nav2's best rate for COMA, both rates at 1e-3 (experiments/TUNING.md)."""


@pytest.mark.slow
@pytest.mark.xfail(
    strict=True,
    raises=AssertionError,
    reason="measured 2026-12-20: mean normalised score 0.367 (seeds 0-4), 0.383 (second set) at 200k steps: < 0.4",
)
@learning.BOTH_SEED_SETS
def test_coma_learns_navigation_2(tmp_path, seeds):
    """Five seeds vmapped in one train.py run on navigation-2 (latest version; the first
    set fixed before the first run, the second drawn by rule: tests/learning.py), 200k env
    steps each, then greedy evaluation on 64 fresh episodes per seed, scored on the same
    episodes against the uniform random policy (0) and the scripted controller (1).
    Measured 2026-12-20 at LEARN, tune-nav2's best rate (train.py 338 s and 267 s at load 3,
    beside a navigation-6 run): seeds 0-4 mean 0.367 (worst 0.291), second set 0.383 (worst
    0.299). The grid's own score of that rate, 0.40 on train.py's last evaluation (32 other
    episodes per seed), is as close to the threshold from above. Before the grid, at lr 1e-3
    and critic 5e-4 (2026-12-15, train.py 229 s and 249 s at load 4-6): seeds 0-4 mean 0.387
    (worst 0.351), second set 0.374 (worst 0.327). On 20 more seeds drawn by the second
    set's rule (2026-12-23, experiments/LEARNING.md): 0.371, 95% interval [0.345, 0.396].

    The settings tried, on seeds 0-4 scored on the episodes of keys folded with the last
    iteration (this test's first scoring, through train.py with log_every 10k), mean
    normalised score over the five seeds (worst seed): lr 5e-4 / critic 5e-4 (the reference's
    rates) 0.365 (0.32); lr 1e-3 / critic 5e-4 0.375 (0.298); that with 16 envs 0.369 (0.318).
    Training returns of every setting tried (also rollouts of 10 steps, and critic lr 1e-3)
    flatten at -350 to -370 from 100k to 200k steps (random -490, scripted -160) while the
    policies keep sharpening (max probability 0.6 -> 0.7-0.75): the greedy robots drift
    towards the landmarks but occupy one on 1-5% of final steps. The batch per update, tuned
    at this rate like MAPPO's and IPPO's (tune-nav2-batch, 2026-12-21: 4, 16 and 32 envs x 25
    steps), gave 0.34, 0.37 and 0.37 against the default 8 envs' 0.40, so LEARN keeps it.
    Strict xfail: once COMA passes 0.4 here, this marker must go."""
    out = learning.train_and_score("coma", LEARN, "navigation-2", 200_000, seeds, tmp_path)
    assert out["normalised_score"].mean() >= 0.4, out


@pytest.mark.slow
@learning.BOTH_SEED_SETS
def test_coma_learns_navigation_2_at_600k(tmp_path, seeds):
    """The test above at three times its budget: COMA does learn navigation-2, more slowly
    than the 200k steps of navigation-2's learning tests allow. Pass: mean normalised score
    >= 0.4, the same mark.

    The curve, at LEARN on the test's measure (64 fresh episodes per seed), one train.py
    run per seed set resumed at each budget (2026-12-21, 93-150 s per 200k steps, alone):
    seeds 0-4 0.367 / 0.410 / 0.501 / 0.561 at 200k / 400k / 600k / 800k (worst seed 0.291 /
    0.299 / 0.463 / 0.504); second set 0.383 / 0.391 / 0.451 / 0.518 (worst 0.299 / 0.323 /
    0.318 / 0.397). The budget, 600k, was read off seeds 0-4's curve: the first point that
    clears 0.4 by more than the 0.05 that float rounding alone moves such a score
    (tests/test_mappo_recurrent.py), before any of the second set's scores had been seen.
    This test on both sets (16:07-16:22 UTC, 895 s of pytest, train.py 453 s and 415 s):
    0.501 (worst 0.463) and 0.451 (worst 0.318), the curve's figures to the digit. On 20
    more seeds drawn by the second set's rule (2026-12-24, experiments/LEARNING.md) 0.491
    [0.456, 0.523] (95% bootstrap), worst seed 0.337, every set of five >= 0.456."""
    out = learning.train_and_score("coma", LEARN, "navigation-2", 600_000, seeds, tmp_path)
    assert out["normalised_score"].mean() >= 0.4, out
