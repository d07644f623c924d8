"""The experiment machinery (experiments/): presets and their budgets, run
statuses, measures, statistics, damaged checkpoints, resuming a killed
grid, and a tiny preset through a local Ray (curves CSV, figure, table)."""

from __future__ import annotations

import dataclasses
import functools
import os
import re

import numpy as np
import pytest

import algorithms
import runs
import train
from algorithms import common
from experiments import launch, presets, stats, update_time
from experiments.presets import PRESETS, Variant
from mamujoco_tasks import foraging, registry

# -- config overrides of the scripts -------------------------------------------


def test_parse_overrides_literals_strings_and_errors():
    got = algorithms.parse_overrides(("lr=1e-3", "hidden=(64, 64)", "recurrent=True", "value_input=local"))
    assert got == {"lr": 1e-3, "hidden": (64, 64), "recurrent": True, "value_input": "local"}
    for bad in ("lr", "=3"):
        with pytest.raises(ValueError, match="expected field=value"):
            algorithms.parse_overrides((bad,))


# -- presets -------------------------------------------------------------------


def test_presets_budgets_and_seeds():
    for name, p in PRESETS.items():
        if name == "smoke":
            continue
        assert len(p.seeds) >= 5, name
        if p.tuning:  # at the learning tests' budget, however long the grid takes
            assert p.proposed is None and p.full_steps == p.cpu_steps, name
            continue
        assert p.full_steps == 5_000_000, name
        # Sized for about 90 minutes on the CPU machine with every variant written; the
        # update-time preset's budget is what its measure needs (R-PS past its pre-training).
        minutes = presets.estimate_minutes(p)
        assert presets.uncounted_overrides(p) == (), name  # so the estimate counts what it runs
        if p.measure == "update_time":
            import algorithms.rps as rps

            assert p.cpu_steps >= rps.Config().pretrain_steps + 10_000, name
            assert minutes <= 110, (name, minutes)
        else:
            assert 70 <= minutes <= 92, (name, minutes)
        assert p.proposed in [v.label for v in p.variants], name
        assert set(p.tasks_for(full=False)) <= set(p.tasks_for(full=True)) == set(p.tasks), name
        for t in p.tasks:
            registry.resolve(t)
    # MAAC's batch and update ratio raised: `--list` says its estimate leaves them out
    assert presets.uncounted_overrides(PRESETS["tune-nav2-ratio"]) == ("batch_size", "updates_per_iteration")
    assert presets.uncounted_overrides(PRESETS["tune-nav2-ratio"], runnable=("iql",)) == ()
    assert PRESETS["forage-curves"].task_overrides == ("episode_length=100",)
    assert PRESETS["forage-scale"].measure == "food_per_100"
    assert PRESETS["forage-time"].measure == "update_time"


def test_rps_without_roles_is_qmix_with_the_shared_settings():
    import algorithms.qmix as qmix
    import algorithms.rps as rps

    p = PRESETS["ablate-rps"]
    no_roles, full = p.variant("rps-no-roles"), p.variant("rps")
    assert no_roles.algo == "qmix"
    q = qmix.Config(**dict(no_roles.overrides))
    r = rps.Config(**dict(full.overrides))
    # every QMIX field equal between the two (R-PS's Config extends QMIX's)
    for f in dataclasses.fields(qmix.Config):
        assert getattr(q, f.name) == getattr(r, f.name), f.name
    # and no learner gets a preset-only setting the others do not
    for name, preset in PRESETS.items():
        if preset.tuning:
            continue  # the same grid for every learner (test_tuning_grid_is_the_same_for_every_learner)
        for v in preset.variants:
            assert set(dict(v.overrides)) <= {"alpha", "l1_coef", "high_level_period", "flat"}, (name, v)
    assert dict(p.variant("rps-no-l1").overrides)["l1_coef"] == 0.0
    assert dict(p.variant("rps-no-intrinsic").overrides)["alpha"] == 0.0


