"""R-PS: the VAE loss (eq. 12), intrinsic reward (eq. 14), L1 term and Q
decomposition (eq. 13) on hand-worked values; role assignment by K-means;
config checks; a smoke run vmapped over seeds; a learning test on a small
foraging scene and roles against the robot types of a heterogeneous team (slow)."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import algorithms
import learning
from algorithms import kmeans, rps
from mamujoco_tasks import make
from mamujoco_tasks.scene import SceneConfig


def test_registered():
    assert algorithms.get("rps") is rps


# -- losses on hand-worked values ------------------------------------------------
PRED_OBS = jnp.array([[[1.0, 0.0], [0.0, 0.0]]])  # [B=1, A=2, O=2]
NEXT_OBS = jnp.array([[[0.0, 0.0], [0.0, 2.0]]])
PRED_REW = jnp.array([[0.5, 0.0]])
REWARD = jnp.array([[0.0, 1.0]])
MU = jnp.array([[1.0, 0.0], [0.0, 0.0]])  # [A=2, L=2]
LOG_STD = jnp.array([[0.0, 0.0], [0.0, math.log(2.0)]])


def test_gaussian_kl_by_hand():
    kl = rps.gaussian_kl(MU, LOG_STD)
    # agent 0: 0.5 (mu^2) = 0.5; agent 1: 0.5 (sigma^2 - 1 - log sigma^2) = 0.5 (4 - 1 - 2 ln 2) = 0.806853
    np.testing.assert_allclose(kl, [0.5, 0.5 * (3.0 - 2.0 * math.log(2.0))], atol=1e-6)
    assert float(rps.gaussian_kl(jnp.zeros((1, 3)), jnp.zeros((1, 3)))[0]) == 0.0  # the prior itself


def test_vae_loss_by_hand():
    loss, recon, kl = rps.vae_loss(PRED_OBS, PRED_REW, NEXT_OBS, REWARD, MU, LOG_STD, kl_weight=0.5)
    # obs squared error summed over O per agent: 1 + 0 = 1 and 0 + 4 = 4 (not averaged over O:
    # that would give 0.5 and 2); reward squared error: 0.25 and 1; reconstruction = mean(1.25, 5) = 3.125
    assert float(recon) == pytest.approx(3.125, abs=1e-6)
    # KL summed over L per agent, averaged over agents: mean(0.5, 0.806853) = 0.653426
    assert float(kl) == pytest.approx(0.653426, abs=1e-6)
    # loss = 3.125 + 0.5 * 0.653426 = 3.451713
    assert float(loss) == pytest.approx(3.451713, abs=1e-6)
    # Each observation dimension twice: the observation part of the error doubles while
    # the KL stays (an average over O would have left the ratio to the KL unchanged).
    wide = lambda x: jnp.concatenate([x, x], axis=-1)
    _, recon2, kl2 = rps.vae_loss(wide(PRED_OBS), PRED_REW, wide(NEXT_OBS), REWARD, MU, LOG_STD, kl_weight=0.5)
    # obs: 2 and 8, plus reward 0.25 and 1: mean(2.25, 9) = 5.625
    assert float(recon2) == pytest.approx(5.625, abs=1e-6) and float(kl2) == pytest.approx(0.653426, abs=1e-6)


def test_intrinsic_reward_by_hand():
    # distances ||o' - o'_hat||: agent 0: 1, agent 1: 2 -> mean 1.5
    np.testing.assert_allclose(rps.intrinsic_reward(PRED_OBS, NEXT_OBS), [1.5], atol=1e-6)


def test_l1_penalty_by_hand():
    # mean(|1|, |-2|, |0|, |3|) = 1.5
    assert float(rps.l1_penalty(jnp.array([[1.0, -2.0], [0.0, 3.0]]))) == pytest.approx(1.5)


def test_match_labels_keeps_previous_role_ids():
    # New clusters {0, 1}, {2, 3}, {4} labelled 1, 0, 2; previously {0, 1} were role 0, {2, 3, 4} role 1.
    labels = jnp.array([1, 1, 0, 0, 2])
    prev = jnp.array([0, 0, 1, 1, 1])
    # new 1 -> old 0 and new 0 -> old 1 (2 agents each); new 2 overlaps old 1, taken, so it gets role 2.
    np.testing.assert_array_equal(rps.match_labels(labels, prev, 3), [0, 0, 1, 1, 2])
    # The same grouping under other names changes nothing.
    np.testing.assert_array_equal(rps.match_labels(jnp.array([2, 0, 2, 0]), jnp.array([1, 0, 1, 0]), 3), [1, 0, 1, 0])


# -- networks: eq. 13 and role assignment ------------------------------------------
@pytest.fixture(scope="module")
def nav4():
    return make("navigation-4", backend="native")


def _params(learner, key):
    """Params built from the networks alone (no env reset needed)."""
    cfg, a = learner.config, learner.num_agents
    o, s = learner.env.observation_size, learner.env.global_state_size
    k_role, k_ind, k_mix, k_vae = jax.random.split(key, 4)
    role = jax.vmap(lambda k: learner.role_net.init(k, jnp.zeros(o + a)))(jax.random.split(k_role, learner.num_heads))
    individual = jax.vmap(lambda k: learner.individual_net.init(k, jnp.zeros(o)))(jax.random.split(k_ind, a))
    vae = learner.vae.init(k_vae, jnp.eye(a), jnp.zeros((a, o)), jnp.zeros(a, jnp.int32))
    del cfg
    return rps.Params(
        agent=rps.AgentParams(role=role, individual=individual),
        mixer=learner.mixer.init(k_mix, jnp.zeros(a), jnp.zeros(s)),
        vae=vae,
    )


def test_q_is_role_head_plus_individual_head(nav4):
    learner = rps.make_learner(rps.Config(num_roles=2), nav4)
    params = _params(learner, jax.random.key(0))
    roles = jnp.array([1, 0, 1, 1])
    obs = jax.random.normal(jax.random.key(1), (3, 4, nav4.observation_size))
    on = rps.PolicyParams(params.agent, roles, jnp.array(1.0))
    agent_q = jax.jit(learner.agent_q)
    q, q_ind = agent_q(on, obs)
    assert q.shape == q_ind.shape == (3, 4, nav4.action_size)

    @jax.jit
    def by_agent(i, role):
        head = jax.tree.map(lambda x: x[role], params.agent.role)
        ind = jax.tree.map(lambda x: x[i], params.agent.individual)
        x = jnp.concatenate([obs[:, i], jnp.broadcast_to(jax.nn.one_hot(i, 4), (3, 4))], -1)
        return learner.role_net.apply(head, x), learner.individual_net.apply(ind, obs[:, i])

    for i in range(4):
        q_s, q_i = by_agent(i, roles[i])
        np.testing.assert_allclose(q[:, i], q_s + q_i, atol=1e-5)
        np.testing.assert_allclose(q_ind[:, i], q_i, atol=1e-5)
    # Pre-training (individual heads off): the role head alone.
    q_off, q_ind_off = agent_q(rps.PolicyParams(params.agent, roles, jnp.array(0.0)), obs)
    np.testing.assert_allclose(q_off, q - q_ind, atol=1e-5)
    assert float(jnp.abs(q_ind_off).max()) == 0.0


def _vae_with_means(vae_params, means):
    """Encoder weights that map one-hot id i to latent mean `means[i]` (log std 0):
    the hidden layer copies the one-hot, the output layer reads the means off it."""
    p = jax.tree.map(np.array, vae_params)
    enc = p["params"]["encoder"]
    a, latent = means.shape
    enc["Dense_0"]["kernel"][:] = 0.0
    enc["Dense_0"]["kernel"][np.arange(a), np.arange(a)] = 1.0
    enc["Dense_0"]["bias"][:] = 0.0
    enc["Dense_1"]["kernel"][:] = 0.0
    enc["Dense_1"]["kernel"][:a, :latent] = means
    enc["Dense_1"]["bias"][:] = 0.0
    return p


def test_role_assignment_by_kmeans_on_latent_means(nav4):
    learner = rps.make_learner(rps.Config(num_roles=None, max_roles=3), nav4)
    params = _params(learner, jax.random.key(0))
    means = np.array([[3.0, 0.0, 0.1], [-3.0, 0.1, 0.0], [3.1, 0.0, 0.0], [-3.0, 0.0, -0.1]], np.float32)
    params = params.replace(vae=_vae_with_means(params.vae, means))
    z = jnp.zeros((), jnp.int32)
    runner = rps.Runner(
        params=params,
        target=params,
        opt_state=None,
        buffer=None,
        env_state=None,
        key=jax.random.key(1),
        step=z,
        updates=z,
        iteration=jnp.array(7, jnp.int32),
        roles=jnp.zeros(4, jnp.int32),
        assigned=jnp.array(False),
        last_assign=z,
        num_roles=jnp.ones((), jnp.int32),
    )
    assign = jax.jit(learner._assign_roles)
    out = assign(runner)
    roles = np.asarray(out.roles)
    # Two clusters {0, 2} and {1, 3}; silhouette prefers K = 2 over K = 3.
    assert int(out.num_roles) == 2
    assert roles[0] == roles[2] and roles[1] == roles[3] and roles[0] != roles[1]
    assert bool(out.assigned) and int(out.last_assign) == 7
    # First assignment: every role head starts as the pre-trained head 0.
    for leaf in jax.tree.leaves(out.params.agent.role) + jax.tree.leaves(out.target.agent.role):
        np.testing.assert_array_equal(leaf, jnp.broadcast_to(leaf[0], leaf.shape))
    # Re-assignment with the same grouping keeps the role ids and leaves the heads alone.
    again = assign(out.replace(roles=jnp.array([2, 1, 2, 1], jnp.int32)))
    np.testing.assert_array_equal(again.roles, [2, 1, 2, 1])
    assert all(bool(jnp.all(a == b)) for a, b in zip(jax.tree.leaves(out.params), jax.tree.leaves(again.params)))


@pytest.mark.parametrize(
    "field, value, match",
    [
        ("num_roles", 5, "num_roles"),
        ("num_roles", 0, "num_roles"),
        ("latent_dim", 0, "latent_dim"),
        ("role_interval", 0, "role_interval"),
        ("alpha", -1.0, "alpha"),
        ("batch_size", 20000, "batch_size"),
    ],
)
def test_bad_config(nav4, field, value, match):
    with pytest.raises(ValueError, match=match):
        rps.make_learner(dataclasses.replace(rps.Config(), **{field: value}), nav4)


def test_choosing_k_needs_three_agents():
    with pytest.raises(ValueError, match="num_roles"):
        rps.make_learner(rps.Config(num_roles=None), make("navigation-2", backend="native"))


# -- smoke: a short run, vmapped over seeds as train.py does ----------------------
# The small foraging scene (foraging.config_small): every level 1, fast robots, 50 steps.
SMOKE = rps.Config(
    num_envs=4,
    rollout_len=4,
    updates_per_iteration=1,
    batch_size=16,
    buffer_size=256,
    learning_starts=32,
    hidden=(16,),
    individual_hidden=(8,),
    vae_hidden=(16,),
    pretrain_steps=48,
    role_interval=2,
    num_roles=None,
    max_roles=2,
)


def _all_moved(before, after) -> bool:
    return all(float(jnp.abs(a - b).max()) > 0 for a, b in zip(jax.tree.leaves(before), jax.tree.leaves(after)))


def test_smoke_vmapped_over_seeds():
    env = make("foraging-small-3", backend="native", check_actions=False, episode_length=5)
    learner = rps.make_learner(SMOKE, env)
    runner = jax.jit(jax.vmap(learner.init))(jax.random.split(jax.random.key(0), 2))
    before = runner.params
    run = jax.jit(jax.vmap(lambda r: jax.lax.scan(lambda r, _: learner.iterate(r), r, None, length=6)))
    runner, metrics = run(runner)
    # 16 env steps per iteration: updates from iteration 2 on, roles from iteration 3 (48 steps) on.
    np.testing.assert_array_equal(runner.updates, [5, 5])
    assert bool(runner.assigned.all())
    assert int(runner.roles.max()) < learner.num_heads
    for k, v in metrics.items():
        assert bool(jnp.all(jnp.isfinite(v))), k
    assert float(metrics["loss/td"][:, -1].min()) > 0.0 and float(metrics["loss/vae"][:, -1].min()) > 0.0
    assert float(metrics["loss/l1"][:, :3].max()) == 0.0  # individual heads off while pre-training
    assert float(metrics["loss/l1"][:, -1].min()) > 0.0
    np.testing.assert_array_equal(metrics["roles/num_roles"][:, -1], [2.0, 2.0])
    # Every parameter group trained: mixer, VAE, individual heads, and the role heads in use.
    for group in ("mixer", "vae"):
        assert _all_moved(getattr(before, group), getattr(runner.params, group)), group
    assert _all_moved(before.agent.individual, runner.params.agent.individual)
    in_use = int(runner.roles[0, 0])
    head = lambda p: jax.tree.map(lambda x: x[0, in_use], p.agent.role)
    assert _all_moved(head(before), head(runner.params))
    params = jax.tree.map(lambda x: x[0], learner.policy_params(runner))
    state = jax.jit(env.reset)(jax.random.key(3))
    carry = learner.policy_init(params, state, jax.random.key(4))
    actions, _ = jax.jit(learner.act, static_argnums=4)(params, carry, state, jax.random.key(5), True)
    assert actions.shape == (3,) and actions.dtype == jnp.int32


# -- learning ----------------------------------------------------------------------
# The roles test's settings (below): roles, not scores, are what it checks, and it
# was measured with these (a learning rate and reward scale of its own).
LEARN = rps.Config(
    num_envs=16,
    rollout_len=4,
    updates_per_iteration=4,
    batch_size=128,
    lr=1e-3,
    learning_starts=1000,
    eps_decay_steps=30_000,
    pretrain_steps=20_000,
    role_interval=200,
    num_roles=2,
    alpha=0.1,
    reward_scale=10.0,
)


@pytest.mark.slow
@learning.BOTH_SEED_SETS
def test_rps_learns_small_foraging(tmp_path, seeds):
    """5 seeds vmapped in one train.py run on foraging-small-2 (latest
    version), 800k env steps each, the default Config but `num_roles=2`
    (the default, K by silhouette, needs 3 agents) and lr 3e-4, the best
    of its rate grid (tune-forage-small2, experiments/TUNING.md), each
    seed's greedy policy scored on 64 fresh episodes against random (0) and
    the scripted controller (1). Pass: mean >= 0.5.

    The budget: first 500k, from the curve at 200k (0.17, extrapolated),
    where it measured 0.397 (seeds 0-4) and 0.300 (second set). Then the
    curve to 0.5 (benchmarks/RESULTS.md, time to competence, seeds 0-4, 32
    episodes per seed): 0.40 at 500k, 0.47 at 600k, 0.52 at 700k; 800k,
    one more 100k of margin, was fixed from it before this version ran.
    Measured at 800k at lr 1e-4 (2026-12-15 00:06-00:31 UTC, both sets
    side by side, load 3.6-4.3; train.py 1458 s and 1464 s): seeds 0-4 mean
    0.613, worst 0.514; second set mean 0.528, worst 0.475. At lr 3e-4
    (2026-12-21): second set mean 0.689, worst 0.617 (train.py 1786 s,
    beside two grid runs); seeds 0-4 mean 0.779, worst 0.605
    (train.py 2899 s, beside the default suite); on 20 more seeds drawn by
    the second set's rule (2026-12-24, experiments/LEARNING.md) 0.715
    [0.662, 0.768] (95% bootstrap), every seed >= 0.51."""
    cfg = rps.Config(num_roles=2, lr=3e-4)
    out = learning.train_and_score("rps", cfg, "foraging-small-2", 800_000, seeds, tmp_path)
    assert out["normalised_score"].mean() >= 0.5, out


# -- roles on a heterogeneous team -----------------------------------------------------
# The small arena and food of foraging-small-N; levels come from the robot types
# (haulers 2, scouts 1), so max_level is 2, and each type keeps its own wheel speed.
SMALL_HETERO = dict(
    scene=SceneConfig(half_width=1.0), max_level=2, num_food=3, reach=0.4, episode_length=50, check_actions=False
)
# K is R-PS's own choice: the silhouette over K in 2..3.
ROLES = dataclasses.replace(LEARN, num_roles=None, max_roles=3)


@pytest.mark.slow
def test_rps_roles_follow_robot_types():
    """foraging-hetero-4 (agents 0, 1 haulers; 2, 3 scouts) on the small scene,
    800 iterations = 51,200 env steps (about 6 minutes at a load average of 30
    on 2 cores; not timed alone); roles first assigned at 20,000 steps and
    re-assigned every 200 iterations. Seed 0 was fixed before the first run
    (the first seed tried, before any result was seen). K is R-PS's own
    silhouette choice in 2..3. Every assignment must match the robot types:
    adjusted Rand index >= 0.8, which with 4 agents in 2 types only the exact
    partition reaches (splitting one type in two scores 0.57), so K must come
    out as 2.

    Measured on this config (seed 0, then seed 1 as a check): with the KL
    weighed 1 per sampled transition the latent collapsed to the prior within
    6,400 steps (KL 1e-4 then 0.0000, sigma 1.00, |mu| 0.001) and the roles
    were noise (ARI 0 at 4 of 5 assignments); with the KL weighed 0 the means
    separated by type (distance 3.9 across, 0.03-0.07 within). With the KL per
    agent (rps module docstring): KL 17-22 nats per agent, distance 2.8-4.1
    across types and 0.02-0.06 within, K = 2 and ARI 1.0 at all 5
    assignments on both seeds. The greedy score is not asserted: at this
    budget it was below a random policy's (0.03-0.16 against 0.19 over 32
    episodes, with either loss); learning is tested on foraging-2 above."""
    env = make("foraging-hetero-4", backend="native", **SMALL_HETERO)
    types = np.array([env.config.team.index(t) for t in env.config.team])
    learner = rps.make_learner(ROLES, env)
    run = jax.jit(lambda r: jax.lax.scan(lambda r, _: learner.iterate(r), r, None, length=100))
    encode = jax.jit(lambda p: learner.vae.apply(p, jnp.eye(4), method=rps.RoleVAE.encode)[0])
    runner = jax.jit(learner.init)(jax.random.key(0))
    scores = []
    for _ in range(8):
        runner, metrics = run(runner)
        mu = np.asarray(encode(runner.params.vae))
        ari = kmeans.adjusted_rand_index(np.asarray(runner.roles), types)
        print(
            f"step {int(runner.step)}: roles {np.asarray(runner.roles)}, K {int(runner.num_roles)}, ARI {ari:.2f}, "
            f"KL {float(metrics['loss/vae_kl'].mean()):.2f}, recon {float(metrics['loss/vae_recon'].mean()):.3f}, "
            f"mu {np.round(mu, 2).tolist()}"
        )
        if bool(runner.assigned):
            scores.append(ari)
    assert len(scores) >= 5, scores  # assigned at 25,600 steps, then every 200 iterations
    assert min(scores) >= 0.8, scores
