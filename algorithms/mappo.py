"""MAPPO: PPO with a centralised value function (Yu et al. 2022, "The
Surprising Effectiveness of PPO in Cooperative Multi-Agent Games",
https://arxiv.org/abs/2103.01955; reference code
https://github.com/marlbenchmark/on-policy). IPPO (`algorithms/ippo.py`) is
this learner with the value on the agent's own observation.

One actor and one critic, each shared by all agents and told which agent it
serves by a one-hot id:

    pi(a_i | o_i, id_i)          the decentralised policy (all `act` needs)
    V(x_i)                       x_i = value_input of agent i (below)

`value_input` (the paper's "value function inputs", its suggestion 2):
"agent_specific" concatenates the env's global state, agent i's observation
and its id (the paper's AS state: the global state plus the agent-specific
features a team state lacks); "global" is the global state and id;
"local" is o_i and id (IPPO). Each agent's value predicts its own
discounted return (navigation's rewards have a shared coverage term and
individual collision/proximity terms).

One iteration, all in JAX (`lax.scan` over time, vmap over the env batch):

1. collect `rollout_len` steps in each of `num_envs` auto-resetting envs,
   sampling from the actor, and store log-probs and (normalised) values;
2. GAE (Schulman et al. 2016) on the denormalised values, bootstrapping at
   truncations from V of the pre-reset state (`info["final_obs"]`,
   `info["final_global_state"]`); only termination zeroes the bootstrap;
3. value normalisation (suggestion 1): the critic regresses normalised
   returns, with the running mean/std of the returns as in the reference's
   `ValueNorm` (debiased exponential moving averages, beta 0.99999, variance
   floored at 1e-2); values are denormalised for GAE;
4. `epochs` passes over the batch in `num_minibatches` minibatches, the
   batch shuffled before each pass when there are several (suggestion 3:
   few epochs, one minibatch), each a step of the clipped
   surrogate (suggestion 4: clip 0.2) with an entropy bonus on the actor and
   the clipped Huber value loss on the critic, separate Adam optimisers and
   gradient-norm clips, as in the reference. Advantages are normalised over
   the whole batch before the epochs.

The paper's fifth suggestion, death masking, does not apply: no agent of
these tasks leaves an episode before the others.

Networks follow the reference's MLP: LayerNorm on the input, ReLU hidden
layers each followed by LayerNorm, orthogonal initialisation (gain sqrt 2;
0.01 on the policy's output layer, 1 on the value's), zero biases.

`recurrent` (off by default) gives actor and critic the reference's rMAPPO
form (`use_recurrent_policy`): the same MLP, then a GRU over the agent's
input history (each agent's own hidden state, weights shared), LayerNorm,
and the output layer, for partially observable tasks. The hidden states live
in the `Runner` ([num_envs, A, rnn_hidden] each), are carried through the
rollout, stored at each step (the state entering it) and zeroed where an
episode starts. The critic's bootstrap value at a truncation continues its
hidden state on the pre-reset input. The update cuts each (env, agent)'s
rollout, the rollouts laid end to end, into chunks of `data_chunk_length`
steps (the reference's recurrent generator), starts each chunk, and each
(env, agent) rollout a chunk crosses into, from the stored hidden state
(truncated backpropagation through time within the chunk), zeroes it at
episode starts as the rollout did, and draws the minibatches from the
chunks. With unchanged parameters the unroll reproduces the rollout's
log-probs and values, so the first ratio is 1. `policy_init` returns the
actor's hidden state `{"actor_h": [A, rnn_hidden]}` (zeros), `act` carries
it on; the feed-forward policy's carry is empty.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Sequence
from typing import Literal, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

from algorithms import networks
from mamujoco_tasks import core, wrappers

ValueInput = Literal["agent_specific", "global", "local"]


@dataclasses.dataclass(frozen=True)
class Config:
    num_envs: int = 32
    """Envs collected in parallel (the env batch)."""
    rollout_len: int = 100
    """Env steps per env in one iteration; with `num_envs` 32: 3200 env steps per update,
    the batch of the reference's MPE spread runs (128 rollout threads x 25 steps)."""
    lr: float = 1e-4
    """Adam learning rate of actor and critic (seed paper: 1e-4; the reference's MPE runs use 7e-4)."""
    gamma: float = 0.95
    """Discount (seed paper: 0.95; the reference: 0.99)."""
    gae_lambda: float = 0.95
    """GAE lambda (reference: 0.95)."""
    clip_eps: float = 0.2
    """PPO ratio clip epsilon, also the value clip (paper suggestion 4 and reference: 0.2)."""
    value_clip: bool = True
    """Clip the value update around the collection-time value (reference: use_clipped_value_loss)."""
    epochs: int = 10
    """Passes over each batch (reference MPE spread: 10; the paper: 15 on easy tasks, 10 or 5 on hard)."""
    num_minibatches: int = 1
    """Minibatches per epoch (paper suggestion 3 and reference: 1, no splitting)."""
    entropy_coef: float = 0.01
    """Entropy bonus of the actor loss (reference: 0.01)."""
    value_coef: float = 1.0
    """Weight of the value loss (reference: value_loss_coef 1)."""
    huber_delta: float = 10.0
    """Huber threshold of the value loss, on normalised returns (reference: 10)."""
    max_grad_norm: float = 10.0
    """Global gradient-norm clip, of actor and critic separately (reference: 10)."""
    adam_eps: float = 1e-5
    """Adam epsilon (reference: opti_eps 1e-5)."""
    value_norm: bool = True
    """Normalise value targets by the running mean/std of the returns (paper suggestion 1;
    reference: use_valuenorm)."""
    value_norm_beta: float = 0.99999
    """Per-update decay of the return statistics (reference ValueNorm: 0.99999)."""
    value_input: ValueInput = "agent_specific"
    """Critic input: agent_specific (global state, own obs, id; paper suggestion 2), global
    (global state, id) or local (own obs, id: IPPO)."""
    hidden: tuple[int, ...] = (64, 64)
    """Hidden widths of actor and critic (reference: hidden_size 64, layer_N 1: two layers)."""
    layer_norm: bool = True
    """LayerNorm on the input and after each hidden layer (reference: use_feature_normalization),
    and on the GRU's output when recurrent (the reference's RNNLayer)."""
    recurrent: bool = False
    """A GRU after the MLP of actor and critic, over each agent's input history (reference:
    use_recurrent_policy, the rMAPPO of its MPE scripts); off: the feed-forward networks."""
    rnn_hidden: int = 64
    """GRU width of actor and critic when recurrent (reference: hidden_size 64, recurrent_N 1)."""
    data_chunk_length: int = 10
    """Steps per training chunk when recurrent: backpropagation through time runs within a chunk,
    which starts from the hidden state stored at its first step (reference: data_chunk_length 10)."""


