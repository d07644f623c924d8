"""Driver pieces shared by `train.py`, `eval.py` and the benchmarks, for any
learner of `algorithms/base.py`:

- `seed_keys`: the init and evaluation keys of each seed;
- `chunk_runner`: a jitted loop of `learner.iterate`, vmapped over seeds;
- `evaluate`: greedy episodes on fresh env instances, batched with vmap;
- `normalised_score` / `score_returns`: a learner's return on the scale
  0 = uniform random, 1 = the task's scripted controller, on the same episodes;
- `bootstrap_ci`: percentile bootstrap interval of a mean;
- `env_batch_axes` / `shard_runner`: where a runner's env batch axis is, and
  its placement over a 1-D device mesh;
- `Checkpointer`: orbax checkpoints of a whole runner plus the loop counter,
  and `drop_late_checkpoint_reads`, the applications' switch that keeps what a
  failed read leaves running off stderr.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import logging
import os
import re
import sys
import traceback
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
from jax.sharding import Mesh, NamedSharding, PartitionSpec

# -- seeds -----------------------------------------------------------------


def seed_keys(seeds: Sequence[int]) -> tuple[jax.Array, jax.Array]:
    """`([S] init keys, [S] evaluation keys)`; each is a pure function of its seed."""
    base = jax.vmap(jax.random.key)(jnp.asarray(seeds, jnp.uint32))
    return jax.vmap(lambda k: jax.random.fold_in(k, 0))(base), jax.vmap(lambda k: jax.random.fold_in(k, 1))(base)


# -- training chunks ---------------------------------------------------------


def chunk_runner(learner, runner_sharding: Any = None) -> Callable[..., tuple[Any, dict[str, jax.Array]]]:
    """`run(runner, length, max_length=None) -> (runner, metrics)`: `length` iterations of
    `learner.iterate` in one loop, vmapped over the leading seed axis of
    `runner`. Metrics come back as `[S, length]` arrays. `runner_sharding`
    (a pytree of shardings like the runner) pins the runner's placement
    across chunks when it is sharded over devices.

    The loop's count is an argument of the compiled program, and its metrics
    are written into `[max_length]` rows and cut to `length`, so one program
    serves every length up to `max_length` (None: `length`, each length its
    own program). train.py passes its chunk length: a run's last chunk, shorter
    whenever the total is not a whole number of chunks (most runs), had
    compiled the whole iteration a second time (the README's 20k-step HMaAC
    run on navigation-3: 92.7 s before, 76.0 s after, 2026-12-24). The loop
    is the same while loop `lax.scan` lowers to, with the same body: runners
    and metrics equal the scan's bit for bit (tests/test_train.py)."""

    def one_seed(runner, length, size):
        shapes = jax.eval_shape(learner.iterate, runner)[1]
        rows = {k: jnp.zeros((size, *v.shape), v.dtype) for k, v in shapes.items()}

        def body(i, carry):
            runner, rows = carry
            runner, metrics = learner.iterate(runner)
            return runner, jax.tree.map(lambda row, m: row.at[i].set(m), rows, metrics)

        return jax.lax.fori_loop(0, length, body, (runner, rows))

    def loop(runner, length, size):
        return jax.vmap(one_seed, in_axes=(0, None, None))(runner, length, size)

    if runner_sharding is None:
        compiled = jax.jit(loop, static_argnums=2)
    else:
        compiled = jax.jit(
            loop, static_argnums=2, in_shardings=(runner_sharding, None), out_shardings=(runner_sharding, None)
        )

    def run(runner, length: int, max_length: int | None = None):
        size = length if max_length is None else max_length
        if not 1 <= length <= size:
            raise ValueError(f"length: expected 1..{size} iterations, got {length}")
        runner, metrics = compiled(runner, jnp.int32(length), size)
        if length < size:
            metrics = jax.tree.map(lambda m: m[:, :length], metrics)
        return runner, metrics

    return run


