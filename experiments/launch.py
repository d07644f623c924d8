"""The runs of a preset's grid, on this machine or as Ray tasks.

One `RunSpec` is one (task, variant) `train.py` run with the preset's seeds
vmapped side by side. `execute(spec)` trains it (or resumes it from its
checkpoint when its run directory already holds one), reads its
evaluation curve from its `eval.csv`, and for the update-time measure
times its update step; it never raises: a run that cannot be made or fails
comes back as an `Outcome` whose status says why ("missing", "not defined
for this task", "not run: ...", "failed: ..."), so the rest of the grid
goes on.

`run_grid` skips runs whose rows are already saved, runs the rest one after
another here (`launcher="local"`) or as Ray tasks (`launcher="ray"`: a
local Ray by default, an existing cluster with `address`), saves each
finished run's rows at once (`results/<preset>/runs/<run>.csv`, written
to a temporary name and renamed, so a killed grid leaves no half file),
and prints the grid's progress.

On a cluster every node needs the project installed at the driver's path
(`pip install -e ".[experiments]"`); run directories and their checkpoints
live under `runs_dir` on the node that ran them, so put `runs_dir` on a
shared filesystem for a killed run to resume on another node. Rows come
back to the driver, which writes the results.
"""

from __future__ import annotations

import csv
import dataclasses
import os
import shutil
import sys
import time
import traceback
from collections.abc import Callable, Sequence
from typing import Any

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

import algorithms  # noqa: E402
import train  # noqa: E402
from algorithms import common  # noqa: E402
from experiments import update_time  # noqa: E402
from experiments.presets import Measure, Variant  # noqa: E402
from mamujoco_tasks import registry  # noqa: E402

SUBTASK_INTERFACE = ("num_subtasks", "subtask_obs", "intrinsic_reward", "subtask_done")
"""What a hierarchical learner needs of a task."""
NEEDS_SUBTASKS = ("hitmac",)
"""Algorithms defined only for tasks with the sub-task interface."""
DONE = "done"
UPDATE_COLUMN = "update_s_per_1000_steps"


@dataclasses.dataclass(frozen=True)
class RunSpec:
    preset: str
    task: str
    """The versioned task id (`registry.resolve` of the preset's name)."""
    variant: Variant
    steps: int
    seeds: tuple[int, ...]
    measure: Measure
    task_overrides: tuple[str, ...]
    eval_every: int
    eval_episodes: int
    checkpoint_every: int
    log_every: int
    runs_dir: str
    num_cpus: float = 1.0
    """CPUs the run declares to Ray."""
    num_gpus: float = 0.0
    """GPUs the run declares to Ray."""
    progress: bool = False
    """train.py's progress bar (off under Ray: the grid prints its own progress)."""

    @property
    def run_name(self) -> str:
        seeds = "-".join(map(str, self.seeds))
        return f"{self.preset}__{self.task}__{self.variant.label}__{self.steps}__s{seeds}"

    @property
    def run_dir(self) -> str:
        return os.path.join(self.runs_dir, self.run_name)


@dataclasses.dataclass
class Outcome:
    spec: RunSpec
    status: str
    rows: list[dict[str, Any]]
    """Evaluation-curve rows (see `curve_rows`); empty unless status is "done"."""
    update_rows: list[dict[str, Any]]
    """Per seed: `update_s_per_1000_steps` (update-time measure only)."""
    error: str = ""
    """The traceback of a failed run."""
    seconds: float = 0.0


