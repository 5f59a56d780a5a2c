"""UPSA without a hand-found ω: UPSA with Φ in the ground reward's units
(``shaping.scale = auto``) against DQN on Chapter 4's domains.

Per domain: how many seeds bring the trailing 100-episode mean to the threshold, the time to it, the best
100-episode mean and the early return (the mean return until a cut, as in ``chapter4_results.py``), each
mean ± 95 % CI (Student t) over the seeds, and each UPSA variant's difference from DQN with its Welch 95 %
interval. DQN is trained here (or reused from the store), or, with ``--dqn-from docs/results/chapter4.json``,
its per-seed numbers and time cut are read from that stored comparison (same DQN settings; the seeds must be
among its seeds), so only UPSA runs. Runs repeat bit for bit only on one kind of CPU: on another one than the
stored comparison's (it says which), ``--dqn-from`` compares two draws, and the script says so. The stored
runs have no episode-based early return, and the time cut compares runs made on differently loaded
machines; the best mean and the steps to the threshold compare exactly. Seeds, smoothing (none beyond the
trailing 100-episode mean) and CI are printed with the tables.

Run: `python benchmarks/results/upsa_auto_results.py --seeds 100-102 --store runs-design` (the design seeds), or
`--seeds 0-9` (the evaluation; `--dqn-from docs/results/chapter4.json` on the CPU that made it); `--quick`
for CI. Every run trains in one executor session (`--jobs` processes, or `--executor ray` over a cluster).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

import _path  # noqa: F401  (benchmarks/ on sys.path, for quick and machine)
from abshape_cli.config import parse_seeds
from abshape_cli.machine import cpu_model
from abshape_cli.pipeline.stages import train_stage
from abshape_cli.presets import preset
from abshape_cli.report.statistics import difference, reaching
from abshape_cli.store import open_store
from chapter4_results import THRESHOLDS, ci, curve, mean_return_until, variants
from machine import describe
from quick import add_executor, add_quick, outputs, pick, tiny_control, train_all

COMPARED = {"mean_return_until_cut": "early return (time)", "early_episodes": "early return (episodes)",
            "env_steps": "env steps to reach", "best_mean": "best 100-episode mean"}
EARLY = 4
"""The episode-based early return: the mean return over the first 1/EARLY of the training episodes (a
measure the machine's load cannot change, unlike the time cut)."""


def rows_of(curves: list[dict], threshold: float, cut: float) -> list[dict]:
    rows = []
    for c in curves:
        r = reaching(c["returns"], c["seconds"], c["env_steps"], threshold)
        rows.append({**r._asdict(), "mean_return_until_cut": mean_return_until(c, cut),
                     "early_episodes": float(c["returns"][:max(1, len(c["returns"]) // EARLY)].mean()),
                     "finish_s": float(c["seconds"][-1]), "explore_s": c["explore_s"], "coverage": c["coverage"]})
    return rows


def table(env: str, domain: dict) -> None:
    print(f"\n### {env} (threshold {domain['threshold']:g}, early return until {domain['cut_s']:.0f} s; "
          f"seeds {domain['seeds']})\n")
    print("| method | seeds reaching | time to reach (s) | env steps to reach | best 100-episode mean | "
          f"early return (time) | early return (first 1/{EARLY} of the episodes) | "
          + " | ".join(f"Δ {label} vs DQN (Welch)" for label in COMPARED.values()) + " |")
    print("|---|---|---|---|---|---|---|" + "---|" * len(COMPARED))
    dqn = domain["methods"]["dqn"]["runs"]
    for key, data in domain["methods"].items():
        rows = data["runs"]
        cells = []
        for metric in COMPARED:
            d = difference([r.get(metric, float("nan")) for r in rows], [r.get(metric, float("nan")) for r in dqn])
            data.setdefault("vs_dqn", {})[metric] = d._asdict()
            cells.append("—" if key == "dqn" or not np.isfinite(d.half_width)
                         else f"{d.difference:+.1f} ± {d.half_width:.1f} ({d.verdict()})")
        print(f"| {key} | {sum(r['reached'] for r in rows)} of {len(rows)} | {ci([r['seconds'] for r in rows])} | "
              f"{ci([r['env_steps'] for r in rows])} | "
              f"{ci([r['best_mean'] for r in rows])} | {ci([r['mean_return_until_cut'] for r in rows])} | "
              f"{ci([r.get('early_episodes') for r in rows])} | " + " | ".join(cells) + " |", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--store", default="abshape-runs")
    parser.add_argument("--envs", default=",".join(THRESHOLDS))
    parser.add_argument("--seeds", default=None, help="[0-9] (--quick: 0-1)")
    parser.add_argument("--jobs", type=int, default=None, help="[2] (--quick: 1)")
    parser.add_argument("--variants", default="auto", help="UPSA variants of chapter4_results.variants [auto]")
    parser.add_argument("--dqn-from", default=None, help="a stored chapter4_results json to take DQN's runs from")
    parser.add_argument("--json", default="docs/results/upsa-auto.json")
    add_executor(parser)
    add_quick(parser)
    args = parser.parse_args()
    args.seeds = pick(args.seeds, args.quick, "0-1", "0-9")
    args.jobs = pick(args.jobs, args.quick, 1, 2)
    with outputs(args, store="store", json="upsa-auto.json"):
        run(args)


def run(args: argparse.Namespace) -> None:
    store = open_store(args.store)
    seeds = parse_seeds(None, args.seeds)
    stored = json.loads(Path(args.dqn_from).read_text()) if args.dqn_from else None
    if stored is not None and not set(seeds) <= set(stored["seeds"]):
        raise SystemExit(f"--dqn-from holds seeds {stored['seeds']}, not all of {seeds}")
    if stored is not None and not stored["machine"].startswith(f"{cpu_model()},"):
        print(f"note: --dqn-from's DQN runs were computed on {stored['machine']}, the UPSA runs here on "
              f"{describe()}: runs repeat only on one kind of CPU, so this compares two draws (without --dqn-from, "
              "DQN's runs are trained here or reused from the store)")
    report: dict = {"machine": describe(), "seeds": seeds, "jobs": args.jobs, "executor": args.executor,
                    "dqn_from": args.dqn_from, "envs": {}}
    entries = {}
    for env in args.envs.split(","):
        config = tiny_control(preset(env)) if args.quick else preset(env)
        entries[env] = [(v, "upsa", variants(config)[v][1]) for v in args.variants.split(",")]
        if stored is None:
            entries[env] = [("dqn", "dqn", config), *entries[env]]
    t0 = time.perf_counter()
    train_all(store, [(method, config) for rows in entries.values() for _, method, config in rows], seeds, args,
              allow_flat_potential=args.quick)
    report["wall_s"] = time.perf_counter() - t0  # what this command trained (reused runs cost nothing)
    for env, rows in entries.items():
        domain = report["envs"][env] = {"threshold": THRESHOLDS[env], "seeds": args.seeds, "methods": {}}
        curves = {}
        for key, method, method_config in rows:
            runs = train_stage(store, method, method_config, seeds, allow_flat_potential=args.quick)  # reused
            curves[key] = [curve(store, r) for r in runs]
            domain["methods"][key] = {"ids": [r["id"] for r in runs],
                                      "potential_scale": [r["summary"].get("potential_scale") for r in runs]}
        if stored is None:
            domain["cut_s"] = min(min(c["seconds"][-1] for c in cs) for cs in curves.values())
        else:  # DQN's stored runs, and the time cut they were measured to
            domain["cut_s"] = stored["envs"][env]["cut_s"]
            dqn = stored["envs"][env]["methods"]["dqn"]
            pick_seeds = [stored["seeds"].index(seed) for seed in seeds]
            domain["methods"] = {"dqn": {"ids": [dqn["ids"][i] for i in pick_seeds],
                                         "runs": [dqn["runs"][i] for i in pick_seeds], "from": args.dqn_from},
                                 **domain["methods"]}
        for key, cs in curves.items():
            domain["methods"][key]["runs"] = rows_of(cs, THRESHOLDS[env], domain["cut_s"])
        table(env, domain)
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(report, indent=2, default=float))


if __name__ == "__main__":
    main()
