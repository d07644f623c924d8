"""QMIX: monotonic value decomposition (Rashid et al. 2018,
https://arxiv.org/abs/1803.11485), the backbone of R-PS (seed section 3).

Per-agent utilities `Q_i(o_i, id_i, .)` come from one feed-forward network
shared by all agents (the agent id one-hot tells them apart); the mixer
(`algorithms/mixers.py`) turns the chosen utilities into `Q_tot(s, a)` on
the global state. Off-policy, from a replay buffer of whole team transitions:

    L = (r_team + gamma (1 - terminated) Q_tot^-(s', argmax_a' Q_i(o'_i, a')) - Q_tot(s, a))^2

(seed eq. 15 without the intrinsic term), double Q (online argmax, target
evaluation), target networks by Polyak averaging every
`target_update_interval` updates (`tau = 1`: the periodic copy of eq. 15).

Team reward: the MEAN of the agents' rewards, so Q_tot keeps one agent's
scale at every team size; it ranks policies as the sum does.

One iteration: `rollout_len` epsilon-greedy steps in each of `num_envs`
auto-resetting envs, then `updates_per_iteration` gradient steps on
`batch_size` transitions.

With `recurrent` (EPyMARL's recurrent agents, for partially observable
tasks) the utility network is a GRU over each agent's observation history
(`networks.RecurrentQ`: Dense -> GRUCell -> Dense, one-hot id in the
input). Each env's agents' GRU states live in the Runner (and in `act`'s
carry), zeroed where an episode starts. The replay holds chunks of
`seq_len` consecutive team steps per env, global states included
(`replay.SequenceBuffer`), with the GRU state that entered each chunk,
stored as acting had it (R2D2's stored state, no burn-in); a gradient step
unrolls the online and the target utility networks over `batch_size //
seq_len` chunks from that state, mixes every step on its global state and
takes the TD error above at every step. Nothing is masked: every stored
step is a real env step (the envs auto-reset, so chunks need no padding);
an episode start inside a chunk zeroes the state there, `terminated` cuts
the bootstrap, and a truncated step bootstraps from its pre-reset
observation and state, the utilities read by the GRU state of its own
episode. R-PS (`algorithms/rps.py`) trains its recurrent heads the same way.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import struct

from algorithms import mixers, networks, replay
from algorithms.networks import MLP
from mamujoco_tasks.wrappers import batched


@dataclasses.dataclass(frozen=True)
class Config:
    num_envs: int = 16
    """Envs collected in parallel (the env batch)."""
    rollout_len: int = 4
    """Env steps per env in one iteration."""
    updates_per_iteration: int = 16
    """Gradient steps per iteration: with the defaults one per 4 env steps, IQL's
    ratio. Measured on navigation-2-v1, 5 seeds, 200k env steps
    (experiments/LEARNING.md): normalised score 0.33 with 4, 0.43 with 16 (the
    paper fixes lr, gamma and the buffer, not this ratio)."""
    lr: float = 1e-4
    """Adam learning rate (paper: 1e-4)."""
    gamma: float = 0.95
    """Discount (paper: 0.95)."""
    buffer_size: int = 10000
    """Replay capacity in team transitions (paper: 10000)."""
    batch_size: int = 128
    """Team transitions per gradient step."""
    learning_starts: int = 1000
    """Env steps (summed over the batch) collected before the first update."""
    hidden: tuple[int, ...] = (64, 64)
    """Hidden widths of the feed-forward per-agent utility network (unused with `recurrent`)."""
    mixer_embed: int = 32
    """Width of the mixing layer."""
    mixer_hyper_hidden: int = 64
    """Hidden width of the mixer's hypernetworks."""
    eps_start: float = 1.0
    """Exploration epsilon at the start."""
    eps_end: float = 0.05
    """Exploration epsilon after the decay (also used by non-greedy `act`)."""
    eps_decay_steps: int = 50_000
    """Env steps (summed over the batch) of the linear epsilon decay."""
    target_update_interval: int = 250
    """Gradient steps between target-network updates: 250 at one update per 4
    env steps copies every 1000 env steps, IQL's interval. Measured on
    navigation-2-v1, 5 seeds (benchmarks/time_to_competence.py,
    experiments/LEARNING.md): normalised score 0.53 (worst seed 0.49) at 200k
    env steps and 0.66 at 324k with 250, against 0.41 and 0.57 with 50 (a
    copy every 200 env steps)."""
    tau: float = 1.0
    """Polyak weight of a target update; 1 copies the online networks."""
    max_grad_norm: float = 10.0
    """Global gradient-norm clip."""
    reward_scale: float = 1.0
    """Multiplies the team reward in the TD target. Sparse tasks with small
    rewards (foraging: 1 / (number of food levels) per item) learn much faster
    when the reward stands well above the initial error of Q_tot."""
    recurrent: bool = False
    """A GRU utility network over each agent's observation history, trained
    on replayed chunks of `seq_len` steps (the module docstring); off: the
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


def validate(config: Config, env) -> None:
    """Raises ValueError naming the first bad field (R-PS's Config too)."""
    counts = ("num_envs", "rollout_len", "updates_per_iteration", "buffer_size", "batch_size", "rnn_hidden", "seq_len")
    for name in counts:
        if getattr(config, name) < 1:
            raise ValueError(f"{name} must be >= 1, got {getattr(config, name)}")
    for name in ("lr", "mixer_embed", "mixer_hyper_hidden", "target_update_interval", "max_grad_norm", "reward_scale"):
        if getattr(config, name) <= 0:
            raise ValueError(f"{name} must be > 0, got {getattr(config, name)}")
    if any(h < 1 for h in config.hidden):
        raise ValueError(f"hidden widths must be >= 1, got {config.hidden}")
    if config.batch_size > config.buffer_size:
        raise ValueError(f"batch_size ({config.batch_size}) must not exceed buffer_size ({config.buffer_size})")
    if config.recurrent:
        if config.batch_size < config.seq_len:
            raise ValueError(
                f"batch_size ({config.batch_size}) must be >= seq_len ({config.seq_len}) with recurrent "
                "(a gradient step takes batch_size // seq_len chunks)"
            )
        if config.buffer_size // config.seq_len < config.num_envs:
            raise ValueError(
                f"buffer_size // seq_len ({config.buffer_size // config.seq_len} chunks) must be >= num_envs "
                f"({config.num_envs}) with recurrent (each env writes its own chunks)"
            )
    if config.learning_starts < 0 or config.eps_decay_steps < 0:
        raise ValueError("learning_starts and eps_decay_steps must be >= 0")
    if not 0.0 <= config.gamma < 1.0:
        raise ValueError(f"gamma must be in [0, 1), got {config.gamma}")
    if not 0.0 < config.tau <= 1.0:
        raise ValueError(f"tau must be in (0, 1], got {config.tau}")
    if not (0.0 <= config.eps_end <= 1.0 and 0.0 <= config.eps_start <= 1.0):
        raise ValueError(f"eps_start and eps_end must be in [0, 1], got {config.eps_start}, {config.eps_end}")
    for attr in ("num_agents", "observation_size", "action_size", "global_state"):
        if not hasattr(env, attr):
            raise ValueError(f"env: QMIX needs a discrete-action multi-agent env with {attr!r}")
    if getattr(env, "action_size", 0) < 2:
        raise ValueError(f"env: QMIX needs discrete actions (action_size >= 2), got {env.action_size}")


class Transition(NamedTuple):
    """One team transition (a leading batch axis where batched)."""

    obs: jax.Array  # [A, obs_dim]
    action: jax.Array  # [A] int32
    reward: jax.Array  # [A] per-agent rewards (the team reward is computed in the loss)
    terminated: jax.Array  # [] bool: cuts the bootstrap (truncation does not)
    next_obs: jax.Array  # [A, obs_dim] the pre-reset observation after the step
    state: jax.Array  # [S] global state before the step
    next_state: jax.Array  # [S] pre-reset global state after the step

    @classmethod
    def zeros(cls, num_agents: int, obs_size: int, state_size: int) -> Transition:
        """An all-zero transition: the shape example a replay buffer is made from."""
        a, o, s = num_agents, obs_size, state_size
        return cls(
            obs=jnp.zeros((a, o)),
            action=jnp.zeros((a,), jnp.int32),
            reward=jnp.zeros((a,)),
            terminated=jnp.zeros((), bool),
            next_obs=jnp.zeros((a, o)),
            state=jnp.zeros((s,)),
            next_state=jnp.zeros((s,)),
        )


def team_reward(reward: jax.Array) -> jax.Array:
    """[..., A] -> [...]: the mean over agents (see the module docstring)."""
    return reward.mean(axis=-1)


def agent_ids(num_agents: int, batch_shape: tuple[int, ...] = ()) -> jax.Array:
    """[*batch_shape, A, A] one-hot agent ids."""
    return jnp.broadcast_to(jnp.eye(num_agents), batch_shape + (num_agents, num_agents))


def env_step(benv, env_state, actions: jax.Array):
    """One step of the batched env: `(next env state, Transition [E, ...])`."""
    state = jax.vmap(benv.global_state)(env_state)
    nxt = benv.step(env_state, actions)
    tr = Transition(
        obs=env_state.obs,
        action=actions,
        reward=nxt.reward,
        terminated=nxt.terminated,
        next_obs=nxt.info["final_obs"],
        state=state,
        next_state=nxt.info["final_global_state"],
    )
    return nxt, tr


def collect(benv, env_state, key: jax.Array, policy: Callable, rollout_len: int):
    """`rollout_len` steps of `policy(obs [E, A, O], key) -> actions [E, A]`
    in the batched env; returns the final env state and the transitions,
    flattened to `[rollout_len * E, ...]`."""

    def step(env_state, k):
        return env_step(benv, env_state, policy(env_state.obs, k))

    env_state, traj = jax.lax.scan(step, env_state, jax.random.split(key, rollout_len))
    return env_state, jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), traj)


