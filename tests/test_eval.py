"""eval.py with a reference policy (--algo random|scripted, no checkpoint) and
the normalised score it prints for a trained run."""

from __future__ import annotations

import imageio.v2 as imageio
import numpy as np
import pytest

import eval as eval_script
import train
from algorithms import common
from test_train import TINY_ALGO, tiny_cfg


def reference_cfg(**kw) -> eval_script.EvalConfig:
    base = dict(task="navigation-2", algo="scripted", episodes=4, backend="native")
    base.update(kw)
    return eval_script.EvalConfig(**base)


def test_scripted_without_checkpoint_prints_the_table_and_a_video(tmp_path, capsys):
    video = tmp_path / "scripted.mp4"
    out = eval_script.main(reference_cfg(video=str(video), width=64, height=48))
    text = capsys.readouterr().out
    assert "scripted on navigation-2-v1, no checkpoint (reference policy), 4 greedy episodes" in text
    assert out["return"].shape == (1, 4)
    mean, lo, hi = common.bootstrap_ci(out["return"][0], seed=0)
    assert f"return (summed over agents) {mean:.2f}, 95% bootstrap CI over episodes [{lo:.2f}, {hi:.2f}]" in text
    assert "landmarks_occupied/final" in text and out["landmarks_occupied/final"].mean() >= 1.5
    reader = imageio.get_reader(video)
    assert reader.count_frames() == 101 and reader.get_data(50).std() > 0  # reset state and 100 steps


def test_random_without_checkpoint(capsys):
    rnd = eval_script.main(reference_cfg(algo="random"))
    assert "random on navigation-2-v1, no checkpoint" in capsys.readouterr().out
    assert rnd["return"].shape == (1, 4) and rnd["landmarks_occupied/final"].mean() < 1


@pytest.mark.parametrize(
    "kw, message",
    [
        (dict(task=None), "needs --task"),
        (dict(checkpoint="runs/x"), "either --checkpoint"),
        (dict(algo=None, task=None), "either --checkpoint"),
        (dict(step=100), "no checkpoints"),
        (dict(seed=-1), "seed must be >= 0, got -1"),  # had surfaced after the episodes
        (dict(task="navigaton-2"), "unknown task name"),
        (dict(task_overrides=("no_such_field=1",)), "bad override"),
        # the video's settings, before any episode runs
        (dict(video="/no/such/dir/ep.mp4"), "video: the directory of '/no/such/dir/ep.mp4' does not exist"),
        (dict(video="ep.mp4", width=0), "width: expected a positive int, got 0"),
        (dict(video="ep.gif", camera="side"), r"camera: expected one of .* got 'side'"),
    ],
)
def test_reference_errors(kw, message):
    with pytest.raises(ValueError, match=message):
        eval_script.prepare(reference_cfg(**kw))


def test_cli_rejects_a_reference_without_task(capsys):
    with pytest.raises(SystemExit) as e:
        eval_script.cli(["--algo", "random"])
    assert e.value.code == 2 and "needs --task" in capsys.readouterr().err


def test_trained_run_prints_its_normalised_score(tmp_path, capsys):
    run = train.main(tiny_cfg(tmp_path, "scored"), TINY_ALGO)
    capsys.readouterr()
    out = eval_script.main(eval_script.EvalConfig(checkpoint=run.run_dir, episodes=4))
    text = capsys.readouterr().out
    # the references on the run's own evaluation episodes (seed 0 of eval.py: one key per trained seed)
    rnd = eval_script.main(reference_cfg(algo="random", seed=0))["return"].mean()
    scr = eval_script.main(reference_cfg(seed=0))["return"].mean()
    expected = (out["return"][0].mean() - rnd) / (scr - rnd)
    np.testing.assert_allclose(out["normalised_score"], [expected], rtol=1e-4, atol=1e-4)
    assert f"normalised score: {out['normalised_score'][0]:.3f} (random {rnd:.2f}, scripted {scr:.2f}" in text
    missing = run.learner.steps_per_iteration * 10**6  # a whole number of iterations, never saved
    with pytest.raises(FileNotFoundError, match=f"step: no checkpoint at {missing} env steps .* kept: \\["):
        eval_script.load(run.run_dir, step=missing)
