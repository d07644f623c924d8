"""Greedy evaluation of a trained run or of a reference policy, and a video of one episode.

    python eval.py --checkpoint runs/<name> --episodes 100 --video out.mp4
    python eval.py --task navigation-2 --algo scripted --episodes 100      # no checkpoint
    python eval.py --task navigation-2 --algo random --episodes 100

Loads the run's config.json and its last checkpoint (or `--step`), plays
`episodes` greedy episodes per trained seed on fresh env instances (one
vmapped batch), and prints the mean return summed over agents with a 95%
bootstrap interval over episodes, the task metrics averaged over episodes,
and the normalised score (0 = uniform random, 1 = the task's scripted
controller, both played on the same episodes; `common.score_returns`).
`--algo random|scripted` plays a reference policy instead
(`algorithms/scripted.py`) on `--task`, with the same table. `--video`
renders one greedy episode of the first seed (`mamujoco_tasks/render.py`,
headless; MP4 or GIF by the file name).
"""

from __future__ import annotations

import dataclasses
import os
import sys
from typing import Any, Literal, NamedTuple

import jax
import numpy as np
import tyro

import train
from algorithms import common
from algorithms import scripted as reference
from mamujoco_tasks import registry


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    checkpoint: str | None = None
    """Run directory written by train.py (runs/<name>); or give --algo and --task."""
    algo: Literal["random", "scripted"] | None = None
    """A reference policy to play instead of a trained run (no checkpoint)."""
    task: str | None = None
    """Task of the reference policy (with --algo; a run's task is its own)."""
    task_overrides: tuple[str, ...] = ()
    """Task config overrides of the reference policy's task, `field=value` as in train.py."""
    episodes: int = 100
    """Greedy episodes per seed, run as one batch."""
    video: str | None = None
    """Write one greedy episode of the first seed to this .mp4 or .gif file."""
    step: int | None = None
    """Checkpoint to load, by env step; default the last one."""
    seed: int = 0
    """Seed of the evaluation episodes (and of the bootstrap)."""
    camera: str = "top"
    """Video camera: top, track, track_first or a camera of the model."""
    width: int = 320
    """Video width in pixels."""
    height: int = 240
    """Video height in pixels."""
    backend: Literal["saved", "native", "mjx"] = "saved"
    """Physics backend; saved: the one the run trained on (for --algo: the faster one here)."""


class Reference(NamedTuple):
    """A reference policy (`--algo random|scripted`) and its env."""

    name: str
    task: str  # the versioned id
    policy: Any
    env: Any


def load(run_dir: str, backend: str = "saved", step: int | None = None):
    """`(train config, algorithm module, learner, env, seed-vmapped runner, iteration)` of a run."""
    cfg, algo_cfg = train.load_config(run_dir)
    cfg = dataclasses.replace(cfg, devices=1, resume=None)
    if backend != "saved":
        cfg = dataclasses.replace(cfg, backend=backend)
    cfg, module, algo_cfg, env, learner = train.build(cfg, algo_cfg)
    init_keys, _ = common.seed_keys(train.run_seeds(cfg))
    template = jax.eval_shape(jax.vmap(learner.init), init_keys)
    ckpt = common.Checkpointer(f"{run_dir}/checkpoints", max_to_keep=None, create=False)
    if step is not None and step % learner.steps_per_iteration:
        raise ValueError(f"step: {step} is not a whole number of iterations ({learner.steps_per_iteration} steps)")
    iteration = None if step is None else step // learner.steps_per_iteration
    try:
        runner, iteration = ckpt.restore(template, iteration, set_aside=False)  # eval writes nothing in a run
    except FileNotFoundError as e:
        if iteration is None:
            raise
        kept = [i * learner.steps_per_iteration for i in ckpt.iterations()]
        raise FileNotFoundError(f"step: no checkpoint at {step} env steps in {run_dir}; kept: {kept or 'none'}") from e
    finally:
        ckpt.close()
    return cfg, module, learner, env, runner, iteration


