"""R-PS: QMIX with role-based partial parameter sharing (seed section 3).

On the QMIX backbone (`algorithms/qmix.py`: replay, double-Q TD target,
monotonic mixer on the global state):

- Role encoder (seed eqs. 8-12): a VAE encodes agent i's one-hot id to
  `z ~ N(mu_i, sigma_i)` and decodes the next observation and the reward
  from `(z, o_i, a_i)`; per agent transition, `L_vae = ||o' - o'_hat||^2 +
  (r - r_hat)^2 + (kl_weight / n) KL(N(mu_i, sigma_i^2) || N(0, 1))`, the
  squared error summed over the observation (not averaged: see `vae_loss`)
  and the KL summed over the latent, averaged over batch and agents. The latent
  belongs to the agent, not to one transition: eq. 10's bound is over all of
  agent i's experience, so its KL is paid once per agent, and per sampled
  transition it weighs `kl_weight / n`, n the transitions per agent in the
  replay buffer (the minibatch form of a global latent's ELBO, as in
  Blundell et al. 2015, https://arxiv.org/abs/1505.05424, eq. 9). A KL of
  weight 1 per transition instead collapsed the latent to the prior on
  heterogeneous foraging (`tests/test_rps.py::test_rps_roles_follow_robot_types`).
- Roles: after `pretrain_steps` env steps of full sharing (one utility
  network for everyone, as QMIX), K-means (`algorithms/kmeans.py`) on the
  latent means `mu_i` assigns agents to K roles, again every
  `role_interval` iterations. Roles live in the runner as an int array [A];
  the assignment runs inside `iterate` under `lax.cond`, so it stays jittable.
  New cluster labels are matched to the previous roles (largest overlap
  first), so a re-assignment that finds the same groups changes nothing.
- Utilities (eq. 13): `Q_i = Q^S_role(i)(o_i, id_i) + Q^I_i(o_i)`, K shared
  role heads and N individual heads, each a stack of parameters with a
  leading K or N axis. At the first assignment every role head starts from
  the pre-trained shared network; the individual heads' output layer starts
  at zero, so `Q^I` grows from nothing under the L1 penalty
  `l1_coef * mean |Q^I|`.
- Intrinsic reward (eq. 14): `r^I = mean_i ||o'_i - o'_hat_i||`, the decoder's
  prediction error, added as `alpha r^I` to the team reward in the TD target (eq. 15).
- Loss (eq. 16): `L_TD + vae_coef L_vae + l1_coef L1`, one Adam step over all parameters.

With `recurrent` (eq. 13 writes both utilities on the observation history
h_i), every role head and every individual head is a recurrent network
(`networks.RecurrentQ`: Dense -> GRUCell -> Dense, the role heads
`rnn_hidden` wide, the individual heads `individual_hidden`'s one width),
each with its own GRU state per agent, zeroed where an episode starts.
Replay, unrolling and the TD target are recurrent QMIX's
(`algorithms/qmix.py`): chunks of `seq_len` team steps with the GRU states
that entered each chunk, both utility networks unrolled from them, the
TD error mixed at every step; the VAE, the intrinsic reward and the L1
penalty are taken at every step of the chunks, and the KL's per-transition
weight counts the transitions the chunks hold. An agent whose role changes
at a re-assignment carries its role-head GRU state into the new head, as
a stored state carries over a parameter update; at the first assignment
every role head is a copy of the pre-trained one, so nothing changes then.
"""

from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

from algorithms import kmeans, mixers, networks, qmix, replay
from algorithms.networks import MLP
from algorithms.qmix import Transition, agent_ids, team_reward
from mamujoco_tasks.wrappers import batched


