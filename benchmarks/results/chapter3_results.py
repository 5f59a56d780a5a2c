"""Chapter 3's experiment: Q(λ) unshaped, shaped by k×k tilings and by the hand-labelled rooms, on every
Flag Collection map — the numbers and Figures 3.1–3.4.

For each map, shaping scale ω and abstraction it trains (or reuses, from the run store) 10 seeds and
reports: the mean return over the whole run (area under the reward-per-episode curve, divided by the
episodes), the trailing 100-episode mean at the end, the episode at which that mean first comes within
5 % of the map's optimal return, and the wall time of a run (AMDP built and solved, then every episode;
Fig 3.4), each as mean ± 95 % CI (Student t); and the interquartile mean of the mean return over the
run with the probability that a seed beats a seed of unshaped Q(λ) on it, each with its stratified
bootstrap 95 % interval (docs/statistics.md). The optimal return is computed by breadth-first search
over (cell, flags) states. ω = 20 is the thesis's (§3.4); ω = 1 is ours, measured beside it.

Run: `make results-ch3`, or e.g. `python benchmarks/results/chapter3_results.py --maps Standard --seeds 0-2`
(`--quick`, for CI: Standard and Open, 2 seeds × 5 episodes, into a temporary store). Every run trains in
one executor session (`--jobs` processes, or `--executor ray` over a cluster).
`--tables-from docs/results/chapter3.json` prints the tables again from the stored per-seed numbers,
without a store or any training.
"""

from __future__ import annotations

import argparse
import json
from collections import deque
from pathlib import Path

import numpy as np

import _path  # noqa: F401  (benchmarks/ on sys.path, for quick and machine)
from abshape_cli.abstraction.knowledge_amdp import tile_partition
from abshape_cli.config import override, parse_seeds
from abshape_cli.envs import MAPS, env_id
from abshape_cli.envs.layout import GOAL_REWARD_PER_FLAG, Layout, load_layout
from abshape_cli.pipeline.stages import train_stage
from abshape_cli.presets import flag_preset
from abshape_cli.report.gridworld import plot_episodes, plot_maps, plot_partition, plot_timing
from abshape_cli.report.statistics import iqm, probability_of_improvement, trailing_means
from abshape_cli.results import episode_curve
from abshape_cli.store import open_store
from chapter4_results import ci
from machine import describe
from quick import add_executor, add_quick, add_tables_from, outputs, pick, train_all

TILINGS = {"Standard": (3, 4, 5, 6, 7, 8, 9, 10), "Big": (9, 21)}
"""Tile sizes per map: the thesis's 3…10 on Standard (Fig 3.4's axis); on Big, whose cells are 3× as
small, Standard's 3 and 7 made 3× larger; on the other maps 3, 5 and 10 (ours, to fit 10 seeds on 2
cores)."""
DEFAULT_TILINGS = (3, 5, 10)


def optimal_return(layout: Layout) -> float:
    """The best return of the map: breadth-first search over (cell, flags) for the cheapest way to G
    with each flag set, then the best of 1000·flags − (steps − 1)."""
    width = layout.width
    bit = {y * width + x: 1 << i for i, (x, y) in enumerate(layout.flags)}
    start = (layout.start[1] * width + layout.start[0], 0)
    goal = layout.goal[1] * width + layout.goal[0]
    dist, queue, best = {start: 0}, deque([start]), -np.inf
    while queue:
        cell, mask = queue.popleft()
        if cell == goal:
            best = max(best, GOAL_REWARD_PER_FLAG * mask.bit_count() - (dist[(cell, mask)] - 1))
            continue
        for nxt in layout.neighbours[cell]:
            state = (nxt, mask | bit.get(nxt, 0))
            if state not in dist:
                dist[state] = dist[(cell, mask)] + 1
                queue.append(state)
    return float(best)


def variants(name: str, omegas: list[float]):
    """(label, ω or None, preset) for every abstraction run on map ``name``."""
    env = env_id(name)
    yield "Q(λ)", None, flag_preset(env)
    for omega in omegas:
        yield "rooms", omega, override(flag_preset(env, abstraction="rooms"), omega=omega)
        for k in TILINGS.get(name, DEFAULT_TILINGS):
            yield f"{k}×{k} tiles", omega, override(flag_preset(env, tile=k), omega=omega)


UNSHAPED = "Q(λ)"
"""The row every shaped one is compared with."""


def print_header(name: str, optimum: float) -> None:
    print(f"\n### {name} (optimal return {optimum:g})\n")
    print("| ω | abstraction | mean return over the run | final 100-episode mean | episode within 5 % of "
          "optimal (seeds) | run time incl. AMDP + solve (s) | IQM of the mean return over the run | "
          f"P(mean return over the run > {UNSHAPED}'s) |")
    print("|---|---|---|---|---|---|---|---|")


