"""The open readings of UPSA on MountainCar-v0 (SPEC §2), each against the preset, same seeds.

Variants: the preset (unseen = worst, AMDP revised with the learner's transitions, shaping every step,
exploration action repeat 64); --no-revise; unseen = zero (the thesis's rule); shaping only on abstract
change (the thesis's wording); exploration action repeat 16. Prints one markdown row per variant.
Run: `python benchmarks/upsa_readings.py --seeds 0-4`.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from chapter4_results import ci, curve

from abshape_cli.analysis import reaching
from abshape_cli.presets import preset, replace
from abshape_cli.stages import open_store, parse_seeds, train_stage

BASE = preset("MountainCar-v0")
VARIANTS = {
    "preset (worst, revise, every step, repeat 64)": BASE,
    "no revision": replace(BASE, shaping=replace(BASE.shaping, revise=False)),
    "unseen = zero (thesis §4.3)": replace(BASE, solve=replace(BASE.solve, unseen="zero")),
    "unseen = zero, no revision": replace(BASE, solve=replace(BASE.solve, unseen="zero"),
                                          shaping=replace(BASE.shaping, revise=False)),
    "shape on abstract change (§4.3 wording)": replace(BASE, shaping=replace(BASE.shaping, shape_on="abstract-change")),
    "exploration action repeat 16": replace(BASE, explore=replace(BASE.explore, action_repeat=16)),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--store", default="abshape-runs")
    parser.add_argument("--seeds", default="0-4")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--threshold", type=float, default=-110.0)
    parser.add_argument("--json", default="docs/results/upsa-readings.json")
    args = parser.parse_args()
    store = open_store(args.store)
    seeds = parse_seeds(None, args.seeds)
    results = {}
    print(f"| variant | seeds reaching {args.threshold:g} | time to reach (s) | best 100-episode mean | "
          "abstract states seen | goal states reached |")
    print("|---|---|---|---|---|---|")
    for name, config in VARIANTS.items():
        numbers = []
        for run in train_stage(store, "upsa", config, seeds, jobs=args.jobs):
            c = curve(store, run)
            numbers.append({**reaching(c["returns"], c["seconds"], c["env_steps"], args.threshold)._asdict(),
                            "coverage": c["coverage"]})
        results[name] = numbers
        print(f"| {name} | {sum(r['reached'] for r in numbers)} of {len(numbers)} | "
              f"{ci([r['seconds'] for r in numbers])} | {ci([r['best_mean'] for r in numbers])} | "
              f"{ci([r['coverage']['states_seen'] for r in numbers])} | "
              f"{ci([r['coverage']['goal_states_reached'] for r in numbers])} |", flush=True)
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(results, indent=2, default=float))


if __name__ == "__main__":
    main()
