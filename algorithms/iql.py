"""Independent Q-learning (IQL, Tan 1993) with deep Q-networks: each agent
treats the others as part of the environment and learns its own action
values from its own observation.

One Q-network is shared by all agents (parameter sharing) and told which
agent it is acting for by a one-hot agent id appended to the observation,
`Q(o_i, onehot(i)) -> [action_size]`. On top of DQN (Mnih et al. 2015):

- double Q-learning (van Hasselt et al. 2016): the online network picks the
  next action, the target network values it;
- a target network copied from the online one every `target_update_interval`
  env steps (Polyak-averaged when `tau < 1`);
- epsilon-greedy exploration, linearly annealed over env steps;
- a uniform replay buffer (`algorithms/replay.py`) of team transitions.

With `recurrent` (EPyMARL's recurrent agents, for partially observable
tasks) the shared network is a GRU over each agent's observation history
(`networks.RecurrentQ`: Dense -> GRUCell -> Dense, one-hot id in the
input), `Q(o_i^{<=t}, onehot(i))`. Each env's agents' GRU states live in
the Runner (and in `act`'s carry), zeroed where an episode starts. The
replay holds chunks of `seq_len` consecutive steps per env
(`replay.SequenceBuffer`) with the GRU state that entered each chunk,
stored as acting had it (R2D2's stored state, no burn-in); a gradient
step unrolls the online and the target network over `batch_size //
seq_len` chunks from that state and takes the double-Q TD error of every
step. Nothing is masked: every stored step is a real env step (the envs
auto-reset, so chunks need no padding); an episode start inside a chunk
zeroes the state there, `terminated` cuts the bootstrap, and a truncated
step bootstraps from its pre-reset observation, read by the GRU state of
its own episode.

One iteration steps the whole env batch once (`steps_per_iteration =
num_envs` env steps), stores the `num_envs` transitions and then takes
`updates_per_iteration` gradient steps once `learning_starts` env steps
have been collected. Truncated episodes bootstrap from the pre-reset
observation (`info["final_obs"]`); only `terminated` cuts the bootstrap.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from algorithms import networks, replay
from mamujoco_tasks import core, wrappers


@dataclasses.dataclass(frozen=True)
class Config:
    lr: float = 1e-4
    """Adam learning rate (paper: 1e-4)."""
    gamma: float = 0.95
    """Discount factor (paper: 0.95)."""
    buffer_size: int = 10000
    """Replay capacity in team transitions, one per env step (paper: 10000)."""
    num_envs: int = 16
    """Parallel env instances stepped together (the env batch)."""
    batch_size: int = 128
    """Team transitions per gradient step (each gives one sample per agent)."""
    hidden: tuple[int, ...] = (64, 64)
    """Hidden layer widths of the feed-forward Q-network (unused with `recurrent`)."""
    epsilon_start: float = 1.0
    """Exploration rate at the start of training."""
    epsilon_end: float = 0.05
    """Exploration rate after `epsilon_decay_steps`; also used by `act(greedy=False)`."""
    epsilon_decay_steps: int = 50_000
    """Env steps over which epsilon is annealed linearly."""
    learning_starts: int = 1000
    """Env steps collected before the first gradient step."""
    updates_per_iteration: int = 4
    """Gradient steps per iteration (one iteration = `num_envs` env steps): one per
    4 env steps. Measured on navigation-2-v1, 5 seeds, 200k env steps
    (experiments/LEARNING.md): normalised score 0.30 with 1, 0.40 with 2, 0.65
    with 4 (the paper fixes lr, gamma and the buffer, not this ratio)."""
    target_update_interval: int = 1000
    """Env steps between target-network updates (rounded to whole iterations)."""
    tau: float = 1.0
    """Target update rate: 1 copies the online network, < 1 is Polyak averaging."""
    max_grad_norm: float = 10.0
    """Global gradient-norm clip."""
    recurrent: bool = False
    """A GRU Q-network over each agent's observation history, trained on
    replayed chunks of `seq_len` steps (the module docstring); off: the
    feed-forward network on the current observation."""
    rnn_hidden: int = 64
    """With `recurrent`: width of the Dense and GRU layers (EPyMARL's
    rnn_hidden_dim 64)."""
    seq_len: int = 8
    """With `recurrent`: steps per replayed chunk. A gradient step takes
    batch_size // seq_len chunks (16 at the defaults: the feed-forward
    learner's 128 transitions per step, from 16 places in the buffer),
    which holds buffer_size // seq_len chunks (the same 10000 transitions).
    8 is a choice, not a measurement: long enough to learn from a few
    steps of history (the stored state carries what came before), short
    enough that the state stored at a chunk's start is rarely stale."""


