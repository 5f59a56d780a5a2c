"""The stages layer: ties the pure computations of :mod:`abshape_cli.pipeline` to the run store.

Each public function validates its inputs and loads (checksum-verified) upstream artifacts *before* it
writes anything, so a user's mistake leaves the store unchanged. A stage's identity
(:class:`~abshape_cli.pipeline.StageKey`: kind, configuration, parents) is built here, once; a finished
stage with the same id (and code version) is reused unless ``force``. With ``jobs > 1`` seeds run in
worker processes; only this, the coordinating process, writes to the store. Reading results for plots
and exports is :mod:`abshape_cli.results`.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import io
import itertools
import json
from collections.abc import Callable
from typing import NamedTuple

import torch

from abshape_cli import CODE_VERSION, executors
from abshape_cli.abstraction.amdp import AMDP
from abshape_cli.abstraction.exploration import Exploration
from abshape_cli.abstraction.knowledge_amdp import RegionPartition
from abshape_cli.abstraction.partition import UniformPartition
from abshape_cli.abstraction.vae import pick_device
from abshape_cli.agents.checkpoint import Checkpoint, decode
from abshape_cli.config import AnyPreset, SolveConfig, apply_settings, override
from abshape_cli.errors import AbshapeError
from abshape_cli.methods import method, train_config
from abshape_cli.pipeline import (
    DRIVER_TRAIN,
    STAGES,
    AbstractAgent,
    Abstraction,
    BuiltAMDP,
    Checkpoints,
    Explored,
    LatentModel,
    MemoryModel,
    Part,
    Report,
    RolloutSteps,
    StageKey,
    StageResult,
    Upstream,
    batch_key,
    compute,
    flat_potential,
    load_npz,
    run_chain,
    run_seeds,
)
from abshape_cli.store import done_stage, env_name
from registry import RunStore

CHECKPOINT_EVERY_S = 60.0
"""Our choice: a training stage interrupted loses at most about a minute (and an episode) of work."""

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
        rollouts = load_npz(store.read_artifact(sid, "frames.npz"), f"frames {sid}")
        steps = RolloutSteps(rollouts["episode"], rollouts["action"]) if "action" in rollouts else None
        return dataclasses.replace(upstream, frames=rollouts["frames"], rollout_steps=steps)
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


def _load_mdn_rnn(store: RunStore, stage: dict, upstream: Upstream) -> Upstream:
    """An MDN-RNN and the VAE whose latents it learnt (its parent): what World Models' controller reads."""
    upstream = _load_vae(store, done_stage(store, stage["parents"][0], "vae"), upstream)
    model = MemoryModel(stage["id"], torch_artifact(store, stage["id"], "mdn_rnn.pt"))
    return dataclasses.replace(upstream, mdn=model)


def _with_rollouts(store: RunStore, keys: list[StageKey], upstream: Upstream) -> Upstream:
    """The rollouts under a given or stored VAE, for an MDN-RNN still to train on them (World Models)."""
    if upstream.frames is not None or not any(key.name == "mdn-rnn" for key in keys) or upstream.vae is None:
        return upstream
    rollouts = done_stage(store, store.get(upstream.vae.stage_id)["parents"][0], "explore")
    return _load_explore(store, rollouts, upstream)


def _load_train(store: RunStore, stage: dict, upstream: Upstream) -> Upstream:
    agent = AbstractAgent(stage["id"], torch_artifact(store, stage["id"], "q_network.pt"))
    return dataclasses.replace(upstream, abstract_agent=agent)


