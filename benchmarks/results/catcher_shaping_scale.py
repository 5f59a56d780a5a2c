"""The shaping's scale on Catcher: the range of Φ, how many abstract states the
unseen rule values, and the shaping terms along an episode, under the thesis's Φ = V (ω = 1) and under
``--scale auto``, for ``--unseen worst`` and ``nearest``.

For each seed: exploration, AMDP and solve at the preset (Table 4.1), then episodes of a uniformly random
policy (what an ε-greedy DQN with an untrained network does, roughly) through the shaping wrapper,
recording F at every step and whether the step entered an abstract state exploration never saw. The
figure draws the first seed's first episode. Seeds are design seeds (100…), not the reported 0–9. Run:
`python benchmarks/results/catcher_shaping_scale.py` (`--quick`: one seed, one episode, a tenth of the exploration).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib
import numpy as np

import _path  # noqa: F401  (benchmarks/ on sys.path, for quick and machine)
from abshape_cli.config import override, parse_seeds
from abshape_cli.envs.make import make_env
from abshape_cli.pipeline.records import Upstream
from abshape_cli.pipeline.training import upsa_potential
from abshape_cli.pipeline.upstream import compute_amdp, compute_explore, compute_solve
from abshape_cli.presets import preset
from abshape_cli.shaping import PotentialShaping
from quick import add_quick, outputs, pick

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

ENV = "abshape/Catcher-v0"
VARIANTS = {"Φ = V, ω = 1 (thesis)": ("value", "worst"), "scale auto, worst": ("auto", "worst"),
            "scale auto, nearest": ("auto", "nearest")}


def episode(config, upstream, seed: int) -> dict:
    """One random-policy episode through the shaping: F per step, the game's reward, unseen entries."""
    potential = upsa_potential(config, upstream)
    seen = upstream.need("abstraction").amdp.seen
    env = PotentialShaping(make_env(ENV), potential, gamma=config.dqn.gamma, omega=config.shaping.omega)
    env.action_space.seed(seed)
    env.reset(seed=seed)
    shaping, reward, unseen = [], [], []
    done = False
    while not done:
        obs, _, terminated, truncated, info = env.step(env.action_space.sample())
        shaping.append(info["shaping"])
        reward.append(info["raw_reward"])
        unseen.append(not seen[potential.abstract_state(obs)])
        done = terminated or truncated
    values = np.array(potential.values)
    return {"shaping": np.array(shaping), "reward": np.array(reward), "unseen": np.array(unseen),
            "phi": (float(values.min()), float(values.max()))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default=None, help="[100-104] (--quick: 100)")
    parser.add_argument("--episodes", type=int, default=None, help="random-policy episodes per seed [5] (--quick: 1)")
    parser.add_argument("--figure", default="docs/figures/catcher-shaping.png")
    add_quick(parser)
    args = parser.parse_args()
    seeds = parse_seeds(None, pick(args.seeds, args.quick, "100", "100-104"))
    episodes = pick(args.episodes, args.quick, 1, 5)
    with outputs(args, figure="catcher-shaping.png"):
        run(args, seeds, episodes)


def run(args: argparse.Namespace, seeds: list[int], episodes: int) -> None:
    base = preset(ENV)
    if args.quick:
        base = override(base, explore=override(base.explore, episodes=50))
    print(f"{ENV}, seeds {seeds}, {episodes} random-policy episode(s) each; means over the seeds and episodes "
          "(Φ range: after the episode's re-solve)\n")
    print("| potential | Φ range | abstract states unseen | steps in unseen states | max |F| | mean |F| | mean |r| |")
    print("|---|---|---|---|---|---|---|")
    drawn = {}
    for label, (scale, unseen) in VARIANTS.items():
        config = override(base, shaping=override(base.shaping, scale=scale), solve=override(base.solve, unseen=unseen))
        runs, ranges, unseen_share = [], [], []
        for seed in seeds:
            upstream = Upstream()
            for compute in (compute_explore, compute_amdp, compute_solve):
                _, upstream = compute(config, seed, upstream, None, compute.__name__)
            unseen_share.append(1 - upstream.need("abstraction").amdp.seen.mean())
            for k in range(episodes):
                runs.append(episode(config, upstream, 1000 * seed + k))
            ranges.append(runs[-1]["phi"])
        drawn[label] = runs[0]
        low, high = np.mean([r[0] for r in ranges]), np.mean([r[1] for r in ranges])
        print(f"| {label} | {low:.2f} … {high:.2f} | {100 * np.mean(unseen_share):.1f} % | "
              f"{100 * np.mean([r['unseen'].mean() for r in runs]):.1f} % | "
              f"{np.mean([np.abs(r['shaping']).max() for r in runs]):.2f} | "
              f"{np.mean([np.abs(r['shaping']).mean() for r in runs]):.3f} | "
              f"{np.mean([np.abs(r['reward']).mean() for r in runs]):.3f} |", flush=True)
    fig, axes = plt.subplots(len(drawn), 1, figsize=(9, 2.2 * len(drawn)), sharex=True)
    for ax, (label, r) in zip(axes, drawn.items()):
        steps = np.arange(1, len(r["shaping"]) + 1)
        ax.plot(steps, r["shaping"], lw=0.8, label="shaping F")
        ax.plot(steps, r["reward"], lw=0.8, label="game reward r")
        ax.fill_between(steps, 0, 1, where=r["unseen"], transform=ax.get_xaxis_transform(), color="0.85",
                        label="in an unseen abstract state")
        ax.set_title(label, fontsize=9)
        ax.set_ylabel("per step")
    axes[0].legend(fontsize=7, loc="lower right")
    axes[-1].set_xlabel(f"step of one random-policy episode (seed {seeds[0]})")
    fig.tight_layout()
    Path(args.figure).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.figure, dpi=120)
    print("\nfigure:", args.figure)


if __name__ == "__main__":
    main()
