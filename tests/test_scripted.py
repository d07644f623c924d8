"""Scripted controllers (mamujoco_tasks/scripted.py) and the normalised score
(algorithms/common.py): the score on hand-worked numbers and on a toy env,
the assignment helpers against brute force, and each family's controller
well above the random policy on a small scene, measured on the same episodes."""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from algorithms import common
from algorithms import scripted as reference
from mamujoco_tasks import make, scripted, wrappers

# -- the score on hand-worked numbers ----------------------------------------------


def test_normalise_hand_worked():
    # random -460, scripted -206 (navigation-2's): a learner at -300 closes 160 of the 254 between them
    np.testing.assert_allclose(common.normalise(-300.0, -460.0, -206.0), 160 / 254, rtol=1e-6)  # 0.630
    np.testing.assert_allclose(common.normalise([-460.0, -206.0, -587.0], -460.0, -206.0), [0.0, 1.0, -0.5])
    np.testing.assert_allclose(common.normalise(1.5, 1.0, 2.0), 0.5)
    assert np.isnan(common.normalise(1.0, 2.0, 2.0)) and np.isnan(common.normalise(1.0, 2.0, 1.0))


@struct.dataclass
class ToyState:
    offset: jax.Array  # [] drawn at reset: the episode
    reward: jax.Array  # [A]
    done: jax.Array
    metrics: dict


class ToyEnv:
    """2 agents, 4 steps; reward per agent and step = its action + the
    episode's offset (uniform in [0, 10), drawn at reset). One discrete
    action, so the random policy always plays 0."""

    num_agents, action_size = 2, 1
    config = type("Config", (), {"episode_length": 4})

    def reset(self, key):
        z = jnp.zeros(2)
        return ToyState(jax.random.uniform(key, (), maxval=10.0), z, jnp.array(False), {"m": jnp.zeros(())})

    def step(self, state, actions):
        return state.replace(reward=actions + state.offset, metrics={"m": actions.sum().astype(jnp.float32)})


class Fixed:
    """Plays the same actions every step."""

    def __init__(self, actions):
        self.actions = jnp.asarray(actions, jnp.float32)

    def policy_init(self, params, env_state, key):
        return {}

    def act(self, params, carry, env_state, key, greedy):
        return self.actions, carry


def test_score_returns_on_the_same_episodes(monkeypatch):
    monkeypatch.setitem(scripted.CONTROLLERS, ToyEnv, lambda env: Fixed([2.0, 2.0]))
    env, episodes = ToyEnv(), 16
    out = jax.jit(lambda k: common.score_returns(Fixed([1.0, 0.0]), None, env, k, episodes))(jax.random.key(3))
    # c = mean over the 16 episodes of offset * 2 agents * 4 steps. random (0, 0): c;
    # scripted (2, 2): 2 * 2 * 4 + c = 16 + c; learner (1, 0): 1 * 4 + c = 4 + c.
    keys = jax.random.split(jax.random.key(3), episodes)
    c = 8 * float(np.mean([jax.random.uniform(jax.random.split(k, 3)[0], (), maxval=10.0) for k in keys]))
    np.testing.assert_allclose(float(out["random_return"]), c, rtol=1e-5)
    np.testing.assert_allclose(float(out["scripted_return"]), 16 + c, rtol=1e-5)
    np.testing.assert_allclose(float(out["return"]), 4 + c, rtol=1e-5)
    # (4 + c - c) / (16 + c - c): exact only because all three played the same episodes
    np.testing.assert_allclose(float(out["normalised_score"]), 0.25, rtol=1e-5)
    # per seed, vmapped as evaluate is
    keys = jax.random.split(jax.random.key(0), 3)
    scores = jax.jit(jax.vmap(lambda k: common.normalised_score(Fixed([2.0, 0.0]), None, env, k, 8)))(keys)
    np.testing.assert_allclose(scores, [0.5, 0.5, 0.5], rtol=1e-5)


# -- lookup and reference policies -----------------------------------------------------


