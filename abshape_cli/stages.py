"""The stages layer: ties the pure computations of :mod:`abshape_cli.pipeline` to the run store.

Each public function validates its inputs and loads (checksum-verified) upstream artifacts *before* it
writes anything, so a user's mistake leaves the store unchanged. A stage's identity
(:class:`~abshape_cli.pipeline.StageKey`: kind, configuration, parents) is built here, once; a finished
stage with the same id (and code version) is reused unless ``force``. With ``jobs > 1`` seeds run in
worker processes; only this, the coordinating process, writes to the store. Reading results for plots
and exports is :mod:`abshape_cli.results`.
"""

from __future__ import annotations

import dataclasses
import io
import json
import multiprocessing
import queue as queue_module
import signal
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from multiprocessing.managers import SyncManager

import torch

from abshape_cli import CODE_VERSION
from abshape_cli.abstraction.amdp import AMDP
from abshape_cli.abstraction.exploration import Exploration
from abshape_cli.abstraction.knowledge_amdp import RegionPartition
from abshape_cli.abstraction.partition import UniformPartition
from abshape_cli.abstraction.vae import pick_device
from abshape_cli.config import AnyPreset, SolveConfig, override
from abshape_cli.errors import AbshapeError
from abshape_cli.methods import method, train_config
from abshape_cli.pipeline import (
    STAGES,
    AbstractAgent,
    Abstraction,
    BuiltAMDP,
    Explored,
    LatentModel,
    Report,
    StageKey,
    StageResult,
    Upstream,
    compute,
    flat_potential,
    load_npz,
    run_seeds,
)
from abshape_cli.store import done_stage
from registry import RunStore

# -- reading upstream stages ------------------------------------------------------------------------

def torch_artifact(store: RunStore, stage_id: str, name: str) -> dict:
    """A stored torch artifact (a state_dict), or a one-line error to rerun its stage if it is corrupt."""
    try:
        return torch.load(io.BytesIO(store.read_artifact(stage_id, name)))
    except (RuntimeError, EOFError, ValueError) as error:
        raise AbshapeError(f"artifact {name} of {stage_id} is unreadable ({error}); "
                           "rerun that stage with --force") from None


def _load_explore(store: RunStore, stage: dict, upstream: Upstream) -> Upstream:
    sid = stage["id"]
    if "frames.npz" in {a["name"] for a in store.artifacts(sid)}:  # Chapter 5's rollouts
        frames = load_npz(store.read_artifact(sid, "frames.npz"), f"frames {sid}")["frames"]
        return dataclasses.replace(upstream, frames=frames)
    arrays = load_npz(store.read_artifact(sid, "transitions.npz"), f"exploration {sid}")
    partition = UniformPartition.from_dict(json.loads(store.read_artifact(sid, "partition.json"))["abstract"])
    exploration = Exploration(**{k: arrays[k] for k in Exploration._fields})
    return dataclasses.replace(upstream, explored=Explored(sid, exploration, partition))


def _load_amdp(store: RunStore, stage: dict, upstream: Upstream) -> Upstream:
    sid = stage["id"]
    amdp = AMDP.from_arrays(load_npz(store.read_artifact(sid, "amdp.npz"), f"AMDP {sid}"))
    partition = json.loads(store.read_artifact(sid, "partition.json"))
    shape = RegionPartition if partition.get("type") == "regions" else UniformPartition
    # Chapter 3's AMDPs (domain knowledge) have no reward mode: theirs is per transition (§3.2)
    reward_mode = stage["config"].get("reward_mode", "step-penalty")
    return dataclasses.replace(upstream, amdp=BuiltAMDP(sid, amdp, shape.from_dict(partition), reward_mode))


def _load_solve(store: RunStore, stage: dict, upstream: Upstream) -> Upstream:
    sid = stage["id"]
    values = load_npz(store.read_artifact(sid, "values.npz"), f"values {sid}")["values"]
    built = _load_amdp(store, done_stage(store, stage["parents"][0], "amdp"), upstream).need("amdp")
    abstraction = Abstraction(sid, built.partition, built.amdp, values, SolveConfig(**stage["config"]),
                              built.reward_mode)
    return dataclasses.replace(upstream, amdp=built, abstraction=abstraction)


def _load_vae(store: RunStore, stage: dict, upstream: Upstream) -> Upstream:
    model = LatentModel(stage["id"], torch_artifact(store, stage["id"], "vae.pt"), stage["config"]["latent"])
    return dataclasses.replace(upstream, vae=model)


