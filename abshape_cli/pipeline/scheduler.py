"""The driver: one executor session for any number of training requests, the task a worker runs, and
the loop of a training that runs in the driver.

Only this process writes the run store. Each stage is recorded ``running`` when its task is handed to
the executor and ``done`` when its whole result has arrived; a task's progress, checkpoints and results
come back as messages (:mod:`abshape_cli.executors`).
"""

from __future__ import annotations

import collections
import contextlib

import torch

from abshape_cli import CODE_VERSION, executors
from abshape_cli.agents.checkpoint import Checkpoint
from abshape_cli.errors import AbshapeError
from abshape_cli.methods import method, resolve
from abshape_cli.pipeline.compute import run_chain, run_seeds
from abshape_cli.pipeline.planning import Training, check_stage
from abshape_cli.pipeline.records import Report, SeedRun, StageKey
from abshape_cli.pipeline.training import batch_key
from abshape_cli.pipeline.writing import checkpoint_state, start, stopped, store_checkpoints, write_result
from registry import RunStore

CHECKPOINT_EVERY_S = 60.0
"""Our choice: a training stage interrupted loses at most about a minute (and an episode) of work."""

Task = list[tuple[Training, SeedRun]]
"""Some seeds of one training, or of several whose seeds share a batch, run as one executor task."""


def resources(run: SeedRun) -> executors.Resources:
    """A task of ``run``'s method: one CPU (the agents are single-threaded; several seeds of one task train
    batched on it), and a GPU where the method learns on ``preset.device`` and that is ``cuda``."""
    on_cuda = str(getattr(run.preset, "device", "cpu")).startswith("cuda")
    return executors.Resources(1.0, 1.0 if method(run.method).recipe(run.preset.env).gpu and on_cuda else 0.0)


