"""UPSA against DQN on Gymnasium tasks the thesis never used: Acrobot-v1 and CartPole-v1.

Each task runs through the same path as ``abshape train --env <id> --partitions … --goal …``: the task
preset of ours (``abshape_cli.presets.task_preset``: every value chosen before any run on these tasks)
plus the three things only the user can give, the partitions and the goal. Nothing here was tuned on
the seeds it reports. Writes docs/figures/new-tasks.{png,pdf} and docs/results/new-tasks.json, and
prints the markdown table of docs/results-new-tasks.md: per task and method the means and interquartile
means (stratified bootstrap 95 % intervals) of the per-seed numbers, and UPSA against DQN as a Welch
interval and as the probability of improvement (docs/statistics.md).

    python benchmarks/results/new_tasks_results.py --store abshape-runs --seeds 0-4 --jobs 2  # or --executor ray
    python benchmarks/results/new_tasks_results.py --quick          # a few episodes, a temporary store
    python benchmarks/results/new_tasks_results.py --tables-from docs/results/new-tasks.json  # no store, no training
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

import _path  # noqa: F401  (benchmarks/ on sys.path, for quick and machine)
from abshape_cli import CODE_VERSION
from abshape_cli.config import override, parse_seeds
from abshape_cli.pipeline.stages import train_stage
from abshape_cli.presets import preset
from abshape_cli.report.statistics import difference, iqm, probability_of_improvement, trailing_means
from abshape_cli.results import metrics_frame, plot_stage
from abshape_cli.store import open_store
from quick import add_executor, add_quick, add_tables_from, outputs, pick, train_all

TASKS = {
    # Acrobot's height −cos θ1 − cos(θ1 + θ2) > 1 is its own termination condition, written on the
    # observation (cos θ1, sin θ1, cos θ2, sin θ2, θ̇1, θ̇2); the partition is 6 bins a dimension,
    # exploration 2.
    "Acrobot-v1": dict(partitions=(6,) * 6, explore_partitions=(2,) * 6, goal="-x0 - (x0*x2 - x1*x3) > 1"),
    # CartPole has no goal to reach, only a fall to avoid: the goal is "upright and slow" (the pole's
    # angle x2 and angular velocity x3 near 0), the states a balancing policy keeps returning to. The
    # velocities are unbounded in the observation space: their bounds are the range the exploration saw.
    "CartPole-v1": dict(partitions=(6,) * 4, explore_partitions=(3,) * 4, goal="abs(x2) < 0.1 and abs(x3) < 0.5"),
}
METHODS = ("dqn", "upsa")


def task_config(env: str, episodes: int | None, explore_episodes: int | None):
    base, task = preset(env), TASKS[env]
    return override(base, explore=override(base.explore, partitions=task["partitions"],
                                           explore_partitions=task["explore_partitions"], episodes=explore_episodes),
                    amdp=override(base.amdp, goal=task["goal"]), dqn=override(base.dqn, episodes=episodes))


def summarise(store, runs: list[dict]) -> dict:
    """Per seed: the mean return of all training episodes (area under the curve) and the best trailing
    100-episode mean; for UPSA also the exploration's cost."""
    rows = []
    for run in runs:
        returns = metrics_frame(store, run["id"])["return"].to_numpy()
        rows.append({"seed": run["seed"], "id": run["id"], "mean_return": float(returns.mean()),
                     "best_mean_100": float(trailing_means(returns, 100).max()),
                     "final_mean_100": float(trailing_means(returns, 100)[-1]),
                     "train_seconds": run["summary"]["train_seconds"]})
    return {"runs": rows}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--store", default="abshape-runs")
    parser.add_argument("--seeds", default=None, help="[0-4] (--quick: 0-1)")
    parser.add_argument("--jobs", type=int, default=None, help="[2] (--quick: 1)")
    parser.add_argument("--episodes", type=int, default=None, help="training episodes [task preset: 300] (--quick: 3)")
    parser.add_argument("--explore-episodes", type=int, default=None, help="[task preset: 200] (--quick: 3)")
    parser.add_argument("--figure", default="docs/figures/new-tasks")
    parser.add_argument("--json", default="docs/results/new-tasks.json")
    add_quick(parser)
    add_executor(parser)
    add_tables_from(parser)
    args = parser.parse_args()
    if args.tables_from:
        print_table(json.loads(Path(args.tables_from).read_text()))
        return
    args.seeds = pick(args.seeds, args.quick, "0-1", "0-4")
    args.jobs = pick(args.jobs, args.quick, 1, 2)
    args.episodes = pick(args.episodes, args.quick, 3, None)
    args.explore_episodes = pick(args.explore_episodes, args.quick, 3, None)
    with outputs(args, store="store", figure="new-tasks", json="new-tasks.json"):
        run(args)