def _load_train(store: RunStore, stage: dict, upstream: Upstream) -> Upstream:
    agent = AbstractAgent(stage["id"], torch_artifact(store, stage["id"], "q_network.pt"))
    return dataclasses.replace(upstream, abstract_agent=agent)


LOADERS = {"explore": _load_explore, "amdp": _load_amdp, "solve": _load_solve, "vae": _load_vae,
           "train": _load_train}
"""Stored kind → how a finished stage of it becomes the next stage's :class:`Upstream`."""

PARENT_KIND = {"amdp": "explore", "solve": "amdp", "vae": "explore"}
"""The kind of stage a single-stage command (``build-amdp``, ``solve``, ``train-vae``) reads."""

INPUTS = {"vae": "a finished `abshape train-vae`"}
"""Stored stages a method needs the user to name (:attr:`Recipe.inputs`), with what they are."""


def load(store: RunStore, stage_id: str, kind: str, upstream: Upstream | None = None) -> tuple[str, Upstream]:
    """A finished ``kind`` stage's full id and its results as an :class:`Upstream`."""
    stage = done_stage(store, stage_id, kind)
    return stage["id"], LOADERS[kind](store, stage, upstream or Upstream())


def load_abstraction(store: RunStore, solve_id: str) -> Abstraction:
    """A finished solve stage as a shaped learner needs it: partition, AMDP, values and the rules they
    were solved under (``abstraction.solve``, ``abstraction.reward_mode``)."""
    return load(store, solve_id, "solve")[1].need("abstraction")


# -- checks before any write --------------------------------------------------------------------------

def resolve_device(preset: AnyPreset) -> AnyPreset:
    """``device=auto`` → the device this machine has, before it becomes part of a stage's identity."""
    if hasattr(preset, "device"):
        return override(preset, device=pick_device(preset.device))
    return preset


# -- writing ----------------------------------------------------------------------------------------

def write_result(store: RunStore, key: StageKey, result: StageResult) -> None:
    """Store a computed stage (already ``start``-ed under ``key``) and mark it done."""
    for name, data in result.artifacts.items():
        store.put_artifact(key.id, name, data)
    store.add_metrics(key.id, result.metrics)
    store.finish(key.id, summary=result.summary, duration_s=result.duration_s)


def _start(store: RunStore, key: StageKey) -> str:
    return store.start(key.kind, key.config, key.parents, seed=key.seed)


def run_stage(store: RunStore, name: str, preset: AnyPreset, seed: int | None = None, *, parent: str | None = None,
              force: bool = False, report: Report | None = None) -> dict:
    """One upstream stage on its own (``explore``, ``build-amdp``, ``solve``, ``train-vae``): reuse the
    finished one for this request, or compute and store it. ``parent`` names the stage it reads."""
    preset = resolve_device(preset)
    upstream = Upstream()
    parents: tuple[str, ...] = ()
    if parent is not None:
        parent_id, upstream = load(store, parent, PARENT_KIND[STAGES[name].kind])
        parents = (parent_id,)
    stage = STAGES[name]
    stage.check(preset, upstream)
    key = StageKey(name, stage.kind, stage.config(preset, 0 if seed is None else seed), parents, seed)
    found = store.find_done(key.kind, key.config, key.parents)
    if found and not force:
        return {**store.get(found), "reused": True}
    _start(store, key)
    try:
        with store.beating([key.id]):
            result, _ = compute(key, "", preset, upstream, report)
        write_result(store, key, result)
    except BaseException as error:
        _stopped(store, [key.id], error)
        raise
    return {**store.get(key.id), "reused": False}


def _stopped(store: RunStore, stage_ids: list[str], error: BaseException) -> None:
    """Mark the stages that had not finished: ``interrupted`` after Ctrl-C (a rerun continues), else ``failed``."""
    interrupted = isinstance(error, KeyboardInterrupt)
    started = {stage["id"]: stage["status"] for stage in store.stages() if stage["id"] in set(stage_ids)}
    for sid, status in started.items():  # stages the chain never reached were never recorded
        if status in ("running", "stale"):
            store.fail(sid, "interrupted by the user" if interrupted else f"{type(error).__name__}: {error}",
                       status="interrupted" if interrupted else "failed")


# -- training: a method's whole chain per seed ---------------------------------------------------------

