"""Headless rendering: frames of a navigation-2 rollout are not blank and
follow the robots, task overlays move with the task state, MP4 and GIF read
back, batched trajectories pick their member, and the PettingZoo adapter's
rgb_array mode returns frames. The GL backend is the package's own choice
(tests/test_gl.py)."""

import imageio.v3 as iio
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mamujoco_tasks as mt
from mamujoco_tasks import render
from mamujoco_tasks.pettingzoo import parallel_env

W, H = 160, 120
FORWARD = 1


@pytest.fixture(scope="module")
def nav():
    env = mt.make("navigation-2", backend="native")
    states = render.rollout(env, lambda key, s: jnp.full(2, FORWARD, jnp.int32), jax.random.key(0), 9)
    with render.Renderer(env, width=W, height=H) as r:
        yield env, states, r


def _changed(a, b, tol=30):
    return int((np.abs(a.astype(int) - b.astype(int)).max(axis=-1) > tol).sum())


def test_frames_show_robots_driving(nav):
    env, states, r = nav
    assert len(states) == 10
    frames = r.frames(states, camera="top")
    assert len(frames) == 10
    for f in frames:
        assert f.shape == (H, W, 3) and f.dtype == np.uint8
        assert f.std() > 20  # not blank
    # The robots drove forward ~0.35 m (about 8 px here): pixels change, frame to frame too.
    assert _changed(frames[0], frames[-1]) > 10
    assert sum(_changed(a, b) > 0 for a, b in zip(frames, frames[1:])) >= 7
    moved = np.linalg.norm(np.asarray(states[-1].obs[:, 4:6] - states[0].obs[:, 4:6]), axis=-1)
    assert np.all(moved > 0.2), moved
    track = r.frames(states[::3], camera="track")
    assert all(f.std() > 20 for f in track) and _changed(track[0], frames[0]) > 100


def test_landmarks_follow_the_task_state(nav):
    env, states, r = nav
    s = states[0]
    a = r.frame(s)
    moved = s.replace(task=s.task.replace(landmarks=s.task.landmarks + 0.8))
    b = r.frame(moved)
    assert _changed(a, b) > 20
    np.testing.assert_allclose(r.data.mocap_pos[:, :2], np.asarray(moved.task.landmarks), atol=1e-6)
    with pytest.raises(ValueError, match="camera"):
        r.frame(s, camera="nope")


@pytest.mark.filterwarnings("ignore:os.fork:RuntimeWarning")  # imageio reads MP4 through an ffmpeg child
def test_mp4_and_gif_read_back(nav, tmp_path):
    env, states, r = nav
    frames = r.frames(states)
    for name in ("out.mp4", "out.gif"):
        path = render.write_video(tmp_path / name, frames, fps=render.fps(env))
        assert path.exists() and path.stat().st_size > 0
        back = iio.imread(path)
        assert back.shape == (len(frames), H, W, 3), back.shape
    with pytest.raises(ValueError, match="path"):
        render.write_video(tmp_path / "out.avi", frames)


def _stack(xs, axis=0):
    key = jnp.issubdtype(xs[0].dtype, jax.dtypes.prng_key)
    return jnp.stack(xs, axis) if key else np.stack(jax.device_get(xs), axis)


def test_batched_trajectory_index(nav):
    env, states, r = nav
    first, second = states[:3], states[3:6]
    stacked = [jax.tree.map(lambda *x: _stack(x), *ss) for ss in (first, second)]
    batched = jax.tree.map(lambda *x: _stack(x, axis=1), *stacked)  # [T, B]
    got = r.frames(batched, index=1)
    want = r.frames(second)
    assert len(got) == 3 and all(np.array_equal(g, w) for g, w in zip(got, want))
    with pytest.raises(ValueError, match="index"):
        r.frames(batched)
    with pytest.raises(ValueError, match="index"):
        r.frames(batched, index=2)


