"""The training driver (train.py, eval.py, algorithms/common.py) and IQL.

The runs here use navigation-2 on the native backend with 2 envs and a tiny
network; `train` caches env, learner and jitted functions per config, so the
runs of one config share one compilation.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import shutil
import subprocess
import sys
import types

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import algorithms
import eval as eval_script
import learning
import runs
import train
from algorithms import common, iql, rps
from mamujoco_tasks import make

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

TINY_ALGO = iql.Config(
    num_envs=2, hidden=(8,), batch_size=8, buffer_size=64, learning_starts=4, target_update_interval=8
)


def tiny_cfg(runs_dir, name, algo="iql", **kw) -> train.TrainConfig:
    """Two chunks of 10 iterations (2 envs: 20 env steps each), evaluated and
    checkpointed after each chunk."""
    return runs.tiny_config(runs_dir, name, algo, **kw)


@pytest.fixture(scope="module")
def env():
    return make("navigation-2", backend="native")


# -- IQL losses on hand-worked values ------------------------------------------

Q_ONLINE = jnp.array([[1.0, 3.0, 2.0, 0.0, 0.0], [0.0, 0.0, 0.0, 5.0, 1.0]])  # [A=2, n=5]
Q_TARGET = jnp.array([[0.5, 0.2, 4.0, 0.0, 0.0], [1.0, 1.0, 1.0, -2.0, 3.0]])


def test_double_q_targets_hand_worked():
    reward = jnp.array([[1.0, 0.5]])
    y = iql.double_q_targets(reward, jnp.array([False]), Q_ONLINE[None], Q_TARGET[None], 0.9)
    # agent 0: online argmax is action 1, target net values it 0.2: 1 + 0.9 * 0.2 = 1.18
    #          (plain max over the target net would give 1 + 0.9 * 4 = 4.6)
    # agent 1: online argmax is action 3, valued -2: 0.5 + 0.9 * -2 = -1.3
    np.testing.assert_allclose(y, [[1.18, -1.3]], rtol=1e-6)
    y = iql.double_q_targets(reward, jnp.array([True]), Q_ONLINE[None], Q_TARGET[None], 0.9)
    np.testing.assert_allclose(y, [[1.0, 0.5]])  # terminated: no bootstrap


def test_td_loss_hand_worked():
    # Q does not depend on the observation here: q_fn returns the table for every state.
    def q_fn(params, obs):
        return jnp.broadcast_to(params, obs.shape[:-1] + (5,))

    batch = iql.Transition(
        obs=jnp.zeros((1, 2, 3)),
        action=jnp.array([[2, 4]]),
        reward=jnp.array([[1.0, 0.5]]),
        next_obs=jnp.zeros((1, 2, 3)),
        terminated=jnp.array([False]),
    )
    (loss, aux), grad = jax.value_and_grad(lambda p: iql.td_loss(q_fn, p, Q_TARGET, batch, 0.9), has_aux=True)(Q_ONLINE)
    # agent 0: Q(s, 2) = 2, target 1.18, td 0.82; agent 1: Q(s, 4) = 1, target -1.3, td 2.3
    np.testing.assert_allclose(loss, (0.82**2 + 2.3**2) / 2, rtol=1e-5)  # 2.9812
    np.testing.assert_allclose(aux["train/td_abs"], (0.82 + 2.3) / 2, rtol=1e-5)  # 1.56
    np.testing.assert_allclose(aux["train/q_mean"], 1.5)
    # d loss / d Q(s, a_taken) = 2 td / 2 agents; the target (incl. its online argmax) is not differentiated
    expected = np.zeros((2, 5))
    expected[0, 2], expected[1, 4] = 0.82, 2.3
    np.testing.assert_allclose(grad, expected, rtol=1e-5, atol=1e-7)


def test_agent_ids_and_epsilon_schedule(env):
    obs = jnp.arange(6.0).reshape(2, 3)
    np.testing.assert_array_equal(iql.with_agent_ids(obs), [[0, 1, 2, 1, 0], [3, 4, 5, 0, 1]])
    learner = iql.make_learner(iql.Config(num_envs=10, epsilon_decay_steps=1000, epsilon_end=0.05), env)
    # 50 iterations of 10 envs = 500 of 1000 decay steps: halfway from 1.0 to 0.05 = 0.525
    np.testing.assert_allclose(learner.epsilon(jnp.array(50)), 0.525, rtol=1e-6)
    np.testing.assert_allclose(learner.epsilon(jnp.array(500)), 0.05, rtol=1e-6)  # clipped after decay


@pytest.mark.parametrize(
    "override, field",
    [
        ({"batch_size": 128, "buffer_size": 64}, "batch_size"),
        ({"num_envs": 0}, "num_envs"),
        ({"buffer_size": -1}, "buffer_size"),
        ({"hidden": (8, 0)}, "hidden"),
        ({"gamma": 1.5}, "gamma"),
        ({"learning_starts": -1}, "learning_starts"),
    ],
)
def test_iql_config_errors(env, override, field):
    with pytest.raises(ValueError, match=field):
        iql.make_learner(dataclasses.replace(iql.Config(), **override), env)


def test_iql_smoke_losses_finite_and_params_change(env):
    learner = iql.make_learner(TINY_ALGO, env)
    runner = jax.jit(learner.init)(jax.random.key(0))
    step = jax.jit(lambda r: jax.lax.scan(lambda r, _: learner.iterate(r), r, None, length=6))
    after, metrics = step(runner)
    assert int(after.iteration) == 6 and int(after.buffer.size) == 12  # 6 iterations of 2 envs
    assert np.all(np.isfinite(np.asarray(metrics["train/loss"])))
    assert float(metrics["train/loss"][-1]) > 0  # learning started (after 4 env steps)
    assert not runs.leaves_equal(runner.params, after.params)
    assert int(after.env_state.step_count[0]) == 6


# -- bootstrap ---------------------------------------------------------------


def test_bootstrap_ci_known_data():
    # The mean of 4 draws from [0, 0, 0, 1] is k / 4, k ~ Binomial(4, 1/4):
    # P(k <= 0) = 0.316 > 0.025, so the 2.5% point is 0; P(k <= 2) = 0.949 < 0.975 <= P(k <= 3) = 0.996,
    # so the 97.5% point is 3 / 4.
    assert common.bootstrap_ci([0, 0, 0, 1], seed=0) == (0.25, 0.0, 0.75)
    assert common.bootstrap_ci([2.5] * 7, seed=1) == (2.5, 2.5, 2.5)
    # Normal data: the interval is close to mean +- 1.96 sd / sqrt(n) (0.196 here), and covers the mean.
    x = np.random.default_rng(0).normal(3.0, 1.0, 400)
    mean, lo, hi = common.bootstrap_ci(x, seed=0)
    half = 1.96 * x.std() / np.sqrt(len(x))
    assert lo < mean < hi
    np.testing.assert_allclose([lo, hi], [mean - half, mean + half], atol=0.02)
    with pytest.raises(ValueError, match="empty"):
        common.bootstrap_ci([])


# -- config errors -------------------------------------------------------------


@pytest.mark.parametrize(
    "override, message",
    [
        ({"algo": "no-such-algo"}, "unknown algo"),
        ({"task": "navigaton-2"}, "unknown task name"),
        ({"total_steps": -5}, "total_steps"),
        ({"num_envs": -2}, "num_envs"),
        ({"eval_episodes": 0}, "eval_episodes"),
        ({"log_every": 0}, "log_every"),
        ({"num_envs": 3, "devices": 2}, "divisible by devices"),
        ({"devices": 64}, "devices"),
        ({"devices": 2, "num_envs": 2, "backend": "mjx"}, "deadlocks on CPU"),
        ({"seeds": (1, 1)}, "distinct"),
    ],
)
def test_train_config_errors(tmp_path, override, message):
    with pytest.raises(ValueError, match=message):
        train.setup(tiny_cfg(tmp_path, "bad", **override), TINY_ALGO)
    assert not os.path.exists(tmp_path / "bad")  # failed before making the run directory


def test_task_algo_mismatch_fails_before_the_run(tmp_path, monkeypatch):
    # An algorithm whose make_learner rejects the task (as hmaac does for a task
    # without the sub-task API) stops setup before anything is written.
    def make_learner(config, env):
        raise ValueError("needs the sub-task API (env.num_subtasks); navigation-2 lacks it")

    fake = types.SimpleNamespace(Config=iql.Config, make_learner=make_learner)
    monkeypatch.setitem(algorithms.ALGORITHMS, "needs-subtasks", "iql")
    real_get = algorithms.get
    monkeypatch.setattr(algorithms, "get", lambda name: fake if name == "needs-subtasks" else real_get(name))
    with pytest.raises(ValueError, match="sub-task API"):
        train.setup(tiny_cfg(tmp_path, "mismatch", algo="needs-subtasks"), TINY_ALGO)
    assert not os.path.exists(tmp_path / "mismatch")


def test_cli_reports_bad_config(capsys):
    with pytest.raises(SystemExit) as e:
        train.cli(["--algo", "no-such-algo"])
    assert e.value.code == 2
    assert "unknown algo 'no-such-algo'" in capsys.readouterr().err


def test_cli_help_lists_algorithm_hyperparameters(capsys):
    with pytest.raises(SystemExit):
        train.cli(["--algo", "iql", "--help"])
    out = capsys.readouterr().out
    for field in dataclasses.fields(iql.Config):
        assert f"--algo-config.{field.name.replace('_', '-')}" in out
    assert "Adam learning rate (paper: 1e-4)" in out and "--total-steps" in out


def test_cli_parses_both_configs():
    cfg, algo_cfg = train.parse(["--task", "navigation-2", "--seeds", "1", "2", "--algo-config.lr", "3e-4"])
    assert cfg.task == "navigation-2" and cfg.seeds == (1, 2) and train.run_seeds(cfg) == (1, 2)
    assert algo_cfg == dataclasses.replace(iql.Config(), lr=3e-4)


def test_chunk_boundaries_depend_only_on_the_counter():
    s = train.Schedule(steps_per_iteration=4, total_iterations=25, iterations_per_chunk=10)
    assert [s.chunk_end(i) for i in (0, 3, 10, 17, 20)] == [10, 10, 20, 20, 25]


# -- whole runs ----------------------------------------------------------------


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    runs = tmp_path_factory.mktemp("runs")
    return train.main(tiny_cfg(runs, "whole"), TINY_ALGO)


def test_run_writes_csv_tensorboard_config_and_checkpoints(uninterrupted):
    d = uninterrupted.run_dir
    with open(os.path.join(d, "config.json")) as f:
        saved = json.load(f)
    assert saved["train"]["task"] == "navigation-2" and saved["train"]["backend"] == "native"
    assert saved["algo_config"] == json.loads(json.dumps(dataclasses.asdict(TINY_ALGO)))
    assert saved["software"]["jax"] == jax.__version__ and saved["software"]["jax_backend"] == "cpu"
    assert saved["software"]["mujoco"] == mujoco.__version__ and "software_resumed" not in saved
    cfg, algo_cfg = train.load_config(d)
    assert algo_cfg == TINY_ALGO and cfg.total_steps == 40 and cfg.run_name == "whole"
    with open(os.path.join(d, "train.csv")) as f:
        rows = list(csv.DictReader(f))
    assert [int(r["step"]) for r in rows] == [20, 40]
    assert {"seed", "train/episode_return", "train/loss", "train/epsilon"} <= set(rows[0])
    with open(os.path.join(d, "eval.csv")) as f:
        rows = list(csv.DictReader(f))
    assert [int(r["step"]) for r in rows] == [20, 40]
    assert {"eval/return", "eval/landmarks_occupied/final", "eval/collisions/sum"} <= set(rows[0])
    assert any(name.startswith("events.out.tfevents") for name in os.listdir(d))
    assert common.Checkpointer(os.path.join(d, "checkpoints"), create=False).latest() == 20  # iterations
    assert uninterrupted.iteration == 20
    assert uninterrupted.eval["eval/return"].shape == (1,)


def test_a_shorter_chunk_runs_in_the_same_program_and_equals_a_scan(uninterrupted, tmp_path):
    # The tiny runs' chunk program (10 iterations; compiled by the run above and
    # cached by train.compiled): a chunk of 10, then a run's last, shorter chunk
    # of 3, against one lax.scan of all 13.
    cfg, module, _, env, learner = train.build(tiny_cfg(tmp_path, "chunks"), TINY_ALGO)
    _, init, run, _ = train.compiled(learner, module.make_learner, env, 1, cfg.eval_episodes)
    start = init(common.seed_keys(train.run_seeds(cfg))[0])  # the run above: seed 3
    got_a, got_ma = run(start, 10, 10)
    jax.tree.map(lambda m: m[:, :3], got_ma)  # the metrics' slices compile their own small programs, here
    compiles = []

    def on_event(name, secs, **kw):
        if name == "/jax/core/compile/backend_compile_duration":
            compiles.append(secs)

    jax.monitoring.register_event_duration_secs_listener(on_event)
    try:
        got_b, got_mb = jax.block_until_ready(run(got_a, 3, 10))
    finally:
        jax.monitoring.unregister_event_duration_listener(on_event)
    assert compiles == []  # the loop was not compiled again for 3 iterations

    def one_seed(runner):
        return jax.lax.scan(lambda r, _: learner.iterate(r), runner, None, length=13)

    want, want_m = jax.jit(jax.vmap(one_seed))(start)
    assert runs.leaves_equal(got_b, want)  # params, optimiser, buffer, env states, keys
    assert set(got_ma) == set(got_mb) == set(want_m)
    for k, w in want_m.items():
        assert np.array_equal(np.concatenate([got_ma[k], got_mb[k]], axis=1), w), k
    with pytest.raises(ValueError, match="length: expected 1..10 iterations, got 11"):
        run(got_a, 11, 10)


def test_resume_after_a_kill_gives_the_same_run(uninterrupted, tmp_path, monkeypatch):
    # Kill the run while it saves its second checkpoint: chunk 2 was logged but not
    # saved. The resumed run must redo chunk 2 and end exactly as the whole run.
    saves = runs.kill_at_second_save(monkeypatch, tiny_cfg(tmp_path, "killed"), TINY_ALGO)
    run_dir = str(tmp_path / "killed")
    assert saves == [10]
    resumed = train.main(train.TrainConfig(resume=run_dir, progress=False))
    assert resumed.iteration == uninterrupted.iteration == 20
    assert runs.leaves_equal(resumed.runner, uninterrupted.runner)  # params, optimiser, buffer, env states, keys
    assert runs.same_logs(run_dir, uninterrupted.run_dir)


def test_resume_rejects_changed_settings(uninterrupted):
    with pytest.raises(ValueError, match="task"):
        train.setup(train.TrainConfig(resume=uninterrupted.run_dir, task="navigation-3"))
    with pytest.raises(ValueError, match="not a run directory"):
        train.setup(train.TrainConfig(resume="/nonexistent/run"))


def test_resume_without_a_checkpoint_is_a_config_error(tmp_path, capsys):
    # A run killed before its first save: config.json, no checkpoint.
    run_dir = train.setup(tiny_cfg(tmp_path, "early"), TINY_ALGO).run_dir
    with pytest.raises(ValueError, match="holds no checkpoint"):
        train.setup(train.TrainConfig(resume=run_dir, progress=False))
    with pytest.raises(SystemExit) as e:
        train.cli(["--resume", run_dir])
    assert e.value.code == 2 and "error: resume:" in capsys.readouterr().err


@runs.NO_LATE_READS
def test_cli_names_every_damaged_checkpoint_and_exits(uninterrupted, tmp_path, capsys):
    run_dir = str(tmp_path / "damaged")
    shutil.copytree(uninterrupted.run_dir, run_dir)
    ck = os.path.join(run_dir, "checkpoints")
    kept = sorted(int(n) for n in os.listdir(ck) if n.isdigit())
    for i in kept:
        runs.damage_checkpoint(ck, i)
    with pytest.raises(SystemExit) as e:
        train.cli(["--resume", run_dir, "--no-progress"])
    err = capsys.readouterr().err
    assert e.value.code == 1 and "error: resume: no intact checkpoint" in err
    assert kept and all(f"checkpoint {i} under" in err for i in kept)


@runs.NO_LATE_READS
def test_eval_reads_past_a_damaged_checkpoint_and_leaves_it_in_place(uninterrupted, tmp_path, capsys):
    # An evaluation writes nothing in a run's directory: the damaged checkpoint stays for the trainer to handle.
    run_dir = str(tmp_path / "evaluated")
    shutil.copytree(uninterrupted.run_dir, run_dir)
    ck = os.path.join(run_dir, "checkpoints")
    older, newest = sorted(int(n) for n in os.listdir(ck) if n.isdigit())[-2:]
    runs.damage_checkpoint(ck, newest)
    before = sorted(os.listdir(ck))
    common.drop_late_checkpoint_reads()  # as eval.py's cli does: the test calls its load
    iteration = eval_script.load(run_dir)[-1]
    assert iteration == older and sorted(os.listdir(ck)) == before
    assert f"checkpoint {newest} under {ck} is damaged" in capsys.readouterr().err


def test_resume_under_other_software_warns_and_records_it(uninterrupted, tmp_path, monkeypatch, capsys):
    run_dir = tmp_path / "moved"
    shutil.copytree(uninterrupted.run_dir, run_dir)
    started = train.software()
    train.setup(train.TrainConfig(resume=str(run_dir), progress=False))
    assert "warning" not in capsys.readouterr().err  # same software: nothing to say
    monkeypatch.setattr(train, "software", lambda: {**started, "mujoco": "9.9.9"})
    train.setup(train.TrainConfig(resume=str(run_dir), progress=False))
    err = capsys.readouterr().err
    assert f"mujoco {started['mujoco']} -> 9.9.9" in err and "not bit-identically" in err
    with open(run_dir / "config.json") as f:
        saved = json.load(f)
    assert saved["software"] == started  # what the run started under stays
    assert [r["mujoco"] for r in saved["software_resumed"]] == ["9.9.9"]


def test_eval_script_prints_bootstrap_interval(uninterrupted, tmp_path, capsys):
    video = tmp_path / "episode.mp4"
    out = eval_script.main(
        eval_script.EvalConfig(checkpoint=uninterrupted.run_dir, episodes=8, video=str(video), width=64, height=48)
    )
    text = capsys.readouterr().out
    assert "95% bootstrap CI over episodes" in text and "landmarks_occupied/final" in text
    assert out["return"].shape == (1, 8) and np.all(np.isfinite(out["return"]))
    mean, lo, hi = common.bootstrap_ci(out["return"][0], seed=0)
    assert f"{mean:.2f}" in text and f"[{lo:.2f}, {hi:.2f}]" in text
    import imageio.v2 as imageio

    reader = imageio.get_reader(video)
    assert reader.count_frames() == 101  # the reset state and 100 steps
    assert reader.get_data(50).std() > 0  # not a blank frame


# -- roles.csv (learners with roles(runner), here R-PS) ---------------------------

# 10 iterations of 2 envs per chunk; roles are first assigned at 30 env steps
# (iteration 15), so chunk 1 ends in pre-training and chunk 2 after the assignment.
TINY_RPS = rps.Config(
    num_envs=2,
    rollout_len=1,
    updates_per_iteration=1,
    hidden=(8,),
    individual_hidden=(4,),
    vae_hidden=(8,),
    mixer_embed=4,
    mixer_hyper_hidden=8,
    batch_size=8,
    buffer_size=64,
    learning_starts=4,
    pretrain_steps=30,
    role_interval=2,
    num_roles=2,
)


def _rps_cfg(runs_dir, name, **kw) -> train.TrainConfig:
    return tiny_cfg(runs_dir, name, algo="rps", seeds=(3, 4), **kw)


@pytest.fixture(scope="module")
def rps_whole(tmp_path_factory):
    return train.main(_rps_cfg(tmp_path_factory.mktemp("runs"), "rps"), TINY_RPS)


def _read_csv(path) -> list[dict[str, str]]:
    with open(path) as f:
        return list(csv.DictReader(f))


def test_roles_csv_records_each_agents_role(rps_whole):
    rows = _read_csv(os.path.join(rps_whole.run_dir, "roles.csv"))
    assert list(rows[0]) == ["step", "seed", "agent_0", "agent_1"]
    assert [(int(r["step"]), int(r["seed"])) for r in rows] == [(20, 3), (20, 4), (40, 3), (40, 4)]
    roles = np.array([[int(r["agent_0"]), int(r["agent_1"])] for r in rows])
    np.testing.assert_array_equal(roles[:2], 0)  # pre-training: one shared network
    # After the assignment: K = 2 roles for 2 agents, one each, as the runner holds them.
    np.testing.assert_array_equal(roles[2:], np.asarray(rps_whole.runner.roles))
    assert sorted(roles[2]) == sorted(roles[3]) == [0, 1]


def test_no_roles_csv_without_a_roles_method(uninterrupted):
    assert not hasattr(uninterrupted.learner, "roles")
    assert not os.path.exists(os.path.join(uninterrupted.run_dir, "roles.csv"))


def test_roles_csv_is_truncated_on_resume(rps_whole, tmp_path, monkeypatch):
    # Killed while saving the second checkpoint, after chunk 2's rows were written:
    # the resumed run drops them and writes them again, once.
    runs.kill_at_second_save(monkeypatch, _rps_cfg(tmp_path, "killed"), TINY_RPS)
    run_dir = str(tmp_path / "killed")
    assert len(_read_csv(os.path.join(run_dir, "roles.csv"))) == 4  # both chunks logged before the kill
    train.main(train.TrainConfig(resume=run_dir, progress=False))
    with open(os.path.join(run_dir, "roles.csv")) as a, open(os.path.join(rps_whole.run_dir, "roles.csv")) as b:
        assert a.read() == b.read()


@pytest.mark.slow
def test_sharded_run_matches_one_device(uninterrupted, tmp_path):
    # Two CPU devices need XLA_FLAGS before JAX starts: a subprocess.
    cmd = [sys.executable, "train.py", "--task", "navigation-2", "--algo", "iql", "--seed", "3", "--total-steps", "40"]
    cmd += ["--backend", "native", "--eval-every", "20", "--eval-episodes", "2", "--checkpoint-every", "20"]
    cmd += ["--log-every", "20", "--runs-dir", str(tmp_path), "--run-name", "sharded", "--devices", "2"]
    cmd += ["--no-progress", "--algo-config.num-envs", "2", "--algo-config.hidden", "8"]
    cmd += ["--algo-config.batch-size", "8", "--algo-config.buffer-size", "64", "--algo-config.learning-starts", "4"]
    cmd += ["--algo-config.target-update-interval", "8"]
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "sharded over 2 devices" in proc.stdout
    with open(tmp_path / "sharded" / "train.csv") as a, open(os.path.join(uninterrupted.run_dir, "train.csv")) as b:
        sharded, single = list(csv.DictReader(a)), list(csv.DictReader(b))
    for r, s in zip(sharded, single, strict=True):
        np.testing.assert_allclose([float(v) for v in r.values()], [float(v) for v in s.values()], rtol=1e-4, atol=1e-5)


# -- IQL learns ------------------------------------------------------------------


@pytest.mark.slow
@learning.BOTH_SEED_SETS
def test_iql_learns_navigation_2(tmp_path, seeds):
    """5 seeds vmapped (seeds 0-4 fixed before the first run; the second set
    drawn by rule, tests/learning.py), 200k env steps each, the
    default Config (4 gradient steps per 16 env steps, experiments/LEARNING.md)
    at lr 3e-4, the best rate of the tuning grid (experiments/TUNING.md: 0.84
    against 0.71 at the paper's 1e-4), each seed's greedy policy scored on 64
    fresh episodes. Pass: mean normalised score >= 0.5, every seed >= 0.3.
    Measured (2026-12-20 21:51-22:05 UTC, load 5, beside two training runs):
    seeds 0-4 mean 0.798, worst 0.767 (374 s); second seeds mean 0.784, worst
    0.716 (397 s); on 20 more seeds drawn by the second set's rule (2026-12-24,
    experiments/LEARNING.md) 0.778 [0.757, 0.797] (95% bootstrap), worst seed
    0.671. At the default lr 1e-4 the second seeds gave mean 0.673,
    worst 0.567 (2026-12-14)."""
    out = learning.train_and_score("iql", iql.Config(lr=3e-4), "navigation-2", 200_000, seeds, tmp_path)
    assert out["normalised_score"].mean() >= 0.5, out
    assert out["normalised_score"].min() >= 0.3, out
