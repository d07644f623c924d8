"""MAAC: actor-attention-critic (Iqbal and Sha 2019, "Actor-Attention-Critic
for Multi-Agent Reinforcement Learning"), the baseline of the R-PS learner.

A discrete soft actor-critic whose centralised critic attends over the other
agents. For agent i (reference code: shariqiqbal2810/MAAC, utils/critics.py):

    e_i = g(o_i, a_i)                    # state-action encoder, one layer
    s_i = h(o_i)                         # state encoder, one layer
    per head k:  w_ij = softmax_{j != i}( (W_q s_i) . (W_k e_j) / sqrt(d) )
                 x_i^k = sum_{j != i} w_ij leaky(V e_j)
    Q_i(o, a_i = .) = f(s_i, x_i^1..x_i^H)    # [action_size]: all own actions at once

Agent i's own action enters only through the index of Q_i's output, never
through the attention (a head ignores the agent itself), so one pass gives
Q_i for each of i's actions with the others' fixed: the counterfactual
baseline b_i = sum_a pi(a | o_i) Q_i(o, (a, a_-i)) of the actor's advantage
A_i = Q_i(o, a) - b_i costs nothing more.

- Critic loss (the MAAC paper's soft TD loss): mean over agents and batch
  of (Q_i(o, a) - y_i)^2, y_i = r_i + gamma (1 - terminated) (Q'_i(o', a') -
  alpha log pi'(a'_i | o'_i)), a' drawn from the target policy, Q' the
  target critic; plus 1e-3 times the mean squared attention logit (the
  reference's attention regulariser). The reference code subtracts the
  entropy term outside the discount and through terminations; this follows
  the paper's formula.
- Actor loss (the paper's multi-agent advantage, the reference's
  `update_policies`): with a_i drawn
  from the current policy for every agent, mean of
  log pi(a_i | o_i) * stop_gradient(alpha log pi(a_i | o_i) - A_i), plus 1e-3
  times the mean squared logit.
- alpha = 1 / `reward_scale`: the reference scales the entropy term down
  rather than the reward up (the same optimum).
- Target critic and target policy, Polyak-averaged with `tau` after each
  update.

Parameter sharing: the agents are homogeneous robots, so the critic (every
encoder, head and Q layer) and the actor are each one set of weights shared
by all agents, told apart by an agent-id one-hot appended to the
observation. The parameter count does not grow with N; the critic's cost per
sample is N encodings plus N x N attention scores per head.

Not taken from the reference: its BatchNorm of the inputs (observations here
are bounded by the task), its per-agent reward logging.

One iteration steps each of the `num_envs` envs once (`steps_per_iteration =
num_envs`), stores those transitions and takes `updates_per_iteration`
critic-then-actor updates once `learning_starts` env steps are in: one update
per 4 env steps on batches of 128 by default, the update ratio and batch of
the project's IQL, QMIX and R-PS (HMaAC's ratio too), R-PS being MAAC's one
comparator (the reference does 4 updates of 1024 per 100 env steps).
Truncated episodes bootstrap from the pre-reset observation; only
`terminated` cuts it.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

from algorithms import replay
from algorithms.iql import with_agent_ids
from mamujoco_tasks import core, wrappers


@dataclasses.dataclass(frozen=True)
class Config:
    critic_lr: float = 1e-4
    """Adam learning rate of the critic (seed paper: 1e-4; the reference's q_lr is 1e-3)."""
    policy_lr: float = 1e-4
    """Adam learning rate of the actor (seed paper: 1e-4; the reference's pi_lr is 1e-3)."""
    gamma: float = 0.95
    """Discount factor (seed paper: 0.95; the reference's default is 0.99)."""
    buffer_size: int = 10000
    """Replay capacity in team transitions, one per env step (seed paper: 10000)."""
    num_envs: int = 16
    """Parallel env instances stepped together (project convention for off-policy learners)."""
    batch_size: int = 128
    """Team transitions per update: IQL's, QMIX's and R-PS's 128, for equal samples per env step with them
    (tuning parity; the reference's 1024 at one update per 25 env steps replays 41 per env step, this 32)."""
    learning_starts: int = 1024
    """Env steps collected before the first update (the reference waits for one batch, 1024 there; IQL's
    and QMIX's 1000, rounded to whole iterations)."""
    updates_per_iteration: int = 4
    """Critic-then-actor updates per iteration of `num_envs` env steps: one per 4 env steps, the update ratio
    of IQL, QMIX, R-PS and HMaAC (tuning parity; the reference's is one per 25). At batch 1024 one per 8 and
    one per 4 scored above one per 16 on navigation-2 at equal env steps, so the ratio is not left unequal
    (experiments/TUNING.md, tune-nav2-ratio)."""
    critic_hidden: int = 128
    """Width of the critic's encoders and Q layer (reference: critic_hidden_dim 128)."""
    attention_heads: int = 4
    """Attention heads; each attends in critic_hidden / heads dimensions (reference: attend_heads 4)."""
    policy_hidden: int = 128
    """Width of the actor's two hidden layers (reference: pol_hidden_dim 128)."""
    tau: float = 0.001
    """Polyak rate of the target critic and target policy, per update (reference: 0.001)."""
    reward_scale: float = 100.0
    """Reward scale; the entropy temperature is alpha = 1 / reward_scale (reference: 100)."""
    critic_weight_decay: float = 1e-3
    """L2 weight decay of the critic's Adam (reference: 1e-3)."""
    critic_max_grad_norm: float = 10.0
    """Critic gradient-norm clip per agent; the clip is this times num_agents (reference: 10 N)."""
    policy_max_grad_norm: float = 0.5
    """Actor gradient-norm clip (reference: 0.5)."""
    attention_reg: float = 1e-3
    """Weight of the mean squared attention logit in the critic loss (reference: 1e-3)."""
    logit_reg: float = 1e-3
    """Weight of the mean squared policy logit in the actor loss (reference: 1e-3)."""


class Params(struct.PyTreeNode):
    critic: Any
    policy: Any


Transition = replay.Transition  # one team transition (algorithms/replay.py)


class Runner(struct.PyTreeNode):
    params: Params
    target_params: Params
    critic_opt: Any
    policy_opt: Any
    buffer: replay.Buffer
    env_state: core.State  # batched: leading [num_envs] axis
    key: jax.Array
    iteration: jax.Array  # [] int32
    updates: jax.Array  # [] int32: critic-then-actor updates done


class AttentionCritic(nn.Module):
    """`(obs [..., A, O'], action_onehot [..., A, n]) -> (q [..., A, n], weights
    [..., H, A, A], logits [..., H, A, A])`; obs carries the agent ids. q[i, a]
    is Q_i with agent i taking a and the others their given actions;
    weights[k, i, j] is head k's attention of agent i on agent j (0 on j = i)."""

    hidden: int
    heads: int
    actions: int

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array):
        d = self.hidden // self.heads
        sa = nn.leaky_relu(nn.Dense(self.hidden, name="sa_encoder")(jnp.concatenate([obs, action], -1)))
        s = nn.leaky_relu(nn.Dense(self.hidden, name="state_encoder")(obs))

        def split(x):  # [..., A, H * d] -> [..., H, A, d]
            return jnp.swapaxes(x.reshape(x.shape[:-1] + (self.heads, d)), -3, -2)

        keys = split(nn.Dense(self.heads * d, use_bias=False, name="keys")(sa))
        selectors = split(nn.Dense(self.heads * d, use_bias=False, name="selectors")(s))
        values = split(nn.leaky_relu(nn.Dense(self.heads * d, name="values")(sa)))
        logits = jnp.einsum("...id,...jd->...ij", selectors, keys)
        a = obs.shape[-2]
        others = ~jnp.eye(a, dtype=bool)
        weights = jax.nn.softmax(jnp.where(others, logits / jnp.sqrt(d), -jnp.inf), axis=-1)
        attended = jnp.einsum("...ij,...jd->...id", weights, values)  # [..., H, A, d]
        x = jnp.swapaxes(attended, -3, -2).reshape(attended.shape[:-3] + (a, self.heads * d))
        h = nn.leaky_relu(nn.Dense(self.hidden, name="q_hidden")(jnp.concatenate([s, x], -1)))
        return nn.Dense(self.actions, name="q_out")(h), weights, jnp.where(others, logits, 0.0)


