"""Headless rendering of rollouts to frames, MP4 and GIF.

    states = render.rollout(env, None, jax.random.key(0), steps=100)   # random policy
    frames = render.render(env, states, camera="top")                  # list of uint8 [H, W, 3]
    render.write_video("out.mp4", frames, fps=render.fps(env))         # or "out.gif"

`states` is a list of unbatched `State`s, a stacked trajectory (every leaf
with a leading time axis, as `lax.scan` returns it) or a batched trajectory
`[T, B, ...]` with `index` picking the batch member.

OpenGL: frames come from `mujoco.Renderer` offscreen, in the backend the
first `Renderer` picks (`_gl.py`): `MUJOCO_GL` where the user set it, else
EGL (software rendering through Mesa where there is no GPU), else OSMesa;
where none works it raises a RuntimeError naming the Debian packages to
install. Nothing else in the package loads a GL library. `Renderer` creates
that context itself, so it works also where `mujoco` was imported before
this package. Close renderers (they are context managers); `render()` does.

Cameras: "top" (the arena's top-down camera), "track" (a free camera that
follows the centroid of the agents and backs off to keep them in view),
"track_first" (follows agent 0), or the name of any camera in the model
(`robot0/onboard`, ...).

Task overlays, drawn from the task state:

- mocap props `landmark{i}/`, `target{j}/`, `food{k}/` (any `<prefix><k>/`
  mocap body) move to the positions of the task field `<prefix>s` or
  `<prefix>_pos` ([K, 2] or [K, 3]); `<prefix>_alive` [K] hides the gone
  ones; `<prefix>_level` [K] sets the prop's height, shade and a label;
- `robot_level` [N] labels the robots;
- each pan-tilt sensor (site `*/fov`) gets its horizontal field of view as
  line segments: +-`config.fov_deg / 2` about the head's heading, out to
  `config.sensor_range` (90 degrees and 1.5 m where the config has none).

A task can replace these by a method `render_overlays(state) -> list` of the
primitives below (`Props`, `Segment`, `Marker`, `Label`).
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import math
import os
import re
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from mamujoco_tasks import _gl
from mamujoco_tasks.core import State

CAMERAS = ("top", "track", "track_first")
_PROP = re.compile(r"^([A-Za-z_]+?)(\d+)/")
_AGENT_PREFIXES = ("robot", "sensor")  # agent i's bodies are named `<prefix>i/...`
_FOV_DEG = 90.0  # full horizontal field of view where the config has no `fov_deg`
_SENSOR_RANGE = 1.5
# The entry of geom_size that is a geom's half height (box and ellipsoid: 2).
_HALF_HEIGHT = {mujoco.mjtGeom.mjGEOM_CYLINDER: 1, mujoco.mjtGeom.mjGEOM_CAPSULE: 1, mujoco.mjtGeom.mjGEOM_SPHERE: 0}


# -- overlay primitives -------------------------------------------------------
class Props(NamedTuple):
    """Moves the mocap props `<prefix><k>/` to `pos[k]`."""

    prefix: str  # "landmark", "target", "food"
    pos: np.ndarray  # [K, 2] world xy (the prop keeps its height) or [K, 3]
    alive: np.ndarray | None = None  # [K] bool: False hides the prop
    level: np.ndarray | None = None  # [K]: height, shade and label of the prop


class Segment(NamedTuple):
    """A line segment (world frame)."""

    start: np.ndarray  # [3]
    end: np.ndarray  # [3]
    rgba: tuple[float, float, float, float] = (1.0, 0.9, 0.2, 0.9)
    width: float = 2.0  # pixels


class Marker(NamedTuple):
    """A user geom: `type` a `mujoco.mjtGeom`, `size` as in MJCF (half sizes)."""

    type: int
    pos: np.ndarray  # [3]
    size: np.ndarray  # [3]
    rgba: tuple[float, float, float, float]


class Label(NamedTuple):
    """Text drawn at a world point."""

    pos: np.ndarray  # [3]
    text: str


def fov_segments(
    apex: np.ndarray, yaw: float, half_angle: float, radius: float, rgba=(1.0, 0.9, 0.2, 0.9), n_arc: int = 8
) -> list[Segment]:
    """A horizontal field-of-view wedge: two edges and an arc of `n_arc` chords."""
    apex = np.asarray(apex, float)
    angles = yaw + np.linspace(-half_angle, half_angle, n_arc + 1)
    rim = apex + radius * np.stack([np.cos(angles), np.sin(angles), np.zeros_like(angles)], -1)
    segs = [Segment(apex, rim[0], rgba), Segment(apex, rim[-1], rgba)]
    segs += [Segment(rim[k], rim[k + 1], rgba) for k in range(n_arc)]
    return segs


# -- GL context ---------------------------------------------------------------
_UNSET = object()


@contextlib.contextmanager
def _gl_context():
    """Makes `mujoco.Renderer` create a context of the backend `_gl.backend()`
    picks (raising, with the package to install, where none works), also
    where `mujoco` was imported with another choice or none."""
    cls = _gl.context_class()
    from mujoco.rendering.classic import gl_context

    previous = getattr(gl_context, "GLContext", _UNSET)
    gl_context.GLContext = cls
    try:
        yield
    finally:
        if previous is _UNSET:
            del gl_context.GLContext
        else:
            gl_context.GLContext = previous


# -- trajectories -------------------------------------------------------------
def unstack(states: State | Sequence[State], index: int | None = None) -> list[State]:
    """A list of unbatched host-side `State`s from a list, a stacked `[T]`
    trajectory, or (with `index`) a batched `[T, B]` trajectory or a list of
    batched states."""
    if isinstance(states, State):
        states = jax.device_get(states)
        ndim = np.ndim(states.reward)  # [T, A] or [T, B, A]
        if index is None and ndim != 2:
            raise ValueError(
                f"states: expected a stacked [T] trajectory (reward [T, A]), got reward shape "
                f"{np.shape(states.reward)}; pass index= to pick a batch member of a [T, B] trajectory"
            )
        if index is not None:
            if ndim != 3:
                raise ValueError(
                    f"index: given, but states is not a batched [T, B] trajectory "
                    f"(reward shape {np.shape(states.reward)})"
                )
            states = _take(states, index, axis=1)
        n = np.shape(states.reward)[0]
        return [jax.tree.map(lambda x, t=t: x[t], states) for t in range(n)]
    if not isinstance(states, Sequence) or not all(isinstance(s, State) for s in states):
        raise ValueError(f"states: expected a State or a list of States, got {type(states).__name__}")
    out = []
    for t, s in enumerate(jax.device_get(list(states))):
        if index is not None:
            if np.ndim(s.reward) != 2:
                raise ValueError(f"index: given, but states[{t}] is not batched (reward shape {np.shape(s.reward)})")
            s = _take(s, index, axis=0)
        elif np.ndim(s.reward) != 1:
            raise ValueError(
                f"states[{t}]: expected an unbatched State (reward [A]), got reward shape {np.shape(s.reward)}; "
                "pass index= to pick a batch member"
            )
        out.append(s)
    return out


def _take(states: State, index: int, axis: int) -> State:
    b = np.shape(states.reward)[axis]
    if isinstance(index, bool) or not isinstance(index, (int, np.integer)) or not 0 <= index < b:
        raise ValueError(f"index: expected an int in [0, {b}), got {index!r}")
    at = (slice(None),) * axis + (index,)
    return jax.tree.map(lambda x: x[at], states)


def random_policy(env) -> Callable[[jax.Array, State], jax.Array]:
    """Uniform random discrete actions, `policy(key, state) -> int32 [A]`."""
    n, a = env.num_agents, env.action_size
    return jax.jit(lambda key, state: jax.random.randint(key, (n,), 0, a, dtype=jnp.int32))


def rollout(env, policy_fn: Callable[[jax.Array, State], jax.Array] | None, key: jax.Array, steps: int) -> list[State]:
    """Runs one episode for at most `steps` agent steps (stopping when it
    ends) and returns its states, the reset state first (so `steps + 1` of
    them unless it ended early). `policy_fn(key, state) -> actions`; None
    draws uniform random actions. Reset and step are jitted once per call."""
    if not isinstance(steps, (int, np.integer)) or steps < 0:
        raise ValueError(f"steps: expected an int >= 0, got {steps!r}")
    policy_fn = policy_fn or random_policy(env)
    reset, step = jax.jit(env.reset), jax.jit(env.step)
    key, k = jax.random.split(key)
    state = reset(k)
    states = [state]
    for _ in range(steps):
        key, k = jax.random.split(key)
        state = step(state, policy_fn(k, state))
        states.append(state)
        if bool(state.done):
            break
    return states


# -- the renderer -------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class _Prop:
    mocap: np.ndarray  # [K] mocap ids
    geom: np.ndarray  # [K] first geom of each prop body
    zdim: np.ndarray  # [K] which entry of geom_size is the geom's half height
    height: np.ndarray  # [K] the body's z in the model
    half_z: np.ndarray  # [K] the geom's half height in the model
    rgba: np.ndarray  # [K, 4]


class Renderer:
    """Offscreen frames of one env's `State`s. Works on a private copy of
    the model (overlays change prop sizes and colours); use as a context
    manager, or call `close()`."""

    def __init__(self, env, width: int = 320, height: int = 240):
        check_size(width, height)
        self.env = getattr(env, "unwrapped", env)
        m = copy.deepcopy(self.env.mj_model)
        m.vis.global_.offwidth = max(m.vis.global_.offwidth, width)
        m.vis.global_.offheight = max(m.vis.global_.offheight, height)
        # The arena's lights saturate the floor seen from above; dim them here
        # so the checker (and motion over it) stays visible.
        m.vis.headlight.ambient[:] = 0.3
        m.vis.headlight.diffuse[:] = 0.25
        m.light_diffuse[:] = np.minimum(m.light_diffuse, 0.5)
        m.light_specular[:] = np.minimum(m.light_specular, 0.1)
        self.model = m
        self.data = mujoco.MjData(m)
        self._props = _find_props(m)
        self._agent_bodies = _find_agent_bodies(m, self.env.num_agents)
        self._fov_sites = np.array([i for i in range(m.nsite) if m.site(i).name.endswith("/fov")], dtype=int)
        cfg = getattr(self.env, "config", None)
        self._fov_half_angle = math.radians(float(getattr(cfg, "fov_deg", _FOV_DEG))) / 2
        self._sensor_range = float(getattr(cfg, "sensor_range", _SENSOR_RANGE))
        self._renderer = None
        with _gl_context():
            self._renderer = mujoco.Renderer(m, height=height, width=width)

    def __enter__(self) -> Renderer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # -- one frame ---------------------------------------------------------
    def frame(self, state: State, camera: str = "top") -> np.ndarray:
        """uint8 [height, width, 3] of one unbatched state."""
        if self._renderer is None:
            raise RuntimeError("Renderer is closed")
        state = jax.device_get(state)
        if np.ndim(state.reward) != 1:
            raise ValueError(
                f"state: expected an unbatched State (reward [A]), got reward shape {np.shape(state.reward)}"
            )
        m, d = self.model, self.data
        ph = state.physics
        d.time = float(ph.time)
        d.qpos[:] = ph.qpos
        d.qvel[:] = ph.qvel
        d.act[:] = ph.act
        mujoco.mj_forward(m, d)
        overlays = self.overlays(state)
        overlays += self._place_props([o for o in overlays if isinstance(o, Props)])
        mujoco.mj_kinematics(m, d)  # the props' new places
        self._renderer.update_scene(d, self._camera(camera))
        for o in overlays:
            _add_geom(self._renderer.scene, o)
        return self._renderer.render()

    def frames(self, states, camera: str = "top", index: int | None = None) -> list[np.ndarray]:
        """Frames of a trajectory (see `unstack` for the accepted forms)."""
        return [self.frame(s, camera) for s in unstack(states, index)]

    # -- overlays ----------------------------------------------------------
    def overlays(self, state: State) -> list[Any]:
        """The task's `render_overlays(state)` where it has one, else the
        overlays read from the task-state fields (see the module docstring)."""
        if hasattr(self.env, "render_overlays"):
            return list(self.env.render_overlays(state))
        task = state.task
        fields = (
            {f.name: getattr(task, f.name) for f in dataclasses.fields(task)} if dataclasses.is_dataclass(task) else {}
        )
        out: list[Any] = []
        for prefix in self._props:
            pos = next((fields[k] for k in (f"{prefix}s", f"{prefix}_pos") if k in fields), None)
            if pos is not None:
                out.append(Props(prefix, pos, fields.get(f"{prefix}_alive"), fields.get(f"{prefix}_level")))
        xy = self._agent_xy()
        if "robot_level" in fields and xy is not None:
            level = np.asarray(fields["robot_level"])
            out += [Label(np.array([x, y, 0.2]), f"L{int(v)}") for (x, y), v in zip(xy, level)]
        for s in self._fov_sites:
            heading = self.data.site_xmat[s].reshape(3, 3)[:, 0]
            apex = self.data.site_xpos[s].copy()
            out += fov_segments(apex, math.atan2(heading[1], heading[0]), self._fov_half_angle, self._sensor_range)
        return out

    def _place_props(self, props: list[Props]) -> list[Label]:
        """Moves (and, by level, resizes and shades) the props; returns the level labels."""
        m, d = self.model, self.data
        labels = []
        for p in props:
            if p.prefix not in self._props:
                raise ValueError(f"render_overlays: no mocap props named {p.prefix}<k>/ in the scene")
            info = self._props[p.prefix]
            pos = np.asarray(p.pos, float)
            if pos.ndim != 2 or pos.shape[0] != len(info.mocap) or pos.shape[1] not in (2, 3):
                raise ValueError(
                    f"Props({p.prefix!r}).pos: expected shape [{len(info.mocap)}, 2 or 3], got {pos.shape}"
                )
            height = info.height.copy()
            if p.level is not None:
                level = np.maximum(np.asarray(p.level, float), 0.0)
                scale = 1.0 + 0.5 * (level - 1.0)  # level 1: the prop as modelled
                m.geom_size[info.geom, info.zdim] = info.half_z * scale
                height += info.half_z * (scale - 1.0)  # keep resting on the floor
                shade = np.clip(1.1 - 0.1 * level, 0.4, 1.0)[:, None]
                m.geom_rgba[info.geom, :3] = info.rgba[:, :3] * shade
            xyz = np.concatenate([pos, height[:, None]], 1) if pos.shape[1] == 2 else pos.copy()
            alive = np.ones(len(xyz), bool) if p.alive is None else np.asarray(p.alive, bool)
            xyz[~alive, 2] = -10.0  # under the floor: hidden
            d.mocap_pos[info.mocap] = xyz
            if p.level is not None:
                top = xyz[:, 2] + info.half_z * scale + 0.08
                labels += [
                    Label(np.array([x, y, z]), f"{int(v)}") for (x, y, _), z, v, a in zip(xyz, top, level, alive) if a
                ]
        return labels

    # -- cameras -----------------------------------------------------------
    def _agent_xy(self) -> np.ndarray | None:
        if self._agent_bodies is None:
            return None
        return self.data.xpos[self._agent_bodies, :2]

    def _camera(self, camera: str):
        check_camera(self.model, camera)
        if camera not in CAMERAS:
            return camera
        if camera == "top":
            return "top"
        cam = mujoco.MjvCamera()
        cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        xy = self._agent_xy()
        if xy is None:
            centre, spread = self.model.stat.center[:2], self.model.stat.extent / 2
        elif camera == "track_first":
            centre, spread = xy[0], 0.0
        else:
            centre = xy.mean(axis=0)
            spread = float(np.linalg.norm(xy - centre, axis=1).max())
        cam.lookat[:] = [centre[0], centre[1], 0.0]
        cam.distance = 1.2 + 2.0 * spread
        cam.elevation = -45.0
        cam.azimuth = 90.0
        return cam


def check_size(width: int, height: int, names: tuple[str, str] = ("width", "height")) -> None:
    """Raises ValueError unless both are positive ints (pixels), naming the
    caller's argument for each (`names`)."""
    for name, v in zip(names, (width, height)):
        if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
            raise ValueError(f"{name}: expected a positive int, got {v!r}")


