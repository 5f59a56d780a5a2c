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
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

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
    load_npz,
    run_chain,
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

def check_chain(keys: list[StageKey], method_name: str, preset: AnyPreset, upstream: Upstream) -> None:
    """Refuse, before anything is written, an input that one of ``keys`` would fail on."""
    for key in keys:
        if key.name == "train":
            method(method_name).recipe(preset.env).check(preset)
        else:
            STAGES[key.name].check(preset, upstream)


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
        store.fail(key.id, f"{type(error).__name__}: {error}")
        raise
    return {**store.get(key.id), "reused": False}


# -- training: a method's whole chain per seed ---------------------------------------------------------

def chain(method_name: str, preset: AnyPreset, seed: int, inputs: tuple[str, ...] = ()) -> list[StageKey]:
    """The stages one seed's training consists of, upstream first; ``inputs`` are the full ids of the
    stored stages the method reads (its first stage's parents)."""
    recipe = method(method_name).recipe(preset.env)
    keys, parents = [], inputs
    for name in recipe.upstream(preset):
        stage = STAGES[name]
        keys.append(StageKey(name, stage.kind, stage.config(preset, seed), parents, seed))
        parents = (keys[-1].id,)
    return [*keys, StageKey("train", "train", train_config(method_name, preset, seed), parents, seed)]


def _plan(store: RunStore, keys: list[StageKey], upstream: Upstream, force: bool) -> tuple[list[StageKey], Upstream]:
    """The stages of ``keys`` still to compute, and ``upstream`` with the deepest finished one loaded."""
    done = [store.find_done(k.kind, k.config, k.parents) is not None for k in keys]
    if done[-1] and not force:
        return [], upstream
    last_done = max((i for i, d in enumerate(done[:-1]) if d), default=-1)
    if last_done >= 0:
        _, upstream = load(store, keys[last_done].id, keys[last_done].kind, upstream)
    return keys[last_done + 1:], upstream


def train_stage(store: RunStore, method_name: str, preset: AnyPreset, seeds: list[int], *,
                inputs: dict[str, str] | None = None, jobs: int = 1, force: bool = False,
                report: Report | None = None) -> list[dict]:
    """Train ``method_name`` for each seed, running (or reusing) the upstream stages it needs.
    ``inputs`` names the stored stages the method reads (``{"vae": id}``)."""
    recipe = method(method_name).recipe(preset.env)
    preset = resolve_device(preset)
    given = inputs or {}
    upstream, input_ids = Upstream(), []
    for name in recipe.inputs:  # may raise, writes nothing
        if given.get(name) is None:
            raise AbshapeError(f"--method {method_name} needs --{name} ID ({INPUTS[name]})")
        stage_id, upstream = load(store, given[name], name, upstream)
        input_ids.append(stage_id)
    chains = {seed: chain(method_name, preset, seed, tuple(input_ids)) for seed in seeds}
    plans = {seed: _plan(store, chains[seed], upstream, force) for seed in seeds}  # loads: may raise, writes nothing
    for keys, loaded in plans.values():
        check_chain(keys, method_name, preset, loaded)
    to_run = {seed: plan for seed, plan in plans.items() if plan[0]}
    for keys, _ in to_run.values():
        for key in keys:
            _start(store, key)

    def failed(seed: int, error: BaseException) -> None:
        for key in to_run[seed][0]:
            if store.get(key.id)["status"] != "done":
                store.fail(key.id, f"{type(error).__name__}: {error}")

    with store.beating([key.id for keys, _ in to_run.values() for key in keys]):
        if jobs <= 1 or len(to_run) <= 1:
            for seed, (keys, loaded) in to_run.items():
                try:
                    run_chain(keys, method_name, preset, loaded, report,
                              on_result=lambda key, result: write_result(store, key, result))
                except BaseException as error:
                    failed(seed, error)
                    raise
        else:
            _run_parallel(store, method_name, preset, to_run, jobs, report, failed)

    return [{**store.get(chains[seed][-1].id), "reused": seed not in to_run} for seed in seeds]


def seed_job(keys: list[StageKey], method_name: str, preset: AnyPreset, upstream: Upstream, progress,
             code_version: str) -> list[tuple[StageKey, StageResult]]:
    """A worker's share: one seed's remaining stages, computed without the store. ``progress`` is a
    queue; ``code_version`` is the coordinator's: a worker started after abshape's source changed must
    not store under old ids."""
    if code_version != CODE_VERSION:
        raise AbshapeError("abshape's source changed while this command was running; run it again")

    def report(label: str, done: int, total: int) -> None:
        progress.put_nowait((label, done, total))

    return run_chain(keys, method_name, preset, upstream, report)


def _run_parallel(store: RunStore, method_name: str, preset: AnyPreset, to_run: dict, jobs: int,
                  report: Report | None, failed) -> None:
    context = multiprocessing.get_context("spawn")  # fork and torch's threads do not mix
    with context.Manager() as manager, ProcessPoolExecutor(max_workers=jobs, mp_context=context) as pool:
        progress = manager.Queue()
        futures = {pool.submit(seed_job, keys, method_name, preset, loaded, progress, CODE_VERSION): seed
                   for seed, (keys, loaded) in to_run.items()}
        error: BaseException | None = None
        pending = set(futures)
        while pending:
            completed, pending = wait(pending, timeout=0.2, return_when=FIRST_COMPLETED)
            _drain(progress, report)
            for future in completed:
                seed = futures[future]
                if future.exception() is not None:
                    failed(seed, future.exception())
                    error = error or future.exception()
                else:
                    for key, result in future.result():
                        write_result(store, key, result)
        _drain(progress, report)
        if error is not None:
            raise error


def _drain(progress, report: Report | None) -> None:
    while True:
        try:
            message = progress.get_nowait()
        except queue_module.Empty:
            return
        if report:
            report(*message)