def validate(config: Config, env) -> None:
    """Raises ValueError naming the first bad field."""
    for name in ("num_envs", "rollout_len", "epochs", "num_minibatches"):
        if getattr(config, name) < 1:
            raise ValueError(f"{name} must be >= 1, got {getattr(config, name)}")
    for name in ("lr", "huber_delta", "max_grad_norm", "adam_eps", "clip_eps"):
        if not getattr(config, name) > 0:
            raise ValueError(f"{name} must be > 0, got {getattr(config, name)}")
    for name in ("entropy_coef", "value_coef"):
        if getattr(config, name) < 0:
            raise ValueError(f"{name} must be >= 0, got {getattr(config, name)}")
    for name in ("gamma", "gae_lambda"):
        if not 0.0 <= getattr(config, name) <= 1.0:
            raise ValueError(f"{name} must be in [0, 1], got {getattr(config, name)}")
    if not 0.0 < config.value_norm_beta < 1.0:
        raise ValueError(f"value_norm_beta must be in (0, 1), got {config.value_norm_beta}")
    if config.value_input not in ("agent_specific", "global", "local"):
        raise ValueError(f"value_input must be agent_specific, global or local, got {config.value_input!r}")
    if not config.hidden or any(h < 1 for h in config.hidden):
        raise ValueError(f"hidden widths must be >= 1, got {config.hidden}")
    needs = ("num_agents", "observation_size", "action_size")
    needs += () if config.value_input == "local" else ("global_state",)
    for attr in needs:
        if not hasattr(env, attr):
            raise ValueError(f"env: this learner needs a discrete-action multi-agent env with {attr!r}")
    if env.action_size < 2:
        raise ValueError(f"env: needs discrete actions (action_size >= 2), got {env.action_size}")
    samples = config.num_envs * config.rollout_len * env.num_agents
    if samples % config.num_minibatches:
        raise ValueError(
            f"num_minibatches ({config.num_minibatches}) must divide num_envs * rollout_len * num_agents "
            f"(= {samples}, the samples of one iteration)"
        )
    for name in ("rnn_hidden", "data_chunk_length"):
        if getattr(config, name) < 1:
            raise ValueError(f"{name} must be >= 1, got {getattr(config, name)}")
    if config.recurrent:
        if samples % config.data_chunk_length:
            raise ValueError(
                f"data_chunk_length ({config.data_chunk_length}) must divide num_envs * rollout_len * "
                f"num_agents (= {samples}, the steps of one iteration cut into chunks)"
            )
        chunks = samples // config.data_chunk_length
        if chunks % config.num_minibatches:
            raise ValueError(
                f"num_minibatches ({config.num_minibatches}) must divide the {chunks} chunks of one iteration "
                f"(num_envs * rollout_len * num_agents / data_chunk_length)"
            )