def make_specs(
    preset_name: str,
    preset,
    steps: int,
    seeds: tuple[int, ...],
    runs_dir: str,
    num_cpus: float = 1.0,
    num_gpus: float = 0.0,
    progress: bool = False,
    tasks: tuple[str, ...] | None = None,
) -> list[RunSpec]:
    """One RunSpec per (task, variant); `tasks` default to all of the preset's."""
    every = max(steps // preset.eval_points, 1)
    return [
        RunSpec(
            preset=preset_name,
            task=registry.resolve(task),
            variant=v,
            steps=steps,
            seeds=tuple(seeds),
            measure=preset.measure,
            task_overrides=preset.task_overrides,
            eval_every=every,
            eval_episodes=preset.eval_episodes,
            checkpoint_every=max(steps // 10, 1),
            log_every=every,
            runs_dir=runs_dir,
            num_cpus=num_cpus,
            num_gpus=num_gpus,
            progress=progress,
        )
        for task in (preset.tasks if tasks is None else tasks)
        for v in preset.variants
    ]


def precheck(spec: RunSpec) -> str | None:
    """The status of a run that cannot be made, or None."""
    v = spec.variant
    if v.algo in NEEDS_SUBTASKS:
        cls = registry.TASKS[spec.task].func
        if not all(hasattr(cls, a) for a in SUBTASK_INTERFACE):
            return "not defined for this task"
    if v.algo not in algorithms.ALGORITHMS:
        return "missing"
    try:
        module = algorithms.get(v.algo)
    except ImportError as e:  # registered while its module is being written
        return f"missing: {type(e).__name__}: {e}"
    if spec.measure == "update_time" and v.algo not in update_time.UPDATE_STEPS:
        return f"not run: no update step known for {v.algo} (experiments/update_time.py, UPDATE_STEPS)"
    fields = {f.name for f in dataclasses.fields(module.Config)}
    absent = [k for k, _ in v.overrides if k not in fields]
    if absent:
        return f"missing: {v.algo}.Config has no field {', '.join(map(repr, absent))}"
    return None


def _train_config(spec: RunSpec) -> train.TrainConfig:
    return train.TrainConfig(
        task=spec.task,
        algo=spec.variant.algo,
        seeds=spec.seeds,
        total_steps=spec.steps,
        runs_dir=spec.runs_dir,
        run_name=spec.run_name,
        eval_every=spec.eval_every,
        eval_episodes=spec.eval_episodes,
        checkpoint_every=spec.checkpoint_every,
        log_every=spec.log_every,
        progress=spec.progress,
        task_overrides=spec.task_overrides,
    )


def _setup(spec: RunSpec) -> train.Setup:
    """A fresh run, or the run directory's own run resumed from its newest
    intact checkpoint. A directory without a checkpoint (killed before its
    first) is started again; one holding another config is an error."""
    cfg = _train_config(spec)
    algo_cfg = algorithms.get(spec.variant.algo).Config(**dict(spec.variant.overrides))
    if os.path.isfile(os.path.join(spec.run_dir, "config.json")):
        saved, saved_algo = train.load_config(spec.run_dir)
        want_cfg, _, want_algo, _, _ = train.build(cfg, algo_cfg)  # resolved as config.json holds them
        # A budget may grow; a run resumed before holds its own directory in `resume`.
        same = dataclasses.replace(saved, progress=cfg.progress, total_steps=cfg.total_steps, resume=cfg.resume)
        if same != want_cfg or saved_algo != want_algo:
            raise ValueError(f"{spec.run_dir} holds a run of another config; move it away to run this one")
        if train.has_checkpoint(spec.run_dir):
            print(f"resuming {spec.run_dir}", flush=True)
            return train.setup(train.TrainConfig(resume=spec.run_dir, total_steps=spec.steps, progress=spec.progress))
        shutil.rmtree(spec.run_dir)
    return train.setup(cfg, algo_cfg)


def execute(spec: RunSpec) -> Outcome:
    """Trains (or resumes) one run and collects its rows; never raises."""
    t0 = time.perf_counter()
    common.drop_late_checkpoint_reads()  # in the process that runs it: a Ray worker's or ours

    def outcome(status, rows=(), update_rows=(), error=""):
        return Outcome(spec, status, list(rows), list(update_rows), error, time.perf_counter() - t0)

    status = precheck(spec)
    if status is not None:
        return outcome(status)
    try:
        s = _setup(spec)
    except ValueError as e:  # a task/algorithm mismatch, a config error
        return outcome(f"not run: {e}")
    except Exception as e:
        return outcome(f"failed: {type(e).__name__}: {e}", error=traceback.format_exc())
    try:
        try:
            result = train.run(s)
        except common.DamagedCheckpointError as e:
            print(f"{e}; starting {spec.run_dir} again", file=sys.stderr, flush=True)
            shutil.rmtree(spec.run_dir)
            result = train.run(_setup(spec))
        rows = curve_rows(spec, result.run_dir, result.learner.env)
        update_rows = []
        if spec.measure == "update_time":
            times = update_time.per_seed(spec.variant.algo, result.learner, result.runner, spec.seeds)
            load = os.getloadavg()[0]  # wall-clock timings move with the machine's load: keep it beside them
            update_rows = [
                {**_keys(spec), "seed": s, UPDATE_COLUMN: t, "load_1min": load} for s, t in zip(spec.seeds, times)
            ]
        return outcome(DONE, rows, update_rows)
    except Exception as e:
        return outcome(f"failed: {type(e).__name__}: {e}", error=traceback.format_exc())


def _keys(spec: RunSpec) -> dict[str, Any]:
    return {"preset": spec.preset, "task": spec.task, "algo": spec.variant.label, "base_algo": spec.variant.algo}


def measure_value(values: dict[str, float], measure: Measure, episode_length: int) -> float:
    """The preset's measure from one evaluation's metrics (keys as in
    `common.evaluate`: "return", "<metric>/sum", ...)."""
    if measure in ("return", "update_time"):
        return float(values["return"])
    if measure == "food_per_100":
        if "food_collected/sum" not in values:
            raise KeyError(f"food_per_100: no food_collected/sum in the evaluation metrics {sorted(values)}")
        return float(values["food_collected/sum"]) * 100.0 / episode_length
    raise ValueError(f"measure: expected return, food_per_100 or update_time, got {measure!r}")


def curve_rows(spec: RunSpec, run_dir: str, env) -> list[dict[str, Any]]:
    """One row per (seed, evaluation) of the run's eval.csv: the run's keys,
    seed, env step, the greedy return, the preset's measure, episode length,
    agent count, and every evaluation metric. Raises if the run's last
    evaluation is not at its full budget (an unfinished run)."""
    length = env.config.episode_length
    with open(os.path.join(run_dir, "eval.csv"), newline="") as f:
        raw = list(csv.DictReader(f))
    rows = []
    for r in raw:
        values = {k[len("eval/") :]: float(v) for k, v in r.items() if k.startswith("eval/") and v != ""}
        rows.append(
            {
                **_keys(spec),
                "seed": int(r["seed"]),
                "step": int(r["step"]),
                "return": values["return"],
                "measure": measure_value(values, spec.measure, length),
                "episode_length": length,
                "num_agents": env.num_agents,
                **{k: v for k, v in values.items() if k != "return"},
            }
        )
    last = max((r["step"] for r in rows), default=0)
    if last < spec.steps or {r["seed"] for r in rows if r["step"] == last} != set(spec.seeds):
        raise RuntimeError(f"{run_dir}: eval.csv ends at step {last} (budget {spec.steps}); the run is unfinished")
    return rows


# -- results on disk -----------------------------------------------------------


def write_csv(path: str, rows: Sequence[dict[str, Any]]) -> None:
    """Writes `rows` (their union of columns, first-seen order) to `path`
    through a temporary file and a rename: the file is whole or absent."""
    columns: dict[str, None] = {}
    for r in rows:
        columns.update(dict.fromkeys(r))
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = f"{path}.tmp-{os.getpid()}"
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(columns))
        w.writeheader()
        w.writerows(rows)
    os.replace(tmp, path)


def read_csv(path: str) -> list[dict[str, Any]]:
    def parse(v):
        for t in (int, float):
            try:
                return t(v)
            except ValueError:
                pass
        return v

    with open(path, newline="") as f:
        return [{k: parse(v) for k, v in r.items() if v != ""} for r in csv.DictReader(f)]


def _run_files(results_dir: str, spec: RunSpec) -> tuple[str, str]:
    base = os.path.join(results_dir, "runs", spec.run_name)
    return base + ".csv", base + ".update.csv"


def save_outcome(results_dir: str, o: Outcome) -> None:
    """A finished run's rows (update times first: the curve file marks it done)."""
    curves, updates = _run_files(results_dir, o.spec)
    if o.update_rows:
        write_csv(updates, o.update_rows)
    write_csv(curves, o.rows)


def load_finished(results_dir: str, spec: RunSpec) -> Outcome | None:
    curves, updates = _run_files(results_dir, spec)
    if not os.path.isfile(curves):
        return None
    update_rows = []
    if spec.measure == "update_time":
        if not os.path.isfile(updates):
            return None
        update_rows = read_csv(updates)
    return Outcome(spec, DONE, read_csv(curves), update_rows)


# -- the grid ------------------------------------------------------------------


def run_grid(
    specs: Sequence[RunSpec],
    results_dir: str,
    launcher: str = "local",
    address: str | None = None,
    ray_num_cpus: int | None = None,
    log: Callable[[str], None] = print,
) -> list[Outcome]:
    """Every spec's Outcome, in spec order; see the module docstring."""
    if launcher not in ("local", "ray"):
        raise ValueError(f"launcher: expected local or ray, got {launcher!r}")
    outcomes: dict[int, Outcome] = {}
    todo = []
    for i, spec in enumerate(specs):
        done = load_finished(results_dir, spec)
        status = None if done else precheck(spec)
        if done is not None:
            outcomes[i] = done
        elif status is not None:
            outcomes[i] = Outcome(spec, status, [], [])
        else:
            todo.append(i)
    n = len(specs)
    for o in outcomes.values():
        what = "finished before, skipped" if o.status == DONE else o.status
        log(f"[{len(outcomes)}/{n} known] {o.spec.task} {o.spec.variant.label}: {what}")

    def finish(i: int, o: Outcome) -> None:
        outcomes[i] = o
        if o.status == DONE:
            save_outcome(results_dir, o)
        line = f"[{len(outcomes)}/{n}] {o.spec.task} {o.spec.variant.label}: {o.status} ({o.seconds:.0f} s)"
        log(line)
        if o.error:
            log(o.error)

    if launcher == "local":
        for k, i in enumerate(todo):
            spec = specs[i]
            log(f"[{len(outcomes)}/{n}] running {spec.task} {spec.variant.label} ({k + 1} of {len(todo)} to run)")
            finish(i, execute(specs[i]))
    elif todo:
        _run_ray([specs[i] for i in todo], todo, address, ray_num_cpus, finish, log)
    return [outcomes[i] for i in range(n)]


def _run_ray(specs, indices, address, num_cpus, finish, log) -> None:
    try:
        import ray
    except ImportError as e:
        raise RuntimeError('--launcher ray needs ray: pip install -e ".[experiments]"') from e
    env_vars = {k: os.environ[k] for k in ("MUJOCO_GL", "XLA_FLAGS", "JAX_PLATFORMS") if k in os.environ}
    env_vars["PYTHONPATH"] = os.pathsep.join(p for p in (ROOT, os.environ.get("PYTHONPATH")) if p)
    started = not ray.is_initialized()
    if started:
        # A local Ray binds to loopback: its processes talk to nothing beyond this machine.
        local = {"num_cpus": num_cpus, "_node_ip_address": "127.0.0.1"} if address is None else {}
        ray.init(
            address=address,
            runtime_env={"env_vars": env_vars},
            include_dashboard=False,
            log_to_driver=True,
            **local,
        )
    log(f"ray: {ray.cluster_resources()}")
    remote = ray.remote(max_retries=0)(execute)
    pending = {
        remote.options(num_cpus=s.num_cpus, num_gpus=s.num_gpus).remote(s): (i, s) for i, s in zip(indices, specs)
    }
    try:
        while pending:
            (ref,), _ = ray.wait(list(pending), num_returns=1)
            i, spec = pending.pop(ref)
            try:
                o = ray.get(ref)
            except Exception as e:  # the worker died (memory, a signal): this run fails, the grid goes on
                o = Outcome(spec, f"failed: {type(e).__name__}: {str(e).splitlines()[0]}", [], [], str(e))
            finish(i, o)
    finally:
        if started:
            ray.shutdown()