def prepare(cfg: EvalConfig):
    """Checks the settings and loads the run (a tuple, the arguments of `run`
    after `cfg`) or builds the reference policy (a `Reference`); every error
    here is a ValueError (or FileNotFoundError for a run without checkpoints)."""
    if cfg.episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {cfg.episodes}")
    if cfg.seed < 0:  # the bootstrap's numpy generator takes no negative seed
        raise ValueError(f"seed must be >= 0, got {cfg.seed}")
    if cfg.video is not None:
        if not cfg.video.lower().endswith((".mp4", ".gif")):
            raise ValueError(f"video: expected a .mp4 or .gif file name, got {cfg.video!r}")
        if not os.path.isdir(os.path.dirname(cfg.video) or "."):
            raise ValueError(f"video: the directory of {cfg.video!r} does not exist")
    if (cfg.checkpoint is None) == (cfg.algo is None):
        raise ValueError("give either --checkpoint (a trained run) or --algo random|scripted with --task")
    if cfg.checkpoint is not None:
        if cfg.task is not None or cfg.task_overrides:
            raise ValueError("task/task_overrides: a trained run is evaluated on its own task; drop --task")
        loaded = load(cfg.checkpoint, cfg.backend, cfg.step)
        render_check(cfg, loaded[3])
        return loaded
    if cfg.task is None:
        raise ValueError(f"task: --algo {cfg.algo} needs --task (e.g. navigation-2)")
    if cfg.step is not None:
        raise ValueError(f"step: --algo {cfg.algo} has no checkpoints")
    task = registry.resolve(cfg.task)
    backend = "auto" if cfg.backend == "saved" else cfg.backend
    env = registry.make(task, backend=backend, **dict(train.parse_task_overrides(cfg.task_overrides)))
    render_check(cfg, env)
    return Reference(cfg.algo, task, reference.make_policy(cfg.algo, env), env)


def render_check(cfg: EvalConfig, env) -> None:
    """With --video, the frame size and the camera, checked before any
    episode runs rather than after them."""
    if cfg.video is not None:
        render = _render()
        render.check_size(cfg.width, cfg.height)
        render.check_camera(getattr(env, "unwrapped", env).mj_model, cfg.camera)


def main(cfg: EvalConfig) -> dict[str, np.ndarray]:
    """Prints the evaluation and returns the per-episode results, `[S, episodes]`
    arrays (S = 1 for a reference policy)."""
    return dispatch(cfg, prepare(cfg))


def dispatch(cfg: EvalConfig, loaded) -> dict[str, np.ndarray]:
    return run_reference(cfg, loaded) if isinstance(loaded, Reference) else run(cfg, *loaded)


def print_seed(label: str, out: dict[str, np.ndarray], i: int, seed: int) -> None:
    """The return with its bootstrap interval and the task metrics, of row `i`."""
    mean, lo, hi = common.bootstrap_ci(out["return"][i], seed=seed)
    print(f"{label}: return (summed over agents) {mean:.2f}, 95% bootstrap CI over episodes [{lo:.2f}, {hi:.2f}]")
    for k in sorted(out):
        if k != "return":
            print(f"    {k}: {out[k][i].mean():.3f}")


def run_reference(cfg: EvalConfig, ref: Reference) -> dict[str, np.ndarray]:
    """A reference policy on the episodes of evaluation seed `cfg.seed`: the
    same episodes a one-seed trained run's evaluation plays with that seed."""
    key = jax.random.split(jax.random.key(cfg.seed), 1)
    evaluate = jax.jit(jax.vmap(lambda k: common.evaluate(ref.policy, None, ref.env, k, cfg.episodes)))
    out = {k: np.asarray(v) for k, v in evaluate(key).items()}
    print(f"{ref.name} on {ref.task}, no checkpoint (reference policy), {cfg.episodes} greedy episodes")
    print_seed(f"evaluation seed {cfg.seed}", out, 0, cfg.seed)
    if cfg.video is not None:
        write_video(cfg, ref.policy, ref.env, None, f"{ref.name} policy")
    return out