# -- the losses, as pure functions (tested on hand-worked values) -----------


def ppo_clip_loss(log_prob, old_log_prob, advantage, clip_eps):
    """Clipped surrogate (Schulman et al. 2017, eq. 7), to minimise:
    -mean(min(r A, clip(r, 1 - eps, 1 + eps) A)), r = exp(log_prob - old_log_prob).
    Returns (loss, fraction of samples whose ratio lies outside 1 +- eps)."""
    ratio = jnp.exp(log_prob - old_log_prob)
    surrogate = jnp.minimum(ratio * advantage, jnp.clip(ratio, 1.0 - clip_eps, 1.0 + clip_eps) * advantage)
    return -surrogate.mean(), (jnp.abs(ratio - 1.0) > clip_eps).mean()


def huber(error, delta):
    """0.5 e^2 for |e| <= delta, delta (|e| - delta / 2) beyond (the reference's huber_loss)."""
    a = jnp.abs(error)
    return jnp.where(a <= delta, 0.5 * error**2, delta * (a - 0.5 * delta))


def value_loss(value, old_value, target, clip_eps, huber_delta):
    """The reference's clipped value loss: mean of max(huber(target - V), huber(target - V_clipped)),
    V_clipped = old_value + clip(V - old_value, -eps, eps); `clip_eps` None: no clip."""
    loss = huber(target - value, huber_delta)
    if clip_eps is not None:
        clipped = old_value + jnp.clip(value - old_value, -clip_eps, clip_eps)
        loss = jnp.maximum(loss, huber(target - clipped, huber_delta))
    return loss.mean()


def gae(reward, value, next_value, terminated, done, gamma, lam):
    """Generalised advantage estimates and returns, time on the leading axis (all [T, ...]).

    next_value is V of the state each step reached (the pre-reset one where an
    episode ended), so a truncation bootstraps; `terminated` zeroes it; `done`
    (terminated or truncated) stops the recursion at the episode boundary:
        delta_t = r_t + gamma (1 - terminated_t) V(s'_t) - V(s_t)
        A_t     = delta_t + gamma lam (1 - done_t) A_{t+1},   A_T = 0
    Returns (advantages, returns = advantages + value).
    """
    term = terminated.astype(reward.dtype)
    cont = 1.0 - done.astype(reward.dtype)

    def back(next_adv, x):
        r, v, nv, t, c = x
        adv = r + gamma * (1.0 - t) * nv - v + gamma * lam * c * next_adv
        return adv, adv

    _, adv = jax.lax.scan(back, jnp.zeros_like(reward[0]), (reward, value, next_value, term, cont), reverse=True)
    return adv, adv + value


MAX_UNROLL = 32
"""Longest chunk `unroll` unrolls in full; longer ones loop, as compile time grows with the
unrolled length (the reference's data_chunk_length is 10)."""