def print_row(key: str, numbers: dict, unshaped: dict) -> None:
    """A map's row for one abstraction (``key``: ``Q(λ)``, ``rooms ω=20``, ``3×3 tiles ω=1``), its
    improvement measured against the ``unshaped`` row's numbers."""
    label, _, omega = key.partition(" ω=")
    hits = [e for e in numbers["episode_reached"] if e is not None]
    improvement = "—" if key == UNSHAPED else \
        probability_of_improvement((numbers["mean_return"], unshaped["mean_return"])).text(2)
    print(f"| {omega or '—'} | {label} | {ci(numbers['mean_return'])} | {ci(numbers['final_mean_100'])} | "
          f"{ci(hits)} ({len(hits)} of {len(numbers['episode_reached'])}) | {ci(numbers['seconds'])} | "
          f"{iqm(numbers['mean_return']).text()} | {improvement} |", flush=True)


def print_tables(report: dict) -> None:
    for name, rows in report["maps"].items():
        print_header(name, rows["optimal_return"])
        for key, numbers in rows["runs"].items():
            print_row(key, numbers, rows["runs"][UNSHAPED])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--store", default="abshape-runs")
    parser.add_argument("--maps", default=None, help=f"[{','.join(MAPS)}] (--quick: Standard,Open)")
    parser.add_argument("--seeds", default=None, help="[0-9] (--quick: 0-1)")
    parser.add_argument("--jobs", type=int, default=None, help="[2] (--quick: 1)")
    parser.add_argument("--omegas", default="20,1", help="Shaping scales (thesis: 20)")
    parser.add_argument("--episodes", type=int, default=None, help="Episodes per run [preset: 1000] (--quick: 5)")
    parser.add_argument("--figures", default="docs/figures")
    parser.add_argument("--json", default="docs/results/chapter3.json")
    add_tables_from(parser)
    add_executor(parser)
    add_quick(parser)
    args = parser.parse_args()
    if args.tables_from:
        print_tables(json.loads(Path(args.tables_from).read_text()))
        return
    args.maps = pick(args.maps, args.quick, "Standard,Open", ",".join(MAPS))
    args.seeds = pick(args.seeds, args.quick, "0-1", "0-9")
    args.jobs = pick(args.jobs, args.quick, 1, 2)
    args.episodes = pick(args.episodes, args.quick, 5, None)
    with outputs(args, store="store", figures="figures", json="chapter3.json"):
        reproduce(args)


def reproduce(args: argparse.Namespace) -> None:
    store = open_store(args.store)
    seeds = parse_seeds(None, args.seeds)
    omegas = [float(w) for w in args.omegas.split(",")]
    figures = Path(args.figures)
    report = {"machine": describe(), "seeds": seeds, "jobs": args.jobs, "executor": args.executor, "maps": {}}
    runs_of = {name: [(label, omega, override(config, qlambda=override(config.qlambda, episodes=args.episodes)))
                      for label, omega, config in variants(name, omegas)] for name in args.maps.split(",")}
    train_all(store, [("qlambda", config) for rows in runs_of.values() for _, _, config in rows], seeds, args)
    curves = {omega: [] for omega in omegas}
    for name, planned in runs_of.items():
        optimum = optimal_return(load_layout(name))
        rows = report["maps"][name] = {"optimal_return": optimum, "runs": {}}
        print_header(name, optimum)
        for label, omega, config in planned:
            runs = train_stage(store, "qlambda", config, seeds)  # reused
            group = [episode_curve(store, run) for run in runs]
            for w in ([omega] if omega is not None else omegas):
                curves[w] += group
            means = [trailing_means(c.returns, 100) for c in group]
            target = optimum - 0.05 * abs(optimum)
            reached = [int(np.argmax(m >= target)) + 1 if (m >= target).any() else None for m in means]
            numbers = {"ids": [r["id"] for r in runs], "mean_return": [float(c.returns.mean()) for c in group],
                       "final_mean_100": [float(m[-1]) for m in means], "episode_reached": reached,
                       "seconds": [c.seconds for c in group],
                       "env_steps": [r["summary"]["env_steps"] for r in runs],
                       "steps_per_s": [r["summary"]["steps_per_s"] for r in runs]}
            key = f"{label} ω={omega:g}" if omega is not None else label
            rows["runs"][key] = numbers
            print_row(key, numbers, rows["runs"][UNSHAPED])  # Q(λ) comes first (variants())
    paths = plot_maps({name: load_layout(name) for name in MAPS}, figures / "figure-3-1")
    standard = load_layout("Standard")
    paths += plot_partition(standard, tile_partition(standard, 7), "Standard: 7×7 tiles", figures / "figure-3-2")
    for omega, group in curves.items():
        paths += plot_episodes(group, figures / f"figure-3-3-omega-{omega:g}")
        on_standard = [c for c in group if c.env == env_id("Standard")]
        if on_standard:
            paths += plot_timing(on_standard, figures / f"figure-3-4-omega-{omega:g}")
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(report, indent=2, default=float))
    print("\nfigures:", *paths)


if __name__ == "__main__":
    main()