def check_camera(model: mujoco.MjModel, camera: str, name: str = "camera") -> None:
    """Raises ValueError unless `camera` is one of `CAMERAS` or a camera of
    `model`, naming the caller's argument (`name`)."""
    if not isinstance(camera, str) or (
        camera not in CAMERAS and mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera) < 0
    ):
        names = [model.camera(i).name for i in range(model.ncam)]
        raise ValueError(f"{name}: expected one of {list(CAMERAS)} or a model camera {names}, got {camera!r}")


def _add_geom(scn: mujoco.MjvScene, o: Any) -> None:
    """Appends a `Segment`, `Marker` or `Label` to the scene's user geoms
    (other primitives are not geoms; a full scene drops the rest)."""
    if scn.ngeom >= scn.maxgeom or not isinstance(o, (Segment, Marker, Label)):
        return
    g = scn.geoms[scn.ngeom]
    eye, zero = np.eye(3).ravel(), np.zeros(3)
    if isinstance(o, Segment):
        rgba = np.array(o.rgba, np.float32)
        mujoco.mjv_initGeom(g, mujoco.mjtGeom.mjGEOM_LINE, zero, zero, eye, rgba)
        start, end = np.asarray(o.start, float), np.asarray(o.end, float)
        mujoco.mjv_connector(g, mujoco.mjtGeom.mjGEOM_LINE, o.width, start, end)
    elif isinstance(o, Marker):
        pos, size = np.asarray(o.pos, float), np.asarray(o.size, float)
        mujoco.mjv_initGeom(g, int(o.type), size, pos, eye, np.array(o.rgba, np.float32))
    else:
        mujoco.mjv_initGeom(g, mujoco.mjtGeom.mjGEOM_LABEL, zero, np.asarray(o.pos, float), eye, np.ones(4, np.float32))
        g.label = str(o.text)[:99]
    scn.ngeom += 1


