"""A PettingZoo `ParallelEnv` over one env instance, for users of other
libraries (the only place where agents are dict keys).

    env = parallel_env("navigation-3", render_mode="rgb_array")
    obs, infos = env.reset(seed=0)
    while env.agents:
        actions = {a: env.action_space(a).sample() for a in env.agents}
        obs, rewards, terminations, truncations, infos = env.step(actions)
    frame = env.render()   # uint8 [H, W, 3]
    env.close()

Agents are `agent_0 .. agent_{N-1}` (agent axis order). Spaces are
Gymnasium's:

- observations `Box(low, high, (env.observation_size,), float32)` with the
  task's `observation_bounds()` (+-inf only where an entry has no bound,
  such as a robot's speed); layouts in each task module's docstring;
- actions `Discrete(env.action_size)`, or with `continuous=True` the task's
  continuous variant, `Box(-1, 1, (env.continuous_action_dim,), float32)`
  (navigation: left and right wheel speeds; coverage: a pan rate; foraging:
  wheel speeds and a load signal); a task without one is a ValueError;
- `state_space` a `Box(-inf, inf)` of `env.global_state_size`.

`terminations` come from `State.terminated` (the task ended, or the physics
failed: then `infos[agent]["physics_failure"]` is True), `truncations` from
`State.truncated` (the time limit); the two are kept apart. Every task ends
an episode for all agents at once, so `agents` empties on that step.
`infos[agent]` holds `physics_failure`, `step` and the task's metrics.

Seeding follows Gymnasium: `reset(seed=s)` restarts the random stream from
`s`; `reset()` continues it (drawn from OS entropy if never seeded).
"""

from __future__ import annotations

import functools
from typing import Any

import gymnasium
import jax
import numpy as np
import pettingzoo

from mamujoco_tasks import registry, render
from mamujoco_tasks.core import MultiAgentEnv, State

RENDER_MODES = ("rgb_array",)


def parallel_env(
    name: str,
    render_mode: str | None = None,
    render_size: tuple[int, int] = (320, 240),
    render_camera: str = "top",
    continuous: bool = False,
    **kw,
) -> ParallelEnv:
    """`make(name, **kw)` as a PettingZoo `ParallelEnv`. `render_size` is
    (width, height); `render_camera` one of `render.CAMERAS` or a model
    camera; `continuous` picks the task's continuous action variant. Actions
    are checked here, on the host, so the jitted step skips its own check
    (`check_actions=False`) unless `kw` says otherwise."""
    kw.setdefault("check_actions", False)
    env = registry.make(name, **kw)
    return ParallelEnv(
        env,
        render_mode=render_mode,
        render_size=render_size,
        render_camera=render_camera,
        name=registry.resolve(name),
        continuous=continuous,
    )


