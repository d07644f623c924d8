"""Network building blocks shared by the learners."""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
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
