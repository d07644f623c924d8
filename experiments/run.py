"""Run a preset of `experiments/presets.py` and print its table.

    python experiments/run.py nav6            # reduced CPU budget, 3 seeds
    python experiments/run.py nav6 --full     # the paper's budget, 5 seeds
    python experiments/run.py nav6 --steps 20000 --seeds 0   # a quick look

Each (task, algorithm) is one `train.py` run with its seeds vmapped side by
side; the table reports, for each, the final greedy-evaluation return summed
over agents (mean over evaluation episodes per seed), as the mean over seeds
with a 95% bootstrap interval over seeds, and the task metrics. For
`forage-time` it reports training wall time per 1000 env steps instead.
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import algorithms  # noqa: E402
import train  # noqa: E402
from algorithms import common  # noqa: E402
from experiments.presets import PRESETS  # noqa: E402


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("preset", choices=sorted(PRESETS))
    p.add_argument("--full", action="store_true", help="the paper's budget (5M steps, 5 seeds)")
    p.add_argument("--steps", type=int, help="override env steps per seed")
    p.add_argument("--seeds", type=int, nargs="+", help="override the seeds")
    p.add_argument("--runs-dir", default="runs/experiments")
    args = p.parse_args(argv)
    preset = PRESETS[args.preset]
    steps = args.steps or (preset.full_steps if args.full else preset.cpu_steps)
    seeds = tuple(args.seeds or (preset.full_seeds if args.full else preset.cpu_seeds))

    rows = []
    for task in preset.tasks:
        for algo in preset.algos:
            if algo not in algorithms.ALGORITHMS:
                rows.append((task, algo, "not implemented yet", ""))
                continue
            cfg = train.TrainConfig(
                task=task,
                algo=algo,
                seeds=seeds,
                total_steps=steps,
                runs_dir=args.runs_dir,
                run_name=f"{args.preset}__{task}__{algo}__{steps}",
                eval_episodes=10,
                eval_every=max(steps // 10, 1),
                checkpoint_every=max(steps // 4, 1),
                log_every=max(steps // 20, 1),
            )
            overrides = dict(dict(preset.algo_overrides).get(algo, ()))
            algo_cfg = algorithms.get(algo).Config(**overrides)
            try:
                result = train.main(cfg, algo_cfg)
            except ValueError as e:  # a task/algo mismatch is a row, not a crash
                rows.append((task, algo, f"not run: {e}", ""))
                continue
            if preset.measure == "update_time":
                sps = _train_steps_per_s(result.run_dir)
                rows.append((task, algo, f"{1000 / sps:.2f} s per 1000 env steps", ""))
                continue
            ret = result.eval["eval/return"]
            mean, lo, hi = common.bootstrap_ci(ret)
            extra = ", ".join(f"{k[5:]}={np.mean(v):.2f}" for k, v in result.eval.items() if k != "eval/return")
            rows.append((task, algo, f"{mean:.2f} [{lo:.2f}, {hi:.2f}]", extra))

    what = (
        "training wall time"
        if preset.measure == "update_time"
        else f"greedy-evaluation return summed over agents, mean over {len(seeds)} seeds [95% bootstrap CI over seeds]"
    )
    print(f"\n{args.preset} ({preset.figure}), {steps:,} env steps per seed, seeds {list(seeds)}: {what}")
    print("| task | algo | result | metrics |\n|---|---|---|---|")
    for r in rows:
        print("| " + " | ".join(r) + " |")


def _train_steps_per_s(run_dir: str) -> float:
    import csv

    with open(os.path.join(run_dir, "train.csv")) as f:
        vals = [float(r["time/env_steps_per_s"]) for r in csv.DictReader(f) if r.get("time/env_steps_per_s")]
    return float(np.median(vals[1:] if len(vals) > 1 else vals))  # the first chunk includes compilation


if __name__ == "__main__":
    main()
