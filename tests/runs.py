"""Shared pieces of the learners' train.py tests: a tiny run's config, exact
runner equality, equal logs, a run killed while it writes its second
checkpoint, and damaged checkpoints."""

from __future__ import annotations

import glob
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import train
from algorithms import common

# A damaged checkpoint's first failed read ends orbax's event loop while
# tensorstore's other reads are still on their threads; what those report into
# the closed loop is dropped once `common.drop_late_checkpoint_reads` was called
# (train.py, eval.py and the experiments' runs do). The tests that damage
# checkpoints on purpose fail on any exception left with nowhere to go.
NO_LATE_READS = pytest.mark.filterwarnings("error::pytest.PytestUnraisableExceptionWarning")


def damage_checkpoint(directory: str, step: int) -> None:
    """Cuts every data file of checkpoint `step` under `directory` to 8 bytes."""
    files = glob.glob(os.path.join(directory, str(step), "**", "d", "*"), recursive=True)
    assert files, os.listdir(os.path.join(directory, str(step)))
    for f in files:
        with open(f, "r+b") as fh:
            fh.truncate(8)


def tiny_config(runs_dir, name: str, algo: str, **kw) -> train.TrainConfig:
    """train.py for 40 env steps of `algo` on navigation-2 (native backend, seed 3)
    in two chunks of 20, each evaluated on 2 episodes, logged and checkpointed;
    `kw` overrides any field."""
    base = dict(
        task="navigation-2",
        algo=algo,
        seed=3,
        total_steps=40,
        backend="native",
        eval_every=20,
        eval_episodes=2,
        checkpoint_every=20,
        log_every=20,
        runs_dir=str(runs_dir),
        run_name=name,
        progress=False,
    )
    base.update(kw)
    return train.TrainConfig(**base)


def same_logs(run_dir: str, other_dir: str) -> bool:
    """The two runs wrote identical train.csv and eval.csv."""

    def read(d, name):
        with open(os.path.join(d, name)) as f:
            return f.read()

    return all(read(run_dir, n) == read(other_dir, n) for n in ("train.csv", "eval.csv"))


def leaves_equal(a, b) -> bool:
    """Two pytrees with bit-identical leaves (PRNG keys compared by their data)."""

    def raw(x):
        return np.asarray(jax.random.key_data(x) if jnp.issubdtype(x.dtype, jax.dtypes.prng_key) else x)

    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    return len(la) == len(lb) and all(np.array_equal(raw(x), raw(y)) for x, y in zip(la, lb))


def seed_vmapped_init_calls_lapack(learner, seeds: int = 5) -> bool:
    """`learner.init` vmapped over seeds lowers to a LAPACK call (a QR, say): jaxlib's batched
    CPU LAPACK calls deadlocked seed-vmapped inits on 2 cores (networks.orthogonal)."""
    keys = jax.random.split(jax.random.key(0), seeds)
    hlo = jax.jit(jax.vmap(learner.init)).lower(keys).as_text()
    return "geqrf" in hlo or "lapack" in hlo.lower()


def kill_at_second_save(monkeypatch, cfg: train.TrainConfig, algo_cfg) -> list[int]:
    """Runs `train.main(cfg, algo_cfg)` and kills it (KeyboardInterrupt) while
    it saves its second checkpoint, so that chunk is logged but not saved.
    Returns the iterations that were saved."""
    saves = []
    real_save = common.Checkpointer.save

    def save_then_die(self, iteration, runner):
        if saves:
            raise KeyboardInterrupt("killed")
        saves.append(iteration)
        real_save(self, iteration, runner)

    monkeypatch.setattr(common.Checkpointer, "save", save_then_die)
    with pytest.raises(KeyboardInterrupt):
        train.main(cfg, algo_cfg)
    monkeypatch.setattr(common.Checkpointer, "save", real_save)
    return saves