LOADERS = {"explore": _load_explore, "amdp": _load_amdp, "solve": _load_solve, "vae": _load_vae,
           "mdn-rnn": _load_mdn_rnn, "train": _load_train}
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
    were solved under (``abstraction.solve``, ``abstraction.reward_mode``). Open the store for reading
    with :func:`abshape_cli.store.existing_store`, which never creates one."""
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
    store.finish(key.id, summary=result.summary, duration_s=result.duration_s, computed_on=result.computed_on)


def _start(store: RunStore, key: StageKey, force: bool = False) -> str:
    """Record ``key`` running; ``force`` (compute it again) drops the checkpoint a new attempt would
    otherwise continue from."""
    if force:
        store.drop_checkpoint(key.id)
    return store.start(key.kind, key.config, key.parents, seed=key.seed)


def _checkpoint_state(data: bytes | None, key: StageKey) -> dict | None:
    return decode(data, f"the checkpoint of stage {key.id}") if data else None


def store_checkpoints(store: RunStore, every_s: float) -> Checkpoints:
    """Training checkpoints kept in the run store: a stage continues from its last one, and saves a new one
    at the first episode end after every ``every_s`` seconds (:mod:`abshape_cli.agents.checkpoint`)."""
    def of(key: StageKey) -> Checkpoint:
        return Checkpoint(_checkpoint_state(store.checkpoint(key.id), key),
                          lambda data, progress: store.put_checkpoint(key.id, data, progress), every_s)
    return of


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
    config = stage.config(preset, 0 if seed is None else seed)
    key = StageKey(name, stage.kind, config, parents, config.get("seed"))
    found = store.find_done(key.kind, key.config, key.parents)
    if found and not force:
        store.verify(found)  # reused without being read: its files must still be whole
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


def check_stage(name: str, preset: AnyPreset) -> None:
    """The checks :func:`run_stage` makes of a stage that reads no stored stage (``explore``,
    ``knowledge-amdp``), without a store: the CLI makes them before it opens (and so creates) one."""
    STAGES[name].check(resolve_device(preset), Upstream())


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
        config = stage.config(preset, seed)  # a stage shared by the seeds (amdp, solve) records none
        keys.append(StageKey(name, stage.kind, config, parents, config.get("seed")))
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
        store.verify(keys[-1].id)  # reused without being read: its files must still be whole
        return [], upstream
    last_done = max((i for i, d in enumerate(done[:-1]) if d), default=-1)
    if last_done >= 0:
        _, upstream = load(store, keys[last_done].id, keys[last_done].kind, upstream)
    return keys[last_done + 1:], _with_rollouts(store, keys[last_done + 1:], upstream)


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


@dataclasses.dataclass
class Training:
    """One training request (a method, its configuration, its seeds), checked and planned against the
    store with nothing written: each seed's whole chain (``keys_of``) and what is left of it (``plans``:
    the stages still to compute and the :class:`Upstream` of the deepest finished one)."""

    method: str
    preset: AnyPreset
    seeds: list[int]
    keys_of: dict[int, list[StageKey]]
    upstream: Upstream
    """What every chain starts from: the stored inputs (``--vae``) and the stage given with ``after``."""
    plans: dict[int, tuple[list[StageKey], Upstream]]
    force: bool = False
    allow_flat_potential: bool = False
    checkpoint_every: float = CHECKPOINT_EVERY_S
    """Seconds between a training stage's checkpoints (at least; see :class:`Checkpoint`)."""
    tag: str = ""
    """What its progress bars begin with (a sweep's point: ``MountainCar shaping.omega=0.1``)."""

    @property
    def to_run(self) -> dict[int, tuple[list[StageKey], Upstream]]:
        return {seed: plan for seed, plan in self.plans.items() if plan[0]}

    def check(self, key: StageKey, loaded: Upstream) -> None:
        check_before(key, self.method, self.preset, loaded, self.allow_flat_potential)

    def replan(self, store: RunStore, seed: int) -> tuple[list[StageKey], Upstream]:
        """``seed``'s plan now: after stages another task of the session wrote, less of the chain is left."""
        return _plan(store, self.keys_of[seed], self.upstream, self.force)

    def records(self, store: RunStore, ran: set[int]) -> list[dict]:
        return [{**store.get(self.keys_of[seed][-1].id), "reused": seed not in ran} for seed in self.seeds]


