"""One preset per figure of the paper's section 4, and the ablations.

A preset is a grid of (task, variant) runs, each one `train.py` run with
the preset's seeds vmapped side by side. A variant is an algorithm with
Config overrides under its own label (`rps-no-l1` is `rps` with
`l1_coef=0`), so ablations use the same machinery as the figures.

Budgets: `cpu_steps` is sized so that the preset's CPU version finishes in
about 90 minutes on the project's 2-core machine (`estimate_minutes`, from
each learner's measured rate in `CPU_RATE`); `full_steps` is the paper's 5M
env steps (seed section 4.1.2), for an accelerator or a cluster (`--full`).
Both use 5 seeds. Where the paper's whole range of agent counts does not fit
90 minutes at any budget worth running (the foraging figures, whose MAAC
trains at under 100 env steps/s here), the CPU version runs a subset of the
tasks spread over the range (`cpu_tasks`); `--full` runs all of them. The
CPU budgets are small (20k-30k env steps per seed on foraging): what the
learners reach at them is mostly unmeasured (experiments/RESULTS.md), and
the paper's claims need `--full`.

What a preset reports (`measure`):
- "return": the greedy-evaluation return summed over agents and over the
  episode (Figs. 7, 8, 10, 13 and the ablations);
- "food_per_100": food items collected per 100 env steps of a greedy
  episode, the eval metric `food_collected/sum` times 100 / episode length
  (Fig. 11);
- "update_time": seconds of policy updates per 1000 env steps of training,
  timed apart from env stepping and evaluation (Fig. 12; see
  `experiments/update_time.py`).

Run them with `python experiments/run.py PRESET [--full]`.
"""

from __future__ import annotations

import dataclasses
import re
from typing import Literal

Measure = Literal["return", "food_per_100", "update_time"]


@dataclasses.dataclass(frozen=True)
class Variant:
    label: str
    """Name in every output (CSV, plot legend, table)."""
    algo: str
    """The algorithm, a key of algorithms.ALGORITHMS (absent ones show as missing)."""
    overrides: tuple[tuple[str, object], ...] = ()
    """Config overrides, ((field, value), ...); a field the Config lacks shows the
    variant as missing, naming the field (a switch not written yet)."""


def variants(*algos: str, overrides: dict[str, tuple[tuple[str, object], ...]] | None = None) -> tuple[Variant, ...]:
    """One Variant per algorithm, labelled by its name."""
    overrides = overrides or {}
    return tuple(Variant(a, a, overrides.get(a, ())) for a in algos)


@dataclasses.dataclass(frozen=True)
class Preset:
    figure: str
    """The paper figure it reproduces (or "ablation")."""
    tasks: tuple[str, ...]
    variants: tuple[Variant, ...]
    cpu_steps: int
    """Env steps per seed on the CPU machine (a reduced budget: the tables say so)."""
    proposed: str | None
    """Label of the paper's method; the table gives its probability of
    improvement over each other variant. None for a tuning grid, which
    compares no method with another."""
    full_steps: int = 5_000_000
    """The paper's budget (seed section 4.1.2)."""
    seeds: tuple[int, ...] = (0, 1, 2, 3, 4)
    """Seeds of every run, fixed before the first run (both budgets)."""
    measure: Measure = "return"
    task_overrides: tuple[str, ...] = ()
    """Task config overrides of every run, `field=value` (train.py --task-overrides)."""
    eval_points: int = 20
    """Greedy evaluations per run, evenly spaced (the points of each curve)."""
    eval_episodes: int = 10
    """Episodes per evaluation and seed."""
    cpu_tasks: tuple[str, ...] | None = None
    """The tasks of the CPU version, a subset of `tasks` spread over its range,
    where all of `tasks` do not fit the CPU version's 90 minutes at a budget
    that measures anything; None: all of `tasks`. `--full` runs all of them."""

    @property
    def tuning(self) -> bool:
        """A tuning grid (`lr_grid`): the table picks each learner's best variant."""
        return self.figure == TUNING

    def tasks_for(self, full: bool) -> tuple[str, ...]:
        """The tasks of the `--full` grid or of the CPU version."""
        return self.tasks if full or self.cpu_tasks is None else self.cpu_tasks

    def variant(self, label: str) -> Variant:
        for v in self.variants:
            if v.label == label:
                return v
        raise ValueError(f"variant: no {label!r} in this preset (has {[v.label for v in self.variants]})")