# -- evaluation --------------------------------------------------------------


class RandomPolicy:
    """Uniform random discrete actions through the Learner's policy interface
    (`policy_init`/`act`), so `evaluate` measures the random baseline exactly
    as it measures a trained policy."""

    def __init__(self, env):
        self.shape, self.n = (env.num_agents,), env.action_size

    def policy_init(self, params, env_state, key):
        return {}

    def act(self, params, carry, env_state, key, greedy):
        return jax.random.randint(key, self.shape, 0, self.n, dtype=jnp.int32), carry


def evaluate(learner, params: Any, env, key: jax.Array, episodes: int) -> dict[str, jax.Array]:
    """Greedy episodes of the learner's policy on fresh instances of `env` (the
    unbatched task), all `episodes` at once (vmap over episodes, `lax.scan`
    over `episode_length` steps). Pure and jittable; vmap it over seeds.

    Returns `[episodes]` arrays: `"return"`, the reward summed over agents
    and steps; for each task metric `m`, `"<m>/sum"` (summed over the
    episode's steps) and `"<m>/final"` (its value on the last step). Steps
    after an episode terminates (e.g. a physics failure) count nothing.
    """
    length = env.config.episode_length

    def episode(k):
        k_reset, k_init, k_steps = jax.random.split(k, 3)
        state = env.reset(k_reset)
        carry = learner.policy_init(params, state, k_init)
        zeros = jax.tree.map(jnp.zeros_like, state.metrics)

        def step(c, k):
            state, carry, alive, ret, total, last = c
            actions, carry = learner.act(params, carry, state, k, True)
            nxt = env.step(state, actions)
            ret = ret + jnp.where(alive, nxt.reward.sum(), 0.0)
            total = jax.tree.map(lambda t, m: t + jnp.where(alive, m, 0.0), total, nxt.metrics)
            last = jax.tree.map(lambda lv, m: jnp.where(alive, m, lv), last, nxt.metrics)
            return (nxt, carry, alive & ~nxt.done, ret, total, last), None

        init = (state, carry, jnp.array(True), jnp.zeros(()), zeros, zeros)
        (_, _, _, ret, total, last), _ = jax.lax.scan(step, init, jax.random.split(k_steps, length))
        out = {"return": ret}
        out.update({f"{m}/sum": v for m, v in total.items()})
        out.update({f"{m}/final": v for m, v in last.items()})
        return out

    return jax.vmap(episode)(jax.random.split(key, episodes))


def greedy_trajectory(learner, params: Any, env, key: jax.Array) -> Any:
    """One greedy episode as a stacked `State` trajectory `[episode_length + 1]`
    (the reset state first), e.g. for `mamujoco_tasks.render.render`. Jittable."""
    k_reset, k_init, k_steps = jax.random.split(key, 3)
    state = env.reset(k_reset)
    carry = learner.policy_init(params, state, k_init)

    def step(c, k):
        state, carry = c
        actions, carry = learner.act(params, carry, state, k, True)
        nxt = env.step(state, actions)
        return (nxt, carry), nxt

    _, states = jax.lax.scan(step, (state, carry), jax.random.split(k_steps, env.config.episode_length))
    return jax.tree.map(lambda first, rest: jnp.concatenate([first[None], rest]), state, states)


# -- the normalised score ------------------------------------------------------


def normalise(value: Any, random_return: Any, scripted_return: Any) -> jax.Array:
    """`(value - random) / (scripted - random)`, elementwise: 0 at the random
    policy's return, 1 at the scripted controller's. NaN where the scripted
    return is not above the random one (the scale is undefined there)."""
    value, lo, hi = (jnp.asarray(x, jnp.float32) for x in (value, random_return, scripted_return))
    gap = hi - lo
    return jnp.where(gap > 0, (value - lo) / jnp.where(gap > 0, gap, 1.0), jnp.nan)


