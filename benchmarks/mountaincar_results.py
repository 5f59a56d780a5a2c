"""UPSA against DQN and MRL on MountainCar-v0 over many seeds: the numbers and figure of docs/results-mountaincar.md.

Trains (or reuses, from the run store) both methods with the preset (thesis Table 4.1), then reports per
method: how many seeds bring the 100-episode mean return to the threshold, the wall-clock time and
environment steps until then (UPSA's include exploration, AMDP building and solving), and the best
100-episode mean, each as mean ± 95 % CI (Student t) over the seeds. Run: `make results-mountaincar`.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from machine import describe

from abshape_cli.analysis import reaching
from abshape_cli.plotting import mean_ci
from abshape_cli.presets import preset
from abshape_cli.stages import metrics_frame, open_store, parse_seeds, plot_stage, train_stage, upstream


def run_numbers(store, run: dict, threshold: float) -> dict:
    m = metrics_frame(store, run["id"])
    chain = upstream(store, run)
    offset_s = sum(s["duration_s"] for s in chain)
    offset_steps = chain[0]["summary"]["env_steps"] if chain else 0
    r = reaching(m["return"].to_numpy(), offset_s + m["time_s"].to_numpy(),
                 offset_steps + m["env_steps"].to_numpy(), threshold)
    return {"seed": run["seed"], **r._asdict(), "finish_s": offset_s + float(m["time_s"].iloc[-1]),
            "explore_s": offset_s, "coverage": chain[1]["summary"] if chain else None}


def ci(values) -> str:
    values = np.array([v for v in values if v is not None], dtype=float)
    if len(values) == 0:
        return "—"
    if len(values) == 1:
        return f"{values[0]:.1f} (n=1)"
    mean, half = mean_ci(values[:, None])
    return f"{mean[0]:.1f} ± {half[0]:.1f} (n={len(values)})"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--store", default="abshape-runs")
    parser.add_argument("--seeds", default="0-9")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--threshold", type=float, default=-110.0)
    parser.add_argument("--figure", default="docs/figures/mountaincar")
    parser.add_argument("--json", default="docs/results/mountaincar.json")
    args = parser.parse_args()
    store = open_store(args.store)
    seeds = parse_seeds(None, args.seeds)
    config = preset("MountainCar-v0")
    report = {"machine": describe(), "seeds": seeds, "threshold": args.threshold,
              "jobs": args.jobs, "methods": {}}
    for method in ("dqn", "mrl", "upsa"):
        t0 = time.perf_counter()
        runs = train_stage(store, method, config, seeds, jobs=args.jobs)
        numbers = [run_numbers(store, run, args.threshold) for run in runs]
        report["methods"][method] = {"runs": numbers, "ids": [r["id"] for r in runs],
                                     "wall_s_this_call": time.perf_counter() - t0}
    paths = plot_stage(store, [i for m in report["methods"].values() for i in m["ids"]], None, Path(args.figure), 25)
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(report, indent=2, default=float))

    print(f"| method | seeds reaching {args.threshold:g} | time to reach (s) | env steps to reach | "
          "best 100-episode mean | time for all episodes (s) |")
    print("|---|---|---|---|---|---|")
    for method, data in report["methods"].items():
        runs = data["runs"]
        print(f"| {method.upper()} | {sum(r['reached'] for r in runs)} of {len(runs)} | "
              f"{ci([r['seconds'] for r in runs])} | {ci([r['env_steps'] for r in runs])} | "
              f"{ci([r['best_mean'] for r in runs])} | {ci([r['finish_s'] for r in runs])} |")
    print("figures:", *paths)


if __name__ == "__main__":
    main()