TUNING = "tuning"
"""The `figure` of a tuning grid."""
LR_FIELDS: dict[str, tuple[str, ...]] = {"coma": ("lr", "critic_lr"), "maac": ("critic_lr", "policy_lr")}
"""algo -> every learning-rate field of its Config (default: `lr` alone)."""
TUNING_LRS = (1e-4, 3e-4, 1e-3, 3e-3)
"""The one learning-rate grid every learner gets: the seed paper's 1e-4 (every
Config's default) and three steps of about 3x above it, past the 1e-3 the
slow tests of COMA and HiT-MAC used and MAPPO's 7e-4. 3e-3 was added after
the grid's first part, where COMA, MAPPO and IPPO scored best at 1e-3, its
edge then (experiments/TUNING.md)."""


def _lr_label(lr: float) -> str:
    """1e-4 -> "1e-4", 3e-4 -> "3e-4"."""
    mantissa, exponent = f"{lr:.0e}".split("e")
    return f"{mantissa}e{int(exponent)}"


def _rates(algo: str, lr: float) -> tuple[tuple[str, float], ...]:
    """Every learning-rate field of `algo`'s Config (`LR_FIELDS`) set to `lr`."""
    return tuple((f, lr) for f in LR_FIELDS.get(algo, ("lr",)))


def lr_grid(
    *algos: str,
    lrs: tuple[float, ...] = TUNING_LRS,
    required: tuple[tuple[str, object], ...] = (),
    tag: str = "",
) -> tuple[Variant, ...]:
    """`algo<tag>-lr<value>` variants: each algorithm at its Config defaults with
    every learning rate (`LR_FIELDS`) set to each value of `lrs`, the same grid
    for every algorithm. Nothing else is overridden but `required`, the same in
    every variant: the fields a task needs set for the learner to run at all
    (R-PS's `num_roles` on a 2-robot scene), or the option a grid is about
    (`recurrent`, with `tag` "-rnn" in the labels)."""
    return tuple(Variant(f"{a}{tag}-lr{_lr_label(lr)}", a, (*required, *_rates(a, lr))) for a in algos for lr in lrs)


def batch_grid(lr: float, sizes: dict[str, tuple[tuple[int, int], ...]]) -> tuple[Variant, ...]:
    """`algo-lr<lr>-<envs>x<steps>` variants: each on-policy algorithm at its
    Config defaults with every learning rate at `lr` and its batch per update
    set to each (num_envs, rollout_len) of `sizes[algo]`: the on-policy
    learners' counterpart of the update ratio the off-policy ones were tuned on
    (experiments/TUNING.md)."""
    return tuple(
        Variant(f"{a}-lr{_lr_label(lr)}-{e}x{t}", a, (*_rates(a, lr), ("num_envs", e), ("rollout_len", t)))
        for a, pairs in sizes.items()
        for e, t in pairs
    )


def ratio_grid(
    lr: float,
    counts: dict[str, tuple[int, ...]],
    required: tuple[tuple[str, object], ...] = (),
    tag: str = "",
) -> tuple[Variant, ...]:
    """`algo<tag>-lr<lr>-updates<u>` variants: each off-policy algorithm at its
    Config defaults with every learning rate at `lr` and its gradient steps
    per iteration (`updates_per_iteration`, per `num_envs` env steps) set to
    each value of `counts[algo]`: the update ratio the value learners were
    tuned on (experiments/LEARNING.md), for a learner that was not. `required`
    and `tag` as in `lr_grid` (a batch size that is no longer the default)."""
    return tuple(
        Variant(f"{a}{tag}-lr{_lr_label(lr)}-updates{u}", a, (*required, *_rates(a, lr), ("updates_per_iteration", u)))
        for a, us in counts.items()
        for u in us
    )