Transition = replay.Transition  # one team transition (algorithms/replay.py)


class Runner(struct.PyTreeNode):
    params: Any
    target_params: Any
    opt_state: Any
    buffer: replay.Buffer
    env_state: core.State  # batched: leading [num_envs] axis
    key: jax.Array
    iteration: jax.Array  # [] int32
    hidden: Any = None  # [num_envs, A, rnn_hidden] GRU states after each env's last step; None unless recurrent


def _validate(config: Config, env) -> None:
    for name in (
        "buffer_size",
        "num_envs",
        "batch_size",
        "epsilon_decay_steps",
        "updates_per_iteration",
        "target_update_interval",
        "rnn_hidden",
        "seq_len",
    ):
        if getattr(config, name) < 1:
            raise ValueError(f"iql config: {name} must be >= 1, got {getattr(config, name)}")
    if config.learning_starts < 0:
        raise ValueError(f"iql config: learning_starts must be >= 0, got {config.learning_starts}")
    if config.batch_size > config.buffer_size:
        raise ValueError(
            f"iql config: batch_size ({config.batch_size}) must not exceed buffer_size ({config.buffer_size})"
        )
    if config.recurrent and config.batch_size < config.seq_len:
        raise ValueError(
            f"iql config: batch_size ({config.batch_size}) must be >= seq_len ({config.seq_len}) with recurrent "
            "(a gradient step takes batch_size // seq_len chunks)"
        )
    if config.recurrent and config.buffer_size // config.seq_len < config.num_envs:
        raise ValueError(
            f"iql config: buffer_size // seq_len ({config.buffer_size // config.seq_len} chunks) must be >= "
            f"num_envs ({config.num_envs}) with recurrent (each env writes its own chunks)"
        )
    if any(h < 1 for h in config.hidden):
        raise ValueError(f"iql config: hidden widths must be >= 1, got {config.hidden}")
    for name in ("lr", "max_grad_norm"):
        if not getattr(config, name) > 0:
            raise ValueError(f"iql config: {name} must be > 0, got {getattr(config, name)}")
    if not 0 <= config.gamma <= 1:
        raise ValueError(f"iql config: gamma must be in [0, 1], got {config.gamma}")
    if not 0 < config.tau <= 1:
        raise ValueError(f"iql config: tau must be in (0, 1], got {config.tau}")
    for name in ("epsilon_start", "epsilon_end"):
        if not 0 <= getattr(config, name) <= 1:
            raise ValueError(f"iql config: {name} must be in [0, 1], got {getattr(config, name)}")
    for attr in ("num_agents", "observation_size", "action_size"):
        if not hasattr(env, attr):
            raise ValueError(f"iql needs env.{attr}; {type(env).__name__} has none")


def with_agent_ids(obs: jax.Array) -> jax.Array:
    """`[..., A, obs_dim] -> [..., A, obs_dim + A]`: appends each agent's one-hot id."""
    a = obs.shape[-2]
    ids = jnp.broadcast_to(jnp.eye(a, dtype=obs.dtype), obs.shape[:-2] + (a, a))
    return jnp.concatenate([obs, ids], axis=-1)