@dataclasses.dataclass(frozen=True)
class Config(qmix.Config):
    num_roles: int | None = None
    """K, the number of roles; None chooses it at each assignment by the
    silhouette index over K in 2..min(max_roles, A - 1). The seed fixes no K;
    on foraging-hetero-4 the silhouette chose K = 2, the number of robot
    types, at every assignment on seeds 0 and 1 (test_rps_roles_follow_robot_types)."""
    max_roles: int = 4
    """Largest K tried when `num_roles` is None (the number of role heads kept).
    Not in the seed; 4 is a choice, not a measurement."""
    pretrain_steps: int = 20_000
    """Env steps (summed over the batch) of full sharing before the first role
    assignment. Not in the seed; on foraging-hetero-4 the latent means had
    separated by robot type after 6,400 steps (mean distance 1.0 and 2.6
    across types against 0.02 within a type on seeds 0 and 1, as
    test_rps_roles_follow_robot_types prints them), so 20,000 leaves a margin."""
    role_interval: int = 200
    """Iterations between role re-assignments (T; the seed: "after a certain
    time step", no value). 200 is a choice, not a measurement."""
    individual_hidden: tuple[int, ...] = (32,)
    """Hidden widths of each agent's individual head Q^I_i (not in the seed; a choice)."""
    latent_dim: int = 3
    """Size of the role latent z (not in the seed; a choice)."""
    vae_hidden: tuple[int, ...] = (64,)
    """Hidden widths of the VAE encoder and decoder (not in the seed; a choice)."""
    kl_weight: float = 1.0
    """Weight of the per-agent KL of eq. 10/12 (the seed uses 1); per sampled
    transition it is divided by the transitions per agent in the replay."""
    vae_coef: float = 1.0
    """Weight of L_vae in the total loss (eq. 16 uses 1)."""
    l1_coef: float = 0.01
    """lambda: weight of the L1 penalty on the individual utilities (eq. 16;
    the seed gives no value; a choice)."""
    alpha: float = 0.01
    """Scale of the intrinsic reward in the TD target (eq. 15's alpha; the seed
    gives no value). r^I is a distance in observation units, about 0.5 per
    step on foraging-small-2 once the VAE has trained, while the food reward
    is about 0.03 per agent step for the scripted controller and 0.005 for a
    random one: at 0.1 the curiosity term outweighed the task tenfold and R-PS
    fell below random (-0.18 at 75k env steps on foraging-small-4). Measured
    on foraging-small-2-v1, 5 seeds, `num_roles=2` (benchmarks/RESULTS.md,
    time to competence): normalised score at 200k env steps 0.17 (worst seed
    0.10) with 0.01, 0.20 (0.12) with 0, the same within the seeds' spread.
    0.01 keeps the seed's term at a weight measured not to decide the result."""
    kmeans_restarts: int = 8
    """K-means runs from different k-means++ seeds; the lowest inertia wins
    (not in the seed; a choice)."""


def validate(config: Config, env) -> None:
    qmix.validate(config, env)
    if config.recurrent and len(config.individual_hidden) != 1:
        raise ValueError(
            "individual_hidden: with recurrent the individual heads are Dense -> GRU -> Dense of one width, "
            f"so it must hold exactly one width, got {config.individual_hidden}"
        )
    a = env.num_agents
    if config.num_roles is not None and not 1 <= config.num_roles <= a:
        raise ValueError(f"num_roles must be in 1..{a} (the number of agents) or None, got {config.num_roles}")
    if config.num_roles is None and not 2 <= min(config.max_roles, a - 1):
        raise ValueError(
            f"num_roles=None chooses K in 2..min(max_roles, A - 1) by silhouette, which needs max_roles >= 2 "
            f"and at least 3 agents (got max_roles={config.max_roles}, A={a}); set num_roles"
        )
    for name in ("latent_dim", "role_interval", "kmeans_restarts"):
        if getattr(config, name) < 1:
            raise ValueError(f"{name} must be >= 1, got {getattr(config, name)}")
    for name in ("pretrain_steps", "kl_weight", "vae_coef", "l1_coef", "alpha"):
        if getattr(config, name) < 0:
            raise ValueError(f"{name} must be >= 0, got {getattr(config, name)}")
    if any(h < 1 for h in config.individual_hidden + config.vae_hidden):
        raise ValueError("individual_hidden and vae_hidden widths must be >= 1")


# -- losses (pure functions of arrays, tested on hand-worked values) ----------
def gaussian_kl(mu: jax.Array, log_std: jax.Array) -> jax.Array:
    """KL(N(mu, sigma^2) || N(0, 1)) summed over the last axis."""
    return 0.5 * jnp.sum(mu**2 + jnp.exp(2 * log_std) - 1.0 - 2 * log_std, axis=-1)