def run(args) -> None:
    store, seeds = open_store(args.store), parse_seeds(None, args.seeds)
    report: dict = {"code_version": CODE_VERSION, "seeds": seeds, "tasks": {}}
    configs = {env: task_config(env, args.episodes, args.explore_episodes) for env in TASKS}
    train_all(store, [(method, config) for config in configs.values() for method in METHODS], seeds, args,
              allow_flat_potential=args.quick)  # --quick's 3 explorations may reach no goal
    ids = []
    for env, config in configs.items():
        results = {}
        for method in METHODS:
            runs = train_stage(store, method, config, seeds, allow_flat_potential=args.quick)  # reused
            ids += [r["id"] for r in runs]
            results[method] = summarise(store, runs)
        per = {m: np.array([r["mean_return"] for r in results[m]["runs"]]) for m in METHODS}
        best = {m: np.array([r["best_mean_100"] for r in results[m]["runs"]]) for m in METHODS}
        results["upsa_minus_dqn"] = {"mean_return": difference(per["upsa"], per["dqn"])._asdict(),
                                     "best_mean_100": difference(best["upsa"], best["dqn"])._asdict()}
        report["tasks"][env] = {"settings": {k: list(v) if isinstance(v, tuple) else v for k, v in TASKS[env].items()},
                                **results}
    paths, _ = plot_stage(store, ids, None, Path(args.figure), window=25)
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(report, indent=2))
    print(f"code version {CODE_VERSION}; seeds {args.seeds}; wrote {', '.join(map(str, paths))}, {args.json}")
    print_table(report)


SCORES = ("mean_return", "best_mean_100")
"""The per-seed numbers whose IQM and probability of improvement the table gives."""


def print_table(report: dict) -> None:
    """Per task and method the mean of each per-seed number (and the IQM of :data:`SCORES`, with its
    stratified bootstrap 95 % interval); then UPSA − DQN (Welch 95 %) and P(UPSA > DQN) [bootstrap 95 %]."""
    print("| task | method | mean return, all episodes | best 100-episode mean | final 100-episode mean | "
          "IQM of the mean return [95 % CI] | IQM of the best 100-episode mean [95 % CI] |")
    print("|---|---|---|---|---|---|---|")
    for env, task in report["tasks"].items():
        for m in METHODS:
            rows = task[m]["runs"]
            cells = [f"{np.mean([r[k] for r in rows]):.1f}" for k in ("mean_return", "best_mean_100", "final_mean_100")]
            cells += [iqm([r[k] for r in rows]).text() for k in SCORES]
            print(f"| {env} | {m} | " + " | ".join(cells) + " |")
        d = task["upsa_minus_dqn"]
        print(f"| {env} | UPSA − DQN (Welch 95 %) | {d['mean_return']['difference']:+.1f} ± "
              f"{d['mean_return']['half_width']:.1f} | {d['best_mean_100']['difference']:+.1f} ± "
              f"{d['best_mean_100']['half_width']:.1f} | | | |")
        p = [probability_of_improvement(([r[k] for r in task["upsa"]["runs"]], [r[k] for r in task["dqn"]["runs"]]))
             for k in SCORES]
        print(f"| {env} | P(UPSA > DQN) [bootstrap 95 %] | {p[0].text(2)} | {p[1].text(2)} | | | |")


if __name__ == "__main__":
    main()
