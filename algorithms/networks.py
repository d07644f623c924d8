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


def orthonormal_columns(a: jnp.ndarray) -> jnp.ndarray:
    """The Q of a's QR factorisation with R's diagonal positive, for `a [m, n]`,
    m >= n, full column rank: Gram-Schmidt, each column orthogonalised twice
    against the ones before it ("twice is enough", Giraud et al. 2005), in
    plain XLA ops (no LAPACK call; see `orthogonal`)."""
    n = a.shape[1]

    def column(j, q):
        v = jax.lax.dynamic_index_in_dim(a, j, axis=1, keepdims=False)
        for _ in range(2):
            v = v - q @ (q.T @ v)  # q's columns from j on are still zero
        return jax.lax.dynamic_update_index_in_dim(q, v / jnp.sqrt(jnp.sum(v * v)), j, axis=1)

    return jax.lax.fori_loop(0, n, column, jnp.zeros_like(a))


def orthogonal(scale: float = 1.0) -> nn.initializers.Initializer:
    """flax's `nn.initializers.orthogonal(scale)` (Saxe et al. 2014: a
    Gaussian matrix's Q, signs fixed by R's diagonal, so Haar-distributed),
    for 2-D kernels, without its QR factorisation. jaxlib 0.10's batched CPU
    LAPACK kernels hand their batch to the XLA thread pool they run on and
    block until it is done, so when as many of them run at once as the pool
    has threads (two on a 2-core machine), the process hangs. `train.py` vmaps
    `init` over seeds, which batches every layer's QR; MAPPO's 5-seed
    `init` on coverage-4x5 hung so (gdb: both `tf_XLAEigen` workers in
    `jax::ParallelBatchMap` under `lapack_sorgqr_ffi`), as RecurrentQ's GRU
    init had on 2 seeds before. It draws the same Gaussian matrix from the
    key as flax does, so its kernels equal flax's to float rounding."""

    def init(key, shape, dtype=jnp.float32):
        if len(shape) != 2:
            raise ValueError(f"orthogonal: expected a 2-D kernel shape, got {shape}")
        rows, cols = shape
        a = jax.random.normal(key, (max(rows, cols), min(rows, cols)), jnp.float32)
        q = orthonormal_columns(a)
        q = q.T if rows < cols else q
        return (scale * q).astype(dtype)

    return init


def orthogonal_gate(gates: int, scale: float = 1.0) -> nn.initializers.Initializer:
    """One gate's kernel `[in, hidden]` of a recurrent cell whose `gates` kernels the
    reference stacks into one matrix and initialises orthogonal as a whole (PyTorch's
    `orthogonal_` on `nn.GRU`'s `[3 hidden, in]` weights): `hidden` columns of an
    orthogonal `[in, gates * hidden]` matrix, so each gate is distributed as one block of
    the stacked matrix (of about `1 / sqrt(gates)` the gain of an orthogonal matrix of its
    own when `in <= hidden`, as in the recurrent learners). flax draws each gate from a key
    of its own, so the gates are independent blocks, not blocks of one matrix."""

    def init(key, shape, dtype=jnp.float32):
        if len(shape) != 2:
            raise ValueError(f"orthogonal_gate: expected a 2-D kernel shape, got {shape}")
        rows, cols = shape
        return orthogonal(scale)(key, (rows, gates * cols), dtype)[:, :cols]

    return init


class RecurrentQ(nn.Module):
    """A recurrent action-value network, EPyMARL's `RNNAgent`: Dense -> ReLU
    -> GRUCell -> Dense. One step: `(h [..., hidden], x [..., in]) -> (h'
    [..., hidden], q [..., out])`; unroll it over time with `lax.scan`. The
    caller zeroes `h` where an episode starts.

    The recurrent kernels start LeCun-normal, as the input kernels, not
    flax's orthogonal default: that runs a QR factorisation, which deadlocked
    a 2-seed run (see `orthogonal`). A square LeCun-normal matrix has
    spectral radius about 1 too (the circular law)."""

    hidden: int
    out: int

    @nn.compact
    def __call__(self, h: jnp.ndarray, x: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
        x = nn.relu(nn.Dense(self.hidden)(x))
        gru = nn.GRUCell(features=self.hidden, recurrent_kernel_init=nn.initializers.lecun_normal())
        h, _ = gru(h, x)
        return h, nn.Dense(self.out)(h)


def reset_where(h, first: jnp.ndarray):
    """Zeroes the recurrent state `h` (an array `[*batch, ...]` or a pytree
    of them) where `first [*batch]` (bool) marks an episode's first step."""

    def reset(x):
        f = first.reshape(first.shape + (1,) * (x.ndim - first.ndim))
        return jnp.where(f, jnp.zeros_like(x), x)

    return jax.tree.map(reset, h)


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
