"""foraging-N: Level-Based Foraging (seed 4.2, after Christianos et al.'s
LBF) with diff-drive robots in physics.

N robots with integer levels (1..max_level, drawn at reset; fixed by
robot type for a heterogeneous team, below) and F food items (mocap props,
no collision) with integer levels in a walled arena.
A robot that chooses LOAD stops its wheels and loads the nearest living
food item whose centre is within `reach` of its own. An item is collected
when the levels of the robots loading it this step sum to at least its
level (the LBF rule); with `respawn` it reappears at once at a random free
spot with a new level, otherwise it is gone and the episode terminates
when no food is left.

Food levels are drawn in 1..cap, cap = `max_food_level` or, by default,
LBF's rule (lbforaging's `reset`: `sum(sorted(levels)[:3])`): the sum of
the three lowest robot levels of the episode, so that the three weakest
robots together can load any item. v0 summed the three highest instead
(`food_cap_three_lowest=False`), so an item could need the three strongest
robots together (levels 1, 1, 1, 3, 3, 3: items up to 9, while the three
weakest sum to 3).

Heterogeneous teams (`config.team`, `foraging-hetero-N`): agent i is a robot
of type `team[i]` from `teams.ROBOT_TYPES`, with that type's wheel speed,
mass and level, the same at every reset, so an agent's id says what it can
do. The LBF cap is then fixed too.

Observation of agent i, `[7 + 4 F + 3 K]` (levels divided by max_level;
`observation_bounds()` gives each entry's range):
  forward speed, yaw rate, cos/sin heading, x, y; own level;
  per food item: its position in i's body frame (2), level, alive flag
  (all zeros for an item that is gone);
  its K nearest team-mates (K = min(N - 1, 4)): position in i's body
  frame (2), level.

Actions: int32 `[N]` in {0 stop, 1 forward, 2 back, 3 turn left,
4 turn right, 5 LOAD}; continuous variant float `[N, 3]` in [-1, 1]: left
and right wheel speeds (fractions of the robot's max speed) and a load
signal, LOAD when it is > 0 (which also stops the wheels).

Reward of agent i (terms times `config.scales`, each logged as
`reward/<term>`, the per-agent mean):
  food      = sum over items f that i loaded and that were collected of
              level_i * level_f / (sum of loading levels on f * norm),
              norm = the sum of the food levels at reset (LBF's
              `_food_spawned`, fixed for the episode: without respawn the
              team's return is 1 when every item is eaten; with respawn
              each collection keeps the same value all episode)
  collision = -(number of robots whose bumper touches i's, contact dist < 0)

Metrics: `food_collected` (items collected this step; the per-episode
count, the seed's metric, is the sum of it over the episode's steps),
`load_attempts` (robots that chose LOAD this step), `collisions`.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from mamujoco_tasks import core, robots, scene, teams

LOAD = len(robots.DRIVE_ACTIONS)  # 5: the action after the drive actions
_SPAWN_CANDIDATES = 32  # random spots tried per (re)spawn; the first free one wins


@dataclasses.dataclass(frozen=True)
class Scales:
    food: float = 1.0
    collision: float = 0.01


@dataclasses.dataclass(frozen=True)
class ForagingConfig(core.BaseConfig):
    episode_length: int = 200
    """Agent steps before truncation (seed 4.2: 200)."""
    num_robots: int = 6
    num_food: int | None = None
    """Food items; defaults to max(3, num_robots // 2 + 1)."""
    max_level: int = 3
    """Robot levels are drawn uniformly in 1..max_level at reset."""
    max_food_level: int | None = None
    """Food levels are drawn in 1..max_food_level; None: the sum of the three
    lowest robot levels of the episode (LBF's rule)."""
    food_cap_three_lowest: bool = True
    """LBF's cap; False (v0): the sum of the three highest robot levels."""
    reach: float = 0.3
    """A robot loads food whose centre is closer than this to its own (m)."""
    respawn: bool = True
    """Collected food reappears at a free spot; False: it is gone, and the
    episode terminates when all food is gone."""
    spawn_clearance: float = 0.35
    """Food (re)spawns at least this far from every robot and other item (m),
    where one of the candidate spots allows it."""
    wall_margin: float = 0.3
    """Food is drawn at least this far inside the walls (m)."""
    sigma: float = 0.1
    """Length scale of the proximity term of the intrinsic reward (m)."""
    scales: Scales = Scales()
    robot: robots.RobotConfig = robots.RobotConfig()
    team: tuple[str, ...] = ()
    """The robot type of each agent id (names in `teams.ROBOT_TYPES`), length
    num_robots, levels fixed by type; (): the base robot, levels drawn at reset."""


def default_config() -> ForagingConfig:
    """The latest version (v1; see CHANGELOG.md)."""
    return ForagingConfig()


def config_small() -> ForagingConfig:
    """A small scene that learns in minutes (`foraging-small-N-v1`): a 2 x 2 m
    arena, every robot and item level 1 (any robot loads any item alone), 3
    items in reach 0.4 m, fast robots (0.8 m/s), 50-step episodes. R-PS's
    learning test and the time-to-competence benchmark run on it."""
    return ForagingConfig(
        scene=dataclasses.replace(scene.SceneConfig(), half_width=1.0),
        max_level=1,
        max_food_level=1,
        num_food=3,
        reach=0.4,
        robot=dataclasses.replace(robots.RobotConfig(), max_wheel_speed=20.0),
        episode_length=50,
    )


def config_v0() -> ForagingConfig:
    """v0, kept constructible so that numbers cited with `-v0` ids stay reproducible."""
    return ForagingConfig(scene=scene.SCENE_V0, food_cap_three_lowest=False)


@struct.dataclass
class ForagingTask:
    robot_level: jax.Array  # [N] int32
    food_pos: jax.Array  # [F, 2] world xy
    food_level: jax.Array  # [F] int32
    food_alive: jax.Array  # [F] bool (always True with respawn)
    food_collected: jax.Array  # [F] bool: collected on the last step (then respawned, with respawn)
    food_norm: jax.Array  # [] float32: reward normaliser, the sum of the food levels at reset


class Foraging(core.MultiAgentEnv):
    config: ForagingConfig
    continuous_action_dim = 3

    def _build_spec(self) -> mujoco.MjSpec:
        cfg = self.config
        if not 2 <= cfg.num_robots <= 15:
            raise ValueError(f"num_robots must be in 2..15, got {cfg.num_robots}")
        if cfg.num_food is not None and cfg.num_food < 1:
            raise ValueError(f"num_food must be >= 1 (or None), got {cfg.num_food}")
        if cfg.max_level < 1:
            raise ValueError(f"max_level must be >= 1, got {cfg.max_level}")
        if cfg.max_food_level is not None and cfg.max_food_level < 1:
            raise ValueError(f"max_food_level must be >= 1 (or None), got {cfg.max_food_level}")
        if cfg.reach <= 0:
            raise ValueError(f"reach must be > 0, got {cfg.reach}")
        if not cfg.sigma > 0:
            raise ValueError(f"sigma must be > 0 (m), got {cfg.sigma}")
        if not cfg.spawn_clearance >= 0:
            raise ValueError(f"spawn_clearance must be >= 0 (m), got {cfg.spawn_clearance}")
        if not 0 <= cfg.wall_margin < cfg.scene.half_width:
            raise ValueError(f"wall_margin must be in [0, scene.half_width), got {cfg.wall_margin}")
        teams.check_team(cfg.team, cfg.num_robots)
        if cfg.team and not set(teams.levels(cfg.team)) <= set(range(1, cfg.max_level + 1)):
            raise ValueError(f"team: robot type levels must lie in 1..max_level ({cfg.max_level}), got {cfg.team}")
        spec = scene.arena(cfg.scene)
        prefixes = scene.add_robots(spec, cfg.num_robots, cfg.scene)
        if cfg.team:
            teams.apply_types(spec, cfg.team, prefixes)
        for k in range(self._num_food):
            scene.attach(spec, "food", f"food{k}/")
        return spec

    @property
    def _num_food(self) -> int:
        cfg = self.config
        return cfg.num_food if cfg.num_food is not None else max(3, cfg.num_robots // 2 + 1)

    def _setup(self) -> None:
        cfg = self.config
        self.team = robots.RobotTeam(self.mj_model, cfg.num_robots, cfg.robot, teams.max_wheel_speeds(cfg.team))
        self.num_agents = cfg.num_robots
        self.num_food = self._num_food
        self.num_neighbours = min(cfg.num_robots - 1, 4)
        self.observation_size = 7 + 4 * self.num_food + 3 * self.num_neighbours
        self.action_size = LOAD + 1
        self.food_mocap = np.array([self.mj_model.body(f"food{k}/food").mocapid[0] for k in range(self.num_food)])

    # -- food placement ----------------------------------------------------
    def _food_cap(self, robot_level: jax.Array) -> jax.Array:
        if self.config.max_food_level is not None:
            return jnp.asarray(self.config.max_food_level, jnp.int32)
        if self.config.food_cap_three_lowest:
            return jnp.sort(robot_level)[:3].sum()
        return jnp.sort(robot_level)[::-1][:3].sum()

    def _max_food_cap(self) -> int:
        """The largest cap any episode can have."""
        cfg = self.config
        if cfg.max_food_level is not None:
            return cfg.max_food_level
        if cfg.team:
            return int(self._food_cap(jnp.asarray(teams.levels(cfg.team))))
        return min(3, self.num_agents) * cfg.max_level

    def _free_spot(self, key, robot_pos, food_pos, occupied):
        """A random spot `spawn_clearance` from every robot and occupied item,
        or the candidate farthest from them where none is."""
        e = self.config.scene.half_width - self.config.wall_margin
        cand = jax.random.uniform(key, (_SPAWN_CANDIDATES, 2), minval=-e, maxval=e)
        d_robot = jnp.linalg.norm(cand[:, None] - robot_pos[None], axis=-1).min(axis=1)
        d_food = jnp.linalg.norm(cand[:, None] - food_pos[None], axis=-1)
        d_food = jnp.where(occupied[None], d_food, jnp.inf).min(axis=1)
        clear = jnp.minimum(jnp.minimum(d_robot, d_food), self.config.spawn_clearance)
        return cand[jnp.argmax(clear)]  # argmax takes the first fully clear candidate

    def _spawn(self, key, robot_pos, robot_level, food_pos, food_level, todo):
        """New positions and levels for the items flagged in `todo` [F],
        placed one after another so they keep clear of each other too."""
        k_pos, k_level = jax.random.split(key)
        new_level = jax.random.randint(k_level, (self.num_food,), 1, self._food_cap(robot_level) + 1)
        idx = jnp.arange(self.num_food)

        def place(carry, x):
            pos, pending = carry
            k, key = x
            spot = self._free_spot(key, robot_pos, pos, ~pending & (idx != k))
            pos = pos.at[k].set(jnp.where(todo[k], spot, pos[k]))
            return (pos, pending.at[k].set(False)), None

        keys = jax.random.split(k_pos, self.num_food)
        (food_pos, _), _ = jax.lax.scan(place, (food_pos, todo), (idx, keys))
        return food_pos, jnp.where(todo, new_level, food_level).astype(jnp.int32)

    # -- hooks -------------------------------------------------------------
    def _reset_task(self, key):
        k_robot, k_level, k_food = jax.random.split(key, 3)
        qpos = self.team.place(jnp.asarray(self.mj_model.qpos0), k_robot, self.config.scene.half_width)
        robot_pos = qpos[self.team.qpos_adr[:, None] + np.arange(2)]
        if self.config.team:
            robot_level = jnp.asarray(teams.levels(self.config.team))
        else:
            robot_level = jax.random.randint(k_level, (self.num_agents,), 1, self.config.max_level + 1)
        f = self.num_food
        all_food = jnp.ones(f, bool)
        food_pos, food_level = self._spawn(
            k_food, robot_pos, robot_level, jnp.zeros((f, 2)), jnp.zeros(f, jnp.int32), all_food
        )
        task = ForagingTask(
            robot_level=robot_level.astype(jnp.int32),
            food_pos=food_pos,
            food_level=food_level,
            food_alive=all_food,
            food_collected=jnp.zeros(f, bool),
            food_norm=food_level.sum().astype(jnp.float32),
        )
        return qpos, task

    @staticmethod
    def _loading(actions):
        """[N] bool: the robots that chose LOAD."""
        if jnp.issubdtype(actions.dtype, jnp.floating):
            return actions[:, 2] > 0
        return actions == LOAD

    def _ctrl(self, state, actions):
        ctrl, loading = jnp.zeros(self.mj_model.nu), self._loading(actions)  # LOAD stops the wheels
        if jnp.issubdtype(actions.dtype, jnp.floating):
            return self.team.wheel_ctrl(ctrl, jnp.where(loading[:, None], 0.0, actions[:, :2])), state.task
        return self.team.drive_ctrl(ctrl, jnp.where(loading, 0, actions)), state.task

    def _load(self, ph, task, loading):
        """The LBF rule for the robots `loading` [N]. Returns (collected [F], food term [N])."""
        d = jnp.linalg.norm(self.team.pos(ph)[:, None] - task.food_pos[None], axis=-1)  # [N, F]
        reachable = loading[:, None] & task.food_alive[None] & (d < self.config.reach)
        target = jnp.argmin(jnp.where(reachable, d, jnp.inf), axis=1)
        assign = jax.nn.one_hot(target, self.num_food, dtype=bool) & reachable.any(axis=1, keepdims=True)
        level = task.robot_level.astype(jnp.float32)
        load_sum = (assign * level[:, None]).sum(axis=0)  # [F]
        collected = task.food_alive & (load_sum > 0) & (load_sum >= task.food_level)
        share = jnp.where(collected, task.food_level / jnp.maximum(load_sum, 1.0), 0.0)  # per unit of level
        food = level * (assign * share[None]).sum(axis=1) / task.food_norm
        return collected, food

    def _task_step(self, state, ph, task, actions, key):
        cfg = self.config
        loading = self._loading(actions)
        collected, food = self._load(ph, task, loading)
        if cfg.respawn:
            food_pos, food_level = self._spawn(
                key, self.team.pos(ph), task.robot_level, task.food_pos, task.food_level, collected
            )
            task = task.replace(food_pos=food_pos, food_level=food_level, food_collected=collected)
        else:
            task = task.replace(food_alive=task.food_alive & ~collected, food_collected=collected)
        touching = (self.team.pair_dist(ph, cfg.scene.sense_range) < 0).sum(axis=1)
        terms = {"food": food, "collision": -touching.astype(jnp.float32)}
        reward = cfg.scales.food * terms["food"] + cfg.scales.collision * terms["collision"]
        metrics = {f"reward/{k}": v.mean() for k, v in terms.items()}
        metrics["food_collected"] = collected.sum().astype(jnp.float32)
        metrics["load_attempts"] = loading.sum().astype(jnp.float32)
        metrics["collisions"] = touching.sum().astype(jnp.float32) / 2
        terminated = jnp.logical_and(not cfg.respawn, ~task.food_alive.any())
        return task, reward, metrics, terminated

    def _reset_metrics(self):
        z = jnp.zeros(())
        return {k: z for k in ("reward/food", "reward/collision", "food_collected", "load_attempts", "collisions")}

    def _obs(self, ph, task):
        n, scale = self.num_agents, 1.0 / self.config.max_level
        alive = task.food_alive.astype(jnp.float32)
        food_rel = self.team.egocentric(ph, task.food_pos) * alive[None, :, None]  # [N, F, 2]
        food_info = jnp.broadcast_to(jnp.stack([task.food_level * scale * alive, alive], -1), (n, self.num_food, 2))
        level = task.robot_level * scale
        k = self.num_neighbours
        pos = self.team.pos(ph)
        d = jnp.linalg.norm(pos[:, None] - pos[None], axis=-1) + jnp.eye(n) * 1e6
        near = jnp.argsort(d, axis=1)[:, :k]  # [N, K]
        mate_rel = jnp.take_along_axis(self.team.egocentric(ph, pos), near[..., None], axis=1)  # [N, K, 2]
        return jnp.concatenate(
            [
                self.team.proprio(ph),
                level[:, None],
                jnp.concatenate([food_rel, food_info], -1).reshape(n, -1),
                jnp.concatenate([mate_rel, level[near][..., None]], -1).reshape(n, -1),
            ],
            axis=-1,
        )

    def observation_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Speeds unbounded (a pushed robot can outrun its wheels); cos/sin in
        [-1, 1]; x, y inside the arena; body-frame offsets within its diagonal;
        robot levels and flags in [0, 1]; food levels in [0, largest cap / max_level]."""
        w = self.config.scene.half_width
        diag = 2 * np.sqrt(2) * w
        food_level = self._max_food_cap() / self.config.max_level
        own = ([-np.inf, np.inf], [-np.inf, np.inf], [-1, 1], [-1, 1], [-w, w], [-w, w], [0, 1])
        food = ([-diag, diag], [-diag, diag], [0, food_level], [0, 1])
        mate = ([-diag, diag], [-diag, diag], [0, 1])
        lo_hi = np.array([*own, *food * self.num_food, *mate * self.num_neighbours], np.float32)
        return lo_hi[:, 0].copy(), lo_hi[:, 1].copy()

    def global_state(self, state):
        """Every robot's proprio and level, every item's position, level and alive flag."""
        t, scale = state.task, 1.0 / self.config.max_level
        return jnp.concatenate(
            [
                self.team.proprio(state.physics).reshape(-1),
                t.robot_level * scale,
                t.food_pos.reshape(-1),
                t.food_level * scale,
                t.food_alive.astype(jnp.float32),
            ]
        )

    # -- sub-tasks (for hierarchical learners) -----------------------------
    @property
    def num_subtasks(self) -> int:
        """A sub-task is a food item to load."""
        return self.num_food

    def subtask_goals(self, state) -> jax.Array:
        """[S, 2] world position of each sub-task's goal (the food items)."""
        return state.task.food_pos

    def subtask_obs(self, state, subtask: jax.Array) -> jax.Array:
        """[A, 2]: each agent's assigned food item in its body frame."""
        rel = self.team.egocentric(state.physics, self.subtask_goals(state))  # [A, S, 2]
        return rel[jnp.arange(self.num_agents), subtask]

    def intrinsic_reward(self, prev: core.State, state: core.State, subtask: jax.Array) -> jax.Array:
        """[A] low-level reward r1 + r2 (seed eqs. 1-2): progress this step
        toward the assigned item (k = 10 per metre) and the proximity term.
        Progress is measured to where the item was at `prev`, so an item that
        respawns elsewhere does not make the reward jump."""
        goal = prev.task.food_pos[subtask]
        before = jnp.linalg.norm(self.team.pos(prev.physics) - goal, axis=-1)
        after = jnp.linalg.norm(self.team.pos(state.physics) - goal, axis=-1)
        r1 = -10.0 * (after - before)
        dist = self.team.pair_dist(state.physics, self.config.scene.sense_range)
        r2 = -jnp.exp(-jnp.maximum(dist.min(axis=1), 0.0) / self.config.sigma)
        return r1 + r2

    def subtask_done(self, state, subtask: jax.Array) -> jax.Array:
        """[A] bool: the agent's assigned item was collected on the last step
        (by anyone) or is gone."""
        t = state.task
        return t.food_collected[subtask] | ~t.food_alive[subtask]
