"""Golden rollouts: a fixed seed and a fixed action sequence per scene, with
what the task returned at every step, stored in `tests/golden/<task id>.npz`.

`tests/test_golden.py` replays them on both backends and fails, naming the
task, the first step and the fields that moved, when the task's dynamics,
reward, observation, reset or metrics change. When such a change is
intended, bump the task's version (see CHANGELOG.md) and regenerate on
purpose, from the repository root:

    python -m tests.golden.regenerate                  # every scene
    python -m tests.golden.regenerate navigation-6     # some scenes

The files are written from the C engine (`native` backend), which is the
reference; MJX is compared against them with looser tolerances.

Each file holds `actions` [T, A] int32, the env seed (`env.reset(jax.random.key(seed))`), and per step
t = 0..T (0 = the reset state): `obs` [T+1, A, obs_dim], `reward` [T+1, A],
`terminated`, `truncated`, `physics_failure` [T+1], every task metric as
`metrics/<name>` [T+1], and `physics/qpos` [T+1, nq].
"""

from __future__ import annotations

import functools
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

import mamujoco_tasks as mt
from mamujoco_tasks import registry

GOLDEN_DIR = Path(__file__).resolve().parent
SCENES = {
    "navigation-2-v0": 11,
    "navigation-6-v0": 25,
    "coverage-2x1-v0": 2,
    "foraging-2-v0": 2,
    "navigation-2-v1": 11,
    "navigation-6-v1": 7,
    "coverage-2x1-v1": 2,
    "foraging-2-v1": 2,
}
"""Versioned task id -> seed: the smallest scene of each family, and
navigation-6 (the paper's Fig. 7), for every version kept constructible.
Each seed was picked (once, looking at seeds from 0 up) so that its
episode has the family's events: bumper collisions, occupied landmarks,
covered targets, a collected food item (v1 kept v0's seeds where they still
do; navigation-6-v1 needed seed 7)."""
NUM_STEPS = 60
ACTION_SEED_OFFSET = 1000
"""The actions of seed s come from `np.random.default_rng(1000 + s)`."""

# Short replays spend nearly all their time compiling MJX; these XLA options
# cut that by about a third (23 s -> 14 s on navigation-2) and move results by
# float32 rounding only (2e-6 measured).
_FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}
# The C engine's replays are bit-identical on the machine that wrote them, but
# the float32 controls XLA computes for it move by a rounding under the fast
# options, which contact-rich episodes grow past 1e-5 (1.1e-5 on
# navigation-6-v0 by step 52). They compile with XLA's default pipeline, as
# when the files were written, even where the test session asks for the fast
# one (tests/conftest.py).
_DEFAULT_COMPILE = {"xla_backend_optimization_level": 3, "xla_llvm_disable_expensive_passes": False}


def golden_path(task: str) -> Path:
    """The file of `task` (an alias resolves to its latest version)."""
    return GOLDEN_DIR / f"{registry.resolve(task)}.npz"


def fixed_actions(env: mt.MultiAgentEnv, seed: int, num_steps: int = NUM_STEPS) -> np.ndarray:
    """[T, A] int32: per agent, uniform random actions each held for 1 to 10
    steps, so robots travel and meet (uniform per-step actions mostly jitter
    in place)."""
    rng = np.random.default_rng(ACTION_SEED_OFFSET + seed)
    out = np.zeros((num_steps, env.num_agents), np.int32)
    for i in range(env.num_agents):
        t = 0
        while t < num_steps:
            hold = int(rng.integers(1, 11))
            out[t : t + hold, i] = rng.integers(0, env.action_size)
            t += hold
    return out


def rollout(env: mt.MultiAgentEnv, actions: np.ndarray, seed: int) -> dict[str, np.ndarray]:
    """Replays `actions` [T, A] from `env.reset(jax.random.key(seed))`, one jitted scan."""

    def record(s):
        out = {
            "obs": s.obs,
            "reward": s.reward,
            "terminated": s.terminated,
            "truncated": s.truncated,
            "physics_failure": s.info["physics_failure"],
            "physics/qpos": s.physics.qpos,
        }
        out.update({f"metrics/{k}": v for k, v in s.metrics.items()})
        return out

    def run(key, actions):
        s0 = env.reset(key)

        def body(s, a):
            s = env.step(s, a)
            return s, record(s)

        _, steps = jax.lax.scan(body, s0, actions)
        return jax.tree.map(lambda first, rest: jnp.concatenate([first[None], rest]), record(s0), steps)

    args = (jax.random.key(seed), jnp.asarray(actions, jnp.int32))
    lowered = jax.jit(run).lower(*args)
    compiled = lowered.compile(_FAST_COMPILE if env.backend.name == "mjx" else _DEFAULT_COMPILE)
    return {k: np.asarray(v) for k, v in compiled(*args).items()}


