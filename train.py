"""Train a learner on a task, seeds side by side.

    python train.py --task navigation-6 --algo hmaac --seed 0 --total-steps 1000000
    python train.py --task navigation-2 --algo iql --seeds 0 1 2 --algo-config.lr 3e-4
    python train.py --resume runs/<name>            # continue a killed run
    python train.py --algo qmix --help              # every hyper-parameter of qmix

The loop (after PureJaxRL, cut into chunks so the host can log, evaluate and
checkpoint): `learner = module.make_learner(algo_config, env)`, one runner
per seed from `jax.vmap(learner.init)`, then chunk after chunk of
`learner.iterate` in one compiled loop, vmapped over seeds (one program for
every chunk, the last and shorter one too). Chunk boundaries sit at
multiples of `iterations_per_chunk` (from `log_every`), evaluations and
checkpoints happen only there, so a resumed run retraces the same chunks as
one that was never stopped and ends with the same runner.

Written under `runs/<name>/`: `config.json` (both configs, resolved, and
the Python, library and platform versions the run started under),
`train.csv` and `eval.csv` (one row per seed per chunk / evaluation),
TensorBoard events (means over seeds), and `checkpoints/` (orbax). For a
learner with the optional method `roles(runner) -> [A] int32` (the role of
each agent; R-PS has it), also `roles.csv`: step, seed, agent_0 ..
agent_{A-1}, one row per seed per chunk, the roles in use at that step.
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import glob
import importlib.metadata
import json
import math
import os
import platform
import sys
import time
import typing
from typing import Annotated, Any, Literal, NamedTuple

import jax
import numpy as np
import tyro

import algorithms
from algorithms import common
from mamujoco_tasks import registry


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    task: str = "navigation-6"
    """Task id (e.g. navigation-6, navigation-6-v0); see mamujoco_tasks.registered_tasks()."""
    algo: str = "iql"
    """Algorithm, a key of algorithms.ALGORITHMS; its own settings are --algo-config.*."""
    seed: int = 0
    """Seed of a single-seed run (ignored when `seeds` is given)."""
    seeds: tuple[int, ...] = ()
    """Seeds trained side by side in one vmapped run; empty means (seed,)."""
    total_steps: int = 1_000_000
    """Env steps per seed (summed over the env batch); rounded up to whole iterations."""
    backend: Literal["auto", "native", "mjx"] = "auto"
    """Physics backend: native (MuJoCo C on CPU threads), mjx (pure JAX), or auto
    (native on CPU, mjx on an accelerator; saved resolved)."""
    num_envs: int | None = None
    """Env batch per seed; replaces the algorithm's `num_envs` when given."""
    eval_every: int = 50_000
    """Env steps between greedy evaluations (at the next chunk boundary); 0: only at the end."""
    eval_episodes: int = 10
    """Episodes per greedy evaluation, run as one batch."""
    checkpoint_every: int = 100_000
    """Env steps between checkpoints (at the next chunk boundary); 0: only at the end."""
    log_every: int = 10_000
    """Env steps per chunk: one run of the compiled loop, one log row and one progress-bar update each."""
    run_name: str | None = None
    """Run directory name under `runs_dir`; default <task>__<algo>__s<seeds>__<time>."""
    runs_dir: str = "runs"
    """Parent directory of run directories."""
    resume: str | None = None
    """A run directory to continue from its last checkpoint, with its saved config
    (only --total-steps may be changed)."""
    devices: int = 1
    """Devices to shard the env batch over (a 1-D mesh); num_envs must divide by it."""
    progress: bool = True
    """Show a progress bar."""
    task_overrides: tuple[str, ...] = ()
    """Task config overrides as `field=value` (value parsed as JSON, else a
    string), e.g. `episode_length=100`; applied to training and evaluation envs
    alike, saved in config.json and kept on resume."""


def _check(ok: bool, msg: str) -> None:
    if not ok:
        raise ValueError(msg)


