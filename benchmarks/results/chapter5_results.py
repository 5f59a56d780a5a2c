"""Chapter 5's pipeline end to end — rollouts, VAE, abstract agent, DQN, LPSA and World Models (its
MDN-RNN and CMA-ES controller) on CarRacing — with Figs 5.5–5.7 (VAE), Fig 5.10 and Table 5.3, and the
speed numbers.

Profiles (abshape_cli/presets.py): ``small`` runs everything on a 2-core CPU in under 30 minutes; it
shows that each stage works and what the shaping does early on, not the thesis's scores. ``paper`` is
Table 5.2 (8 000 episodes per agent) for a GPU machine. Reports, per agent: episodes, agent steps,
best and final 10-episode mean return, agent steps per second (Table 5.3), the interquartile mean of
the mean return over the run and the probability that a seed beats a seed of the unshaped DQN on it,
each with its stratified bootstrap 95 % interval (docs/statistics.md); and the VAE's loss and batches
per second; for World Models also its summary (generations, the first and last generation's best and
CMA mean) and the MDN-RNN's, and a figure of its scores per generation. Fig 5.10 smooths World Models
over 20 episodes, the others over ``--window`` (the thesis's caption: 200). ``--methods`` runs some of
the agents (each with the rollouts and VAE). Run: `make results-ch5` (small), or
`python benchmarks/results/chapter5_results.py --profile paper --seeds 0-24 --device cuda` (`--quick`, for CI: the
small profile shrunk to 2 rollouts, 3 VAE batches of 8, 2 episodes per agent and 2 generations of 3
controllers, 1 seed, into a temporary store). The agents train one after another (lpsa reads abstract's);
`--executor ray` spreads each one's seeds, and World Models' episodes, over a cluster.
`--tables-from docs/results/chapter5-small.json` prints the agents' table again from the stored
per-seed numbers, without a store or any training.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import _path  # noqa: F401  (benchmarks/ on sys.path, for quick and machine)
from abshape_cli.config import LPSAPreset, override, parse_seeds
from abshape_cli.envs import CAR_RACING
from abshape_cli.methods import method as method_entry
from abshape_cli.pipeline.stages import run_stage, train_stage
from abshape_cli.presets import lpsa_preset
from abshape_cli.report.statistics import iqm, probability_of_improvement, trailing_means
from abshape_cli.report.world_models import plot_generations
from abshape_cli.results import generation_curve, metrics_frame, plot_stage
from abshape_cli.store import open_store
from chapter4_results import ci
from machine import describe
from quick import add_executor, add_quick, add_tables_from, outputs, pick


def tiny_lpsa(config: LPSAPreset) -> LPSAPreset:
    """A CarRacing preset at smoke-test size: 2 short rollouts, 3 VAE batches of 8, and agents of 2
    episodes that start updating within the first (so every stage's updates run)."""
    agent = dict(episodes=2, learning_starts=16, batch_size=8, buffer_size=1_000)
    return override(config, rollouts=override(config.rollouts, episodes=2, steps=10),
                    vae=override(config.vae, batch_size=8, batches=3, snapshots=(1, 3)),
                    abstract=override(config.abstract, **agent), ground=override(config.ground, **agent),
                    mdn=override(config.mdn, batch_size=4, steps=3),
                    controller=override(config.controller, generations=2, population=3, episodes_per_member=1,
                                        mean_episodes=1, max_steps=5))


def print_agents(agents: dict[str, list[dict]]) -> None:
    """Per agent: its per-seed numbers, mean ± t; the IQM of the mean return over the run and
    P(its mean return > the unshaped DQN's), with stratified bootstrap 95 % intervals. P only where the
    agent trained as many episodes as DQN (not the abstract agent's 150 against 60): a mean over a
    longer run is not comparable."""
    print("\n| agent | runs | agent steps | mean return over the run | best 10-episode mean | final 10-episode mean "
          "| agent steps/s (Table 5.3) | IQM of the mean return over the run | P(mean return over the run > "
          "DQN's) |\n|---|---|---|---|---|---|---|---|---|")
    dqn = [r["mean_return"] for r in agents.get("dqn", [])]
    for method, rows in agents.items():
        returns = [r["mean_return"] for r in rows]
        comparable = method != "dqn" and bool(dqn) and \
            {r["episodes"] for r in rows} == {r["episodes"] for r in agents["dqn"]}
        improvement = probability_of_improvement((returns, dqn)).text(2) if comparable else "—"
        print(f"| {method} | {len(rows)} | {ci([r['env_steps'] for r in rows])} | {ci(returns)} | "
              f"{ci([r['best_mean_10'] for r in rows])} | {ci([r['final_mean_10'] for r in rows])} | "
              f"{ci([r['steps_per_s'] for r in rows])} | {iqm(returns).text()} | {improvement} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--store", default="abshape-runs")
    parser.add_argument("--profile", default="small")
    parser.add_argument("--seeds", default=None, help="[0-2] (--quick: 0)")
    parser.add_argument("--jobs", type=int, default=None, help="[2] (--quick: 1)")
    parser.add_argument("--device", default="auto", help="for the VAE and the CNN ground agents")
    parser.add_argument("--window", type=int, default=10, help="smoothing of Fig 5.10 (thesis: 200; World Models: 20)")
    parser.add_argument("--methods", default="abstract,dqn,lpsa,worldmodels", help="the agents to train (lpsa "
                        "reuses abstract's agents when both run)")
    parser.add_argument("--figures", default="docs/figures/chapter5")
    parser.add_argument("--json", default="docs/results/chapter5-small.json")
    add_executor(parser)
    add_tables_from(parser)
    add_quick(parser)
    args = parser.parse_args()
    if args.tables_from:
        print_agents(json.loads(Path(args.tables_from).read_text())["agents"])
        return
    args.seeds = pick(args.seeds, args.quick, "0", "0-2")
    args.jobs = pick(args.jobs, args.quick, 1, 2)
    with outputs(args, store="store", figures="figures", json="chapter5.json"):
        reproduce(args)


def reproduce(args: argparse.Namespace) -> None:
    store = open_store(args.store)
    seeds = parse_seeds(None, args.seeds)
    preset = lpsa_preset(args.profile)
    if args.quick:
        preset = tiny_lpsa(preset)
    preset = override(preset, device=args.device)
    figures = Path(args.figures)
    figures.mkdir(parents=True, exist_ok=True)
    report = {"machine": describe(), "profile": args.profile, "seeds": seeds, "stages": {}}
    wall = {}

    t0 = time.perf_counter()
    explored = run_stage(store, "rollouts", preset, 0)
    wall["rollouts"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    vae = run_stage(store, "vae", preset, 0, parent=explored["id"])
    wall["vae"] = time.perf_counter() - t0
    for name in [a["name"] for a in store.artifacts(vae["id"])]:
        if name.endswith(".png"):
            (figures / f"vae-{name}").write_bytes(store.read_artifact(vae["id"], name))
    report["stages"] = {"rollouts": explored["summary"], "vae": vae["summary"]}
    print(f"rollouts: {explored['summary']} ({wall['rollouts']:.0f} s)\nvae: {vae['summary']} ({wall['vae']:.0f} s)")

    ids, agents = [], {}
    for method in args.methods.split(","):  # lpsa reuses the abstract agents trained just before
        t0 = time.perf_counter()
        inputs = {name: vae["id"] for name in method_entry(method).recipe(CAR_RACING).inputs}  # abstract, lpsa
        after = ("vae", vae["id"]) if method == "worldmodels" else None  # its own chain, on the same VAE
        runs = train_stage(store, method, preset, seeds, inputs=inputs, after=after, jobs=args.jobs,
                           executor=args.executor, ray_address=args.ray_address)
        wall[method] = time.perf_counter() - t0
        ids += [r["id"] for r in runs]
        rows = []
        for run in runs:
            returns = metrics_frame(store, run["id"])["return"].to_numpy()
            means = trailing_means(returns, 10)
            rows.append({"id": run["id"], "episodes": len(returns), "env_steps": run["summary"]["env_steps"],
                         "best_mean_10": float(means.max()), "final_mean_10": float(means[-1]),
                         "mean_return": float(returns.mean()), "steps_per_s": run["summary"]["steps_per_s"]})
            if method == "worldmodels":
                rows[-1] |= {"summary": run["summary"], "mdn_rnn": store.get(run["parents"][0])["summary"]}
        agents[method] = rows
        if method == "worldmodels":
            plot_generations([generation_curve(store, run) for run in runs], figures / "world-models-generations",
                             f"World Models, {args.profile} profile")
    report["agents"], report["wall_s"] = agents, wall
    print_agents(agents)
    paths, _ = plot_stage(store, ids, CAR_RACING, figures / "figure-5-10", args.window)
    print("\nwall times (s):", {k: round(v) for k, v in wall.items()}, "\nfigures:", *paths)
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(report, indent=2, default=float))
    if args.quick:
        print(f"json: {args.json}")


if __name__ == "__main__":
    main()