def seed_job(messages, runs: list[SeedRun], code_version: str, batch: bool, threads: int = 1,
             saved: dict[str, bytes] | None = None, checkpoint_every: float = CHECKPOINT_EVERY_S) -> None:
    """A task (:mod:`abshape_cli.executors`): some seeds' remaining stages, of one training request or of
    several that share a batch (trained together when ``batch``), computed without the store, on
    ``threads`` torch threads. Progress (every 1 %, the same messages on every run: Ray replays a retried
    task's stream), each training checkpoint and each finished stage's result go to the driver through
    ``messages`` as they happen; ``saved`` holds the checkpoints (by stage id) the trainings continue from.
    ``code_version`` is the driver's: a worker started after abshape's source changed must not store under
    old ids."""
    if code_version != CODE_VERSION:
        raise AbshapeError("abshape's source changed while this command was running (or a worker runs other code "
                           "than the driver); run it again")
    torch.set_num_threads(threads)

    def report(label: str, done: int, total: int) -> None:
        if done == total or done % max(1, total // 100) == 0:
            messages.put_nowait(("progress", label, done, total))

    def checkpoints(key: StageKey) -> Checkpoint:
        return Checkpoint(checkpoint_state((saved or {}).get(key.id), key),
                          lambda data, progress: messages.put(("checkpoint", key, data, progress)), checkpoint_every)

    run_seeds(runs, batch=batch, report=report, before=check_stage,
              on_result=lambda key, result: messages.put(("result", key, result)), checkpoints=checkpoints)


def run_in_driver(store: RunStore, training: Training, choice: executors.Choice, jobs: int | None,
                  report: Report | None, checkpoint_every: float) -> None:
    """A training that is a loop over many small tasks (:attr:`~abshape_cli.methods.Recipe.in_driver`: World
    Models' CMA-ES, whose tasks are episodes): every seed's chain runs here, one seed after another, and the
    training hands its tasks to the executor (``jobs`` at once) it is given as ``executor=``, a function
    that starts one."""
    runs = list(training.to_run.values())
    started = [key.id for run in runs for key in run.keys]

    def before(run: SeedRun, key: StageKey, loaded) -> None:
        check_stage(run, key, loaded)
        start(store, key, training.force)

    checkpoints = store_checkpoints(store, checkpoint_every)
    try:
        with store.beating(started):
            for run in runs:
                loaded = run_chain(run, run.keys[:-1], report, before=before,
                                   on_result=lambda key, result: write_result(store, key, result))
                train = run.keys[-1]
                before(run, train, loaded)
                trainer = resolve(method(run.method).recipe(run.preset.env).train)
                result = trainer(run.preset, run.seed, loaded, report, checkpoints(train),
                                 executor=lambda: choice.start(jobs))
                write_result(store, train, result)
    except BaseException as error:
        stopped(store, started, error)
        raise


def run_session(store: RunStore, trainings: list[Training], choice: executors.Choice, jobs: int | None, *,
                report: Report | None = None, batch: bool = True, overall: str | None = None,
                checkpoint_every: float = CHECKPOINT_EVERY_S) -> set[str]:
    """Compute what is left of ``trainings`` on one executor session (started here, only if anything is
    left) and return the ids of the stages it computed. ``overall``: the label of a progress bar over every
    stage of the session."""
    if not any(training.to_run for training in trainings):
        return set()
    session = _Session(store, trainings, choice.start(jobs), batch, report, overall, checkpoint_every)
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
                 report: Report | None, overall: str | None, checkpoint_every: float) -> None:
        self.store, self.trainings, self.executor, self.batch = store, trainings, executor, batch
        self.report, self.overall, self.checkpoint_every = report, overall, checkpoint_every
        self.waiting = {i: list(training.to_run) for i, training in enumerate(trainings)}
        self.fresh = set(range(len(trainings)))  # planned just now: valid through the first scheduling pass
        self.claimed: set[str] = set()  # the stages a task is computing, until their results are written
        self.failed: set[str] = set()
        self.formed: collections.deque[Task] = collections.deque()
        self.running: dict[int, tuple[Task, contextlib.ExitStack]] = {}
        self.started: list[str] = []
        self.written: set[str] = set()
        self.errors: list[BaseException] = []
        self.total = len({key.id for t in trainings for run in t.to_run.values() for key in run.keys})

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
                for _, beat in self.running.values():
                    beat.close()
                stopped(self.store, self.started, stop)
            raise
        self.executor.close()
        if any(self.waiting.values()):  # every claim is released when its task ends, so none can wait
            raise RuntimeError(f"seeds left unscheduled: {self.waiting}")
        if self.errors:
            raise self.errors[0]

    def _schedule(self) -> None:
        ready: Task = []
        for i, training in enumerate(self.trainings):
            seeds = self.waiting[i]
            if seeds and not any(key.id in self.claimed for seed in seeds for key in training.chains[seed].keys):
                ready += [(training, run) for run in self._ready(i, training, seeds)]
        self.fresh.clear()  # the store changes from now on: a seed's plan is made again when it is formed
        self._form(ready)
        while self.formed and len(self.running) < self.executor.slots:
            self._submit(self.formed.popleft())

    def _ready(self, i: int, training: Training, seeds: list[int]) -> list[SeedRun]:
        """The seeds of training ``i`` that can start now, their stages claimed; the rest wait."""
        ready: list[SeedRun] = []
        later: list[int] = []
        claims: set[str] = set()
        for seed in seeds:
            if any(key.id in self.failed for key in training.chains[seed].keys):
                continue  # a stage it reads failed: that error is reported, the seed is not run
            run = training.plans[seed] if i in self.fresh else training.replan(self.store, seed)
            ids = {key.id for key in run.keys}
            if ids & claims:  # shares a stage with a seed formed just now (one AMDP for every Q(λ) seed)
                later.append(seed)
                continue
            if run.keys:
                try:
                    for key in run.keys:
                        check_stage(run, key, run.upstream)
                except AbshapeError as error:
                    self.errors.append(error)
                    continue
                claims |= ids
                ready.append(run)
        self.waiting[i] = later
        self.claimed |= claims  # the next training sees them: a stage it shares waits for this one's task
        return ready

    def _form(self, ready: Task) -> None:
        """Tasks of the seeds ready now. With ``batch``, the seeds of every training with one
        :func:`~abshape_cli.pipeline.training.batch_key` (dqn, mrl and upsa on one task and DQN configuration)
        are dealt into at most ``slots`` batches, and so are each other training's; else a task per seed."""
        if not self.batch:
            self.formed.extend([seed] for seed in ready)
            return
        groups: dict[object, Task] = {}
        for training, run in ready:
            key = batch_key(run.method, run.preset)
            groups.setdefault(key if key is not None else id(training), []).append((training, run))
        for group in groups.values():
            n = min(self.executor.slots, len(group))
            self.formed.extend(group[j::n] for j in range(n))

    def _submit(self, task: Task) -> None:
        keys = [key for _, run in task for key in run.keys]
        for training, run in task:
            for key in run.keys:
                start(self.store, key, training.force)
        ids = [key.id for key in keys]
        self.started += ids
        beat = contextlib.ExitStack()
        beat.enter_context(self.store.beating(ids))
        saved = {key.id: data for key in keys if key.name == "train"
                 and (data := self.store.checkpoint(key.id)) is not None}
        runs = [run for _, run in task]
        needs = resources(runs[0])  # one batch key: one kind of task
        args = (runs, CODE_VERSION, self.batch, needs.threads, saved, self.checkpoint_every)
        self.running[self.executor.submit(seed_job, args, needs)] = (task, beat)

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
        task, beat = self.running.pop(handle)
        beat.close()
        unfinished = [key.id for _, run in task for key in run.keys if key.id not in self.written]
        for sid in unfinished:
            self.claimed.discard(sid)
        if unfinished and error is None:
            error = RuntimeError(f"a task ended without computing stages {', '.join(unfinished)}")
        if error is not None:
            stopped(self.store, unfinished, error)
            self.failed.update(unfinished)
            self.errors.append(error)
