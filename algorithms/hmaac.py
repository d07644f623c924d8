"""HMaAC: hierarchical multi-agent actor-critic (the seed paper's section 2).

Two levels, each with its own networks, optimisers and replay buffer:

- High level, every `high_level_period` steps c (or, with `smdp`, also when
  an agent's sub-task is done), picks one sub-task per agent with a discrete
  soft actor-critic (seed eqs. 5-7): a categorical actor pi(m_i | s, i) on the
  global state, twin critics and their Polyak targets, an entropy temperature
  alpha (fixed or tuned to a target entropy). Trained on
  (s_t, m_t, R_{t:t+k}, s_{t+k}) with the team's external reward (the mean
  over agents), R discounted inside the decision so that y = R + gamma**k V(s')
  is the SMDP backup of the k-step decision (k = c without `smdp`).
- Low level: per-agent actors mu(a_i | o_i, g_i, i) over the discrete drive
  actions, g_i = `env.subtask_obs` of the agent's sub-task, with centralised
  critics Q_i(s, g_i, a_1..a_N) and target networks (MADDPG, seed eqs. 3-4),
  trained on the intrinsic reward `env.intrinsic_reward` (r1 + r2, eqs. 1-2).
  The TD target uses the target actors' greedy actions (eq. 3's mu'); the
  actor step takes the exact expectation over the agent's own 5 actions
  (see `expected_pg_loss`) rather than a Gumbel-softmax sample.

`flat` is the ablation without the hierarchy (the low level alone on the
env's reward).

Parameter sharing: each of the four networks is one set of weights shared by
all agents, told apart by an agent-id one-hot input (agents are homogeneous
robots; this keeps the parameter count independent of N).

One iteration collects `rollout_steps` steps in each of `num_envs` envs and
then does `high_updates_per_iteration` gradient updates of the high level and
`updates_per_iteration` of the low level.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import struct

from algorithms import replay
from algorithms.networks import MLP
from mamujoco_tasks import wrappers


@dataclasses.dataclass(frozen=True)
class Config:
    num_envs: int = 16
    """Envs stepped in parallel during collection."""
    rollout_steps: int = 10
    """Env steps per env per iteration."""
    updates_per_iteration: int = 40
    """Gradient updates of the low level per iteration (the high level's are
    `high_updates_per_iteration`), each on its own sampled batch:
    with the defaults one per 4 env steps, IQL's and QMIX's ratio. Measured on
    navigation-2-v1, 5 seeds (benchmarks/time_to_competence.py,
    experiments/LEARNING.md): normalised score 0.73 (worst seed 0.70) at 200k
    env steps with 40; 0.62 (0.50) with 10, which reaches 0.7 only at 324k env
    steps but, at a quarter of the update cost, in fewer wall-clock seconds
    (376 s against 952 s, on a shared machine); with 1 (one per 160 env steps,
    each transition sampled about 1.6 times before the 10,000-transition
    buffer overwrote it) one seed in five learned."""
    high_updates_per_iteration: int = 40
    """Gradient updates of the high level per iteration, each on its own sampled
    batch: 40, as the low level, samples each decision about 640 times over its
    life in the buffer (16 decisions an iteration at the defaults). 4 (one per 4
    decisions) scored 0.62 (worst seed 0.46) on navigation-2-v1 at 200k env
    steps against 40's 0.73 (0.70) (experiments/LEARNING.md)."""
    high_level_period: int = 10
    """c: the high level re-assigns an agent's sub-task after this many steps."""
    high_own_view: bool = False
    """Give the high level each agent's own view of every sub-task as well (`env.subtask_obs`
    of each: on navigation, every landmark in the robot's body frame), so the agents' rows
    of its actor and critic differ by more than the id. Off: the global state and the id.
    An option under test: on navigation-6 the default's six rows share one mode
    (experiments/LEARNING.md, `experiments/hmaac_levels.py`). On navigation-2-v1 at 200k env
    steps it scores 0.857 and 0.837 on the learning test's two seed sets, the default 0.759
    and 0.747 (LEARNING.md, "The test's own measure"); coverage is not measured yet."""
    high_conflict_penalty: float = 0.0
    """The high level's judgement of its own assignment (the seed's section 2.2.2, item 3: its
    reward says whether each sub-task selection was appropriate): on every step, an agent whose
    sub-task another agent also holds has this subtracted from its high-level reward, which is
    then per agent (the team reward plus its own penalty). 0: the team reward alone, every agent
    the same. An option under test (experiments/LEARNING.md): on navigation-6 the default's
    high level sends every robot to one landmark; with 1, at 100k env steps, it hands the six
    robots 5.97 distinct landmarks on average and the greedy hierarchy scores 0.18 (0.02 without it).
    With 1 the learning tests' measure rises on both seed sets of navigation-2 (0.80 and 0.80,
    against 0.76 and 0.75) and coverage-2x5 (0.68 and 0.69, against 0.66 and 0.66). Not the
    default: on foraging a heavy item needs several robots, so sharing it is no conflict."""
    low_critic_local: bool = False
    """Ablation of the low level's centralised critic (seed eqs. 3-4): agent i's critic sees only
    its own observation, goal and id, Q_i(o_i, g_i, a_i), as an independent learner's would. Its
    reward (`env.intrinsic_reward`) is agent i's own progress and proximity. Off: MADDPG's
    Q_i(s, g_i, a_1..a_N), the seed's. Under test: on navigation-6 the centralised critic's
    intrinsic reward stays at the random policy's level for 300k env steps; the local one's
    rises within 30k, and with the conflict penalty the greedy hierarchy is at about 0.43 after
    100k and 0.54 after 200k (0.02 at the defaults), and scores 0.522 at 1M (seeds 0-4, worst
    0.487; the second set 0.575, worst 0.538; its mean curve peaks at 300k).
    With the penalty it scores 0.84 on both navigation-2 seed sets and 0.71 and 0.69 on
    coverage-2x5's (experiments/LEARNING.md)."""
    smdp: bool = False
    """SMDP variant: an agent also hands control back to the high level once `env.subtask_done` holds."""
    lr: float = 1e-4
    """Adam learning rate of every network (seed: 1e-4)."""
    gamma: float = 0.95
    """Discount per env step (seed: 0.95); the high level discounts a k-step decision by gamma**k."""
    buffer_size: int = 10000
    """Capacity of each level's replay buffer (seed: 10000)."""
    batch_size: int = 256
    """Transitions per gradient update of each level; a level starts updating once its buffer holds this many."""
    tau: float = 0.01
    """Polyak rate of every target network."""
    hidden: tuple[int, ...] = (64, 64)
    """Hidden layer widths of every actor and critic."""
    alpha: float = 0.2
    """Entropy temperature of the high level: fixed, or the starting value when `autotune_alpha`."""
    autotune_alpha: bool = True
    """Tune alpha so the high-level policy entropy tracks `target_entropy_scale * log(num_subtasks)`."""
    target_entropy_scale: float = 0.5
    """Target entropy of each agent's sub-task distribution, as a fraction of the uniform one's."""
    low_epsilon: float = 0.1
    """Low-level exploration: this fraction of actions is uniform, the rest sampled from the actor's softmax."""
    low_entropy_coef: float = 0.01
    """Entropy bonus of the low-level actor loss (keeps its softmax from saturating early)."""
    max_grad_norm: float = 10.0
    """Global gradient-norm clip of every update."""
    flat: bool = False
    """Ablation without the hierarchy: the low level alone, trained on the
    env's own per-agent reward with a zero goal input (a discrete MADDPG with
    shared weights); the high level is neither consulted nor trained."""


