"""Where a run store's compute went: per environment and method (a training) or stage kind, how many
stages finished, their CPU time and the longest one.

A stage's ``duration_s`` is its own computation on one torch thread; a seed trained in a batch with
others counts its share of the batch (an equal share: in a batch of several methods' seeds, each method
is charged by its number of seeds). So the sum over stages is the CPU time the work took on this machine's
cores. A seed alone takes longer than its share of a batch (the batch is cheaper per seed:
docs/benchmarks.md), so on a cluster that gives every seed a CPU of its own the same work costs more CPU
time than this, and its longest task is longer than the longest share shown here. ``--since``
and ``--until`` (UTC, as ``date -u +%FT%T`` prints it) keep the stages that started in that window, e.g.
one make target's.

Run: `python benchmarks/speed/store_cost.py --store abshape-runs [--since 2026-12-14T04:05:23 --until …] [--json F]`;
`--quick` tallies a tiny training in a temporary store (CI).
"""

from __future__ import annotations

import argparse
import collections
import datetime
import json
from pathlib import Path

import _path  # noqa: F401  (benchmarks/ on sys.path, for quick and machine)
from abshape_cli.pipeline.stages import train_stage
from abshape_cli.presets import preset
from abshape_cli.store import existing_store, open_store
from quick import add_quick, outputs, tiny_control


def epoch(text: str | None) -> float | None:
    if text is None:
        return None
    return datetime.datetime.fromisoformat(text).replace(tzinfo=datetime.timezone.utc).timestamp()


def tally(stages: list[dict], since: float | None = None, until: float | None = None) -> list[dict]:
    """One row per (environment, what): ``what`` is the method of a training, else the stage's kind."""
    rows: dict[tuple[str, str], dict] = collections.defaultdict(lambda: {"stages": 0, "cpu_s": 0.0, "longest_s": 0.0})
    for stage in stages:
        if stage["status"] != "done" or (since and stage["started"] < since) or (until and stage["started"] > until):
            continue
        config = stage["config"]
        env = config.get("env") or next((v["env"] for v in config.values() if isinstance(v, dict) and "env" in v), "—")
        row = rows[(env, config["method"] if stage["kind"] == "train" and "method" in config else stage["kind"])]
        row["stages"] += 1
        row["cpu_s"] += stage["duration_s"] or 0.0
        row["longest_s"] = max(row["longest_s"], stage["duration_s"] or 0.0)
    return sorted(({"env": env, "what": what, **row} for (env, what), row in rows.items()),
                  key=lambda row: -row["cpu_s"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--store", default="abshape-runs")
    parser.add_argument("--since", default=None, help="UTC start of the window, e.g. 2026-12-14T04:05:23")
    parser.add_argument("--until", default=None, help="UTC end of the window")
    parser.add_argument("--json", default=None)
    add_quick(parser)
    args = parser.parse_args()
    with outputs(args, store="store"):
        if args.quick:
            train_stage(open_store(args.store), "dqn", tiny_control(preset("MountainCar-v0")), [0, 1])
        rows = tally(existing_store(args.store, read_only=True).stages(), epoch(args.since), epoch(args.until))
    total = sum(row["cpu_s"] for row in rows)
    print(f"stages started in [{args.since or 'any'}, {args.until or 'any'}] (UTC): {total / 3600:.2f} CPU-h\n")
    print("| environment | training / stage | stages | CPU time (min) | share | longest (min) |")
    print("|---|---|---:|---:|---:|---:|")
    for row in rows:
        print(f"| {row['env']} | {row['what']} | {row['stages']} | {row['cpu_s'] / 60:.1f} | "
              f"{row['cpu_s'] / max(total, 1e-9):.0%} | {row['longest_s'] / 60:.1f} |")
    if args.json:
        Path(args.json).write_text(json.dumps({"since": args.since, "until": args.until, "cpu_s": total,
                                               "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