def _find_props(m: mujoco.MjModel) -> dict[str, _Prop]:
    """Mocap bodies named `<prefix><k>/...`, grouped by prefix, in k order."""
    found: dict[str, dict[int, int]] = {}
    for b in range(m.nbody):
        match = _PROP.match(m.body(b).name)
        if match and m.body_mocapid[b] >= 0 and m.body_geomnum[b] > 0:
            found.setdefault(match.group(1), {})[int(match.group(2))] = b
    out = {}
    for prefix, bodies in found.items():
        b = np.array([bodies[k] for k in sorted(bodies)])
        geom = m.body_geomadr[b]
        zdim = np.array([_HALF_HEIGHT.get(int(t), 2) for t in m.geom_type[geom]])
        out[prefix] = _Prop(
            mocap=m.body_mocapid[b].copy(),
            geom=geom.copy(),
            zdim=zdim,
            height=m.body_pos[b, 2].copy(),
            half_z=m.geom_size[geom, zdim].copy(),
            rgba=m.geom_rgba[geom].copy(),
        )
    return out


def _find_agent_bodies(m: mujoco.MjModel, n: int) -> np.ndarray | None:
    """Body id of each agent's root body (`robot<i>/...` or `sensor<i>/...`)."""
    names = [m.body(b).name for b in range(m.nbody)]
    for prefix in _AGENT_PREFIXES:
        ids = [next((b for b, s in enumerate(names) if s.startswith(f"{prefix}{i}/")), None) for i in range(n)]
        if all(i is not None for i in ids):
            return np.array(ids)
    return None


