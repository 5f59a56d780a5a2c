"""The stages layer's entry points: run one upstream stage, or train a method for some seeds, against the
run store. The CLI, the Python API and the benchmarks call these.

Each validates its inputs and loads (checksum-verified) upstream artifacts *before* it writes anything, so
a user's mistake leaves the store unchanged. A finished stage with the same id (kind, configuration,
parents and code version) is reused unless ``force``. With ``jobs > 1`` seeds run in worker processes;
only this, the coordinating process, writes to the store. Reading results for plots and exports is
:mod:`abshape_cli.results`.
"""

from __future__ import annotations

from abshape_cli import CODE_VERSION, executors
from abshape_cli.config import AnyPreset
from abshape_cli.methods import STAGES, method, resolve
from abshape_cli.pipeline.compute import run_seeds
from abshape_cli.pipeline.loaders import load
from abshape_cli.pipeline.planning import check_stage, plan_training, resolve_device, stage_key
from abshape_cli.pipeline.records import Report, SeedRun, StageKey, Upstream
from abshape_cli.pipeline.scheduler import CHECKPOINT_EVERY_S, run_in_driver, run_session
from abshape_cli.pipeline.writing import start, stopped, store_checkpoints, write_result
from registry import RunStore


def check_upstream_stage(name: str, preset: AnyPreset) -> None:
    """The checks :func:`run_stage` makes of a stage that reads no stored stage (``explore``,
    ``knowledge-amdp``), without a store: the CLI makes them before it opens (and so creates) one."""
    check = STAGES[name].check
    if check is not None:
        resolve(check)(resolve_device(preset), Upstream())


def check_training(method_name: str, preset: AnyPreset, seeds: list[int], *,
                   allow_flat_potential: bool = False) -> None:
    """The checks :func:`train_stage` makes before anything runs, against an empty store in memory (every
    stage to run): a request that would be refused is refused before a store is created for it."""
    with RunStore(memory=True, code_version=CODE_VERSION) as empty:
        plan_training(empty, method_name, preset, seeds, allow_flat_potential=allow_flat_potential)


def run_stage(store: RunStore, name: str, preset: AnyPreset, seed: int | None = None, *, parent: str | None = None,
              force: bool = False, report: Report | None = None) -> dict:
    """One upstream stage on its own (``explore``, ``build-amdp``, ``solve``, ``train-vae``): reuse the
    finished one for this request, or compute and store it. ``parent`` names the stored stage it reads."""
    preset = resolve_device(preset)
    upstream = Upstream()
    parents: tuple[str, ...] = ()
    if parent is not None:
        parent_id, upstream = load(store, parent, STAGES[name].parent or "")
        parents = (parent_id,)
    key = stage_key(name, preset, 0 if seed is None else seed, parents)
    run = SeedRun("", preset, key.seed or 0, (key,), upstream)
    check_stage(run, key, upstream)
    found = store.find_done(key.kind, key.config, key.parents)
    if found and not force:
        store.verify(found)  # reused without being read: its files must still be whole
        return {**store.get(found), "reused": True}
    start(store, key)
    try:
        with store.beating([key.id]):
            run_seeds([run], batch=False, report=report, on_result=lambda k, result: write_result(store, k, result))
    except BaseException as error:
        stopped(store, [key.id], error)
        raise
    return {**store.get(key.id), "reused": False}


def train_stage(store: RunStore, method_name: str, preset: AnyPreset, seeds: list[int], *,
                inputs: dict[str, str | None] | None = None, after: tuple[str, str] | None = None,
                jobs: int | None = 1, batch_seeds: bool = True, force: bool = False,
                allow_flat_potential: bool = False, report: Report | None = None, executor: str = "local",
                ray_address: str | None = None, checkpoint_every: float = CHECKPOINT_EVERY_S) -> list[dict]:
    """Train ``method_name`` for each seed, running (or reusing) the upstream stages it needs.
    ``inputs`` names the stored stages the method reads (``{"vae": id}``); ``after`` = ``(kind, id)``
    starts every seed's chain after a stored stage the user built (``train --solve ID``).

    Each stage is checked and recorded ``running`` as it starts and ``done`` the moment it finishes, so
    an interrupted chain keeps every stage that finished; Ctrl-C marks the running ones ``interrupted``.
    A training stage saves a checkpoint every ``checkpoint_every`` seconds (at an episode's end) and a
    rerun continues from the last one, to the same result as an uninterrupted run.
    With ``batch_seeds`` a method that has a seed-batched form trains its seeds together (in ``jobs``
    batches, one per worker), bit for bit as one by one. ``executor``: ``local`` (this process with one
    job, else ``jobs`` worker processes) or ``ray`` (:mod:`abshape_cli.executors`; ``jobs`` None: the
    cluster's CPUs); either way only this process writes the store."""
    choice = executors.choose(executor, ray_address)  # Ray asked for and missing: one line, nothing written
    training = plan_training(store, method_name, preset, seeds, inputs=inputs, after=after, force=force,
                             allow_flat_potential=allow_flat_potential)
    runs = list(training.to_run.values())
    if method(method_name).recipe(training.preset.env).in_driver:
        run_in_driver(store, training, choice, jobs, report, checkpoint_every)
    elif choice.name == "local" and ((jobs or 1) <= 1 or len(runs) <= 1):
        _train_here(store, runs, training.force, batch_seeds, report, checkpoint_every)
    else:
        run_session(store, [training], choice, jobs, report=report, batch=batch_seeds,
                    checkpoint_every=checkpoint_every)
    return training.records(store, set(training.to_run))


def _train_here(store: RunStore, runs: list[SeedRun], force: bool, batch: bool, report: Report | None,
                checkpoint_every: float) -> None:
    """The seeds' chains in this process, each stage checked and recorded as it starts, stored as it ends."""
    def before(run: SeedRun, key: StageKey, loaded: Upstream) -> None:
        check_stage(run, key, loaded)
        start(store, key, force)

    started = [key.id for run in runs for key in run.keys]
    try:
        with store.beating(started):
            run_seeds(runs, batch=batch, report=report, before=before,
                      on_result=lambda key, result: write_result(store, key, result),
                      checkpoints=store_checkpoints(store, checkpoint_every))
    except BaseException as error:
        stopped(store, started, error)
        raise