def tuning_grid(task: str, grid: tuple[Variant, ...], steps: int, eval_points: int = 4) -> Preset:
    """A tuning preset: `grid` (`lr_grid`, `batch_grid` or `ratio_grid`) on one task at one budget, the same
    on the CPU and with `--full`, scored on 32 episodes per seed."""
    return Preset(
        TUNING,
        (task,),
        grid,
        cpu_steps=steps,
        full_steps=steps,
        proposed=None,
        eval_points=eval_points,
        eval_episodes=32,
    )


NAV_ALGOS = ("iql", "coma", "qmix", "mappo", "hmaac")
COV_ALGOS = ("hitmac", "qmix", "coma", "mappo", "iql", "hmaac")
FORAGE_ALGOS = ("rps", "maac")
# Every variant runs its learner's Config defaults: no preset gives one
# learner a setting (a reward scale, an update ratio) the others do not get
# (experiments/TUNING.md). R-PS minus its roles is QMIX at the defaults R-PS's
# Config inherits from QMIX's, so every shared setting is equal.


# Measured training rates on the project's 2-core CPU machine (native
# backend), per algorithm: env steps per second summed over the 5 vmapped
# seeds, at the algorithm's default num_envs, for the reference agent count
# of each family, from `python benchmarks/train_speed.py --seeds 5
# --chunk-steps 2000 --warmup-steps 2000 --repeats 2 --tasks TASK`
# (benchmarks/RESULTS.md, "Training speed, 5 seeds"); IPPO's navigation rate
# from the same benchmark on a quiet machine ("IPPO, MAAC and MAPPO on
# navigation-6", 2026-12-18); R-PS's there from "Recurrent R-PS" (2026-12-21,
# alone). MAAC's are its old rates (navigation-6 131 from that benchmark;
# foraging 84 from forage-time's own foraging-6 and -9 runs, 1,111 s and 1,770 s
# for 30k env steps x 5 seeds) times the speed-up of its defaults of 2026-12-22
# (batch 128 at one update per 4 env steps, for 1024 at one per 16), 2.15 on
# navigation-6 and 2.07 on foraging-10, both measured old against new in one
# sitting ("MAAC at the value learners' ratio and batch"). The learners
# differ up to 10-fold (HMaAC's 40 gradient steps per iteration, MAAC's
# attention critic), so one rate per family misjudged
# presets by hours. Other agent counts scale as 1/N (the env's and the
# per-agent networks' cost is per robot). The machine was shared while most
# were measured (load 2-4): these are rates at moderate load.
CPU_RATE: dict[str, tuple[int, dict[str, float]]] = {
    "navigation": (
        6,
        {
            "iql": 1957.0,
            "qmix": 1506.0,
            "hmaac": 288.0,
            "coma": 3154.0,
            "mappo": 1802.0,
            "ippo": 1832.0,
            "maac": 282.0,
            "rps": 1098.0,
        },
    ),
    "coverage": (
        4,
        {"iql": 4395.0, "qmix": 3177.0, "hmaac": 533.0, "coma": 8404.0, "mappo": 4155.0, "hitmac": 2384.0},
    ),
    "foraging": (10, {"rps": 337.0, "maac": 174.0, "qmix": 843.0}),
}
"""family -> (reference agent count, algo -> training env steps/s summed over 5 seeds)."""
RECURRENT_RATE: dict[str, dict[str, float]] = {
    "navigation": {"rps": 319.0, "iql": 550.0, "qmix": 528.0, "mappo": 1551.0},
}
"""family -> algo -> training env steps/s summed over 5 seeds with `recurrent=True`,
at CPU_RATE's agent count, from the same benchmark with `--overrides recurrent=True`
(MAPPO's also `num_envs=64 rollout_len=25`, the batch its recurrent test and grid
run): R-PS's alone ("Recurrent R-PS", 2026-12-21), the others' at load 4, beside two
training runs ("Recurrent IQL, QMIX and MAPPO", 2026-12-21). MAPPO's is that rate,
1,183, times the speed-up of its unrolled chunks, 1.31 (1,969 against 1,502, unrolled
against looped in one sitting: "Recurrent MAPPO's chunks unrolled"). The value
learners with a GRU train 2.9 to 3.6 times slower than without."""
EVAL_RATE: dict[str, float] = {"navigation": 3724.0, "coverage": 12260.0, "foraging": 1326.0}
"""family -> bare env steps/s at the reference agent count and a 5-seed batch (the
lowest of the family's bare-env rates in the same benchmark table): greedy
evaluation episodes are counted at this rate."""
COMPILE_S = 60.0
"""Per run: env and learner construction, compilation of the chunk and of the
evaluation: 10-30 s each on a quiet machine (benchmarks/RESULTS.md), 5x
that under a load of 15 on the 2 cores (a 5-seed rps chunk on foraging-10
compiled in 318 s at load 16)."""


