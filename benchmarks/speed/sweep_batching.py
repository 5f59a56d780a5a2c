"""Seeds of several methods in one batch: dqn, mrl and upsa on one task, trained one method after another
(a session each: the method's seeds in ``--jobs`` batches) against all in one session (every method's
seeds dealt into ``--jobs`` batches together, ``stages.sweep``'s way since the results scripts train
through it). The runs are the same bit for bit; this measures the wall time of each way, fresh stores.

Run: `python benchmarks/speed/sweep_batching.py [--env MountainCar-v0 --seeds 0-9 --episodes 50 --jobs 2]`;
`--quick` for CI (2 seeds, 2 episodes; timings mean nothing).
"""

from __future__ import annotations

import argparse
import tempfile
import time

import _path  # noqa: F401  (benchmarks/ on sys.path, for quick and machine)
from abshape_cli.config import override, parse_seeds
from abshape_cli.pipeline.sweep import sweep, sweep_points
from abshape_cli.presets import preset
from abshape_cli.store import open_store
from machine import describe
from quick import add_quick, pick, tiny_control

METHODS = ("dqn", "mrl", "upsa")


def timed(requests: list[list[str]], config, seeds: list[int], jobs: int) -> float:
    """Wall time of one session per group of methods in ``requests``, in a fresh store."""
    with tempfile.TemporaryDirectory() as tmp:
        store = open_store(tmp)
        t0 = time.perf_counter()
        for methods in requests:
            sweep(store, sweep_points([(m, config) for m in methods], {}), seeds, jobs=jobs,
                  allow_flat_potential=True)  # --quick's explorations may reach no goal
        return time.perf_counter() - t0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="MountainCar-v0")
    parser.add_argument("--seeds", default=None, help="[0-9] (--quick: 0-1)")
    parser.add_argument("--episodes", type=int, default=None, help="[50] (--quick: 2)")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=None, help="alternations of the two ways [2] (--quick: 1)")
    add_quick(parser)
    args = parser.parse_args()
    seeds = parse_seeds(None, pick(args.seeds, args.quick, "0-1", "0-9"))
    episodes = pick(args.episodes, args.quick, 2, 50)
    base = preset(args.env)
    config = tiny_control(base, episodes) if args.quick else override(base, dqn=override(base.dqn, episodes=episodes))
    print(f"machine: {describe()}; {args.env}, {', '.join(METHODS)} × {len(seeds)} seeds × {episodes} episodes, "
          f"--jobs {args.jobs}")
    one_by_one, together = [], []
    for _ in range(pick(args.repeats, args.quick, 1, 2)):  # alternate, so that other load falls on both
        one_by_one.append(timed([[m] for m in METHODS], config, seeds, args.jobs))
        together.append(timed([list(METHODS)], config, seeds, args.jobs))
    print("\n| sessions | batches of | wall time (s), each repeat | best |\n|---|---|---|---:|")
    per = -(-len(seeds) // args.jobs)
    for name, size, times in (("one per method", per, one_by_one), ("one for all", len(METHODS) * per, together)):
        print(f"| {name} | ≤ {size} seeds | {', '.join(f'{t:.1f}' for t in times)} | {min(times):.1f} |")
    print(f"\none session for all: {min(one_by_one) / min(together):.2f}× faster (best of each)")


if __name__ == "__main__":
    main()
