"""Bad input gets a clear error at the API edge, naming what was wrong:
task names, overrides, backends, keys and actions, eagerly and under jit."""

import dataclasses

import jax
import jax.numpy as jnp
import pytest

import algorithms
import mamujoco_tasks as mt


@pytest.fixture(scope="module")
def nav():
    env = mt.make("navigation-2", backend="native")  # discrete and continuous actions
    return env, env.reset(jax.random.key(0))


@pytest.fixture(scope="module")
def jit_step(nav):
    return jax.jit(nav[0].step)


def test_unknown_task_name_says_what_is_registered():
    # a misspelling: the close names; a known form with numbers out of range:
    # the range; a known task at a version it does not have: its versions
    with pytest.raises(ValueError, match=r"unknown task name 'navigaton-3'; did you mean \['navigation-3'"):
        mt.make("navigaton-3")
    with pytest.raises(ValueError, match=r"unknown task name 'navigation-99'; .* are navigation-\{2\.\.15\}"):
        mt.make("navigation-99")
    with pytest.raises(ValueError, match=r"'navigation-0-v1'; .* are navigation-\{2\.\.15\}"):
        mt.make("navigation-0-v1")
    with pytest.raises(ValueError, match=r"'coverage-9x9'; .* are coverage-\{2\.\.5\}x\{1\.\.10\}"):
        mt.make("coverage-9x9")
    with pytest.raises(ValueError, match=r"'foraging-small-7'; .* are foraging-small-\{2\.\.4\}"):
        mt.make("foraging-small-7")
    with pytest.raises(ValueError, match="unknown task name 'navigation-3-v7'; 'navigation-3' has versions v0, v1"):
        mt.make("navigation-3-v7")
    with pytest.raises(ValueError, match="unknown task name 'qwerty'; no registered name is close"):
        mt.make("qwerty")


def test_bad_overrides_are_named():
    with pytest.raises(ValueError, match=r"bad override 'episode_lenght' for task 'navigation-2-v\d+'.*episode_length"):
        mt.make("navigation-2", episode_lenght=5)
    with pytest.raises(ValueError, match="num_robots must be in 2..15, got 1"):
        mt.make("navigation-2", num_robots=1)
    for length in (0, -5, 2.5):
        with pytest.raises(ValueError, match=f"episode_length must be an int >= 1 \\(agent steps\\), got {length}"):
            mt.make("navigation-2", episode_length=length)
    for task, field, value, want in [
        ("navigation-2", "sigma", 0.0, "> 0"),
        ("navigation-2", "occupied_radius", -0.1, "> 0"),
        ("navigation-2", "landmark_extent", -1.0, "> 0"),
        ("foraging-2", "sigma", -1.0, "> 0"),
        ("foraging-2", "spawn_clearance", -0.1, ">= 0"),
    ]:
        with pytest.raises(ValueError, match=f"^{field} must be {want} \\(m\\), got {value}"):
            mt.make(task, **{field: value})
    with pytest.raises(ValueError, match="bad override 'scales' .* expected a Scales or a dict of its fields, got 3"):
        mt.make("navigation-2", scales=3)  # had been taken, to fail inside the first step
    with pytest.raises(ValueError, match=r"bad override 'scene' .*\['sim_step'\] not among the SceneConfig fields"):
        mt.make("navigation-2", scene={"sim_step": 0.01})
    with pytest.raises(ValueError, match="ctrl_dt"):
        mt.make("navigation-2", ctrl_dt=0.015)  # not a whole number of physics steps
    with pytest.raises(ValueError, match=r"backend must be one of \['mjx', 'native'\], got 'gpu'"):
        mt.make("navigation-2", backend="gpu")


@pytest.mark.parametrize(
    "key",
    [0, jnp.zeros(3, jnp.uint32), jax.random.split(jax.random.key(0), 2), "seed"],
    ids=["int", "uint32[3]", "key-batch", "str"],
)
def test_bad_key(nav, key):
    env, _ = nav
    with pytest.raises(ValueError, match="^key: expected"):
        env.reset(key)


