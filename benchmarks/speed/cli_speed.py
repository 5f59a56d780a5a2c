"""The command line's start-up cost: CPU seconds of `abshape --help`, a bad-input error and `abshape runs
list`, against `python -c "import typer, rich"` (the floor any Typer + rich CLI pays).

    python benchmarks/speed/cli_speed.py            # 7 repeats each, median
    python benchmarks/speed/cli_speed.py --quick    # 1 repeat (CI)
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import tempfile

import _path  # noqa: F401  (benchmarks/ on sys.path, for quick and machine)
from machine import describe
from quick import add_quick


def cpu_seconds(args: list[str], cwd: str) -> float:
    """User + system CPU time of one child process."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    subprocess.run(args, cwd=cwd, capture_output=True, check=False)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=7)
    add_quick(parser, "one repeat each")
    args = parser.parse_args()
    repeats = 1 if args.quick else args.repeats
    print(f"machine: {describe()}")
    abshape = [os.path.join(os.path.dirname(sys.executable), "abshape")]  # the installed entry point
    with tempfile.TemporaryDirectory() as scratch:
        subprocess.run([*abshape, "explore", "--episodes", "1", "--partitions", "5,5", "--explore-partitions", "2,2"],
                       cwd=scratch, capture_output=True, check=True)  # a store for `runs list`
        commands = {
            'python -c "import typer, rich"': [sys.executable, "-c", "import typer, rich"],
            "abshape --help": [*abshape, "--help"],
            "abshape train --method ppo (an error)": [*abshape, "train", "--method", "ppo"],
            "abshape train --env NoSuchEnv-v9 (an error)": [*abshape, "train", "--env", "NoSuchEnv-v9"],
            "abshape runs list": [*abshape, "runs", "list"],
        }
        medians = {name: statistics.median(cpu_seconds(cmd, scratch) for _ in range(repeats))
                   for name, cmd in commands.items()}
    floor = medians['python -c "import typer, rich"']
    print(f"CPU seconds (user + system), median of {repeats}")
    print("| command | CPU s | × typer + rich |")
    print("|---|---|---|")
    for name, seconds in medians.items():
        print(f"| `{name}` | {seconds:.3f} | {seconds / floor:.1f} |")


if __name__ == "__main__":
    main()