class ParallelEnv(pettingzoo.ParallelEnv):
    """See the module docstring. Holds the current `State`; reset and step
    are jitted once per instance."""

    def __init__(
        self,
        env: MultiAgentEnv,
        render_mode: str | None = None,
        render_size: tuple[int, int] = (320, 240),
        render_camera: str = "top",
        name: str | None = None,
        continuous: bool = False,
    ):
        if not isinstance(continuous, (bool, np.bool_)):
            raise ValueError(f"continuous: expected a bool, got {continuous!r}")
        if continuous and not env.continuous_action_dim:
            raise ValueError(
                f"continuous: {name or type(env).__name__} has no continuous action variant "
                f"(continuous_action_dim == 0); use continuous=False (Discrete({env.action_size}) actions)"
            )
        if render_mode is not None and render_mode not in RENDER_MODES:
            raise ValueError(f"render_mode: expected None or one of {list(RENDER_MODES)}, got {render_mode!r}")
        if not isinstance(render_size, (tuple, list)) or len(render_size) != 2:
            raise ValueError(f"render_size: expected (width, height), got {render_size!r}")
        render.check_size(*render_size, names=("render_size[0] (width)", "render_size[1] (height)"))
        render.check_camera(getattr(env, "unwrapped", env).mj_model, render_camera, name="render_camera")
        self.env = env
        self.render_mode = render_mode
        self.render_size = tuple(int(v) for v in render_size)
        self.render_camera = render_camera
        self.metadata = {
            "name": name or type(env).__name__,
            "render_modes": list(RENDER_MODES),
            "render_fps": 1.0 / env.config.ctrl_dt,
            "is_parallelizable": True,
        }
        self.possible_agents = [f"agent_{i}" for i in range(env.num_agents)]
        self.agents: list[str] = []
        self._index = {a: i for i, a in enumerate(self.possible_agents)}
        self.continuous = bool(continuous)
        low, high = (np.asarray(b, np.float32) for b in env.observation_bounds())
        if low.shape != (env.observation_size,) or high.shape != low.shape or np.any(low > high):
            raise ValueError(
                f"env.observation_bounds(): expected (low, high) of shape ({env.observation_size},) with "
                f"low <= high, got shapes {low.shape}, {high.shape}"
            )
        self.observation_spaces = {a: gymnasium.spaces.Box(low, high, dtype=np.float32) for a in self.possible_agents}
        if self.continuous:
            box = functools.partial(gymnasium.spaces.Box, -1.0, 1.0, (env.continuous_action_dim,), np.float32)
            self.action_spaces = {a: box() for a in self.possible_agents}
        else:
            self.action_spaces = {a: gymnasium.spaces.Discrete(env.action_size) for a in self.possible_agents}
        self.state_space = gymnasium.spaces.Box(-np.inf, np.inf, (env.global_state_size,), np.float32)
        self._reset = jax.jit(env.reset)
        self._step = jax.jit(env.step)
        self._global_state = jax.jit(env.global_state)
        self._key: jax.Array | None = None
        self._state: State | None = None
        self._renderer = None

    # -- spaces ------------------------------------------------------------
    def observation_space(self, agent: str) -> gymnasium.spaces.Box:
        return self.observation_spaces[self._check_agent(agent)]

    def action_space(self, agent: str) -> gymnasium.spaces.Discrete | gymnasium.spaces.Box:
        return self.action_spaces[self._check_agent(agent)]

    def _check_agent(self, agent: str) -> str:
        if agent not in self._index:
            raise ValueError(f"agent: expected one of {self.possible_agents}, got {agent!r}")
        return agent

    # -- episode -----------------------------------------------------------
    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict[str, Any]]]:
        """`options` is accepted and unused (no task takes reset options)."""
        if seed is not None:
            if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
                raise ValueError(f"seed: expected None or an int >= 0, got {seed!r}")
            self._key = jax.random.key(int(seed))
        elif self._key is None:
            self._key = jax.random.key(int(np.random.SeedSequence().generate_state(1)[0]))
        self._key, key = jax.random.split(self._key)
        self._state = self._reset(key)
        self.agents = list(self.possible_agents)
        obs, _, _, _, infos = self._views(self._state)
        return obs, infos

    def step(self, actions: dict[str, Any]):
        if self._state is None:
            raise RuntimeError("step() before reset(): call reset() first")
        if not self.agents:
            raise RuntimeError("step() after the episode ended (no agents left): call reset() first")
        self._state = self._step(self._state, self._action_array(actions))
        views = self._views(self._state)
        if bool(self._state.terminated) or bool(self._state.truncated):
            self.agents = []
        return views

    def _action_array(self, actions: dict[str, Any]) -> np.ndarray:
        """int32 [N], or float32 [N, continuous_action_dim] when continuous."""
        n, d = self.env.action_size, self.env.continuous_action_dim
        what = f"a float array of shape ({d},) in [-1, 1]" if self.continuous else f"an int in [0, {n})"
        if not isinstance(actions, dict):
            raise ValueError(f"actions: expected a dict {{agent: {what}}}, got {type(actions).__name__}")
        unknown = [a for a in actions if a not in self.agents]
        if unknown:
            raise ValueError(f"actions: no live agent named {unknown} (live agents: {self.agents})")
        shape = (len(self.possible_agents), d) if self.continuous else (len(self.possible_agents),)
        out = np.zeros(shape, np.float32 if self.continuous else np.int32)
        for agent in self.agents:
            if agent not in actions:
                raise ValueError(f"actions: missing the action of agent {agent!r} ({what})")
            out[self._index[agent]] = (self._continuous if self.continuous else self._discrete)(agent, actions[agent])
        return out

    def _discrete(self, agent: str, a: Any) -> int:
        n = self.env.action_size
        if isinstance(a, (np.ndarray, jax.Array)) and a.shape == ():
            a = a.item() if np.issubdtype(a.dtype, np.integer) else a
        if isinstance(a, (bool, np.bool_)) or not isinstance(a, (int, np.integer)):
            raise ValueError(f"actions[{agent!r}]: expected an int in [0, {n}), got {type(a).__name__} {a!r}")
        if not 0 <= a < n:
            raise ValueError(f"actions[{agent!r}]: expected an int in [0, {n}), got {a}")
        return int(a)

    def _continuous(self, agent: str, a: Any) -> np.ndarray:
        d = self.env.continuous_action_dim
        want = f"a float array of shape ({d},) in [-1, 1]"
        try:
            arr = np.asarray(a)
        except ValueError:  # ragged
            arr = np.empty(0, object)
        if arr.dtype.kind not in "fiu" or arr.shape != (d,):
            raise ValueError(f"actions[{agent!r}]: expected {want}, got {type(a).__name__} {a!r}")
        arr = arr.astype(np.float32)
        if not np.all(np.isfinite(arr)) or np.any(np.abs(arr) > 1.0):
            raise ValueError(f"actions[{agent!r}]: expected {want}, got {arr.tolist()}")
        return arr

    def _views(self, state: State):
        """The per-agent dicts of the live agents, from one device-to-host copy."""
        obs, reward, term, trunc, step, metrics, failure = jax.device_get(
            (
                state.obs,
                state.reward,
                state.terminated,
                state.truncated,
                state.step_count,
                state.metrics,
                state.info["physics_failure"],
            )
        )
        info = {"physics_failure": bool(failure), "step": int(step), **{k: float(v) for k, v in metrics.items()}}
        live = [(a, self._index[a]) for a in self.agents]
        return (
            {a: np.array(obs[i], np.float32) for a, i in live},
            {a: float(reward[i]) for a, i in live},
            {a: bool(term) for a, _ in live},
            {a: bool(trunc) for a, _ in live},
            {a: dict(info) for a, _ in live},
        )

    def state(self) -> np.ndarray:
        """The global state `env.global_state(state)` [global_state_size]."""
        if self._state is None:
            raise RuntimeError("state() before reset(): call reset() first")
        return np.asarray(self._global_state(self._state), np.float32)

    # -- rendering ---------------------------------------------------------
    def render(self) -> np.ndarray | None:
        """uint8 [height, width, 3] of the current state (`rgb_array`); None,
        with a warning, when the env was made without a render_mode."""
        if self.render_mode is None:
            gymnasium.logger.warn("render() called without a render_mode; pass render_mode='rgb_array'")
            return None
        if self._state is None:
            raise RuntimeError("render() before reset(): call reset() first")
        if self._renderer is None:
            width, height = self.render_size
            self._renderer = render.Renderer(self.env, width=width, height=height)
        return self._renderer.frame(self._state, self.render_camera)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