def _agents(task: str) -> int:
    """The agent count in a task id: navigation-6, navigation-paper-6, coverage-4x5 -> 6, 6, 4."""
    return int(re.search(r"-(\d+)", task).group(1))


def _episode_length(family: str, task_overrides: tuple[str, ...]) -> int:
    for o in task_overrides:
        if o.startswith("episode_length="):
            return int(o.split("=", 1)[1])
    return 200 if family == "foraging" else 100  # the tasks' defaults


def steps_for_minutes(preset: Preset, minutes: float = 90.0) -> int:
    """The env steps per seed at which `estimate_minutes` is `minutes`,
    rounded down to 10,000 (how `cpu_steps` were chosen)."""
    fixed, per_step = estimate_minutes(preset, 0), estimate_minutes(preset, 1) - estimate_minutes(preset, 0)
    return int((minutes - fixed) / per_step) // 10_000 * 10_000


def estimate_minutes(preset: Preset, steps: int | None = None, runnable: tuple[str, ...] | None = None) -> float:
    """Wall minutes of `preset`'s CPU version (its `cpu_tasks`) on the CPU
    machine at `steps` per seed (default `cpu_steps`), counting only variants
    whose algorithm is in `runnable` (default: every variant; pass
    algorithms.ALGORITHMS to leave out missing ones). Per run: `COMPILE_S` + training env steps of all seeds / the
    algorithm's `CPU_RATE` on the task's family + evaluation env steps of all
    seeds / the family's `EVAL_RATE`, both rates scaled by agent count.
    Runs are counted one after another, as the local launcher runs them.
    Overrides of the update work (`uncounted_overrides`) are not counted.
    Raises ValueError for a variant whose algorithm has no measured rate."""
    steps = preset.cpu_steps if steps is None else steps
    total = 0.0
    for task in preset.tasks_for(full=False):
        family = task.split("-")[0]
        n_ref, rates = CPU_RATE[family]
        scale = n_ref / _agents(task)
        episode = _episode_length(family, preset.task_overrides)
        eval_steps = preset.eval_points * preset.eval_episodes * episode
        for v in preset.variants:
            if runnable is not None and v.algo not in runnable:
                continue
            recurrent = bool(dict(v.overrides).get("recurrent", False))
            mine = RECURRENT_RATE.get(family, {}) if recurrent else rates
            if v.algo not in mine:
                table = "RECURRENT_RATE" if recurrent else "CPU_RATE"
                raise ValueError(f"estimate_minutes: no measured {family} training rate for {v.algo!r} ({table})")
            train_s = steps * len(preset.seeds) / (mine[v.algo] * scale)
            total += COMPILE_S + train_s + eval_steps * len(preset.seeds) / (EVAL_RATE[family] * scale)
    return total / 60.0


UNCOUNTED_FIELDS = ("batch_size", "updates_per_iteration", "epochs", "num_minibatches")
"""Config fields that change the update work per env step, which `estimate_minutes`
does not model: it counts each learner at its measured default rate (see
tune-nav2-ratio's comment for how far off that can be)."""


def uncounted_overrides(preset: Preset, runnable: tuple[str, ...] | None = None) -> tuple[str, ...]:
    """The `UNCOUNTED_FIELDS` that `preset`'s variants (those whose algorithm is in
    `runnable`, default all) override: where there are any, `estimate_minutes`
    is the preset's time at the default update work, not its own."""
    fields = {
        name
        for v in preset.variants
        if runnable is None or v.algo in runnable
        for name, _ in v.overrides
        if name in UNCOUNTED_FIELDS
    }
    return tuple(f for f in UNCOUNTED_FIELDS if f in fields)


