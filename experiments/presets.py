"""One preset per figure of the paper's section 4.

Each preset lists the (task, algorithm) runs behind a figure, at a reduced
budget for the project's 2-core CPU machine (`cpu_steps`) and at the paper's
budget for an accelerator (`full_steps`: 5M env steps, 5 seeds). Run them
with `python experiments/run.py PRESET [--full]`; algorithms not implemented
yet are listed as missing in the table rather than skipped silently.
"""

from __future__ import annotations

import dataclasses

NAV_ALGOS = ("iql", "coma", "qmix", "mappo", "hmaac")
COV_ALGOS = ("hitmac", "qmix", "coma", "mappo", "iql", "hmaac")
FORAGE_ALGOS = ("rps", "maac")
# Foraging rewards are small and sparse; the value learners need them scaled
# up to learn within a CPU budget (algorithms/qmix.py, Config.reward_scale).
FORAGE_OVERRIDES = (("rps", (("reward_scale", 10.0),)), ("qmix", (("reward_scale", 10.0),)))


@dataclasses.dataclass(frozen=True)
class Preset:
    figure: str
    """The paper figure it reproduces."""
    tasks: tuple[str, ...]
    algos: tuple[str, ...]
    cpu_steps: int
    """Env steps per seed on the CPU machine (a reduced budget: say so with the numbers)."""
    full_steps: int = 5_000_000
    """The paper's budget (seed section 4.1.2)."""
    cpu_seeds: tuple[int, ...] = (0, 1, 2)
    full_seeds: tuple[int, ...] = (0, 1, 2, 3, 4)
    algo_overrides: tuple[tuple[str, tuple[tuple[str, object], ...]], ...] = ()
    """Per-algorithm Config overrides, as ((algo, ((field, value), ...)), ...)."""
    measure: str = "return"
    """What the table reports: the greedy return summed over agents, or
    `update_time` (wall seconds per 1000 env steps of training, Fig. 12)."""


PRESETS = {
    "nav6": Preset("Fig. 7", ("navigation-6",), NAV_ALGOS, cpu_steps=200_000),
    "cov4x5": Preset("Fig. 8", ("coverage-4x5",), COV_ALGOS, cpu_steps=200_000),
    "cov-scale": Preset("Fig. 10", tuple(f"coverage-{n}x5" for n in range(2, 6)), COV_ALGOS, cpu_steps=100_000),
    "forage-scale": Preset(
        "Fig. 11",
        tuple(f"foraging-{n}" for n in range(7, 16)),
        FORAGE_ALGOS,
        cpu_steps=100_000,
        algo_overrides=FORAGE_OVERRIDES,
    ),
    "forage-time": Preset(
        "Fig. 12",
        tuple(f"foraging-{n}" for n in (6, 9, 12, 15)),
        FORAGE_ALGOS,
        cpu_steps=20_000,
        cpu_seeds=(0,),
        measure="update_time",
        algo_overrides=FORAGE_OVERRIDES,
    ),
    "forage-curves": Preset(
        "Fig. 13",
        tuple(f"foraging-{n}" for n in (6, 8, 10, 12)),
        FORAGE_ALGOS,
        cpu_steps=200_000,
        algo_overrides=FORAGE_OVERRIDES,
    ),
}
