"""MAPPO and IPPO: the PPO losses, GAE and value normalisation on hand-worked
inputs, collection through truncations, config checks, a train.py run that
resumes exactly and evaluates with eval.py, and (slow) learning on
navigation-2 over five seeds."""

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
from algorithms import ippo, mappo, networks
from mamujoco_tasks import make

# -- the clipped surrogate ---------------------------------------------------

# Ratios r = exp(log_prob - old_log_prob) inside and outside 1 +- 0.2, with positive and
# negative advantages; the surrogate of each is min(r A, clip(r, 0.8, 1.2) A):
RATIOS = np.array([1.1, 1.5, 1.5, 0.5, 0.5, 0.9], np.float32)
ADVANTAGES = np.array([2.0, 2.0, -1.0, 1.0, -1.0, -1.0], np.float32)
# 1.1 * 2 = 2.2 (inside)      1.5, A > 0: min(3.0, 1.2 * 2) = 2.4 (clipped: no gradient)
# 1.5, A < 0: min(-1.5, -1.2) = -1.5 (the unclipped, pessimistic one)
# 0.5, A > 0: min(0.5, 0.8) = 0.5 (unclipped)   0.5, A < 0: min(-0.5, -0.8) = -0.8 (clipped)
# 0.9 * -1 = -0.9 (inside)
SURROGATE = [2.2, 2.4, -1.5, 0.5, -0.8, -0.9]


def test_ppo_clip_loss_hand_worked():
    log_prob = jnp.log(RATIOS)
    old = jnp.zeros(6)
    loss, clip_frac = mappo.ppo_clip_loss(log_prob, old, ADVANTAGES, 0.2)
    np.testing.assert_allclose(loss, -sum(SURROGATE) / 6, rtol=1e-5)  # -1.9 / 6 = -0.31667
    np.testing.assert_allclose(clip_frac, 4 / 6, rtol=1e-6)  # 1.5, 1.5, 0.5, 0.5 lie outside 1 +- 0.2
    # d loss / d log_prob_i = -r_i A_i / 6 where the unclipped term is the minimum, else 0.
    grad = jax.grad(lambda lp: mappo.ppo_clip_loss(lp, old, ADVANTAGES, 0.2)[0])(log_prob)
    np.testing.assert_allclose(grad, [-2.2 / 6, 0.0, 1.5 / 6, -0.5 / 6, 0.0, 0.9 / 6], rtol=1e-5, atol=1e-7)
    # At ratio 1 the loss is -mean(A) and the clip is inactive: (2 + 2 - 1 + 1 - 1 - 1) / 6 = 1/3.
    loss, clip_frac = mappo.ppo_clip_loss(old, old, ADVANTAGES, 0.2)
    np.testing.assert_allclose(loss, -1 / 3, rtol=1e-6)
    assert float(clip_frac) == 0.0


def test_value_loss_hand_worked():
    value = jnp.array([0.5, -0.1, 0.0])
    old = jnp.zeros(3)
    target = jnp.array([1.0, 1.0, 15.0])
    # 0: error 0.5 -> 0.125; clipped value 0.2, error 0.8 -> 0.32; the max: 0.32.
    # 1: -0.1 lies inside old +- 0.2: both errors 1.1 -> 0.605.
    # 2: error 15 > delta 10: Huber 10 (15 - 5) = 100.
    loss = mappo.value_loss(value, old, target, 0.2, 10.0)
    np.testing.assert_allclose(loss, (0.32 + 0.605 + 100.0) / 3, rtol=1e-5)  # 33.6417
    loss = mappo.value_loss(value, old, target, None, 10.0)  # no clip
    np.testing.assert_allclose(loss, (0.125 + 0.605 + 100.0) / 3, rtol=1e-5)  # 33.5767
    # The clipped term stops the gradient of sample 0 (its value moved by 0.5 > 0.2).
    grad = jax.grad(lambda v: mappo.value_loss(v, old, target, 0.2, 10.0))(value)
    np.testing.assert_allclose(grad, [0.0, -1.1 / 3, -10.0 / 3], rtol=1e-5)


# -- GAE ---------------------------------------------------------------------