def baseline_returns(env, key: jax.Array, episodes: int) -> dict[str, jax.Array]:
    """`{"random": [episodes], "scripted": [episodes]}` returns (summed over
    agents and steps) of `RandomPolicy` and of the task's scripted controller
    (`mamujoco_tasks.scripted.controller(env)`), each measured by `evaluate`
    with this same `key`, so on the same episodes as any policy evaluated with
    it (see `score_returns`). Raises ValueError for a task without a
    scripted controller. Jittable."""
    from mamujoco_tasks import scripted  # the task package, imported only where a score is asked for

    return {
        "random": evaluate(RandomPolicy(env), None, env, key, episodes)["return"],
        "scripted": evaluate(scripted.controller(env), None, env, key, episodes)["return"],
    }


def score_returns(learner, params: Any, env, key: jax.Array, episodes: int) -> dict[str, jax.Array]:
    """The learner's greedy return and the two reference returns, each the
    mean over the same `episodes` episodes, and the normalised score:
    `{"return", "random_return", "scripted_return", "normalised_score"}`,
    all `[]` arrays. Pure and jittable; vmap it over seeds (params and key),
    as `evaluate`.

    Which episodes: `evaluate(policy, params, env, key, episodes)` is run for
    the learner, `RandomPolicy` and the scripted controller with the same
    `key`. It splits `key` into `episodes` episode keys
    (`jax.random.split(key, episodes)`), and each of those into (reset, policy
    init, steps) keys; the reset key alone draws the episode's initial state,
    so the three policies start every episode from the identical state (same
    robot poses, landmarks, targets, food, levels). The per-step keys
    (`jax.random.split(steps_key, episode_length)`) are the same too: they
    draw the random policy's actions (and any sampling a policy does); the
    env's in-episode randomness (target goals, food respawns) follows from
    the reset key's state and the actions taken. The score is of the means,
    `(mean learner - mean random) / (mean scripted - mean random)`, not a mean
    of per-episode ratios.
    """
    learned = evaluate(learner, params, env, key, episodes)["return"].mean()
    ref = baseline_returns(env, key, episodes)
    rnd, scr = ref["random"].mean(), ref["scripted"].mean()
    return {
        "return": learned,
        "random_return": rnd,
        "scripted_return": scr,
        "normalised_score": normalise(learned, rnd, scr),
    }


def normalised_score(learner, params: Any, env, key: jax.Array, episodes: int) -> jax.Array:
    """`[]` normalised score of the learner's greedy policy: 0 = uniform
    random, 1 = the task's scripted controller, all three measured by
    `evaluate` on the same episodes (the same `key`; see `score_returns`,
    which also returns the three returns). For one seed; per seed:
    `jax.vmap(lambda p, k: normalised_score(learner, p, env, k, n))(params, keys)`."""
    return score_returns(learner, params, env, key, episodes)["normalised_score"]


