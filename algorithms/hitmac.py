"""HiT-MAC: hierarchical target-oriented multi-agent coordination (Xu, Zhong
and Wang 2020, "Learning Multi-Agent Coordination for Enhancing Target
Coverage in Directional Sensor Networks", NeurIPS,
https://arxiv.org/abs/2010.13110; reference code
https://github.com/XuJing1022/HiT-MAC, read in `model.py`, `perception.py`,
`player_util.py`, `main.py` and `ENV/DigitalPose2D*/pose_env_base.py`).

Two levels:

- The coordinator, every `period` (k) steps, assigns targets to sensors: one
  binary choice per (sensor i, target j) pair, "i tracks j", so a sensor may
  get several targets or none (the reference's `Discrete(2)` per pair,
  `A3C_Multi`). It is centralised: each pair's input row is the global state,
  the one-hot ids of i and j and i's observation block of j
  (`env.subtask_obs`); an MLP encodes every row, one self-attention layer
  over all N M rows mixes them (the reference's `AttentionLayer`: tanh Q, K,
  V, softmax(Q K^T) V), and a linear head gives each pair's two logits. Its
  critic is the reference's approximate-marginal-contribution value
  (`AMCValueNet`, "shap"): with the pairs in a fixed order, pair p adds
  phi_p = w . [pool(attention over pairs < p), z_p] + b, the pool the sum of
  a second attention layer's outputs over the coalition of earlier pairs
  (zero for p = 0), and V(s) = sum_p phi_p. It is trained on the team reward
  (the mean over agents of the env reward), averaged over the k steps of the
  decision as the reference's `simulate` does (`gre / keep`).
- The executors, one per sensor with shared weights (the reference's
  `A3C_Single`, one model for every camera), each see only their assigned
  targets: a row per target j, [subtask_obs(i, j), id_i, id_j], rows of
  unassigned targets masked out; an MLP encoder, masked self-attention,
  a sum over the assigned rows, and linear actor (the env's discrete
  actions) and value heads. Each is trained on its own tracking reward: the
  mean over its assigned targets of `env.intrinsic_reward` for that target
  (the reference's executor reward is the mean of `angle_reward` over the
  camera's goals, 0 with no goal), so a sensor with no target gets 0.

Both levels are trained as the reference trains them, by advantage
actor-critic: n-step returns with GAE (lambda = the reference's `tau` 1.0),
policy loss -log pi(a) A - entropy_coef H summed over the pairs of a joint
assignment, value loss 0.5 (R - V)^2 weighted by 0.5 (`player_util.optimize`:
`policy_loss + 0.5 * value_loss`), the gradient norm clipped at 50, Adam with
amsgrad.

Departures from the reference, most because its asynchronous, multi-process
training does not fit one pure, jittable `iterate`:

- Synchronous A2C, not A3C: `num_envs` envs step in lockstep (the
  reference's 6 workers each push their own gradient into shared weights).
  The executors take one gradient step per env's rollout, one env after
  another (`executor_batch_envs`), the reference's update ratio; the
  coordinator one step on the joint rollout of all envs. Losses are means
  over the batch, not sums over the rollout.
- Both levels train at once by default, from the start, the executors on
  the assignments the coordinator samples. The reference trains them in two
  stages: the executors first, on their own env (`Pose-v0`) with its
  executor-training goals (every target at an episode's start, then, every
  10 steps, the targets within range), then the coordinator on the frozen
  executors (`Pose-v1`). `executor_pretrain_steps` > 0 runs those two
  stages in one run, switched by env steps (the goals from
  `env.subtask_in_range`, every target where the env has none). It is not
  the default: the reference gives no stage lengths, and on coverage-2x5
  the two stages scored no better than one (experiments/LEARNING.md).
- The discount is per env step (gamma, from the seed paper); a k-step
  decision is discounted by gamma**k, where the reference's coordinator
  discounts 0.9 per decision.
- One rollout of `decisions_per_iteration` decisions serves both levels: 2
  decisions are 20 env steps, the reference executor's `num_steps` 20, while
  its coordinator used 20-decision rollouts.
- Truncations bootstrap from the pre-reset state (the project's convention
  for the time limit); only termination zeroes the bootstrap. The reference
  stops at its time limit.
- Policy logits are linear; the reference puts a ReLU on them.
- The coordinator and executor observe through the project's sub-task API:
  the pair rows hold the global state and the sensor's masked observation
  block instead of the true angle and distance; the executor's tracking
  reward is the task's intrinsic reward, not HiT-MAC's angle reward with its
  0.01 rotation cost.
- A sensor assigned no target acts from its executor's bias-only logits
  (nothing is pooled); the reference's picks a uniform random action.
- No separate (test-time) executor rule, no reward normalisation (the
  reference's `--norm-reward` is off by default).

`policy_init`/`act` carry the assignment between decisions:
`PolicyCarry(assign [N, M] bool, age [])`; a new assignment is drawn at an
episode's first step and once `age` reaches k.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

from algorithms.mappo import gae
from mamujoco_tasks import wrappers


@dataclasses.dataclass(frozen=True)
class Config:
    num_envs: int = 6
    """Envs stepped in lockstep (the reference README trains with --workers 6)."""
    decisions_per_iteration: int = 2
    """Coordinator decisions per env per iteration: 2 x period = 20 env steps, the
    reference's --num-steps 20 of the executor."""
    period: int = 10
    """k: env steps an assignment is held (the reference's `keep=10` in `simulate`)."""
    lr: float = 1e-4
    """Adam learning rate of both levels (seed paper: 1e-4; the reference: 5e-4)."""
    gamma: float = 0.95
    """Discount per env step (seed paper: 0.95); a decision is discounted by gamma**period."""
    gae_lambda: float = 1.0
    """GAE lambda of both levels (the reference's --tau 1.0: plain n-step returns)."""
    entropy_coef: float = 0.01
    """Entropy bonus of both actors (the reference's --entropy 0.01)."""
    value_coef: float = 0.5
    """Weight of the value loss 0.5 (R - V)^2 (the reference: loss = policy + 0.5 value)."""
    max_grad_norm: float = 50.0
    """Global gradient-norm clip of each level (the reference: clip_grad_norm_ 50)."""
    amsgrad: bool = True
    """Adam with amsgrad (the reference's --amsgrad True)."""
    hidden: int = 128
    """Width of the encoders and attention layers (the reference's --lstm-out 128)."""
    executor_batch_envs: int = 1
    """Envs whose rollouts make one executor gradient step: the executors take
    num_envs / executor_batch_envs steps per iteration, on one env group after
    another. 1 (six 20-step rollouts, six steps) is the reference's update ratio,
    each of its A3C workers pushing one executor gradient per 20 env steps;
    num_envs (one step on the whole batch) was the first version's, which scored
    lower on coverage-2x5 (experiments/LEARNING.md)."""
    executor_pretrain_steps: int = 0
    """Env steps (all envs together, as a run's budget counts them) of stage 1,
    the executors alone on the reference's executor-training goals; stage 2,
    the coordinator alone on the frozen executors, follows. 0 (both levels
    together from the start): 30k and 60k scored no better on coverage-2x5
    (experiments/LEARNING.md), and the reference states no stage lengths."""
    coordinator_pair_state: bool = False
    """The coordinator's pair rows hold `env.subtask_state` (each pair's unmasked
    features as the centralised state sees them, like the reference's true
    bearing and distance) instead of the sensor's masked block; the env must
    have `subtask_state`. Off: no better on coverage-2x5 (experiments/LEARNING.md)."""