def _still_state(name):
    """A State of the task's shapes, zeros in the model's initial pose (no compile)."""
    env = mt.make(name, backend="native")

    def zero(x):
        return jax.random.key(0) if jnp.issubdtype(x.dtype, jax.dtypes.prng_key) else np.zeros(x.shape, x.dtype)

    s = jax.tree.map(zero, jax.eval_shape(env.reset, jax.random.key(0)))
    return env, s.replace(physics=s.physics.replace(qpos=env.mj_model.qpos0.astype(np.float32)))


def test_food_levels_and_gone_food():
    env, s = _still_state("foraging-2")
    assert env.num_food == 3
    pos = np.array([[-1.0, 0.5], [0.0, -1.0], [1.0, 1.0]], np.float32)
    s = s.replace(
        task=s.task.replace(food_pos=pos, food_level=np.array([1, 3, 5]), food_alive=np.array([True, True, False]))
    )
    with render.Renderer(env, width=W, height=H) as r:
        assert r.frame(s).std() > 20
        food = [env.mj_model.geom(f"food{k}/food").id for k in range(3)]
        # the food box (half height 0.03 m) stands 1 + (level - 1) / 2 times as tall, resting on the floor
        np.testing.assert_allclose(r.model.geom_size[food, 2], [0.03, 0.06, 0.09])
        mocap = [env.mj_model.body(f"food{k}/food").mocapid[0] for k in range(3)]
        np.testing.assert_allclose(r.data.mocap_pos[mocap[:2]], [[-1.0, 0.5, 0.03], [0.0, -1.0, 0.06]], atol=1e-6)
        assert r.data.mocap_pos[mocap[2], 2] < 0  # gone: below the floor


def test_sensor_fields_of_view():
    env, s = _still_state("coverage-2x2")
    qpos = np.array(s.physics.qpos)
    qpos[env.mj_model.joint("sensor0/pan").qposadr[0]] = 0.3
    s = s.replace(physics=s.physics.replace(qpos=qpos))
    with render.Renderer(env, width=W, height=H) as r:
        assert r.frame(s).std() > 20
        segs = [o for o in r.overlays(s) if isinstance(o, render.Segment)]
    assert len(segs) == 2 * 10  # per sensor: two edges and eight chords
    yaw = float(env.pan_direction(s.physics)[0])  # the direction the task senses in
    for edge, side in ((segs[0], -1), (segs[1], 1)):
        d = np.asarray(edge.end) - np.asarray(edge.start)
        assert np.linalg.norm(d) == pytest.approx(env.config.sensor_range)
        want = yaw + side * np.radians(env.config.fov_deg) / 2
        assert np.angle(np.exp(1j * (np.arctan2(d[1], d[0]) - want))) == pytest.approx(0.0, abs=1e-4)


def test_pettingzoo_rgb_array():
    env = parallel_env("navigation-2", render_mode="rgb_array", render_size=(W, H), episode_length=5)
    env.reset(seed=0)
    a = env.render()
    for _ in range(4):
        env.step({ag: FORWARD for ag in env.agents})
    b = env.render()
    env.close()
    assert a.shape == b.shape == (H, W, 3) and a.dtype == np.uint8
    assert a.std() > 20 and _changed(a, b) > 10
    # named when the env is made, not at the first frame (320.5 had been cut to 320)
    for kw, message in (
        ({"render_mode": "human"}, "render_mode"),
        ({"render_size": (0, H)}, r"render_size\[0\] \(width\): expected a positive int, got 0"),
        ({"render_size": (W, 240.5)}, r"render_size\[1\] \(height\): expected a positive int, got 240.5"),
        ({"render_size": W}, r"render_size: expected \(width, height\)"),
        ({"render_camera": "nope"}, r"render_camera: expected one of \['top', 'track', 'track_first'\]"),
    ):
        with pytest.raises(ValueError, match=message):
            parallel_env("navigation-2", render_mode=kw.pop("render_mode", "rgb_array"), **kw)
