"""Statistics over seeds with rliable (Agarwal et al. 2021): mean and
interquartile mean with 95% stratified-bootstrap intervals, and the
probability of improvement. Scores are `[seeds, tasks]` arrays, one per
variant; a stratified bootstrap resamples seeds within each task.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

REPS = 2_000
"""Bootstrap resamples of every interval (rliable's default is 50,000; its
resampling loop is Python, and 2,000 keeps a grid's tables and bands to
seconds on the 2-core machine)."""


def _rly():
    import warnings

    # rliable passes arch a RandomState through a deprecated argument; the
    # intervals are right, the warning is noise in every table.
    warnings.filterwarnings("ignore", message="random_state is deprecated", category=FutureWarning)
    from rliable import library, metrics

    return library, metrics


def _interval_estimates(scores: dict, fn, reps: int, seed: int):
    """rliable's `get_interval_estimates`, the same intervals for the same
    scores and seed on every call: rliable's stratified bootstraps draw their
    resamples from NumPy's global generator (`np.random.choice` in
    `update_indices`), not from the `random_state` they are given, so the
    global generator is seeded for the call and put back after it."""
    library, _ = _rly()
    saved = np.random.get_state()
    np.random.seed(seed)
    try:
        return library.get_interval_estimates(scores, fn, reps=reps, random_state=np.random.RandomState(seed))
    finally:
        np.random.set_state(saved)


# rliable's `aggregate_iqm` and `probability_of_improvement`, which its
# bootstrap calls once per resample, go through scipy's `trim_mean` and
# `mannwhitneyu` (one per task), whose per-call argument handling (signature
# inspection, NaN policy) is most of their cost: about 0.1 and 0.5 ms a call
# on the 2-core machine (2026-12-24). The two below compute the same numbers
# the same way, bit for bit (tests/test_experiments.py compares them with
# rliable's, ties and unequal run counts included), and rliable's bootstrap
# draws the resamples as before. The report of the forage-scale grid on the
# tests' made-up rows took 21.0 s before and 4.6 s after, forage-time's 9.5
# and 1.3 s, each table unchanged to the byte.


def iqm(scores: np.ndarray) -> np.floating:
    """rliable's `aggregate_iqm`: the 25% trimmed mean over every run and
    task, with scipy `trim_mean`'s partition and mean."""
    a = np.ravel(scores)
    low = int(0.25 * a.size)
    high = a.size - low
    return np.mean(np.partition(a, (low, high - 1))[low:high])


def improvement(x: np.ndarray, y: np.ndarray) -> np.floating:
    """rliable's `probability_of_improvement`: per task, the Mann-Whitney U
    of X over Y (pairs with X above, plus half the ties) over the number of
    pairs, 0.5 where the two columns are equal; the mean over tasks."""
    gt = (x[:, None, :] > y[None, :, :]).sum(axis=(0, 1))
    eq = (x[:, None, :] == y[None, :, :]).sum(axis=(0, 1))
    p = (gt + 0.5 * eq) / (x.shape[0] * y.shape[0])
    same = [np.array_equal(x[:, t], y[:, t]) for t in range(x.shape[1])]
    return np.mean(np.where(same, 0.5, p))


def mean_and_iqm(scores: np.ndarray, reps: int = REPS, seed: int = 0) -> dict[str, tuple[float, float, float]]:
    """`{"mean": (point, low, high), "iqm": (...)}` of `scores [seeds, tasks]`,
    95% stratified-bootstrap intervals."""
    _, metrics = _rly()
    scores = _check(scores)
    point, interval = _interval_estimates(
        {"x": scores}, lambda x: np.array([metrics.aggregate_mean(x), iqm(x)]), reps, seed
    )
    p, ci = point["x"], interval["x"]
    return {name: (float(p[i]), float(ci[0, i]), float(ci[1, i])) for i, name in enumerate(("mean", "iqm"))}


def probability_of_improvement(
    x: np.ndarray, y: np.ndarray, reps: int = REPS, seed: int = 0
) -> tuple[float, float, float]:
    """`(P(X > Y), low, high)`: rliable's probability that a run of X scores
    above a run of Y, averaged over tasks, `x`, `y` `[seeds, tasks]`, with a
    95% stratified-bootstrap interval."""
    x, y = _check(x), _check(y)
    point, interval = _interval_estimates({"p": (x, y)}, improvement, reps, seed)
    p, ci = np.ravel(point["p"]), np.ravel(interval["p"])
    return float(p[0]), float(ci[0]), float(ci[1])


def curve_band(values: np.ndarray, reps: int = REPS, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`(mean, low, high)`, each `[T]`: the mean over seeds of `values
    [seeds, T]` (one task's curve) at each evaluation, with 95%
    stratified-bootstrap intervals."""
    v = np.asarray(values, np.float64)
    if v.ndim != 2 or v.shape[0] < 1:
        raise ValueError(f"values: expected [seeds, T], got shape {v.shape}")
    point, interval = _interval_estimates({"c": v[:, None, :]}, lambda s: s.mean(axis=(0, 1)), reps, seed)
    return point["c"], interval["c"][0], interval["c"][1]


def _check(scores: Any) -> np.ndarray:
    s = np.asarray(scores, np.float64)
    if s.ndim != 2 or s.size == 0:
        raise ValueError(f"scores: expected a non-empty [seeds, tasks] array, got shape {s.shape}")
    if not np.all(np.isfinite(s)):
        raise ValueError("scores: not all finite (a missing measurement must not become a number)")
    return s


def fmt(t: tuple[float, float, float], digits: int = 2) -> str:
    p, lo, hi = t
    return f"{p:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"


def score_matrix(rows: Sequence[dict], label: str, tasks: Sequence[str], column: str, seeds: Sequence[int]):
    """`[seeds, tasks]` of `column` at each (task, seed)'s last step for the
    variant `label`, or None if any is absent."""
    out = np.full((len(seeds), len(tasks)), np.nan)
    for j, task in enumerate(tasks):
        mine = [r for r in rows if r["algo"] == label and r["task"] == task and column in r]
        if not mine:
            return None
        last = max(r.get("step", 0) for r in mine)
        for i, s in enumerate(seeds):
            vals = [r[column] for r in mine if r["seed"] == s and r.get("step", 0) == last]
            if not vals:
                return None
            out[i, j] = vals[0]
    return out