def _batch_grid(preset) -> bool:
    """A grid over the batch per update (`batch_grid`) rather than over the rates alone:
    some learner's variants differ in their env batch."""
    envs = [(v.algo, dict(v.overrides).get("num_envs")) for v in preset.variants]
    return any(len({e for a, e in envs if a == algo}) > 1 for algo, _ in envs)


def _ratio_grid(preset) -> bool:
    """A grid over the update ratio (`ratio_grid`): some variant sets `updates_per_iteration`."""
    return any("updates_per_iteration" in dict(v.overrides) for v in preset.variants)


def test_tuning_grid_is_the_same_for_every_learner():
    grids = {name: p for name, p in PRESETS.items() if p.tuning and not _batch_grid(p) and not _ratio_grid(p)}
    assert grids
    for name, p in grids.items():
        algos = list(dict.fromkeys(v.algo for v in p.variants))
        for algo in algos:
            fields = [f.name for f in dataclasses.fields(algorithms.get(algo).Config)]
            lr_fields = tuple(f for f in fields if f == "lr" or f.endswith("_lr"))
            assert presets.LR_FIELDS.get(algo, ("lr",)) == lr_fields, (algo, lr_fields)
            mine = [v for v in p.variants if v.algo == algo]
            # every learning rate of the Config at each value of the one grid, nothing else but
            # R-PS's two roles on a 2-robot scene, and the recurrent grid's option (with MAPPO's
            # batch of tune-nav2-batch's best point, which its recurrent test runs)
            recurrent = name == "tune-nav2-recurrent"
            required = {"num_roles": 2} if algo == "rps" else {}
            if recurrent:
                required = {"recurrent": True, **required}
                required |= {"num_envs": 64, "rollout_len": 25} if algo == "mappo" else {}
            assert [dict(v.overrides) for v in mine] == [
                {**required, **dict.fromkeys(lr_fields, lr)} for lr in presets.TUNING_LRS
            ]
            tag = "-rnn" if recurrent else ""
            assert [v.label for v in mine] == [f"{algo}{tag}-lr{x}" for x in ("1e-4", "3e-4", "1e-3", "3e-3")]
            assert launch.precheck(_spec(mine[0], task=p.tasks[0])) is None, (name, algo)


def test_batch_grid_sets_the_rates_and_the_batch_alone():
    assert [name for name, p in PRESETS.items() if p.tuning and _batch_grid(p)] == ["tune-nav2-batch"]
    p = PRESETS["tune-nav2-batch"]
    assert p.tasks == ("navigation-2",) and p.cpu_steps == 200_000
    for v in p.variants:
        envs, steps = (int(x) for x in v.label.rsplit("-", 1)[1].split("x"))
        rates = presets.LR_FIELDS.get(v.algo, ("lr",))
        assert dict(v.overrides) == {**dict.fromkeys(rates, 1e-3), "num_envs": envs, "rollout_len": steps}, v
        assert algorithms.get(v.algo).Config(**dict(v.overrides)).num_envs == envs
    assert {v.algo for v in p.variants} == {"coma", "mappo", "ippo"}
    assert launch.precheck(_spec(p.variants[0])) is None


