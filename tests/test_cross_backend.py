"""Same seed, same actions: MJX and the C engine move the robots and sensors
the same way, over the 60-step golden episodes (one test per family, plus
navigation-6), which include bumper collisions and wheel slip.

Tolerances, and why they can be this tight: both backends load one
compiled model, start every agent step with a cold solver, and converge it
(scene.SceneConfig.solver_iterations). MJX differs by computing in float32.
Measured, 80 random 6 s sequences on navigation-2/6/15 and foraging-6
with collisions: median robot position error 0.01 mm, worst 2.9 mm;
heading worst 0.01 rad; on these golden episodes, 0.07 mm. Bounds: 5 mm and
0.02 rad. Sensor joint angles (coverage: position servos, no contacts) agree
to 3e-7 rad; bound 1e-4.

Before the fixes recorded in assets/mjcf/diffdrive.xml, robots.REST_HEIGHT
and scene.SceneConfig.solver_iterations, robots drifted 4 cm apart after 1 s.
"""

import numpy as np
import pytest

import mamujoco_tasks as mt
from golden import regenerate as golden

# One worker replays each golden episode once for both modules (golden.replay
# is cached per process): pytest's `--dist loadgroup` keeps the group together.
pytestmark = pytest.mark.xdist_group("golden_replays")

POSITION_TOL = 5e-3  # m
HEADING_TOL = 0.02  # rad
JOINT_TOL = 1e-4  # rad
REWARD_TOL = 0.05  # as MJX_TOL in test_golden


def _poses(env, qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """[T, N, 2] planar positions and [T, N] headings of the robots."""
    adr = env.team.qpos_adr
    xy = qpos[:, adr[:, None] + np.arange(2)]
    w, x, y, z = (qpos[:, adr + k] for k in range(3, 7))
    return xy, np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


@pytest.mark.parametrize("task", list(golden.SCENES))
def test_backends_agree(task):
    env = mt.make(task, backend="native")
    native, mjx = golden.replay(task, "native"), golden.replay(task, "mjx")
    assert len(native["reward"]) > 20
    qn, qx = native["physics/qpos"].astype(np.float64), mjx["physics/qpos"].astype(np.float64)
    if hasattr(env, "team"):
        (pn, hn), (px, hx) = _poses(env, qn), _poses(env, qx)
        pos_err = np.linalg.norm(pn - px, axis=-1).max(axis=1)
        head_err = np.abs(np.angle(np.exp(1j * (hn - hx)))).max(axis=1)
        t = int(np.argmax(pos_err))
        assert pos_err.max() < POSITION_TOL, f"{task}: robots {pos_err[t] * 1000:.2f} mm apart at step {t}"
        assert head_err.max() < HEADING_TOL, f"{task}: headings {head_err.max():.3f} rad apart"
    else:
        err = np.abs(qn - qx).max(axis=1)
        assert err.max() < JOINT_TOL, f"{task}: joints {err.max():.2e} rad apart at step {int(np.argmax(err))}"
    np.testing.assert_allclose(native["reward"], mjx["reward"], atol=REWARD_TOL, err_msg=task)
    for flag in ("terminated", "truncated", "physics_failure"):
        np.testing.assert_array_equal(native[flag], mjx[flag], err_msg=f"{task}: {flag}")