def test_gae_three_steps_with_truncation_and_termination():
    """Two envs (columns), gamma 0.9, lambda 0.5. Env 0: step 1 is truncated (it
    bootstraps from V = 4 of its pre-reset state, not V = 2 of the next episode's
    first state), step 2 terminated. Env 1: no episode end; step 2 bootstraps from V = 5."""
    reward = jnp.array([[1.0, 1.0], [2.0, 2.0], [3.0, 3.0]])
    value = jnp.array([[0.5, 0.5], [1.0, 1.0], [2.0, 2.0]])
    next_value = jnp.array([[1.0, 1.0], [4.0, 2.0], [7.0, 5.0]])
    terminated = jnp.array([[False, False], [False, False], [True, False]])
    done = jnp.array([[False, False], [True, False], [True, False]])
    adv, ret = mappo.gae(reward, value, next_value, terminated, done, 0.9, 0.5)
    # env 0: A_2 = 3 - 2 = 1 (terminated: V = 7 ignored)
    #        A_1 = 2 + 0.9 * 4 - 1 = 4.6 (truncated: bootstraps, and A_2 does not leak back)
    #        A_0 = 1 + 0.9 * 1 - 0.5 + 0.9 * 0.5 * 4.6 = 3.47
    # env 1: A_2 = 3 + 0.9 * 5 - 2 = 5.5
    #        A_1 = 2 + 0.9 * 2 - 1 + 0.45 * 5.5 = 5.275
    #        A_0 = 1 + 0.9 * 1 - 0.5 + 0.45 * 5.275 = 3.77375
    np.testing.assert_allclose(adv, [[3.47, 3.77375], [4.6, 5.275], [1.0, 5.5]], rtol=1e-6)
    np.testing.assert_allclose(ret, adv + value, rtol=1e-6)  # [3.97, 4.27375], [5.6, 6.275], [3, 7.5]


def test_gae_scan_equals_a_plain_loop():
    rng = np.random.default_rng(0)
    t, e = 12, 3
    r, v, nv = (rng.normal(size=(t, e)).astype(np.float32) for _ in range(3))
    term = rng.random((t, e)) < 0.1
    done = term | (rng.random((t, e)) < 0.2)
    adv, _ = mappo.gae(jnp.asarray(r), jnp.asarray(v), jnp.asarray(nv), jnp.asarray(term), jnp.asarray(done), 0.95, 0.9)
    expected = np.zeros((t, e))
    nxt = np.zeros(e)
    for i in reversed(range(t)):
        nxt = r[i] + 0.95 * (1 - term[i]) * nv[i] - v[i] + 0.95 * 0.9 * (1 - done[i]) * nxt
        expected[i] = nxt
    np.testing.assert_allclose(adv, expected, rtol=1e-5, atol=1e-5)


# -- value normalisation -------------------------------------------------------


def test_value_norm_hand_worked():
    n = mappo.ValueNorm.init()
    mean, std = n.stats()
    assert float(mean) == 0.0 and float(std) == pytest.approx(0.1)  # no data yet: variance at the 1e-2 floor
    n = n.update(jnp.array([1.0, 3.0]), 0.5)
    # mean 0.5 * 2 = 1, mean_sq 0.5 * 5 = 2.5, debias 0.5 -> debiased mean 2, mean_sq 5, var 5 - 4 = 1
    mean, std = n.stats()
    np.testing.assert_allclose([mean, std], [2.0, 1.0], rtol=1e-6)
    np.testing.assert_allclose(n.normalize(jnp.array(4.0)), 2.0, rtol=1e-6)
    np.testing.assert_allclose(n.denormalize(jnp.array(2.0)), 4.0, rtol=1e-6)
    n = n.update(jnp.array([5.0, 5.0]), 0.5)
    # mean 0.5 + 2.5 = 3, mean_sq 1.25 + 12.5 = 13.75, debias 0.75 -> mean 4, mean_sq 18.333, var 2.3333
    mean, std = n.stats()
    np.testing.assert_allclose([mean, std], [4.0, np.sqrt(7 / 3)], rtol=1e-5)
    # A constant target has variance 0: floored at 1e-2, so std 0.1 and (3.5 - 3) / 0.1 = 5.
    c = mappo.ValueNorm.init().update(jnp.array([3.0, 3.0]), 0.9)
    np.testing.assert_allclose(c.normalize(jnp.array(3.5)), 5.0, rtol=1e-5)