def test_controller_lookup_and_errors():
    env = make("navigation-2", backend="native")
    assert isinstance(scripted.controller(env), scripted.NavigationController)
    ctrl = scripted.controller(wrappers.batched(env, 2))  # unwraps
    assert isinstance(ctrl, scripted.NavigationController) and ctrl.env is env
    with pytest.raises(ValueError, match="no scripted controller for task class ToyEnv"):
        scripted.controller(ToyEnv())
    assert isinstance(reference.make_policy("random", env), common.RandomPolicy)
    assert isinstance(reference.make_policy("scripted", env), scripted.NavigationController)
    with pytest.raises(ValueError, match="policy: expected one of"):
        reference.make_policy("greedy", env)


# -- assignments against brute force ------------------------------------------------------


def brute_force(cost):
    n = cost.shape[0]
    return min(itertools.permutations(range(n)), key=lambda p: cost[np.arange(n), list(p)].sum())


def test_assignments_hand_worked_and_brute_force():
    # Greedy alone takes the cheapest pair (0, 0) = 1 first and must then pay 10 for (1, 1): 11;
    # one swap finds (0, 1) + (1, 0) = 2 + 2 = 4.
    cost = jnp.array([[1.0, 2.0], [2.0, 10.0]])
    np.testing.assert_array_equal(scripted.greedy_assignment(cost, swaps=0), [0, 1])
    np.testing.assert_array_equal(scripted.greedy_assignment(cost), [1, 0])
    # More robots than landmarks: the robot left over gets -1.
    np.testing.assert_array_equal(scripted.greedy_assignment(jnp.array([[1.0], [0.5], [3.0]])), [-1, 0, -1])
    perms = np.array(list(itertools.permutations(range(5))), np.int32)
    rng = np.random.default_rng(0)
    gaps = []
    for _ in range(20):
        c = rng.uniform(0, 10, (5, 5)).astype(np.float32)
        best = c[np.arange(5), list(brute_force(c))].sum()
        np.testing.assert_allclose(c[np.arange(5), scripted.optimal_assignment(jnp.asarray(c), perms)].sum(), best)
        gaps.append(c[np.arange(5), scripted.greedy_assignment(jnp.asarray(c))].sum() - best)
    assert min(gaps) >= -1e-4 and np.mean(gaps) < 1.0  # a local optimum, close to the best


# -- each family: scripted well above random, on the same episodes --------------------------


def references(env, episodes):
    """(score_returns of the random policy as the learner, the scripted controller's evaluate)."""
    ctrl = scripted.controller(env)

    def run(k):
        return common.score_returns(common.RandomPolicy(env), None, env, k, episodes), common.evaluate(
            ctrl, None, env, k, episodes
        )

    score, out = jax.jit(run)(jax.random.key(0))
    return {k: float(v) for k, v in score.items()}, {k: np.asarray(v) for k, v in out.items()}


@pytest.fixture(scope="module")
def navigation_2():
    return references(make("navigation-2", backend="native", check_actions=False), 16)


def test_navigation_scripted_occupies_landmarks(navigation_2):
    score, out = navigation_2
    # the random policy scored against itself on the same episodes: exactly 0
    assert score["return"] == score["random_return"] and score["normalised_score"] == 0.0
    np.testing.assert_allclose(out["return"].mean(), score["scripted_return"], rtol=1e-6)
    # measured: scripted -176, random -549 (20 episodes); 1.9 of 2 i-to-i was -206
    assert score["scripted_return"] > score["random_return"] + 150, score
    assert out["landmarks_occupied/final"].mean() >= 1.8, out["landmarks_occupied/final"]


def test_coverage_scripted_covers_more():
    env = make("coverage-2x5", backend="native", episode_length=40, check_actions=False)
    score, out = references(env, 8)
    # a covered target is worth 2 agents / 5 targets = 0.4 per step; 40 steps
    assert score["scripted_return"] > score["random_return"] + 5, score
    # reward/energy is the per-sensor mean, -0.1 a rotating step: rotates less than half the time
    assert out["reward/energy/sum"].mean() > -0.5 * 40 * 0.1, out["reward/energy/sum"]


def test_foraging_scripted_collects_food():
    env = make("foraging-small-2", backend="native", check_actions=False)
    score, out = references(env, 8)
    assert out["food_collected/sum"].mean() >= 2, out["food_collected/sum"]
    assert score["scripted_return"] > score["random_return"] + 0.5, score