def double_q_targets(
    reward: jax.Array, terminated: jax.Array, q_next_online: jax.Array, q_next_target: jax.Array, gamma: float
) -> jax.Array:
    """`r + gamma (1 - terminated) Q_target(s', argmax_a Q_online(s', a))`.

    reward [B, A], terminated [B], q_next_* [B, A, action_size] -> [B, A].
    """
    best = jnp.argmax(q_next_online, axis=-1)
    q_next = jnp.take_along_axis(q_next_target, best[..., None], axis=-1)[..., 0]
    return reward + gamma * (1.0 - terminated.astype(reward.dtype))[:, None] * q_next


def td_loss(q_fn, params, target_params, batch: Transition, gamma: float) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Mean squared double-Q TD error over the batch and the agents.
    `q_fn(params, obs [B, A, obs_dim]) -> [B, A, action_size]`."""
    q = q_fn(params, batch.obs)
    q_taken = jnp.take_along_axis(q, batch.action[..., None], axis=-1)[..., 0]  # [B, A]
    target = double_q_targets(
        batch.reward, batch.terminated, q_fn(params, batch.next_obs), q_fn(target_params, batch.next_obs), gamma
    )
    td = q_taken - jax.lax.stop_gradient(target)
    return jnp.mean(td**2), {"train/q_mean": q_taken.mean(), "train/td_abs": jnp.abs(td).mean()}


def sequence_td_loss(
    unroll_fn, params, target_params, chunk: replay.SequenceStep, h0: jax.Array, gamma: float
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """`td_loss` over replayed chunks, every step of every chunk. `chunk`:
    `SequenceStep` of `Transition`s, each field `[B, T, ...]`; `h0 [B, A, H]`
    the stored states entering the chunks; `unroll_fn(params, chunk, h0) ->
    (q, q_next)`, each `[B, T, A, action_size]` (`networks.unroll`). The
    online and the target network both unroll from `h0`."""
    tr = chunk.transition
    q, q_next_online = unroll_fn(params, chunk, h0)
    _, q_next_target = unroll_fn(target_params, chunk, h0)
    q_taken = jnp.take_along_axis(q, tr.action[..., None], axis=-1)[..., 0]  # [B, T, A]
    flat = lambda x: x.reshape((-1,) + x.shape[2:])  # [B, T, ...] -> [B * T, ...]
    target = double_q_targets(
        flat(tr.reward), flat(tr.terminated), flat(q_next_online), flat(q_next_target), gamma
    ).reshape(q_taken.shape)
    td = q_taken - jax.lax.stop_gradient(target)
    return jnp.mean(td**2), {"train/q_mean": q_taken.mean(), "train/td_abs": jnp.abs(td).mean()}


def epsilon_greedy(key: jax.Array, q: jax.Array, epsilon: jax.Array) -> jax.Array:
    """Per agent: a uniform random action with probability epsilon, else argmax. q [A, n] -> [A] int32."""
    k_explore, k_action = jax.random.split(key)
    a, n = q.shape
    explore = jax.random.uniform(k_explore, (a,)) < epsilon
    random_action = jax.random.randint(k_action, (a,), 0, n)
    return jnp.where(explore, random_action, jnp.argmax(q, axis=-1)).astype(jnp.int32)


class IQL:
    """The Learner of algorithms/base.py for independent Q-learning."""

    def __init__(self, config: Config, env):
        _validate(config, env)
        self.config = config
        self.env = env
        self.benv = wrappers.batched(env, config.num_envs)
        if config.recurrent:
            self.network = networks.RecurrentQ(hidden=config.rnn_hidden, out=env.action_size)
        else:
            self.network = networks.MLP(features=config.hidden, out=env.action_size)
        self.chunks_per_batch = config.batch_size // config.seq_len  # with recurrent
        self.optimizer = optax.chain(optax.clip_by_global_norm(config.max_grad_norm), optax.adam(config.lr))
        self.steps_per_iteration = config.num_envs
        self.target_every = max(1, config.target_update_interval // config.num_envs)  # in iterations

    # -- pieces ------------------------------------------------------------
    def q_values(self, params, obs: jax.Array) -> jax.Array:
        """`[..., A, obs_dim] -> [..., A, action_size]`."""
        return self.network.apply(params, with_agent_ids(obs))

    def q_step(self, params, h: jax.Array, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Recurrent: `h [..., A, rnn_hidden]`, `obs [..., A, obs_dim]` -> `(h', q [..., A, action_size])`."""
        return self.network.apply(params, h, with_agent_ids(obs))

    def unroll_q(self, params, chunk: replay.SequenceStep, h0: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Recurrent: `(q, q_next)`, each `[B, T, A, action_size]`, over chunks
        `[B, T, ...]` from their start states `h0 [B, A, rnn_hidden]`."""
        time_major = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), chunk)
        tr = time_major.transition
        step = lambda h, obs: self.q_step(params, h, obs)
        q, q_next = networks.unroll(step, h0, tr.obs, tr.next_obs, time_major.first)
        return jnp.swapaxes(q, 0, 1), jnp.swapaxes(q_next, 0, 1)

    def epsilon(self, iteration: jax.Array) -> jax.Array:
        """Linear anneal from epsilon_start to epsilon_end over epsilon_decay_steps env steps."""
        c = self.config
        frac = jnp.clip(iteration * self.steps_per_iteration / c.epsilon_decay_steps, 0.0, 1.0)
        return c.epsilon_start + frac * (c.epsilon_end - c.epsilon_start)

    def _example_transition(self) -> Transition:
        a, o = self.env.num_agents, self.env.observation_size
        return Transition(
            obs=jnp.zeros((a, o)),
            action=jnp.zeros(a, jnp.int32),
            reward=jnp.zeros(a),
            next_obs=jnp.zeros((a, o)),
            terminated=jnp.zeros((), bool),
        )

    # -- Learner protocol --------------------------------------------------
    def init(self, key: jax.Array) -> Runner:
        c = self.config
        k_net, k_env, key = jax.random.split(key, 3)
        a, o = self.env.num_agents, self.env.observation_size
        if c.recurrent:
            h = jnp.zeros((a, c.rnn_hidden))
            params = self.network.init(k_net, h, jnp.zeros((a, o + a)))
            step = replay.SequenceStep(transition=self._example_transition(), first=jnp.zeros((), bool))
            buffer = replay.sequence_init(step, h, c.buffer_size // c.seq_len, c.seq_len, c.num_envs)
            hidden = jnp.zeros((c.num_envs, a, c.rnn_hidden))
        else:
            params = self.network.init(k_net, jnp.zeros((a, o + a)))
            buffer = replay.init(self._example_transition(), c.buffer_size)
            hidden = None
        return Runner(
            params=params,
            target_params=params,
            opt_state=self.optimizer.init(params),
            buffer=buffer,
            env_state=self.benv.reset(k_env),
            key=key,
            iteration=jnp.zeros((), jnp.int32),
            hidden=hidden,
        )

    def iterate(self, runner: Runner) -> tuple[Runner, dict[str, jax.Array]]:
        c = self.config
        key, k_act, k_update = jax.random.split(runner.key, 3)
        state = runner.env_state
        eps = self.epsilon(runner.iteration)
        if c.recurrent:
            first = state.step_count == 0  # [E]: these obs open an episode
            h = networks.reset_where(runner.hidden, first)
            hidden, q = self.q_step(runner.params, h, state.obs)
        else:
            hidden, q = None, self.q_values(runner.params, state.obs)  # [E, A, n]
        actions = jax.vmap(epsilon_greedy, in_axes=(0, 0, None))(jax.random.split(k_act, c.num_envs), q, eps)
        next_state = self.benv.step(state, actions)
        transition = Transition(
            obs=state.obs,
            action=actions,
            reward=next_state.reward,
            next_obs=next_state.info["final_obs"],
            terminated=next_state.terminated,
        )
        if c.recurrent:
            buffer = replay.sequence_add(runner.buffer, replay.SequenceStep(transition=transition, first=first), h)
        else:
            buffer = replay.add_batch(runner.buffer, transition)

        def grad_step(carry, k):
            params, opt_state = carry
            if c.recurrent:
                chunk, h0 = replay.sequence_sample(buffer, k, self.chunks_per_batch)
                loss_fn = lambda p: sequence_td_loss(self.unroll_q, p, runner.target_params, chunk, h0, c.gamma)
            else:
                batch = replay.sample(buffer, k, c.batch_size)
                loss_fn = lambda p: td_loss(self.q_values, p, runner.target_params, batch, c.gamma)
            (loss, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
            updates, opt_state = self.optimizer.update(grads, opt_state, params)
            aux = {"train/loss": loss, "train/grad_norm": optax.global_norm(grads), **aux}
            return (optax.apply_updates(params, updates), opt_state), aux

        def learn(_):
            (params, opt_state), aux = jax.lax.scan(
                grad_step, (runner.params, runner.opt_state), jax.random.split(k_update, c.updates_per_iteration)
            )
            return params, opt_state, jax.tree.map(jnp.mean, aux)

        def wait(_):
            zeros = {k: jnp.zeros(()) for k in ("train/loss", "train/grad_norm", "train/q_mean", "train/td_abs")}
            return runner.params, runner.opt_state, zeros

        env_steps = (runner.iteration + 1) * self.steps_per_iteration
        ready = env_steps >= c.learning_starts
        if c.recurrent:  # and a batch's worth of completed chunks
            ready = ready & (buffer.size >= self.chunks_per_batch)
        params, opt_state, aux = jax.lax.cond(ready, learn, wait, None)

        iteration = runner.iteration + 1
        update_target = iteration % self.target_every == 0
        target_params = jax.tree.map(
            lambda t, p: jnp.where(update_target, c.tau * p + (1 - c.tau) * t, t), runner.target_params, params
        )
        metrics = {
            "train/episode_return": next_state.info["returned_episode_return"].mean(),
            "train/epsilon": eps,
            **aux,
        }
        runner = Runner(
            params=params,
            target_params=target_params,
            opt_state=opt_state,
            buffer=buffer,
            env_state=next_state,
            key=key,
            iteration=iteration,
            hidden=hidden,
        )
        return runner, metrics

    def policy_params(self, runner: Runner) -> Any:
        return runner.params

    def policy_init(self, params: Any, env_state: core.State, key: jax.Array) -> dict:
        """`{}`, or with `recurrent` `{"hidden": [A, rnn_hidden]}` zeros."""
        if self.config.recurrent:
            return {"hidden": jnp.zeros((self.env.num_agents, self.config.rnn_hidden))}
        return {}

    def act(
        self, params: Any, carry: dict, env_state: core.State, key: jax.Array, greedy: bool
    ) -> tuple[jax.Array, dict]:
        if self.config.recurrent:
            # Zeroed where an episode starts, so the carry may run on through auto-resets.
            h = networks.reset_where(carry["hidden"], env_state.step_count == 0)
            h, q = self.q_step(params, h, env_state.obs)
            carry = {"hidden": h}
        else:
            q = self.q_values(params, env_state.obs)
        if greedy:
            return jnp.argmax(q, axis=-1).astype(jnp.int32), carry
        return epsilon_greedy(key, q, jnp.asarray(self.config.epsilon_end)), carry


def make_learner(config: Config, env) -> IQL:
    """IQL on `env` (an unbatched MultiAgentEnv with discrete actions)."""
    return IQL(config, env)
