"""Value-decomposition parts shared by QMIX and R-PS.

- `QMixer`: the monotonic mixing network of QMIX (Rashid et al. 2018,
  https://arxiv.org/abs/1803.11485): hypernetworks on the global state give
  non-negative weights, so `dQ_tot / dQ_i >= 0` for every agent.
- `double_q_target`: the TD target of seed eq. 15 with double Q-learning
  (online argmax, target evaluation).
- `epsilon_greedy` and `linear_epsilon`: exploration for per-agent utilities.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp


class QMixer(nn.Module):
    """`Q_tot(s, Q_1..Q_A)`: a two-layer mixing net whose weights come from
    hypernetworks on the global state `s`. Absolute values keep the weights
    non-negative and ELU is monotone, so `Q_tot` is monotone in each `Q_i`.

    Call with `agent_qs [..., A]` (each agent's chosen-action utility) and
    `state [..., S]`; returns `[...]`."""

    embed_dim: int = 32
    """Width of the mixing layer."""
    hyper_hidden: int = 64
    """Hidden width of the hypernetworks that make the mixing weights."""

    @nn.compact
    def __call__(self, agent_qs: jax.Array, state: jax.Array) -> jax.Array:
        a = agent_qs.shape[-1]
        hyper = lambda out, name: nn.Sequential(
            [nn.Dense(self.hyper_hidden, name=f"{name}_0"), nn.relu, nn.Dense(out, name=f"{name}_1")]
        )
        w1 = jnp.abs(hyper(a * self.embed_dim, "hyper_w1")(state)).reshape(state.shape[:-1] + (a, self.embed_dim))
        b1 = nn.Dense(self.embed_dim, name="hyper_b1")(state)
        w2 = jnp.abs(hyper(self.embed_dim, "hyper_w2")(state))
        # The state-dependent bias of the output (a value function V(s)) needs no sign constraint.
        b2 = hyper(1, "hyper_b2")(state)[..., 0]
        hidden = nn.elu(jnp.einsum("...a,...ae->...e", agent_qs, w1) + b1)
        return jnp.einsum("...e,...e->...", hidden, w2) + b2


def double_q_target(
    reward: jax.Array,
    terminated: jax.Array,
    gamma: float,
    next_q_online: jax.Array,
    next_q_target: jax.Array,
    mix_target,
) -> jax.Array:
    """`r + gamma (1 - terminated) Q_tot^-(s', argmax_a' Q_i(o'_i, a'))`.

    `reward`, `terminated`: `[B]`; `next_q_online`, `next_q_target`: per-agent
    utilities at the next step, `[B, A, num_actions]`, from the online and the
    target networks; `mix_target(qs [B, A]) -> [B]` is the target mixer on the
    next global state. Truncated steps keep the bootstrap (`terminated` only cuts it)."""
    greedy = jnp.argmax(next_q_online, axis=-1)  # [B, A]
    chosen = jnp.take_along_axis(next_q_target, greedy[..., None], axis=-1)[..., 0]
    next_tot = mix_target(chosen)
    return reward + gamma * (1.0 - terminated.astype(reward.dtype)) * next_tot


def linear_epsilon(step: jax.Array, start: float, end: float, decay_steps: int) -> jax.Array:
    """`start` at step 0, linearly to `end` at `decay_steps`, `end` after."""
    frac = jnp.clip(step / max(decay_steps, 1), 0.0, 1.0)
    return start + frac * (end - start)


def epsilon_greedy(key: jax.Array, q: jax.Array, epsilon: jax.Array) -> jax.Array:
    """Per-agent epsilon-greedy actions from utilities `q [..., num_actions]`;
    returns int32 `[...]`."""
    k_explore, k_random = jax.random.split(key)
    greedy = jnp.argmax(q, axis=-1)
    random = jax.random.randint(k_random, greedy.shape, 0, q.shape[-1])
    explore = jax.random.uniform(k_explore, greedy.shape) < epsilon
    return jnp.where(explore, random, greedy).astype(jnp.int32)