# -- the losses, as pure functions (tested on hand-worked values) -----------


def soft_target(reward, discount, terminated, next_log_probs, next_q1, next_q2, alpha, next_due, next_subtask):
    """Twin-critic soft TD target of the high level (seed eq. 5), [B, A].

    reward [B] (discounted sum of team reward over the decision) or [B, A] (per agent,
    with `high_conflict_penalty`), discount [B]
    (gamma**k), terminated [B]; at s': next_log_probs [B, A, S] of each agent's
    sub-task, target critics next_q1/next_q2 [B, A, S] (agent i's row: the
    value of each sub-task for i, others fixed at next_subtask), next_due
    [B, A] (agents that pick anew at s'), next_subtask [B, A] (held sub-tasks).

    The expectation over each due agent's own sub-task is exact (discrete SAC);
    a held agent keeps its sub-task and adds no entropy:
      V_i = sum_a pi_i(a) min_j Q_j(s', m'_-i, a)  (or min_j Q_j(s', m') if held)
            + alpha * sum_{k due} H(pi_k(.|s'))
      y_i = r + gamma**k (1 - d) V_i
    """
    probs = jnp.exp(next_log_probs)
    q = jnp.minimum(next_q1, next_q2)
    held_q = jnp.take_along_axis(q, next_subtask[..., None], axis=-1)[..., 0]
    own = jnp.where(next_due, (probs * q).sum(-1), held_q)
    entropy = -(probs * next_log_probs).sum(-1)
    v = own + alpha * (entropy * next_due).sum(-1, keepdims=True)
    reward = reward if reward.ndim == 2 else reward[:, None]
    return reward + (discount * (1.0 - terminated))[:, None] * v


def twin_critic_loss(q1, q2, target):
    """Seed eq. 6: both critics regress on the same target (mean over the batch, summed over the twins)."""
    target = jax.lax.stop_gradient(target)
    return ((q1 - target) ** 2).mean() + ((q2 - target) ** 2).mean()


