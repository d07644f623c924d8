"""Network building blocks shared by the learners."""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp


class MLP(nn.Module):
    """ReLU MLP; the last layer is linear."""

    features: Sequence[int]
    out: int

    @nn.compact
    def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
        for f in self.features:
            x = nn.relu(nn.Dense(f)(x))
        return nn.Dense(self.out)(x)


class RecurrentQ(nn.Module):
    """A recurrent action-value network, EPyMARL's `RNNAgent`: Dense -> ReLU
    -> GRUCell -> Dense. One step: `(h [..., hidden], x [..., in]) -> (h'
    [..., hidden], q [..., out])`; unroll it over time with `lax.scan`. The
    caller zeroes `h` where an episode starts.

    The recurrent kernels start LeCun-normal, as the input kernels, not
    flax's orthogonal default: orthogonal init runs a QR factorisation, and
    `train.py` vmaps `init` over seeds, where jaxlib's batched CPU LAPACK QR
    deadlocked a 2-seed run (gdb: both XLA Eigen workers parked in
    `ParallelBatchMap` under `lapack_sgeqrf_ffi`; the race of the MJX
    Cholesky in benchmarks/RESULTS.md). A square LeCun-normal matrix has
    spectral radius about 1 too (the circular law)."""

    hidden: int
    out: int

    @nn.compact
    def __call__(self, h: jnp.ndarray, x: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
        x = nn.relu(nn.Dense(self.hidden)(x))
        gru = nn.GRUCell(features=self.hidden, recurrent_kernel_init=nn.initializers.lecun_normal())
        h, _ = gru(h, x)
        return h, nn.Dense(self.out)(h)


def reset_where(h: jnp.ndarray, first: jnp.ndarray) -> jnp.ndarray:
    """Zeroes the recurrent state `h [*batch, ...]` where `first [*batch]`
    (bool) marks an episode's first step."""
    first = first.reshape(first.shape + (1,) * (h.ndim - first.ndim))
    return jnp.where(first, jnp.zeros_like(h), h)


def unroll(step, h0: jnp.ndarray, x: jnp.ndarray, next_x: jnp.ndarray, first: jnp.ndarray):
    """A recurrent `step(h, x) -> (h', q)` over a chunk, time the leading axis:
    `x`, `next_x [T, *batch, in]`, `first [T, *batch]`, `h0 [*batch, hidden]`
    the state entering the chunk. Returns `(q, q_next)`, each `[T, *batch, out]`:
    `q[t]` at `x[t]` and `q_next[t]` at `next_x[t]` (the observation after step
    t, pre-reset where the episode ended), both from the state that has seen
    the episode up to step t, as acting saw it; `h` is zeroed where `first`.
    Where no episode ended at t, `q_next[t]` equals `q[t + 1]`: computing it
    apart costs one more step but serves the chunk's last step and episode
    ends (truncation bootstraps from the pre-reset observation) alike."""

    def body(h, inputs):
        x_t, next_t, first_t = inputs
        h, q = step(reset_where(h, first_t), x_t)
        _, q_next = step(h, next_t)
        return h, (q, q_next)

    _, (q, q_next) = jax.lax.scan(body, h0, (x, next_x, first))
    return q, q_next