def plan_training(store: RunStore, method_name: str, preset: AnyPreset, seeds: list[int], *,
                  inputs: dict[str, str | None] | None = None, after: tuple[str, str] | None = None,
                  force: bool = False, allow_flat_potential: bool = False) -> Training:
    """Check a training request and plan it (see :func:`train_stage`): loads the inputs and each seed's
    deepest finished stage, checks every stage left that can be checked now. May raise; writes nothing."""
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
    training = Training(method_name, preset, list(seeds), keys_of, upstream, plans, force, allow_flat_potential)
    for keys, loaded in plans.values():  # what can be checked before anything runs (again as each stage starts)
        for key in keys:
            training.check(key, loaded)
    return training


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
    training.checkpoint_every = checkpoint_every
    method_name, preset, to_run = training.method, training.preset, training.to_run

    def before(key: StageKey, loaded: Upstream) -> None:
        training.check(key, loaded)
        _start(store, key, force)

    chains = list(to_run.values())
    if method(method_name).recipe(preset.env).train in DRIVER_TRAIN:
        drive(store, training, choice, jobs, report)
    elif choice.name == "local" and ((jobs or 1) <= 1 or len(chains) <= 1):
        started = [key.id for keys, _ in chains for key in keys]
        try:
            with store.beating(started):
                run_seeds([Part(chains, method_name, preset, report, before)], batch=batch_seeds,
                          on_result=lambda key, result: write_result(store, key, result),
                          checkpoints=store_checkpoints(store, checkpoint_every))
        except BaseException as error:
            _stopped(store, started, error)
            raise
    else:
        run_session(store, [training], choice, jobs, report=report, batch=batch_seeds)
    return training.records(store, set(to_run))


class Share(NamedTuple):
    """A training request's share of a task: some of its seeds' remaining stages (picklable: it travels to
    the worker)."""

    chains: list[tuple[list[StageKey], Upstream]]
    method: str
    preset: AnyPreset
    allow_flat_potential: bool
    tag: str
    """What its progress bars begin with (:attr:`Training.tag`)."""


