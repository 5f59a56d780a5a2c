"""The DQN hyper-parameters Table 4.1 leaves to us, searched for one domain.

The thesis chose its shared hyper-parameters "empirically in order to optimise the performance of the
baseline DQN agent" (§4.6.4). This does the same, on a small scale, for the values Table 4.1 does not give
(network, replay size, warm-up), holding Table 4.1's own (α, γ, τ, ε and its linear schedule of §4.3,
episodes) fixed: a handful of candidates, one factor at a time, then combinations, each plain DQN on the
**design seeds** (default 100-104), which are never reported as results. The rule that picks one was fixed
before any run: most seeds whose trailing 100-episode mean reaches the domain's threshold, ties broken by
the mean best 100-episode mean; the first defaults stay unless a candidate beats them on that rule. The first
five candidates were fixed before any run; the last (the two factors that helped, together) was added
after the one-factor runs.

Per candidate: seeds reaching the threshold, best 100-episode mean, early return (the first quarter of the
episodes), the last 100 episodes' mean and the share of episodes that ended at the goal (terminated
before the time limit), each mean ± 95 % CI (Student t) over the seeds, no smoothing beyond the trailing
100-episode mean; and the training seconds per seed as stored (a batched seed's share of its batch's).
The "added after" note above is part of the record: the sixth candidate's place was chosen by seeing the
first five.

Run: `python benchmarks/results/dqn_search.py --env abshape/PuddleWorld-v0 --store runs-design`; `--quick` for CI.
Every candidate trains in one executor session (`--jobs` processes, or `--executor ray` over a cluster).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import gymnasium as gym
import numpy as np

import _path  # noqa: F401  (benchmarks/ on sys.path, for quick and machine)
import abshape_cli  # noqa: F401  (registers abshape's environments)
from abshape_cli.config import apply_settings, parse_seeds
from abshape_cli.pipeline.stages import train_stage
from abshape_cli.presets import preset
from abshape_cli.report.statistics import reaching
from abshape_cli.results import metrics_frame
from abshape_cli.store import open_store
from chapter4_results import THRESHOLDS, ci
from machine import describe
from quick import add_executor, add_quick, outputs, pick, tiny_control, train_all

FIRST_DEFAULTS = {"dqn.hidden": "64,64", "dqn.buffer_size": "50000"}
"""The values Table 4.1 leaves to us as they were before this search (the Puddle World preset now holds its
choice): every candidate starts from them, so the search is the same whatever the preset says."""

CANDIDATES = {
    "first defaults": {},
    "replay 250k": {"dqn.buffer_size": "250000"},
    "MLP 256×256": {"dqn.hidden": "256,256"},
    "replay 250k + MLP 256×256": {"dqn.buffer_size": "250000", "dqn.hidden": "256,256"},
    "warm-up 10k": {"dqn.learning_starts": "10000"},
    "MLP 256×256 + warm-up 10k": {"dqn.hidden": "256,256", "dqn.learning_starts": "10000"},
}
"""Ours. Replay 250 000 keeps every transition of a 1 000-episode run (250 steps at most each), so rare goal
episodes are never forgotten; a 256×256 MLP gives the sharp Gaussian puddles more capacity; a 10 000-step
warm-up (40 episodes of the untrained network's ε-greedy actions) fills the replay before the first
update."""


def score(store, run: dict, threshold: float, max_steps: int) -> dict:
    m = metrics_frame(store, run["id"])
    returns = m["return"].to_numpy()
    r = reaching(returns, m["time_s"].to_numpy(), m["env_steps"].to_numpy(), threshold)
    return {"seed": run["config"]["seed"], "reached": r.reached, "best_mean": r.best_mean,
            "early": float(returns[:max(1, len(returns) // 4)].mean()), "final_mean": float(returns[-100:].mean()),
            "goal_share": float((m["length"].to_numpy() < max_steps).mean())}


def choose(candidates: dict) -> str:
    """The rule fixed before the runs: most seeds reaching, then the highest mean best 100-episode mean;
    the first defaults unless another candidate is strictly better."""
    def key(name):
        rows = candidates[name]["runs"]
        return sum(r["reached"] for r in rows), float(np.mean([r["best_mean"] for r in rows]))
    best = max(candidates, key=key)
    return best if key(best) > key("first defaults") else "first defaults"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--store", default="runs-design")
    parser.add_argument("--env", default="abshape/PuddleWorld-v0", choices=list(THRESHOLDS))
    parser.add_argument("--seeds", default=None, help="design seeds [100-104] (--quick: 100)")
    parser.add_argument("--jobs", type=int, default=None, help="[2] (--quick: 1)")
    parser.add_argument("--json", default="docs/results/dqn-search-puddleworld.json")
    add_executor(parser)
    add_quick(parser)
    args = parser.parse_args()
    args.seeds = pick(args.seeds, args.quick, "100", "100-104")
    args.jobs = pick(args.jobs, args.quick, 1, 2)
    with outputs(args, store="store", json="dqn-search.json"):
        run(args)


def run(args: argparse.Namespace) -> None:
    store = open_store(args.store)
    seeds = parse_seeds(None, args.seeds)
    base = apply_settings(preset(args.env), FIRST_DEFAULTS)
    base = tiny_control(base) if args.quick else base
    max_steps = gym.spec(args.env).max_episode_steps or np.inf  # an episode shorter ended at the goal (or a loss)
    report: dict = {"machine": describe(), "env": args.env, "seeds": seeds, "threshold": THRESHOLDS[args.env],
                    "candidates": {}}
    print(f"\n### DQN on {args.env}: design seeds {args.seeds}, threshold {THRESHOLDS[args.env]:g}, "
          "mean ± 95 % CI (Student t) over seeds\n")
    print("| candidate | settings | seeds reaching | best 100-episode mean | early return (first quarter) | "
          "last 100 episodes | episodes ending at the goal | training s per seed |")
    print("|---|---|---|---|---|---|---|---|")
    train_all(store, [("dqn", apply_settings(base, settings)) for settings in CANDIDATES.values()], seeds, args)
    for name, settings in CANDIDATES.items():
        runs = train_stage(store, "dqn", apply_settings(base, settings), seeds)  # reused
        rows = [score(store, r, THRESHOLDS[args.env], max_steps) for r in runs]
        seconds = [r["summary"]["train_seconds"] for r in runs]  # as stored: a reused run keeps its own
        report["candidates"][name] = {"settings": settings, "ids": [r["id"] for r in runs], "runs": rows,
                                      "train_seconds": seconds}
        shown = ", ".join(f"{k}={v}" for k, v in settings.items()) or "Table 4.1 + 2×64, replay 50 000"
        print(f"| {name} | {shown} | {sum(r['reached'] for r in rows)} of {len(rows)} | "
              f"{ci([r['best_mean'] for r in rows])} | {ci([r['early'] for r in rows])} | "
              f"{ci([r['final_mean'] for r in rows])} | {ci([100 * r['goal_share'] for r in rows])} % | "
              f"{np.mean(seconds):.0f} |",
              flush=True)
    report["chosen"] = choose(report["candidates"])
    print(f"\nchosen by the rule: {report['chosen']}")
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(report, indent=2, default=float))


if __name__ == "__main__":
    main()
