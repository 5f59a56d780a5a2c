"""Computing seeds' chains: what a worker runs (and the driver, with one job). No run store here: each
finished stage goes to ``on_result`` as it finishes, and the caller stores it.

A seed's chain is its :class:`~abshape_cli.pipeline.records.SeedRun`: the stages still to compute, in
order, each reading what the ones before it produced. Seeds whose methods have a batched training and
share a :func:`~abshape_cli.pipeline.training.batch_key` run their upstream stages first, then one
batched training for all of them.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

from abshape_cli.agents.checkpoint import Checkpoint
from abshape_cli.methods import STAGES, method, resolve
from abshape_cli.pipeline.records import Report, SeedRun, StageKey, StageResult, Upstream
from abshape_cli.pipeline.training import batch_key, train_control

Checkpoints = Callable[[StageKey], Checkpoint]
"""A training stage's checkpoint (its state to continue from, where to save new ones), given by the caller
that knows where they are kept (the run store, or a driver's)."""
Before = Callable[[SeedRun, StageKey, Upstream], None]
"""Called as a stage is about to start, with what it reads: the driver checks it and records it running."""
OnResult = Callable[[StageKey, StageResult], None]
"""Called as a stage finishes: the driver records it done at once."""


def tagged(report: Report | None, tag: str) -> Report | None:
    """``report`` with ``tag`` before every label (a sweep's point: ``MountainCar shaping.omega=0.1: upsa seed 0``)."""
    if report is None or not tag:
        return report
    return lambda label, done, total: report(f"{tag}: {label}", done, total)


def compute(run: SeedRun, key: StageKey, upstream: Upstream, report: Report | None = None,
            checkpoint: Checkpoint | None = None) -> tuple[StageResult, Upstream]:
    """One stage of ``run``'s chain, on what the stages before it produced: an upstream stage, or the
    method's training (continuing from ``checkpoint`` where the method can)."""
    report = tagged(report, run.tag)
    if key.name != "train":
        return resolve(STAGES[key.name].compute)(run.preset, run.seed, upstream, report, key.id)
    recipe = method(run.method).recipe(run.preset.env)
    train = resolve(recipe.train)
    if recipe.batched:
        [result] = train([dataclasses.replace(run, upstream=upstream)], [checkpoint], [report])
    elif recipe.resumable and checkpoint is not None:
        result = train(run.preset, run.seed, upstream, report, checkpoint)
    else:
        result = train(run.preset, run.seed, upstream, report)
    return result, upstream


def run_chain(run: SeedRun, keys: tuple[StageKey, ...], report: Report | None = None, *,
              before: Before | None = None, on_result: OnResult | None = None,
              checkpoints: Checkpoints | None = None) -> Upstream:
    """Compute ``keys`` of ``run``'s chain in order, from ``run.upstream``, and return what the last one produced."""
    upstream = run.upstream
    for key in keys:
        if before:
            before(run, key, upstream)
        resumable = key.name == "train" and method(run.method).recipe(run.preset.env).resumable
        checkpoint = checkpoints(key) if checkpoints and resumable else None
        result, upstream = compute(run, key, upstream, report, checkpoint)
        if on_result:
            on_result(key, result)
    return upstream


def run_seeds(runs: list[SeedRun], *, batch: bool, report: Report | None = None, before: Before | None = None,
              on_result: OnResult | None = None, checkpoints: Checkpoints | None = None) -> None:
    """Several seeds' chains, of one training request or several. With ``batch``, the seeds whose trainings
    share a :func:`batch_key` (two or more of them) run their upstream stages first, then one batched
    training for all of them; every other seed runs chain by chain."""
    def along(run: SeedRun, keys: tuple[StageKey, ...]) -> Upstream:
        return run_chain(run, keys, report, before=before, on_result=on_result, checkpoints=checkpoints)

    groups: dict[tuple, list[SeedRun]] = {}
    for run in runs:
        shared = batch_key(run.method, run.preset) if batch else None
        if shared is not None and run.keys and run.keys[-1].name == "train":
            groups.setdefault(shared, []).append(run)
        else:
            along(run, run.keys)
    for group in groups.values():
        if len(group) < 2:
            for run in group:
                along(run, run.keys)
            continue
        ready = [dataclasses.replace(run, keys=run.keys[-1:], upstream=along(run, run.keys[:-1])) for run in group]
        for run in ready:
            if before:
                before(run, run.keys[0], run.upstream)
        results = train_control(ready, [checkpoints(run.keys[0]) if checkpoints else None for run in ready],
                                [tagged(report, run.tag) for run in ready])
        for run, result in zip(ready, results):
            if on_result:
                on_result(run.keys[0], result)