# -- the learner on an env ----------------------------------------------------

SMOKE = mappo.Config(num_envs=2, rollout_len=8, epochs=2, num_minibatches=2, hidden=(16,))


@pytest.fixture(scope="module")
def env():
    return make("navigation-2", backend="native", episode_length=6)


@pytest.fixture(scope="module")
def learner(env):
    return mappo.make_learner(SMOKE, env)


def test_orthogonal_init_is_flaxs_without_a_qr():
    import flax.linen as nn

    key = jax.random.key(7)
    for shape in [(10, 4), (4, 10), (64, 64), (70, 5)]:
        w = networks.orthogonal(1.4)(key, shape)
        np.testing.assert_allclose(w, nn.initializers.orthogonal(1.4)(key, shape), atol=2e-6)
        gram = w.T @ w if shape[0] >= shape[1] else w @ w.T
        np.testing.assert_allclose(gram, 1.4**2 * np.eye(min(shape)), atol=1e-5)
    with pytest.raises(ValueError, match="2-D kernel shape"):
        networks.orthogonal()(key, (3, 3, 3))


def test_orthogonal_gate_is_a_block_of_the_stacked_orthogonal_matrix():
    """PyTorch's orthogonal_ on a GRU's [3 H, in] weights, read one gate at a time: a gate's
    kernel is H columns of an orthogonal [in, 3 H] matrix, so over draws its squared norm
    averages min(in, 3 H) / 3, a third of an orthogonal [in, H]'s when in <= H."""
    key = jax.random.key(3)
    np.testing.assert_array_equal(
        networks.orthogonal_gate(3)(key, (16, 8)), networks.orthogonal()(key, (16, 24))[:, :8]
    )
    for shape in [(64, 64), (200, 32)]:  # 3 H above and below in
        keys = jax.random.split(key, 300)
        w = jax.vmap(lambda k, s=shape: networks.orthogonal_gate(3)(k, s))(keys)
        expected = min(shape[0], 3 * shape[1]) / 3
        np.testing.assert_allclose(float((w**2).sum((1, 2)).mean()), expected, rtol=0.02)
        assert float(jnp.linalg.norm(w[0], 2)) <= 1 + 1e-5


def test_seed_vmapped_init_runs_no_lapack_factorisation(learner):
    # A batched CPU LAPACK QR (flax's orthogonal init) vmapped over seeds hung a
    # 5-seed run on 2 cores (networks.orthogonal).
    assert not runs.seed_vmapped_init_calls_lapack(learner)


def test_registered():
    assert algorithms.get("mappo") is mappo and algorithms.get("ippo") is ippo
    assert ippo.Config().value_input == "local" and mappo.Config().value_input == "agent_specific"
    assert isinstance(ippo.Config(), mappo.Config)


def test_value_inputs(env, learner):
    o, g, a = env.observation_size, env.global_state_size, env.num_agents
    obs = jnp.arange(a * o, dtype=jnp.float32).reshape(a, o)
    gstate = -jnp.arange(g, dtype=jnp.float32) - 1.0
    x = learner.value_inputs(obs, gstate)
    assert x.shape == (a, g + o + a)  # agent_specific: global state, own obs, id
    np.testing.assert_array_equal(x[1], np.concatenate([gstate, obs[1], [0.0, 1.0]]))
    local = mappo.make_learner(ippo.Config(**{**dataclasses.asdict(SMOKE), "value_input": "local"}), env)
    np.testing.assert_array_equal(local.value_inputs(obs, None), learner.actor_inputs(obs))  # IPPO: obs and id
    glob = mappo.make_learner(dataclasses.replace(SMOKE, value_input="global"), env)
    np.testing.assert_array_equal(glob.value_inputs(obs, gstate)[0], np.concatenate([gstate, [1.0, 0.0]]))


