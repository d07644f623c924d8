"""navigation-N: cooperative navigation (MPE simple_spread) in physics.

N diff-drive robots and N landmarks in a walled arena; robots must spread
out to occupy every landmark without bumping into each other. A landmark is
occupied with a robot centre within `occupied_radius` of it.

Landmarks are drawn uniformly in [-landmark_extent, landmark_extent]^2; in
v1 each at least `landmark_spacing` (0.3 m) from the others, more than two
bumper radii (0.24 m), so robots can sit on every landmark at once without
touching and no robot occupies two, and at least a bumper radius inside the
walls (the extent is checked against the arena).

Observation of agent i, `[6 + 2 L + 2 K]`: forward speed, yaw rate,
cos/sin heading, x, y; each landmark's position in i's body frame; its K
nearest team-mates' positions in its body frame (K = min(N - 1, 4)).
`observation_bounds()` gives each entry's range.

Actions: int32 `[N]` in {0 stop, 1 forward, 2 back, 3 turn left,
4 turn right}; continuous variant float `[N, 2]` wheel speeds in [-1, 1].

Reward of agent i: named terms times `config.scales`, each logged as
`reward/<term>` (the per-agent mean). `config.reward` picks the terms.

"spread" (`navigation-N`, MPE simple_spread's reward plus seed eq. 2):
  coverage  = -sum_l min_j ||p_j - p_l||  (shared)
  collision = -(number of robots whose bumper touches i's, contact dist < 0)
  proximity = -exp(-d_min_i / sigma), d_min_i the smallest bumper contact
              distance MuJoCo reports for i (sense range when none)

"paper" (`navigation-paper-N`, the seed's section 4.1.2):
  nearest    = -min_l ||p_i - p_l||  (i's distance to its nearest landmark)
  collision  = as above (-1 per robot touching i)
  completion = 1 for every agent on the step at which every landmark is
               occupied; that step terminates the episode (`terminated`,
               not `truncated`), so the bonus is paid once per episode.
  Scales 1, 1, 30. The seed does not give the bonus; 30 puts returns on
  the scale of its Fig. 7 (40 to 80 for trained learners, summed over the
  agents): a scripted assign-and-drive team on navigation-paper-6
  (tests/test_navigation.py) completes 7 of 8 episodes, after 29 to 98
  steps, and returns +32 on average, summed over its agents; its distance
  and collision terms alone sum to -126.

Heterogeneous teams (`config.team`, `navigation-hetero-N`): agent i is a
robot of type `team[i]` from `teams.ROBOT_TYPES` (its wheel speed and mass).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from mamujoco_tasks import core, robots, scene, teams

REWARD_SCHEMES = ("spread", "paper")
_LANDMARK_CANDIDATES = 64  # random spots tried per landmark; the first clear one wins


@dataclasses.dataclass(frozen=True)
class Scales:
    coverage: float = 1.0
    collision: float = 1.0
    proximity: float = 0.1
    # The "paper" scheme's terms (with `collision`).
    nearest: float = 1.0
    completion: float = 30.0
    """The bonus each agent gets when the task is completed."""


@dataclasses.dataclass(frozen=True)
class NavigationConfig(core.BaseConfig):
    num_robots: int = 3
    num_landmarks: int | None = None
    """Defaults to num_robots."""
    landmark_extent: float = 1.5
    """Landmarks are drawn uniformly in [-extent, extent]^2."""
    landmark_spacing: float = 0.3
    """Landmarks are at least this far apart (m); 0 (v0): independent draws,
    two may fall closer than two robots can sit."""
    occupied_radius: float = 0.1
    """A landmark counts as occupied with a robot centre this close (m)."""
    sigma: float = 0.1
    """Length scale of the proximity term (m)."""
    reward: str = "spread"
    """The reward scheme, one of `REWARD_SCHEMES` (see the module docstring)."""
    scales: Scales = Scales()
    robot: robots.RobotConfig = robots.RobotConfig()
    team: tuple[str, ...] = ()
    """The robot type of each agent id (names in `teams.ROBOT_TYPES`), length
    num_robots; (): every robot the base diff-drive robot."""


def default_config() -> NavigationConfig:
    """The latest version (v1; see CHANGELOG.md)."""
    return NavigationConfig()


def config_v0() -> NavigationConfig:
    """v0, kept constructible so that numbers cited with `-v0` ids stay reproducible."""
    return NavigationConfig(scene=scene.SCENE_V0, landmark_spacing=0.0)


def config_paper() -> NavigationConfig:
    """The latest version with the seed's own reward (section 4.1.2)."""
    return dataclasses.replace(default_config(), reward="paper")