def chain(method_name: str, preset: AnyPreset, seed: int, inputs: tuple[str, ...] = (),
          after: str | None = None) -> list[StageKey]:
    """The stages one seed's training consists of, upstream first; ``inputs`` are the full ids of the
    stored stages its first stage reads. ``after`` (a stage kind) starts the chain after the method's
    upstream stage of that kind: the user gave that stage, and ``inputs`` holds its id."""
    recipe = method(method_name).recipe(preset.env)
    names = list(recipe.upstream(preset))
    if after is not None:
        names = names[[STAGES[n].kind for n in names].index(after) + 1:]
    keys, parents = [], inputs
    for name in names:
        stage = STAGES[name]
        keys.append(StageKey(name, stage.kind, stage.config(preset, seed), parents, seed))
        parents = (keys[-1].id,)
    return [*keys, StageKey("train", "train", train_config(method_name, preset, seed), parents, seed)]


def fixed_sections(method_name: str, preset: AnyPreset, kind: str) -> list[str]:
    """The preset sections a stored stage of ``kind`` (and the stages before it) already fixed: a
    setting of one of them contradicts the stage the user gave."""
    names = list(method(method_name).recipe(preset.env).upstream(preset))
    kinds = [STAGES[n].kind for n in names]
    if kind not in kinds:
        raise AbshapeError(f"--method {method_name} on {preset.env} reads no {kind} stage; "
                           f"it reads: {', '.join(kinds) or 'none'}")
    return [STAGES[n].section for n in names[:kinds.index(kind) + 1]]


def _plan(store: RunStore, keys: list[StageKey], upstream: Upstream, force: bool) -> tuple[list[StageKey], Upstream]:
    """The stages of ``keys`` still to compute, and ``upstream`` with the deepest finished one loaded."""
    done = [store.find_done(k.kind, k.config, k.parents) is not None for k in keys]
    if done[-1] and not force:
        return [], upstream
    last_done = max((i for i, d in enumerate(done[:-1]) if d), default=-1)
    if last_done >= 0:
        _, upstream = load(store, keys[last_done].id, keys[last_done].kind, upstream)
    return keys[last_done + 1:], upstream


def check_before(key: StageKey, method_name: str, preset: AnyPreset, upstream: Upstream,
                 allow_flat_potential: bool) -> None:
    """Refuse a stage that would fail, or a training that could not be helped by its shaping."""
    if key.name != "train":
        STAGES[key.name].check(preset, upstream)
        return
    method(method_name).recipe(preset.env).check(preset)
    if flat_potential(upstream) and not allow_flat_potential:
        solved = upstream.need("abstraction").stage_id
        raise AbshapeError(f"the solved AMDP {solved} has the same value in every abstract state, so shaping with "
                           "it changes nothing; explore longer or check the goal (or pass --allow-flat-potential)")


def train_stage(store: RunStore, method_name: str, preset: AnyPreset, seeds: list[int], *,
                inputs: dict[str, str | None] | None = None, after: tuple[str, str] | None = None, jobs: int = 1,
                batch_seeds: bool = True, force: bool = False, allow_flat_potential: bool = False,
                report: Report | None = None) -> list[dict]:
    """Train ``method_name`` for each seed, running (or reusing) the upstream stages it needs.
    ``inputs`` names the stored stages the method reads (``{"vae": id}``); ``after`` = ``(kind, id)``
    starts every seed's chain after a stored stage the user built (``train --solve ID``).

    Each stage is checked and recorded ``running`` as it starts and ``done`` the moment it finishes, so
    an interrupted chain keeps every stage that finished; Ctrl-C marks the running ones ``interrupted``.
    With ``batch_seeds`` a method that has a seed-batched form trains its seeds together (in ``jobs``
    batches, one per worker), bit for bit as one by one."""
    recipe = method(method_name).recipe(preset.env)
    preset = resolve_device(preset)
    given = inputs or {}
    upstream, input_ids = Upstream(), []
    for name in recipe.inputs:  # may raise, writes nothing
        given_id = given.get(name)
        if given_id is None:
            raise AbshapeError(f"--method {method_name} needs --{name} ID ({INPUTS[name]})")
        stage_id, upstream = load(store, given_id, name, upstream)
        input_ids.append(stage_id)
    if after is not None:
        fixed_sections(method_name, preset, after[0])  # the method reads such a stage at all
        stage_id, upstream = load(store, after[1], after[0], upstream)
        input_ids.append(stage_id)
    keys_of = {seed: chain(method_name, preset, seed, tuple(input_ids), after[0] if after else None) for seed in seeds}
    plans = {seed: _plan(store, keys_of[seed], upstream, force) for seed in seeds}  # loads: may raise, writes nothing
    for keys, loaded in plans.values():  # what can be checked before anything runs (again as each stage starts)
        for key in keys:
            check_before(key, method_name, preset, loaded, allow_flat_potential)
    to_run = {seed: plan for seed, plan in plans.items() if plan[0]}

    def before(key: StageKey, loaded: Upstream) -> None:
        check_before(key, method_name, preset, loaded, allow_flat_potential)
        _start(store, key)

    chains = list(to_run.values())
    if jobs <= 1 or len(chains) <= 1:
        started = [key.id for keys, _ in chains for key in keys]
        try:
            with store.beating(started):
                run_seeds(chains, method_name, preset, report, batch=batch_seeds, before=before,
                          on_result=lambda key, result: write_result(store, key, result))
        except BaseException as error:
            _stopped(store, started, error)
            raise
    else:
        groups = [chains[i::jobs] for i in range(jobs)] if batch_seeds else [[c] for c in chains]
        _run_parallel(store, method_name, preset, [g for g in groups if g], jobs, report, batch_seeds,
                      allow_flat_potential)
    return [{**store.get(keys_of[seed][-1].id), "reused": seed not in to_run} for seed in seeds]


