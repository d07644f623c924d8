"""Training speed: env steps per second of each registered learner's
`iterate` (collection and updates), next to the bare batched env step rate
at the same batch, and peak memory.

    python benchmarks/train_speed.py                                  # every algo, navigation-6 and foraging-10
    python benchmarks/train_speed.py --algos iql --tasks navigation-6 --results benchmarks/RESULTS.md
    python benchmarks/train_speed.py --algos mappo --tasks navigation-6 --overrides epochs=1   # what the epochs cost

Each (algo, task) row runs in its own subprocess, so its peak memory is its
own: `resource.getrusage(RUSAGE_SELF).ru_maxrss` of that process (peak
resident set of the whole process: Python, XLA compilation, buffers), read
at its end. In the child: the learner is built from its default `Config`,
with `--overrides` applied (so the batch is the algorithm's default `num_envs`
unless overridden) on the env train.py
builds (`registry.make(task, backend)`); one jitted `lax.scan` of
`--chunk-steps` env steps of `learner.iterate` is compiled and run until
`--warmup-steps` env steps are behind it (so updates have started). The env
rate is the same scan over the same number of steps of
`wrappers.batched(env, num_envs)` (auto-reset and episode statistics, as
learners collect) with uniform random actions. Training and env chunks are
timed alternately, `--repeats` of each, best of each.
ratio = train / env (the target is >= 0.5). Algorithms or tasks that are
not registered are skipped with a note.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import math
import os
import platform
import resource
import subprocess
import sys
import time

import tyro

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@dataclasses.dataclass(frozen=True)
class Args:
    algos: tuple[str, ...] = ()
    """Algorithms to time; empty: every registered one."""
    tasks: tuple[str, ...] = ("navigation-6", "foraging-10")
    """Tasks to time them on (unregistered ones are skipped)."""
    backend: str = "native"
    """Physics backend of the env."""
    chunk_steps: int = 4000
    """Env steps per timed chunk (rounded up to whole iterations)."""
    warmup_steps: int = 4000
    """Env steps run (after compiling) before timing."""
    repeats: int = 3
    """Timed chunks per row; the best counts."""
    seeds: int = 1
    """Seeds vmapped side by side, as train.py and the experiment presets run
    them; the rates are summed over seeds and the bare env runs at
    num_envs x seeds."""
    overrides: tuple[str, ...] = ()
    """Config fields of every timed algorithm as field=value (Python literals), to
    see what a setting costs; the rows name them."""
    results: str | None = None
    """Append the table, under its own heading, to this markdown file."""
    child: str | None = None
    """Internal: run one 'algo:task' row and print it as JSON."""


def measure(algo: str, task: str, a: Args) -> dict:
    """One row, in this process."""
    import jax

    import algorithms
    from algorithms import common
    from mamujoco_tasks import registry

    env = registry.make(task, backend=a.backend)
    module = algorithms.get(algo)
    learner = module.make_learner(module.Config(**parse_overrides(a.overrides)), env)
    spi, num_envs = learner.steps_per_iteration, learner.config.num_envs
    iters = max(1, math.ceil(a.chunk_steps / spi))
    run_chunk = common.chunk_runner(learner)
    t0 = time.perf_counter()
    runner = jax.jit(jax.vmap(learner.init))(common.seed_keys(list(range(a.seeds)))[0])
    runner, m = run_chunk(runner, iters)
    jax.block_until_ready(m)
    compile_s = time.perf_counter() - t0
    done = iters * spi  # per seed
    while done < a.warmup_steps:
        runner, m = run_chunk(runner, iters)
        jax.block_until_ready(m)
        done += iters * spi
    losses_finite = bool(all(jax.numpy.isfinite(v).all() for k, v in m.items() if "loss" in k))

    # The bare env: the same number of env steps, at the same batch (all seeds'), random actions.
    num_envs *= a.seeds
    steps = max(1, math.ceil(iters * spi * a.seeds / num_envs))
    env_scan, state = bare_env_scan(env, num_envs, steps)
    state, r = env_scan(state, jax.random.key(2))
    jax.block_until_ready(r)

    # Interleaved, so a change in the load of a shared machine hits both alike.
    train_s, env_s = [], []
    for i in range(a.repeats):
        t = time.perf_counter()
        runner, m = run_chunk(runner, iters)
        jax.block_until_ready(m)
        train_s.append(time.perf_counter() - t)
        t = time.perf_counter()
        state, r = env_scan(state, jax.random.key(3 + i))
        jax.block_until_ready(r)
        env_s.append(time.perf_counter() - t)
    train_sps = iters * spi * a.seeds / min(train_s)
    env_sps = steps * num_envs / min(env_s)
    return {
        "algo": label(algo, a),
        "task": task,
        "num_envs": num_envs,
        "seeds": a.seeds,
        "steps_per_iteration": spi,
        "train_sps": train_sps,
        "env_sps": env_sps,
        "ratio": train_sps / env_sps,
        "compile_s": compile_s,
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "losses_finite": losses_finite,
    }


def bare_env_scan(env, num_envs: int, steps: int):
    """`(scan, state)`: a jitted `scan(state, key) -> (state, rewards [steps])`
    of `steps` steps of `num_envs` auto-resetting envs (`wrappers.batched`,
    as learners collect) under uniform random actions, and a reset state."""
    import jax
    import jax.numpy as jnp

    from mamujoco_tasks import wrappers

    benv = wrappers.batched(env, num_envs)

    def body(state, k):
        actions = jax.random.randint(k, (num_envs, env.num_agents), 0, env.action_size, dtype=jnp.int32)
        state = benv.step(state, actions)
        return state, state.reward.sum()

    scan = jax.jit(lambda s, k: jax.lax.scan(body, s, jax.random.split(k, steps)))
    return scan, jax.jit(benv.reset)(jax.random.key(1))


def parse_overrides(overrides: tuple[str, ...]) -> dict:
    import algorithms

    try:
        return algorithms.parse_overrides(overrides)
    except ValueError as e:
        raise SystemExit(f"error: overrides: {e}") from None


def label(algo: str, a: Args) -> str:
    return f"{algo} ({', '.join(a.overrides)})" if a.overrides else algo


def table(rows: list[dict]) -> str:
    cols = [
        "algo",
        "task",
        "seeds",
        "envs (all seeds)",
        "train env steps/s",
        "bare env steps/s",
        "ratio",
        "compile s",
        "peak RSS MiB",
    ]
    lines = ["| " + " | ".join(cols) + " |", "|" + " --- |" * len(cols)]
    for r in rows:
        if "error" in r:
            lines.append(f"| {r['algo']} | {r['task']} | {r['error']} | | | | | | |")
            continue
        lines.append(
            f"| {r['algo']} | {r['task']} | {r['seeds']} | {r['num_envs']} | "
            f"{r['train_sps']:,.0f} | {r['env_sps']:,.0f} | "
            f"{r['ratio']:.2f} | {r['compile_s']:.0f} | {r['peak_rss_mib']:,.0f} |"
        )
    return "\n".join(lines)


def main(a: Args) -> None:
    sys.path.insert(0, ROOT)  # the project's packages, installed or not (the child too)
    if a.child is not None:
        algo, task = a.child.split(":")
        print("ROW " + json.dumps(measure(algo, task, a)), flush=True)
        return
    for name in ("chunk_steps", "repeats", "seeds"):
        if getattr(a, name) < 1:
            raise SystemExit(f"error: {name} must be >= 1, got {getattr(a, name)}")
    parse_overrides(a.overrides)
    import algorithms
    from mamujoco_tasks import registry

    algos = a.algos or tuple(algorithms.ALGORITHMS)
    rows = []
    for task in a.tasks:
        try:
            registry.resolve(task)
        except ValueError:
            print(f"skip {task}: not registered")
            continue
        for algo in algos:
            if algo not in algorithms.ALGORITHMS:
                print(f"skip {algo}: not registered")
                continue
            cmd = [sys.executable, os.path.abspath(__file__), "--child", f"{algo}:{task}"]
            cmd += ["--backend", a.backend, "--chunk-steps", str(a.chunk_steps)]
            cmd += ["--warmup-steps", str(a.warmup_steps), "--repeats", str(a.repeats), "--seeds", str(a.seeds)]
            if a.overrides:
                cmd += ["--overrides", *a.overrides]
            proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
            row = next((json.loads(ln[4:]) for ln in proc.stdout.splitlines() if ln.startswith("ROW ")), None)
            if row is None:
                err = (proc.stderr.strip().splitlines() or ["no output"])[-1]
                row = {"algo": label(algo, a), "task": task, "error": f"failed: {err[:150]}"}
            rows.append(row)
            print(table([row]).splitlines()[-1], flush=True)
    text = table(rows)
    print()
    print(text)
    if a.results is not None:
        cmd = "python benchmarks/train_speed.py " + " ".join(sys.argv[1:])
        when = datetime.date.today().isoformat()
        section = (
            f"\n## Training speed (benchmarks/train_speed.py)\n\n"
            f"`{cmd.strip()}` on {platform.node()} ({os.cpu_count()} CPU threads, {a.backend} backend), {when}.\n"
            f"Env steps/s of `learner.iterate` (collection and updates) of {a.seeds} vmapped seed(s), summed over "
            "seeds, in a jitted `lax.scan`, "
            "best of "
            f"{a.repeats} chunks of about {a.chunk_steps} env steps after {a.warmup_steps} warm-up steps, next to the "
            "bare batched env (auto-reset, episode stats, random actions) at the same batch (the algorithm's "
            "default num_envs times the seeds); ratio = train / env, target >= 0.5. Compile s: init, "
            "compilation and the first chunk. Peak RSS: `ru_maxrss` of the row's own "
            "process (Python, XLA compilation and buffers included).\n\n" + text + "\n"
        )
        with open(a.results, "a") as f:
            f.write(section)
        print(f"appended to {a.results}")


if __name__ == "__main__":
    main(tyro.cli(Args))
