"""Greedy evaluation of a trained run, and a video of one episode.

    python eval.py --checkpoint runs/<name> --episodes 100 --video out.mp4

Loads the run's config.json and its last checkpoint (or `--step`), plays
`episodes` greedy episodes per trained seed on fresh env instances (one
vmapped batch), and prints the mean return summed over agents with a 95%
bootstrap interval over episodes, and the task metrics averaged over
episodes. `--video` renders one greedy episode of the first seed
(`mamujoco_tasks/render.py`, headless; MP4 or GIF by the file name).
"""

from __future__ import annotations

import dataclasses
import sys
from typing import Literal

import jax
import numpy as np
import tyro

import train
from algorithms import common


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    checkpoint: str
    """Run directory written by train.py (runs/<name>)."""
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
    """Physics backend; saved: the one the run trained on."""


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
        runner, iteration = ckpt.restore(template, iteration)
    finally:
        ckpt.close()
    return cfg, module, learner, env, runner, iteration


def prepare(cfg: EvalConfig):
    """Checks the settings and loads the run; every error here is a ValueError
    (or FileNotFoundError for a run without checkpoints)."""
    if cfg.episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {cfg.episodes}")
    if cfg.video is not None and not cfg.video.lower().endswith((".mp4", ".gif")):
        raise ValueError(f"video: expected a .mp4 or .gif file name, got {cfg.video!r}")
    return load(cfg.checkpoint, cfg.backend, cfg.step)


def main(cfg: EvalConfig) -> dict[str, np.ndarray]:
    """Prints the evaluation and returns the per-episode results, `[S, episodes]` arrays."""
    return run(cfg, *prepare(cfg))


def run(cfg: EvalConfig, train_cfg, module, learner, env, runner, iteration) -> dict[str, np.ndarray]:
    seeds = train.run_seeds(train_cfg)
    params = learner.policy_params(runner)
    keys = jax.random.split(jax.random.key(cfg.seed), len(seeds))
    evaluate = train.compiled(learner, module.make_learner, env, 1, cfg.episodes)[3]
    out = {k: np.asarray(v) for k, v in evaluate(params, keys).items()}

    step = iteration * learner.steps_per_iteration
    print(f"{train_cfg.algo} on {train_cfg.task}, checkpoint at {step} env steps, {cfg.episodes} greedy episodes")
    for i, s in enumerate(seeds):
        mean, lo, hi = common.bootstrap_ci(out["return"][i], seed=cfg.seed)
        print(f"seed {s}: return (summed over agents) {mean:.2f}, 95% bootstrap CI over episodes [{lo:.2f}, {hi:.2f}]")
        for k in sorted(out):
            if k != "return":
                print(f"    {k}: {out[k][i].mean():.3f}")
    if len(seeds) > 1:
        mean, lo, hi = common.bootstrap_ci(out["return"].mean(axis=1), seed=cfg.seed)
        print(f"over {len(seeds)} seeds: {mean:.2f}, 95% bootstrap CI over seeds [{lo:.2f}, {hi:.2f}]")

    if cfg.video is not None:
        write_video(cfg, learner, env, common.seed_slice(params, 0), seeds[0])
    return out


def write_video(cfg: EvalConfig, learner, env, params, trained_seed: int) -> None:
    try:
        from mamujoco_tasks import render
    except ImportError as e:
        raise RuntimeError(f"--video needs mamujoco_tasks/render.py, which failed to import: {e}") from e
    states = jax.jit(lambda p, k: common.greedy_trajectory(learner, p, env, k))(params, jax.random.key(cfg.seed))
    frames = render.render(env, states, camera=cfg.camera, width=cfg.width, height=cfg.height)
    path = render.write_video(cfg.video, frames, fps=render.fps(env))
    print(f"video of one greedy episode (trained seed {trained_seed}): {path}")


def cli(argv: list[str]) -> None:
    cfg = tyro.cli(EvalConfig, args=argv, description=__doc__.split("\n\n")[0])
    try:
        loaded = prepare(cfg)
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from e
    run(cfg, *loaded)


if __name__ == "__main__":
    cli(sys.argv[1:])