def vae_loss(pred_obs, pred_reward, next_obs, reward, mu, log_std, kl_weight: float):
    """Eq. 12 with eq. 11's reward term, per sample (one agent's transition):
    `sum_O (o' - o'_hat)^2 + (r - r_hat)^2 + kl_weight * sum_L KL`, averaged
    over the batch and the agents. `pred_obs`, `next_obs`: `[B, A, O]`;
    `pred_reward`, `reward`: `[B, A]`; `mu`, `log_std`: `[A, L]`.
    Returns (loss, reconstruction, kl).

    Both terms are sums over their dimensions, as in the ELBO of eq. 10:
    with a Gaussian decoder of variance 1/2, `-log p(o', r | z, o, a)` is the
    summed squared error up to a constant, and `-ELBO` is that plus the KL
    summed over the latent. A reconstruction averaged over the O observation
    dimensions instead (as before) weighed the KL O times more against the
    data than the ELBO does (28 times on foraging-4), pulling the latent
    means harder toward the prior's 0, where K-means has nothing to cluster."""
    recon = jnp.mean(jnp.sum((pred_obs - next_obs) ** 2, axis=-1) + (pred_reward - reward) ** 2)
    kl = gaussian_kl(mu, log_std).mean()
    return recon + kl_weight * kl, recon, kl


def intrinsic_reward(pred_obs: jax.Array, next_obs: jax.Array) -> jax.Array:
    """Eq. 14: `[B, A, O]` -> `[B]`, the decoder's next-observation error
    (Euclidean distance) averaged over agents."""
    return jnp.linalg.norm(pred_obs - next_obs, axis=-1).mean(axis=-1)


def l1_penalty(q_individual: jax.Array) -> jax.Array:
    """Mean |Q^I| over every batch entry, agent and action."""
    return jnp.mean(jnp.abs(q_individual))


def match_labels(labels: jax.Array, prev: jax.Array, k: int) -> jax.Array:
    """Renames cluster `labels [A]` (values < k) to the previous roles `prev`
    they overlap most, greedily by overlap count; unmatched clusters take the
    remaining role ids."""
    overlap = jax.nn.one_hot(labels, k).T @ jax.nn.one_hot(prev, k)  # [new, old]

    def body(_, carry):
        overlap, mapping = carry
        # -1 marks rows/columns already matched; ties resolve to the lowest ids.
        i, j = jnp.unravel_index(jnp.argmax(overlap), overlap.shape)
        mapping = mapping.at[i].set(j)
        overlap = overlap.at[i, :].set(-1.0).at[:, j].set(-1.0)
        return overlap, mapping

    _, mapping = jax.lax.fori_loop(0, k, body, (overlap, jnp.zeros(k, jnp.int32)))
    return mapping[labels]


# -- networks ------------------------------------------------------------------
class RoleVAE(nn.Module):
    """Encoder: one-hot id -> (mu, log_std) of z; decoder: (z, o, one-hot a)
    -> (next obs, reward)."""

    hidden: tuple[int, ...]
    latent_dim: int
    obs_dim: int
    num_actions: int

    def setup(self):
        self.encoder = MLP(self.hidden, 2 * self.latent_dim)
        self.decoder = MLP(self.hidden, self.obs_dim + 1)

    def encode(self, ids: jax.Array) -> tuple[jax.Array, jax.Array]:
        mu, log_std = jnp.split(self.encoder(ids), 2, axis=-1)
        return mu, jnp.clip(log_std, -5.0, 2.0)

    def decode(self, z, obs, action):
        out = self.decoder(jnp.concatenate([z, obs, jax.nn.one_hot(action, self.num_actions)], axis=-1))
        return out[..., :-1], out[..., -1]

    def __call__(self, ids, obs, action):
        mu, _ = self.encode(ids)
        return self.decode(jnp.broadcast_to(mu, obs.shape[:-1] + mu.shape[-1:]), obs, action)


@struct.dataclass
class AgentParams:
    role: dict  # role heads Q^S, each leaf [K, ...]
    individual: dict  # individual heads Q^I, each leaf [A, ...]


@struct.dataclass
class PolicyParams:
    agent: AgentParams
    roles: jax.Array  # [A] int32
    individual_on: jax.Array  # [] float: 0 during pre-training (full sharing), 1 after


@struct.dataclass
class Params:
    agent: AgentParams
    mixer: dict
    vae: dict