class Policy(nn.Module):
    """`obs [..., A, O'] -> logits [..., A, n]`: two leaky-ReLU layers (the reference's DiscretePolicy)."""

    hidden: int
    actions: int

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        x = nn.leaky_relu(nn.Dense(self.hidden)(obs))
        x = nn.leaky_relu(nn.Dense(self.hidden)(x))
        return nn.Dense(self.actions)(x)


def soft_td_target(
    reward: jax.Array, terminated: jax.Array, q_next: jax.Array, log_pi_next: jax.Array, gamma: float, alpha: float
) -> jax.Array:
    """`r_i + gamma (1 - terminated) (Q'_i(o', a') - alpha log pi'(a'_i | o'_i))`, the soft TD target.

    reward, q_next, log_pi_next [B, A] (at the drawn a'), terminated [B] -> [B, A].
    """
    live = 1.0 - terminated.astype(reward.dtype)
    return reward + gamma * live[:, None] * (q_next - alpha * log_pi_next)


def counterfactual_advantage(q_all: jax.Array, probs: jax.Array, action: jax.Array) -> jax.Array:
    """`A_i = Q_i(o, a) - sum_a' pi(a' | o_i) Q_i(o, (a', a_-i))`: MAAC's counterfactual baseline.

    q_all, probs [..., A, n], action [..., A] -> [..., A].
    """
    q = jnp.take_along_axis(q_all, action[..., None], axis=-1)[..., 0]
    return q - jnp.sum(probs * q_all, axis=-1)


