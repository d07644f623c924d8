"""Replay buffers as pure pytrees (flashbax-style, our own few lines).

- `Buffer` (`init`, `add_batch`, `sample`): a fixed-capacity ring of
  transitions, each leaf with a leading [capacity] axis, sampled uniformly.
- `SequenceBuffer` (`sequence_init`, `sequence_add`, `sequence_sample`): a
  ring of fixed-length chunks of consecutive steps of each of `streams`
  envs, for recurrent learners (R2D2's stored-state replay, Kapturowski et
  al. 2019, https://openreview.net/forum?id=r1lyTjAqYX): each chunk keeps
  the carry (a recurrent state) that entered its first step, so training
  unrolls from where acting was."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct


class Transition(struct.PyTreeNode):
    """One team transition of the local-observation learners (IQL, MAAC);
    agents are the leading axis of each field."""

    obs: jax.Array  # [A, obs_dim]
    action: jax.Array  # [A] int32
    reward: jax.Array  # [A]
    next_obs: jax.Array  # [A, obs_dim]: the pre-reset observation when the episode ended
    terminated: jax.Array  # [] bool: cuts the bootstrap (truncation does not)


@struct.dataclass
class Buffer:
    data: Any  # pytree, each leaf [capacity, ...]
    pos: jax.Array  # [] int32: next write slot
    size: jax.Array  # [] int32: filled slots


def init(example: Any, capacity: int) -> Buffer:
    """An empty buffer for transitions shaped like `example` (one transition)."""
    if capacity < 1:
        raise ValueError(f"buffer capacity must be >= 1, got {capacity}")
    data = jax.tree.map(lambda x: jnp.zeros((capacity,) + jnp.shape(x), jnp.asarray(x).dtype), example)
    return Buffer(data=data, pos=jnp.zeros((), jnp.int32), size=jnp.zeros((), jnp.int32))


def capacity(buf: Buffer) -> int:
    return jax.tree.leaves(buf.data)[0].shape[0]


def add_batch(buf: Buffer, batch: Any) -> Buffer:
    """Writes a batch of transitions (leading axis [B]) at the ring position."""
    cap = capacity(buf)
    n = jax.tree.leaves(batch)[0].shape[0]
    idx = (buf.pos + jnp.arange(n)) % cap
    data = jax.tree.map(lambda d, x: d.at[idx].set(x), buf.data, batch)
    return Buffer(data=data, pos=(buf.pos + n) % cap, size=jnp.minimum(buf.size + n, cap))


def sample(buf: Buffer, key: jax.Array, batch_size: int) -> Any:
    """`batch_size` transitions drawn uniformly with replacement from the filled slots."""
    idx = jax.random.randint(key, (batch_size,), 0, jnp.maximum(buf.size, 1))
    return jax.tree.map(lambda d: d[idx], buf.data)


class SequenceStep(struct.PyTreeNode):
    """One step of a replayed chunk: a transition and whether its observation
    opens an episode (where a recurrent state restarts from zero)."""

    transition: Any  # one transition, e.g. `Transition`
    first: jax.Array  # [] bool


@struct.dataclass
class SequenceBuffer:
    """Completed chunks (sampled) and the chunk each stream is writing (not
    sampled until it is complete). Chunks of one stream follow each other in
    time; a chunk may span an episode boundary (the step pytree says where)."""

    data: Any  # pytree, each leaf [chunks, seq_len, ...]: completed chunks
    start: Any  # pytree, each leaf [chunks, ...]: the carry entering each chunk's first step
    open_data: Any  # pytree, each leaf [streams, seq_len, ...]: the chunks being written
    open_start: Any  # pytree, each leaf [streams, ...]
    t: jax.Array  # [] int32: steps written to the open chunks
    pos: jax.Array  # [] int32: next chunk slot
    size: jax.Array  # [] int32: completed chunks held


def sequence_init(step: Any, start: Any, chunks: int, seq_len: int, streams: int) -> SequenceBuffer:
    """An empty buffer of `chunks` chunks of `seq_len` steps shaped like
    `step` (one step of one stream), each with a carry shaped like `start`,
    written by `streams` envs side by side."""
    for name, v in (("chunks", chunks), ("seq_len", seq_len), ("streams", streams)):
        if v < 1:
            raise ValueError(f"sequence buffer: {name} must be >= 1, got {v}")
    if chunks < streams:
        # Each completion writes `streams` chunks at once, into distinct slots.
        raise ValueError(f"sequence buffer: chunks ({chunks}) must be >= streams ({streams})")

    def zeros(lead: tuple[int, ...]):
        return lambda x: jnp.zeros(lead + jnp.shape(x), jnp.asarray(x).dtype)

    return SequenceBuffer(
        data=jax.tree.map(zeros((chunks, seq_len)), step),
        start=jax.tree.map(zeros((chunks,)), start),
        open_data=jax.tree.map(zeros((streams, seq_len)), step),
        open_start=jax.tree.map(zeros((streams,)), start),
        t=jnp.zeros((), jnp.int32),
        pos=jnp.zeros((), jnp.int32),
        size=jnp.zeros((), jnp.int32),
    )


def sequence_add(buf: SequenceBuffer, step: Any, start: Any) -> SequenceBuffer:
    """Appends one step of every stream (`step`, each leaf `[streams, ...]`);
    `start` (`[streams, ...]`) is the carry entering this step, kept where
    it opens a chunk. When the open chunks fill up they move to the ring."""
    chunks, seq_len = jax.tree.leaves(buf.data)[0].shape[:2]
    streams = jax.tree.leaves(buf.open_data)[0].shape[0]
    opening = buf.t == 0
    open_start = jax.tree.map(lambda o, s: jnp.where(opening, s, o), buf.open_start, start)
    open_data = jax.tree.map(lambda o, x: o.at[:, buf.t].set(x), buf.open_data, step)
    t = buf.t + 1
    full = t == seq_len
    # Out-of-range slots are dropped: the ring is written only when the chunks
    # are complete, without a `lax.cond` (a select of the whole ring under vmap).
    idx = jnp.where(full, (buf.pos + jnp.arange(streams)) % chunks, chunks)
    put = lambda d, x: d.at[idx].set(x, mode="drop")
    return SequenceBuffer(
        data=jax.tree.map(put, buf.data, open_data),
        start=jax.tree.map(put, buf.start, open_start),
        open_data=open_data,
        open_start=open_start,
        t=jnp.where(full, 0, t),
        pos=jnp.where(full, (buf.pos + streams) % chunks, buf.pos),
        size=jnp.where(full, jnp.minimum(buf.size + streams, chunks), buf.size),
    )


def sequence_sample(buf: SequenceBuffer, key: jax.Array, batch_size: int) -> tuple[Any, Any]:
    """`(steps, start)`: `batch_size` completed chunks drawn uniformly with
    replacement (each leaf `[batch_size, seq_len, ...]`) and their start
    carries (`[batch_size, ...]`). All zeros while no chunk is complete."""
    idx = jax.random.randint(key, (batch_size,), 0, jnp.maximum(buf.size, 1))
    return jax.tree.map(lambda d: d[idx], buf.data), jax.tree.map(lambda d: d[idx], buf.start)
