"""Golden rollouts (tests/golden/): each scene's stored episode replayed on
both backends must reproduce what was stored, so a change to a task's
dynamics, reward, observation, reset or metrics cannot slip in unnoticed.

An intended change bumps the task version (CHANGELOG.md) and regenerates
the files on purpose: `python -m tests.golden.regenerate`.
"""

import numpy as np
import pytest

import mamujoco_tasks as mt
from golden import regenerate as golden
from mamujoco_tasks import navigation, registry

# One worker replays each golden episode once for both modules (golden.replay
# is cached per process): pytest's `--dist loadgroup` keeps the group together.
pytestmark = pytest.mark.xdist_group("golden_replays")

# The files are written by the C engine, and the C engine replaying them on
# the machine that wrote them is bit-identical (test_seeding). What 1e-5
# leaves room for: another CPU, compiler or MuJoCo patch release moving the
# last float64 bits. Float32 differences of 1e-7 grow to 7e-5 over these
# contact-rich episodes (MJX below), so float64 ones stay near 1e-12, while
# any change to a reward scale, the dynamics or the reset moves some field
# by 1e-3 or more.
NATIVE_TOL = {"": 1e-5}
# MJX computes in float32 and its solver iterates differently. Measured
# against these files: obs 7e-4, qpos 7e-5, rewards and metrics 1.5e-5; over
# 80 random 6 s sequences with collisions the worst obs drift was 0.029 (a
# yaw rate while wheels slipped). 0.05 sits above that and below the
# smallest event quantum (0.1: one of ten targets covered; 0.5: one
# collision; 1: a landmark occupied), so an event on which the backends
# disagree fails. Joint angles (wheels spin freely while slipping) are left
# to test_cross_backend, which checks robot poses and sensor angles.
MJX_TOL = {"": 0.05, "physics/qpos": None}
TOLERANCES = {"native": NATIVE_TOL, "mjx": MJX_TOL}


@pytest.mark.parametrize("backend", ["native", "mjx"])
@pytest.mark.parametrize("task", list(golden.SCENES))
def test_replay_matches_golden(task, backend):
    path = golden.golden_path(task)
    assert path.exists(), (
        f"no golden file {path.name} for {registry.resolve(task)}: a new version needs its golden rollout, "
        "`python -m tests.golden.regenerate`"
    )
    stored = golden.load(task)
    assert str(stored["task"]) == registry.resolve(task)
    msg = golden.compare(task, stored, golden.replay(task, backend), TOLERANCES[backend], backend)
    assert msg is None, msg


def test_golden_episodes_have_the_families_events():
    """The stored episodes exercise what they guard: collisions, occupied
    landmarks, covered targets, a collected food item."""
    events = {
        "navigation-2": ["metrics/collisions"],
        "navigation-6": ["metrics/collisions", "metrics/landmarks_occupied"],
        "coverage-2x1": ["metrics/covered_targets"],
        "foraging-2": ["metrics/food_collected"],
    }
    for task in golden.SCENES:
        fields = events[task.rpartition("-v")[0]]
        stored = golden.load(task)
        for f in fields:
            assert stored[f].max() > 0, (task, f)
        assert len(stored["actions"]) >= 50


def test_a_changed_reward_scale_is_reported_with_task_step_and_field():
    task = "navigation-2-v0"
    stored = golden.load(task)
    env = mt.make(task, backend="native", scales=navigation.Scales(coverage=1.1))
    out = golden.rollout(env, stored["actions"], int(stored["env_seed"]))
    msg = golden.compare(task, stored, out, NATIVE_TOL, "native")
    assert msg is not None
    lines = msg.splitlines()
    # The reset state has zero reward, so the reward moves at step 1, and
    # nothing else does: the metrics log the unscaled terms.
    assert lines[0] == "navigation-2-v0 [native]: first moved at step 1 (step 0 = reset, step t = after actions[t-1]):"
    assert lines[1].startswith("  'reward': max |diff|")
    assert not any(line.startswith("  later") for line in lines)
    assert "tests.golden.regenerate" in lines[-1]


def test_compare_reports_shapes_new_and_missing_fields_and_flags():
    g = {
        "obs": np.zeros((4, 2, 3), np.float32),
        "reward": np.zeros((4, 2), np.float32),
        "terminated": np.zeros(4, bool),
        "metrics/gone": np.zeros(4),
    }
    a = {
        "obs": np.zeros((4, 2, 5), np.float32),
        "reward": np.zeros((4, 2), np.float32),
        "terminated": np.array([False, False, True, True]),
        "metrics/new": np.zeros(4),
    }
    a["reward"][3, 1] = 1e-3
    msg = golden.compare("toy-1", g, a, {"": 1e-5})
    assert "field 'obs' changed shape (4, 2, 3) -> (4, 2, 5)" in msg
    assert "field 'metrics/gone' is gone" in msg
    assert "new field 'metrics/new'" in msg
    assert "first moved at step 2" in msg
    assert "'terminated': flag flipped" in msg
    assert "later, from step 3: 'reward': max |diff| 0.001 > 1e-05" in msg
    assert golden.compare("toy-1", g, dict(g), {"": 0.0}) is None