def collect_recurrent(benv, agent_step: Callable, carry, key: jax.Array, epsilon, rollout_len: int):
    """`rollout_len` epsilon-greedy steps of recurrent agents `agent_step(h,
    obs [E, A, O]) -> (h', utilities [E, A, num_actions])` in every env of
    `benv`, each step written to the sequence buffer with the GRU states that
    entered it. `carry`: `(env_state, hidden, buffer)`, returned advanced."""

    def step(carry, k):
        env_state, hidden, buffer = carry
        first = env_state.step_count == 0  # [E]: these obs open an episode
        h = networks.reset_where(hidden, first)
        hidden, q = agent_step(h, env_state.obs)
        nxt, tr = env_step(benv, env_state, mixers.epsilon_greedy(k, q, epsilon))
        buffer = replay.sequence_add(buffer, replay.SequenceStep(transition=tr, first=first), h)
        return (nxt, hidden, buffer), None

    carry, _ = jax.lax.scan(step, carry, jax.random.split(key, rollout_len))
    return carry


def episode_metrics(env_state) -> dict[str, jax.Array]:
    """Mean over the env batch of the last finished episode's return (summed
    over agents; 0 until an env finishes its first episode)."""
    return {"train/episode_return": env_state.info["returned_episode_return"].mean()}