@pytest.mark.parametrize(
    "actions, message",
    [
        (jnp.zeros(3, jnp.int32), r"actions: expected an int array of shape \(2,\).*got shape \(3,\)"),
        (jnp.zeros((2, 1), jnp.int32), r"actions: expected an int array of shape \(2,\)"),
        (jnp.zeros(2, bool), "actions: expected int32 or float32, got dtype bool"),
        (jnp.zeros((2, 2), jnp.complex64), "actions: expected int32 or float32, got dtype complex64"),
        (jnp.zeros((2, 3), jnp.float32), r"actions: expected a float array of shape \(2, 2\)"),
        (jnp.array([0, 5], jnp.int32), r"actions must be integers in \[0, 5\), got \[5\] at positions \[\[1\]\]"),
        (jnp.array([-1, 0], jnp.int32), r"actions must be integers in \[0, 5\), got \[-1\]"),
        (jnp.array([[0.0, jnp.nan], [0.0, 0.0]]), "actions contain NaN or inf"),
        (jnp.array([[0.0, 0.0], [jnp.inf, 0.0]]), "actions contain NaN or inf"),
        (jnp.array([[0.0, 1.5], [0.0, 0.0]]), r"continuous actions must lie in \[-1, 1\].*got \[1.5\]"),
    ],
    ids=["long", "2d", "bool", "complex", "cont-shape", "too-big", "negative", "nan", "inf", "cont-range"],
)
def test_bad_actions_eager(nav, actions, message):
    env, state = nav
    with pytest.raises(ValueError, match=message):
        env.step(state, actions)


def test_shape_and_dtype_errors_surface_at_trace_time_under_jit(jit_step, nav):
    _, state = nav
    with pytest.raises(ValueError, match=r"actions: expected an int array of shape \(2,\)"):
        jit_step(state, jnp.zeros(3, jnp.int32))


@pytest.mark.parametrize(
    "actions, message",
    [
        (jnp.array([0, 7], jnp.int32), r"actions must be integers in \[0, 5\), got \[7\]"),
        (jnp.array([[jnp.nan, 0.0], [0.0, 0.0]]), "actions contain NaN or inf"),
    ],
    ids=["too-big", "nan"],
)
def test_bad_action_values_raise_under_jit(jit_step, nav, actions, message):
    """Values are unknown while tracing: a host callback checks them each
    step and raises; the error reaches the caller with the reason in it."""
    _, state = nav
    with pytest.raises(Exception, match=message):
        jax.block_until_ready(jit_step(state, actions))
    ok = jit_step(state, jnp.array([1, 1], jnp.int32))  # and the compiled step still works
    assert int(ok.step_count) == 1


@pytest.mark.parametrize("task", ["coverage-2x1-v0"])  # v0 coverage has no continuous variant
def test_float_actions_on_a_discrete_only_task(task):
    env = mt.make(task, backend="native")
    state = env.reset(jax.random.key(0))
    with pytest.raises(ValueError, match="this task takes discrete int32 actions"):
        env.step(state, jnp.zeros((env.num_agents, 2), jnp.float32))
    with pytest.raises(ValueError, match=rf"actions must be integers in \[0, {env.action_size}\)"):
        env.step(state, jnp.full(env.num_agents, env.action_size, jnp.int32))


@pytest.mark.parametrize("norm", [0.0, -1.0])
def test_every_learner_refuses_a_gradient_clip_that_is_not_positive(nav, norm):
    # optax's clip at 0 zeroes every step and at -1 flips its sign: each
    # learner with the field names it instead
    envs = {"hitmac": mt.make("coverage-2x2", backend="native")}  # needs the sub-task API
    checked = []
    for name in sorted(algorithms.ALGORITHMS):
        module = algorithms.get(name)
        if "max_grad_norm" in {f.name for f in dataclasses.fields(module.Config)}:
            with pytest.raises(ValueError, match="max_grad_norm"):
                module.make_learner(module.Config(max_grad_norm=norm), envs.get(name, nav[0]))
            checked.append(name)
    assert len(checked) >= 8, checked
