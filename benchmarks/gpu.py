"""MJX on the default JAX device (an accelerator where there is one): env
throughput at large batches, then a short training run through train.py.

    python benchmarks/gpu.py                 # the accelerator run: well under 8 min on one GPU
    python benchmarks/gpu.py --smoke         # tiny sizes, small scenes: checks the script on a CPU

Throughput rows: for each task and batch, `jax.jit` of a `lax.scan` over
`--steps` agent steps of `jax.vmap(env.step)` on the MJX backend with
random valid actions, compiled once (compile time reported apart), best of
`--repeats` calls. env steps/s = batch * steps / seconds; agent-steps/s
multiplies by the agents. Initial states come from the native backend's
reset (the `State` layout is the same on both; it spares an MJX forward
compilation per batch).

Training row: `train.main` with `--backend mjx` on the first task, the
algorithm's learner at `--train-num-envs`, for `--train-steps` env steps,
no checkpoints and one evaluation at the end, four logged chunks; it reports
the wall time (compilation included) and the env steps/s that train.py
logged for its last chunk (collection and updates).

Rows are run in order until `--budget-s` seconds have passed since the start;
the rest are printed as skipped, so the script ends in bounded time even
where compilation is slower than expected (MJX compiles one program per task
and batch shape).
"""

from __future__ import annotations

import csv
import dataclasses
import datetime
import os
import platform
import sys
import tempfile
import time
import traceback

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)  # train.py lives at the repository root

import jax  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import tyro  # noqa: E402

import mamujoco_tasks as mt  # noqa: E402
from mamujoco_tasks import registry  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # throughput.py beside it
import throughput  # noqa: E402


@dataclasses.dataclass(frozen=True)
class Args:
    tasks: tuple[str, ...] = ("navigation-6", "coverage-4x5", "foraging-10")
    """Tasks to measure (the first is also trained on)."""
    batches: tuple[int, ...] = (1024, 4096, 8192)
    """Env batches measured on the first task."""
    other_batches: tuple[int, ...] = (4096,)
    """Env batches measured on the other tasks (each batch is one more compilation)."""
    steps: int = 20
    """Agent steps per timed call (one jitted `lax.scan`)."""
    repeats: int = 3
    """Timed calls per row; the fastest counts."""
    train_algo: str = "iql"
    """Learner of the training row (a key of algorithms.ALGORITHMS); '' for no training row."""
    train_steps: int = 50_000
    """Env steps of the training row."""
    train_num_envs: int = 1024
    """Env batch of the training row."""
    budget_s: float = 420.0
    """Rows start only while less than this many seconds have passed."""
    smoke: bool = False
    """Tiny sizes on the smallest scenes (a CPU check of the script): overrides
    tasks, batches, steps, repeats, the training size and the budget (none)."""
    seed: int = 0


SMOKE = dict(
    tasks=("navigation-2", "coverage-2x1", "foraging-2"),
    batches=(4,),
    other_batches=(4,),
    steps=2,
    repeats=1,
    train_steps=256,
    train_num_envs=8,
    budget_s=float("inf"),  # a check of every row, however slow this CPU is
)


def check(a: Args) -> None:
    if not a.tasks:
        raise ValueError("tasks: expected at least one task id")
    for t in a.tasks:
        registry.resolve(t)  # a ValueError naming the unknown task
    for name in ("batches", "other_batches"):
        if any(b < 1 for b in getattr(a, name)):
            raise ValueError(f"{name}: expected batch sizes >= 1, got {getattr(a, name)}")
    for name in ("steps", "repeats", "train_steps", "train_num_envs"):
        if getattr(a, name) < 1:
            raise ValueError(f"{name}: expected >= 1, got {getattr(a, name)}")


@dataclasses.dataclass
class Row:
    what: str
    task: str
    batch: int | str = ""
    agents: int | str = ""
    compile_s: float = float("nan")
    env_steps_per_s: float = float("nan")
    agent_steps_per_s: float = float("nan")
    note: str = ""


def measure_env(task: str, batch: int, a: Args) -> Row:
    env = mt.make(task, backend="mjx", check_actions=False)
    row = Row("env", registry.resolve(task), batch, env.num_agents)
    native = mt.make(task, backend="native", check_actions=False)
    states = jax.jit(jax.vmap(native.reset))(jax.random.split(jax.random.key(a.seed), batch))
    run = throughput.scan_steps(env, batch, a.steps)
    t0 = time.perf_counter()
    compiled = run.lower(states, jax.random.key(1)).compile()
    states = jax.block_until_ready(compiled(states, jax.random.key(2)))
    row.compile_s = time.perf_counter() - t0  # compilation and the first call
    best = float("inf")
    for r in range(a.repeats):
        t = time.perf_counter()
        states = jax.block_until_ready(compiled(states, jax.random.key(3 + r)))
        best = min(best, time.perf_counter() - t)
    row.env_steps_per_s = batch * a.steps / best
    row.agent_steps_per_s = row.env_steps_per_s * env.num_agents
    failed = int(np.asarray(states.info["physics_failure"]).sum())
    finite = bool(np.all(np.isfinite(np.asarray(states.obs))))
    row.note = f"{env.n_substeps} physics steps per env step" + (f"; {failed} physics failures" if failed else "")
    if not finite:
        row.note += "; non-finite obs"
    return row


