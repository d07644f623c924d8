"""The PettingZoo adapter: PettingZoo's own API test on a small scene of each
family, with discrete and continuous actions, observations inside the task's
bounds, Gymnasium seeding, terminations kept apart from truncations, action
errors at the edge, and the global state."""

import gymnasium
import jax.numpy as jnp
import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

from mamujoco_tasks import navigation
from mamujoco_tasks.pettingzoo import ParallelEnv, parallel_env

EPISODE = 6


@pytest.fixture(scope="module")
def nav():
    env = parallel_env("navigation-2", episode_length=EPISODE)
    yield env
    env.close()


@pytest.fixture(scope="module")
def nav_continuous():
    env = parallel_env("navigation-2", episode_length=EPISODE, continuous=True)
    yield env
    env.close()


@pytest.mark.parametrize("continuous", [False, True], ids=["discrete", "continuous"])
@pytest.mark.parametrize("name", ["navigation-2", "coverage-2x2", "foraging-2"])
def test_parallel_api(name, continuous, request):
    if name == "navigation-2":
        env = request.getfixturevalue("nav_continuous" if continuous else "nav")
    else:
        env = parallel_env(name, episode_length=EPISODE, continuous=continuous)
    low, high = env.env.observation_bounds()
    space = env.observation_space("agent_0")
    np.testing.assert_array_equal(space.low, low)
    np.testing.assert_array_equal(space.high, high)
    assert space.shape == (env.env.observation_size,)
    if continuous:
        d = env.env.continuous_action_dim
        assert env.action_space("agent_0") == gymnasium.spaces.Box(-1.0, 1.0, (d,), np.float32)
    else:
        assert env.action_space("agent_0") == gymnasium.spaces.Discrete(env.env.action_size)
    # More cycles than the episode: the test sees the truncation and the agents leave.
    parallel_api_test(env, num_cycles=EPISODE + 2)

    obs, infos = env.reset(seed=3)
    assert env.agents == env.possible_agents == [f"agent_{i}" for i in range(env.env.num_agents)]
    for t in range(EPISODE + 1):
        assert set(obs) == set(infos) == set(env.possible_agents)
        for a, o in obs.items():  # the last step's too: inside the bounds
            assert env.observation_space(a).contains(o), (t, a, o, ~((o >= low) & (o <= high)))
            assert set(infos[a]) >= {"physics_failure", "step"} | set(env.env._reset_metrics())
        if t == EPISODE:
            break
        obs, rew, term, trunc, infos = env.step({a: env.action_space(a).sample() for a in env.agents})
        assert all(isinstance(r, float) and np.isfinite(r) for r in rew.values())
        assert not any(term.values())
        assert all(trunc.values()) == (t == EPISODE - 1)
    assert env.agents == []
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})
    if name != "navigation-2":
        env.close()


def test_seeding_follows_gymnasium(nav):
    def run(seed):
        obs, _ = nav.reset(seed=seed)
        traj = [obs["agent_0"]]
        for _ in range(3):
            obs, *_ = nav.step({a: 1 for a in nav.agents})
            traj.append(obs["agent_0"])
        return np.stack(traj)

    first = run(0)
    np.testing.assert_array_equal(first, run(0))  # seed 0 works and reproduces
    assert not np.allclose(first[0], run(1)[0])
    # seed=None continues the stream: a new episode each time, the same sequence after reseeding
    nav.reset(seed=0)
    a, b = nav.reset()[0]["agent_0"], nav.reset()[0]["agent_0"]
    nav.reset(seed=0)
    np.testing.assert_array_equal(a, nav.reset()[0]["agent_0"])
    assert not np.allclose(a, b) and not np.allclose(a, first[0])
    with pytest.raises(ValueError, match="seed"):
        nav.reset(seed=-1)


def test_bad_actions_name_the_agent_and_range(nav):
    nav.reset(seed=0)
    with pytest.raises(ValueError, match=r"'agent_1'.*\[0, 5\)"):
        nav.step({"agent_0": 1})
    with pytest.raises(ValueError, match=r"actions\['agent_0'\].*\[0, 5\).*got 5"):
        nav.step({"agent_0": 5, "agent_1": 0})
    with pytest.raises(ValueError, match=r"actions\['agent_1'\].*\[0, 5\).*got -1"):
        nav.step({"agent_0": 0, "agent_1": -1})
    with pytest.raises(ValueError, match=r"actions\['agent_0'\].*float"):
        nav.step({"agent_0": 1.0, "agent_1": 0})
    with pytest.raises(ValueError, match=r"actions\['agent_0'\].*str"):
        nav.step({"agent_0": "1", "agent_1": 0})
    with pytest.raises(ValueError, match="agent_9"):
        nav.step({"agent_0": 1, "agent_1": 1, "agent_9": 1})
    with pytest.raises(ValueError, match="agent"):
        nav.action_space("robot0")
    # none of that stepped the env; numpy and 0-d array ints are fine
    _, _, _, _, infos = nav.step({"agent_0": np.int64(1), "agent_1": np.array(2)})
    assert infos["agent_0"]["step"] == 1