def high_actor_loss(log_probs, q1, q2, alpha):
    """Seed eq. 7 with the exact expectation over each agent's discrete sub-task:
    mean over batch and agents of sum_a pi(a|s) (alpha log pi(a|s) - min_j Q_j(s, a)).
    log_probs, q1, q2: [B, A, S]."""
    q = jax.lax.stop_gradient(jnp.minimum(q1, q2))
    return (jnp.exp(log_probs) * (alpha * log_probs - q)).sum(-1).mean()


def alpha_loss(log_alpha, log_probs, target_entropy):
    """Temperature loss: its gradient in log alpha is H(pi) - target, so alpha
    falls while the policy is more random than the target, rises otherwise."""
    entropy = jax.lax.stop_gradient(-(jnp.exp(log_probs) * log_probs).sum(-1))
    return (log_alpha * (entropy - target_entropy)).mean()


def expected_pg_loss(logits, q, entropy_coef):
    """Low-level actor loss with the exact expectation over agent i's discrete action:
    mean over batch and agents of -sum_a pi(a|o) Q(s, a_-i, a) - entropy_coef H(pi(.|o)).
    logits, q: [B, A, U]."""
    logp = jax.nn.log_softmax(logits)
    probs = jnp.exp(logp)
    q = jax.lax.stop_gradient(q)
    return (-(probs * q).sum(-1) + entropy_coef * (probs * logp).sum(-1)).mean()


def maddpg_target(reward, terminated, next_q, gamma):
    """Low-level TD target (seed eq. 3), [B, A]: y_i = r_i + gamma (1 - d) Q'_i(s', a'_1..a'_N),
    next_q [B, A] evaluated at the target actors' actions a'_k = mu'_k(o'_k)."""
    return reward + gamma * (1.0 - terminated)[:, None] * next_q


def shared_subtask(subtask):
    """[..., A] float: 1 where another agent holds the same sub-task, of subtask [..., A] int."""
    same = subtask[..., :, None] == subtask[..., None, :]
    return (same.sum(-1) > 1).astype(jnp.float32)


# -- carries ---------------------------------------------------------------


class HighTransition(NamedTuple):
    state: jax.Array  # [G] global state when the sub-tasks were picked (`_high_state`: + views)
    subtask: jax.Array  # [A] int32 joint sub-task assignment in force
    reward: jax.Array  # [] sum_j gamma**j R_{t+j} of the team reward (mean over agents); [A] with the penalty
    discount: jax.Array  # [] gamma**k, k the decision's length
    next_state: jax.Array  # [G] the same at the next decision (pre-reset at an episode end)
    terminated: jax.Array  # [] float: the episode ended (no bootstrap)
    next_due: jax.Array  # [A] bool: agents that pick a new sub-task at next_state


class LowTransition(NamedTuple):
    state: jax.Array  # [G]
    obs: jax.Array  # [A, O]
    goal: jax.Array  # [A, K] subtask_obs of each agent's sub-task
    action: jax.Array  # [A] int32
    reward: jax.Array  # [A] intrinsic reward
    next_state: jax.Array  # [G]
    next_obs: jax.Array  # [A, O]
    next_goal: jax.Array  # [A, K] same sub-tasks, at the next state
    terminated: jax.Array  # [] float


class PolicyCarry(NamedTuple):
    subtask: jax.Array  # [A] int32 current sub-task of each agent
    age: jax.Array  # [A] int32 steps since it was picked


class HighCarry(NamedTuple):
    """Per-env book-keeping of the decision in progress (leading [num_envs] axis)."""

    policy: PolicyCarry
    start_state: jax.Array  # [G] the high level's state at the decision (`_high_state`)
    reward: jax.Array  # [] discounted team reward so far ([A] with `high_conflict_penalty`)
    discount: jax.Array  # [] gamma**steps so far


@struct.dataclass
class Params:
    high_actor: Any
    high_critic: Any  # twin critics: each leaf has a leading [2] axis
    high_critic_target: Any
    log_alpha: jax.Array  # []
    low_actor: Any
    low_actor_target: Any
    low_critic: Any
    low_critic_target: Any


@struct.dataclass
class PolicyParams:
    high_actor: Any
    low_actor: Any


@struct.dataclass
class OptStates:
    high_actor: Any
    high_critic: Any
    alpha: Any
    low_actor: Any
    low_critic: Any


@struct.dataclass
class Runner:
    env_state: Any  # batched env State
    high: HighCarry
    params: Params
    opt: OptStates
    high_buffer: replay.Buffer
    low_buffer: replay.Buffer
    key: jax.Array