def unroll(cell, stored, inputs, start, restart):
    """`cell(h, x) -> (h, y)` over time-major sequences: `stored [L, B, H]` the hidden states
    stored at collection, `inputs [L, B, ...]`, `start` and `restart [L, B]` bool; returns
    `y [L, B, ...]`. The state entering step t is `stored[t]` where `restart[t]` (a chunk's first
    step), zero where `start[t]` (an episode begins: the reference's masks), else the state the
    cell returned at t - 1; gradients flow through the chain, not into the stored states.

    A chunk of up to `MAX_UNROLL` steps is unrolled in full, not looped: on CPU the recurrent
    learning test's configuration trains 1.3 times as fast (benchmarks/RESULTS.md, "Recurrent
    MAPPO's chunks unrolled"); the sums are the same up to float32 rounding."""

    def step(h, x):
        h_stored, inp, s, r = x
        h = jnp.where(r[..., None], h_stored, jnp.where(s[..., None], 0.0, h))
        return cell(h, inp)

    xs = (stored, inputs, start, restart)
    _, y = jax.lax.scan(step, jnp.zeros_like(stored[0]), xs, unroll=stored.shape[0] <= MAX_UNROLL)
    return y


class ValueNorm(struct.PyTreeNode):
    """Running statistics of the value targets (the reference's ValueNorm):
    exponential moving averages of x and x^2 and their debiasing weight."""

    mean: jax.Array  # []
    mean_sq: jax.Array  # []
    debias: jax.Array  # []

    @classmethod
    def init(cls) -> ValueNorm:
        z = jnp.zeros((), jnp.float32)
        return cls(mean=z, mean_sq=z, debias=z)

    def update(self, x: jax.Array, beta: float) -> ValueNorm:
        """One update with the batch mean of x and x^2, weight (1 - beta)."""
        return ValueNorm(
            mean=beta * self.mean + (1.0 - beta) * x.mean(),
            mean_sq=beta * self.mean_sq + (1.0 - beta) * (x**2).mean(),
            debias=beta * self.debias + (1.0 - beta),
        )

    def stats(self) -> tuple[jax.Array, jax.Array]:
        """(mean, std), debiased; the variance floored at 1e-2 as in the reference."""
        d = jnp.maximum(self.debias, 1e-5)
        mean = self.mean / d
        return mean, jnp.sqrt(jnp.maximum(self.mean_sq / d - mean**2, 1e-2))

    def normalize(self, x):
        mean, std = self.stats()
        return (x - mean) / std

    def denormalize(self, x):
        mean, std = self.stats()
        return x * std + mean


# -- networks ----------------------------------------------------------------


class PPONet(nn.Module):
    """The reference's MLP base with its output layer (see the module docstring)."""

    features: Sequence[int]
    out: int
    out_gain: float
    layer_norm: bool = True

    @nn.compact
    def __call__(self, x):
        norm = (lambda y: nn.LayerNorm(epsilon=1e-5)(y)) if self.layer_norm else (lambda y: y)
        x = norm(x)
        for f in self.features:
            x = norm(nn.relu(nn.Dense(f, kernel_init=networks.orthogonal(math.sqrt(2.0)))(x)))
        return nn.Dense(self.out, kernel_init=networks.orthogonal(self.out_gain))(x)


class RecurrentPPONet(nn.Module):
    """The reference's recurrent actor/critic (R_Actor, R_Critic): the MLP of `PPONet`, a GRU
    (each gate's weights a block of an orthogonal matrix of the three stacked, as the
    reference's, zero biases), LayerNorm on its output, the output layer.
    `(h [..., rnn_hidden], x [..., D]) -> (h', out [..., out])`."""

    features: Sequence[int]
    rnn_hidden: int
    out: int
    out_gain: float
    layer_norm: bool = True

    @nn.compact
    def __call__(self, h, x):
        norm = (lambda y: nn.LayerNorm(epsilon=1e-5)(y)) if self.layer_norm else (lambda y: y)
        x = norm(x)
        for f in self.features:
            x = norm(nn.relu(nn.Dense(f, kernel_init=networks.orthogonal(math.sqrt(2.0)))(x)))
        ortho = networks.orthogonal_gate(3)  # blocks of the reference's orthogonal stacked weights
        h, y = nn.GRUCell(self.rnn_hidden, kernel_init=ortho, recurrent_kernel_init=ortho)(h, x)
        return h, nn.Dense(self.out, kernel_init=networks.orthogonal(self.out_gain))(norm(y))


# -- carries -----------------------------------------------------------------


class Hidden(NamedTuple):
    """GRU states of the recurrent actor and critic, one per env and agent."""

    actor: jax.Array  # [..., A, rnn_hidden]
    critic: jax.Array  # [..., A, rnn_hidden]