def validate(cfg: TrainConfig) -> None:
    """Checks every setting that needs no env, with errors naming the field."""
    _check(cfg.total_steps >= 1, f"total_steps must be >= 1, got {cfg.total_steps}")
    _check(cfg.num_envs is None or cfg.num_envs >= 1, f"num_envs must be >= 1, got {cfg.num_envs}")
    _check(cfg.eval_every >= 0, f"eval_every must be >= 0, got {cfg.eval_every}")
    _check(cfg.eval_episodes >= 1, f"eval_episodes must be >= 1, got {cfg.eval_episodes}")
    _check(cfg.checkpoint_every >= 0, f"checkpoint_every must be >= 0, got {cfg.checkpoint_every}")
    _check(cfg.log_every >= 1, f"log_every must be >= 1, got {cfg.log_every}")
    _check(cfg.devices >= 1, f"devices must be >= 1, got {cfg.devices}")
    _check(cfg.backend in ("auto", "native", "mjx"), f"backend must be auto, native or mjx, got {cfg.backend!r}")
    seeds = run_seeds(cfg)
    _check(all(s >= 0 for s in seeds), f"seeds must be >= 0, got {seeds}")
    _check(len(set(seeds)) == len(seeds), f"seeds must be distinct, got {seeds}")
    if cfg.num_envs is not None:
        _check(
            cfg.num_envs % cfg.devices == 0,
            f"num_envs ({cfg.num_envs}) must be divisible by devices ({cfg.devices})",
        )
    registry.resolve(cfg.task)
    parse_task_overrides(cfg.task_overrides)
    algorithms.get(cfg.algo)


def parse_task_overrides(items: tuple[str, ...]) -> tuple[tuple[str, Any], ...]:
    """`("episode_length=100",)` -> `(("episode_length", 100),)`, sorted by
    field; the fields themselves are checked by `registry.make` (a nested
    config as a JSON object of the fields to change: `scales={"collision": 2}`)."""
    out = {}
    for item in items:
        name, sep, raw = item.partition("=")
        _check(bool(sep) and bool(name), f"task_overrides: expected field=value, got {item!r}")
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        out[name] = value
    return tuple(sorted(out.items()))


def run_seeds(cfg: TrainConfig) -> tuple[int, ...]:
    return tuple(cfg.seeds) or (cfg.seed,)