def bootstrap_ci(values: Any, seed: int = 0, n: int = 10000, level: float = 0.95) -> tuple[float, float, float]:
    """`(mean, low, high)`: the sample mean and its percentile-bootstrap
    interval at `level`, from `n` resamples (with replacement) of `values`."""
    v = np.asarray(values, dtype=np.float64).ravel()
    if v.size == 0:
        raise ValueError("bootstrap_ci: values is empty")
    if n < 1:
        raise ValueError(f"bootstrap_ci: n must be >= 1, got {n}")
    if not 0 < level < 1:
        raise ValueError(f"bootstrap_ci: level must be in (0, 1), got {level}")
    rng = np.random.default_rng(seed)
    means = np.empty(n)
    block = max(1, 2**22 // v.size)  # resamples per block, to bound memory
    for i in range(0, n, block):
        m = min(block, n - i)
        means[i : i + m] = v[rng.integers(0, v.size, (m, v.size))].mean(axis=1)
    low, high = np.quantile(means, [(1 - level) / 2, (1 + level) / 2])
    return float(v.mean()), float(low), float(high)


# -- device sharding ---------------------------------------------------------


def env_batch_axes(make_learner: Callable, config: Any, env) -> Any:
    """A pytree like the (unbatched over seeds) runner: for each leaf, the
    axis that grows with `config.num_envs`, or None. Found by comparing the
    abstract runners of `num_envs` and `2 num_envs` (no compilation)."""

    def shapes(n):
        learner = make_learner(dataclasses.replace(config, num_envs=n), env)
        return jax.eval_shape(learner.init, jax.random.key(0))

    a, b = shapes(config.num_envs), shapes(2 * config.num_envs)

    def axis(x, y):
        moved = [i for i, (p, q) in enumerate(zip(x.shape, y.shape)) if p != q]
        if not moved:
            return None
        if len(moved) > 1 or y.shape[moved[0]] != 2 * x.shape[moved[0]]:
            raise ValueError(f"runner leaf of shape {x.shape} does not have one env batch axis")
        return moved[0]

    return jax.tree.map(axis, a, b)


def runner_shardings(axes: Any, mesh: Mesh) -> Any:
    """NamedShardings for a seed-vmapped runner: each leaf's env batch axis
    (one past `axes`, for the leading seed axis) split over the mesh's one
    axis; leaves without an env axis replicated."""
    (name,) = mesh.axis_names

    def spec(ax):
        if ax is None:
            return NamedSharding(mesh, PartitionSpec())
        return NamedSharding(mesh, PartitionSpec(*([None] * (ax + 1)), name))

    return jax.tree.map(spec, axes, is_leaf=lambda x: x is None)


def device_mesh(n: int) -> Mesh:
    """A 1-D mesh named "envs" over the first `n` devices."""
    devices = jax.devices()
    if not 1 <= n <= len(devices):
        raise ValueError(
            f"devices: asked for {n}, {len(devices)} available ({devices[0].platform}); on CPU set "
            f"XLA_FLAGS=--xla_force_host_platform_device_count={n}"
        )
    return Mesh(np.array(devices[:n]), ("envs",))


# -- checkpoints -------------------------------------------------------------


def _is_key(x) -> bool:
    return jnp.issubdtype(x.dtype, jax.dtypes.prng_key)


def _leaf_name(i: int) -> str:
    return f"{i:05d}"


def _to_host(x) -> np.ndarray:
    return np.asarray(jax.random.key_data(x) if _is_key(x) else x)


class CheckpointMismatchError(ValueError):
    """A checkpoint written by another algorithm or config than the runner's."""


class DamagedCheckpointError(FileNotFoundError):
    """No checkpoint of a directory can be read."""


DAMAGED_PREFIX = "damaged-"  # a damaged checkpoint `<i>` is set aside as `damaged-<i>` (`-<n>` if taken)

# Orbax reads a checkpoint in an event loop of its own and closes it when the
# first read fails, while tensorstore's other reads of that checkpoint are still
# on its threads. Each then reports into the closed loop: a RuntimeError "Event
# loop is closed" raised where tensorstore's thread calls asyncio's
# `call_soon_threadsafe`, which can only go to `sys.unraisablehook` (a traceback
# on stderr), or, when the loop's futures are collected, asyncio's "Task (or
# Future) exception was never retrieved" log of a read of the damaged files.
# Nothing waits for those reads, and `Checkpointer.restore` reports the damage
# itself; after one damaged checkpoint of an IQL run on navigation-2 they were
# 56 tracebacks around the line that names it.
_NEVER_RETRIEVED = re.compile(r"(Task|Future) exception was never retrieved")


class _LateReads(logging.Filter):
    """Which reports are late reads of a failed checkpoint read (see above)."""

    def __init__(self):
        super().__init__()
        self.paths: list[str] = []  # checkpoints being read or whose read failed, each ending in a separator

    def is_late_read(self, unraisable: Any) -> bool:
        exc, tb = unraisable.exc_value, unraisable.exc_traceback
        closed = isinstance(exc, RuntimeError) and str(exc) == "Event loop is closed" and unraisable.object is None
        if not (self.paths and closed):
            return False
        # Raised in call_soon_threadsafe called from no Python frame: by an extension's thread.
        frames = traceback.extract_tb(tb) if tb is not None else []
        return bool(frames) and frames[0].name == "call_soon_threadsafe" and "asyncio" in frames[0].filename

    def filter(self, record: logging.LogRecord) -> bool:  # logging's: False drops the record
        exc = record.exc_info[1] if record.exc_info else None
        late = exc is not None and _NEVER_RETRIEVED.match(record.getMessage())
        return not (late and any(p in str(exc) for p in self.paths))

    @contextlib.contextmanager
    def reading(self, checkpoint_dir: str):
        """Around a read of `checkpoint_dir`: while it runs (the first late read
        can come before the failure is raised) and, when it fails, for as long
        as the process runs, its late reads are recognised."""
        path = os.path.join(checkpoint_dir, "")
        self.paths.append(path)
        yield
        self.paths.remove(path)  # reached only when the read succeeded


_LATE_READS = _LateReads()


def drop_late_checkpoint_reads() -> None:
    """Drops the reports of a failed checkpoint read's late reads (see above)
    from this process's stderr, and passes every other report on to the
    `sys.unraisablehook` it wraps. A process-wide setting, so it is the
    applications' to make: train.py, eval.py and the experiments' runs call it
    at their start; a script that restores checkpoints itself may too. Calling
    it again changes nothing, unless the hook was replaced since."""
    logging.getLogger("asyncio").addFilter(_LATE_READS)  # a logger keeps one of each filter
    if getattr(sys.unraisablehook, "drops_late_reads", False):
        return
    previous = sys.unraisablehook

    def hook(unraisable: Any) -> None:
        if not _LATE_READS.is_late_read(unraisable):
            previous(unraisable)

    hook.drops_late_reads = True
    sys.unraisablehook = hook


class Checkpointer:
    """Orbax checkpoints of a runner pytree (params, optimiser states,
    replay buffers, env states, keys) and the host loop's iteration counter,
    under `directory`, indexed by iteration. The runner is stored as its list
    of leaves (PRNG keys as their raw data) and restored into the structure of
    a template, so any learner's runner type works."""

    def __init__(self, directory: str, max_to_keep: int | None = 2, create: bool = True):
        self.directory = os.path.abspath(directory)
        if not create and not os.path.isdir(self.directory):
            raise FileNotFoundError(f"no checkpoints under {self.directory}")
        options = ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=create)
        self.manager = ocp.CheckpointManager(
            self.directory, options=options, item_handlers=ocp.StandardCheckpointHandler()
        )

    def latest(self) -> int | None:
        """The iteration of the newest finished checkpoint, or None."""
        return self.manager.latest_step()

    def save(self, iteration: int, runner: Any) -> None:
        # Copies to host now, so the caller may go on using (or donating) the runner.
        leaves = [_to_host(x) for x in jax.tree.leaves(runner)]
        # orbax refuses zero-size arrays (e.g. `act` of a scene without
        # activations); they are rebuilt from the template on restore.
        item = {
            "leaves": {_leaf_name(i): x for i, x in enumerate(leaves) if x.size},
            "iteration": np.asarray(iteration),
        }
        self.manager.save(iteration, args=ocp.args.StandardSave(item))

    def iterations(self) -> list[int]:
        """The iterations of the checkpoints kept, oldest first."""
        return sorted(self.manager.all_steps())

    def restore(self, template: Any, iteration: int | None = None, set_aside: bool = True) -> tuple[Any, int]:
        """`(runner, iteration)` from the checkpoint at `iteration`, or by
        default from the newest intact one. `template` is a runner or its
        `jax.eval_shape`.

        Without `iteration`, a checkpoint that cannot be read (a file cut
        short by a killed save, bad metadata) is reported on stderr by
        iteration and error, moved aside to `damaged-<iteration>` (so the
        resumed run can save that iteration again), and the next older one is
        tried; when none is intact, `DamagedCheckpointError` names them all. A
        checkpoint of another runner structure is an error, not damage. With
        `set_aside=False` (a reader such as eval.py, which writes nothing in a
        run's directory) damaged checkpoints are reported and left where they
        are."""
        kept = self.iterations()
        if iteration is not None:
            if iteration not in kept:
                raise FileNotFoundError(
                    f"iteration: no checkpoint at iteration {iteration} under {self.directory}; kept: {kept or 'none'}"
                )
            return self._restore(template, iteration)
        if not kept:
            raise FileNotFoundError(f"no checkpoint under {self.directory}")
        damaged = []
        for step in reversed(kept):
            try:
                return self._restore(template, step)
            except CheckpointMismatchError:
                raise
            except Exception as e:  # orbax/tensorstore raise many types for unreadable files
                reason = f"{type(e).__name__}: {str(e).splitlines()[0][:300] if str(e) else ''}"
                damaged.append(f"{step} ({reason})")
                moved = f"moved to {self._set_aside(step)}" if set_aside else "left in place"
                print(
                    f"checkpoint {step} under {self.directory} is damaged ({reason}); {moved}, "
                    "trying the next older one",
                    file=sys.stderr,
                )
        raise DamagedCheckpointError(f"no intact checkpoint under {self.directory}: damaged {'; '.join(damaged)}")

    def _set_aside(self, step: int) -> str:
        src = os.path.join(self.directory, str(step))
        dst = os.path.join(self.directory, f"{DAMAGED_PREFIX}{step}")
        n = 1
        while os.path.exists(dst):
            n += 1
            dst = os.path.join(self.directory, f"{DAMAGED_PREFIX}{step}-{n}")
        if os.path.isdir(src):
            os.rename(src, dst)
        self.manager.reload()
        return dst

    def _restore(self, template: Any, iteration: int) -> tuple[Any, int]:
        leaves, treedef = jax.tree.flatten(template)
        abstract = [
            jax.ShapeDtypeStruct(jax.eval_shape(jax.random.key_data, x).shape, np.uint32)
            if _is_key(x)
            else jax.ShapeDtypeStruct(x.shape, x.dtype)
            for x in leaves
        ]
        stored = {_leaf_name(i): a for i, a in enumerate(abstract) if np.prod(a.shape) > 0}
        where = os.path.join(self.directory, str(iteration))
        with _LATE_READS.reading(where):
            saved = set(self.manager.item_metadata(iteration)["leaves"])
        if saved != set(stored):
            raise CheckpointMismatchError(
                f"checkpoint {iteration} under {self.directory} holds {len(saved)} arrays, this runner "
                f"{len(stored)}: it was written by another algorithm or config"
            )
        abstract_item = {"leaves": stored, "iteration": jax.ShapeDtypeStruct((), np.int64)}
        with _LATE_READS.reading(where):
            item = self.manager.restore(iteration, args=ocp.args.StandardRestore(abstract_item))
        restored = []
        for i, (x, a) in enumerate(zip(leaves, abstract)):
            y = item["leaves"].get(_leaf_name(i), np.zeros(a.shape, a.dtype))
            restored.append(jax.random.wrap_key_data(jnp.asarray(y)) if _is_key(x) else jnp.asarray(y))
        return jax.tree.unflatten(treedef, restored), int(item["iteration"])

    def wait(self) -> None:
        self.manager.wait_until_finished()

    def close(self) -> None:
        self.manager.wait_until_finished()
        self.manager.close()


def seed_slice(tree: Any, i: int) -> Any:
    """Seed `i` of a seed-vmapped pytree."""
    return jax.tree.map(functools.partial(lambda x, i: x[i], i=i), tree)