def test_state_is_the_global_state(nav):
    nav.reset(seed=0)
    s = nav.state()
    assert s.shape == nav.state_space.shape == (nav.env.global_state_size,)
    # navigation's layout: every robot's proprio [6], then the landmarks [L, 2]
    np.testing.assert_allclose(s[-4:], np.asarray(nav._state.task.landmarks).reshape(-1))
    np.testing.assert_allclose(s[4:6], nav._state.obs[0, 4:6])  # robot 0's x, y


class _EndsAtStep3(navigation.Navigation):
    """Navigation whose task ends after three steps, to see a termination."""

    def _task_step(self, state, ph, task, actions, key):
        task, reward, metrics, _ = super()._task_step(state, ph, task, actions, key)
        return task, reward, metrics, state.step_count + 1 >= 3


def test_terminations_apart_from_truncations_and_physics_failure():
    cfg = navigation.NavigationConfig(num_robots=2, episode_length=10, check_actions=False)
    env = ParallelEnv(_EndsAtStep3(cfg, backend="native"))
    env.reset(seed=0)
    for t in range(3):
        _, _, term, trunc, infos = env.step({a: 1 for a in env.agents})
        assert all(term.values()) == (t == 2) and not any(trunc.values())
        assert not infos["agent_0"]["physics_failure"]
    assert env.agents == []

    # A blown-up physics state ends the episode as a termination, flagged in infos.
    env.reset(seed=0)
    ph = env._state.physics
    env._state = env._state.replace(physics=ph.replace(qvel=jnp.full_like(ph.qvel, jnp.nan)))
    _, rew, term, trunc, infos = env.step({a: 1 for a in env.agents})
    assert all(term.values()) and not any(trunc.values())
    assert all(i["physics_failure"] for i in infos.values())
    assert all(r == 0.0 for r in rew.values())
    assert env.agents == []


def test_continuous_actions_drive_the_wheels(nav_continuous):
    env = nav_continuous
    obs0, _ = env.reset(seed=0)
    for _ in range(3):
        obs, *_ = env.step({a: np.ones(2, np.float32) for a in env.agents})  # both wheels full forward
    for a in env.agents:
        assert obs[a][0] > 0.1, obs[a]  # forward speed
        heading = obs0[a][2:4]
        assert np.dot(obs[a][4:6] - obs0[a][4:6], heading) > 0.05  # moved along its heading (x, y)
    # a list, an int array and a float64 array are actions too
    _, _, _, _, infos = env.step({"agent_0": [0.5, -0.5], "agent_1": np.array([1, -1])})
    assert infos["agent_0"]["step"] == 4
    env.step({"agent_0": np.zeros(2), "agent_1": np.full(2, -1.0)})


@pytest.mark.parametrize(
    "bad, match",
    [
        (np.ones(3, np.float32), r"shape \(2,\)"),
        (1.0, r"shape \(2,\)"),
        (np.array([1.5, 0.0]), r"\[-1, 1\].*1\.5"),
        (np.array([np.nan, 0.0]), "nan"),
        (["a", "b"], "list"),
        (np.array([True, False]), "ndarray"),
        ([[0.0], [0.0, 1.0]], "list"),
    ],
)
def test_bad_continuous_actions_name_the_agent(nav_continuous, bad, match):
    env = nav_continuous
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"actions\['agent_1'\].*" + match):
        env.step({"agent_0": np.zeros(2, np.float32), "agent_1": bad})
    with pytest.raises(ValueError, match=r"'agent_1'.*shape \(2,\)"):
        env.step({"agent_0": np.zeros(2, np.float32)})
    assert env.step({a: np.zeros(2, np.float32) for a in env.agents})[4]["agent_0"]["step"] == 1  # not stepped before


class _NoContinuous(navigation.Navigation):
    continuous_action_dim = 0


def test_continuous_needs_a_continuous_variant():
    cfg = navigation.NavigationConfig(num_robots=2, episode_length=10, check_actions=False)
    with pytest.raises(ValueError, match=r"continuous: _NoContinuous has no continuous action variant"):
        ParallelEnv(_NoContinuous(cfg, backend="native"), continuous=True)
    with pytest.raises(ValueError, match="continuous: expected a bool"):
        ParallelEnv(navigation.Navigation(cfg, backend="native"), continuous="yes")