@struct.dataclass
class NavigationTask:
    landmarks: jax.Array  # [L, 2]


class Navigation(core.MultiAgentEnv):
    config: NavigationConfig
    continuous_action_dim = 2

    def _build_spec(self) -> mujoco.MjSpec:
        cfg = self.config
        if not 2 <= cfg.num_robots <= 15:
            raise ValueError(f"num_robots must be in 2..15, got {cfg.num_robots}")
        if cfg.reward not in REWARD_SCHEMES:
            raise ValueError(f"reward must be one of {REWARD_SCHEMES}, got {cfg.reward!r}")
        for field in ("landmark_extent", "occupied_radius", "sigma"):
            if not getattr(cfg, field) > 0:
                raise ValueError(f"{field} must be > 0 (m), got {getattr(cfg, field)}")
        teams.check_team(cfg.team, cfg.num_robots)
        e, s, n_land = cfg.landmark_extent, cfg.landmark_spacing, self._num_landmarks
        # The discs kept clear around placed landmarks then cover at most half
        # the square: the chance that none of 64 candidates is clear is < 2^-64.
        if s < 0 or (n_land - 1) * np.pi * s**2 > 0.5 * (2 * e) ** 2:
            raise ValueError(
                f"landmark_spacing must be >= 0 and leave room for {n_land} landmarks in "
                f"[-{e}, {e}]^2 ((L - 1) pi spacing^2 <= 2 extent^2), got {s}"
            )
        spec = scene.arena(cfg.scene)
        prefixes = scene.add_robots(spec, cfg.num_robots, cfg.scene)
        if cfg.team:
            teams.apply_types(spec, cfg.team, prefixes)
        for i in range(n_land):
            scene.attach(spec, "landmark", f"landmark{i}/")
        return spec

    @property
    def _num_landmarks(self) -> int:
        return self.config.num_landmarks or self.config.num_robots

    def _setup(self) -> None:
        cfg = self.config
        self.team = robots.RobotTeam(self.mj_model, cfg.num_robots, cfg.robot, teams.max_wheel_speeds(cfg.team))
        if cfg.landmark_extent + self.team.bumper_radius > cfg.scene.half_width:
            raise ValueError(
                f"landmark_extent ({cfg.landmark_extent}) must keep a robot on a landmark inside the walls: "
                f"at most scene.half_width - bumper radius = {cfg.scene.half_width - self.team.bumper_radius}"
            )
        self.num_agents = cfg.num_robots
        self.num_landmarks = self._num_landmarks
        self.num_neighbours = min(cfg.num_robots - 1, 4)
        self.observation_size = 6 + 2 * self.num_landmarks + 2 * self.num_neighbours
        self.action_size = len(robots.DRIVE_ACTIONS)
        self.landmark_mocap = np.array(
            [self.mj_model.body(f"landmark{i}/landmark").mocapid[0] for i in range(self.num_landmarks)]
        )

    def _reset_task(self, key):
        k_robot, k_land = jax.random.split(key)
        qpos = self.team.place(jnp.asarray(self.mj_model.qpos0), k_robot, self.config.scene.half_width)
        return qpos, NavigationTask(landmarks=self._draw_landmarks(k_land))

    def _draw_landmarks(self, key):
        e, s, n = self.config.landmark_extent, self.config.landmark_spacing, self.num_landmarks
        if s == 0:
            return jax.random.uniform(key, (n, 2), minval=-e, maxval=e)
        cand = jax.random.uniform(key, (n, _LANDMARK_CANDIDATES, 2), minval=-e, maxval=e)

        def place(pos, x):
            k, c = x
            d = jnp.linalg.norm(c[:, None] - pos[None], axis=-1)  # [C, L]
            d = jnp.where(jnp.arange(n)[None] < k, d, jnp.inf).min(axis=1)
            return pos.at[k].set(c[jnp.argmax(jnp.minimum(d, s))]), None  # the first clear candidate

        landmarks, _ = jax.lax.scan(place, jnp.zeros((n, 2)), (jnp.arange(n), cand))
        return landmarks

    def _ctrl(self, state, actions):
        ctrl = jnp.zeros(self.mj_model.nu)
        if jnp.issubdtype(actions.dtype, jnp.floating):
            return self.team.wheel_ctrl(ctrl, actions), state.task
        return self.team.drive_ctrl(ctrl, actions), state.task

    def _terms(self, ph, task):
        pos = self.team.pos(ph)
        d = jnp.linalg.norm(pos[:, None, :] - task.landmarks[None, :, :], axis=-1)  # [N, L]
        dist = self.team.pair_dist(ph, self.config.scene.sense_range)
        touching = (dist < 0).sum(axis=1)
        occupied = d.min(axis=0) < self.config.occupied_radius  # [L]
        collision = -touching.astype(jnp.float32)
        if self.config.reward == "paper":
            terms = {
                "nearest": -d.min(axis=1),
                "collision": collision,
                "completion": jnp.full(self.num_agents, occupied.all().astype(jnp.float32)),
            }
        else:
            terms = {
                "coverage": jnp.full(self.num_agents, -d.min(axis=0).sum()),
                "collision": collision,
                "proximity": -jnp.exp(-jnp.maximum(dist.min(axis=1), 0.0) / self.config.sigma),
            }
        return terms, occupied, touching

    def _task_step(self, state, ph, task, actions, key):
        terms, occupied, touching = self._terms(ph, task)
        scales = dataclasses.asdict(self.config.scales)
        reward = sum(scales[k] * v for k, v in terms.items())
        metrics = {f"reward/{k}": v.mean() for k, v in terms.items()}
        metrics["landmarks_occupied"] = occupied.sum().astype(jnp.float32)
        metrics["collisions"] = touching.sum().astype(jnp.float32) / 2
        terminated = occupied.all() if self.config.reward == "paper" else jnp.array(False)
        return task, reward, metrics, terminated

    def _reset_metrics(self):
        terms = (
            ("nearest", "collision", "completion")
            if self.config.reward == "paper"
            else ("coverage", "collision", "proximity")
        )
        z = jnp.zeros(())
        return {**{f"reward/{k}": z for k in terms}, "landmarks_occupied": z, "collisions": z}

    def _obs(self, ph, task):
        return jnp.concatenate(
            [
                self.team.proprio(ph),
                self.team.egocentric(ph, task.landmarks).reshape(self.num_agents, -1),
                self.team.nearest_others(ph, self.num_neighbours).reshape(self.num_agents, -1),
            ],
            axis=-1,
        )

    def observation_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Speeds unbounded (a pushed robot can outrun its wheels); cos/sin in
        [-1, 1]; x, y inside the arena; body-frame offsets within its diagonal."""
        w = self.config.scene.half_width
        diag = 2 * np.sqrt(2) * w
        rel = 2 * (self.num_landmarks + self.num_neighbours)
        high = np.array([np.inf, np.inf, 1, 1, w, w] + [diag] * rel, np.float32)
        return -high, high

    def global_state(self, state):
        ph = state.physics
        return jnp.concatenate([self.team.proprio(ph).reshape(-1), state.task.landmarks.reshape(-1)])

    # -- sub-tasks (for hierarchical learners) -----------------------------
    @property
    def num_subtasks(self) -> int:
        """A sub-task is a landmark to occupy."""
        return self.num_landmarks

    def subtask_goals(self, state) -> jax.Array:
        """[S, 2] world position of each sub-task's goal."""
        return state.task.landmarks

    def subtask_obs(self, state, subtask: jax.Array) -> jax.Array:
        """[A, 2]: each agent's assigned goal in its body frame."""
        rel = self.team.egocentric(state.physics, self.subtask_goals(state))  # [A, S, 2]
        return rel[jnp.arange(self.num_agents), subtask]

    def _goal_dist(self, state, subtask):
        goals = self.subtask_goals(state)[subtask]
        return jnp.linalg.norm(self.team.pos(state.physics) - goals, axis=-1)

    def intrinsic_reward(self, prev: core.State, state: core.State, subtask: jax.Array) -> jax.Array:
        """[A] low-level reward r1 + r2 (seed eqs. 1-2): progress toward the
        assigned goal this step (k = 10 per metre) and the proximity term."""
        r1 = -10.0 * (self._goal_dist(state, subtask) - self._goal_dist(prev, subtask))
        dist = self.team.pair_dist(state.physics, self.config.scene.sense_range)
        r2 = -jnp.exp(-jnp.maximum(dist.min(axis=1), 0.0) / self.config.sigma)
        return r1 + r2

    def subtask_done(self, state, subtask: jax.Array) -> jax.Array:
        """[A] bool: the agent occupies its assigned landmark."""
        return self._goal_dist(state, subtask) < self.config.occupied_radius