def test_collect_bootstraps_through_truncation(learner, env):
    runner = jax.jit(learner.init)(jax.random.key(1))
    _, traj = jax.jit(learner.collect)(runner.params, runner.env_state, jax.random.key(2))
    # Episodes of 6 steps: step index 5 ends each env's first episode, by truncation.
    assert traj.done.shape == (8, 2) and bool(traj.done[5].all()) and not bool(traj.done[:5].any())
    assert not bool(traj.terminated.any())
    # Before it, the next value is the value of the following step's input ...
    np.testing.assert_allclose(traj.next_value[:5], traj.value[1:6], rtol=1e-5, atol=1e-6)
    # ... at it, the value of the pre-reset state, not of the new episode's first state.
    assert not np.allclose(traj.next_value[5], traj.value[6], atol=1e-4)
    assert traj.value_in.shape == (8, 2, env.num_agents, env.global_state_size + env.observation_size + 2)


@pytest.mark.parametrize(
    "field, value, match",
    [
        ("num_envs", 0, "num_envs"),
        ("epochs", 0, "epochs"),
        ("num_minibatches", 3, "num_minibatches"),  # 2 envs * 8 steps * 2 agents = 32 samples
        ("lr", 0.0, "lr"),
        ("gamma", 1.5, "gamma"),
        ("clip_eps", -0.1, "clip_eps"),
        ("value_input", "central", "value_input"),
        ("hidden", (0,), "hidden"),
        ("value_norm_beta", 1.0, "value_norm_beta"),
    ],
)
def test_bad_config(env, field, value, match):
    with pytest.raises(ValueError, match=match):
        mappo.make_learner(dataclasses.replace(SMOKE, **{field: value}), env)


def test_smoke(learner, env):
    """A few iterations: losses finite, parameters and value statistics move,
    and acting gives valid actions."""
    runner = jax.jit(learner.init)(jax.random.key(0))
    run = jax.jit(lambda r: jax.lax.scan(lambda r, _: learner.iterate(r), r, None, length=3))
    after, metrics = run(runner)
    assert int(after.step) == 3 * 16
    for k, v in metrics.items():
        assert bool(jnp.all(jnp.isfinite(v))), k
    assert float(metrics["loss/value"][-1]) > 0
    # entropy starts near uniform over 5 actions (output gain 0.01): log 5 = 1.609
    np.testing.assert_allclose(metrics["loss/entropy"][0], np.log(5), atol=1e-2)
    moved = jax.tree.map(lambda a, b: float(jnp.abs(a - b).max()), runner.params, after.params)
    assert all(v > 0 for v in jax.tree.leaves(moved))
    assert float(after.value_norm.debias) > 0
    params = learner.policy_params(after)
    state = jax.jit(env.reset)(jax.random.key(3))
    carry = learner.policy_init(params, state, jax.random.key(4))
    for greedy in (True, False):
        actions, _ = jax.jit(learner.act, static_argnums=4)(params, carry, state, jax.random.key(5), greedy)
        assert actions.shape == (env.num_agents,) and actions.dtype == jnp.int32
        assert bool(((actions >= 0) & (actions < env.action_size)).all())


def test_ippo_iterates_without_the_global_state(env):
    learner = ippo.make_learner(ippo.Config(**{**dataclasses.asdict(SMOKE), "value_input": "local"}), env)
    runner = jax.jit(learner.init)(jax.random.key(0))
    after, metrics = jax.jit(learner.iterate)(runner)
    assert all(bool(jnp.isfinite(v)) for v in metrics.values())
    # the critic's first layer sees obs and id only: O + A inputs
    kernel = after.params.critic["params"]["Dense_0"]["kernel"]
    assert kernel.shape[0] == env.observation_size + env.num_agents


# -- train.py: a run, its resume, eval.py ---------------------------------------

TINY = mappo.Config(num_envs=2, rollout_len=10, epochs=2, hidden=(8,))


def tiny_cfg(runs_dir, name, **kw) -> train.TrainConfig:
    """Two chunks of one iteration (2 envs x 10 steps), each evaluated and checkpointed."""
    return runs.tiny_config(runs_dir, name, "mappo", **kw)


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    return train.main(tiny_cfg(tmp_path_factory.mktemp("runs"), "whole"), TINY)


def test_trains_from_train_py(uninterrupted):
    assert uninterrupted.iteration == 2
    cfg, algo_cfg = train.load_config(uninterrupted.run_dir)
    assert cfg.algo == "mappo" and algo_cfg == TINY
    assert np.all(np.isfinite(uninterrupted.eval["eval/return"]))
    assert int(uninterrupted.runner.step[0]) == 40