def run(cfg: EvalConfig, train_cfg, module, learner, env, runner, iteration) -> dict[str, np.ndarray]:
    seeds = train.run_seeds(train_cfg)
    params = learner.policy_params(runner)
    keys = jax.random.split(jax.random.key(cfg.seed), len(seeds))
    evaluate = train.compiled(learner, module.make_learner, env, 1, cfg.episodes)[3]
    out = {k: np.asarray(v) for k, v in evaluate(params, keys).items()}

    scores = normalised_scores(env, keys, cfg.episodes, out["return"].mean(axis=1))

    step = iteration * learner.steps_per_iteration
    print(f"{train_cfg.algo} on {train_cfg.task}, checkpoint at {step} env steps, {cfg.episodes} greedy episodes")
    for i, s in enumerate(seeds):
        print_seed(f"seed {s}", out, i, cfg.seed)
        if scores is not None:
            print(
                f"    normalised score: {scores['normalised_score'][i]:.3f} (random {scores['random'][i]:.2f}, "
                f"scripted {scores['scripted'][i]:.2f}, on the same episodes)"
            )
    if len(seeds) > 1:
        mean, lo, hi = common.bootstrap_ci(out["return"].mean(axis=1), seed=cfg.seed)
        print(f"over {len(seeds)} seeds: {mean:.2f}, 95% bootstrap CI over seeds [{lo:.2f}, {hi:.2f}]")
        if scores is not None:
            ns = scores["normalised_score"]
            print(f"    normalised score: mean {ns.mean():.3f}, worst seed {ns.min():.3f}")
    if scores is not None:
        out["normalised_score"] = scores["normalised_score"]

    if cfg.video is not None:
        write_video(cfg, learner, env, common.seed_slice(params, 0), f"trained seed {seeds[0]}")
    return out


def normalised_scores(env, keys, episodes: int, returns: np.ndarray) -> dict[str, np.ndarray] | None:
    """Per seed `[S]`: the mean random and scripted returns on each seed's
    evaluation episodes (its key in `keys`, as the learner's) and the
    normalised score of `returns` [S]; None for a task without a scripted
    controller (the score is then not printed)."""
    try:
        ref = jax.jit(jax.vmap(lambda k: common.baseline_returns(env, k, episodes)))(keys)
    except ValueError as e:
        print(f"no normalised score: {e}")
        return None
    rnd, scr = np.asarray(ref["random"]).mean(axis=1), np.asarray(ref["scripted"]).mean(axis=1)
    return {"random": rnd, "scripted": scr, "normalised_score": np.asarray(common.normalise(returns, rnd, scr))}


def _render():
    try:
        from mamujoco_tasks import render
    except ImportError as e:
        raise RuntimeError(f"--video needs mamujoco_tasks/render.py, which failed to import: {e}") from e
    return render


def write_video(cfg: EvalConfig, learner, env, params, label: str) -> None:
    render = _render()
    states = jax.jit(lambda p, k: common.greedy_trajectory(learner, p, env, k))(params, jax.random.key(cfg.seed))
    frames = render.render(env, states, camera=cfg.camera, width=cfg.width, height=cfg.height)
    path = render.write_video(cfg.video, frames, fps=render.fps(env))
    print(f"video of one greedy episode ({label}): {path}")


def cli(argv: list[str]) -> None:
    common.drop_late_checkpoint_reads()
    cfg = tyro.cli(EvalConfig, args=argv, description=__doc__.split("\n\n")[0])
    try:
        loaded = prepare(cfg)
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from e
    dispatch(cfg, loaded)


if __name__ == "__main__":
    cli(sys.argv[1:])
