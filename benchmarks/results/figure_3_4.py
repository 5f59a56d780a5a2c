"""Fig 3.4: the time to solve each abstraction and simulate 10 000 episodes, per tiling size, on Standard.

One run (seed 0) per abstraction — unshaped, the rooms, tiles 3…10 — at each ω, as the thesis's figure
shows one run's total time: building and solving the AMDP, then every episode. Run on a quiet machine:
`python benchmarks/results/figure_3_4.py` (about 12 minutes on 2 cores, most of it the ω = 20 runs; `--quick`, for
CI: 5 episodes per run, into a temporary store).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import _path  # noqa: F401  (benchmarks/ on sys.path, for quick and machine)
from abshape_cli.config import override
from abshape_cli.pipeline.stages import train_stage
from abshape_cli.report.gridworld import plot_timing
from abshape_cli.results import episode_curve
from abshape_cli.store import open_store
from chapter3_results import variants
from machine import describe
from quick import add_quick, outputs, pick


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--store", default="abshape-runs")
    parser.add_argument("--episodes", type=int, default=None, help="[10000] (--quick: 5)")
    parser.add_argument("--omegas", default="1,20")
    parser.add_argument("--figures", default="docs/figures")
    parser.add_argument("--json", default="docs/results/figure-3-4.json")
    add_quick(parser)
    args = parser.parse_args()
    args.episodes = pick(args.episodes, args.quick, 5, 10_000)
    with outputs(args, store="store", figures="figures", json="figure-3-4.json"):
        reproduce(args)


def reproduce(args: argparse.Namespace) -> None:
    store = open_store(args.store)
    omegas = [float(w) for w in args.omegas.split(",")]
    report = {"machine": describe(), "episodes": args.episodes, "seconds": {}}
    curves = {omega: [] for omega in omegas}
    print(f"| ω | abstraction | seconds (AMDP + solve + {args.episodes} episodes) | env steps |\n|---|---|---|---|")
    for label, omega, config in variants("Standard", omegas):
        config = override(config, qlambda=override(config.qlambda, episodes=args.episodes))
        [run] = train_stage(store, "qlambda", config, [0])
        curve = episode_curve(store, run)
        for w in ([omega] if omega is not None else omegas):
            curves[w].append(curve)
        key = f"{label} ω={omega:g}" if omega is not None else label
        report["seconds"][key] = curve.seconds
        print(f"| {'—' if omega is None else f'{omega:g}'} | {label} | {curve.seconds:.1f} | "
              f"{run['summary']['env_steps']:,} |", flush=True)
    for omega, group in curves.items():
        print(*plot_timing(group, Path(args.figures) / f"figure-3-4-omega-{omega:g}"))
    Path(args.json).write_text(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
