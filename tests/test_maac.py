"""MAAC: the soft TD target, the counterfactual advantage and both losses on
hand-worked inputs, the attention critic's structure (weights over the others
only, a head blind to the agent's own action), config checks, a train.py run
that resumes exactly and evaluates with eval.py, and (slow) learning on
navigation-2 over five seeds."""

from __future__ import annotations

import dataclasses
import math
import os
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import algorithms
import eval as eval_script
import learning
import runs
import train
from algorithms import common, maac
from mamujoco_tasks import make

TINY = maac.Config(
    num_envs=2,
    batch_size=8,
    buffer_size=64,
    learning_starts=8,
    critic_hidden=8,
    attention_heads=2,
    policy_hidden=8,
)


@pytest.fixture(scope="module")
def env():
    return make("navigation-2", backend="native")


@pytest.fixture(scope="module")
def learner(env):
    return maac.make_learner(TINY, env)


def test_registered():
    assert algorithms.get("maac") is maac


# -- the soft TD target and the counterfactual advantage -----------------------


def test_soft_td_target_hand_worked():
    reward = jnp.array([[1.0, 0.5]])
    q_next = jnp.array([[2.0, -1.0]])
    log_pi_next = jnp.log(jnp.array([[0.5, 0.25]]))
    y = maac.soft_td_target(reward, jnp.array([False]), q_next, log_pi_next, 0.9, 0.1)
    # agent 0: 1 + 0.9 (2 - 0.1 ln 0.5) = 1 + 0.9 * 2.0693147 = 2.8623832
    # agent 1: 0.5 + 0.9 (-1 - 0.1 ln 0.25) = 0.5 + 0.9 * -0.8613706 = -0.2752335
    # (the entropy bonus -alpha log pi raises both: a less likely next action is worth more)
    np.testing.assert_allclose(y, [[2.8623832, -0.2752335]], rtol=1e-6)
    y = maac.soft_td_target(reward, jnp.array([True]), q_next, log_pi_next, 0.9, 0.1)
    np.testing.assert_allclose(y, [[1.0, 0.5]])  # terminated: neither the value nor the entropy bootstraps


def test_counterfactual_advantage_hand_worked():
    q_all = jnp.array([[[1.0, 2.0, 4.0], [0.0, 3.0, -3.0]]])  # [B=1, A=2, n=3]
    probs = jnp.array([[[0.5, 0.25, 0.25], [0.2, 0.3, 0.5]]])
    action = jnp.array([[2, 0]])
    adv = maac.counterfactual_advantage(q_all, probs, action)
    # agent 0: Q(a=2) = 4, baseline 0.5 * 1 + 0.25 * 2 + 0.25 * 4 = 2, A = 2
    # agent 1: Q(a=0) = 0, baseline 0.2 * 0 + 0.3 * 3 + 0.5 * -3 = -0.6, A = 0.6
    np.testing.assert_allclose(adv, [[2.0, 0.6]], rtol=1e-6)
    # The baseline is the policy's mean Q: the advantage averages to zero under the policy.
    mean_adv = sum(
        probs[0, 0, a] * maac.counterfactual_advantage(q_all, probs, jnp.array([[a, 0]]))[0, 0] for a in range(3)
    )
    np.testing.assert_allclose(mean_adv, 0.0, atol=1e-6)


# -- the losses on a critic and a policy set by hand ----------------------------


def _zeroed(tree):
    return jax.tree.map(np.zeros_like, tree)


def _hand_params(learner, q_bias) -> maac.Params:
    """All weights zero: the policy is uniform (logits 0) and the critic returns its
    output bias for every state, i.e. Q_i(o, a) = q_bias[a]; the attention logits are 0."""
    runner = jax.jit(learner.init)(jax.random.key(0))
    critic = _zeroed(runner.params.critic)
    critic["params"]["q_out"]["bias"] = np.asarray(q_bias, np.float32)
    return maac.Params(critic=critic, policy=_zeroed(runner.params.policy))


