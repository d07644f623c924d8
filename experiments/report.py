"""A preset's results from its runs' Outcomes, under `results/<preset>/`:

- `curves.csv`: every evaluation of every finished run (preset, versioned
  task id, variant label, its algorithm, seed, env step, greedy return, the
  preset's measure, episode length, agents, the task metrics);
- `update_time.csv` (Fig. 12 only): per run and seed, seconds of policy
  updates per 1000 env steps, and the machine's 1-minute load when they
  were timed (`load_1min`);
- `<preset>.png`: the figure (`experiments/plot.py`);
- `table.md`: final performance per task and variant (mean and IQM with
  95% stratified-bootstrap intervals over seeds, rliable, and the mean
  normalised between the reference policies: 0 uniform random, 1 the
  task's scripted controller), the probability of improvement of the
  proposed method over each other variant, the reference policies, and the
  status of every run not done; for a tuning grid, each learner's best
  variant by normalised mean instead of the probabilities of improvement.
  It states what it reports, the budget, the seeds and the task versions.
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence

import numpy as np

from algorithms import common
from experiments import launch, plot, references, stats
from experiments.launch import DONE, UPDATE_COLUMN, Outcome

WHAT = {
    "return": "greedy-evaluation return, summed over agents and over the episode",
    "food_per_100": "food items collected per 100 env steps of a greedy episode (the paper's Fig. 11 measure: "
    "eval metric food_collected/sum x 100 / episode length)",
    "update_time": "seconds of policy updates per 1000 env steps of training, timed apart from env stepping and "
    "evaluation (experiments/update_time.py), per seed",
}
YLABEL = {"return": "greedy return", "food_per_100": "food per 100 steps", "update_time": "update s / 1000 env steps"}


def write(
    preset_name: str,
    preset,
    outcomes: Sequence[Outcome],
    results_dir: str,
    steps: int,
    seeds: Sequence[int],
    full: bool,
    with_references: bool = True,
    log=print,
) -> str:
    """Writes the files above; returns the table's markdown."""
    os.makedirs(results_dir, exist_ok=True)
    tasks = list(dict.fromkeys(o.spec.task for o in outcomes))
    labels = [v.label for v in preset.variants]
    done = [o for o in outcomes if o.status == DONE]
    rows = [r for o in done for r in o.rows]
    launch.write_csv(os.path.join(results_dir, "curves.csv"), rows)
    measure = preset.measure
    if measure == "update_time":
        update_rows = [r for o in done for r in o.update_rows]
        launch.write_csv(os.path.join(results_dir, "update_time.csv"), update_rows)
        score_rows, column = [{**r, "step": 0} for r in update_rows], UPDATE_COLUMN
    else:
        score_rows, column = rows, "measure"

    refs = {}
    if with_references and measure != "update_time":
        for t in tasks:
            refs[t] = references.cached(
                results_dir, t, preset.task_overrides, measure, seeds, preset.eval_episodes, log=log
            )

    scores = {lab: stats.score_matrix(score_rows, lab, tasks, column, seeds) for lab in labels}
    agents = {t: next((r["num_agents"] for r in rows if r["task"] == t), None) for t in tasks}
    _figure(preset_name, preset, rows, score_rows, column, tasks, labels, refs, agents, results_dir, scores)
    md = _table(preset_name, preset, outcomes, tasks, labels, scores, refs, steps, seeds, full, score_rows, column)
    with open(os.path.join(results_dir, "table.md"), "w") as f:
        f.write(md)
    return md


def curve_panels(preset, rows, tasks, labels, refs) -> list:
    """The panels of `plot.curves_figure`: one per task, holding every variant;
    a tuning grid's, one per task and learner (a task's 20-odd curves in one
    panel hide each other)."""
    by_learner: dict[str, list[str]] = {}
    for v in preset.variants:
        by_learner.setdefault(v.algo, []).append(v.label)
    groups = list(by_learner.items()) if preset.tuning else [(None, labels)]
    panels = []
    for t, (group, group_labels) in ((t, g) for t in tasks for g in groups):
        curves = {}
        for lab in group_labels:
            mine = [r for r in rows if r["task"] == t and r["algo"] == lab]
            if not mine:
                continue
            steps = sorted({r["step"] for r in mine})
            seeds = sorted({r["seed"] for r in mine})
            table = {(r["seed"], r["step"]): r["measure"] for r in mine}
            curves[lab] = (np.array(steps), np.array([[table[(s, x)] for x in steps] for s in seeds]))
        panels.append((t if group is None else f"{t}: {group}", curves, refs.get(t, (None, None))))
    return panels