class Schedule(NamedTuple):
    """Iteration counts that follow from the configs (computed once, here)."""

    steps_per_iteration: int
    total_iterations: int
    iterations_per_chunk: int

    def chunk_end(self, iteration: int) -> int:
        """End of the chunk starting at `iteration`: the next multiple of
        `iterations_per_chunk`, so boundaries depend on nothing but the counter."""
        return min((iteration // self.iterations_per_chunk + 1) * self.iterations_per_chunk, self.total_iterations)

    def steps(self, iteration: int) -> int:
        return iteration * self.steps_per_iteration


def make_schedule(cfg: TrainConfig, steps_per_iteration: int) -> Schedule:
    return Schedule(
        steps_per_iteration=steps_per_iteration,
        total_iterations=math.ceil(cfg.total_steps / steps_per_iteration),
        iterations_per_chunk=max(1, math.ceil(cfg.log_every / steps_per_iteration)),
    )


def _crossed(before: int, after: int, every: int) -> bool:
    return every > 0 and after // every > before // every


# -- configs on the command line and on disk ---------------------------------


def _pre_parse(argv: list[str], flag: str) -> str | None:
    """The value of `--flag v` or `--flag=v` in argv, before tyro sees it."""
    for i, a in enumerate(argv):
        if a == flag and i + 1 < len(argv):
            return argv[i + 1]
        if a.startswith(flag + "="):
            return a.split("=", 1)[1]
    return None


def parse(argv: list[str]) -> tuple[TrainConfig, Any]:
    """`(TrainConfig, algorithm Config)` from the command line: `--algo` is
    read first (from the saved config with `--resume`), then tyro builds both
    dataclasses, the algorithm's fields as `--algo-config.<field>`."""
    algo = _pre_parse(argv, "--algo") or TrainConfig.algo
    resume = _pre_parse(argv, "--resume")
    if resume is not None:
        algo = load_config(resume)[0].algo
    config_cls = algorithms.get(algo).Config
    args_cls = dataclasses.make_dataclass(
        "Args",
        [
            ("train", Annotated[TrainConfig, tyro.conf.arg(name="")], dataclasses.field(default=TrainConfig())),
            ("algo_config", config_cls, dataclasses.field(default=config_cls())),
        ],
        frozen=True,
    )
    args = tyro.cli(args_cls, args=argv, description=__doc__.split("\n\n")[0])
    return args.train, args.algo_config


def _from_json(cls, data: dict) -> Any:
    """Rebuilds a (possibly nested) frozen dataclass from its `asdict` JSON."""
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name not in data:
            continue
        v, hint = data[f.name], hints[f.name]
        if dataclasses.is_dataclass(hint) and isinstance(v, dict):
            v = _from_json(hint, v)
        elif isinstance(v, list):
            v = _to_tuple(v)
        kwargs[f.name] = v
    return cls(**kwargs)


def _to_tuple(v):
    return tuple(_to_tuple(x) for x in v) if isinstance(v, list) else v


SOFTWARE = ("jax", "jaxlib", "mujoco", "mujoco-mjx", "flax", "optax", "numpy")
"""The distributions whose versions a run records: its numbers reproduce bit for bit only
under the same ones (and the same CPU); under others, only in distribution."""


def software() -> dict[str, str]:
    """Python, the versions of `SOFTWARE`, and the platform, as config.json records them."""
    out = {"python": platform.python_version()}
    for name in SOFTWARE:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = "not installed"
    out["platform"] = f"{platform.system()} {platform.machine()}"
    out["jax_backend"] = jax.default_backend()
    return out


def save_config(run_dir: str, cfg: TrainConfig, algo_cfg: Any, schedule: Schedule) -> None:
    """Writes config.json. A resumed run keeps the software its run started under and
    appends what each resumption ran under when that differs, with a warning: the run
    then continues, but not bit-identically to one that was never stopped."""
    path = os.path.join(run_dir, "config.json")
    now = software()
    started, resumed = now, []
    if cfg.resume is not None and os.path.isfile(path):
        with open(path) as f:
            saved = json.load(f)
        started, resumed = saved.get("software", now), saved.get("software_resumed", [])
        changed = {k: (started.get(k), v) for k, v in now.items() if started.get(k) != v}
        if changed:
            resumed = [*resumed, now]
            what = ", ".join(f"{k} {a} -> {b}" for k, (a, b) in changed.items())
            print(
                f"warning: resuming under other software than the run started with ({what}); "
                "it continues, but not bit-identically to an uninterrupted run",
                file=sys.stderr,
            )
    data = {
        "train": dataclasses.asdict(cfg),
        "algo_config": dataclasses.asdict(algo_cfg),
        "derived": schedule._asdict(),
        "software": started,
    }
    if resumed:
        data["software_resumed"] = resumed
    with open(path, "w") as f:
        json.dump(data, f, indent=2)


def load_config(run_dir: str) -> tuple[TrainConfig, Any]:
    """`(TrainConfig, algorithm Config)` saved in `run_dir/config.json`."""
    path = os.path.join(run_dir, "config.json")
    if not os.path.isfile(path):
        raise ValueError(f"resume/checkpoint: {run_dir!r} is not a run directory (no config.json)")
    with open(path) as f:
        data = json.load(f)
    cfg = _from_json(TrainConfig, data["train"])
    return cfg, _from_json(algorithms.get(cfg.algo).Config, data["algo_config"])


def _resumed_configs(cfg: TrainConfig, algo_cfg: Any) -> tuple[TrainConfig, Any]:
    """The saved configs of `cfg.resume`, with `total_steps` from `cfg` when set.
    Any other setting given (different from its default) must match the saved one."""
    saved, saved_algo = load_config(cfg.resume)
    default = TrainConfig()
    for f in dataclasses.fields(TrainConfig):
        if f.name in ("resume", "total_steps", "progress"):
            continue
        given, was = getattr(cfg, f.name), getattr(saved, f.name)
        _check(
            given == getattr(default, f.name) or given == was,
            f"{f.name}: --resume continues the saved config ({f.name}={was!r}); got {given!r}",
        )
    if algo_cfg is not None and algo_cfg != type(saved_algo)():
        _check(algo_cfg == saved_algo, "algo_config: --resume continues the saved algorithm config")
    total = cfg.total_steps if cfg.total_steps != default.total_steps else saved.total_steps
    return dataclasses.replace(saved, resume=cfg.resume, total_steps=total, progress=cfg.progress), saved_algo


# -- logs --------------------------------------------------------------------


class RunLog:
    """CSV rows per seed and TensorBoard scalars (means over seeds). On resume,
    rows and events after the restored step are dropped first."""

    def __init__(self, run_dir: str, restored_step: int | None):
        from tensorboardX import SummaryWriter

        self.run_dir = run_dir
        self.files: dict[str, tuple[Any, csv.DictWriter]] = {}
        for name in ("train", "eval", "roles"):
            if restored_step is not None:
                _truncate_csv(os.path.join(run_dir, f"{name}.csv"), restored_step)
        purge = None if restored_step is None else restored_step + 1
        self.tb = SummaryWriter(run_dir, purge_step=purge)

    def write(self, name: str, step: int, rows: list[dict[str, float]], extra: dict[str, float] = ()) -> None:
        self.write_csv(name, step, rows)
        for k in rows[0]:
            if k != "seed":
                self.tb.add_scalar(k, float(np.mean([r[k] for r in rows])), step)
        for k, v in dict(extra).items():
            self.tb.add_scalar(k, v, step)
        self.tb.flush()

    def write_csv(self, name: str, step: int, rows: list[dict[str, Any]]) -> None:
        """Rows of `name.csv` only (no TensorBoard: a mean role over seeds means nothing)."""
        path = os.path.join(self.run_dir, f"{name}.csv")
        if name not in self.files:
            fields = ["step", *rows[0]]
            exists = os.path.isfile(path) and os.path.getsize(path) > 0
            if exists:
                with open(path) as f:
                    fields = next(csv.reader(f))
            fh = open(path, "a", newline="")
            writer = csv.DictWriter(fh, fieldnames=fields, extrasaction="ignore")
            if not exists:
                writer.writeheader()
            self.files[name] = (fh, writer)
        fh, writer = self.files[name]
        for row in rows:
            writer.writerow({"step": step, **row})
        fh.flush()

    def close(self) -> None:
        for fh, _ in self.files.values():
            fh.close()
        self.tb.close()


def _truncate_csv(path: str, step: int) -> None:
    if not os.path.isfile(path):
        return
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    if not rows:
        return
    keep = [rows[0]] + [r for r in rows[1:] if int(r[0]) <= step]
    with open(path, "w", newline="") as f:
        csv.writer(f).writerows(keep)


def _per_seed_rows(seeds, values: dict[str, np.ndarray]) -> list[dict[str, float]]:
    return [{"seed": s, **{k: float(v[i]) for k, v in values.items()}} for i, s in enumerate(seeds)]


def _role_row(seed: int, roles: np.ndarray) -> dict[str, int]:
    return {"seed": seed, **{f"agent_{i}": int(r) for i, r in enumerate(roles)}}


# -- the loop ----------------------------------------------------------------


class TrainResult(NamedTuple):
    run_dir: str
    learner: Any
    runner: Any  # seed-vmapped: leading [S] axis
    iteration: int
    eval: dict[str, np.ndarray] | None  # last evaluation, per seed (mean over episodes)


def build(cfg: TrainConfig, algo_cfg: Any):
    """`(cfg, module, algo_cfg, env, learner)`, the configs resolved (backend,
    num_envs), with every config error raised here."""
    validate(cfg)
    if cfg.backend == "auto":
        cfg = dataclasses.replace(cfg, backend=registry.default_backend())
    module = algorithms.get(cfg.algo)
    if algo_cfg is None:
        algo_cfg = module.Config()
    _check(
        isinstance(algo_cfg, module.Config), f"algo_config: expected {cfg.algo}.Config, got {type(algo_cfg).__name__}"
    )
    _check(
        any(f.name == "num_envs" for f in dataclasses.fields(algo_cfg)),
        f"algo {cfg.algo!r}: its Config has no num_envs field",
    )
    if cfg.num_envs is not None:
        algo_cfg = dataclasses.replace(algo_cfg, num_envs=cfg.num_envs)
    _check(
        algo_cfg.num_envs % cfg.devices == 0,
        f"num_envs ({algo_cfg.num_envs}) must be divisible by devices ({cfg.devices})",
    )
    # MJX sharded over forced host devices deadlocks in jaxlib's LAPACK
    # Cholesky (benchmarks/RESULTS.md, MJX section); on CPU use native.
    _check(
        not (cfg.devices > 1 and cfg.backend == "mjx" and jax.default_backend() == "cpu"),
        "devices > 1 with backend mjx deadlocks on CPU host devices; use --backend native on CPU",
    )
    _check(
        cfg.devices <= jax.device_count(),
        f"devices: asked for {cfg.devices}, {jax.device_count()} available; on CPU set "
        f"XLA_FLAGS=--xla_force_host_platform_device_count={cfg.devices}",
    )
    overrides = tuple(cfg.task_overrides)  # hashable, for the cache
    env, learner = _env_and_learner(registry.resolve(cfg.task), cfg.backend, cfg.algo, algo_cfg, overrides)
    return cfg, module, algo_cfg, env, learner


@functools.lru_cache(maxsize=4)
def _env_and_learner(task: str, backend: str, algo: str, algo_cfg: Any, task_overrides: tuple[str, ...] = ()):
    """Cached, so runs of one config in a process (a resume, eval after
    train) share the compiled model and the jitted functions below; keyed
    by the overrides as written, since a parsed JSON value may be a dict."""
    env = registry.make(task, backend=backend, **dict(parse_task_overrides(task_overrides)))
    return env, algorithms.get(algo).make_learner(algo_cfg, env)  # ValueError on a task/algo mismatch


@functools.lru_cache(maxsize=4)
def compiled(learner, make_learner, env, devices: int, eval_episodes: int):
    """`(shardings, init, run_chunk, evaluate)`: the jitted, seed-vmapped
    functions of a learner; `shardings` None on one device."""
    shardings = None
    if devices > 1:
        mesh = common.device_mesh(devices)
        axes = common.env_batch_axes(make_learner, learner.config, env)
        shardings = common.runner_shardings(axes, mesh)
    init = jax.jit(jax.vmap(learner.init), out_shardings=shardings)
    evaluate = jax.jit(jax.vmap(lambda p, k: common.evaluate(learner, p, env, k, eval_episodes)))
    return shardings, init, common.chunk_runner(learner, shardings), evaluate


class Setup(NamedTuple):
    cfg: TrainConfig
    algo_cfg: Any
    module: Any
    env: Any
    learner: Any
    schedule: Schedule
    run_dir: str


def has_checkpoint(run_dir: str) -> bool:
    """Whether `run_dir` kept a checkpoint (intact or not): a run killed before
    its first save has none to resume from."""
    d = os.path.join(run_dir, "checkpoints")
    return os.path.isdir(d) and any(n.isdigit() for n in os.listdir(d))


def setup(cfg: TrainConfig, algo_cfg: Any = None) -> Setup:
    """Resolves and checks both configs, builds env and learner, creates the
    run directory and writes config.json. Every config error is a ValueError
    raised here, before anything is compiled."""
    if cfg.resume is not None:
        cfg, algo_cfg = _resumed_configs(cfg, algo_cfg)
    cfg, module, algo_cfg, env, learner = build(cfg, algo_cfg)
    schedule = make_schedule(cfg, learner.steps_per_iteration)
    if cfg.resume is not None:
        run_dir = cfg.resume
        if not has_checkpoint(run_dir):
            aside = sorted(glob.glob(os.path.join(run_dir, "checkpoints", f"{common.DAMAGED_PREFIX}*")))
            why = f"its damaged ones were set aside: {', '.join(aside)}" if aside else "killed before its first save"
            raise ValueError(f"resume: {run_dir} holds no checkpoint to resume from ({why}); train it again")
    else:
        seeds = "-".join(map(str, run_seeds(cfg)))
        name = cfg.run_name or f"{cfg.task}__{cfg.algo}__s{seeds}__{time.strftime('%Y%m%d-%H%M%S')}"
        run_dir = os.path.join(cfg.runs_dir, name)
        _check(
            not os.path.exists(os.path.join(run_dir, "config.json")),
            f"run_name: {run_dir} already holds a run; continue it with --resume {run_dir}",
        )
        os.makedirs(run_dir, exist_ok=True)
    save_config(run_dir, cfg, algo_cfg, schedule)
    return Setup(cfg, algo_cfg, module, env, learner, schedule, run_dir)


def main(cfg: TrainConfig, algo_cfg: Any = None) -> TrainResult:
    """Trains (or, with `cfg.resume`, continues) a run; see the module docstring."""
    return run(setup(cfg, algo_cfg))


def run(s: Setup) -> TrainResult:
    cfg, algo_cfg, module, env, learner, schedule, run_dir = s
    seeds = run_seeds(cfg)

    init_keys, eval_keys = common.seed_keys(seeds)
    shardings, init, run_chunk, evaluate = compiled(learner, module.make_learner, env, cfg.devices, cfg.eval_episodes)
    ckpt = common.Checkpointer(os.path.join(run_dir, "checkpoints"))
    if cfg.resume is not None:
        runner, iteration = ckpt.restore(jax.eval_shape(jax.vmap(learner.init), init_keys))
        if shardings is not None:
            runner = jax.device_put(runner, shardings)
        restored_step = schedule.steps(iteration)
    else:
        runner, iteration, restored_step = init(init_keys), 0, None
    if cfg.devices > 1:
        print(f"env batch of {algo_cfg.num_envs} sharded over {cfg.devices} devices")
    log = RunLog(run_dir, restored_step)
    from tqdm import tqdm

    bar = tqdm(
        total=schedule.steps(schedule.total_iterations),
        initial=schedule.steps(iteration),
        unit="step",
        unit_scale=True,
        disable=not cfg.progress,
        desc=f"{cfg.algo} on {cfg.task}",
    )
    last_eval = None
    try:
        while iteration < schedule.total_iterations:
            end = schedule.chunk_end(iteration)
            t0 = time.perf_counter()
            runner, metrics = run_chunk(runner, end - iteration, schedule.iterations_per_chunk)
            metrics = jax.tree.map(lambda x: np.asarray(x).mean(axis=1), metrics)  # [S]: mean over the chunk
            dt = time.perf_counter() - t0
            before, iteration = schedule.steps(iteration), end
            step = schedule.steps(iteration)
            sps = (step - before) * len(seeds) / dt
            log.write("train", step, _per_seed_rows(seeds, metrics), {"time/env_steps_per_s": sps})
            if hasattr(learner, "roles"):
                roles = np.asarray(jax.vmap(learner.roles)(runner))  # [S, A]
                log.write_csv("roles", step, [_role_row(s, r) for s, r in zip(seeds, roles)])
            bar.update(step - before)
            postfix = {"env_steps/s": f"{sps:,.0f}"}
            if "train/episode_return" in metrics:
                postfix["return"] = f"{metrics['train/episode_return'].mean():.1f}"

            final = iteration == schedule.total_iterations
            if final or _crossed(before, step, cfg.eval_every):
                keys = jax.vmap(jax.random.fold_in, in_axes=(0, None))(eval_keys, iteration)
                out = evaluate(learner.policy_params(runner), keys)
                last_eval = {f"eval/{k}": np.asarray(v).mean(axis=1) for k, v in out.items()}
                log.write("eval", step, _per_seed_rows(seeds, last_eval))
                postfix["eval"] = f"{last_eval['eval/return'].mean():.1f}"
            bar.set_postfix(postfix)
            if final or _crossed(before, step, cfg.checkpoint_every):
                ckpt.save(iteration, runner)
    finally:
        bar.close()
        ckpt.close()
        log.close()

    if last_eval is not None:
        summary = " ".join(f"seed {s}: {r:.2f}" for s, r in zip(seeds, last_eval["eval/return"]))
        print(f"greedy eval return (summed over agents, mean of {cfg.eval_episodes} episodes): {summary}")
        if len(seeds) > 1:
            mean, lo, hi = common.bootstrap_ci(last_eval["eval/return"])
            print(f"over {len(seeds)} seeds: {mean:.2f} (95% bootstrap CI over seeds {lo:.2f} .. {hi:.2f})")
    print(f"run directory: {run_dir}")
    return TrainResult(run_dir=run_dir, learner=learner, runner=runner, iteration=iteration, eval=last_eval)


def cli(argv: list[str]) -> None:
    common.drop_late_checkpoint_reads()
    try:
        s = setup(*parse(argv))
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from e
    try:
        run(s)
    except common.DamagedCheckpointError as e:  # each one named on stderr as it was tried
        print(f"error: resume: {e}", file=sys.stderr)
        raise SystemExit(1) from e


if __name__ == "__main__":
    cli(sys.argv[1:])