# -- the pieces, as pure functions (tested on hand-worked values) -----------


def assign(logits: jax.Array, key: jax.Array, greedy: bool) -> jax.Array:
    """[N, M] bool assignment from the coordinator's pair logits [N, M, 2]
    (index 1: "sensor i tracks target j"): sampled, or the likelier choice
    when greedy (ties: not assigned)."""
    pick = jnp.where(greedy, logits.argmax(-1), jax.random.categorical(key, logits))
    return pick.astype(bool)


def joint_log_prob(logits: jax.Array, choice: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(log pi(choice), entropy) of independent per-entry categoricals, both
    summed over every entry: logits [..., P, C], choice int/bool [..., P]."""
    logp = jax.nn.log_softmax(logits)
    taken = jnp.take_along_axis(logp, choice.astype(jnp.int32)[..., None], -1)[..., 0]
    entropy = -(jnp.exp(logp) * logp).sum(-1)
    return taken.sum(-1), entropy.sum(-1)


def a2c_loss(log_prob, entropy, value, returns, advantage, entropy_coef, value_coef):
    """The reference's actor-critic loss (`player_util.optimize`), as means over samples:
    policy = -mean(log_pi(a) A) - entropy_coef mean(H); value = mean(0.5 (R - V)^2);
    total = policy + value_coef value. A and R are constants. Returns (total, policy, value)."""
    advantage, returns = jax.lax.stop_gradient(advantage), jax.lax.stop_gradient(returns)
    policy = -(log_prob * advantage).mean() - entropy_coef * entropy.mean()
    value = (0.5 * (returns - value) ** 2).mean()
    return policy + value_coef * value, policy, value


def decision_gae(reward, value, next_value, terminated, done, gamma, period, lam):
    """Coordinator advantages and returns over decisions [D, ...]: GAE with
    each k-step decision discounted by gamma**period (an SMDP step), so
    A_d = r_d + gamma**k (1 - term_d) V(s_{d+1}) - V(s_d) + gamma**k lam (1 - done_d) A_{d+1}."""
    return gae(reward, value, next_value, terminated, done, gamma**period, lam)


def mean_over_assigned(reward: jax.Array, mask: jax.Array) -> jax.Array:
    """[N] executor reward: mean of reward [N, M] over each sensor's assigned
    targets (mask [N, M]); 0 for a sensor with none (the reference's
    `np.mean(local_rewards) if len(local_rewards) > 0 else 0`)."""
    m = mask.astype(reward.dtype)
    return (reward * m).sum(-1) / jnp.maximum(m.sum(-1), 1.0)


# -- networks -----------------------------------------------------------------


class Attention(nn.Module):
    """The reference's `AttentionLayer`: z = softmax(q k^T) v with tanh q, k, v;
    `mask` [..., L] (optional) hides rows from being attended to."""

    width: int

    @nn.compact
    def __call__(self, x, mask=None):
        q, k, v = (jnp.tanh(nn.Dense(self.width, kernel_init=nn.initializers.xavier_uniform())(x)) for _ in range(3))
        scores = q @ jnp.swapaxes(k, -1, -2)
        if mask is not None:
            scores = jnp.where(mask[..., None, :], scores, -1e9)
        return jax.nn.softmax(scores, -1) @ v


class Encoder(nn.Module):
    """The reference's `EncodeLinear`: two ReLU layers."""

    width: int

    @nn.compact
    def __call__(self, x):
        x = nn.relu(nn.Dense(self.width)(x))
        return nn.relu(nn.Dense(self.width)(x))


def coalition_pool(q: jax.Array, k: jax.Array, v: jax.Array) -> jax.Array:
    """[P, W]: row p is the sum, over the coalition C_p = {pairs before p}, of
    attention within C_p: sum_{a in C_p} sum_{b in C_p} softmax_b(q_a . k_b) v_b
    (the reference's `AMCValueNet` pool, `attention(coalition[:j])` summed);
    zero for p = 0, whose coalition is empty. q, k, v: [P, W]."""
    p = q.shape[0]
    before = jnp.arange(p)[None, :] < jnp.arange(p)[:, None]  # [who, member]
    scores = jnp.where(before[:, None, :], (q @ k.T)[None], -1e9)  # [who, a, b]
    att = jax.nn.softmax(scores, -1) @ v  # [who, a, W]
    return (att * before[:, :, None]).sum(1)


class Coordinator(nn.Module):
    """Pair rows [P, F] -> (logits [P, 2], V []), P = N M pairs in row-major
    order; V is the sum of the pairs' approximate marginal contributions
    phi_p = w . [coalition_pool_p, z_p] + b (the reference's `AMCValueNet`)."""

    width: int

    @nn.compact
    def __call__(self, rows):
        z = Attention(self.width)(Encoder(self.width)(rows))
        logits = nn.Dense(2)(z)
        init = nn.initializers.xavier_uniform()
        q, k, v = (jnp.tanh(nn.Dense(self.width, kernel_init=init, name=f"coalition_{c}")(z)) for c in "qkv")
        phi = nn.Dense(1, name="contribution")(jnp.concatenate([coalition_pool(q, k, v), z], -1))
        return logits, phi.sum()


class Executor(nn.Module):
    """Target rows [M, F] of one sensor and its assignment mask [M] -> (logits [U], V [])."""

    width: int
    num_actions: int

    @nn.compact
    def __call__(self, rows, mask):
        z = Attention(self.width)(Encoder(self.width)(rows), mask)
        pooled = (z * mask[:, None]).sum(0)
        return nn.Dense(self.num_actions)(pooled), nn.Dense(1)(pooled)[0]


# -- carries ----------------------------------------------------------------------


class PolicyCarry(NamedTuple):
    assign: jax.Array  # [N, M] bool: sensor i tracks target j
    age: jax.Array  # [] int32 steps since the assignment was drawn


class ExecutorStep(NamedTuple):
    rows: jax.Array  # [E, N, M, F]
    mask: jax.Array  # [E, N, M] bool
    action: jax.Array  # [E, N] int32
    reward: jax.Array  # [E, N] tracking reward
    value: jax.Array  # [E, N]
    next_value: jax.Array  # [E, N] V of the state reached (pre-reset at an episode end), same assignment
    terminated: jax.Array  # [E]
    done: jax.Array  # [E]


class CoordinatorStep(NamedTuple):
    rows: jax.Array  # [E, P, F]
    assign: jax.Array  # [E, P] bool
    reward: jax.Array  # [E] team reward averaged over the decision's k steps
    value: jax.Array  # [E]
    next_value: jax.Array  # [E] V at the next decision (pre-reset at an episode end)
    terminated: jax.Array  # [E]
    done: jax.Array  # [E]


@struct.dataclass
class Params:
    coordinator: Any
    executor: Any


@struct.dataclass
class OptStates:
    coordinator: Any
    executor: Any


@struct.dataclass
class Runner:
    env_state: Any  # batched env State
    params: Params
    opt: OptStates
    key: jax.Array
    steps: jax.Array  # [] int32 env steps so far, all envs together (the stage clock)


def _check(ok: bool, msg: str) -> None:
    if not ok:
        raise ValueError(msg)


class HiTMAC:
    def __init__(self, config: Config, env):
        self.config = config
        self.env = env
        self.benv = wrappers.batched(wrappers.KeepFinalStateWrapper(env), config.num_envs)
        self.n, self.m, self.u = env.num_agents, env.num_subtasks, env.action_size
        self.steps_per_iteration = config.num_envs * config.decisions_per_iteration * config.period
        self.coordinator = Coordinator(config.hidden)
        self.executor = Executor(config.hidden, self.u)
        adam = optax.amsgrad(config.lr) if config.amsgrad else optax.adam(config.lr)
        self.tx = optax.chain(optax.clip_by_global_norm(config.max_grad_norm), adam)

    # -- inputs (one env; vmap over a batch) -------------------------------------
    def target_obs(self, env_state) -> jax.Array:
        """[N, M, K]: sensor i's observation block of target j, for every pair."""
        per_target = jax.vmap(lambda j: self.env.subtask_obs(env_state, jnp.full(self.n, j, jnp.int32)))
        return jnp.swapaxes(per_target(jnp.arange(self.m)), 0, 1)

    def _ids(self):
        ii = jnp.broadcast_to(jnp.eye(self.n)[:, None, :], (self.n, self.m, self.n))
        jj = jnp.broadcast_to(jnp.eye(self.m)[None, :, :], (self.n, self.m, self.m))
        return jnp.concatenate([ii, jj], -1)  # [N, M, N + M]

    def coordinator_rows(self, env_state) -> jax.Array:
        """[N M, G + N + M + K]: global state, ids of i and j, i's block of j."""
        g = self.env.global_state(env_state)
        g = jnp.broadcast_to(g, (self.n, self.m, g.shape[-1]))
        pair_block = self.env.subtask_state if self.config.coordinator_pair_state else self.target_obs
        pair = pair_block(env_state)
        return jnp.concatenate([g, self._ids(), pair], -1).reshape(self.n * self.m, -1)

    def executor_rows(self, env_state, mask) -> jax.Array:
        """[N, M, K + N + M]: i's block of j and the ids, zero where j is not assigned to i."""
        rows = jnp.concatenate([self.target_obs(env_state), self._ids()], -1)
        return rows * mask[..., None]

    def pretrain_goals(self, env_state) -> jax.Array:
        """[N, M] bool: stage 1's assignment, the reference's executor-training goals:
        every target at an episode's first step, else the targets in the sensor's range."""
        if not hasattr(self.env, "subtask_in_range"):
            return jnp.ones((self.n, self.m), bool)
        return (env_state.step_count == 0) | self.env.subtask_in_range(env_state)

    def tracking_reward(self, prev, state, mask) -> jax.Array:
        """[N]: each sensor's intrinsic reward, averaged over its assigned targets."""
        per_target = jax.vmap(lambda j: self.env.intrinsic_reward(prev, state, jnp.full(self.n, j, jnp.int32)))
        return mean_over_assigned(per_target(jnp.arange(self.m)).T, mask)

    def _exec(self, params, rows, mask):  # [N, M, F], [N, M] -> ([N, U], [N])
        return jax.vmap(self.executor.apply, in_axes=(None, 0, 0))(params, rows, mask)

    # -- the hierarchical policy (one env) ----------------------------------------------
    def policy_params(self, runner: Runner) -> Params:
        return runner.params

    def policy_init(self, params, env_state, key) -> PolicyCarry:
        return PolicyCarry(jnp.zeros((self.n, self.m), bool), jnp.asarray(self.config.period, jnp.int32))

    def act(self, params: Params, carry: PolicyCarry, env_state, key, greedy):
        k_c, k_e = jax.random.split(key)
        due = (env_state.step_count == 0) | (carry.age >= self.config.period)
        logits, _ = self.coordinator.apply(params.coordinator, self.coordinator_rows(env_state))
        new = assign(logits, k_c, greedy).reshape(self.n, self.m)
        carry = PolicyCarry(jnp.where(due, new, carry.assign), jnp.where(due, 0, carry.age))
        logits, _ = self._exec(params.executor, self.executor_rows(env_state, carry.assign), carry.assign)
        actions = jnp.where(greedy, logits.argmax(-1), jax.random.categorical(k_e, logits)).astype(jnp.int32)
        return actions, carry._replace(age=carry.age + 1)

    # -- init --------------------------------------------------------------------------
    def init(self, key) -> Runner:
        k_env, k_c, k_e, key = jax.random.split(key, 4)
        env_state = self.benv.reset(k_env)
        one = jax.tree.map(lambda x: x[0], env_state)
        mask = jnp.ones((self.n, self.m), bool)
        coordinator = self.coordinator.init(k_c, self.coordinator_rows(one))
        executor = self.executor.init(k_e, self.executor_rows(one, mask)[0], mask[0])
        params = Params(coordinator=coordinator, executor=executor)
        opt = OptStates(coordinator=self.tx.init(coordinator), executor=self.tx.init(executor))
        return Runner(env_state=env_state, params=params, opt=opt, key=key, steps=jnp.zeros((), jnp.int32))

    # -- collection ------------------------------------------------------------------------
    def _executor_pass(self, params: Params, env_state, mask):
        """Executor rows, logits [E, N, U] and values [E, N] of every env under mask [E, N, M]."""
        rows = jax.vmap(self.executor_rows)(env_state, mask)
        logits, value = jax.vmap(self._exec, in_axes=(None, 0, 0))(params.executor, rows, mask)
        return rows, logits, value

    def _env_step(self, params: Params, mask, carry, x):
        """One env step of every env under the held assignment mask [E, N, M]. The carry holds
        the executors' pass on the current state, so each step runs them once: on the next
        state, which gives the next step's action and this step's bootstrap value. On the
        decision's `last` step the pass is on the pre-reset state instead (its bootstrap where an
        episode was truncated; the next decision has a new mask, so no action is taken from it).
        Elsewhere the two states differ only where an episode terminated, which takes no
        bootstrap, so the values are the ones a second pass on the pre-reset state would give."""
        env_state, rows, logits, value = carry
        key, last = x
        action = jax.random.categorical(key, logits).astype(jnp.int32)
        next_state = self.benv.step(env_state, action)
        final = wrappers.final_state(next_state)
        source = jax.tree.map(lambda f, n: jnp.where(last, f, n), final, next_state)
        next_rows, next_logits, next_value = self._executor_pass(params, source, mask)
        step = ExecutorStep(
            rows=rows,
            mask=mask,
            action=action,
            reward=jax.vmap(self.tracking_reward)(env_state, final, mask),
            value=value,
            next_value=next_value,
            terminated=next_state.terminated,
            done=next_state.done,
        )
        return (next_state, next_rows, next_logits, next_value), (step, next_state.reward.mean(-1))

    def _decision(self, params: Params, env_state, key, pretraining):
        """One coordinator decision in every env (stage 1's goals while `pretraining`),
        then k env steps under it."""
        cfg = self.config
        k_a, k_steps = jax.random.split(key)
        rows = jax.vmap(self.coordinator_rows)(env_state)
        logits, value = jax.vmap(self.coordinator.apply, in_axes=(None, 0))(params.coordinator, rows)
        choice = jax.vmap(assign, in_axes=(0, 0, None))(logits, jax.random.split(k_a, cfg.num_envs), False)
        if cfg.executor_pretrain_steps > 0:  # a Python bool: the default path has no goals
            goals = jax.vmap(self.pretrain_goals)(env_state).reshape(choice.shape)
            choice = jnp.where(pretraining, goals, choice)
        mask = choice.reshape(cfg.num_envs, self.n, self.m)
        last = jnp.arange(cfg.period) == cfg.period - 1
        (env_state, *_), (steps, team) = jax.lax.scan(
            lambda c, x: self._env_step(params, mask, c, x),
            (env_state, *self._executor_pass(params, env_state, mask)),
            (jax.random.split(k_steps, cfg.period), last),
        )
        # Episodes last a multiple of k steps (checked in make_learner), so only the
        # decision's last step can truncate one; a termination inside the decision ends it
        # for the coordinator (no bootstrap), though the executors run its remaining steps.
        final = wrappers.final_state(env_state)
        _, next_value = jax.vmap(self.coordinator.apply, in_axes=(None, 0))(
            params.coordinator, jax.vmap(self.coordinator_rows)(final)
        )
        step = CoordinatorStep(
            rows=rows,
            assign=choice,
            reward=team.mean(0),
            value=value,
            next_value=next_value,
            terminated=steps.terminated.any(0),
            done=steps.done.any(0),
        )
        return env_state, (step, steps)

    # -- updates ----------------------------------------------------------------------------
    def _coordinator_loss(self, p, batch: CoordinatorStep, adv, ret):
        flat = lambda x: x.reshape((-1,) + x.shape[2:])  # [D, E, ...] -> [D E, ...]
        logits, value = jax.vmap(self.coordinator.apply, in_axes=(None, 0))(p, flat(batch.rows))
        logp, entropy = joint_log_prob(logits, flat(batch.assign))
        cfg = self.config
        return a2c_loss(logp, entropy, value, flat(ret), flat(adv), cfg.entropy_coef, cfg.value_coef)

    def _executor_loss(self, p, batch: ExecutorStep, adv, ret):
        flat = lambda x: x.reshape((-1,) + x.shape[3:])  # [T, E, N, ...] -> [T E N, ...]
        logits, value = jax.vmap(self.executor.apply, in_axes=(None, 0, 0))(p, flat(batch.rows), flat(batch.mask))
        logp, entropy = joint_log_prob(logits[:, None], flat(batch.action)[:, None])
        cfg = self.config
        return a2c_loss(logp, entropy, value, flat(ret), flat(adv), cfg.entropy_coef, cfg.value_coef)

    def _update(self, loss_fn, params, opt, *args):
        def total(p):
            loss, policy, value = loss_fn(p, *args)
            return loss, (policy, value)

        (loss, (pol, val)), grad = jax.value_and_grad(total, has_aux=True)(params)
        upd, opt = self.tx.update(grad, opt, params)
        return optax.apply_updates(params, upd), opt, loss, pol, val

    # -- one iteration ----------------------------------------------------------------------
    def iterate(self, runner: Runner):
        cfg = self.config
        key, k_roll = jax.random.split(runner.key)
        params = runner.params
        staged = cfg.executor_pretrain_steps > 0
        pretraining = staged & (runner.steps < cfg.executor_pretrain_steps)
        env_state, (coord, steps) = jax.lax.scan(
            lambda c, k: self._decision(params, c, k, pretraining),
            runner.env_state,
            jax.random.split(k_roll, cfg.decisions_per_iteration),
        )
        # executor steps [D, k, E, ...] -> [T, E, ...]; GAE over time, per env and sensor
        steps = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), steps)
        bcast = lambda x: jnp.broadcast_to(x[..., None], steps.reward.shape)
        e_adv, e_ret = gae(
            steps.reward,
            steps.value,
            steps.next_value,
            bcast(steps.terminated),
            bcast(steps.done),
            cfg.gamma,
            cfg.gae_lambda,
        )
        c_adv, c_ret = decision_gae(
            coord.reward,
            coord.value,
            coord.next_value,
            coord.terminated,
            coord.done,
            cfg.gamma,
            cfg.period,
            cfg.gae_lambda,
        )
        coordinator, opt_c, c_loss, c_pol, c_val = self._update(
            self._coordinator_loss, params.coordinator, runner.opt.coordinator, coord, c_adv, c_ret
        )
        # The executors' batch in env groups [G, T, E / G, ...], one gradient step each.
        num_groups = cfg.num_envs // cfg.executor_batch_envs
        groups = lambda x: jnp.swapaxes(x.reshape((x.shape[0], num_groups, -1) + x.shape[2:]), 0, 1)

        def executor_step(carry, group):
            p, o = carry
            p, o, loss, pol, val = self._update(self._executor_loss, p, o, *group)
            return (p, o), (loss, pol, val)

        (executor, opt_e), (e_loss, e_pol, e_val) = jax.lax.scan(
            executor_step,
            (params.executor, runner.opt.executor),
            jax.tree.map(groups, (steps, e_adv, e_ret)),
        )
        if staged:  # stage 1 trains the executors alone, stage 2 the coordinator alone
            keep = lambda hold, new, old: jax.tree.map(lambda n, o: jnp.where(hold, o, n), new, old)
            coordinator, opt_c = keep(pretraining, (coordinator, opt_c), (params.coordinator, runner.opt.coordinator))
            executor, opt_e = keep(~pretraining, (executor, opt_e), (params.executor, runner.opt.executor))
        e_loss, e_pol, e_val = e_loss.mean(), e_pol.mean(), e_val.mean()
        metrics = {
            "train/episode_return": env_state.info["returned_episode_return"].mean(),
            "train/team_reward": coord.reward.mean(),
            "train/tracking_reward": steps.reward.mean(),
            "train/targets_per_sensor": steps.mask.sum(-1).mean(),
            "train/coordinator_loss": c_loss,
            "train/coordinator_policy_loss": c_pol,
            "train/coordinator_value_loss": c_val,
            "train/coordinator_value": coord.value.mean(),
            "train/executor_loss": e_loss,
            "train/executor_policy_loss": e_pol,
            "train/executor_value_loss": e_val,
            "train/pretraining": pretraining.astype(jnp.float32),
        }
        runner = runner.replace(
            env_state=env_state,
            params=Params(coordinator=coordinator, executor=executor),
            opt=OptStates(coordinator=opt_c, executor=opt_e),
            key=key,
            steps=runner.steps + self.steps_per_iteration,
        )
        return runner, metrics