def _add_masked(buf: replay.Buffer, batch: Any, mask: jax.Array) -> replay.Buffer:
    """`replay.add_batch` of only the rows where `mask` [B] is True (the others are dropped)."""
    cap = replay.capacity(buf)
    n = mask.sum().astype(jnp.int32)
    idx = jnp.where(mask, (buf.pos + jnp.cumsum(mask) - 1) % cap, cap)
    data = jax.tree.map(lambda d, x: d.at[idx].set(x, mode="drop"), buf.data, batch)
    return replay.Buffer(data=data, pos=(buf.pos + n) % cap, size=jnp.minimum(buf.size + n, cap))


def _check(ok: bool, msg: str) -> None:
    if not ok:
        raise ValueError(msg)


class HMaAC:
    def __init__(self, config: Config, env):
        self.config = config
        self.env = env
        self.benv = wrappers.batched(wrappers.KeepFinalStateWrapper(env), config.num_envs)
        self.steps_per_iteration = config.num_envs * config.rollout_steps
        self.n, self.s, self.u = env.num_agents, env.num_subtasks, env.action_size
        self.ids = jnp.eye(self.n)
        self.g = env.global_state_size
        self.target_entropy = config.target_entropy_scale * jnp.log(self.s)
        self.high_actor = MLP(config.hidden, self.s)
        self.high_critic = MLP(config.hidden, self.s)
        self.low_actor = MLP(config.hidden, self.u)
        self.low_critic = MLP(config.hidden, self.u)
        self.tx = optax.chain(optax.clip_by_global_norm(config.max_grad_norm), optax.adam(config.lr))
        self._high_reward_shape = (self.n,) if config.high_conflict_penalty else ()

    # -- network inputs (one env; vmap over a batch) ------------------------
    def _high_state(self, env_state):
        """What the high level sees of one env: the global state [G], followed with
        `high_own_view` by each agent's view of every sub-task, flattened [A S K]."""
        gstate = self.env.global_state(env_state)
        if not self.config.high_own_view:
            return gstate
        views = jax.vmap(lambda k: self.env.subtask_obs(env_state, jnp.full(self.n, k, jnp.int32)))(jnp.arange(self.s))
        return jnp.concatenate([gstate, jnp.swapaxes(views, 0, 1).reshape(-1)])

    def _high_actor_in(self, hstate):
        """[A, G + A] (global state and agent id); with `high_own_view` [A, G + S K + A],
        agent i's row holding its own view of the sub-tasks."""
        g = jnp.broadcast_to(hstate[: self.g], (self.n, self.g))
        if not self.config.high_own_view:
            return jnp.concatenate([g, self.ids], -1)
        return jnp.concatenate([g, hstate[self.g :].reshape(self.n, -1), self.ids], -1)

    # The high-level critics are factored per agent, COMA-style: Q(s, i, m_-i) has S outputs, the
    # team's value with agent i's sub-task varied and the others' fixed. A joint critic over all
    # S**N assignments would make eq. 5's exact expectation cost S**N (46656 for navigation-6);
    # factored, it is exact over each agent's own sub-task at N S outputs.
    def _high_critic_in(self, hstate, subtask):
        """`_high_actor_in`'s rows followed by [A S]: agent i's row holds the others' sub-tasks
        (own row of the joint one-hot zeroed)."""
        joint = jax.nn.one_hot(subtask, self.s) * (1.0 - self.ids)[:, :, None]  # [A(i), A(k), S]
        return jnp.concatenate([self._high_actor_in(hstate), joint.reshape(self.n, -1)], -1)

    def _low_actor_in(self, obs, goal):
        return jnp.concatenate([obs, goal, self.ids], -1)

    def _low_critic_in(self, gstate, obs, goal, action):
        """[A, G + K + A + A U]: agent i's row holds its goal and the others' actions (own row zeroed);
        the critic's U outputs are Q_i(s, a_1..a_N) for each of agent i's own actions. With
        `low_critic_local`, `_low_actor_in`'s rows [A, O + K + A]: Q_i(o_i, g_i, a_i)."""
        if self.config.low_critic_local:
            return self._low_actor_in(obs, goal)
        g = jnp.broadcast_to(gstate, (self.n, gstate.shape[-1]))
        joint = jax.nn.one_hot(action, self.u) * (1.0 - self.ids)[:, :, None]  # [A(i), A(k), U]
        return jnp.concatenate([g, goal, self.ids, joint.reshape(self.n, -1)], -1)

    def _twin(self, params, x):
        return jax.vmap(self.high_critic.apply, in_axes=(0, None))(params, x)

    # -- the hierarchical policy (one env) -----------------------------------
    def _due(self, env_state, carry: PolicyCarry):
        """[A] bool: agents whose sub-task ends now (new episode, period over, or done in the SMDP variant)."""
        due = (env_state.step_count == 0) | (carry.age >= self.config.high_level_period)
        if self.config.smdp:
            due = due | ((carry.age > 0) & self.env.subtask_done(env_state, carry.subtask))
        return due

    def _decide(self, high_actor, hstate, env_state, carry: PolicyCarry, key, greedy):
        """`hstate`: `_high_state(env_state)`, which the caller has already computed."""
        logits = self.high_actor.apply(high_actor, self._high_actor_in(hstate))
        pick = jnp.where(greedy, logits.argmax(-1), jax.random.categorical(key, logits)).astype(jnp.int32)
        due = self._due(env_state, carry)
        return PolicyCarry(jnp.where(due, pick, carry.subtask), jnp.where(due, 0, carry.age)), due

    def _goal(self, env_state, subtask):
        goal = self.env.subtask_obs(env_state, subtask)
        return jnp.zeros_like(goal) if self.config.flat else goal

    def _low_act(self, low_actor, env_state, subtask, key, greedy):
        goal = self._goal(env_state, subtask)
        logits = self.low_actor.apply(low_actor, self._low_actor_in(env_state.obs, goal))
        k_s, k_e, k_u = jax.random.split(key, 3)
        sample = jax.random.categorical(k_s, logits)
        explore = jax.random.uniform(k_e, (self.n,)) < self.config.low_epsilon
        sample = jnp.where(explore, jax.random.randint(k_u, (self.n,), 0, self.u), sample)
        return jnp.where(greedy, logits.argmax(-1), sample).astype(jnp.int32), goal

    def policy_params(self, runner: Runner) -> PolicyParams:
        return PolicyParams(high_actor=runner.params.high_actor, low_actor=runner.params.low_actor)

    def policy_init(self, params, env_state, key) -> PolicyCarry:
        c = self.config.high_level_period
        return PolicyCarry(subtask=jnp.zeros(self.n, jnp.int32), age=jnp.full(self.n, c, jnp.int32))

    def act(self, params: PolicyParams, carry: PolicyCarry, env_state, key, greedy):
        k_h, k_l = jax.random.split(key)
        carry, _ = self._decide(params.high_actor, self._high_state(env_state), env_state, carry, k_h, greedy)
        actions, _ = self._low_act(params.low_actor, env_state, carry.subtask, k_l, greedy)
        return actions, carry._replace(age=carry.age + 1)

    # -- init ----------------------------------------------------------------
    def init(self, key) -> Runner:
        cfg, env = self.config, self.env
        k_env, k_ha, k_hc, k_la, k_lc, key = jax.random.split(key, 6)
        env_state = self.benv.reset(k_env)
        one = jax.tree.map(lambda x: x[0], env_state)
        gstate, hstate = env.global_state(one), self._high_state(one)
        sub0 = jnp.zeros(self.n, jnp.int32)
        goal = env.subtask_obs(one, sub0)
        high_actor = self.high_actor.init(k_ha, self._high_actor_in(hstate))
        high_critic = jax.vmap(self.high_critic.init, in_axes=(0, None))(
            jax.random.split(k_hc, 2), self._high_critic_in(hstate, sub0)
        )
        low_actor = self.low_actor.init(k_la, self._low_actor_in(one.obs, goal))
        low_critic = self.low_critic.init(k_lc, self._low_critic_in(gstate, one.obs, goal, sub0))
        params = Params(
            high_actor=high_actor,
            high_critic=high_critic,
            high_critic_target=high_critic,
            log_alpha=jnp.log(jnp.asarray(cfg.alpha, jnp.float32)),
            low_actor=low_actor,
            low_actor_target=low_actor,
            low_critic=low_critic,
            low_critic_target=low_critic,
        )
        opt = OptStates(
            high_actor=self.tx.init(high_actor),
            high_critic=self.tx.init(high_critic),
            alpha=self.tx.init(params.log_alpha),
            low_actor=self.tx.init(low_actor),
            low_critic=self.tx.init(low_critic),
        )
        f = jnp.zeros((), jnp.float32)
        r0 = jnp.zeros(self._high_reward_shape, jnp.float32)
        high_example = HighTransition(hstate, sub0, r0, f, hstate, f, jnp.zeros(self.n, bool))
        low_example = LowTransition(gstate, one.obs, goal, sub0, jnp.zeros(self.n), gstate, one.obs, goal, f)
        e = cfg.num_envs
        policy = PolicyCarry(jnp.zeros((e, self.n), jnp.int32), jnp.full((e, self.n), cfg.high_level_period, jnp.int32))
        high = HighCarry(
            policy, jax.vmap(self._high_state)(env_state), jnp.zeros((e,) + self._high_reward_shape), jnp.ones(e)
        )
        return Runner(
            env_state=env_state,
            high=high,
            params=params,
            opt=opt,
            high_buffer=replay.init(high_example, cfg.buffer_size),
            low_buffer=replay.init(low_example, cfg.buffer_size),
            key=key,
        )

    # -- collection ------------------------------------------------------------
    def _collect_step(self, params: Params, carry, key):
        env, cfg = self.env, self.config
        env_state, high = carry
        k_h, k_l = jax.random.split(key)
        e = cfg.num_envs
        gstate = jax.vmap(env.global_state)(env_state)
        hstate = jax.vmap(self._high_state)(env_state) if cfg.high_own_view else gstate
        policy, due = jax.vmap(self._decide, in_axes=(None, 0, 0, 0, 0, None))(
            params.high_actor, hstate, env_state, high.policy, jax.random.split(k_h, e), False
        )
        decide = due.any(-1)
        start_state = jnp.where(decide[:, None], hstate, high.start_state)
        per_agent = (slice(None),) + (None,) * len(self._high_reward_shape)  # [E] -> [E] or [E, 1]
        ret = jnp.where(decide[per_agent], 0.0, high.reward)
        disc = jnp.where(decide, 1.0, high.discount)
        actions, goal = jax.vmap(self._low_act, in_axes=(None, 0, 0, 0, None))(
            params.low_actor, env_state, policy.subtask, jax.random.split(k_l, e), False
        )
        next_state = self.benv.step(env_state, actions)
        final = wrappers.final_state(next_state)
        final_gstate = next_state.info["final_global_state"]
        terminated = next_state.terminated.astype(jnp.float32)
        step_reward = next_state.reward.mean(-1)
        if cfg.high_conflict_penalty:
            step_reward = step_reward[:, None] - cfg.high_conflict_penalty * shared_subtask(policy.subtask)
        ret = ret + disc[per_agent] * step_reward
        disc = disc * cfg.gamma
        policy = policy._replace(age=policy.age + 1)
        # The decision closes when the episode ends or some agent's sub-task ends at the next state.
        next_due = jax.vmap(self._due)(final, policy) | next_state.done[:, None]
        final_hstate = jax.vmap(self._high_state)(final) if cfg.high_own_view else final_gstate
        high_tr = HighTransition(start_state, policy.subtask, ret, disc, final_hstate, terminated, next_due)
        low_tr = LowTransition(
            state=gstate,
            obs=env_state.obs,
            goal=goal,
            action=actions,
            reward=next_state.reward if cfg.flat else jax.vmap(env.intrinsic_reward)(env_state, final, policy.subtask),
            next_state=final_gstate,
            next_obs=final.obs,
            next_goal=jax.vmap(self._goal)(final, policy.subtask),
            terminated=terminated,
        )
        carry = (next_state, HighCarry(policy, start_state, ret, disc))
        return carry, (high_tr, next_due.any(-1), low_tr)

    # -- updates ---------------------------------------------------------------
    def _high_update(self, params: Params, opt: OptStates, batch: HighTransition, key):
        cfg = self.config
        k_next, k_now = jax.random.split(key)
        alpha = jnp.exp(params.log_alpha)
        b = batch.reward.shape[0]

        def actor_logp(p, gstate):
            return jax.nn.log_softmax(self.high_actor.apply(p, jax.vmap(self._high_actor_in)(gstate)))

        # eq. 5: held agents keep their sub-task; due ones sample theirs from pi(.|s')
        next_logp = actor_logp(params.high_actor, batch.next_state)  # [B, A, S]
        sampled = jax.random.categorical(k_next, next_logp)
        next_sub = jnp.where(batch.next_due, sampled, batch.subtask)
        next_q = self._twin(params.high_critic_target, jax.vmap(self._high_critic_in)(batch.next_state, next_sub))
        y = soft_target(
            batch.reward,
            batch.discount,
            batch.terminated,
            next_logp,
            next_q[0],
            next_q[1],
            alpha,
            batch.next_due,
            next_sub,
        )

        def critic_loss(p):
            q = self._twin(p, jax.vmap(self._high_critic_in)(batch.state, batch.subtask))  # [2, B, A, S]
            q_taken = jnp.take_along_axis(q, batch.subtask[None, :, :, None], axis=-1)[..., 0]
            return twin_critic_loss(q_taken[0], q_taken[1], y)

        c_loss, c_grad = jax.value_and_grad(critic_loss)(params.high_critic)
        upd, opt_c = self.tx.update(c_grad, opt.high_critic, params.high_critic)
        high_critic = optax.apply_updates(params.high_critic, upd)

        # eq. 7: the others' sub-tasks are drawn from the current policy
        others = jax.random.categorical(k_now, actor_logp(params.high_actor, batch.state))
        q_now = self._twin(high_critic, jax.vmap(self._high_critic_in)(batch.state, others))

        def actor_loss(p):
            logp = actor_logp(p, batch.state)
            return high_actor_loss(logp, q_now[0], q_now[1], alpha), logp

        (a_loss, logp), a_grad = jax.value_and_grad(actor_loss, has_aux=True)(params.high_actor)
        upd, opt_a = self.tx.update(a_grad, opt.high_actor, params.high_actor)
        high_actor = optax.apply_updates(params.high_actor, upd)

        log_alpha, opt_alpha = params.log_alpha, opt.alpha
        if cfg.autotune_alpha:
            t_grad = jax.grad(alpha_loss)(params.log_alpha, logp, self.target_entropy)
            upd, opt_alpha = self.tx.update(t_grad, opt.alpha, params.log_alpha)
            log_alpha = optax.apply_updates(params.log_alpha, upd)

        params = params.replace(
            high_actor=high_actor,
            high_critic=high_critic,
            high_critic_target=optax.incremental_update(high_critic, params.high_critic_target, cfg.tau),
            log_alpha=log_alpha,
        )
        opt = opt.replace(high_actor=opt_a, high_critic=opt_c, alpha=opt_alpha)
        entropy = -(jnp.exp(logp) * logp).sum(-1).mean()
        metrics = {
            "train/high_critic_loss": c_loss,
            "train/high_actor_loss": a_loss,
            "train/high_entropy": entropy,
            "train/alpha": alpha,
            "train/high_q": jnp.broadcast_to(y, (b, self.n)).mean(),
        }
        return params, opt, metrics

    def _low_update(self, params: Params, opt: OptStates, batch: LowTransition):
        cfg = self.config

        def q_all(p, gstate, obs, goal, action):  # [B, A, U]: Q_i for each own action, the others' fixed
            return self.low_critic.apply(p, jax.vmap(self._low_critic_in)(gstate, obs, goal, action))

        def taken(q, action):
            return jnp.take_along_axis(q, action[..., None], axis=-1)[..., 0]

        # eq. 3: a'_k = mu'_k(o'_k), the target actors' greedy actions
        next_logits = self.low_actor.apply(
            params.low_actor_target, jax.vmap(self._low_actor_in)(batch.next_obs, batch.next_goal)
        )
        next_action = next_logits.argmax(-1)
        next_q = taken(
            q_all(params.low_critic_target, batch.next_state, batch.next_obs, batch.next_goal, next_action), next_action
        )
        y = jax.lax.stop_gradient(maddpg_target(batch.reward, batch.terminated, next_q, cfg.gamma))

        def critic_loss(p):  # eq. 4
            return ((y - taken(q_all(p, batch.state, batch.obs, batch.goal, batch.action), batch.action)) ** 2).mean()

        c_loss, c_grad = jax.value_and_grad(critic_loss)(params.low_critic)
        upd, opt_c = self.tx.update(c_grad, opt.low_critic, params.low_critic)
        low_critic = optax.apply_updates(params.low_critic, upd)

        # Actor step: with the others' actions from the buffer (MADDPG), the critic gives agent i's
        # value of each of its 5 actions, so the expectation under its softmax is exact (an expected
        # policy gradient, Ciosek & Whiteson 2018) instead of a biased, noisy Gumbel-softmax sample.
        q_now = q_all(low_critic, batch.state, batch.obs, batch.goal, batch.action)

        def actor_loss(p):
            logits = self.low_actor.apply(p, jax.vmap(self._low_actor_in)(batch.obs, batch.goal))
            return expected_pg_loss(logits, q_now, cfg.low_entropy_coef)

        a_loss, a_grad = jax.value_and_grad(actor_loss)(params.low_actor)
        upd, opt_a = self.tx.update(a_grad, opt.low_actor, params.low_actor)
        low_actor = optax.apply_updates(params.low_actor, upd)
        params = params.replace(
            low_actor=low_actor,
            low_critic=low_critic,
            low_actor_target=optax.incremental_update(low_actor, params.low_actor_target, cfg.tau),
            low_critic_target=optax.incremental_update(low_critic, params.low_critic_target, cfg.tau),
        )
        opt = opt.replace(low_actor=opt_a, low_critic=opt_c)
        return params, opt, {"train/low_critic_loss": c_loss, "train/low_actor_loss": a_loss, "train/low_q": y.mean()}

    # -- one iteration -----------------------------------------------------------
    def iterate(self, runner: Runner):
        cfg = self.config
        key, k_roll, k_hs, k_hu, k_ls = jax.random.split(runner.key, 5)
        params = runner.params
        (env_state, high), (high_tr, high_valid, low_tr) = jax.lax.scan(
            lambda c, k: self._collect_step(params, c, k),
            (runner.env_state, runner.high),
            jax.random.split(k_roll, cfg.rollout_steps),
        )
        flat = lambda t: jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), t)  # [T, E, ...] -> [T E, ...]
        high_buffer = _add_masked(runner.high_buffer, flat(high_tr), high_valid.reshape(-1))
        low_buffer = replay.add_batch(runner.low_buffer, flat(low_tr))

        def gated(ready, new, old):
            return jax.tree.map(lambda n, o: jnp.where(ready, n, o), new, old)

        # The two levels share no parameters, so their updates run as two scans.
        def high_step(carry, keys):
            params, opt = carry
            k_hs, k_hu = keys
            new_p, new_o, m = self._high_update(params, opt, replay.sample(high_buffer, k_hs, cfg.batch_size), k_hu)
            ready = high_buffer.size >= cfg.batch_size
            return (gated(ready, new_p, params), gated(ready, new_o, opt)), m

        def low_step(carry, k_ls):
            params, opt = carry
            new_p, new_o, m = self._low_update(params, opt, replay.sample(low_buffer, k_ls, cfg.batch_size))
            ready = low_buffer.size >= cfg.batch_size
            return (gated(ready, new_p, params), gated(ready, new_o, opt)), m

        carry, high_m = (params, runner.opt), {}
        if not cfg.flat:
            k = cfg.high_updates_per_iteration
            carry, high_m = jax.lax.scan(high_step, carry, (jax.random.split(k_hs, k), jax.random.split(k_hu, k)))
        (params, opt), low_m = jax.lax.scan(low_step, carry, jax.random.split(k_ls, cfg.updates_per_iteration))
        high_m, low_m = jax.tree.map(jnp.mean, high_m), jax.tree.map(jnp.mean, low_m)

        metrics = {
            "train/episode_return": env_state.info["returned_episode_return"].mean(),
            "train/intrinsic_reward": low_tr.reward.mean(),
            "train/high_decisions": high_valid.sum().astype(jnp.float32),
            "train/high_buffer_size": high_buffer.size.astype(jnp.float32),
            **high_m,
            **low_m,
        }
        runner = runner.replace(
            env_state=env_state,
            high=high,
            params=params,
            opt=opt,
            high_buffer=high_buffer,
            low_buffer=low_buffer,
            key=key,
        )
        return runner, metrics


