"""Chapter 4's comparison — DQN, MRL and UPSA — on chosen domains: the numbers and Figure 4.4.

Trains (or reuses, from the run store) each method on each environment with its preset (thesis
Table 4.1), then reports per domain and method: how many seeds bring the trailing 100-episode mean
return to the domain's threshold, the wall-clock time and environment steps until then (UPSA's include
exploration, AMDP building and solving), the best 100-episode mean, and the area under the
reward-against-time curve up to the fastest method's finish (mean return over that time), each as
mean ± 95 % CI (Student t) over the seeds; then §4.6's claims as differences of those per-seed numbers
between methods, with Welch 95 % intervals; and the interquartile mean of the early return and of the
best mean with the probability of improvement over DQN, each with its stratified bootstrap 95 %
interval (docs/statistics.md). Thresholds are ours: Mountain Car's −110 is the usual "solved" mark;
Puddle World's −40 and Catcher's +5 are near the best 100-episode means we have seen.

Run: `make reproduce` (Table 4.1 budgets, 10 seeds), or e.g.
`python benchmarks/results/chapter4_results.py --envs abshape/PuddleWorld-v0 --seeds 0-2 --episodes 300`
(`--quick`, for CI: every domain, method and an extra UPSA variant at a few episodes, into a temporary store).
Every run trains in one executor session (`--jobs` processes, or `--executor ray` over a cluster).
`--tables-from docs/results/chapter4.json` prints the tables again from the stored per-seed numbers,
without a store or any training.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

import _path  # noqa: F401  (benchmarks/ on sys.path, for quick and machine)
from abshape_cli.config import ControlPreset, apply_settings, override, parse_seeds, parse_settings
from abshape_cli.pipeline.stages import train_stage
from abshape_cli.presets import preset
from abshape_cli.report.curves import mean_ci, step_at
from abshape_cli.report.statistics import difference, iqm, probability_of_improvement, reaching
from abshape_cli.results import metrics_frame, plot_stage, upstream
from abshape_cli.store import open_store
from machine import describe
from quick import add_executor, add_quick, add_settings, add_tables_from, outputs, pick, tiny_control, train_all

THRESHOLDS = {"MountainCar-v0": -110.0, "abshape/PuddleWorld-v0": -40.0, "abshape/Catcher-v0": 5.0}
METHODS = ("dqn", "mrl", "upsa")
COMPARISONS = (("upsa", "dqn"), ("upsa", "mrl"), ("mrl", "dqn"))
"""The pairs of §4.6's claims: UPSA beats DQN, UPSA beats MRL, MRL against DQN."""
COMPARED = {"mean_return_until_cut": "mean return until the cut", "best_mean": "best 100-episode mean",
            "seconds": "time to reach (s; seeds that reach)"}


