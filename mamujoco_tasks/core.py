"""The env base: a static object (compiled model, ids, config) with pure
`reset(key) -> State` and `step(state, actions) -> State`.

Agents are the leading axis of every per-agent array. A task subclass
provides the scene, the reset distribution, the action-to-control map, the
reward terms and the observation; this class owns substepping, physics
failure handling, the time limit and input checks.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from mamujoco_tasks import physics as physics_lib
from mamujoco_tasks import scene as scene_lib


@struct.dataclass
class State:
    """Dynamic state of one env instance (batch it with `jax.vmap`)."""

    physics: physics_lib.Physics
    task: Any  # the task's own typed fields, e.g. `NavigationTask`
    obs: jax.Array  # [A, obs_dim]
    reward: jax.Array  # [A]
    terminated: jax.Array  # [] bool: the episode ended (task over or physics failure)
    truncated: jax.Array  # [] bool: the time limit cut the episode
    step_count: jax.Array  # [] int32
    key: jax.Array  # PRNG key for in-episode randomness
    metrics: dict[str, jax.Array]  # named reward terms (per-agent means) and task metrics
    info: dict[str, jax.Array]  # "physics_failure" [] bool

    @property
    def done(self) -> jax.Array:
        return jnp.logical_or(self.terminated, self.truncated)


@dataclasses.dataclass(frozen=True)
class BaseConfig:
    """Settings every task shares."""

    scene: scene_lib.SceneConfig = scene_lib.SceneConfig()
    ctrl_dt: float = 0.1
    """One agent step, in seconds; `n_substeps = ctrl_dt / scene.sim_dt`."""
    episode_length: int = 100
    """Agent steps before truncation."""
    check_actions: bool = True
    """Check action values inside jitted steps too (on the host, in the native physics
    step's callback; one extra host call per step with MJX)."""


def n_substeps(cfg: BaseConfig) -> int:
    n = cfg.ctrl_dt / cfg.scene.sim_dt
    if n < 1 or abs(n - round(n)) > 1e-6:
        raise ValueError(f"ctrl_dt ({cfg.ctrl_dt}) must be a whole multiple of scene.sim_dt ({cfg.scene.sim_dt})")
    return int(round(n))


def _raise_bad_actions(actions, num_actions):
    a = np.asarray(actions)
    if a.dtype.kind == "f":
        if not np.all(np.isfinite(a)):
            raise ValueError("actions contain NaN or inf")
        out = np.abs(a) > 1.0
        if np.any(out):
            raise ValueError(
                f"continuous actions must lie in [-1, 1] (fractions of the actuator range), got "
                f"{a[out].tolist()[:8]} at positions {np.argwhere(out).tolist()[:8]}"
            )
        return
    bad = (a < 0) | (a >= num_actions)
    if np.any(bad):
        raise ValueError(
            f"actions must be integers in [0, {num_actions}), got {a[bad].tolist()[:8]} "
            f"at positions {np.argwhere(bad).tolist()[:8]}"
        )


class MultiAgentEnv:
    """Base of every task. Subclasses set `config_cls` and implement the
    `_`-prefixed hooks below."""

    num_agents: int
    observation_size: int
    action_size: int  # number of discrete actions
    continuous_action_dim: int = 0  # > 0 where a continuous variant exists

    def __init__(self, config: BaseConfig, backend: str = "native"):
        length = config.episode_length
        if isinstance(length, bool) or not isinstance(length, (int, np.integer)) or length < 1:
            raise ValueError(f"episode_length must be an int >= 1 (agent steps), got {length!r}")
        self.config = config
        self.n_substeps = n_substeps(config)
        spec = self._build_spec()
        self.mj_model: mujoco.MjModel = spec.compile()
        self.backend = physics_lib.make_backend(backend, self.mj_model, self.n_substeps)
        self._setup()

    # -- hooks -------------------------------------------------------------
    def _build_spec(self) -> mujoco.MjSpec:
        raise NotImplementedError

    def _setup(self) -> None:
        """Look up ids once; set num_agents, observation_size, action_size."""
        raise NotImplementedError

    def _reset_task(self, key: jax.Array) -> tuple[jax.Array, Any]:
        """Returns (qpos [nq], task state)."""
        raise NotImplementedError

    def _ctrl(self, state: State, actions: jax.Array) -> tuple[jax.Array, Any]:
        """Returns (ctrl [nu], task state) for this step's actions."""
        raise NotImplementedError

    def _task_step(
        self, state: State, physics: physics_lib.Physics, task: Any, actions: jax.Array, key: jax.Array
    ) -> tuple[Any, jax.Array, dict[str, jax.Array], jax.Array]:
        """Returns (task, reward [A], metrics, terminated) after physics moved."""
        raise NotImplementedError

    def _obs(self, physics: physics_lib.Physics, task: Any) -> jax.Array:
        raise NotImplementedError

    def global_state(self, state: State) -> jax.Array:
        """Flat global state for centralised critics."""
        raise NotImplementedError

    def observation_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """`(low, high)`, each `[observation_size]` float32: the range of each
        observation entry (+-inf where it has no bound). Tasks override it."""
        inf = np.full(self.observation_size, np.inf, np.float32)
        return -inf, inf

    def _reset_metrics(self) -> dict[str, jax.Array]:
        raise NotImplementedError

    # -- API ---------------------------------------------------------------
    @property
    def global_state_size(self) -> int:
        return int(jax.eval_shape(self.global_state, jax.eval_shape(self.reset, jax.random.key(0))).shape[-1])

    def reset(self, key: jax.Array) -> State:
        key = _check_key(key)
        key, reset_key = jax.random.split(key)
        qpos, task = self._reset_task(reset_key)
        m = self.mj_model
        ph = physics_lib.Physics(
            time=jnp.zeros((), jnp.float32),
            qpos=qpos.astype(jnp.float32),
            qvel=jnp.zeros(m.nv, jnp.float32),
            act=jnp.zeros(m.na, jnp.float32),
            sensordata=jnp.zeros(m.nsensordata, jnp.float32),
        )
        ph = self.backend.forward(ph)
        a = self.num_agents
        return State(
            physics=ph,
            task=task,
            obs=self._obs(ph, task),
            reward=jnp.zeros(a, jnp.float32),
            terminated=jnp.array(False),
            truncated=jnp.array(False),
            step_count=jnp.zeros((), jnp.int32),
            key=key,
            metrics=self._reset_metrics(),
            info={"physics_failure": jnp.array(False)},
        )

    def step(self, state: State, actions: jax.Array) -> State:
        actions, check = self._check_actions(actions)
        ctrl, task = self._ctrl(state, actions)
        ph = self.backend.step(state.physics, ctrl, check)
        # A blow-up ends this episode only: keep the last good physics, flag it.
        failed = _physics_failed(state.physics, ph, self.config.ctrl_dt)
        ph = jax.tree.map(lambda new, old: jnp.where(failed, old, new), ph, state.physics)
        key, step_key = jax.random.split(state.key)
        task, reward, metrics, terminated = self._task_step(state, ph, task, actions, step_key)
        # The observation of the stepped task, before the rollback below: the
        # reward hook computed the same quantities (coverage's occlusion rays,
        # the robots' distances), and XLA shares them only when both see the
        # same task. On a failed step it is the last state's own observation.
        obs = jnp.where(failed, state.obs, self._obs(ph, task))
        # ... and the task with it (targets, food, pan targets), so the flagged
        # last state is the consistent pre-step one.
        task = jax.tree.map(lambda new, old: jnp.where(failed, old, new), task, state.task)
        reward = jnp.where(failed, 0.0, reward)
        step_count = state.step_count + 1
        return state.replace(
            physics=ph,
            task=task,
            obs=obs,
            reward=reward.astype(jnp.float32),
            terminated=jnp.logical_or(terminated, failed),
            truncated=step_count >= self.config.episode_length,
            step_count=step_count,
            key=key,
            metrics=metrics,
            info={"physics_failure": failed},
        )

    def _check_actions(self, actions) -> tuple[jax.Array, physics_lib.Check | None]:
        """Checks shape and dtype now; values now when they are concrete,
        else returns the host check that the physics step runs (one host call
        per batched step with the native backend's physics; a
        `jax.debug.callback` would be unrolled into one call per env under
        vmap, half the native throughput at batch 64, benchmarks/RESULTS.md)."""
        if not hasattr(actions, "shape") or not hasattr(actions, "dtype"):
            actions = jnp.asarray(actions)
        discrete_shape = (self.num_agents,)
        cont_shape = (self.num_agents, self.continuous_action_dim)
        if jnp.issubdtype(actions.dtype, jnp.integer):
            if tuple(actions.shape) != discrete_shape:
                raise ValueError(
                    f"actions: expected an int array of shape {discrete_shape} (one discrete action "
                    f"per agent), got shape {tuple(actions.shape)}"
                )
        elif jnp.issubdtype(actions.dtype, jnp.floating):
            if not self.continuous_action_dim:
                raise ValueError(
                    f"actions: this task takes discrete int32 actions of shape {discrete_shape}, "
                    f"got dtype {actions.dtype}"
                )
            if tuple(actions.shape) != cont_shape:
                raise ValueError(
                    f"actions: expected a float array of shape {cont_shape} (continuous variant), "
                    f"got shape {tuple(actions.shape)}"
                )
        else:
            raise ValueError(f"actions: expected int32 or float32, got dtype {actions.dtype}")
        if isinstance(actions, jax.core.Tracer):
            if self.config.check_actions:
                return actions, (functools.partial(_raise_bad_actions, num_actions=self.action_size), actions)
            return actions, None
        _raise_bad_actions(actions, self.action_size)
        return jnp.asarray(actions), None


def _check_key(key) -> jax.Array:
    if not isinstance(key, jax.Array) or not (
        jnp.issubdtype(key.dtype, jax.dtypes.prng_key) or (key.dtype == jnp.uint32 and key.shape == (2,))
    ):
        raise ValueError(f"key: expected a JAX PRNG key (jax.random.key(seed)), got {type(key).__name__}")
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key) and key.shape != ():
        raise ValueError(
            f"key: expected one PRNG key, got a batch of shape {key.shape}; "
            "vmap reset over the keys (or use wrappers.VmapWrapper)"
        )
    return key


def _physics_failed(old: physics_lib.Physics, new: physics_lib.Physics, ctrl_dt: float) -> jax.Array:
    finite = jnp.all(jnp.isfinite(new.qpos)) & jnp.all(jnp.isfinite(new.qvel))
    bounded = jnp.all(jnp.abs(new.qpos) < 1e3) & jnp.all(jnp.abs(new.qvel) < 1e3)
    # The C engine resets an unstable simulation to qpos0 and time 0.
    advanced = jnp.abs(new.time - old.time - ctrl_dt) < 0.5 * ctrl_dt
    return ~(finite & bounded & advanced)