def seed_job(messages, shares: list[Share], code_version: str, batch: bool, threads: int = 1,
             saved: dict[str, bytes] | None = None, checkpoint_every: float = CHECKPOINT_EVERY_S) -> None:
    """A task (:mod:`abshape_cli.executors`): some seeds' remaining stages, of one training request or of
    several that share a batch (:func:`~abshape_cli.pipeline.batch_key`; trained together when ``batch``),
    computed without the store, on ``threads`` torch threads. Progress (every 1 %, the same messages on
    every run: Ray replays a retried task's stream), each training checkpoint and each finished stage's
    result go to the driver through ``messages`` as they happen; ``saved`` holds the checkpoints (by stage
    id) the trainings continue from. ``code_version`` is the driver's: a worker started after abshape's
    source changed must not store under old ids."""
    if code_version != CODE_VERSION:
        raise AbshapeError("abshape's source changed while this command was running (or a worker runs other code "
                           "than the driver); run it again")
    torch.set_num_threads(threads)

    def reporter(tag: str) -> Report:
        def report(label: str, done: int, total: int) -> None:
            if done == total or done % max(1, total // 100) == 0:
                messages.put_nowait(("progress", f"{tag}: {label}" if tag else label, done, total))
        return report

    def checker(share: Share) -> Callable[[StageKey, Upstream], None]:
        return lambda key, loaded: check_before(key, share.method, share.preset, loaded, share.allow_flat_potential)

    def checkpoints(key: StageKey) -> Checkpoint:
        return Checkpoint(_checkpoint_state((saved or {}).get(key.id), key),
                          lambda data, progress: messages.put(("checkpoint", key, data, progress)), checkpoint_every)

    run_seeds([Part(share.chains, share.method, share.preset, reporter(share.tag), checker(share)) for share in shares],
              batch=batch, on_result=lambda key, result: messages.put(("result", key, result)),
              checkpoints=checkpoints)


def drive(store: RunStore, training: Training, choice: executors.Choice, jobs: int | None,
          report: Report | None) -> None:
    """A training that is a loop over many small tasks (:data:`~abshape_cli.pipeline.DRIVER_TRAIN`: World
    Models' CMA-ES, whose tasks are episodes): every seed's chain runs here, in the driver, one seed after
    another, and the training's tasks go to the executor (``jobs`` at once) through a
    :class:`~abshape_cli.executors.TaskMap`. Only this process writes the store, as everywhere."""
    preset, name = training.preset, training.method
    train = DRIVER_TRAIN[method(name).recipe(preset.env).train]
    tasks = executors.TaskMap(lambda: choice.start(jobs), train.failed, task_timeout_s=train.task_timeout_s(preset))
    chains = list(training.to_run.values())
    started = [key.id for keys, _ in chains for key in keys]

    def before(key: StageKey, loaded: Upstream) -> None:
        training.check(key, loaded)
        _start(store, key, training.force)

    checkpoints = store_checkpoints(store, training.checkpoint_every)
    try:
        with store.beating(started):
            for keys, upstream in chains:
                loaded = run_chain(keys[:-1], name, preset, upstream, report, before=before,
                                   on_result=lambda key, result: write_result(store, key, result))
                before(keys[-1], loaded)
                seed = keys[-1].seed if keys[-1].seed is not None else 0
                result = train.train(preset, seed, loaded, report, checkpoints(keys[-1]), map_fn=tasks)
                write_result(store, keys[-1], result)
        tasks.close()
    except BaseException as error:
        tasks.close(stop=True)
        _stopped(store, started, error)
        raise


# -- the driver: one executor session, any number of training requests ---------------------------------

@dataclasses.dataclass(eq=False)
class _Task:
    """Some seeds of one training, or of several whose seeds share a batch, run as one executor task; its
    stages are the session's (claimed) until their results are written."""

    seeds: list[tuple[Training, tuple[list[StageKey], Upstream]]]
    """Each seed's training and what is left of its chain."""
    beat: contextlib.ExitStack = dataclasses.field(default_factory=contextlib.ExitStack)

    @property
    def keys(self) -> list[StageKey]:
        return [key for _, (keys, _) in self.seeds for key in keys]

    def shares(self) -> list[tuple[Training, Share]]:
        """The task's seeds by training, in order (a task deals its trainings' seeds in turn)."""
        shares = []
        for _, group in itertools.groupby(self.seeds, key=lambda seed: id(seed[0])):
            seeds = list(group)
            training = seeds[0][0]
            shares.append((training, Share([chain for _, chain in seeds], training.method, training.preset,
                                           training.allow_flat_potential, training.tag)))
        return shares


def run_session(store: RunStore, trainings: list[Training], choice: executors.Choice, jobs: int | None, *,
                report: Report | None = None, batch: bool = True, overall: str | None = None) -> set[str]:
    """Compute what is left of ``trainings`` on one executor session (started here, only if anything is
    left) and return the ids of the stages it computed. This process is the single writer: each stage is
    recorded ``running`` when its task is handed to the executor and ``done`` when its result has arrived
    whole. ``overall``: the label of a progress bar over every stage of the session."""
    if not any(training.to_run for training in trainings):
        return set()
    session = _Session(store, trainings, choice.start(jobs), batch, report, overall)
    session.run()
    return session.written


class _Session:
    """The driver loop every executor shares. It forms tasks (a training's ready seeds in at most
    ``slots`` batches), hands them to the executor as slots free up, writes each result as it arrives,
    and marks a failed task's unfinished stages failed (or, after Ctrl-C, every running one interrupted).

    A stage is computed once per session: a seed whose chain meets a stage another task is computing
    (the same exploration under two ω, one AMDP for every Q(λ) seed) waits until it is written, and is
    then planned again from the store; a training's waiting seeds go together, so they still batch."""

    def __init__(self, store: RunStore, trainings: list[Training], executor: executors.Executor, batch: bool,
                 report: Report | None, overall: str | None) -> None:
        self.store, self.trainings, self.executor, self.batch = store, trainings, executor, batch
        self.report, self.overall = report, overall
        self.waiting = {i: list(training.to_run) for i, training in enumerate(trainings)}
        self.fresh = set(range(len(trainings)))  # planned just now: valid through the first scheduling pass
        self.claimed: set[str] = set()  # the stages a task is computing, until their results are written
        self.failed: set[str] = set()
        self.formed: collections.deque[_Task] = collections.deque()
        self.running: dict[int, _Task] = {}
        self.started: list[str] = []
        self.written: set[str] = set()
        self.errors: list[BaseException] = []
        self.total = len({key.id for t in trainings for keys, _ in t.to_run.values() for key in keys})

    def run(self) -> None:
        try:
            self._schedule()
            while self.running:
                self.executor.poll(self._on_message, self._on_done, 0.2)
                self._schedule()
        except BaseException as stop:  # Ctrl-C: stop the tasks now, keep what finished
            try:
                self.executor.stop(self._on_message)
            finally:
                for task in self.running.values():
                    task.beat.close()
                _stopped(self.store, self.started, stop)
            raise
        self.executor.close()
        if any(self.waiting.values()):  # every claim is released when its task ends, so none can wait
            raise RuntimeError(f"seeds left unscheduled: {self.waiting}")
        if self.errors:
            raise self.errors[0]

    def _schedule(self) -> None:
        ready: list[tuple[Training, tuple[list[StageKey], Upstream]]] = []
        for i, training in enumerate(self.trainings):
            seeds = self.waiting[i]
            if seeds and not any(key.id in self.claimed for seed in seeds for key in training.keys_of[seed]):
                ready += [(training, chain) for chain in self._ready(i, training, seeds)]
        self.fresh.clear()  # the store changes from now on: a seed's plan is made again when it is formed
        self._form(ready)
        while self.formed and len(self.running) < self.executor.slots:
            self._submit(self.formed.popleft())

    def _ready(self, i: int, training: Training, seeds: list[int]) -> list[tuple[list[StageKey], Upstream]]:
        """The seeds of training ``i`` that can start now, their stages claimed; the rest wait."""
        ready: list[tuple[list[StageKey], Upstream]] = []
        later: list[int] = []
        claims: set[str] = set()
        for seed in seeds:
            if any(key.id in self.failed for key in training.keys_of[seed]):
                continue  # a stage it reads failed: that error is reported, the seed is not run
            keys, loaded = training.plans[seed] if i in self.fresh else training.replan(self.store, seed)
            ids = {key.id for key in keys}
            if ids & claims:  # shares a stage with a seed formed just now (one AMDP for every Q(λ) seed)
                later.append(seed)
                continue
            if keys:
                try:
                    for key in keys:
                        training.check(key, loaded)
                except AbshapeError as error:
                    self.errors.append(error)
                    continue
                claims |= ids
                ready.append((keys, loaded))
        self.waiting[i] = later
        self.claimed |= claims  # the next training sees them: a stage it shares waits for this one's task
        return ready

    def _form(self, ready: list[tuple[Training, tuple[list[StageKey], Upstream]]]) -> None:
        """Tasks of the seeds ready now. With ``batch``, the seeds of every training with one
        :func:`~abshape_cli.pipeline.batch_key` (dqn, mrl and upsa on one task and DQN configuration) are
        dealt into at most ``slots`` batches, and so are each other training's; else a task per seed."""
        if not self.batch:
            self.formed.extend(_Task([seed]) for seed in ready)
            return
        groups: dict[object, list[tuple[Training, tuple[list[StageKey], Upstream]]]] = {}
        for training, chain in ready:
            key = batch_key(training.method, training.preset)
            groups.setdefault(key if key is not None else id(training), []).append((training, chain))
        for group in groups.values():
            n = min(self.executor.slots, len(group))
            self.formed.extend(_Task(group[j::n]) for j in range(n))

    def _submit(self, task: _Task) -> None:
        ids = [key.id for key in task.keys]
        for training, (keys, _) in task.seeds:
            for key in keys:
                _start(self.store, key, training.force)
        self.started += ids
        task.beat.enter_context(self.store.beating(ids))
        saved = {key.id: data for key in task.keys if key.name == "train"
                 and (data := self.store.checkpoint(key.id)) is not None}
        shares = task.shares()
        first = shares[0][0]
        needs = executors.resources(first.method, first.preset)  # one batch key: one kind of task
        args = ([share for _, share in shares], CODE_VERSION, self.batch, needs.threads, saved, first.checkpoint_every)
        self.running[self.executor.submit(seed_job, args, needs)] = task

    def _on_message(self, message: tuple) -> None:
        if message[0] == "result":
            key, result = message[1], message[2]
            if key.id in self.written:  # a retried task's replay
                return
            write_result(self.store, key, result)
            self.written.add(key.id)
            self.claimed.discard(key.id)
            if self.report and self.overall:
                self.report(self.overall, len(self.written), self.total)
        elif message[0] == "checkpoint":
            key, data, progress = message[1:]
            if key.id not in self.written:
                self.store.put_checkpoint(key.id, data, progress)
        elif self.report:
            self.report(*message[1:])

    def _on_done(self, handle: int, error: BaseException | None) -> None:
        task = self.running.pop(handle)
        task.beat.close()
        unfinished = [key.id for key in task.keys if key.id not in self.written]
        for sid in unfinished:
            self.claimed.discard(sid)
        if unfinished and error is None:
            error = RuntimeError(f"a task ended without computing stages {', '.join(unfinished)}")
        if error is not None:
            _stopped(self.store, unfinished, error)
            self.failed.update(unfinished)
            self.errors.append(error)


# -- sweeps: methods × configurations × seeds --------------------------------------------------------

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
    trainings = [plan_training(store, point.method, point.preset, seeds, inputs=inputs,
                               allow_flat_potential=allow_flat_potential) for point in points]
    for training in trainings:
        training.checkpoint_every = checkpoint_every
    envs = {point.preset.env for point in points}
    for point, training in zip(points, trainings):  # a bar per stage: "Catcher shaping.omega=0.1: upsa seed 0"
        where = [env_name(point.preset.env)] if len(envs) > 1 else []
        training.tag = " ".join([*where, *(f"{key}={value}" for key, value in point.grid.items())])
    if dry_run:
        return _dry_run(points, trainings)
    total = len({key.id for t in trainings for keys, _ in t.to_run.values() for key in keys})
    computed = run_session(store, trainings, choice, jobs, report=report, batch=batch_seeds,
                           overall=f"sweep: {total} stages")
    records = []
    for point, training in zip(points, trainings):
        for seed in seeds:
            stages = [{"id": key.id, "kind": key.kind, "status": store.get(key.id)["status"],
                       "reused": key.id not in computed} for key in training.keys_of[seed]]
            records.append({**_entry(point, seed), **stages[-1], "stages": stages})
    return records


def _entry(point: SweepPoint, seed: int) -> dict:
    return {"method": point.method, "env": point.preset.env, "grid": point.grid, "seed": seed}


def _dry_run(points: list[SweepPoint], trainings: list[Training]) -> list[dict]:
    records, seen = [], set()
    for point, training in zip(points, trainings):
        for seed in training.seeds:
            left = {key.id for key in training.plans[seed][0]}
            stages = []
            for key in training.keys_of[seed]:
                action = "reuse" if key.id not in left else "shared" if key.id in seen else "run"
                seen.add(key.id)
                stages.append({"id": key.id, "kind": key.kind, "action": action})
            records.append({**_entry(point, seed), **stages[-1], "stages": stages})
    return records
