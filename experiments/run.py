"""Run a preset of `experiments/presets.py`: its grid of runs, then its
curves, figure and table under `experiments/results/<preset>/`.

    python experiments/run.py nav6                   # reduced CPU budget (about 90 min here), 5 seeds
    python experiments/run.py nav6 --full            # the paper's budget, 5M env steps
    python experiments/run.py smoke --steps 2000     # a quick look
    python experiments/run.py nav6 --full --launcher ray --address auto   # on an existing Ray cluster
    python experiments/run.py --list                 # presets, budgets, estimated CPU minutes
    python experiments/run.py tune-nav2 --report-only   # the table of the runs finished so far

Each (task, variant) is one `train.py` run with the preset's seeds vmapped
side by side (`experiments/launch.py`). A run whose rows are saved is
skipped; a killed preset, run again, resumes its unfinished run from its
newest intact checkpoint. Variants whose algorithm is not written yet are
listed as "missing" (never a crash), hierarchical baselines on a task
without sub-tasks as "not defined for this task"; a run that fails is
reported with its error while the others go on. `experiments/report.py`
says what the outputs hold.
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import algorithms  # noqa: E402
from experiments import launch, report  # noqa: E402
from experiments.presets import PRESETS, estimate_minutes, uncounted_overrides  # noqa: E402

NOT_RUN = "not run yet"
"""The status `--report-only` gives a run not finished."""


def main(argv=None) -> list[launch.Outcome]:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("preset", nargs="?", choices=sorted(PRESETS))
    p.add_argument("--list", action="store_true", help="list the presets and exit")
    p.add_argument("--full", action="store_true", help="the paper's budget (5M env steps per seed)")
    p.add_argument("--steps", type=int, help="override env steps per seed")
    p.add_argument("--seeds", type=int, nargs="+", help="override the seeds")
    p.add_argument("--launcher", choices=("local", "ray"), default="local")
    p.add_argument("--address", help="Ray cluster address (default: start a local Ray)")
    p.add_argument("--ray-cpus", type=int, help="CPUs of the local Ray (default: all)")
    p.add_argument("--cpus-per-run", type=float, default=1.0, help="CPUs each run declares to Ray")
    p.add_argument("--gpus-per-run", type=float, default=0.0, help="GPUs each run declares to Ray")
    p.add_argument("--runs-dir", default="runs/experiments", help="train.py run directories (checkpoints)")
    p.add_argument("--results-dir", default=os.path.join("experiments", "results"))
    p.add_argument("--no-references", action="store_true", help="skip measuring the random/scripted references")
    p.add_argument(
        "--report-only",
        action="store_true",
        help="write the table and figure from the runs finished so far, running none (the rest: not run yet)",
    )
    args = p.parse_args(argv)
    if args.list or args.preset is None:
        width = max(map(len, PRESETS))
        runnable = tuple(algorithms.ALGORITHMS)
        for name, pr in PRESETS.items():
            est = estimate_minutes(pr, runnable=runnable)
            uncounted = uncounted_overrides(pr, runnable=runnable)
            caveat = f" at the default update work, its {', '.join(uncounted)} not counted" if uncounted else ""
            print(
                f"{name:{width}s} {pr.figure:10s} {len(pr.tasks_for(False))} task(s) "
                f"(CPU; {len(pr.tasks)} with --full) x {len(pr.variants)} variant(s), "
                f"{pr.cpu_steps:,} steps (CPU, about {est:.0f} min with today's algorithms{caveat}), "
                f"{pr.full_steps:,} (--full), seeds {list(pr.seeds)}"
            )
        return []
    preset = PRESETS[args.preset]
    if args.steps is not None and args.steps < 1:
        p.error(f"--steps must be >= 1, got {args.steps}")
    if args.seeds is not None and (min(args.seeds) < 0 or len(set(args.seeds)) < len(args.seeds)):
        p.error(f"--seeds must be distinct and >= 0, got {args.seeds}")
    if args.ray_cpus is not None and args.ray_cpus < 1:
        p.error(f"--ray-cpus must be >= 1, got {args.ray_cpus}")
    for name in ("cpus_per_run", "gpus_per_run"):
        if getattr(args, name) < 0:
            p.error(f"--{name.replace('_', '-')} must be >= 0, got {getattr(args, name)}")
    steps = args.steps or (preset.full_steps if args.full else preset.cpu_steps)
    seeds = tuple(args.seeds or preset.seeds)
    results_dir = os.path.join(args.results_dir, args.preset)
    specs = launch.make_specs(
        args.preset,
        preset,
        steps,
        seeds,
        args.runs_dir,
        num_cpus=args.cpus_per_run,
        num_gpus=args.gpus_per_run,
        progress=args.launcher == "local",
        tasks=preset.tasks_for(args.full),
    )
    print(f"{args.preset} ({preset.figure}): {len(specs)} runs, {steps:,} env steps per seed, seeds {list(seeds)}")
    if args.report_only:
        outcomes = [launch.load_finished(results_dir, s) or launch.Outcome(s, NOT_RUN, [], []) for s in specs]
    else:
        outcomes = launch.run_grid(specs, results_dir, args.launcher, args.address, args.ray_cpus)
    md = report.write(
        args.preset, preset, outcomes, results_dir, steps, seeds, args.full, with_references=not args.no_references
    )
    print("\n" + md)
    print(f"results: {results_dir}")
    return outcomes


if __name__ == "__main__":
    main()