class Transition(NamedTuple):
    """One env step of the batch (leading [T, E] axes once collected)."""

    actor_in: jax.Array  # [A, O + A] observation and agent id
    value_in: jax.Array  # [A, V] the critic's input
    action: jax.Array  # [A] int32
    log_prob: jax.Array  # [A] under the collecting policy
    value: jax.Array  # [A] normalised value at collection
    next_value: jax.Array  # [A] normalised value of the state reached (pre-reset where the episode ended)
    reward: jax.Array  # [A]
    terminated: jax.Array  # [] bool: no bootstrap
    done: jax.Array  # [] bool: terminated or truncated, ends the GAE recursion
    hidden: Hidden | None = None  # [A, rnn_hidden] each: the GRU states entering this step (recurrent)


class Sample(NamedTuple):
    """One agent's training sample (leading [N] axis, N = T E A); recurrent: one chunk of
    `data_chunk_length` steps (leading [C, L] axes, C = T E A / L)."""

    actor_in: jax.Array
    value_in: jax.Array
    action: jax.Array
    log_prob: jax.Array
    value: jax.Array  # normalised, for the value clip
    advantage: jax.Array  # normalised over the batch
    target: jax.Array  # normalised return
    hidden: Hidden | None = None  # [C, L, rnn_hidden] each: the stored GRU states
    start: jax.Array | None = None  # [C, L] bool: an episode begins (the state is zeroed)
    restart: jax.Array | None = None  # [C, L] bool: the unroll takes the stored state


@struct.dataclass
class Params:
    actor: dict
    critic: dict


@struct.dataclass
class OptStates:
    actor: optax.OptState
    critic: optax.OptState


@struct.dataclass
class Runner:
    params: Params
    opt: OptStates
    value_norm: ValueNorm
    env_state: core.State  # batched: leading [num_envs] axis
    key: jax.Array
    step: jax.Array  # [] int32 env steps so far (summed over the batch)
    hidden: Hidden | None = None  # recurrent: [num_envs, A, rnn_hidden] each, for env_state's obs


