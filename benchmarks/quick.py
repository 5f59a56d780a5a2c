"""The options every benchmark script shares (``speed/`` and ``results/`` import this module).

``--quick`` (:func:`add_quick`, every script): the same code path end to end at tiny sizes, in seconds, so
that ``make benchmarks-smoke`` (and CI) runs every script. A results script's quick run goes into a
temporary run store whose directory also takes every figure and json (:func:`scratch`, :func:`outputs`),
so it never touches docs/ or a real store; a speed script's quick run times toy sizes. Its numbers mean
nothing. :func:`pick` gives an option its quick or full default. ``--tables-from``: a results script's
tables printed again from the per-seed numbers of its stored json, with no store and no training.
``--executor``/``--ray-address``: where the runs go (:func:`train_all`)."""

from __future__ import annotations

import argparse
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING

from abshape_cli.config import AnyPreset, ControlPreset, override

if TYPE_CHECKING:
    from registry import RunStore

QUICK_HELP = ("Smoke run (seconds): tiny budgets, into a temporary store; figures and json go to that "
              "temporary directory (never docs/, never --store), and are deleted at the end.")


def add_quick(parser: argparse.ArgumentParser, what: str | None = None) -> None:
    """``--quick`` into ``args.quick``. Its help is :data:`QUICK_HELP` for a script that trains into a store;
    any other says ``what`` its quick run does."""
    parser.add_argument("--quick", action="store_true", help=QUICK_HELP if what is None else
                        f"Smoke run (seconds): {what}; its numbers mean nothing.")


def add_settings(parser: argparse.ArgumentParser) -> None:
    """``--set KEY=VALUE`` (repeatable, as ``abshape train --set`` takes it) into ``args.settings``."""
    parser.add_argument("--set", dest="settings", action="append", default=[], metavar="KEY=VALUE",
                        help="a configuration value for every method and domain the script runs, as "
                             "`abshape train --set` takes it (repeatable)")


def add_executor(parser: argparse.ArgumentParser) -> None:
    """``--executor`` and ``--ray-address``, as ``abshape train`` takes them."""
    parser.add_argument("--executor", default="local", choices=("local", "ray"),
                        help="where the runs go: local (--jobs worker processes) or ray (a Ray cluster, --jobs "
                             "tasks at once) [local]")
    parser.add_argument("--ray-address", default=None, help="--executor ray: a running cluster "
                                                           "[$RAY_ADDRESS, else a Ray instance on this machine]")


def train_all(store: RunStore, requests: list[tuple[str, AnyPreset]], seeds: list[int], args: argparse.Namespace,
              *, allow_flat_potential: bool = False) -> None:
    """Train (or reuse) every ``(method, configuration)`` of ``requests`` for ``seeds`` in one executor
    session, as ``abshape sweep`` does: on a cluster every seed of every request runs at once, not one
    request after another. A script then reads each request's runs with ``train_stage``: all reused."""
    from abshape_cli.pipeline.sweep import sweep, sweep_points  # the training stack, only where a script trains

    sweep(store, sweep_points(requests, {}), seeds, jobs=args.jobs, executor=args.executor,
          ray_address=args.ray_address, allow_flat_potential=allow_flat_potential)


def add_tables_from(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--tables-from", metavar="JSON", help="print the tables again from this script's stored "
                        "json (its per-seed numbers): no store, no training")


@contextmanager
def scratch(quick: bool) -> Iterator[Path | None]:
    """A temporary directory for a quick run (removed afterwards), or ``None`` for a full one."""
    if not quick:
        yield None
        return
    with tempfile.TemporaryDirectory(prefix="abshape-quick-") as tmp:
        print(f"quick mode: tiny budgets, store and outputs in {tmp} (removed at the end); numbers mean nothing")
        yield Path(tmp)


@contextmanager
def outputs(args: argparse.Namespace, **names: str) -> Iterator[None]:
    """With ``--quick``, point ``args``' output paths (attribute → file name) into a temporary directory
    that is removed afterwards; without it, leave them as they are."""
    with scratch(args.quick) as tmp:
        if tmp is not None:
            for attribute, name in names.items():
                setattr(args, attribute, str(tmp / name))
        yield


def pick(given, quick: bool, quick_value, full_value):
    """An option's value: the user's if given, else the quick or the full default."""
    if given is not None:
        return given
    return quick_value if quick else full_value


def tiny_control(config: ControlPreset, episodes: int = 2) -> ControlPreset:
    """A control preset at smoke-test size: coarse partitions, 10 exploration episodes (Puddle World and
    Catcher then reach their goals, so their shaping is not zero), ``episodes`` training episodes, and a
    DQN that starts updating within the first episode (so the updates run too)."""
    explore = config.explore
    return override(
        config,
        explore=override(explore, episodes=10, range_episodes=2,
                         partitions=tuple(min(b, 10) for b in explore.partitions),
                         explore_partitions=tuple(min(b, 3) for b in explore.explore_partitions)),
        dqn=override(config.dqn, episodes=episodes, learning_starts=64, batch_size=32, buffer_size=5_000),
    )
