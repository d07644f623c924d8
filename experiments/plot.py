"""Figures of a preset, drawn headless (matplotlib's Agg backend).

- `curves_figure`: one panel per task (a tuning grid's: per task and
  learner, `report.curve_panels`), x env steps per seed, one line per
  variant: the mean over seeds with its 95% stratified-bootstrap band
  (`stats.curve_band`), and the task's reference policies as dashed
  horizontal lines (`reference_lines`), as in the paper's Figs. 7, 8, 11, 13.
- `scale_figure`: x the number of agents, one line per variant: the final
  measure's mean over seeds with its band (Figs. 10, 11 and 12).
"""

from __future__ import annotations

from collections.abc import Sequence

import matplotlib

matplotlib.use("Agg")  # before pyplot: no display on the machines that draw these

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.ticker import FuncFormatter  # noqa: E402

from experiments import stats  # noqa: E402


def colours(labels: Sequence[str]) -> dict[str, tuple]:
    """A fixed colour per label, in preset order (the same across a preset's figures)."""
    cmap = plt.get_cmap("tab10")
    return {label: cmap(i % 10) for i, label in enumerate(labels)}


def reference_lines(ax, random: float | None, scripted: float | None) -> None:
    """Dashed horizontal lines at the uniform random policy's and the
    scripted controller's value (either may be None: not drawn)."""
    if random is not None and np.isfinite(random):
        ax.axhline(random, color="0.45", linestyle="--", linewidth=1.0, label="uniform random")
    if scripted is not None and np.isfinite(scripted):
        ax.axhline(scripted, color="black", linestyle="--", linewidth=1.0, label="scripted")


@FuncFormatter
def _thousands(x, _pos):
    """Env-step ticks as 50k, 1.5M: matplotlib's plain integers overlap in a 3-panel row."""
    return f"{x / 1e6:g}M" if abs(x) >= 1e6 else f"{x / 1e3:g}k" if x else "0"


def _band(ax, x, values, colour, label):
    mean, lo, hi = stats.curve_band(values)
    ax.plot(x, mean, color=colour, label=label, linewidth=1.5)
    ax.fill_between(x, lo, hi, color=colour, alpha=0.2, linewidth=0)


def curves_figure(
    path: str,
    title: str,
    panels: Sequence[tuple[str, dict[str, tuple[np.ndarray, np.ndarray]], tuple[float | None, float | None]]],
    ylabel: str,
    labels: Sequence[str],
) -> None:
    """`panels`: (task id, {label: (steps [T], values [seeds, T])}, (random, scripted))."""
    n = max(len(panels), 1)
    cols = min(n, 3)
    rows = -(-n // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.2 * rows), squeeze=False)
    colour = colours(labels)
    for ax, (task, curves, (rnd, scr)) in zip(axes.flat, panels):
        for label, (x, values) in curves.items():
            _band(ax, x, values, colour[label], label)
        reference_lines(ax, rnd, scr)
        ax.set_title(task, fontsize=10)
        ax.set_xlabel("env steps per seed")
        ax.xaxis.set_major_formatter(_thousands)
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:  # a panel no run has finished yet has no lines
            ax.legend(fontsize=7)
    for ax in list(axes.flat)[len(panels) :]:
        ax.axis("off")
    fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def scale_figure(
    path: str,
    title: str,
    lines: dict[str, tuple[np.ndarray, np.ndarray]],
    ylabel: str,
    labels: Sequence[str],
    references: dict[str, tuple[np.ndarray, np.ndarray]] | None = None,
) -> None:
    """`lines`: {label: (agents [K], values [seeds, K])}; `references`:
    {"uniform random" | "scripted": (agents [K], value [K])}, dashed."""
    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    colour = colours(labels)
    for label, (x, values) in lines.items():
        _band(ax, x, values, colour[label], label)
        ax.scatter(x, values.mean(axis=0), color=colour[label], s=12)
    for name, (x, v) in (references or {}).items():
        ax.plot(x, v, linestyle="--", linewidth=1.0, color="black" if name == "scripted" else "0.45", label=name)
    ax.set_xlabel("agents")
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