def _validate(config: Config, env) -> None:
    for name in ("buffer_size", "num_envs", "batch_size", "updates_per_iteration", "policy_hidden", "attention_heads"):
        if getattr(config, name) < 1:
            raise ValueError(f"maac config: {name} must be >= 1, got {getattr(config, name)}")
    if config.learning_starts < 0:
        raise ValueError(f"maac config: learning_starts must be >= 0, got {config.learning_starts}")
    if config.batch_size > config.buffer_size:
        raise ValueError(
            f"maac config: batch_size ({config.batch_size}) must not exceed buffer_size ({config.buffer_size})"
        )
    if config.critic_hidden < 1 or config.critic_hidden % config.attention_heads:
        raise ValueError(
            f"maac config: critic_hidden ({config.critic_hidden}) must be a positive multiple of "
            f"attention_heads ({config.attention_heads})"
        )
    for name in ("critic_lr", "policy_lr", "reward_scale", "critic_max_grad_norm", "policy_max_grad_norm"):
        if not getattr(config, name) > 0:
            raise ValueError(f"maac config: {name} must be > 0, got {getattr(config, name)}")
    for name in ("critic_weight_decay", "attention_reg", "logit_reg"):
        if getattr(config, name) < 0:
            raise ValueError(f"maac config: {name} must be >= 0, got {getattr(config, name)}")
    if not 0 <= config.gamma <= 1:
        raise ValueError(f"maac config: gamma must be in [0, 1], got {config.gamma}")
    if not 0 < config.tau <= 1:
        raise ValueError(f"maac config: tau must be in (0, 1], got {config.tau}")
    for attr in ("num_agents", "observation_size", "action_size"):
        if not hasattr(env, attr):
            raise ValueError(f"maac needs env.{attr}; {type(env).__name__} has none")
    if env.num_agents < 2:
        raise ValueError(f"maac needs env.num_agents >= 2 (the critic attends over the others), got {env.num_agents}")