SUBTASK_API = ("num_subtasks", "subtask_obs", "intrinsic_reward", "global_state")


def make_learner(config: Config, env) -> HiTMAC:
    """HiT-MAC for `env`, which must provide the sub-task API (`num_subtasks`:
    the targets; `subtask_obs`, `intrinsic_reward`, and `global_state`),
    discrete actions, and episodes a whole number of `period`s long."""
    c = config
    for name in ("num_envs", "decisions_per_iteration", "period", "hidden", "executor_batch_envs"):
        _check(getattr(c, name) >= 1, f"{name} must be >= 1, got {getattr(c, name)}")
    _check(c.executor_pretrain_steps >= 0, f"executor_pretrain_steps must be >= 0, got {c.executor_pretrain_steps}")
    _check(
        c.num_envs % c.executor_batch_envs == 0,
        f"executor_batch_envs ({c.executor_batch_envs}) must divide num_envs ({c.num_envs})",
    )
    for name in ("lr", "max_grad_norm"):
        _check(getattr(c, name) > 0, f"{name} must be > 0, got {getattr(c, name)}")
    for name in ("entropy_coef", "value_coef"):
        _check(getattr(c, name) >= 0, f"{name} must be >= 0, got {getattr(c, name)}")
    for name in ("gamma", "gae_lambda"):
        _check(0 <= getattr(c, name) <= 1, f"{name} must be in [0, 1], got {getattr(c, name)}")
    missing = [a for a in SUBTASK_API if not hasattr(env, a)]
    _check(not missing, f"env: HiT-MAC needs the sub-task API; {type(env).__name__} lacks {missing}")
    _check(env.num_subtasks >= 1, f"env: num_subtasks must be >= 1, got {env.num_subtasks}")
    _check(
        not c.coordinator_pair_state or hasattr(env, "subtask_state"),
        f"coordinator_pair_state needs env.subtask_state, which {type(env).__name__} lacks",
    )
    _check(env.action_size >= 2, f"env: HiT-MAC needs discrete actions, action_size is {env.action_size}")
    length = env.config.episode_length
    _check(
        length % c.period == 0,
        f"period ({c.period}) must divide the env's episode_length ({length}), so decisions never straddle episodes",
    )
    return HiTMAC(config, env)


__all__ = [
    "Config",
    "make_learner",
    "assign",
    "joint_log_prob",
    "a2c_loss",
    "decision_gae",
    "mean_over_assigned",
    "coalition_pool",
]