def _batch(learner, reward, terminated) -> maac.Transition:
    b, a, o = len(reward), learner.num_agents, learner.env.observation_size
    return maac.Transition(
        obs=jnp.ones((b, a, o)),
        action=jnp.array([[0, 1]] * b, jnp.int32),
        reward=jnp.array(reward),
        next_obs=jnp.ones((b, a, o)),
        terminated=jnp.array(terminated),
    )


def test_critic_loss_hand_worked(learner):
    # Q = 2 for every action, a uniform target policy over the 5 actions: log pi' = -ln 5
    # whichever a' is drawn; alpha = 1 / 100, gamma = 0.95 (the defaults).
    assert learner.alpha == 0.01 and learner.config.gamma == 0.95 and learner.num_actions == 5
    params = _hand_params(learner, [2.0] * 5)
    batch = _batch(learner, [[1.0, 0.5], [0.0, 3.0]], [False, True])
    loss, aux = jax.jit(learner.critic_loss)(params.critic, params, batch, jax.random.key(1))
    # live: y = r + 0.95 (2 + 0.01 ln 5) = r + 0.95 * 2.0160944 = r + 1.9152897
    #   agent 0: y = 2.9152897, td = 2 - y = -0.9152897; agent 1: y = 2.4152897, td = -0.4152897
    # terminated: y = r: agent 0 td = 2 - 0 = 2, agent 1 td = 2 - 3 = -1
    # loss = (0.8377552 + 0.1724656 + 4 + 1) / 4 = 1.5025552 (attention logits 0: no regulariser)
    np.testing.assert_allclose(loss, 1.5025552, rtol=1e-5)
    np.testing.assert_allclose(aux["train/td_abs"], (0.9152897 + 0.4152897 + 2 + 1) / 4, rtol=1e-5)
    np.testing.assert_allclose(aux["train/attention_reg"], 0.0)
    # Without the entropy term (reward_scale -> infinity) y_live = r + 1.9: td_0 = -0.9, td_1 = -0.4.
    no_entropy = maac.make_learner(dataclasses.replace(TINY, reward_scale=1e12), learner.env)
    loss, _ = jax.jit(no_entropy.critic_loss)(params.critic, params, batch, jax.random.key(1))
    np.testing.assert_allclose(loss, (0.81 + 0.16 + 4 + 1) / 4, rtol=1e-5)  # 1.4925


def test_policy_loss_hand_worked(learner):
    # Uniform policy (pi = 1/5, log pi = -ln 5) and Q = [1, 2, 4, 0, 0] for every state:
    # the baseline is sum pi Q = 7/5 = 1.4, so A = Q(a) - 1.4 for the drawn a, and per
    # sample the loss is log pi * (alpha log pi - A) = -ln 5 (-0.01 ln 5 - Q(a) + 1.4).
    params = _hand_params(learner, [1.0, 2.0, 4.0, 0.0, 0.0])
    obs = jnp.ones((64, 2, learner.env.observation_size))
    key = jax.random.key(2)
    loss, aux = jax.jit(learner.policy_loss)(params.policy, params.critic, obs, key)
    drawn = np.asarray(jax.random.categorical(key, jnp.zeros((64, 2, 5))))  # the draw policy_loss makes
    q = np.array([1.0, 2.0, 4.0, 0.0, 0.0])[drawn]
    ln5 = math.log(5)
    np.testing.assert_allclose(loss, np.mean(-ln5 * (-0.01 * ln5 - q + 1.4)), rtol=1e-5)
    np.testing.assert_allclose(aux["train/entropy"], ln5, rtol=1e-5)  # uniform over 5
    np.testing.assert_allclose(aux["train/advantage_abs"], np.mean(np.abs(q - 1.4)), rtol=1e-5)
    # The hidden layers output 0, so only the output bias z gets a gradient:
    # d loss / d z_k = mean over samples of (onehot_k(a) - 1/5) c(a), c(a) = -0.01 ln 5 - A(a).
    # With each action drawn about 1/5 of the time that is about c(k) / 5: -0.52 for action 2
    # (A = +2.6: gradient descent raises its logit most), +0.28 for actions 3 and 4 (A = -1.4).
    grad = jax.grad(lambda p: learner.policy_loss(p, params.critic, obs, key)[0])(params.policy)
    bias_grad = np.asarray(grad["params"]["Dense_2"]["bias"])
    assert np.argmin(bias_grad) == 2 and bias_grad[3] > 0 and bias_grad[4] > 0