def test_resume_after_a_kill_gives_the_same_run(uninterrupted, tmp_path, monkeypatch):
    # Killed while saving its second checkpoint: the resumed run redoes chunk 2
    # and ends exactly as the run that was never stopped.
    saves = runs.kill_at_second_save(monkeypatch, tiny_cfg(tmp_path, "killed"), TINY)
    run_dir = str(tmp_path / "killed")
    assert saves == [1]
    resumed = train.main(train.TrainConfig(resume=run_dir, progress=False))
    assert resumed.iteration == uninterrupted.iteration == 2
    assert runs.leaves_equal(resumed.runner, uninterrupted.runner)  # params, Adam states, value statistics, envs, keys
    assert runs.same_logs(run_dir, uninterrupted.run_dir)


def test_eval_script(uninterrupted, capsys):
    out = eval_script.main(eval_script.EvalConfig(checkpoint=uninterrupted.run_dir, episodes=4))
    text = capsys.readouterr().out
    assert "mappo on navigation-2" in text and "95% bootstrap CI over episodes" in text
    assert out["return"].shape == (1, 4) and np.all(np.isfinite(out["return"]))


# -- MAPPO learns ----------------------------------------------------------------

# MAPPO's defaults at its best point of the two tuning grids every on-policy learner gets
# (experiments/TUNING.md): lr 1e-3 (tune-nav2) and 64 envs x 25 steps per update
# (tune-nav2-batch; 1600 env steps, 125 updates of 10 epochs in 200k). Until 2026-12-21 this
# test ran a setting of its own, found with a few tries (lr 7e-4, 16 x 25 steps, 15 epochs:
# 0.446 and 0.492 on the two seed sets).
LEARN_CONFIG = mappo.Config(lr=1e-3, num_envs=64, rollout_len=25)


@pytest.mark.slow
@learning.BOTH_SEED_SETS
def test_mappo_learns_navigation_2(tmp_path, seeds):
    """Five seeds vmapped in one train.py run (the first set fixed before the
    first run, the second drawn by rule: tests/learning.py), 200k env steps
    each; each seed's greedy policy scored on 64 fresh episodes against the
    uniform random policy (0) and the scripted controller (1) on the same
    episodes. Pass: mean normalised score over seeds >= 0.4. Measured at LEARN_CONFIG
    (2026-12-21, the two seed sets and IPPO's in 997 s of pytest, beside a training run):
    seeds 0-4 mean 0.461 (worst 0.422); second set mean 0.429 (worst 0.328). Again once the
    epochs stopped shuffling their one minibatch (the same mean loss, summed in another
    order, so other trajectories; 2026-12-21, 1220 s of pytest for the four runs, beside
    benchmarks): 0.451 (worst 0.394) and 0.445 (worst 0.367)."""
    out = learning.train_and_score("mappo", LEARN_CONFIG, "navigation-2", 200_000, seeds, tmp_path)
    assert out["normalised_score"].mean() >= 0.4, out


# IPPO's defaults at its own best point of the same two grids: lr 1e-3 and 16 envs x 25 steps
# (400 env steps per update). Until 2026-12-21 it ran MAPPO's test setting (0.540 and 0.547).
LEARN_IPPO = ippo.Config(lr=1e-3, num_envs=16, rollout_len=25)


@pytest.mark.slow
@learning.BOTH_SEED_SETS
def test_ippo_learns_navigation_2(tmp_path, seeds):
    """MAPPO's learning test for IPPO (each value function sees its agent's own observation
    only), on the same seed sets, budget and episodes. Pass: mean normalised score >= 0.4.
    Measured at LEARN_IPPO (2026-12-21): seeds 0-4 mean 0.543 (worst 0.522), second set 0.503
    (worst 0.371), above MAPPO's 0.461 and 0.429 at its own best point; without the shuffle
    of one minibatch (as MAPPO's above) 0.535 (worst 0.453) and 0.521 (worst 0.434)."""
    out = learning.train_and_score("ippo", LEARN_IPPO, "navigation-2", 200_000, seeds, tmp_path)
    assert out["normalised_score"].mean() >= 0.4, out
