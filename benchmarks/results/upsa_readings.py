"""The open readings of UPSA (docs/readings.md) on one domain, each against the preset, same seeds.

Variants: the preset (unseen = worst, AMDP revised with the learner's transitions, shaping every step,
Table 4.1's exploration action repeat); no revision; unseen = zero (the thesis's rule), with and without
revision; shaping only on abstract change (the thesis's wording); exploration action repeat a quarter
of Table 4.1's; and ω = 0.1 (a diagnostic of the shaping's scale, not a reading). Prints one markdown
row per variant. Run: `python benchmarks/results/upsa_readings.py --env abshape/Catcher-v0 --seeds 0-2
--variants preset,abstract-change,repeat-quarter,omega-0.1` (`--quick`, for CI: every variant, 2 seeds × 2
episodes, into a temporary store). The variants train in one sweep (`abshape_cli.pipeline.sweep.sweep`): a stage they
share (the exploration of all but repeat-quarter) is computed once, and `--executor ray` runs it on Ray.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import _path  # noqa: F401  (benchmarks/ on sys.path, for quick and machine)
from abshape_cli.config import apply_settings, parse_seeds, parse_settings
from abshape_cli.pipeline.sweep import sweep, sweep_points
from abshape_cli.presets import preset
from abshape_cli.report.statistics import reaching
from abshape_cli.store import open_store
from chapter4_results import THRESHOLDS, ci, curve, variants
from quick import add_executor, add_quick, add_settings, outputs, pick, tiny_control


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--store", default="abshape-runs")
    parser.add_argument("--env", default="MountainCar-v0", choices=sorted(THRESHOLDS))
    parser.add_argument("--seeds", default=None, help="[0-4] (--quick: 0-1)")
    parser.add_argument("--jobs", type=int, default=None, help="[2] (--quick: 1)")
    parser.add_argument("--variants", default="preset,no-revise,unseen-zero,unseen-zero-no-revise,"
                                               "abstract-change,repeat-quarter")
    add_settings(parser)
    parser.add_argument("--json", default=None, help="[docs/results/upsa-readings-<domain>.json]")
    add_executor(parser)
    add_quick(parser)
    args = parser.parse_args()
    args.seeds = pick(args.seeds, args.quick, "0-1", "0-4")
    args.jobs = pick(args.jobs, args.quick, 1, 2)
    with outputs(args, store="store", json="upsa-readings.json"):
        reproduce(args)


def reproduce(args: argparse.Namespace) -> None:
    store = open_store(args.store)
    seeds = parse_seeds(None, args.seeds)
    threshold = THRESHOLDS[args.env]
    base = apply_settings(preset(args.env), parse_settings(args.settings))
    table = variants(tiny_control(base) if args.quick else base)
    results = {}
    print(f"| variant | seeds reaching {threshold:g} | time to reach (s) | best 100-episode mean | "
          "abstract states seen | goal states reached |")
    print("|---|---|---|---|---|---|")
    keys = args.variants.split(",")
    points = sweep_points([("upsa", table[key][1]) for key in keys], {})  # no grid: one point per variant
    records = sweep(store, points, seeds, jobs=args.jobs, executor=args.executor, ray_address=args.ray_address,
                    allow_flat_potential=args.quick)  # --quick's 10 explorations may never reach the goal
    for i, key in enumerate(keys):
        name = table[key][0]
        numbers = []
        for record in records[i * len(seeds):(i + 1) * len(seeds)]:
            c = curve(store, store.get(record["id"]))
            numbers.append({**reaching(c["returns"], c["seconds"], c["env_steps"], threshold)._asdict(),
                            "coverage": c["coverage"]})
        results[name] = numbers
        print(f"| {name} | {sum(r['reached'] for r in numbers)} of {len(numbers)} | "
              f"{ci([r['seconds'] for r in numbers])} | {ci([r['best_mean'] for r in numbers])} | "
              f"{ci([r['coverage']['states_seen'] for r in numbers])} | "
              f"{ci([r['coverage']['goal_states_reached'] for r in numbers])} |", flush=True)
    slug = args.env.split("/")[-1].removesuffix("-v0").lower()
    path = Path(args.json or f"docs/results/upsa-readings-{slug}.json")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(results, indent=2, default=float))
    if args.quick:
        print(f"json: {path}")


if __name__ == "__main__":
    main()