# -- the attention critic --------------------------------------------------------


@pytest.fixture(scope="module")
def critic3():
    """An attention critic for 3 agents with random weights, and random inputs."""
    net = maac.AttentionCritic(hidden=8, heads=2, actions=4)
    obs = jax.random.normal(jax.random.key(3), (5, 3, 6))  # [B, A, O']
    action = jax.random.randint(jax.random.key(4), (5, 3), 0, 4)
    params = net.init(jax.random.key(5), obs, jax.nn.one_hot(action, 4))
    return net, params, obs, action


def test_attention_weights_cover_only_the_others(critic3):
    net, params, obs, action = critic3
    q, weights, logits = net.apply(params, obs, jax.nn.one_hot(action, 4))
    assert q.shape == (5, 3, 4) and weights.shape == (5, 2, 3, 3)  # [B, H, A, A]
    np.testing.assert_allclose(weights.sum(-1), 1.0, rtol=1e-6)  # a distribution over j for each head and i
    np.testing.assert_array_equal(np.diagonal(weights, axis1=-2, axis2=-1), 0.0)  # never on itself
    np.testing.assert_array_equal(np.diagonal(logits, axis1=-2, axis2=-1), 0.0)  # nor regularised there
    assert float(weights.min()) < 0.49 or float(weights.max()) > 0.51  # random weights: not all uniform
    # Zero key weights: every logit is 0, so each agent attends 1/2 to each of its 2 others.
    flat = jax.tree.map(lambda x: x, params)
    flat["params"]["keys"]["kernel"] = jnp.zeros_like(flat["params"]["keys"]["kernel"])
    _, weights, _ = net.apply(flat, obs, jax.nn.one_hot(action, 4))
    expected = np.full((3, 3), 0.5)
    np.fill_diagonal(expected, 0.0)
    np.testing.assert_allclose(weights, np.broadcast_to(expected, weights.shape), rtol=1e-6)


def test_own_action_enters_only_through_the_output_index(critic3):
    net, params, obs, action = critic3
    q, _, _ = net.apply(params, obs, jax.nn.one_hot(action, 4))
    changed = action.at[:, 1].set((action[:, 1] + 1) % 4)  # agent 1 takes another action
    q2, _, _ = net.apply(params, obs, jax.nn.one_hot(changed, 4))
    np.testing.assert_allclose(q2[:, 1], q[:, 1], rtol=1e-6)  # Q_1(o, . , a_-1): a_1 is only the index
    assert not np.allclose(q2[:, 0], q[:, 0]) and not np.allclose(q2[:, 2], q[:, 2])  # the others attend to it


# -- config checks ---------------------------------------------------------------


@pytest.mark.parametrize(
    "override, field",
    [
        ({"batch_size": 128, "buffer_size": 64}, "batch_size"),
        ({"num_envs": 0}, "num_envs"),
        ({"critic_hidden": 10, "attention_heads": 4}, "critic_hidden"),
        ({"attention_heads": 0}, "attention_heads"),
        ({"gamma": 1.5}, "gamma"),
        ({"tau": 0.0}, "tau"),
        ({"reward_scale": 0.0}, "reward_scale"),
        ({"learning_starts": -1}, "learning_starts"),
    ],
)
def test_config_errors(env, override, field):
    with pytest.raises(ValueError, match=field):
        maac.make_learner(dataclasses.replace(TINY, **override), env)


def test_needs_two_agents():
    one_robot = types.SimpleNamespace(num_agents=1, observation_size=4, action_size=5)  # no 1-robot task is registered
    with pytest.raises(ValueError, match="num_agents >= 2"):
        maac.make_learner(TINY, one_robot)


# -- whole runs through train.py and eval.py ---------------------------------------


def tiny_cfg(runs_dir, name, **kw) -> train.TrainConfig:
    """Two chunks of 10 iterations (2 envs: 20 env steps each), evaluated and
    checkpointed after each; updates from 8 env steps on."""
    return runs.tiny_config(runs_dir, name, "maac", **kw)


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    return train.main(tiny_cfg(tmp_path_factory.mktemp("runs"), "whole"), TINY)


