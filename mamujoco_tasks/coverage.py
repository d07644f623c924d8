"""coverage-NxM: multi-sensor multi-target coverage (after HiT-MAC) in physics.

N pan-tilt sensors stand at fixed positions on a ring around the arena centre
(sensor i at angle pi/4 + 2 pi i / N, its base facing the centre); M targets
wander by HiT-MAC's goal-navigation model: each heads straight for a random
goal at a random speed and draws a new goal (and speed) on arrival or after
being blocked by an obstacle or a sensor base for `stuck_steps` steps.
Targets are props moved kinematically by the task (`CoverageTask.targets`; a
renderer copies them into the mocap bodies `target_mocap`); sensors move
physically, their pan joint following a position actuator.

A sensor perceives (covers) a target when it is within `sensor_range`,
inside the horizontal field of view (+-fov_deg/2 about the sensor's pan
direction, read from the pan joint's qpos) and not occluded: the segment from
the sensor head to the target crosses no obstacle (the boxes of geom group 2,
static, tested in closed form by `rays.first_hit`: the same distances as
`mjx.ray`, checked against MuJoCo's `mj_ray` in the tests). The same JAX code
serves both physics backends.

Observation of sensor i, `[2 + 4 M]`: cos/sin of its pan joint angle (0 =
facing the arena centre); then for each target j, in slot j: cos/sin of j's
bearing relative to i's pan direction, j's distance from i (m), and 1.0 if i
perceives j else 0.0. v1 (`mask_unseen`): a target that i does not perceive
has all four entries 0, so nothing of where it is reaches i (a zero cos/sin
pair is no direction, so the flag is redundant but explicit). v0 gave every
target's true bearing and distance, perceived or not.
`observation_bounds()` gives each entry's range.

Actions: int32 `[N]` in {0 stay, 1 pan +pan_step_deg, 2 pan -pan_step_deg}
(counter-clockwise positive); v1 (`continuous_actions`) also float32 `[N, 1]`
pan rates in [-1, 1], the pan target's change this step as a fraction of
pan_step_deg (the discrete actions are the rates 0, +1, -1). The pan
actuator's target is kept in `CoverageTask.pan_ctrl`; the joint settles on it
within one agent step.

Reward of sensor i (terms times `config.scales`, each logged):
  coverage = |targets covered by any sensor| / M  (shared), -0.1 if none
  energy   = -0.1 |rate_i|: -0.1 per rotating sensor for discrete actions,
             proportional to the pan speed for continuous ones (a full-rate
             step costs what a discrete pan does)

Global state `[2 N + 2 M]` (centralised critics): cos/sin of every sensor's
world pan direction, then every target's true position.

Sub-tasks (hierarchical learners): a sub-task is a target to track;
`subtask_obs` is the agent's own (masked) observation block of it, while the
intrinsic reward may use the true bearing.

From HiT-MAC (Xu et al. 2020, github.com/XuJing1022/HiT-MAC), read in
`ENV/DigitalPose2D/pose_env_base.py` (coordinator), `ENV/DigitalPose2DBase/
pose_env_base.py` (executor) and `PoseEnvLarge_multi.json`:
- perception: a camera sees a target when the target's horizontal angle to
  the camera's heading is inside +-45 degrees and its distance is at most
  `visual_distance` (`angle_reward`); we add occlusion by obstacles, which
  HiT-MAC's 2-D scene does not have.
- one feature row per (camera, target) pair, holding the relative angle and
  distance (`preprocess_pose`: [i/n, j/m, angle/180, d/2000]); we write the
  angle as cos/sin (no wrap at +-180) and keep metres, with the target's
  identity given by its slot.
- rows of targets a camera is not to use are zeros (the executor's
  `preprocess_pose` drops targets outside its goal set and pads with
  zeros); we zero unperceived targets in place and keep the flag.
  HiT-MAC's coordinator itself observes every target's true angle and
  distance; v1 departs from that on purpose (a sensor observes only what it
  perceives), and keeps the true positions for the critic's global state.
- the team reward: the covered fraction, -0.1 when none is covered
  (`multi_reward`); pan steps of 5 degrees (`rotation_scale`, actions
  [0], [1], [-1]); a cost per rotating camera (-0.01 in the executor's
  `step`; 0.1 here, as the seed paper). HiT-MAC has no continuous pan.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from mamujoco_tasks import core, rays, scene

# Pan change per discrete action, in units of `pan_step_deg`.
PAN_ACTIONS = np.array([0.0, 1.0, -1.0], dtype=np.float32)
OBSTACLE_GROUP = 2  # geom group of occluding obstacles (assets/mjcf/obstacle.xml)
NONE_COVERED = -0.1  # coverage term when no target is covered (seed 4.1.2)
ROTATION_COST = 0.1  # energy term per rotating sensor (seed 4.1.2; HiT-MAC: 0.01)


@dataclasses.dataclass(frozen=True)
class Scales:
    coverage: float = 1.0
    energy: float = 1.0


@dataclasses.dataclass(frozen=True)
class CoverageConfig(core.BaseConfig):
    num_sensors: int = 4
    num_targets: int = 5
    sensor_ring: float = 1.2
    """Radius of the circle the sensors stand on (m)."""
    sensor_range: float = 2.0
    """A target farther than this from a sensor is not covered by it (m)."""
    fov_deg: float = 90.0
    """Full horizontal field of view (degrees), centred on the pan direction."""
    pan_step_deg: float = 5.0
    """Pan target change of one pan action (degrees)."""
    obstacles: tuple[tuple[float, float], ...] = ((0.0, 0.0),)
    """Centres (x, y) of the static occluding obstacles (m)."""
    target_extent: float = 1.6
    """Targets and their goals stay in [-extent, extent]^2 (m)."""
    target_speed: tuple[float, float] = (0.1, 0.5)
    """Range of the speed drawn with each new goal (m/s)."""
    stuck_steps: int = 3
    """A target blocked this many steps in a row draws a new goal."""
    track_progress_scale: float = 5.0
    """Intrinsic reward per radian the pan closes on its assigned target."""
    track_cover_bonus: float = 1.0
    """Intrinsic reward while the assigned target is covered by the sensor."""
    mask_unseen: bool = True
    """A sensor observes only the targets it perceives: every entry of another
    target's observation block is 0 (v0: False, every target's true bearing
    and distance)."""
    continuous_actions: bool = True
    """Also take float `[N, 1]` pan rates in [-1, 1] (v0: False, discrete only)."""
    scales: Scales = Scales()


def default_config() -> CoverageConfig:
    """The latest version (v1; see CHANGELOG.md)."""
    return CoverageConfig()


def config_v0() -> CoverageConfig:
    """v0, kept constructible so that numbers cited with `-v0` ids stay reproducible."""
    return CoverageConfig(scene=scene.SCENE_V0, mask_unseen=False, continuous_actions=False)


@struct.dataclass
class CoverageTask:
    targets: jax.Array  # [M, 2] target positions
    goals: jax.Array  # [M, 2] where each target is heading
    speeds: jax.Array  # [M] m/s towards the goal
    stuck: jax.Array  # [M] int32 consecutive blocked steps
    pan_ctrl: jax.Array  # [N] pan actuator targets (rad, joint frame)


def _check_config(cfg: CoverageConfig) -> None:
    w = cfg.scene.half_width
    checks = [
        (cfg.num_sensors >= 1, "num_sensors must be >= 1", cfg.num_sensors),
        (cfg.num_targets >= 1, "num_targets must be >= 1", cfg.num_targets),
        (0 < cfg.sensor_ring < w, f"sensor_ring must be in (0, half_width={w})", cfg.sensor_ring),
        (cfg.sensor_range > 0, "sensor_range must be > 0", cfg.sensor_range),
        (0 < cfg.fov_deg <= 360, "fov_deg must be in (0, 360]", cfg.fov_deg),
        (cfg.pan_step_deg > 0, "pan_step_deg must be > 0", cfg.pan_step_deg),
        (0 < cfg.target_extent < w, f"target_extent must be in (0, half_width={w})", cfg.target_extent),
        (
            len(cfg.target_speed) == 2 and 0 <= cfg.target_speed[0] <= cfg.target_speed[1],
            "target_speed must be (low, high) with 0 <= low <= high",
            cfg.target_speed,
        ),
        (cfg.stuck_steps >= 1, "stuck_steps must be >= 1", cfg.stuck_steps),
        (
            all(len(o) == 2 and max(abs(o[0]), abs(o[1])) < w for o in cfg.obstacles),
            f"obstacles must be (x, y) centres inside the arena (|x|, |y| < {w})",
            cfg.obstacles,
        ),
    ]
    for ok, msg, got in checks:
        if not ok:
            raise ValueError(f"{msg}, got {got!r}")


def sensor_layout(cfg: CoverageConfig) -> tuple[np.ndarray, np.ndarray]:
    """([N, 2] positions, [N] base yaw): a ring around the centre, facing in."""
    ang = np.pi / 4 + 2 * np.pi * np.arange(cfg.num_sensors) / cfg.num_sensors
    pos = cfg.sensor_ring * np.stack([np.cos(ang), np.sin(ang)], -1)
    return pos, ang + np.pi


def _norm(v: jax.Array) -> jax.Array:
    """[...] length of planar vectors `v` [..., 2], as `jnp.linalg.norm(v, axis=-1)`
    (the same bits on the target-motion rollouts compared), written out:
    XLA on the CPU did not fuse that two-element reduction, and checking the
    eight goal candidates per target with it was 0.3 of the 0.8 ms of task
    logic per batch-64 step (coverage-5x5)."""
    return jnp.sqrt(v[..., 0] * v[..., 0] + v[..., 1] * v[..., 1])


def _wrap(a: jax.Array) -> jax.Array:
    return jnp.arctan2(jnp.sin(a), jnp.cos(a))


class Coverage(core.MultiAgentEnv):
    config: CoverageConfig

    def _build_spec(self) -> mujoco.MjSpec:
        cfg = self.config
        _check_config(cfg)
        spec = scene.arena(cfg.scene)
        pos, yaw = sensor_layout(cfg)
        for i in range(cfg.num_sensors):
            prefix = f"sensor{i}/"
            scene.attach(
                spec, "pantilt", prefix, pos=(*pos[i], 0.0), color=scene.agent_color(i), geoms_to_color=("head",)
            )
            spec.body(f"{prefix}sensor").quat = [np.cos(yaw[i] / 2), 0.0, 0.0, np.sin(yaw[i] / 2)]
        for j in range(cfg.num_targets):
            scene.attach(spec, "target", f"target{j}/")
        for k, (x, y) in enumerate(cfg.obstacles):
            scene.attach(spec, "obstacle", f"obstacle{k}/", pos=(x, y, 0.0))
        return spec

    def _setup(self) -> None:
        cfg, m = self.config, self.mj_model
        n, self.num_targets = cfg.num_sensors, cfg.num_targets
        self.num_agents = n
        self.observation_size = 2 + 4 * self.num_targets
        self.action_size = len(PAN_ACTIONS)
        self.continuous_action_dim = 1 if cfg.continuous_actions else 0
        self.pan_qadr = np.array([m.joint(f"sensor{i}/pan").qposadr[0] for i in range(n)])
        self.pan_act = np.array([m.actuator(f"sensor{i}/pan").id for i in range(n)])
        self.target_mocap = np.array([m.body(f"target{j}/target").mocapid[0] for j in range(self.num_targets)])
        self.sensor_pos, self.base_yaw = sensor_layout(cfg)
        self.obstacle_pos = np.array(cfg.obstacles, dtype=np.float32).reshape(-1, 2)
        self.obstacle_half = float(m.geom("obstacle0/obstacle").size[0]) if len(cfg.obstacles) else 0.0
        self.sensor_radius = float(m.geom("sensor0/base").size[0])
        self.target_radius = float(m.geom("target0/target").size[0])
        self.occluders = rays.static_boxes(m, OBSTACLE_GROUP)
        d = mujoco.MjData(m)
        mujoco.mj_kinematics(m, d)
        self.eye = np.array([d.xpos[m.body(f"sensor{i}/tilt").id] for i in range(n)], dtype=np.float32)  # [N, 3]
        self.target_height = float(m.body("target0/target").pos[2])

    # -- targets -----------------------------------------------------------
    def _free(self, p: jax.Array) -> jax.Array:
        """[...] bool: a target centred at `p` [..., 2] overlaps no obstacle or sensor base."""
        clear_obs = self.obstacle_half + self.target_radius
        gap = jnp.abs(p[..., None, :] - self.obstacle_pos)
        in_box = ((gap[..., 0] < clear_obs) & (gap[..., 1] < clear_obs)).any(axis=-1)
        d_sensor = _norm(p[..., None, :] - self.sensor_pos.astype(np.float32))
        on_sensor = (d_sensor < self.sensor_radius + self.target_radius).any(axis=-1)
        return ~in_box & ~on_sensor

    def _sample_free(self, key: jax.Array, shape: tuple[int, ...], tries: int = 8) -> jax.Array:
        """[*shape, 2] uniform points in the target area, each the first free one of `tries` draws."""
        e = self.config.target_extent
        cand = jax.random.uniform(key, (tries, *shape, 2), minval=-e, maxval=e)
        first = jnp.argmax(self._free(cand), axis=0)  # all-blocked (vanishingly rare) falls back to draw 0
        return jnp.take_along_axis(cand, first[None, ..., None], axis=0)[0]

    def _draw_speeds(self, key: jax.Array, shape: tuple[int, ...]) -> jax.Array:
        lo, hi = self.config.target_speed
        return jax.random.uniform(key, shape, minval=lo, maxval=hi)

    def _move_targets(self, task: CoverageTask, key: jax.Array) -> CoverageTask:
        """One step of the goal-navigation model (after HiT-MAC)."""
        step = task.speeds * self.config.ctrl_dt
        delta = task.goals - task.targets
        dist = _norm(delta)
        arrive = dist <= step
        ahead = task.targets + delta / jnp.maximum(dist, 1e-6)[:, None] * step[:, None]
        new = jnp.where(arrive[:, None], task.goals, ahead)
        blocked = ~self._free(new)
        new = jnp.where(blocked[:, None], task.targets, new)
        stuck = jnp.where(blocked, task.stuck + 1, 0)
        redraw = (arrive & ~blocked) | (stuck >= self.config.stuck_steps)
        k_goal, k_speed = jax.random.split(key)
        m = self.num_targets
        return task.replace(
            targets=new,
            goals=jnp.where(redraw[:, None], self._sample_free(k_goal, (m,)), task.goals),
            speeds=jnp.where(redraw, self._draw_speeds(k_speed, (m,)), task.speeds),
            stuck=jnp.where(redraw, 0, stuck).astype(jnp.int32),
        )

    # -- sensing -----------------------------------------------------------
    def pan_direction(self, ph) -> jax.Array:
        """[N] world yaw of each sensor's pan direction (base yaw + pan joint angle)."""
        return self.base_yaw.astype(np.float32) + ph.qpos[self.pan_qadr]

    def _occluded(self, targets: jax.Array) -> jax.Array:
        """[N, P] bool: an obstacle lies between sensor i's head and target `targets[j]` [P, 2]."""
        ends = jnp.concatenate([targets, jnp.full((targets.shape[0], 1), self.target_height)], -1)
        vec = ends[None, :, :] - self.eye[:, None, :]  # [N, M, 3]
        length = jnp.linalg.norm(vec, axis=-1)
        unit = vec / jnp.maximum(length, 1e-6)[..., None]
        cast = functools.partial(rays.first_hit, self.occluders)
        hit = jax.vmap(jax.vmap(cast, in_axes=(None, 0)))(jnp.asarray(self.eye), unit)
        return hit < length

    def _offsets(self, task: CoverageTask) -> jax.Array:
        """[N, M, 2]: target j's position relative to sensor i."""
        return task.targets[None, :, :] - self.sensor_pos.astype(np.float32)[:, None, :]

    def view(self, ph, task: CoverageTask) -> tuple[jax.Array, jax.Array, jax.Array]:
        """([N, M] bearing of target j relative to sensor i's pan direction,
        [N, M] distance, [N, M] bool: i covers j)."""
        rel = self._offsets(task)
        dist = jnp.linalg.norm(rel, axis=-1)
        bearing = _wrap(jnp.arctan2(rel[..., 1], rel[..., 0]) - self.pan_direction(ph)[:, None])
        half_fov = np.radians(self.config.fov_deg) / 2
        in_view = (dist <= self.config.sensor_range) & (jnp.abs(bearing) <= half_fov)
        return bearing, dist, in_view & ~self._occluded(task.targets)

    # -- env hooks ---------------------------------------------------------
    def _reset_task(self, key):
        k_pan, k_tgt, k_goal, k_speed = jax.random.split(key, 4)
        n, m = self.num_agents, self.num_targets
        pan = jax.random.uniform(k_pan, (n,), minval=-jnp.pi, maxval=jnp.pi)
        qpos = jnp.asarray(self.mj_model.qpos0).at[self.pan_qadr].set(pan)
        task = CoverageTask(
            targets=self._sample_free(k_tgt, (m,)),
            goals=self._sample_free(k_goal, (m,)),
            speeds=self._draw_speeds(k_speed, (m,)),
            stuck=jnp.zeros(m, jnp.int32),
            pan_ctrl=pan,
        )
        return qpos, task

    def _pan_rate(self, actions: jax.Array) -> jax.Array:
        """[N] this step's pan target change, in units of pan_step_deg."""
        if jnp.issubdtype(actions.dtype, jnp.floating):
            return actions[:, 0].astype(jnp.float32)
        return jnp.asarray(PAN_ACTIONS)[actions]

    def _ctrl(self, state, actions):
        step = np.radians(self.config.pan_step_deg) * self._pan_rate(actions)
        task = state.task.replace(pan_ctrl=state.task.pan_ctrl + step)
        return jnp.zeros(self.mj_model.nu).at[self.pan_act].set(task.pan_ctrl), task

    def _task_step(self, state, ph, task, actions, key):
        task = self._move_targets(task, key)
        covered = self.view(ph, task)[2].any(axis=0)  # [M]
        n_covered = covered.sum()
        terms = {
            "coverage": jnp.full(self.num_agents, jnp.where(n_covered > 0, n_covered / self.num_targets, NONE_COVERED)),
            "energy": -ROTATION_COST * jnp.abs(self._pan_rate(actions)),
        }
        sc = self.config.scales
        reward = sc.coverage * terms["coverage"] + sc.energy * terms["energy"]
        metrics = {f"reward/{k}": v.mean() for k, v in terms.items()}
        metrics["covered_targets"] = n_covered.astype(jnp.float32)
        metrics["coverage_rate"] = n_covered / self.num_targets
        return task, reward, metrics, jnp.array(False)

    def _reset_metrics(self):
        z = jnp.zeros(())
        return {"reward/coverage": z, "reward/energy": z, "covered_targets": z, "coverage_rate": z}

    def _target_features(self, ph, task, mask: bool = True) -> jax.Array:
        """[N, M, 4]: cos/sin relative bearing, distance, perceived (all 0
        where not perceived, with `mask_unseen` and `mask`)."""
        bearing, dist, visible = self.view(ph, task)
        feats = jnp.stack([jnp.cos(bearing), jnp.sin(bearing), dist, visible.astype(jnp.float32)], -1)
        if self.config.mask_unseen and mask:
            feats = jnp.where(visible[..., None], feats, 0.0)
        return feats

    def _obs(self, ph, task):
        pan = ph.qpos[self.pan_qadr]
        own = jnp.stack([jnp.cos(pan), jnp.sin(pan)], -1)
        return jnp.concatenate([own, self._target_features(ph, task).reshape(self.num_agents, -1)], -1)

    def observation_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """`(low, high)` `[observation_size]` float32: cos/sin in [-1, 1], the
        flag in [0, 1], distances in [0, d_max]; d_max is `sensor_range` when
        only perceived targets are observed, else the farthest a target can
        be from a sensor (the far corner of the target area)."""
        e, (px, py) = self.config.target_extent, np.abs(self.sensor_pos).T
        far = float(np.max(np.hypot(e + px, e + py))) * (1 + 1e-5)  # + float32 rounding
        d_max = min(far, self.config.sensor_range) if self.config.mask_unseen else far
        low = np.concatenate([[-1.0, -1.0], np.tile([-1.0, -1.0, 0.0, 0.0], self.num_targets)])
        high = np.concatenate([[1.0, 1.0], np.tile([1.0, 1.0, d_max, 1.0], self.num_targets)])
        return low.astype(np.float32), high.astype(np.float32)

    def global_state(self, state):
        heading = self.pan_direction(state.physics)
        return jnp.concatenate([jnp.cos(heading), jnp.sin(heading), state.task.targets.reshape(-1)])

    # -- sub-tasks (for hierarchical learners) -----------------------------
    @property
    def num_subtasks(self) -> int:
        """A sub-task is a target to track."""
        return self.num_targets

    def subtask_goals(self, state) -> jax.Array:
        """[S, 2] world position of each sub-task's target."""
        return state.task.targets

    def subtask_obs(self, state, subtask: jax.Array) -> jax.Array:
        """[A, 4]: the assigned target's block of the agent's observation
        (cos/sin bearing relative to the pan direction, distance, perceived;
        all 0 where the agent does not perceive it, with `mask_unseen`)."""
        return self._target_features(state.physics, state.task)[jnp.arange(self.num_agents), subtask]

    def subtask_state(self, state) -> jax.Array:
        """[A, S, 4]: every (sensor, target) pair's block as `subtask_obs` gives
        it, unmasked: the centralised state's view of the pair, for critics and
        coordinators that see the whole state."""
        return self._target_features(state.physics, state.task, mask=False)

    def subtask_in_range(self, state) -> jax.Array:
        """[A, S] bool: target j is within sensor i's `sensor_range`, whatever
        the pan direction (the targets a sensor can cover by panning, occlusion aside)."""
        return jnp.linalg.norm(self._offsets(state.task), axis=-1) <= self.config.sensor_range

    def _assigned(self, state, subtask):
        bearing, _, visible = self.view(state.physics, state.task)
        idx = jnp.arange(self.num_agents)
        return jnp.abs(bearing[idx, subtask]), visible[idx, subtask]

    def intrinsic_reward(self, prev: core.State, state: core.State, subtask: jax.Array) -> jax.Array:
        """[A] low-level reward: how far (rad, times `track_progress_scale`)
        the pan direction closed on the assigned target's bearing this step,
        plus `track_cover_bonus` while the sensor covers that target."""
        err_prev, _ = self._assigned(prev, subtask)
        err, covered = self._assigned(state, subtask)
        cfg = self.config
        return cfg.track_progress_scale * (err_prev - err) + cfg.track_cover_bonus * covered.astype(jnp.float32)

    def subtask_done(self, state, subtask: jax.Array) -> jax.Array:
        """[A] bool: the sensor covers its assigned target."""
        return self._assigned(state, subtask)[1]
