"""Where a coverage step's time goes on the native backend, and what the
closed-form occlusion test (`mamujoco_tasks/rays.py`) saved against `mjx.ray`.

    python benchmarks/coverage_occlusion.py                              # coverage-5x5 v0 and v1, batch 64 and 256
    python benchmarks/coverage_occlusion.py --tasks coverage-3x5-v1 --batches 64

Per task and batch, in one process and interleaved (so that every variant
sees the same machine load), the CPU time of one batched agent step of:

- `raw`: one bare `mujoco.rollout` of the same model and substeps (the
  physical limit, as in benchmarks/throughput.py);
- `physics`: the backend's physics step alone (`env.backend.step` through
  its `jax.pure_callback`, no task logic);
- `step, mjx.ray`: the env step with occlusion cast by `mjx.ray`, as
  before `rays.first_hit` replaced it;
- `step`: the env step as it is;
- `step, no action check`: the same with `check_actions=False`;
- `step, targets still`: the env step with the targets' motion left out
  (what the goal-navigation model and its random draws cost);
- `step, no occlusion`: the env step with nothing occluded (what the
  occlusion rays cost);
- `host step, no JAX`: the backend's host function (`_host_step`, the
  numpy side of the callback) called directly on numpy arrays, one call per
  agent step, with the controls held at zero: against `physics` (random
  pan actions through the callback), what the JAX side adds.

The last three are not tasks anyone should run: they take a piece out to
say what it costs.

The ratio column is raw / variant in CPU time (benchmarks/throughput.py's
native/raw). Occlusion flags of the two ray methods are compared on the
rollouts' final observations.
"""

from __future__ import annotations

import dataclasses
import os
import sys
import types
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import tyro
from mujoco import mjx

sys.path.insert(0, str(Path(__file__).resolve().parent))
import throughput as tp  # noqa: E402

import mamujoco_tasks as mt  # noqa: E402
from mamujoco_tasks import coverage  # noqa: E402


@dataclasses.dataclass(frozen=True)
class Args:
    tasks: tuple[str, ...] = ("coverage-5x5-v0", "coverage-5x5-v1")
    """Versioned coverage task ids."""
    batches: tuple[int, ...] = (64, 256)
    steps: int = 10
    """Agent steps per timed call (one jitted `lax.scan`)."""
    repeats: int = 7
    """Timed calls per variant; the fastest counts."""


def _with_mjx_ray(env: coverage.Coverage) -> coverage.Coverage:
    """`env` with its occlusion test cast by `mjx.ray` over the obstacle group."""
    m = env.mj_model
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    ray_model, ray_data = mjx.put_model(m), mjx.put_data(m, d)
    group = tuple(int(g == coverage.OBSTACLE_GROUP) for g in range(mujoco.mjNGROUP))

    def occluded(self, targets):
        ends = jnp.concatenate([targets, jnp.full((targets.shape[0], 1), self.target_height)], -1)
        vec = ends[None, :, :] - self.eye[:, None, :]
        length = jnp.linalg.norm(vec, axis=-1)
        unit = vec / jnp.maximum(length, 1e-6)[..., None]

        def cast(pnt, v):
            return mjx.ray(ray_model, ray_data, pnt, v, geomgroup=group)[0]

        hit = jax.vmap(jax.vmap(cast, in_axes=(None, 0)))(jnp.asarray(self.eye), unit)
        return (hit >= 0) & (hit < length)

    env._occluded = types.MethodType(occluded, env)
    return env


def _physics_only(env, batch: int, steps: int):
    step = jax.vmap(lambda s, a: s.replace(physics=env.backend.step(s.physics, env._ctrl(s, a)[0])))

    def run(states, key):
        def body(s, k):
            return step(s, jax.random.randint(k, (batch, env.num_agents), 0, env.action_size)), None

        return jax.lax.scan(body, states, jax.random.split(key, steps))[0]

    return jax.jit(run)


def _targets_still(env: coverage.Coverage) -> coverage.Coverage:
    env._move_targets = lambda task, key: task
    return env


def _no_occlusion(env: coverage.Coverage) -> coverage.Coverage:
    env._occluded = lambda targets: jnp.zeros((env.num_agents, targets.shape[0]), bool)
    return env


def _host_only(env, states, steps: int):
    """A function stepping the backend's host function `steps` times on numpy
    arrays, as the callback would with zero controls."""
    backend = env.backend
    packed = np.asarray(jax.vmap(backend._pack)(states.physics))
    ctrl = np.zeros((packed.shape[0], env.mj_model.nu), np.float32)

    def run():
        s = packed
        for _ in range(steps):
            s = backend._host_step(s, ctrl)[:, : backend._nstate]
        return s

    run()
    return run


def measure(task: str, batch: int, a: Args) -> None:
    envs = {
        "physics": mt.make(task, backend="native"),
        "step, mjx.ray": _with_mjx_ray(mt.make(task, backend="native")),
        "step": mt.make(task, backend="native"),
        "step, no action check": mt.make(task, backend="native", check_actions=False),
        "step, targets still": _targets_still(mt.make(task, backend="native")),
        "step, no occlusion": _no_occlusion(mt.make(task, backend="native")),
    }
    states = tp._initial_states(task, batch, 0)
    runs = {k: (_physics_only if k == "physics" else tp.scan_steps)(e, batch, a.steps) for k, e in envs.items()}
    raw = tp._raw_limit(envs["step"], states, a.steps, 0)
    host = _host_only(envs["physics"], states, a.steps)
    final = {k: jax.block_until_ready(f(states, jax.random.key(1))) for k, f in runs.items()}
    best = {k: tp.Best() for k in ["raw", "host step, no JAX", *runs]}
    for r in range(a.repeats):
        best["raw"].add(tp.timed(raw))
        best["host step, no JAX"].add(tp.timed(host))
        for k, f in runs.items():
            best[k].add(tp.timed(f, states, jax.random.key(2 + r)))
    same = np.array_equal(np.asarray(final["step, mjx.ray"].obs), np.asarray(final["step"].obs))
    for k, b in best.items():
        ms = b.cpu / a.steps * 1e3
        print(f"| {task} | {batch} | {k} | {ms:.2f} | {best['raw'].cpu / b.cpu:.2f} | {os.getloadavg()[0]:.1f} |")
    print(f"# {task} batch {batch}: final observations of mjx.ray and rays.first_hit identical: {same}")


def main(a: Args) -> None:
    print("# python benchmarks/coverage_occlusion.py " + " ".join(sys.argv[1:]))
    print(f"# {tp.machine()}; {a.steps} agent steps per timed call, best of {a.repeats}")
    print("| task | batch | variant | CPU ms per batched step | raw / variant (CPU) | load 1 min |")
    print("|---|---|---|---|---|---|")
    for task in a.tasks:
        for batch in a.batches:
            measure(task, batch, a)


if __name__ == "__main__":
    main(tyro.cli(Args))