def seed_job(chains: list[tuple[list[StageKey], Upstream]], method_name: str, preset: AnyPreset, messages,
             code_version: str, batch: bool, allow_flat_potential: bool) -> None:
    """A worker's share: some seeds' remaining stages (batched together when ``batch``), computed
    without the store. Progress and each finished stage's result go to the coordinator through
    ``messages`` as they happen; ``code_version`` is the coordinator's: a worker started after abshape's
    source changed must not store under old ids."""
    if code_version != CODE_VERSION:
        raise AbshapeError("abshape's source changed while this command was running; run it again")

    def report(label: str, done: int, total: int) -> None:
        messages.put_nowait(("progress", label, done, total))

    run_seeds(chains, method_name, preset, report, batch=batch,
              before=lambda key, loaded: check_before(key, method_name, preset, loaded, allow_flat_potential),
              on_result=lambda key, result: messages.put(("result", key, result)))


def _run_parallel(store: RunStore, method_name: str, preset: AnyPreset,
                  groups: list[list[tuple[list[StageKey], Upstream]]], jobs: int, report: Report | None,
                  batch: bool, allow_flat_potential: bool) -> None:
    """Groups of seeds in worker processes; this process writes each stage as its result arrives."""
    started = [key.id for group in groups for keys, _ in group for key in keys]
    for group in groups:
        for keys, _ in group:
            for key in keys:
                _start(store, key)
    context = multiprocessing.get_context("spawn")  # fork and torch's threads do not mix
    manager = SyncManager(ctx=context)
    manager.start(_ignore_interrupts)  # Ctrl-C is this process's to handle: it stops the workers itself
    pool = ProcessPoolExecutor(max_workers=jobs, mp_context=context, initializer=_ignore_interrupts)
    messages = manager.Queue()
    error: BaseException | None = None
    try:
        with store.beating(started):
            futures = {pool.submit(seed_job, group, method_name, preset, messages, CODE_VERSION, batch,
                                   allow_flat_potential): group for group in groups}
            pending = set(futures)
            while pending:
                completed, pending = wait(pending, timeout=0.2, return_when=FIRST_COMPLETED)
                _drain(messages, store, report)
                for future in completed:
                    raised = future.exception()
                    if raised is not None:
                        _drain(messages, store, report)  # what the worker finished before it failed
                        _stopped(store, [key.id for keys, _ in futures[future] for key in keys], raised)
                        error = error or raised
            _drain(messages, store, report)
    except BaseException as stop:  # Ctrl-C: stop the workers now, keep what finished
        _drain(messages, store, report)
        for process in list(getattr(pool, "_processes", {}).values()):  # no public API stops a busy worker
            process.terminate()
        pool.shutdown(wait=False, cancel_futures=True)
        manager.shutdown()
        _stopped(store, started, stop)
        raise
    pool.shutdown()
    manager.shutdown()
    if error is not None:
        raise error


def _ignore_interrupts() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _drain(messages, store: RunStore, report: Report | None) -> None:
    """Handle what the workers sent: progress for the bars, finished stages for the store."""
    while True:
        try:
            message = messages.get_nowait()
        except (queue_module.Empty, OSError, EOFError):  # empty, or the manager gone after Ctrl-C
            return
        if message[0] == "result":
            write_result(store, message[1], message[2])
        elif report:
            report(*message[1:])