def test_ratio_grid_at_the_old_batch_and_maac_at_the_value_learners_ratio():
    assert [name for name, p in PRESETS.items() if p.tuning and _ratio_grid(p)] == ["tune-nav2-ratio"]
    p = PRESETS["tune-nav2-ratio"]
    assert p.tasks == ("navigation-2",) and p.cpu_steps == 200_000
    config = algorithms.get("maac").Config
    # MAAC's old batch of 1024 at one gradient step per 16, 8 and 4 env steps; its defaults are now
    # the value learners' ratio and batch
    assert config().num_envs // config().updates_per_iteration == 4
    for other in ("iql", "qmix", "rps"):
        c = algorithms.get(other).Config()
        assert (c.batch_size, c.num_envs * getattr(c, "rollout_len", 1) // c.updates_per_iteration) == (
            config().batch_size,
            4,
        ), other
    configs = [config(**dict(v.overrides)) for v in p.variants]
    assert [(c.batch_size, c.num_envs // c.updates_per_iteration) for c in configs] == [
        (1024, 16),
        (1024, 8),
        (1024, 4),
    ]
    for v, u in zip(p.variants, (1, 2, 4)):
        assert v.algo == "maac" and v.label == f"maac-batch1024-lr1e-3-updates{u}"
        assert dict(v.overrides) == {
            "batch_size": 1024,
            "critic_lr": 1e-3,
            "policy_lr": 1e-3,
            "updates_per_iteration": u,
        }
    assert launch.precheck(_spec(p.variants[0])) is None


def test_normalised_scores_and_the_tuning_choice(tmp_path, monkeypatch):
    from experiments import references, report

    assert report.normalise((-300.0, -400.0, -200.0), -500.0, -100.0) == (0.5, 0.25, 0.75)
    assert report.normalise((1.0, 0.0, 2.0), -1.0, None) is None
    assert report.normalise((1.0, 0.0, 2.0), -1.0, -1.0) is None  # no span between the references
    name, p = "tune-nav2", PRESETS["tune-nav2"]
    outcomes = [o for o in _fake_outcomes(name) if o.spec.variant.algo in ("iql", "coma")]
    for o in outcomes:  # iql's 3e-4 and coma's 1e-4 score best; coma's 1e-3 did not finish
        bonus = {"iql-lr3e-4": 5.0, "coma-lr1e-4": 3.0}.get(o.spec.variant.label, 0.0)
        for r in o.rows:
            r["measure"] += bonus
    outcomes = [o for o in outcomes if o.spec.variant.label != "coma-lr1e-3"]
    monkeypatch.setattr(references, "cached", lambda *a, **k: (0.0, 10.0))
    md = report.write(name, p, outcomes, str(tmp_path), 1000, (0, 1, 2), False)
    # the made-up measure at the last step is 10 + seed + 2 agents: mean 13 (+ the bonus)
    assert "| navigation-2-v1 | iql-lr1e-4 | 13.00 [" in md and "| 1.30 [" in md
    assert "| navigation-2-v1 | iql | iql-lr3e-4 | 1.80 [" in md and "| 4 of 4 |" in md
    assert "| navigation-2-v1 | coma | coma-lr1e-4 | 1.60 [" in md and "| 3 of 4 |" in md
    assert "| navigation-2-v1 | mappo | none | | 0 of 4 |" in md
    assert "Probability of improvement" not in md
    assert "1,000 env steps per seed (the budget of the learning test on this task: 200,000)" in md
    # the settings line names every variant's overrides of its Config defaults
    assert "; overrides: coma-lr1e-4: lr=0.0001, critic_lr=0.0001; " in md and "iql-lr3e-3: lr=0.003" in md


# -- statuses ------------------------------------------------------------------


def _spec(variant: Variant, task="navigation-2", steps=2000, runs_dir="runs", **kw) -> launch.RunSpec:
    preset = dataclasses.replace(PRESETS["smoke"], variants=(variant,), tasks=(task,))
    return dataclasses.replace(launch.make_specs("t", preset, steps, (0, 1), runs_dir)[0], **kw)


class _NoSubtasks:  # a task class without the sub-task interface
    pass


def test_statuses_of_runs_that_cannot_be_made(monkeypatch):
    assert launch.precheck(_spec(Variant("nonesuch", "nonesuch"))) == "missing"
    assert launch.precheck(_spec(Variant("iql", "iql"))) is None
    assert launch.precheck(_spec(PRESETS["ablate-hmaac"].variant("hmaac-flat"))) is None
    odd = launch.precheck(_spec(Variant("hmaac-odd", "hmaac", (("nonesuch_field", 1),))))
    assert odd == "missing: hmaac.Config has no field 'nonesuch_field'"
    hitmac = _spec(Variant("hitmac", "hitmac"))
    assert launch.precheck(hitmac) is None  # navigation has sub-tasks
    monkeypatch.setitem(registry.TASKS, hitmac.task, functools.partial(_NoSubtasks))
    assert launch.precheck(hitmac) == "not defined for this task"


def test_a_failing_run_is_reported_and_the_grid_goes_on(monkeypatch, tmp_path):
    def boom(s):
        raise RuntimeError("diverged")

    monkeypatch.setattr(launch.train, "run", boom)
    specs = [_spec(Variant("iql", "iql"), runs_dir=str(tmp_path)), _spec(Variant("nonesuch", "nonesuch"))]
    lines = []
    out = launch.run_grid(specs, str(tmp_path / "results"), log=lines.append)
    assert out[0].status == "failed: RuntimeError: diverged" and "Traceback" in out[0].error
    assert out[1].status == "missing"
    assert any("iql: failed: RuntimeError: diverged" in ln for ln in lines)
    assert not os.path.exists(tmp_path / "results" / "runs")  # nothing saved as finished


# -- measures and statistics ---------------------------------------------------


def test_measures():
    v = {"return": 3.0, "food_collected/sum": 7.0}
    assert launch.measure_value(v, "return", 200) == 3.0
    assert launch.measure_value(v, "food_per_100", 200) == pytest.approx(3.5)
    assert launch.measure_value(v, "food_per_100", 100) == pytest.approx(7.0)
    with pytest.raises(KeyError, match="food_collected/sum"):
        launch.measure_value({"return": 1.0}, "food_per_100", 200)
    with pytest.raises(ValueError, match="measure"):
        launch.measure_value(v, "reward", 200)


def test_update_time_of_an_unknown_algorithm_is_an_error_not_a_nan():
    with pytest.raises(ValueError, match="no update step known for algo 'iql'"):
        update_time.seconds_per_1000_steps("iql", None, None)
    spec = _spec(Variant("iql", "iql"), measure="update_time")
    assert launch.precheck(spec).startswith("not run: no update step known for iql")


def test_aggregates_equal_rliables_bit_for_bit():
    _, metrics = stats._rly()
    rng = np.random.default_rng(0)
    for trial in range(300):
        nx, ny, tasks = rng.integers(1, 10, size=3)
        x, y = rng.normal(size=(nx, tasks)), rng.normal(size=(ny, tasks))
        if trial % 2:  # ties within and across the two
            x, y = np.round(3 * x) / 3, np.round(3 * y) / 3
        if trial % 7 == 0:
            y = x.copy()
            y[:, 0] = x[::-1, 0]  # one column equal as a set, not as an array
        assert stats.iqm(x) == metrics.aggregate_iqm(x), (x,)
        assert stats.improvement(x, y) == metrics.probability_of_improvement(x, y), (x, y)
    assert stats.improvement(x, x) == metrics.probability_of_improvement(x, x) == 0.5
    # hand-worked: per task, U / (3 * 2); task 0: 5 pairs above, 1 tie: 5.5 / 6; task 1: 0 / 6
    x, y = np.array([[1.0, 0.0], [2.0, 0.0], [3.0, 0.0]]), np.array([[1.0, 1.0], [0.0, 1.0]])
    assert stats.improvement(x, y) == pytest.approx((5.5 / 6 + 0.0) / 2)


def test_statistics_on_hand_values():
    x = np.array([[1.0], [2.0], [3.0], [4.0], [100.0]])
    m = stats.mean_and_iqm(x, reps=500)
    assert m["mean"][0] == pytest.approx(22.0)
    assert m["iqm"][0] == pytest.approx(3.0)  # the middle three of five
    assert m["mean"][1] <= 22.0 <= m["mean"][2]
    # the same scores and seed give the same intervals on every call, whatever
    # NumPy's global generator holds, and leave that generator as it was
    np.random.seed(123)
    before = np.random.get_state()[1].copy()
    assert stats.mean_and_iqm(x, reps=500) == m
    assert (np.random.get_state()[1] == before).all()
    np.random.rand()
    assert stats.mean_and_iqm(x, reps=500) == m
    assert stats.mean_and_iqm(x, reps=500, seed=1) != m
    curves = np.array([[1.0, 2.0], [3.0, 5.0], [0.0, 9.0]])
    band = stats.curve_band(curves, reps=500)
    assert all((a == b).all() for a, b in zip(band, stats.curve_band(curves, reps=500)))
    p, lo, hi = stats.probability_of_improvement(x + 1000.0, x, reps=500)
    assert p == pytest.approx(1.0) and lo == pytest.approx(1.0)
    assert stats.probability_of_improvement(x, x, reps=500)[0] == pytest.approx(0.5)
    with pytest.raises(ValueError, match="finite"):
        stats.mean_and_iqm(np.array([[1.0], [np.nan]]))
    rows = [
        {"algo": "a", "task": "t", "seed": s, "step": st, "measure": 10.0 * s + st} for s in (0, 1) for st in (1, 2)
    ]
    np.testing.assert_allclose(stats.score_matrix(rows, "a", ["t"], "measure", [0, 1]), [[2.0], [12.0]])
    assert stats.score_matrix(rows, "a", ["t"], "measure", [0, 1, 2]) is None


# -- checkpoints, resume -------------------------------------------------------


def _runner(v: float):
    import jax
    import jax.numpy as jnp

    return {"w": jnp.full((64,), v), "key": jax.random.key(int(v))}


@runs.NO_LATE_READS
def test_damaged_latest_checkpoint_falls_back_to_the_newest_intact(tmp_path, capsys):
    import jax

    common.drop_late_checkpoint_reads()  # as train.py does: this test restores checkpoints itself
    d = str(tmp_path / "ck")
    c = common.Checkpointer(d, max_to_keep=3)
    for i in (1, 2, 3):
        c.save(i, _runner(float(i)))
    c.close()
    runs.damage_checkpoint(d, 3)
    c = common.Checkpointer(d, create=False)
    runner, it = c.restore(jax.eval_shape(lambda: _runner(0.0)))
    assert it == 2 and float(runner["w"][0]) == 2.0
    err = capsys.readouterr().err
    assert f"checkpoint 3 under {d} is damaged" in err
    assert os.path.isdir(os.path.join(d, "damaged-3")) and c.latest() == 2
    c.save(3, _runner(3.0))  # the resumed run can save that iteration again (keeping 2: 2 and 3)
    c.wait()
    runs.damage_checkpoint(d, 3)
    runs.damage_checkpoint(d, 2)
    with pytest.raises(common.DamagedCheckpointError, match="no intact checkpoint"):
        c.restore(jax.eval_shape(lambda: _runner(0.0)))
    c.close()


@runs.NO_LATE_READS
def test_a_damaged_checkpoint_leaves_no_late_read_behind(tmp_path, caplog):
    # Each read of a damaged 40-array checkpoint leaves tensorstore's other reads running after
    # orbax has closed its loop: unfiltered, 11 of 12 tries in a row printed 17-38 "Event loop
    # is closed" tracebacks, some also asyncio's "exception was never retrieved" logs. Three here.
    import gc
    import time

    import jax
    import jax.numpy as jnp

    def runner(v: float):
        return {f"w{i}": jnp.full((256,), v + i) for i in range(40)}

    common.drop_late_checkpoint_reads()
    for t in range(3):
        d = str(tmp_path / f"ck{t}")
        c = common.Checkpointer(d, max_to_keep=3)
        c.save(1, runner(1.0))
        c.save(2, runner(2.0))
        c.close()
        runs.damage_checkpoint(d, 2)
        c = common.Checkpointer(d, create=False)
        restored, it = c.restore(jax.eval_shape(lambda: runner(0.0)))
        assert it == 1 and float(restored["w39"][0]) == 40.0
        c.close()
    time.sleep(0.2)  # the reads finish, and their futures are collected, within the test
    gc.collect()
    assert not [r.getMessage() for r in caplog.records if "never retrieved" in r.getMessage()]


def _tiny(tmp_path, steps: int) -> launch.RunSpec:
    return dataclasses.replace(
        _spec(Variant("iql", "iql"), steps=steps, runs_dir=str(tmp_path / "runs")),
        eval_every=640,
        log_every=640,
        checkpoint_every=640,
        eval_episodes=2,
    )


@runs.NO_LATE_READS
def test_a_killed_grid_resumes_its_run_past_a_damaged_checkpoint(tmp_path, capsys):
    # A run killed at 1280 of its 2560 steps, resumed and killed again at 1920 (its checkpoints
    # at 640, 1280, 1920), the newest one damaged.
    spec = _tiny(tmp_path, 2560)
    part = dataclasses.replace(launch._train_config(spec), total_steps=1280)
    train.main(part, train.algorithms.get("iql").Config())
    train.main(train.TrainConfig(resume=spec.run_dir, total_steps=1920, progress=False))
    ck = os.path.join(spec.run_dir, "checkpoints")
    newest = max(int(n) for n in os.listdir(ck) if n.isdigit())
    runs.damage_checkpoint(ck, newest)
    capsys.readouterr()
    results = str(tmp_path / "results")
    (o,) = launch.run_grid([spec], results)
    out = capsys.readouterr()
    assert o.status == "done", o.error
    assert "resuming" in out.out and f"checkpoint {newest} under" in out.err and "is damaged" in out.err
    steps = sorted({r["step"] for r in o.rows})
    assert steps[-1] >= 2560 and {r["seed"] for r in o.rows} == {0, 1}
    assert all(r["task"] == "navigation-2-v1" for r in o.rows)
    # Run again: the finished run is skipped (its rows read back, not retrained).
    lines = []
    (again,) = launch.run_grid([spec], results, log=lines.append)
    assert again.status == "done" and any("finished before, skipped" in ln for ln in lines)
    assert len(again.rows) == len(o.rows)


def test_list_gives_each_preset_its_estimate_and_its_caveat(capsys):
    from experiments import run

    assert run.main(["--list"]) == []
    lines = {ln.split()[0]: ln for ln in capsys.readouterr().out.splitlines()}
    assert set(lines) == set(PRESETS)
    assert re.search(r"about \d+ min with today's algorithms\), 5,000,000 \(--full\)", lines["nav6"])
    assert "at the default update work, its batch_size, updates_per_iteration not counted" in lines["tune-nav2-ratio"]


@pytest.mark.parametrize(
    "args, message",
    [
        (["--steps", "0"], "--steps must be >= 1, got 0"),
        (["--seeds", "0", "0"], r"--seeds must be distinct and >= 0, got \[0, 0\]"),
        (["--seeds", "-1"], r"--seeds must be distinct and >= 0, got \[-1\]"),
        (["--launcher", "ray", "--ray-cpus", "0"], "--ray-cpus must be >= 1, got 0"),
        (["--cpus-per-run", "-1"], "--cpus-per-run must be >= 0, got -1.0"),
    ],
)
def test_run_names_a_bad_argument_before_anything_runs(args, message, capsys, monkeypatch):
    from experiments import run

    monkeypatch.setattr(launch, "run_grid", lambda *a, **k: pytest.fail("a run started"))
    with pytest.raises(SystemExit) as e:
        run.main(["smoke", *args])
    assert e.value.code == 2 and re.search(message, capsys.readouterr().err)


def test_report_only_tables_the_finished_runs_and_runs_none(tmp_path, monkeypatch):
    from experiments import run

    def no_training(*a, **k):
        raise AssertionError("--report-only ran a run")

    monkeypatch.setattr(launch, "run_grid", no_training)
    results, runs = str(tmp_path / "results"), str(tmp_path / "runs")
    argv = ["smoke", "--report-only", "--no-references", "--results-dir", results, "--runs-dir", runs]
    out = run.main(argv)
    assert [o.status for o in out] == [run.NOT_RUN, run.NOT_RUN]
    # one run finished (made-up rows): the table has its score, the other stays "not run yet"
    spec = next(s for s in launch.make_specs("smoke", PRESETS["smoke"], 2000, (0, 1), runs) if s.variant.algo == "iql")
    rows = [
        {**launch._keys(spec), "seed": s, "step": 2000, "return": -1.0 - s, "measure": -1.0 - s, "num_agents": 2}
        for s in (0, 1)
    ]
    launch.save_outcome(os.path.join(results, "smoke"), launch.Outcome(spec, launch.DONE, rows, []))
    out = run.main(argv)
    assert [o.status for o in out] == [run.NOT_RUN, launch.DONE]
    md = open(os.path.join(results, "smoke", "table.md")).read()
    assert "| navigation-2-v1 | iql | -1.50 [" in md and "| navigation-2-v1 | hmaac | not run yet |" in md


# -- the grid through Ray ------------------------------------------------------


def test_tiny_preset_through_local_ray(tmp_path):
    # Needs the experiments extra (ray, rliable, matplotlib): CI installs it; no skip.
    from experiments import run

    results = tmp_path / "results"
    argv = ["smoke", "--steps", "2000", "--seeds", "0", "1", "--launcher", "ray", "--ray-cpus", "2"]
    argv += ["--runs-dir", str(tmp_path / "runs"), "--results-dir", str(results)]
    outcomes = run.main(argv)
    status = {o.spec.variant.label: o.status for o in outcomes}
    want = {v.algo: "done" if v.algo in algorithms.ALGORITHMS else "missing" for v in PRESETS["smoke"].variants}
    assert status == want, [(o.status, o.error) for o in outcomes]
    assert {"hmaac", "iql"} <= {a for a, s in want.items() if s == "done"}
    d = results / "smoke"
    rows = launch.read_csv(str(d / "curves.csv"))
    assert {r["algo"] for r in rows} == {a for a, s in want.items() if s == "done"}
    assert {r["seed"] for r in rows} == {0, 1}
    assert {r["task"] for r in rows} == {"navigation-2-v1"}
    for algo in ("hmaac", "iql"):
        steps = sorted({r["step"] for r in rows if r["algo"] == algo})
        assert len(steps) >= 3 and steps[-1] >= 2000
    assert all(np.isfinite(r["return"]) and r["measure"] == r["return"] for r in rows)
    png = (d / "smoke.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
    table = (d / "table.md").read_text()
    for text in ("greedy-evaluation return", "2,000 env steps per seed", "Seeds: 0 1", "navigation-2-v1", "IQM"):
        assert text in table
    for a, s in want.items():
        if s == "missing":
            assert f"| navigation-2-v1 | {a} | missing |" in table
    assert "P(hmaac > baseline)" in table and "| iql |" in table
    refs = launch.read_csv(str(d / "references.csv"))
    assert refs[0]["task"] == "navigation-2-v1" and np.isfinite(refs[0]["random"])


@pytest.mark.parametrize("algo", ["rps", "maac", "hmaac"])
def test_update_time_is_a_positive_number(algo):
    import jax

    module = algorithms.get(algo)
    env = registry.make("foraging-3")
    learner = module.make_learner(module.Config(num_envs=2, batch_size=8, buffer_size=64), env)
    runner = jax.jit(learner.init)(jax.random.key(0))
    t = update_time.seconds_per_1000_steps(algo, learner, runner, repeats=2, trials=1)
    assert np.isfinite(t) and t > 0


def test_task_overrides_reach_the_env_and_survive_config_json(tmp_path):
    cfg = train.TrainConfig(
        task="foraging-3",
        algo="iql",
        total_steps=10,
        runs_dir=str(tmp_path),
        run_name="x",
        # a nested config as a JSON object of the fields to change, a tuple as a JSON list
        task_overrides=("episode_length=100", 'scales={"collision": 0.5}', 'team=["hauler", "scout", "scout"]'),
        progress=False,
    )
    s = train.setup(cfg)
    want = (100, foraging.Scales(food=1.0, collision=0.5), ("hauler", "scout", "scout"))
    assert (s.env.config.episode_length, s.env.config.scales, s.env.config.team) == want
    assert train.load_config(s.run_dir)[0].task_overrides == cfg.task_overrides
    # What --resume builds (its setup also wants a checkpoint, which this run never wrote):
    resumed_cfg, resumed_algo = train._resumed_configs(train.TrainConfig(resume=s.run_dir), None)
    env = train.build(resumed_cfg, resumed_algo)[3]
    assert resumed_cfg.task_overrides == cfg.task_overrides
    assert (env.config.episode_length, env.config.scales, env.config.team) == want
    with pytest.raises(ValueError, match="bad override 'episode_len'"):
        train.setup(dataclasses.replace(cfg, run_name="y", task_overrides=("episode_len=100",)))
    with pytest.raises(ValueError, match=r"bad override 'scales' .*\['colision'\] not among the Scales fields"):
        train.setup(dataclasses.replace(cfg, run_name="y", task_overrides=('scales={"colision": 0.5}',)))
    with pytest.raises(ValueError, match="bad override 'scales' .* expected a Scales or a dict of its fields, got 2"):
        train.setup(dataclasses.replace(cfg, run_name="y", task_overrides=("scales=2",)))
    assert not os.path.exists(tmp_path / "y")
    with pytest.raises(ValueError, match="task_overrides: expected field=value"):
        train.validate(dataclasses.replace(cfg, task_overrides=("episode_length",)))


def _fake_outcomes(preset_name: str, seeds=(0, 1, 2)) -> list[launch.Outcome]:
    """Outcomes of every run of a preset, with made-up rows (no training)."""
    p = PRESETS[preset_name]
    out = []
    for spec in launch.make_specs(preset_name, p, 1000, seeds, "runs"):
        if launch.precheck(spec) is not None:
            out.append(launch.Outcome(spec, launch.precheck(spec), [], []))
            continue
        n = int(spec.task.split("-")[1])
        rows = [
            {**launch._keys(spec), "seed": s, "step": st, "return": st / 100 + s, "measure": st / 100 + s + n}
            for s in seeds
            for st in (500, 1000)
        ]
        for r in rows:
            r["num_agents"] = n
        ups = [{**launch._keys(spec), "seed": s, launch.UPDATE_COLUMN: 0.1 * n + 0.01 * s} for s in seeds]
        out.append(launch.Outcome(spec, launch.DONE, rows, ups if spec.measure == "update_time" else []))
    return out


def test_a_tuning_figure_has_a_panel_per_learner():
    from experiments import report

    for name in ("tune-nav2", "forage-scale"):
        p = PRESETS[name]
        rows = [r for o in _fake_outcomes(name) for r in o.rows]
        tasks = list(dict.fromkeys(r["task"] for r in rows))
        labels = [v.label for v in p.variants]
        panels = report.curve_panels(p, rows, tasks, labels, {})
        if p.tuning:  # one learner's four rates per panel
            algos = list(dict.fromkeys(v.algo for v in p.variants))
            assert [title for title, _, _ in panels] == [f"{tasks[0]}: {a}" for a in algos]
            assert [list(c) for _, c, _ in panels] == [[v.label for v in p.variants if v.algo == a] for a in algos]
        else:  # a figure's: every variant in its task's panel
            assert [title for title, _, _ in panels] == tasks
            assert all(list(c) == labels for _, c, _ in panels)


@pytest.mark.parametrize("name", ["forage-time", "forage-scale"])
def test_report_of_scaling_presets(tmp_path, name):
    from experiments import report

    p = PRESETS[name]
    outcomes = _fake_outcomes(name)
    md = report.write(name, p, outcomes, str(tmp_path), 1000, (0, 1, 2), False, with_references=False)
    assert (tmp_path / f"{name}.png").stat().st_size > 10_000
    assert "Seeds: 0 1 2" in md and "1,000 env steps per seed" in md
    assert "`Config` defaults (algorithms/<name>.py;" in md and "with no overrides" in md
    if name == "forage-time":
        assert "seconds of policy updates per 1000 env steps" in md
        assert launch.read_csv(str(tmp_path / "update_time.csv"))[0][launch.UPDATE_COLUMN] == pytest.approx(0.6)
        assert "| foraging-6-v1 | rps | 0.61 [" in md
    else:
        assert "food items collected per 100 env steps" in md
        assert (tmp_path / f"{name}-final.png").stat().st_size > 10_000
        assert "| foraging-7-v1 | rps | 18.00 [" in md  # 1000/100 + mean seed (1) + 7 agents
    for o in outcomes:
        if o.status != launch.DONE:
            assert f"| {o.spec.task} | {o.spec.variant.label} | {o.status} |" in md