def _figure(preset_name, preset, rows, score_rows, column, tasks, labels, refs, agents, results_dir, scores):
    path = os.path.join(results_dir, f"{preset_name}.png")
    ylabel = YLABEL[preset.measure]
    title = f"{preset_name} ({preset.figure})"
    if preset.measure == "update_time":
        lines = {}
        for lab in labels:
            if scores[lab] is not None:
                lines[lab] = (np.array([agents[t] for t in tasks]), scores[lab])
        plot.scale_figure(path, title, lines, ylabel, labels)
        return
    panels = curve_panels(preset, rows, tasks, labels, refs)
    plot.curves_figure(path, title, panels, ylabel, labels)
    if len(tasks) > 1 and all(agents[t] is not None for t in tasks):  # the scaling view too
        lines = {lab: (np.array([agents[t] for t in tasks]), s) for lab, s in scores.items() if s is not None}
        ref_lines = {}
        if refs:
            x = np.array([agents[t] for t in tasks])
            ref_lines["uniform random"] = (x, np.array([refs[t][0] for t in tasks], float))
            if all(refs[t][1] is not None for t in tasks):
                ref_lines["scripted"] = (x, np.array([refs[t][1] for t in tasks], float))
        plot.scale_figure(
            os.path.join(results_dir, f"{preset_name}-final.png"),
            f"{title}: final",
            lines,
            ylabel,
            labels,
            ref_lines,
        )


def _settings(preset) -> str:
    """The line that says which hyper-parameters the runs used: each learner's
    Config defaults, and every variant's overrides of them by name."""
    changed = [v for v in preset.variants if v.overrides]
    head = (
        "Settings: every variant at its learner's `Config` defaults (algorithms/<name>.py; "
        "the seed paper's lr 1e-4 and gamma 0.95 where they apply; experiments/TUNING.md)"
    )
    if not changed:
        return head + ", with no overrides: not at the learning tests' tuned rates."
    return (
        head
        + "; overrides: "
        + "; ".join(f"{v.label}: " + ", ".join(f"{k}={val}" for k, val in v.overrides) for v in changed)
        + "."
    )