@struct.dataclass
class Runner:
    params: Params
    target: Params
    opt_state: optax.OptState
    buffer: replay.Buffer
    env_state: object
    key: jax.Array
    step: jax.Array  # [] int32 env steps so far (summed over the batch)
    updates: jax.Array  # [] int32 gradient steps so far
    iteration: jax.Array  # [] int32
    roles: jax.Array  # [A] int32 role of each agent (all 0 while pre-training)
    assigned: jax.Array  # [] bool: roles have been assigned once
    last_assign: jax.Array  # [] int32 iteration of the last assignment
    num_roles: jax.Array  # [] int32 K in use
    hidden: object = None  # recurrent: {"role", "individual"} GRU states [num_envs, A, width]; None otherwise


class RPS:
    def __init__(self, config: Config, env):
        validate(config, env)
        self.config = config
        self.env = env
        self.benv = batched(env, config.num_envs)
        a = self.num_agents = env.num_agents
        self.steps_per_iteration = config.rollout_len * config.num_envs
        self.num_heads = config.num_roles or min(config.max_roles, a - 1)
        if config.recurrent:
            self.role_net = networks.RecurrentQ(hidden=config.rnn_hidden, out=env.action_size)
            self.individual_net = networks.RecurrentQ(hidden=config.individual_hidden[0], out=env.action_size)
        else:
            self.role_net = MLP(features=config.hidden, out=env.action_size)
            self.individual_net = MLP(features=config.individual_hidden, out=env.action_size)
        self.chunks_per_batch = config.batch_size // config.seq_len  # with recurrent
        self.mixer = mixers.QMixer(embed_dim=config.mixer_embed, hyper_hidden=config.mixer_hyper_hidden)
        self.vae = RoleVAE(config.vae_hidden, config.latent_dim, env.observation_size, env.action_size)
        self.optimizer = optax.chain(optax.clip_by_global_norm(config.max_grad_norm), optax.adam(config.lr))

    # -- networks ------------------------------------------------------------
    def agent_q(self, p: PolicyParams, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        """`obs [..., A, O]` -> (`Q_i [..., A, num_actions]`, `Q^I_i` the individual parts)."""
        a = self.num_agents
        role_params = jax.tree.map(lambda x: x[p.roles], p.agent.role)  # [A, ...] each agent's role head
        x_shared = jnp.concatenate([obs, agent_ids(a, obs.shape[:-2])], axis=-1)
        per_agent = lambda net: jax.vmap(net.apply, in_axes=(0, -2), out_axes=-2)
        q_shared = per_agent(self.role_net)(role_params, x_shared)
        q_ind = per_agent(self.individual_net)(p.agent.individual, obs) * p.individual_on
        return q_shared + q_ind, q_ind

    def agent_step(self, p: PolicyParams, h: dict, obs: jax.Array) -> tuple[dict, tuple[jax.Array, jax.Array]]:
        """Recurrent: `h` {"role", "individual"}, each `[..., A, width]`, and
        `obs [..., A, O]` -> `(h', (Q_i, Q^I_i))`, the utilities `[..., A, num_actions]`."""
        a = self.num_agents
        role_params = jax.tree.map(lambda x: x[p.roles], p.agent.role)
        x_shared = jnp.concatenate([obs, agent_ids(a, obs.shape[:-2])], axis=-1)
        per_agent = lambda net: jax.vmap(net.apply, in_axes=(0, -2, -2), out_axes=(-2, -2))
        h_role, q_shared = per_agent(self.role_net)(role_params, h["role"], x_shared)
        h_ind, q_ind = per_agent(self.individual_net)(p.agent.individual, h["individual"], obs)
        q_ind = q_ind * p.individual_on
        return {"role": h_role, "individual": h_ind}, (q_shared + q_ind, q_ind)

    def zero_hidden(self, batch_shape: tuple[int, ...] = ()) -> dict:
        """Recurrent: the GRU states of an episode's start, `[*batch_shape, A, width]` each."""
        a, cfg = self.num_agents, self.config
        return {
            "role": jnp.zeros(batch_shape + (a, cfg.rnn_hidden)),
            "individual": jnp.zeros(batch_shape + (a, cfg.individual_hidden[0])),
        }

    def unroll_agent(self, p: PolicyParams, chunk: replay.SequenceStep, h0: dict):
        """Recurrent: `((q, q_ind), (q_next, q_ind_next))`, each `[B, T, A,
        num_actions]`, over chunks `[B, T, ...]` from their start states `h0`
        (`networks.unroll`)."""
        time_major = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), chunk)
        tr = time_major.transition
        step = lambda h, obs: self.agent_step(p, h, obs)
        out = networks.unroll(step, h0, tr.obs, tr.next_obs, time_major.first)
        return jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), out)

    def _policy(self, params: Params, runner: Runner) -> PolicyParams:
        return PolicyParams(params.agent, runner.roles, runner.assigned.astype(jnp.float32))

    def loss(self, params: Params, target: Params, runner: Runner, batch: Transition, key: jax.Array):
        online, tgt = self._policy(params, runner), self._policy(target, runner)
        q, q_ind = self.agent_q(online, batch.obs)
        next_online = self.agent_q(online, batch.next_obs)[0]
        next_target = self.agent_q(tgt, batch.next_obs)[0]
        n = jnp.maximum(runner.buffer.size, 1)
        return self._loss_terms(params, target, batch, q, q_ind, next_online, next_target, key, n)

    def sequence_loss(self, params: Params, target: Params, runner: Runner, chunk: replay.SequenceStep, h0, key):
        """Recurrent: eq. 16 at every step of chunks `[B, T, ...]`, both
        utility networks unrolled from the stored states `h0`."""
        online, tgt = self._policy(params, runner), self._policy(target, runner)
        (q, q_ind), (next_online, _) = self.unroll_agent(online, chunk, h0)
        _, (next_target, _) = self.unroll_agent(tgt, chunk, h0)
        n = jnp.maximum(runner.buffer.size, 1) * self.config.seq_len
        return self._loss_terms(params, target, chunk.transition, q, q_ind, next_online, next_target, key, n)

    def _loss_terms(self, params: Params, target: Params, batch: Transition, q, q_ind, next_online, next_q, key, n):
        """Eq. 16 from the utilities at `batch.obs` (`q`, its individual part
        `q_ind`) and at `batch.next_obs` (`next_online`, target `next_q`); `n` the transitions
        per agent in the replay. Any leading batch axes."""
        cfg = self.config
        a = self.num_agents
        # VAE (eqs. 11-12): z sampled per transition and agent by reparameterisation.
        mu, log_std = self.vae.apply(params.vae, jnp.eye(a), method=RoleVAE.encode)
        eps = jax.random.normal(key, batch.obs.shape[:-1] + mu.shape[-1:])
        z = mu + jnp.exp(log_std) * eps
        pred_obs, pred_rew = self.vae.apply(params.vae, z, batch.obs, batch.action, method=RoleVAE.decode)
        # The per-agent KL spread over the agent's n transitions in the replay (module docstring).
        kl_weight = cfg.kl_weight / n.astype(jnp.float32)
        l_vae, recon, kl = vae_loss(pred_obs, pred_rew, batch.next_obs, batch.reward, mu, log_std, kl_weight)
        r_int = jax.lax.stop_gradient(intrinsic_reward(pred_obs, batch.next_obs))
        # TD (eq. 15) on the QMIX backbone, with the intrinsic reward.
        chosen = jnp.take_along_axis(q, batch.action[..., None], axis=-1)[..., 0]
        q_tot = self.mixer.apply(params.mixer, chosen, batch.state)
        y = mixers.double_q_target(
            cfg.reward_scale * team_reward(batch.reward) + cfg.alpha * r_int,
            batch.terminated,
            cfg.gamma,
            next_online,
            next_q,
            lambda qs: self.mixer.apply(target.mixer, qs, batch.next_state),
        )
        l_td = jnp.mean((q_tot - jax.lax.stop_gradient(y)) ** 2)
        l_l1 = l1_penalty(q_ind)
        loss = l_td + cfg.vae_coef * l_vae + cfg.l1_coef * l_l1
        return loss, {
            "loss/total": loss,
            "loss/td": l_td,
            "loss/vae": l_vae,
            "loss/vae_recon": recon,
            "loss/vae_kl": kl,
            "loss/l1": l_l1,
            "train/intrinsic_reward": r_int.mean(),
            "train/q_tot": q_tot.mean(),
        }

    # -- roles -----------------------------------------------------------------
    def _assign_roles(self, runner: Runner) -> Runner:
        cfg = self.config
        key, k_means = jax.random.split(runner.key)
        mu, _ = self.vae.apply(runner.params.vae, jnp.eye(self.num_agents), method=RoleVAE.encode)
        if cfg.num_roles is not None:
            labels = kmeans.kmeans(k_means, mu, cfg.num_roles, cfg.kmeans_restarts).labels
            k = jnp.asarray(cfg.num_roles, jnp.int32)
        else:
            labels, k, _ = kmeans.choose_k(k_means, mu, range(2, self.num_heads + 1), cfg.kmeans_restarts)
        roles = match_labels(labels, runner.roles, self.num_heads)

        # First assignment: every role head starts from the pre-trained shared head 0.
        def spread(p: Params) -> Params:
            role = jax.tree.map(lambda x: jnp.where(runner.assigned, x, jnp.broadcast_to(x[0], x.shape)), p.agent.role)
            return p.replace(agent=p.agent.replace(role=role))

        return runner.replace(
            params=spread(runner.params),
            target=spread(runner.target),
            key=key,
            roles=roles,
            assigned=jnp.array(True),
            last_assign=runner.iteration,
            num_roles=k,
        )

    # -- Learner protocol ------------------------------------------------------
    def init(self, key: jax.Array) -> Runner:
        cfg = self.config
        k_role, k_ind, k_mixer, k_vae, k_env, key = jax.random.split(key, 6)
        a, o, s = self.num_agents, self.env.observation_size, self.env.global_state_size
        if cfg.recurrent:
            h = self.zero_hidden()
            role_init = lambda k: self.role_net.init(k, h["role"][0], jnp.zeros((o + a,)))
            ind_init = lambda k: self.individual_net.init(k, h["individual"][0], jnp.zeros((o,)))
            last = "Dense_1"  # RecurrentQ: Dense_0 -> GRUCell_0 -> Dense_1
        else:
            role_init = lambda k: self.role_net.init(k, jnp.zeros((o + a,)))
            ind_init = lambda k: self.individual_net.init(k, jnp.zeros((o,)))
            last = f"Dense_{len(cfg.individual_hidden)}"
        role = jax.vmap(role_init)(jax.random.split(k_role, self.num_heads))
        individual = jax.vmap(ind_init)(jax.random.split(k_ind, a))
        # Individual heads output zero at first: Q^I grows from nothing once roles exist.
        individual["params"][last] = jax.tree.map(jnp.zeros_like, individual["params"][last])
        params = Params(
            agent=AgentParams(role=role, individual=individual),
            mixer=self.mixer.init(k_mixer, jnp.zeros((a,)), jnp.zeros((s,))),
            vae=self.vae.init(k_vae, jnp.eye(a), jnp.zeros((a, o)), jnp.zeros((a,), jnp.int32)),
        )
        example = Transition.zeros(a, o, s)
        if cfg.recurrent:
            step = replay.SequenceStep(transition=example, first=jnp.zeros((), bool))
            chunks = cfg.buffer_size // cfg.seq_len
            buffer = replay.sequence_init(step, self.zero_hidden(), chunks, cfg.seq_len, cfg.num_envs)
            hidden = self.zero_hidden((cfg.num_envs,))
        else:
            buffer, hidden = replay.init(example, cfg.buffer_size), None
        z = jnp.zeros((), jnp.int32)
        return Runner(
            params=params,
            target=params,
            opt_state=self.optimizer.init(params),
            buffer=buffer,
            env_state=self.benv.reset(k_env),
            key=key,
            step=z,
            updates=z,
            iteration=z,
            roles=jnp.zeros((a,), jnp.int32),
            assigned=jnp.array(False),
            last_assign=z,
            num_roles=jnp.ones((), jnp.int32),
            hidden=hidden,
        )

    def _update(self, runner: Runner, key: jax.Array) -> tuple[Runner, dict]:
        cfg = self.config
        k_batch, k_vae = jax.random.split(key)
        if cfg.recurrent:
            chunk, h0 = replay.sequence_sample(runner.buffer, k_batch, self.chunks_per_batch)
            loss = lambda p: self.sequence_loss(p, runner.target, runner, chunk, h0, k_vae)
        else:
            batch = replay.sample(runner.buffer, k_batch, cfg.batch_size)
            loss = lambda p: self.loss(p, runner.target, runner, batch, k_vae)
        grads, metrics = jax.grad(loss, has_aux=True)(runner.params)
        updates, opt_state = self.optimizer.update(grads, runner.opt_state, runner.params)
        params = optax.apply_updates(runner.params, updates)
        n = runner.updates + 1
        target = jax.tree.map(
            lambda t, p: jnp.where(n % cfg.target_update_interval == 0, p, t),
            runner.target,
            qmix.polyak(runner.target, params, cfg.tau),
        )
        return runner.replace(params=params, target=target, opt_state=opt_state, updates=n), metrics

    def iterate(self, runner: Runner) -> tuple[Runner, dict[str, jax.Array]]:
        cfg = self.config
        due = jnp.where(
            runner.assigned,
            runner.iteration - runner.last_assign >= cfg.role_interval,
            runner.step >= cfg.pretrain_steps,
        )
        prev_roles = runner.roles
        runner = jax.lax.cond(due, self._assign_roles, lambda r: r, runner)

        key, k_collect, k_update = jax.random.split(runner.key, 3)
        epsilon = mixers.linear_epsilon(runner.step, cfg.eps_start, cfg.eps_end, cfg.eps_decay_steps)
        policy_params = self._policy(runner.params, runner)

        if cfg.recurrent:
            runner = self._collect_recurrent(runner, policy_params, k_collect, epsilon)
            ready = lambda r: (r.step >= cfg.learning_starts) & (r.buffer.size >= self.chunks_per_batch)
        else:

            def policy(obs, k):
                return mixers.epsilon_greedy(k, self.agent_q(policy_params, obs)[0], epsilon)

            env_state, traj = qmix.collect(self.benv, runner.env_state, k_collect, policy, cfg.rollout_len)
            runner = runner.replace(env_state=env_state, buffer=replay.add_batch(runner.buffer, traj))
            ready = None
        runner = runner.replace(key=key, step=runner.step + self.steps_per_iteration)
        runner, metrics = qmix.update_phase(self._update, runner, k_update, cfg, ready)
        runner = runner.replace(iteration=runner.iteration + 1)
        metrics.update(qmix.episode_metrics(runner.env_state))
        metrics["train/epsilon"] = epsilon
        metrics["roles/num_roles"] = runner.num_roles.astype(jnp.float32)
        metrics["roles/changed"] = (runner.roles != prev_roles).sum().astype(jnp.float32)
        return runner, metrics

    def _collect_recurrent(self, runner: Runner, policy_params: PolicyParams, key: jax.Array, epsilon) -> Runner:
        def step(h, obs):
            h, (q, _) = self.agent_step(policy_params, h, obs)
            return h, q

        carry = (runner.env_state, runner.hidden, runner.buffer)
        carry = qmix.collect_recurrent(self.benv, step, carry, key, epsilon, self.config.rollout_len)
        return runner.replace(env_state=carry[0], hidden=carry[1], buffer=carry[2])

    def policy_params(self, runner: Runner) -> PolicyParams:
        return self._policy(runner.params, runner)

    def roles(self, runner: Runner) -> jax.Array:
        """`[A]` int32, the role each agent's utility uses now (0 for every
        agent while pre-training: one shared network). Optional beyond the
        Learner protocol; `train.py` writes it to `roles.csv` for learners
        that have it."""
        return runner.roles

    def policy_init(self, params, env_state, key):
        """`{}`, or with `recurrent` `{"hidden": zero_hidden()}`."""
        return {"hidden": self.zero_hidden()} if self.config.recurrent else {}

    def act(self, params: PolicyParams, carry, env_state, key, greedy: bool):
        if self.config.recurrent:
            # Zeroed where an episode starts, so the carry may run on through auto-resets.
            h = networks.reset_where(carry["hidden"], env_state.step_count == 0)
            h, (q, _) = self.agent_step(params, h, env_state.obs)
            carry = {"hidden": h}
        else:
            q, _ = self.agent_q(params, env_state.obs)
        eps = 0.0 if greedy else self.config.eps_end
        return mixers.epsilon_greedy(key, q, eps), carry


def make_learner(config: Config, env) -> RPS:
    return RPS(config, env)