# -- whole trajectories, files ---------------------------------------------------
def render(
    env, states, camera: str = "top", width: int = 320, height: int = 240, index: int | None = None
) -> list[np.ndarray]:
    """Frames (uint8 [height, width, 3]) of a trajectory; see `unstack`."""
    with Renderer(env, width=width, height=height) as r:
        return r.frames(states, camera=camera, index=index)


def fps(env) -> float:
    """Real-time frame rate: one frame per agent step."""
    return 1.0 / getattr(env, "unwrapped", env).config.ctrl_dt


def write_video(path: str | os.PathLike, frames: Sequence[np.ndarray], fps: float = 10.0) -> Path:
    """Writes frames to `path`: MP4 (H.264 through imageio-ffmpeg) for
    `.mp4`, an endlessly looping GIF for `.gif`."""
    import imageio.v2 as imageio

    path = Path(path)
    if len(frames) == 0:
        raise ValueError("frames: nothing to write (empty)")
    if fps <= 0:
        raise ValueError(f"fps: expected > 0, got {fps}")
    suffix = path.suffix.lower()
    if suffix == ".mp4":
        # yuv420p needs even sides: macro_block_size=2 pads odd ones by a pixel.
        with warnings.catch_warnings():
            # JAX warns on any fork; the child execs ffmpeg at once.
            warnings.filterwarnings("ignore", message="os.fork", category=RuntimeWarning)
            with imageio.get_writer(path, format="FFMPEG", fps=fps, codec="libx264", macro_block_size=2) as w:
                for f in frames:
                    w.append_data(np.asarray(f, np.uint8))
    elif suffix == ".gif":
        imageio.mimsave(path, [np.asarray(f, np.uint8) for f in frames], format="GIF", duration=1000.0 / fps, loop=0)
    else:
        raise ValueError(f"path: expected a .mp4 or .gif file name, got {str(path)!r}")
    return path