def _table(preset_name, preset, outcomes, tasks, labels, scores, refs, steps, seeds, full, score_rows, column) -> str:
    if preset.tuning:  # the same budget on the CPU and with --full: its learning test's
        test = "the budget of the learning test on this task"
        budget = test if steps == preset.cpu_steps else f"{test}: {preset.cpu_steps:,}"
    else:
        budget = "the paper's budget" if full else f"reduced CPU budget; the paper's: {preset.full_steps:,}"
    out = [
        f"## {preset_name} ({preset.figure})",
        "",
        f"Reports: {WHAT[preset.measure]}, "
        + (
            "measured on each run's final learner state (its filled replay buffer), after training."
            if preset.measure == "update_time"
            else f"at each run's final evaluation ({preset.eval_episodes} greedy episodes per seed, averaged per seed)."
        ),
        f"Budget: {steps:,} env steps per seed ({budget}). Seeds: {' '.join(map(str, seeds))} "
        f"({len(seeds)} per run, vmapped in one train.py run).",
        f"Task versions: {', '.join(tasks)}"
        + (f"; task overrides: {' '.join(preset.task_overrides)}" if preset.task_overrides else "")
        + "."
        + (
            f" The CPU version runs {len(preset.tasks_for(False))} of the figure's {len(preset.tasks)} tasks "
            f"({', '.join(preset.tasks)}; `--full` runs all)."
            if not full and preset.tasks_for(False) != preset.tasks
            else ""
        ),
        _settings(preset),
        f"Intervals: 95% stratified bootstrap over seeds (rliable, {stats.REPS:,} resamples). "
        f"Written {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}.",
        "",
        "| task | variant | mean [95% CI] | IQM [95% CI] | normalised mean [95% CI] |",
        "| --- | --- | --- | --- | --- |",
    ]
    status = {(o.spec.task, o.spec.variant.label): o.status for o in outcomes}
    normalised = {}  # (task, label) -> normalised mean (point, low, high)
    for t in tasks:
        for lab in labels:
            s = stats.score_matrix(score_rows, lab, [t], column, seeds)
            if status.get((t, lab)) != DONE or s is None:
                out.append(f"| {t} | {lab} | {status.get((t, lab), 'not in grid')} | | |")
                continue
            m = stats.mean_and_iqm(s)
            norm = normalise(m["mean"], *refs.get(t, (None, None)))
            if norm is not None:
                normalised[(t, lab)] = norm
            cell = "n/a" if norm is None else stats.fmt(norm)
            out.append(f"| {t} | {lab} | {stats.fmt(m['mean'])} | {stats.fmt(m['iqm'])} | {cell} |")
    if normalised:
        out += [
            "",
            "Normalised: 0 for the uniform random policy, 1 for the task's scripted controller "
            "(the reference policies below), an affine map of the mean and its interval.",
        ]
    if preset.tuning:
        out += _tuning_choice(preset, tasks, normalised)
    if refs:
        out += ["", "Reference policies (dashed lines in the figure), same measure, on fixed episodes:", ""]
        out += ["| task | uniform random | scripted |", "| --- | --- | --- |"]
        for t in tasks:
            rnd, scr = refs[t]
            out.append(f"| {t} | {rnd:.2f} | {'n/a' if scr is None else f'{scr:.2f}'} |")
    proposed = preset.proposed
    others = [lab for lab in labels if lab != proposed]
    if proposed is not None and scores.get(proposed) is not None and others:
        out += [
            "",
            f"Probability of improvement of {proposed} over each variant (rliable: P(a run of {proposed} "
            f"scores above a run of the other), averaged over the {len(tasks)} task(s)"
            + (", lower is better for update time" if preset.measure == "update_time" else "")
            + "):",
            "",
            f"| baseline | P({proposed} > baseline) [95% CI] |",
            "| --- | --- |",
        ]
        for lab in others:
            if scores[lab] is None:
                out.append(f"| {lab} | no results |")
            else:
                out.append(f"| {lab} | {stats.fmt(stats.probability_of_improvement(scores[proposed], scores[lab]))} |")
    return "\n".join(out) + "\n"


def normalise(value: tuple[float, float, float], random: float | None, scripted: float | None):
    """`(point, low, high)` mapped by `common.normalise` (`random` 0, `scripted`
    1), or None without a scripted reference (or one no better than random)."""
    if random is None or scripted is None:
        return None
    out = np.asarray(common.normalise(np.asarray(value), random, scripted))
    return None if np.isnan(out).any() else tuple(float(v) for v in out)


def _tuning_choice(preset, tasks, normalised) -> list[str]:
    """Each learner's best variant per task by normalised mean, and what of
    its grid is not done (a choice from part of a grid says so)."""
    out = [
        "",
        "Each learner's best variant by normalised mean (the tuning choice, to be confirmed on a second seed set):",
        "",
        "| task | learner | best variant | normalised mean [95% CI] | grid done |",
        "| --- | --- | --- | --- | --- |",
    ]
    for t in tasks:
        for algo in dict.fromkeys(v.algo for v in preset.variants):
            mine = [v.label for v in preset.variants if v.algo == algo]
            done = [lab for lab in mine if (t, lab) in normalised]
            if not done:
                out.append(f"| {t} | {algo} | none | | 0 of {len(mine)} |")
                continue
            best = max(done, key=lambda lab: normalised[(t, lab)][0])
            out.append(f"| {t} | {algo} | {best} | {stats.fmt(normalised[(t, best)])} | {len(done)} of {len(mine)} |")
    return out