def make_learner(config: Config, env) -> HMaAC:
    """HMaAC for `env`, which must provide the sub-task API (`num_subtasks`,
    `subtask_obs`, `intrinsic_reward`, `subtask_done`) and discrete actions."""
    c = config
    for name in (
        "num_envs",
        "rollout_steps",
        "updates_per_iteration",
        "high_updates_per_iteration",
        "high_level_period",
        "buffer_size",
        "batch_size",
    ):
        _check(getattr(c, name) >= 1, f"{name} must be >= 1, got {getattr(c, name)}")
    _check(c.batch_size <= c.buffer_size, f"batch_size ({c.batch_size}) must be <= buffer_size ({c.buffer_size})")
    _check(
        c.num_envs * c.rollout_steps <= c.buffer_size,
        f"buffer_size ({c.buffer_size}) must hold one iteration's num_envs * rollout_steps "
        f"({c.num_envs * c.rollout_steps}) transitions",
    )
    _check(c.lr > 0, f"lr must be > 0, got {c.lr}")
    _check(0 < c.gamma <= 1, f"gamma must be in (0, 1], got {c.gamma}")
    _check(0 < c.tau <= 1, f"tau must be in (0, 1], got {c.tau}")
    _check(c.alpha > 0, f"alpha must be > 0, got {c.alpha}")
    _check(0 <= c.target_entropy_scale < 1, f"target_entropy_scale must be in [0, 1), got {c.target_entropy_scale}")
    _check(0 <= c.low_epsilon <= 1, f"low_epsilon must be in [0, 1], got {c.low_epsilon}")
    _check(c.low_entropy_coef >= 0, f"low_entropy_coef must be >= 0, got {c.low_entropy_coef}")
    _check(c.max_grad_norm > 0, f"max_grad_norm must be > 0, got {c.max_grad_norm}")
    _check(c.high_conflict_penalty >= 0, f"high_conflict_penalty must be >= 0, got {c.high_conflict_penalty}")
    _check(len(c.hidden) >= 1 and all(h >= 1 for h in c.hidden), f"hidden must be positive widths, got {c.hidden}")
    missing = [a for a in ("num_subtasks", "subtask_obs", "intrinsic_reward", "subtask_done") if not hasattr(env, a)]
    _check(not missing, f"env: HMaAC needs the sub-task API; {type(env).__name__} lacks {missing}")
    _check(env.num_subtasks >= 1, f"env: num_subtasks must be >= 1, got {env.num_subtasks}")
    _check(env.action_size >= 2, f"env: HMaAC needs discrete actions, action_size is {env.action_size}")
    return HMaAC(config, env)


__all__ = [
    "Config",
    "make_learner",
    "soft_target",
    "twin_critic_loss",
    "high_actor_loss",
    "alpha_loss",
    "maddpg_target",
    "shared_subtask",
    "expected_pg_loss",
]