def load(task: str) -> dict[str, np.ndarray]:
    with np.load(golden_path(task)) as f:
        return dict(f)


@functools.cache
def replay(task: str, backend: str) -> dict[str, np.ndarray]:
    """The stored actions of `task` replayed on `backend`, once per session
    (test_golden and test_cross_backend share it)."""
    g = load(task)
    return rollout(mt.make(task, backend=backend), g["actions"], int(g["env_seed"]))


def compare(task: str, golden: dict, actual: dict, tolerances: dict[str, float | None], label: str = "") -> str | None:
    """None when `actual` matches `golden`, else a message naming the task,
    the first step at which something moved, and the fields that moved there.

    `tolerances` maps a field name (or a prefix ending in "/") to its absolute
    tolerance; bool fields are compared exactly; a tolerance of None skips
    the field; fields without an entry use the entry "" (default).
    """

    def tol_of(name):
        if name in tolerances:
            return tolerances[name]
        for k, v in tolerances.items():
            if k.endswith("/") and name.startswith(k):
                return v
        return tolerances[""]

    fields = sorted(k for k in golden if k not in ("actions", "env_seed", "task", "mujoco_version"))
    problems, first_bad = [], {}
    for name in sorted(set(fields) | {k for k in actual}):
        tol = tol_of(name)
        if tol is None:
            continue
        if name not in actual:
            problems.append(f"field {name!r} is gone")
            continue
        if name not in golden:
            problems.append(f"new field {name!r} (not in the golden file)")
            continue
        g, a = np.asarray(golden[name]), np.asarray(actual[name])
        if g.shape != a.shape:
            problems.append(f"field {name!r} changed shape {g.shape} -> {a.shape}")
            continue
        if g.dtype == bool or a.dtype == bool:
            diff = (g != a).reshape(len(g), -1).any(axis=1).astype(float)
            bad = diff > 0
        else:
            diff = np.abs(g.astype(np.float64) - a.astype(np.float64)).reshape(len(g), -1)
            diff = np.where(np.isnan(diff), np.inf, diff).max(axis=1) if diff.size else np.zeros(len(g))
            bad = diff > tol
        if bad.any():
            t = int(np.argmax(bad))
            first_bad[name] = (t, float(diff[t]), tol, g[t], a[t])
    if not problems and not first_bad:
        return None
    head = f"{task}{f' [{label}]' if label else ''}"
    lines = [f"{head}: {p}" for p in problems]
    if first_bad:
        t0 = min(t for t, *_ in first_bad.values())
        lines.append(f"{head}: first moved at step {t0} (step 0 = reset, step t = after actions[t-1]):")
        for name, (t, d, tol, g, a) in sorted(first_bad.items(), key=lambda kv: (kv[1][0], kv[0])):
            where = "  " if t == t0 else f"  later, from step {t}: "
            detail = f"max |diff| {d:.3g} > {tol:g}" if not (np.asarray(g).dtype == bool) else "flag flipped"
            lines.append(f"{where}{name!r}: {detail}; golden {_short(g)}, got {_short(a)}")
    lines.append(
        "If the change is intended: bump the task version, add a CHANGELOG.md line, and run "
        "`python -m tests.golden.regenerate`."
    )
    return "\n".join(lines)


def _short(x) -> str:
    return np.array2string(np.asarray(x).ravel()[:6], precision=4, threshold=6)


def regenerate(task: str) -> Path:
    tid = registry.resolve(task)
    if tid not in SCENES:
        raise ValueError(f"{task!r} has no golden rollout: the golden scenes are {list(SCENES)}")
    seed = SCENES[tid]
    env = mt.make(tid, backend="native")
    actions = fixed_actions(env, seed)
    out = rollout(env, actions, seed)
    path = golden_path(tid)
    np.savez_compressed(
        path,
        actions=actions,
        env_seed=np.int64(seed),
        task=np.str_(tid),
        mujoco_version=np.str_(mujoco.__version__),
        **out,
    )
    return path


def main(argv: list[str]) -> None:
    for task in argv or SCENES:
        path = regenerate(task)
        print(f"wrote {path.relative_to(GOLDEN_DIR.parent.parent)} ({path.stat().st_size / 1024:.1f} KiB)")


if __name__ == "__main__":
    main(sys.argv[1:])