PRESETS = {
    # Fig. 7 plots the paper's own navigation reward (positive returns, a completion bonus).
    "nav6": Preset("Fig. 7", ("navigation-paper-6",), variants(*NAV_ALGOS), cpu_steps=180_000, proposed="hmaac"),
    "cov4x5": Preset("Fig. 8", ("coverage-4x5",), variants(*COV_ALGOS), cpu_steps=310_000, proposed="hmaac"),
    "cov-scale": Preset(
        "Fig. 10",
        tuple(f"coverage-{n}x5" for n in range(2, 6)),
        variants(*COV_ALGOS),
        cpu_steps=60_000,
        proposed="hmaac",
        eval_points=10,
    ),
    "forage-scale": Preset(
        "Fig. 11",
        tuple(f"foraging-{n}" for n in range(7, 16)),
        variants(*FORAGE_ALGOS),
        # R-PS's pre-training ends at 20k env steps, so its roles act in the
        # last third of the CPU budget (until 2026-12-22 the budget was 20k, and
        # they never acted); --full compares R-PS as the paper trains it.
        cpu_steps=30_000,
        cpu_tasks=("foraging-7", "foraging-11", "foraging-15"),
        proposed="rps",
        measure="food_per_100",
        eval_points=5,
    ),
    "forage-time": Preset(
        "Fig. 12",
        tuple(f"foraging-{n}" for n in (6, 9, 12, 15)),
        variants(*FORAGE_ALGOS),
        # Enough training to pass R-PS's pre-training (20k env steps) with a
        # filled buffer, so the timed update is the one it runs from then on:
        # the measure, not the clock, sets this budget. The CPU version's three
        # agent counts took 96 minutes here at MAAC's old defaults, 60 at its
        # new ones, two runs at a time (experiments/RESULTS.md).
        cpu_steps=30_000,
        cpu_tasks=("foraging-6", "foraging-9", "foraging-12"),
        proposed="rps",
        measure="update_time",
        eval_points=2,
    ),
    "forage-curves": Preset(
        "Fig. 13",
        tuple(f"foraging-{n}" for n in (6, 8, 10, 12)),
        variants(*FORAGE_ALGOS),
        cpu_steps=50_000,  # 30k until 2026-12-22, when MAAC's defaults trained at half the speed
        cpu_tasks=("foraging-6", "foraging-12"),
        proposed="rps",
        # The paper's rounds are 100 steps (section 4.2.3); the task's default is 200.
        task_overrides=("episode_length=100",),
    ),
    # -- ablations (defined for the final runs; same machinery) -------------
    "ablate-rps": Preset(
        "ablation",
        ("foraging-10",),
        (
            Variant("rps", "rps"),
            Variant("rps-no-roles", "qmix"),
            Variant("rps-no-intrinsic", "rps", (("alpha", 0.0),)),
            Variant("rps-no-l1", "rps", (("l1_coef", 0.0),)),
        ),
        cpu_steps=90_000,
        proposed="rps",
    ),
    "ablate-hmaac": Preset(
        "ablation",
        ("navigation-6",),
        (
            Variant("hmaac", "hmaac"),  # c = 10, the default high_level_period
            Variant("hmaac-c5", "hmaac", (("high_level_period", 5),)),
            Variant("hmaac-c20", "hmaac", (("high_level_period", 20),)),
            # The low level alone on the env's reward (hmaac.Config.flat).
            Variant("hmaac-flat", "hmaac", (("flat", True),)),
        ),
        cpu_steps=70_000,
        proposed="hmaac",
    ),
    # -- tuning (the one budget every learner gets; experiments/TUNING.md) ---
    # Each learner of the navigation-2 learning tests at its defaults and the
    # four learning rates of TUNING_LRS, at the tests' budget and seeds: the
    # table names each learner's best rate by its normalised score, which the
    # second seed set (tests/learning.py) then has to confirm. HiT-MAC's and
    # R-PS's tests run on coverage and foraging, which get grids of their own.
    "tune-nav2": tuning_grid(
        "navigation-2",
        # the cheapest learners first, so a grid cut short has whole learners
        lr_grid("coma", "iql", "mappo", "ippo", "qmix", "hmaac", "maac"),
        200_000,
    ),
    # The on-policy learners' batch per update (env steps of data per gradient
    # phase), at their tune-nav2 best rate, 1e-3 for all three: 100 to 3200 env
    # steps in rollouts of 25; their defaults (COMA 8 x 25, MAPPO and IPPO
    # 32 x 100) are tune-nav2's own runs at that rate. The off-policy value
    # learners' counterpart is the update ratio tuned in experiments/LEARNING.md.
    "tune-nav2-batch": tuning_grid(
        "navigation-2",
        batch_grid(
            1e-3,
            {
                "coma": ((4, 25), (16, 25), (32, 25)),
                # 64 x 25, then 128 x 25 (the shape of the reference's MPE runs)
                # added after MAPPO scored best at the edge of the grid then
                "mappo": ((8, 25), (16, 25), (32, 25), (64, 25), (128, 25)),
                "ippo": ((8, 25), (16, 25), (32, 25), (64, 25), (128, 25)),
            },
        ),
        200_000,
    ),
    # MAAC's update ratio when it differed from the other off-policy learners'
    # (its default then, batches of 1024 at one gradient step per 16 env steps,
    # against IQL's, QMIX's, R-PS's and HMaAC's one per 4), at its tune-nav2
    # best rate then: one per 16, 8 and 4 (1, 2 and 4 updates per iteration of
    # its 16 envs) at batch 1024. It showed the ratio decides comparisons over
    # env steps, so MAAC's defaults became the value learners' ratio and batch
    # (experiments/TUNING.md). `--list` estimates these at the default batch and
    # ratio (about 21 minutes a run) and says so (`uncounted_overrides`); they
    # took 53 and 111 minutes and the third about 3.6 hours, side by side on the
    # 2 cores.
    "tune-nav2-ratio": tuning_grid(
        "navigation-2",
        ratio_grid(1e-3, {"maac": (1, 2, 4)}, required=(("batch_size", 1024),), tag="-batch1024"),
        200_000,
    ),
    # The same grid for the learners whose learning tests run elsewhere, each
    # at its test's task and budget (tests/test_hmaac.py, test_hitmac.py,
    # test_rps.py): HMaAC on coverage-2x5 at 200k, HiT-MAC there at 900k (it
    # sat at random level up to 360k: experiments/LEARNING.md), R-PS on
    # foraging-small-2 at 800k with the two roles a 2-robot scene needs.
    "tune-cov2x5": tuning_grid("coverage-2x5", lr_grid("hmaac"), 200_000),
    "tune-cov2x5-hitmac": tuning_grid("coverage-2x5", lr_grid("hitmac"), 900_000, eval_points=5),
    "tune-forage-small2": tuning_grid("foraging-small-2", lr_grid("rps", required=(("num_roles", 2),)), 800_000),
    # The recurrent options (a GRU over each agent's observation history) of the
    # four learners that have one, each at its recurrent learning test's task,
    # budget and settings but the rate: MAPPO with its feed-forward test's batch
    # of 64 x 25 (the best point of tune-nav2-batch), R-PS with its two roles,
    # IQL and QMIX at their defaults. Cheapest first, as in tune-nav2.
    "tune-nav2-recurrent": tuning_grid(
        "navigation-2",
        lr_grid("mappo", required=(("recurrent", True), ("num_envs", 64), ("rollout_len", 25)), tag="-rnn")
        + lr_grid("qmix", "iql", required=(("recurrent", True),), tag="-rnn")
        + lr_grid("rps", required=(("recurrent", True), ("num_roles", 2)), tag="-rnn"),
        200_000,
    ),
    # A minutes-long grid for tests and for checking an install: a 2-robot
    # scene, the paper's method and a baseline.
    "smoke": Preset(
        "none (a check of the machinery)",
        ("navigation-2",),
        variants("hmaac", "iql"),
        cpu_steps=2_000,
        full_steps=2_000,
        seeds=(0, 1),
        proposed="hmaac",
        eval_points=4,
        eval_episodes=2,
    ),
}