class MAAC:
    """The Learner of algorithms/base.py for actor-attention-critic."""

    def __init__(self, config: Config, env):
        _validate(config, env)
        self.config = config
        self.env = env
        self.benv = wrappers.batched(env, config.num_envs)
        self.num_agents, self.num_actions = env.num_agents, env.action_size
        self.alpha = 1.0 / config.reward_scale
        self.critic = AttentionCritic(config.critic_hidden, config.attention_heads, env.action_size)
        self.policy = Policy(config.policy_hidden, env.action_size)
        self.critic_optimizer = optax.chain(
            optax.clip_by_global_norm(config.critic_max_grad_norm * env.num_agents),
            optax.add_decayed_weights(config.critic_weight_decay),  # torch Adam's weight_decay: L2 into the gradient
            optax.adam(config.critic_lr),
        )
        self.policy_optimizer = optax.chain(
            optax.clip_by_global_norm(config.policy_max_grad_norm), optax.adam(config.policy_lr)
        )
        self.steps_per_iteration = config.num_envs

    # -- pieces ------------------------------------------------------------
    def logits(self, policy_params, obs: jax.Array) -> jax.Array:
        """`[..., A, obs_dim] -> [..., A, action_size]`."""
        return self.policy.apply(policy_params, with_agent_ids(obs))

    def q_values(self, critic_params, obs: jax.Array, action: jax.Array):
        """`obs [..., A, obs_dim], action [..., A] int -> (q [..., A, n], weights, logits)`."""
        onehot = jax.nn.one_hot(action, self.num_actions, dtype=obs.dtype)
        return self.critic.apply(critic_params, with_agent_ids(obs), onehot)

    def critic_loss(self, critic_params, target: Params, batch: Transition, key: jax.Array):
        c = self.config
        next_logits = self.logits(target.policy, batch.next_obs)
        next_action = jax.random.categorical(key, next_logits)
        log_pi_next = jnp.take_along_axis(jax.nn.log_softmax(next_logits), next_action[..., None], -1)[..., 0]
        q_next_all, _, _ = self.q_values(target.critic, batch.next_obs, next_action)
        q_next = jnp.take_along_axis(q_next_all, next_action[..., None], -1)[..., 0]
        y = soft_td_target(batch.reward, batch.terminated, q_next, log_pi_next, c.gamma, self.alpha)
        q_all, weights, att_logits = self.q_values(critic_params, batch.obs, batch.action)
        q = jnp.take_along_axis(q_all, batch.action[..., None], -1)[..., 0]
        td = q - jax.lax.stop_gradient(y)
        # The reference adds, per agent, the mean over batch and others of logit**2 summed over
        # heads; averaged over agents here as the TD term is.
        a = self.num_agents
        reg = c.attention_reg * jnp.mean(jnp.sum(att_logits**2, axis=(-3, -2, -1))) / (a * (a - 1))
        metrics = {"train/q_mean": q.mean(), "train/td_abs": jnp.abs(td).mean(), "train/attention_reg": reg}
        return jnp.mean(td**2) + reg, metrics

    def policy_loss(self, policy_params, critic_params, obs: jax.Array, key: jax.Array):
        c = self.config
        logits = self.logits(policy_params, obs)
        log_probs = jax.nn.log_softmax(logits)
        action = jax.random.categorical(key, logits)
        log_pi = jnp.take_along_axis(log_probs, action[..., None], -1)[..., 0]
        q_all, _, _ = self.q_values(critic_params, obs, action)
        adv = counterfactual_advantage(q_all, jnp.exp(log_probs), action)
        target = jax.lax.stop_gradient(self.alpha * log_pi - adv)
        entropy = -jnp.sum(jnp.exp(log_probs) * log_probs, -1).mean()
        loss = jnp.mean(log_pi * target) + c.logit_reg * jnp.mean(logits**2)
        return loss, {"train/advantage_abs": jnp.abs(adv).mean(), "train/entropy": entropy}

    def update(self, params: Params, target: Params, critic_opt, policy_opt, batch: Transition, key: jax.Array):
        """One critic step, then one actor step against the updated critic (as the reference), then Polyak."""
        c = self.config
        k_critic, k_policy = jax.random.split(key)
        (c_loss, c_aux), c_grads = jax.value_and_grad(self.critic_loss, has_aux=True)(
            params.critic, target, batch, k_critic
        )
        c_updates, critic_opt = self.critic_optimizer.update(c_grads, critic_opt, params.critic)
        critic = optax.apply_updates(params.critic, c_updates)
        (p_loss, p_aux), p_grads = jax.value_and_grad(self.policy_loss, has_aux=True)(
            params.policy, critic, batch.obs, k_policy
        )
        p_updates, policy_opt = self.policy_optimizer.update(p_grads, policy_opt, params.policy)
        params = Params(critic=critic, policy=optax.apply_updates(params.policy, p_updates))
        target = jax.tree.map(lambda t, p: c.tau * p + (1 - c.tau) * t, target, params)
        metrics = {
            "loss/critic": c_loss,
            "loss/policy": p_loss,
            "train/critic_grad_norm": optax.global_norm(c_grads),
            "train/policy_grad_norm": optax.global_norm(p_grads),
            **c_aux,
            **p_aux,
        }
        return params, target, critic_opt, policy_opt, metrics

    def _example_transition(self) -> Transition:
        a, o = self.num_agents, self.env.observation_size
        return Transition(
            obs=jnp.zeros((a, o)),
            action=jnp.zeros(a, jnp.int32),
            reward=jnp.zeros(a),
            next_obs=jnp.zeros((a, o)),
            terminated=jnp.zeros((), bool),
        )

    # -- Learner protocol --------------------------------------------------
    def init(self, key: jax.Array) -> Runner:
        k_critic, k_policy, k_env, key = jax.random.split(key, 4)
        a, o = self.num_agents, self.env.observation_size
        obs = jnp.zeros((a, o + a))
        params = Params(
            critic=self.critic.init(k_critic, obs, jnp.zeros((a, self.num_actions))),
            policy=self.policy.init(k_policy, obs),
        )
        return Runner(
            params=params,
            target_params=params,
            critic_opt=self.critic_optimizer.init(params.critic),
            policy_opt=self.policy_optimizer.init(params.policy),
            buffer=replay.init(self._example_transition(), self.config.buffer_size),
            env_state=self.benv.reset(k_env),
            key=key,
            iteration=jnp.zeros((), jnp.int32),
            updates=jnp.zeros((), jnp.int32),
        )

    def iterate(self, runner: Runner) -> tuple[Runner, dict[str, jax.Array]]:
        c = self.config
        key, k_act, k_update = jax.random.split(runner.key, 3)
        state = runner.env_state
        actions = jax.random.categorical(k_act, self.logits(runner.params.policy, state.obs)).astype(jnp.int32)
        next_state = self.benv.step(state, actions)
        buffer = replay.add_batch(
            runner.buffer,
            Transition(
                obs=state.obs,
                action=actions,
                reward=next_state.reward,
                next_obs=next_state.info["final_obs"],
                terminated=next_state.terminated,
            ),
        )

        def grad_step(carry, k):
            params, target, critic_opt, policy_opt = carry
            k_sample, k_loss = jax.random.split(k)
            batch = replay.sample(buffer, k_sample, c.batch_size)
            params, target, critic_opt, policy_opt, aux = self.update(
                params, target, critic_opt, policy_opt, batch, k_loss
            )
            return (params, target, critic_opt, policy_opt), aux

        carry = (runner.params, runner.target_params, runner.critic_opt, runner.policy_opt)

        def learn(_):
            carry_out, aux = jax.lax.scan(grad_step, carry, jax.random.split(k_update, c.updates_per_iteration))
            return carry_out, jax.tree.map(jnp.mean, aux), jnp.int32(c.updates_per_iteration)

        def wait(_):
            aux = jax.eval_shape(lambda: learn(None)[1])
            return carry, jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), aux), jnp.int32(0)

        env_steps = (runner.iteration + 1) * self.steps_per_iteration
        ready = env_steps >= max(c.learning_starts, c.batch_size)
        (params, target, critic_opt, policy_opt), aux, n_updates = jax.lax.cond(ready, learn, wait, None)
        metrics = {"train/episode_return": next_state.info["returned_episode_return"].mean(), **aux}
        runner = Runner(
            params=params,
            target_params=target,
            critic_opt=critic_opt,
            policy_opt=policy_opt,
            buffer=buffer,
            env_state=next_state,
            key=key,
            iteration=runner.iteration + 1,
            updates=runner.updates + n_updates,
        )
        return runner, metrics

    def policy_params(self, runner: Runner) -> Any:
        return runner.params.policy

    def policy_init(self, params: Any, env_state: core.State, key: jax.Array) -> dict:
        return {}

    def act(
        self, params: Any, carry: dict, env_state: core.State, key: jax.Array, greedy: bool
    ) -> tuple[jax.Array, dict]:
        logits = self.logits(params, env_state.obs)
        if greedy:
            return jnp.argmax(logits, axis=-1).astype(jnp.int32), carry
        return jax.random.categorical(key, logits).astype(jnp.int32), carry


def make_learner(config: Config, env) -> MAAC:
    """MAAC on `env` (an unbatched MultiAgentEnv with discrete actions and at least 2 agents)."""
    return MAAC(config, env)
