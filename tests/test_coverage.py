"""coverage-NxM: shapes and a full episode, hand-placed coverage and
occlusion cases, the pan actuator, the reward terms, target motion, the
sub-task API and agreement of the two physics backends.

One small scene (2 sensors, 1 target, the default obstacle at the centre),
jitted once per module. Sensor 0 stands at 1.2 m on the 45 degree diagonal,
facing the centre when its pan joint is at 0.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mamujoco_tasks as mt
from mamujoco_tasks import coverage, registry

TASK = "coverage-2x1"
DEG = np.pi / 180


@pytest.fixture(scope="module")
def env():
    return mt.make(TASK, backend="native")


@pytest.fixture(scope="module")
def fns(env):
    return jax.jit(env.reset), jax.jit(env.step), jax.jit(env.view)


@pytest.fixture(scope="module")
def episode(env, fns):
    """A 100-step episode under random actions: the list of states."""
    reset, step, _ = fns
    state = reset(jax.random.key(0))
    keys = jax.random.split(jax.random.key(1), env.config.episode_length)
    states = [state]
    for k in keys:
        states.append(step(states[-1], jax.random.randint(k, (env.num_agents,), 0, env.action_size)))
    return states


def _ahead(env, i, dist, bearing_deg=0.0):
    """The point `dist` m from sensor i at `bearing_deg` off its base direction."""
    a = env.base_yaw[i] + bearing_deg * DEG
    return env.sensor_pos[i] + dist * np.array([np.cos(a), np.sin(a)])


def _placed(env, state, targets, pan0=0.0, speed=0.0):
    """`state` with sensor 0's pan at `pan0` (rad), the targets at `targets`
    and standing still (goal far away, speed `speed`)."""
    targets = jnp.asarray(np.array(targets, np.float32).reshape(-1, 2))
    m = targets.shape[0]
    qpos = state.physics.qpos.at[env.pan_qadr].set(jnp.array([pan0, 0.0]))
    task = state.task.replace(
        targets=targets,
        goals=jnp.tile(jnp.array([[-1.5, 1.5]]), (m, 1)),
        speeds=jnp.full(m, speed, jnp.float32),
        stuck=jnp.zeros(m, jnp.int32),
        pan_ctrl=qpos[env.pan_qadr],
    )
    return state.replace(physics=state.physics.replace(qpos=qpos, qvel=0 * state.physics.qvel), task=task)


def test_registered():
    assert registry.resolve("coverage-4x5") == "coverage-4x5-v0"
    ids = [t for t in registry.registered_tasks() if t.startswith("coverage-")]
    assert len(ids) == 4 * 10  # N in 2..5, M in 1..10
    with pytest.raises(ValueError, match="sensor_range"):
        mt.make(TASK, sensor_range=-1.0)
    with pytest.raises(ValueError, match="obstacles"):
        mt.make(TASK, obstacles=((5.0, 0.0),))


def test_episode_shapes_finite_truncated(env, episode):
    a, m = env.num_agents, env.num_targets
    assert env.observation_size == 2 + 4 * m
    assert env.global_state_size == 2 * a + 2 * m
    for s in episode:
        assert s.obs.shape == (a, env.observation_size)
        assert s.reward.shape == (a,)
        assert s.task.targets.shape == (m, 2) and s.task.pan_ctrl.shape == (a,)
        assert np.all(np.isfinite(s.obs)) and np.all(np.isfinite(s.reward))
        assert not bool(s.terminated) and not bool(s.info["physics_failure"])
    truncated = [bool(s.truncated) for s in episode[1:]]
    assert truncated == [False] * 99 + [True]
    last = episode[-1]
    assert sorted(last.metrics) == ["coverage_rate", "covered_targets", "reward/coverage", "reward/energy"]
    for s in episode[1:]:
        n = float(s.metrics["covered_targets"])
        assert float(s.metrics["coverage_rate"]) == pytest.approx(n / m)
        assert float(s.metrics["reward/coverage"]) == pytest.approx(n / m if n > 0 else -0.1)


def test_covered_ahead_not_behind_or_out_of_range(env, fns):
    reset, _, view = fns
    state = reset(jax.random.key(2))
    points = [
        _ahead(env, 0, 0.8),  # straight ahead, in range, short of the obstacle
        _ahead(env, 0, -0.3),  # behind the sensor
        _ahead(env, 0, 1.9, 40.0),  # inside the field of view, in range (R = 2)
        _ahead(env, 0, 2.1, 40.0),  # same bearing, out of range
        _ahead(env, 0, 0.8, 50.0),  # in range, outside +-45 degrees
    ]
    s = _placed(env, state, points)
    bearing, dist, visible = view(s.physics, s.task)
    np.testing.assert_allclose(np.abs(bearing[0]), np.array([0, 180, 40, 40, 50]) * DEG, atol=1e-4)
    np.testing.assert_allclose(dist[0], [0.8, 0.3, 1.9, 2.1, 0.8], atol=1e-5)
    assert visible[0].tolist() == [True, False, True, False, False]
    # The pan joint's angle, not the base, sets the view: turned 90 degrees
    # left, only the point 50 degrees left stays in view (now at -40).
    s = _placed(env, state, points, pan0=90 * DEG)
    assert view(s.physics, s.task)[2][0].tolist() == [False, False, False, False, True]
    s = _placed(env, state, points, pan0=20 * DEG)
    assert view(s.physics, s.task)[2][0].tolist() == [True, False, True, False, True]


def test_obstacle_occludes(env, fns):
    reset, _, view = fns
    state = reset(jax.random.key(2))
    points = [
        _ahead(env, 0, 1.6),  # behind the central obstacle
        _ahead(env, 0, 1.6, 25.0),  # same distance, clear line of sight
        _ahead(env, 0, 0.9),  # in front of the obstacle
        _ahead(env, 0, 1.6, -25.0),  # clear on the other side
        _ahead(env, 0, 1.8, 5.0),  # the ray passes 0.1 m from the obstacle's centre: blocked
    ]
    s = _placed(env, state, points)
    bearing, dist, visible = view(s.physics, s.task)
    assert np.all(dist[0] < env.config.sensor_range) and np.all(np.abs(bearing[0]) < 45 * DEG)
    assert visible[0].tolist() == [False, True, True, True, False]


def test_coverage_reward_through_step(env, fns):
    reset, step, _ = fns
    state = reset(jax.random.key(3))
    actions = jnp.zeros(env.num_agents, jnp.int32)
    s = step(_placed(env, state, [_ahead(env, 0, 0.8)]), actions)
    assert float(s.metrics["covered_targets"]) == 1.0
    np.testing.assert_allclose(s.reward, [1.0, 1.0], atol=1e-6)  # |covered| / M, shared
    assert s.obs[0, 2 + 3] == 1.0  # sensor 0's visible flag for target 0
    # Behind sensor 0, and out of range of sensor 1 on the far side: none covered.
    s = step(_placed(env, state, [_ahead(env, 0, -0.3)], pan0=jnp.pi / 2), actions)
    assert float(s.metrics["covered_targets"]) == 0.0
    np.testing.assert_allclose(s.reward, [-0.1, -0.1], atol=1e-6)


def test_pan_action_moves_joint_by_5_degrees(env, fns):
    reset, step, _ = fns
    s0 = reset(jax.random.key(4))
    s1 = step(s0, jnp.array([1, 2], jnp.int32))
    moved = (s1.physics.qpos - s0.physics.qpos)[env.pan_qadr] / DEG
    np.testing.assert_allclose(moved, [5.0, -5.0], atol=0.1)  # settled within one 0.1 s step
    np.testing.assert_allclose((s1.task.pan_ctrl - s0.task.pan_ctrl) / DEG, [5.0, -5.0], atol=1e-4)
    assert np.all(np.abs(s1.physics.qvel[env.pan_qadr]) < 0.05)
    s2 = step(s1, jnp.array([0, 0], jnp.int32))
    np.testing.assert_allclose((s2.physics.qpos - s1.physics.qpos)[env.pan_qadr] / DEG, [0, 0], atol=0.05)


def test_energy_counts_rotations(env, fns):
    reset, step, _ = fns
    s = reset(jax.random.key(5))
    for actions, energy in [([1, 0], [-0.1, 0.0]), ([0, 0], [0.0, 0.0]), ([2, 1], [-0.1, -0.1])]:
        s = step(s, jnp.array(actions, jnp.int32))
        assert float(s.metrics["reward/energy"]) == pytest.approx(np.mean(energy))
        np.testing.assert_allclose(s.reward, float(s.metrics["reward/coverage"]) + np.array(energy), atol=1e-6)


def test_targets_move_and_stay_in_arena(env, episode):
    targets = np.stack([np.asarray(s.task.targets) for s in episode])  # [T, M, 2]
    travelled = np.linalg.norm(np.diff(targets, axis=0), axis=-1).sum(axis=0)
    lo, hi = env.config.target_speed
    assert np.all(travelled > lo * 0.5 * env.config.ctrl_dt * 100)
    assert np.all(np.abs(targets) <= env.config.target_extent + 1e-6)
    assert np.all(env._free(jnp.asarray(targets)))
    step_len = np.linalg.norm(np.diff(targets, axis=0), axis=-1)
    assert np.all(step_len <= hi * env.config.ctrl_dt + 1e-5)


def test_blocked_target_gets_new_goal(env, fns):
    """A target whose straight path crosses the obstacle stops at it and,
    after `stuck_steps` blocked steps, heads for a new goal."""
    reset, step, _ = fns
    s = _placed(env, reset(jax.random.key(6)), [[0.5, 0.0]], speed=0.5)
    s = s.replace(task=s.task.replace(goals=jnp.array([[-0.5, 0.0]])))
    actions = jnp.zeros(env.num_agents, jnp.int32)
    goals = []
    for _ in range(12):
        s = step(s, actions)
        assert bool(env._free(s.task.targets)[0])
        goals.append(np.asarray(s.task.goals[0]))
    assert np.any([not np.allclose(g, [-0.5, 0.0]) for g in goals])


def test_subtask_api(env, fns):
    reset, step, _ = fns

    @jax.jit
    def low_level(prev, s, sub):
        return env.intrinsic_reward(prev, s, sub), env.subtask_done(s, sub), env.subtask_obs(s, sub)

    state = reset(jax.random.key(7))
    sub = jnp.zeros(env.num_agents, jnp.int32)
    assert env.num_subtasks == env.num_targets
    np.testing.assert_allclose(env.subtask_goals(state), state.task.targets)
    # Target at 60 degrees, out of view: panning 5 degrees toward it earns
    # track_progress_scale (5 per rad) * 5 degrees = 0.436; away, -0.436.
    prev = _placed(env, state, [_ahead(env, 0, 0.8, 60.0)])
    s = step(prev, jnp.array([1, 0], jnp.int32))
    r, done, obs = low_level(prev, s, sub)
    np.testing.assert_allclose(obs, s.obs[:, 2:6], atol=1e-6)  # the assigned target's observation block
    assert float(r[0]) == pytest.approx(5.0 * 5 * DEG, abs=0.01)
    assert not bool(done[0])
    r, _, _ = low_level(prev, step(prev, jnp.array([2, 0], jnp.int32)), sub)
    assert float(r[0]) == pytest.approx(-5.0 * 5 * DEG, abs=0.01)
    # Covered target: the bonus (1.0) and no progress; the sub-task is done.
    prev = _placed(env, state, [_ahead(env, 0, 0.8, 10.0)])
    r, done, _ = low_level(prev, step(prev, jnp.array([0, 0], jnp.int32)), sub)
    assert float(r[0]) == pytest.approx(1.0, abs=0.01)
    assert bool(done[0])


def test_backends_agree(env, fns):
    """MJX and the C engine: same pan angles, observations and rewards over 4 steps."""
    reset, step, _ = fns
    mjx_env = mt.make(TASK, backend="mjx")
    actions = jnp.array([[1, 2], [1, 0], [0, 2], [2, 1]], jnp.int32)
    key = jax.random.key(8)

    @jax.jit
    def mjx_rollout(key):
        def body(s, a):
            s = mjx_env.step(s, a)
            return s, (s.physics.qpos, s.obs, s.reward)

        return jax.lax.scan(body, mjx_env.reset(key), actions)[1]

    s = reset(key)
    for t, (qpos, obs, reward) in enumerate(zip(*mjx_rollout(key))):
        s = step(s, actions[t])
        np.testing.assert_allclose(s.physics.qpos, qpos, atol=1e-4)
        np.testing.assert_allclose(s.obs, obs, atol=1e-4)
        np.testing.assert_allclose(s.reward, reward, atol=1e-6)


def test_config_layout():
    pos, yaw = coverage.sensor_layout(coverage.CoverageConfig(num_sensors=4))
    np.testing.assert_allclose(np.linalg.norm(pos, axis=-1), 1.2)
    facing = np.stack([np.cos(yaw), np.sin(yaw)], -1)
    np.testing.assert_allclose(np.sum(facing * -pos, axis=-1), 1.2, atol=1e-6)  # bases face the centre