class MAPPO:
    """The Learner of algorithms/base.py for MAPPO (and IPPO with value_input="local")."""

    def __init__(self, config: Config, env):
        validate(config, env)
        self.config = config
        self.env = env
        self.benv = wrappers.batched(env, config.num_envs)
        self.num_agents = env.num_agents
        self.steps_per_iteration = config.num_envs * config.rollout_len
        if config.recurrent:
            net = functools.partial(RecurrentPPONet, config.hidden, config.rnn_hidden, layer_norm=config.layer_norm)
        else:
            net = functools.partial(PPONet, config.hidden, layer_norm=config.layer_norm)
        self.actor = net(env.action_size, out_gain=0.01)
        self.critic = net(1, out_gain=1.0)
        tx = optax.chain(optax.clip_by_global_norm(config.max_grad_norm), optax.adam(config.lr, eps=config.adam_eps))
        self.actor_tx = self.critic_tx = tx

    # -- network inputs ------------------------------------------------------
    def _ids(self, batch_shape):
        return jnp.broadcast_to(jnp.eye(self.num_agents), batch_shape + (self.num_agents, self.num_agents))

    def actor_inputs(self, obs: jax.Array) -> jax.Array:
        """`[..., A, O] -> [..., A, O + A]`: each agent's observation and one-hot id."""
        return jnp.concatenate([obs, self._ids(obs.shape[:-2])], axis=-1)

    def value_inputs(self, obs: jax.Array, gstate: jax.Array | None) -> jax.Array:
        """`obs [..., A, O]`, `gstate [..., G]` -> `[..., A, V]` per `config.value_input`."""
        batch = obs.shape[:-2]
        parts = []
        if self.config.value_input != "local":
            parts.append(jnp.broadcast_to(gstate[..., None, :], batch + (self.num_agents, gstate.shape[-1])))
        if self.config.value_input != "global":
            parts.append(obs)
        return jnp.concatenate(parts + [self._ids(batch)], axis=-1)

    def _global_states(self, env_state) -> jax.Array | None:
        if self.config.value_input == "local":
            return None
        return jax.vmap(self.env.global_state)(env_state)

    def logits(self, actor_params, actor_in: jax.Array) -> jax.Array:
        """Logits `[..., action_size]` of the feed-forward actor."""
        return self.actor.apply(actor_params, actor_in)

    def value(self, critic_params, value_in: jax.Array) -> jax.Array:
        """Normalised values `[...]` of inputs `[..., V]` (the feed-forward critic)."""
        return self.critic.apply(critic_params, value_in)[..., 0]

    def _actor_step(self, actor_params, h, actor_in):
        """`(h', logits)`; h is None (and stays None) for the feed-forward actor."""
        if h is None:
            return None, self.logits(actor_params, actor_in)
        return self.actor.apply(actor_params, h, actor_in)

    def _critic_step(self, critic_params, h, value_in):
        """`(h', normalised value)`; h is None for the feed-forward critic."""
        if h is None:
            return None, self.value(critic_params, value_in)
        h, v = self.critic.apply(critic_params, h, value_in)
        return h, v[..., 0]

    def zero_hidden(self, batch_shape: tuple[int, ...] = ()) -> Hidden | None:
        """The hidden states at an episode's start, `[*batch_shape, A, rnn_hidden]` each; None
        for the feed-forward networks."""
        if not self.config.recurrent:
            return None
        z = jnp.zeros(batch_shape + (self.num_agents, self.config.rnn_hidden), jnp.float32)
        return Hidden(actor=z, critic=z)

    # -- Learner protocol ----------------------------------------------------
    def init(self, key: jax.Array) -> Runner:
        k_actor, k_critic, k_env, key = jax.random.split(key, 4)
        env_state = self.benv.reset(k_env)
        one = jax.tree.map(lambda x: x[:1], env_state)
        actor_in, value_in = self.actor_inputs(one.obs), self.value_inputs(one.obs, self._global_states(one))
        hidden = self.zero_hidden((self.config.num_envs,))
        if hidden is None:
            actor = self.actor.init(k_actor, actor_in)
            critic = self.critic.init(k_critic, value_in)
        else:
            actor = self.actor.init(k_actor, hidden.actor[:1], actor_in)
            critic = self.critic.init(k_critic, hidden.critic[:1], value_in)
        params = Params(actor=actor, critic=critic)
        return Runner(
            params=params,
            opt=OptStates(actor=self.actor_tx.init(actor), critic=self.critic_tx.init(critic)),
            value_norm=ValueNorm.init(),
            env_state=env_state,
            key=key,
            step=jnp.zeros((), jnp.int32),
            hidden=hidden,
        )

    def _collect_step(self, params: Params, carry, key):
        env_state, hidden = carry
        actor_in = self.actor_inputs(env_state.obs)  # [E, A, O + A]
        value_in = self.value_inputs(env_state.obs, self._global_states(env_state))
        actor_h, logits = self._actor_step(params.actor, None if hidden is None else hidden.actor, actor_in)
        critic_h, value = self._critic_step(params.critic, None if hidden is None else hidden.critic, value_in)
        logp_all = jax.nn.log_softmax(logits)
        action = jax.random.categorical(key, logp_all).astype(jnp.int32)  # [E, A]
        nxt = self.benv.step(env_state, action)
        gs_next = None if self.config.value_input == "local" else nxt.info["final_global_state"]
        # The pre-reset state continues this step's critic state: V of the state reached.
        _, next_value = self._critic_step(params.critic, critic_h, self.value_inputs(nxt.info["final_obs"], gs_next))
        tr = Transition(
            actor_in=actor_in,
            value_in=value_in,
            action=action,
            log_prob=jnp.take_along_axis(logp_all, action[..., None], axis=-1)[..., 0],
            value=value,
            next_value=next_value,
            reward=nxt.reward,
            terminated=nxt.terminated,
            done=nxt.done,
            hidden=hidden,
        )
        if hidden is not None:  # a new episode starts where this one ended: its states from zero
            keep = ~nxt.done[:, None, None]
            hidden = Hidden(actor=jnp.where(keep, actor_h, 0.0), critic=jnp.where(keep, critic_h, 0.0))
        return (nxt, hidden), tr

    def rollout(self, params: Params, env_state, hidden: Hidden | None, key: jax.Array):
        """`((env_state, hidden), transitions [rollout_len, num_envs, ...])`."""

        def step(carry, k):
            return self._collect_step(params, carry, k)

        return jax.lax.scan(step, (env_state, hidden), jax.random.split(key, self.config.rollout_len))

    def collect(
        self, params: Params, env_state, key: jax.Array, hidden: Hidden | None = None
    ) -> tuple[core.State, Transition]:
        """`rollout_len` steps of the sampling policy in the batched env: the final env state and
        the transitions, `[rollout_len, num_envs, ...]`. Recurrent: from the hidden states
        `hidden` (default: zeros, as at episode starts)."""
        if hidden is None:
            hidden = self.zero_hidden((self.config.num_envs,))
        (env_state, _), traj = self.rollout(params, env_state, hidden, key)
        return env_state, traj

    def samples(self, traj: Transition, advantage: jax.Array, target: jax.Array) -> Sample:
        """The training samples of one rollout (`traj [T, E, ...]`, `advantage`, `target [T, E, A]`):
        one per agent and step, `[T E A, ...]`; recurrent: chunks `[T E A / L, L, ...]` of
        `L = data_chunk_length` consecutive steps of each (env, agent)'s rollout, the rollouts
        end to end (the reference's recurrent generator), with the stored hidden states, the
        episode starts, and where the unroll takes the stored state (each chunk's first step
        and each rollout's first step)."""
        c = self.config

        def flat(x):  # [T, E, A, ...] -> [T E A, ...]
            return x.reshape((-1,) + x.shape[3:])

        def chunks(x):  # [T, E, A, ...] -> [E, A, T, ...] -> [C, L, ...]
            x = jnp.moveaxis(x, 0, 2)
            return x.reshape((-1, c.data_chunk_length) + x.shape[3:])

        cut = chunks if c.recurrent else flat
        sample = Sample(
            actor_in=cut(traj.actor_in),
            value_in=cut(traj.value_in),
            action=cut(traj.action),
            log_prob=cut(traj.log_prob),
            value=cut(traj.value),
            advantage=cut(advantage),
            target=cut(target),
        )
        if not c.recurrent:
            return sample
        shape = traj.action.shape  # [T, E, A]
        # An episode starts at step t where step t - 1 ended one; the first step of the rollout
        # takes its stored state (zeroed at collection if it began an episode).
        start = jnp.concatenate([jnp.zeros_like(traj.done[:1]), traj.done[:-1]])
        start = jnp.broadcast_to(start[..., None], shape)
        restart = jnp.broadcast_to((jnp.arange(shape[0]) == 0)[:, None, None], shape)
        return sample._replace(
            hidden=jax.tree.map(chunks, traj.hidden),
            start=chunks(start),
            restart=chunks(restart).at[:, 0].set(True),
        )

    def outputs(self, params: Params, batch: Sample) -> tuple[jax.Array, jax.Array]:
        """`(logits, normalised values)` of a batch of samples; recurrent: of chunks, each unrolled
        from its stored hidden states (`unroll`)."""
        if batch.hidden is None:
            return self.logits(params.actor, batch.actor_in), self.value(params.critic, batch.value_in)

        def seq(x):  # [C, L, ...] <-> [L, C, ...]
            return jnp.swapaxes(x, 0, 1)

        start, restart = seq(batch.start), seq(batch.restart)

        def run(cell, stored, inputs):
            return seq(unroll(cell, seq(stored), seq(inputs), start, restart))

        logits = run(lambda h, x: self._actor_step(params.actor, h, x), batch.hidden.actor, batch.actor_in)
        value = run(lambda h, x: self._critic_step(params.critic, h, x), batch.hidden.critic, batch.value_in)
        return logits, value

    def loss(self, params: Params, batch: Sample):
        """Actor loss (clipped surrogate minus entropy bonus) plus `value_coef` times the value loss;
        the actor's gradient comes only from the first, the critic's only from the second."""
        c = self.config
        logits, v = self.outputs(params, batch)
        logp_all = jax.nn.log_softmax(logits)
        log_prob = jnp.take_along_axis(logp_all, batch.action[..., None], axis=-1)[..., 0]
        entropy = -(jnp.exp(logp_all) * logp_all).sum(-1).mean()
        policy, clip_frac = ppo_clip_loss(log_prob, batch.log_prob, batch.advantage, c.clip_eps)
        vloss = value_loss(v, batch.value, batch.target, c.clip_eps if c.value_clip else None, c.huber_delta)
        metrics = {
            "loss/policy": policy,
            "loss/value": vloss,
            "loss/entropy": entropy,
            "train/clip_frac": clip_frac,
            "train/approx_kl": (batch.log_prob - log_prob).mean(),
        }
        return policy - c.entropy_coef * entropy + c.value_coef * vloss, metrics

    def _minibatch_step(self, carry, batch: Sample):
        params, opt = carry
        grads, metrics = jax.grad(self.loss, has_aux=True)(params, batch)
        a_up, a_opt = self.actor_tx.update(grads.actor, opt.actor, params.actor)
        c_up, c_opt = self.critic_tx.update(grads.critic, opt.critic, params.critic)
        params = Params(actor=optax.apply_updates(params.actor, a_up), critic=optax.apply_updates(params.critic, c_up))
        metrics["train/actor_grad_norm"] = optax.global_norm(grads.actor)
        metrics["train/critic_grad_norm"] = optax.global_norm(grads.critic)
        return (params, OptStates(actor=a_opt, critic=c_opt)), metrics

    def iterate(self, runner: Runner) -> tuple[Runner, dict[str, jax.Array]]:
        c = self.config
        key, k_collect, k_epochs = jax.random.split(runner.key, 3)
        params = runner.params

        (env_state, hidden), traj = self.rollout(params, runner.env_state, runner.hidden, k_collect)

        # GAE on denormalised values (the statistics they were predicted under), then the targets
        # normalised by the statistics updated with this batch's returns.
        norm = runner.value_norm
        denorm = norm.denormalize if c.value_norm else (lambda x: x)
        adv, returns = gae(
            traj.reward,
            denorm(traj.value),
            denorm(traj.next_value),
            traj.terminated[..., None],
            traj.done[..., None],
            c.gamma,
            c.gae_lambda,
        )
        if c.value_norm:
            norm = norm.update(returns, c.value_norm_beta)
            target = norm.normalize(returns)
        else:
            target = returns
        adv = (adv - adv.mean()) / (adv.std() + 1e-5)

        data = self.samples(traj, adv, target)
        n = data.action.shape[0]  # samples, or chunks when recurrent

        def epoch(carry, k):
            # One minibatch is the whole batch, whose mean loss no order changes: no shuffle. Its
            # sort and gather took 10% of MAPPO's training time at the defaults (benchmarks/RESULTS.md).
            if c.num_minibatches == 1:
                shuffled = data
            else:
                perm = jax.random.permutation(k, n)
                shuffled = jax.tree.map(lambda x: x[perm], data)
            mbs = jax.tree.map(lambda x: x.reshape((c.num_minibatches, -1) + x.shape[1:]), shuffled)
            return jax.lax.scan(self._minibatch_step, carry, mbs)

        (params, opt), metrics = jax.lax.scan(epoch, (params, runner.opt), jax.random.split(k_epochs, c.epochs))
        metrics = jax.tree.map(jnp.mean, metrics)
        mean, std = norm.stats()
        metrics.update(
            {
                "train/episode_return": env_state.info["returned_episode_return"].mean(),
                "train/value_norm_mean": mean,
                "train/value_norm_std": std,
                "train/return_mean": returns.mean(),
            }
        )
        runner = Runner(
            params=params,
            opt=opt,
            value_norm=norm,
            env_state=env_state,
            key=key,
            step=runner.step + self.steps_per_iteration,
            hidden=hidden,
        )
        return runner, metrics

    def policy_params(self, runner: Runner):
        return runner.params.actor

    def policy_init(self, params, env_state, key) -> dict:
        """`{}`; recurrent: `{"actor_h": [A, rnn_hidden]}`, zeros (an episode's start)."""
        hidden = self.zero_hidden()
        return {} if hidden is None else {"actor_h": hidden.actor}

    def policy_logits(self, params, carry, env_state) -> tuple[jax.Array, dict]:
        """`(logits [A, action_size], carry)` of the actor on one unbatched env state."""
        h, logits = self._actor_step(params, carry.get("actor_h"), self.actor_inputs(env_state.obs))
        return logits, carry if h is None else {"actor_h": h}

    def act(self, params, carry, env_state, key, greedy: bool):
        logits, carry = self.policy_logits(params, carry, env_state)
        if greedy:
            return jnp.argmax(logits, axis=-1).astype(jnp.int32), carry
        return jax.random.categorical(key, logits).astype(jnp.int32), carry


def make_learner(config: Config, env) -> MAPPO:
    """MAPPO on `env` (an unbatched MultiAgentEnv with discrete actions)."""
    return MAPPO(config, env)
