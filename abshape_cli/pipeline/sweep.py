"""Sweeps: methods × configurations × seeds, trained in one executor session.

A sweep's points (:func:`sweep_points`) are the distinct configurations of each request under every
combination of the grid's values; :func:`sweep` plans them all before anything is written, reuses the
stages already in the store (an interrupted sweep continues where it stopped) and computes a stage the
points share once.
"""

from __future__ import annotations

import dataclasses
import itertools
import math

from abshape_cli import executors
from abshape_cli.config import MAX_GRID_POINTS, AnyPreset, apply_settings
from abshape_cli.errors import AbshapeError
from abshape_cli.pipeline.planning import Training, chain, plan_training, resolve_device
from abshape_cli.pipeline.records import Report
from abshape_cli.pipeline.scheduler import CHECKPOINT_EVERY_S, run_session
from abshape_cli.store import env_name
from registry import RunStore


@dataclasses.dataclass(frozen=True)
class SweepPoint:
    """One configuration of a sweep: a method, its whole configuration, and the grid values that made it
    (only the keys that change one of its stages: ω means nothing to plain DQN)."""

    method: str
    preset: AnyPreset
    grid: dict


def sweep_points(requests: list[tuple[str, AnyPreset]], grid: dict[str, list]) -> list[SweepPoint]:
    """Each request (a method and its base configuration, one per environment) under every combination
    of the ``grid`` values (``{"shaping.omega": ["0.1", "1"]}``, as ``--set`` takes them), each distinct
    configuration once. A grid key that changes no stage of any request is refused, as is one the
    configuration does not have (:func:`apply_settings`'s error, with the valid keys)."""
    count = math.prod(len(values) for values in grid.values())
    if count > MAX_GRID_POINTS:
        sizes = " × ".join(str(len(values)) for values in grid.values())
        raise AbshapeError(f"--grid makes {sizes} = {count:,} combinations; one sweep takes at most "
                           f"{MAX_GRID_POINTS:,} (split it over several sweeps)")
    combos = [dict(zip(grid, values)) for values in itertools.product(*grid.values())]
    points: list[SweepPoint] = []
    used: set[str] = set()
    for method_name, base in requests:
        def ids(settings: dict, method_name: str = method_name, base: AnyPreset = base) -> tuple[str, ...]:
            return tuple(key.id for key in chain(method_name, resolve_device(apply_settings(base, settings)), 0))

        stages = [ids(combo) for combo in combos]
        relevant = {key for key in grid if any(stages[j] != ids({k: v for k, v in combo.items() if k != key})
                                               for j, combo in enumerate(combos))}
        used |= relevant
        seen: set[tuple[str, ...]] = set()
        for combo, chain_ids in zip(combos, stages):
            if chain_ids not in seen:
                seen.add(chain_ids)
                points.append(SweepPoint(method_name, apply_settings(base, combo),
                                         {key: value for key, value in combo.items() if key in relevant}))
    for key in grid:
        if key not in used:
            asked = ", ".join(sorted({f"{m} on {p.env}" for m, p in requests}))
            raise AbshapeError(f"--grid {key} changes no stage of {asked} (it does not apply to them, or its values "
                               "are the preset's); drop it")
    return points


def sweep(store: RunStore, points: list[SweepPoint], seeds: list[int], *,
          inputs: dict[str, str | None] | None = None, executor: str = "local", ray_address: str | None = None,
          jobs: int | None = None, batch_seeds: bool = True, allow_flat_potential: bool = False,
          dry_run: bool = False, report: Report | None = None,
          checkpoint_every: float = CHECKPOINT_EVERY_S) -> list[dict]:
    """Train every point (:func:`sweep_points`) for every seed in one executor session, reusing the
    stages already in the store (an interrupted sweep continues where it stopped) and computing a stage
    the points share once. Every point is checked and planned before anything is written; ``dry_run``
    stops there. Returns one record per point and seed, in that order, with each stage of its chain:
    ``action`` run, reuse or shared (run by an earlier record) under ``dry_run``, else ``status`` and
    ``reused``."""
    choice = executors.choose(executor, ray_address)
    envs = {point.preset.env for point in points}

    def tag(point: SweepPoint) -> str:  # a bar per stage: "Catcher shaping.omega=0.1: upsa seed 0"
        where = [env_name(point.preset.env)] if len(envs) > 1 else []
        return " ".join([*where, *(f"{key}={value}" for key, value in point.grid.items())])

    trainings = [plan_training(store, point.method, point.preset, seeds, inputs=inputs,
                               allow_flat_potential=allow_flat_potential, tag=tag(point)) for point in points]
    if dry_run:
        return _dry_run(points, trainings)
    total = len({key.id for t in trainings for run in t.to_run.values() for key in run.keys})
    computed = run_session(store, trainings, choice, jobs, report=report, batch=batch_seeds,
                           overall=f"sweep: {total} stages", checkpoint_every=checkpoint_every)
    records = []
    for point, training in zip(points, trainings):
        for seed in seeds:
            stages = [{"id": key.id, "kind": key.kind, "status": store.get(key.id)["status"],
                       "reused": key.id not in computed} for key in training.chains[seed].keys]
            records.append({**_entry(point, seed), **stages[-1], "stages": stages})
    return records


def _entry(point: SweepPoint, seed: int) -> dict:
    return {"method": point.method, "env": point.preset.env, "grid": point.grid, "seed": seed}


def _dry_run(points: list[SweepPoint], trainings: list[Training]) -> list[dict]:
    records, seen = [], set()
    for point, training in zip(points, trainings):
        for seed in training.seeds:
            left = {key.id for key in training.plans[seed].keys}
            stages = []
            for key in training.chains[seed].keys:
                action = "reuse" if key.id not in left else "shared" if key.id in seen else "run"
                seen.add(key.id)
                stages.append({"id": key.id, "kind": key.kind, "action": action})
            records.append({**_entry(point, seed), **stages[-1], "stages": stages})
    return records