def test_trains_from_train_py(uninterrupted):
    runner = uninterrupted.runner
    # from iteration 4 (8 env steps) on, updates_per_iteration (4) in each of the 17 iterations
    assert uninterrupted.iteration == 20 and int(runner.updates[0]) == 17 * TINY.updates_per_iteration == 68
    assert int(runner.buffer.size[0]) == 40
    with open(os.path.join(uninterrupted.run_dir, "train.csv")) as f:
        header = f.readline().strip().split(",")
    assert {"loss/critic", "loss/policy", "train/entropy", "train/advantage_abs"} <= set(header)
    for k in ("loss/critic", "train/q_mean"):
        assert k in header
    init = jax.jit(jax.vmap(uninterrupted.learner.init))(common.seed_keys([3])[0])
    assert not runs.leaves_equal(init.params, runner.params)
    assert not runs.leaves_equal(runner.params, runner.target_params)  # Polyak: the targets trail
    assert np.all(np.isfinite(uninterrupted.eval["eval/return"]))


def test_resume_after_a_kill_gives_the_same_run(uninterrupted, tmp_path, monkeypatch):
    # Killed while saving its second checkpoint: the resumed run redoes chunk 2 and ends
    # exactly as the uninterrupted run.
    saves = runs.kill_at_second_save(monkeypatch, tiny_cfg(tmp_path, "killed"), TINY)
    run_dir = str(tmp_path / "killed")
    assert saves == [10]
    resumed = train.main(train.TrainConfig(resume=run_dir, progress=False))
    assert resumed.iteration == uninterrupted.iteration == 20
    assert runs.leaves_equal(resumed.runner, uninterrupted.runner)  # params, targets, optimisers, buffer, envs, keys
    assert runs.same_logs(run_dir, uninterrupted.run_dir)


def test_eval_script(uninterrupted, capsys):
    out = eval_script.main(eval_script.EvalConfig(checkpoint=uninterrupted.run_dir, episodes=4))
    text = capsys.readouterr().out
    assert "95% bootstrap CI over episodes" in text
    assert out["return"].shape == (1, 4) and np.all(np.isfinite(out["return"]))


# -- MAAC learns -------------------------------------------------------------------

LEARN_CONFIG = maac.Config(critic_lr=1e-3, policy_lr=1e-3)


@pytest.mark.slow
@learning.BOTH_SEED_SETS
def test_maac_learns_navigation_2(tmp_path, seeds):
    """Five seeds vmapped in one train.py run on navigation-2 (v1; the first
    set fixed before the first run, the second drawn by rule:
    tests/learning.py), 200k env steps each (50k updates of 128 at one per 4
    env steps), MAAC's defaults at the best rate of its tune-nav2 grid (at
    its old defaults and again at these), 1e-3 for both rates (also the
    reference's; experiments/TUNING.md, "MAAC at the value learners' ratio
    and batch");
    greedy normalised score (0 = uniform random, 1 = the scripted controller)
    on 64 fresh episodes per seed. Pass: mean >= 0.7 and every seed >= 0.4,
    HMaAC's bar, raised from 0.4 and 0.3 after the runs below so
    that a regression to the old defaults' level fails. Measured
    (2026-12-22, the two sets side by side, train.py 2037 and 2027 s): seeds
    0-4 mean 0.909 (worst 0.887), second set 0.892 (worst 0.847); on 20
    more seeds drawn by the second set's rule (2026-12-23,
    experiments/LEARNING.md) 0.902 [0.890, 0.915] (95% bootstrap), worst
    seed 0.845. Until 2026-12-22 the defaults were batches of 1024 at one
    update per 16 env steps: 0.682 (worst 0.650) and 0.647 (worst 0.587);
    before that the test ran batch 128 at one per 16: 0.644 (worst 0.615)
    and 0.650 (worst 0.579) on the two sets."""
    out = learning.train_and_score("maac", LEARN_CONFIG, "navigation-2", 200_000, seeds, tmp_path)
    assert out["normalised_score"].mean() >= 0.7 and out["normalised_score"].min() >= 0.4, out