def variants(base: ControlPreset) -> dict[str, tuple[str, ControlPreset]]:
    """Variant key -> (row label, configuration)."""
    repeat = max(1, base.explore.action_repeat // 4)
    halved = override(base.explore, partitions=tuple(-(-b // 2) for b in base.explore.partitions),
                      explore_partitions=tuple(-(-b // 2) for b in base.explore.explore_partitions))
    return {
        "preset": (f"preset (worst, revise, every step, repeat {base.explore.action_repeat})", base),
        "no-revise": ("no revision", override(base, shaping=override(base.shaping, revise=False))),
        "unseen-zero": ("unseen = zero (thesis §4.3)", override(base, solve=override(base.solve, unseen="zero"))),
        "unseen-nearest": ("unseen = nearest (Φ and ω as the preset)",
                           override(base, solve=override(base.solve, unseen="nearest"))),
        "unseen-zero-no-revise": ("unseen = zero, no revision",
                                  override(base, solve=override(base.solve, unseen="zero"),
                                          shaping=override(base.shaping, revise=False))),
        "abstract-change": ("shape on abstract change (§4.3 wording)",
                            override(base, shaping=override(base.shaping, shape_on="abstract-change"))),
        "repeat-quarter": (f"exploration action repeat {repeat}",
                           override(base, explore=override(base.explore, action_repeat=repeat))),
        "halved": ("abstraction and exploration partitions halved (Catcher: §4.6.4's 2 500 abstract states)",
                   override(base, explore=halved)),
        "omega-0.1": ("ω = 0.1 (diagnostic: shaping scale)", override(base, shaping=override(base.shaping, omega=0.1))),
        "auto": ("Φ in ground-reward units (scale auto)", override(base, shaping=override(base.shaping, scale="auto"))),
        "auto-nearest": ("scale auto, unseen = nearest",
                         override(base, shaping=override(base.shaping, scale="auto"),
                                  solve=override(base.solve, unseen="nearest"))),
    }


def curve(store, run: dict) -> dict:
    """A run's returns against its own clock (UPSA's offset by exploration, AMDP and solve) and steps."""
    m = metrics_frame(store, run["id"])
    chain = upstream(store, run)
    offset_s = sum(s["duration_s"] for s in chain)
    offset_steps = chain[0]["summary"]["env_steps"] if chain else 0
    return {"returns": m["return"].to_numpy(), "seconds": offset_s + m["time_s"].to_numpy(),
            "env_steps": offset_steps + m["env_steps"].to_numpy(), "explore_s": offset_s,
            "coverage": chain[1]["summary"] if chain else None}


def mean_return_until(c: dict, t_end: float, points: int = 400) -> float:
    """Area under the reward-against-time step curve up to ``t_end``, divided by ``t_end``."""
    grid = np.linspace(0.0, t_end, points)
    values = step_at(c["seconds"], c["returns"], grid)
    return float(np.nanmean(values)) if np.isfinite(values).any() else float("nan")


def ci(values) -> str:
    values = np.array([v for v in values if v is not None and np.isfinite(v)], dtype=float)
    if len(values) == 0:
        return "—"
    if len(values) == 1:
        return f"{values[0]:.1f} (n=1)"
    mean, half = mean_ci(values[:, None])
    return f"{mean[0]:.1f} ± {half[0]:.1f} (n={len(values)})"


def print_comparisons(envs: dict) -> None:
    """The claims of §4.6 as differences of per-seed means with Welch 95 % intervals (kept in ``envs``)."""
    print("\n### The claims: differences of per-seed means (Welch 95 % CI)\n")
    print("| domain | comparison | " + " | ".join(f"Δ {label}" for label in COMPARED.values()) + " |")
    print("|---|---|" + "---|" * len(COMPARED))
    for env, domain in envs.items():
        methods = domain["methods"]
        domain["comparisons"] = {}
        for a, b in COMPARISONS:
            cells, result = [], {}
            for metric in COMPARED:
                d = difference([r[metric] for r in methods[a]["runs"]], [r[metric] for r in methods[b]["runs"]])
                result[metric] = d._asdict()
                cells.append(f"{d.difference:+.1f} ± {d.half_width:.1f} ({d.verdict()})" if np.isfinite(d.half_width)
                             else "—")
            domain["comparisons"][f"{a} - {b}"] = result
            print(f"| {env} | {a.upper()} − {b.upper()} | " + " | ".join(cells) + " |")


ROBUST = {"mean_return_until_cut": "early return", "best_mean": "best 100-episode mean"}
"""The per-seed numbers whose IQM and probability of improvement over DQN the last table gives."""


def row_label(key: str) -> str:
    """A method key as the tables name it: ``UPSA``, ``UPSA omega-0.1``."""
    method, _, variant = key.partition(" ")
    return f"{method.upper()} {variant}".strip()


def print_domain(env: str, domain: dict) -> None:
    """A domain's table: each method's seeds reaching the threshold and its per-seed numbers, mean ± t."""
    print(f"\n### {env} (threshold {domain['threshold']:g}, time axis cut at {domain['cut_s']:.0f} s)\n")
    print("| method | seeds reaching | time to reach (s) | env steps to reach | best 100-episode mean | "
          "mean return until the cut (AUC / time) | time for all episodes (s) |")
    print("|---|---|---|---|---|---|---|")
    for key, data in domain["methods"].items():
        rows = data["runs"]
        print(f"| {row_label(key)} | {sum(r['reached'] for r in rows)} of {len(rows)} | "
              f"{ci([r['seconds'] for r in rows])} | {ci([r['env_steps'] for r in rows])} | "
              f"{ci([r['best_mean'] for r in rows])} | {ci([r['mean_return_until_cut'] for r in rows])} | "
              f"{ci([r['finish_s'] for r in rows])} |", flush=True)


def print_robust(envs: dict) -> None:
    """Per domain and method: the interquartile mean of each :data:`ROBUST` number and the probability
    that a seed of the method beats a seed of DQN on it, with stratified bootstrap 95 % intervals; then
    P(improvement) over all the domains together (each domain's resampled on its own)."""
    print("\n### Interquartile mean and probability of improvement over DQN (stratified bootstrap 95 % CI)\n")
    print("| domain | method | " + " | ".join(f"IQM {name} | P({name} > DQN's)" for name in ROBUST.values()) + " |")
    print("|---|---|" + "---|---|" * len(ROBUST))

    def scores(env: str, key: str, metric: str):
        return [r[metric] for r in envs[env]["methods"][key]["runs"]]

    for env, domain in envs.items():
        for key in domain["methods"]:
            cells = []
            for metric in ROBUST:
                p = probability_of_improvement((scores(env, key, metric), scores(env, "dqn", metric)))
                cells += [iqm(scores(env, key, metric)).text(), "—" if key == "dqn" else p.text(2)]
            print(f"| {env} | {row_label(key)} | " + " | ".join(cells) + " |")
    if len(envs) > 1:
        for key in [k for k in METHODS if k != "dqn" and all(k in d["methods"] for d in envs.values())]:
            cells = []
            for metric in ROBUST:
                pairs = [(scores(env, key, metric), scores(env, "dqn", metric)) for env in envs]
                p = probability_of_improvement(*pairs)
                cells += ["—", p.text(2)]
            print(f"| all {len(envs)} domains | {key.upper()} | " + " | ".join(cells) + " |")


def print_tables(report: dict) -> None:
    for env, domain in report["envs"].items():
        print_domain(env, domain)
    print_comparisons(report["envs"])
    print_robust(report["envs"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--store", default="abshape-runs")
    parser.add_argument("--envs", default=",".join(THRESHOLDS))
    parser.add_argument("--seeds", default=None, help="[0-9] (--quick: 0-1)")
    parser.add_argument("--jobs", type=int, default=None, help="[2] (--quick: 1)")
    parser.add_argument("--episodes", type=int, default=None, help="Training episodes [preset] (--quick: 2)")
    parser.add_argument("--upsa", default="preset", help="UPSA variant of docs/readings.md (see variants()) [preset]")
    parser.add_argument("--extra", action="append", default=None, metavar="ENV:VARIANT",
                        help="also train this UPSA variant on ENV, as a row and a curve of its own (repeatable) "
                             "(--quick: MountainCar-v0:omega-0.1)")
    add_settings(parser)
    add_executor(parser)
    parser.add_argument("--figure", default="docs/figures/figure-4-4")
    parser.add_argument("--json", default="docs/results/chapter4.json")
    add_tables_from(parser)
    add_quick(parser)
    args = parser.parse_args()
    if args.tables_from:
        print_tables(json.loads(Path(args.tables_from).read_text()))
        return
    args.seeds = pick(args.seeds, args.quick, "0-1", "0-9")
    args.jobs = pick(args.jobs, args.quick, 1, 2)
    args.episodes = pick(args.episodes, args.quick, 2, None)
    args.extra = pick(args.extra, args.quick, ["MountainCar-v0:omega-0.1"], [])
    with outputs(args, store="store", figure="figure-4-4", json="chapter4.json"):
        reproduce(parser, args)


def reproduce(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    store = open_store(args.store)
    seeds = parse_seeds(None, args.seeds)
    settings = parse_settings(args.settings)
    report = {"machine": describe(), "seeds": seeds, "jobs": args.jobs, "executor": args.executor,
              "upsa": args.upsa, "extra": args.extra,
              "settings": settings, "envs": {}}
    extras = [tuple(e.rsplit(":", 1)) for e in args.extra]
    known = variants(preset("MountainCar-v0"))
    for extra in extras:
        if len(extra) != 2 or extra[1] not in known:
            parser.error(f"--extra wants ENV:VARIANT with a variant among {', '.join(known)}; got {':'.join(extra)}")
    entries = {}
    for env in args.envs.split(","):
        config = apply_settings(preset(env), settings)
        config = tiny_control(config, args.episodes) if args.quick else \
            override(config, dqn=override(config.dqn, episodes=args.episodes))
        entries[env] = [(m, m, variants(config)[args.upsa][1] if m == "upsa" else config) for m in METHODS]
        entries[env] += [(f"upsa {v}", "upsa", variants(config)[v][1]) for e, v in extras if e == env]
    t0 = time.perf_counter()
    train_all(store, [(method, config) for rows in entries.values() for _, method, config in rows], seeds, args,
              allow_flat_potential=args.quick)  # --quick's explorations may reach no goal
    report["wall_s"] = time.perf_counter() - t0  # what this command trained (reused runs cost nothing)
    ids = []
    for env, rows in entries.items():
        domain = report["envs"][env] = {"threshold": THRESHOLDS[env], "methods": {}}
        curves = {}
        for key, method, method_config in rows:
            runs = train_stage(store, method, method_config, seeds, allow_flat_potential=args.quick)  # reused
            ids += [r["id"] for r in runs]
            curves[key] = [curve(store, r) for r in runs]
            domain["methods"][key] = {"ids": [r["id"] for r in runs]}
        t_end = min(min(c["seconds"][-1] for c in cs) for cs in curves.values())
        domain["cut_s"] = t_end
        for key, cs in curves.items():
            rows = []
            for c in cs:
                r = reaching(c["returns"], c["seconds"], c["env_steps"], THRESHOLDS[env])
                rows.append({**r._asdict(), "mean_return_until_cut": mean_return_until(c, t_end),
                             "finish_s": float(c["seconds"][-1]), "explore_s": c["explore_s"],
                             "coverage": c["coverage"]})
            domain["methods"][key]["runs"] = rows
        print_domain(env, domain)
    print_comparisons(report["envs"])
    print_robust(report["envs"])
    paths, _ = plot_stage(store, ids, None, Path(args.figure), 25)
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(report, indent=2, default=float))
    print("\nfigures:", *paths)


if __name__ == "__main__":
    main()