def _logged_rates(run_dir: str, tag: str = "time/env_steps_per_s") -> list[float]:
    """The values of the scalar `tag` that train.py logged to TensorBoard, in
    order (read from the event files' length-prefixed records)."""
    import struct

    from tensorboardX.proto import event_pb2

    out = []
    for name in sorted(os.listdir(run_dir)):
        if not name.startswith("events.out.tfevents"):
            continue
        with open(os.path.join(run_dir, name), "rb") as f:
            while header := f.read(12):
                (length,) = struct.unpack("<Q", header[:8])
                event = event_pb2.Event.FromString(f.read(length))
                f.read(4)  # the record's checksum
                out += [v.simple_value for v in event.summary.value if v.tag == tag]
    return out


def measure_training(task: str, a: Args) -> Row:
    import train

    row = Row(f"train {a.train_algo}", registry.resolve(task), a.train_num_envs)
    with tempfile.TemporaryDirectory() as runs:
        cfg = train.TrainConfig(
            task=task,
            algo=a.train_algo,
            seed=a.seed,
            total_steps=a.train_steps,
            backend="mjx",
            num_envs=a.train_num_envs,
            eval_every=0,
            eval_episodes=4,
            checkpoint_every=0,
            log_every=max(a.train_steps // 4, a.train_num_envs),
            run_name="gpu_bench",
            runs_dir=runs,
            progress=False,
        )
        t0 = time.perf_counter()
        result = train.main(cfg)
        wall = time.perf_counter() - t0
        with open(os.path.join(result.run_dir, "train.csv")) as f:
            rows = list(csv.DictReader(f))
        rate = _logged_rates(result.run_dir)
    steps = int(rows[-1]["step"]) if rows else a.train_steps
    row.agents = mt.make(task, backend="native").num_agents
    # The first chunk includes compilation; the last one is the training rate.
    row.env_steps_per_s = rate[-1] if len(rate) > 1 else float("nan")
    row.agent_steps_per_s = row.env_steps_per_s * row.agents
    ret = result.eval["eval/return"].mean() if result.eval else float("nan")
    row.note = f"{steps} env steps in {wall:.0f} s wall (compilation included); greedy eval return {ret:.1f}"
    return row


HEADER = "| what | task | batch | agents | compile s | env steps/s | agent-steps/s | note |"


def _fmt(x: float) -> str:
    return "" if x != x else f"{x:,.0f}" if x >= 100 else f"{x:,.1f}"


def format_row(r: Row) -> str:
    cells = [r.what, r.task, str(r.batch), str(r.agents), _fmt(r.compile_s)]
    cells += [_fmt(r.env_steps_per_s), _fmt(r.agent_steps_per_s), r.note]
    return "| " + " | ".join(cells) + " |"


def plan(a: Args):
    """(label, thunk) of each row, in order."""
    first, *others = a.tasks
    for b in a.batches:
        yield f"env {first} {b}", lambda b=b: measure_env(first, b, a)
    for t in others:
        for b in a.other_batches:
            yield f"env {t} {b}", lambda t=t, b=b: measure_env(t, b, a)
    if a.train_algo:
        yield f"train {a.train_algo} {first}", lambda: measure_training(first, a)


def main(a: Args) -> list[Row]:
    if a.smoke:
        a = dataclasses.replace(a, **SMOKE)
    check(a)
    dev = jax.devices()[0]
    started = time.perf_counter()
    print(f"# python benchmarks/gpu.py {' '.join(sys.argv[1:])}")
    print(
        f"# {datetime.datetime.now():%Y-%m-%d %H:%M}  {platform.node() or 'host'}: {dev.platform} "
        f"{getattr(dev, 'device_kind', '')}, {len(jax.devices())} device(s), {os.cpu_count()} CPU cores, "
        f"jax {jax.__version__}, mujoco {mujoco.__version__}; load average {os.getloadavg()[0]:.1f}"
    )
    print(f"# {a.steps} agent steps per timed call, best of {a.repeats}; budget {a.budget_s:.0f} s")
    print(HEADER)
    print("|" + "---|" * (HEADER.count("|") - 1))
    table = []
    for label, thunk in plan(a):
        elapsed = time.perf_counter() - started
        if elapsed > a.budget_s:
            row = Row(label.split()[0], label.split()[1], note=f"skipped: {elapsed:.0f} s > budget {a.budget_s:.0f} s")
        else:
            try:
                row = thunk()
            except Exception as e:  # one failing row must not hide the others
                traceback.print_exc(file=sys.stderr)
                row = Row(label.split()[0], label.split()[1], note=f"could not run: {type(e).__name__}: {e}"[:200])
        table.append(row)
        print(format_row(row), flush=True)
    print(f"# total {time.perf_counter() - started:.0f} s; load average at end {os.getloadavg()[0]:.1f}")
    return table


if __name__ == "__main__":
    main(tyro.cli(Args))