def polyak(target, online, tau: float):
    return jax.tree.map(lambda t, o: t + tau * (o - t), target, online)


@struct.dataclass
class Params:
    agent: dict  # the shared utility network
    mixer: dict


@struct.dataclass
class Runner:
    params: Params
    target: Params
    opt_state: optax.OptState
    buffer: replay.Buffer
    env_state: object  # batched env State
    key: jax.Array
    step: jax.Array  # [] int32 env steps so far (summed over the batch)
    updates: jax.Array  # [] int32 gradient steps so far
    hidden: object = None  # [num_envs, A, rnn_hidden] GRU states after each env's last step; None unless recurrent


class QMIX:
    def __init__(self, config: Config, env):
        validate(config, env)
        self.config = config
        self.env = env
        self.benv = batched(env, config.num_envs)
        self.num_agents = env.num_agents
        self.steps_per_iteration = config.rollout_len * config.num_envs
        if config.recurrent:
            self.agent_net = networks.RecurrentQ(hidden=config.rnn_hidden, out=env.action_size)
        else:
            self.agent_net = MLP(features=config.hidden, out=env.action_size)
        self.chunks_per_batch = config.batch_size // config.seq_len  # with recurrent
        self.mixer = mixers.QMixer(embed_dim=config.mixer_embed, hyper_hidden=config.mixer_hyper_hidden)
        self.optimizer = optax.chain(optax.clip_by_global_norm(config.max_grad_norm), optax.adam(config.lr))

    # -- networks ----------------------------------------------------------
    def agent_q(self, agent_params, obs: jax.Array) -> jax.Array:
        """`obs [..., A, O]` -> utilities `[..., A, num_actions]`."""
        ids = agent_ids(self.num_agents, obs.shape[:-2])
        return self.agent_net.apply(agent_params, jnp.concatenate([obs, ids], axis=-1))

    def agent_step(self, agent_params, h: jax.Array, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Recurrent: `h [..., A, rnn_hidden]`, `obs [..., A, O]` -> `(h', utilities [..., A, num_actions])`."""
        ids = agent_ids(self.num_agents, obs.shape[:-2])
        return self.agent_net.apply(agent_params, h, jnp.concatenate([obs, ids], axis=-1))

    def unroll_agent(self, agent_params, chunk: replay.SequenceStep, h0: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Recurrent: `(q, q_next)`, each `[B, T, A, num_actions]`, over chunks
        `[B, T, ...]` from their start states `h0 [B, A, rnn_hidden]` (`networks.unroll`)."""
        time_major = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), chunk)
        tr = time_major.transition
        step = lambda h, obs: self.agent_step(agent_params, h, obs)
        q, q_next = networks.unroll(step, h0, tr.obs, tr.next_obs, time_major.first)
        return jnp.swapaxes(q, 0, 1), jnp.swapaxes(q_next, 0, 1)

    def _mixed_td(self, params: Params, target: Params, batch: Transition, q, next_q_online, next_q_target):
        """The TD loss from the agents' utilities at `batch.obs` and (online,
        target) at `batch.next_obs`; any leading batch axes."""
        cfg = self.config
        chosen = jnp.take_along_axis(q, batch.action[..., None], axis=-1)[..., 0]  # [..., A]
        q_tot = self.mixer.apply(params.mixer, chosen, batch.state)
        y = mixers.double_q_target(
            cfg.reward_scale * team_reward(batch.reward),
            batch.terminated,
            cfg.gamma,
            next_q_online,
            next_q_target,
            lambda qs: self.mixer.apply(target.mixer, qs, batch.next_state),
        )
        td = q_tot - jax.lax.stop_gradient(y)
        loss = jnp.mean(td**2)
        return loss, {"loss/td": loss, "train/q_tot": q_tot.mean()}

    def loss(self, params: Params, target: Params, batch: Transition):
        q = self.agent_q(params.agent, batch.obs)
        next_online = self.agent_q(params.agent, batch.next_obs)
        next_target = self.agent_q(target.agent, batch.next_obs)
        return self._mixed_td(params, target, batch, q, next_online, next_target)

    def sequence_loss(self, params: Params, target: Params, chunk: replay.SequenceStep, h0: jax.Array):
        """Recurrent: the TD loss of every step of chunks `[B, T, ...]`, both
        utility networks unrolled from the stored states `h0 [B, A, rnn_hidden]`."""
        q, next_online = self.unroll_agent(params.agent, chunk, h0)
        _, next_target = self.unroll_agent(target.agent, chunk, h0)
        return self._mixed_td(params, target, chunk.transition, q, next_online, next_target)

    # -- Learner protocol --------------------------------------------------
    def init(self, key: jax.Array) -> Runner:
        cfg = self.config
        k_agent, k_mixer, k_env, key = jax.random.split(key, 4)
        a, o = self.num_agents, self.env.observation_size
        s = self.env.global_state_size
        example = Transition.zeros(a, o, s)
        if cfg.recurrent:
            h = jnp.zeros((a, cfg.rnn_hidden))
            agent = self.agent_net.init(k_agent, h, jnp.zeros((a, o + a)))
            step = replay.SequenceStep(transition=example, first=jnp.zeros((), bool))
            buffer = replay.sequence_init(step, h, cfg.buffer_size // cfg.seq_len, cfg.seq_len, cfg.num_envs)
            hidden = jnp.zeros((cfg.num_envs, a, cfg.rnn_hidden))
        else:
            agent = self.agent_net.init(k_agent, jnp.zeros((a, o + a)))
            buffer = replay.init(example, cfg.buffer_size)
            hidden = None
        params = Params(agent=agent, mixer=self.mixer.init(k_mixer, jnp.zeros((a,)), jnp.zeros((s,))))
        return Runner(
            params=params,
            target=params,
            opt_state=self.optimizer.init(params),
            buffer=buffer,
            env_state=self.benv.reset(k_env),
            key=key,
            step=jnp.zeros((), jnp.int32),
            updates=jnp.zeros((), jnp.int32),
            hidden=hidden,
        )

    def _update(self, runner: Runner, key: jax.Array) -> tuple[Runner, dict]:
        cfg = self.config
        if cfg.recurrent:
            chunk, h0 = replay.sequence_sample(runner.buffer, key, self.chunks_per_batch)
            grads, metrics = jax.grad(self.sequence_loss, has_aux=True)(runner.params, runner.target, chunk, h0)
        else:
            batch = replay.sample(runner.buffer, key, cfg.batch_size)
            grads, metrics = jax.grad(self.loss, has_aux=True)(runner.params, runner.target, batch)
        updates, opt_state = self.optimizer.update(grads, runner.opt_state, runner.params)
        params = optax.apply_updates(runner.params, updates)
        n = runner.updates + 1
        target = jax.tree.map(
            lambda t, p: jnp.where(n % cfg.target_update_interval == 0, p, t),
            runner.target,
            polyak(runner.target, params, cfg.tau),
        )
        return runner.replace(params=params, target=target, opt_state=opt_state, updates=n), metrics

    def iterate(self, runner: Runner) -> tuple[Runner, dict[str, jax.Array]]:
        cfg = self.config
        key, k_collect, k_update = jax.random.split(runner.key, 3)
        epsilon = mixers.linear_epsilon(runner.step, cfg.eps_start, cfg.eps_end, cfg.eps_decay_steps)

        if cfg.recurrent:
            runner = self._collect_recurrent(runner, k_collect, epsilon)
            ready = lambda r: (r.step >= cfg.learning_starts) & (r.buffer.size >= self.chunks_per_batch)
        else:

            def policy(obs, k):
                return mixers.epsilon_greedy(k, self.agent_q(runner.params.agent, obs), epsilon)

            env_state, traj = collect(self.benv, runner.env_state, k_collect, policy, cfg.rollout_len)
            runner = runner.replace(env_state=env_state, buffer=replay.add_batch(runner.buffer, traj))
            ready = None
        runner = runner.replace(key=key, step=runner.step + self.steps_per_iteration)
        runner, metrics = update_phase(self._update, runner, k_update, cfg, ready)
        metrics.update(episode_metrics(runner.env_state))
        metrics["train/epsilon"] = epsilon
        return runner, metrics

    def _collect_recurrent(self, runner: Runner, key: jax.Array, epsilon: jax.Array) -> Runner:
        step = lambda h, obs: self.agent_step(runner.params.agent, h, obs)
        carry = (runner.env_state, runner.hidden, runner.buffer)
        carry = collect_recurrent(self.benv, step, carry, key, epsilon, self.config.rollout_len)
        return runner.replace(env_state=carry[0], hidden=carry[1], buffer=carry[2])

    def policy_params(self, runner: Runner):
        return runner.params.agent

    def policy_init(self, params, env_state, key):
        """`{}`, or with `recurrent` `{"hidden": [A, rnn_hidden]}` zeros."""
        if self.config.recurrent:
            return {"hidden": jnp.zeros((self.num_agents, self.config.rnn_hidden))}
        return {}

    def act(self, params, carry, env_state, key, greedy: bool):
        if self.config.recurrent:
            # Zeroed where an episode starts, so the carry may run on through auto-resets.
            h = networks.reset_where(carry["hidden"], env_state.step_count == 0)
            h, q = self.agent_step(params, h, env_state.obs)
            carry = {"hidden": h}
        else:
            q = self.agent_q(params, env_state.obs)
        eps = 0.0 if greedy else self.config.eps_end
        return mixers.epsilon_greedy(key, q, eps), carry


def update_phase(update: Callable, runner, key: jax.Array, cfg, ready: Callable | None = None) -> tuple[object, dict]:
    """`cfg.updates_per_iteration` calls of `update(runner, key) -> (runner,
    metrics)` once `ready(runner)` (by default: `cfg.learning_starts` env
    steps and a batch's worth are collected; no-ops with zero metrics
    before); returns the metrics averaged over the updates."""
    example = jax.eval_shape(update, runner, key)[1]
    if ready is None:
        ready = lambda r: r.step >= max(cfg.learning_starts, cfg.batch_size)

    def skip(r, k):
        return r, jax.tree.map(lambda m: jnp.zeros(m.shape, m.dtype), example)

    def body(r, k):
        return jax.lax.cond(ready(r), update, skip, r, k)

    runner, metrics = jax.lax.scan(body, runner, jax.random.split(key, cfg.updates_per_iteration))
    return runner, jax.tree.map(lambda m: m.mean(axis=0), metrics)


def make_learner(config: Config, env) -> QMIX:
    return QMIX(config, env)
