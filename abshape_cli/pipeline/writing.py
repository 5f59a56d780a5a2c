"""Writing stages to the run store: recorded ``running`` as they start, ``done`` with their results the
moment they finish, ``failed`` or ``interrupted`` when they stop; training checkpoints kept beside them.
Only the coordinating process (the driver) calls these."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager

from abshape_cli.agents.checkpoint import Checkpoint, decode
from abshape_cli.pipeline.compute import Checkpoints
from abshape_cli.pipeline.records import StageKey, StageResult
from registry import RunStore


def write_result(store: RunStore, key: StageKey, result: StageResult) -> None:
    """Store a computed stage (already :func:`start`-ed under ``key``) and mark it done."""
    for name, data in result.artifacts.items():
        store.put_artifact(key.id, name, data)
    store.add_metrics(key.id, result.metrics)
    store.finish(key.id, summary=result.summary, duration_s=result.duration_s, computed_on=result.computed_on)
    for observer in _OBSERVERS:
        observer(key, result)


_OBSERVERS: list[Callable[[StageKey, StageResult], None]] = []


@contextmanager
def observing(observer: Callable[[StageKey, StageResult], None] | None) -> Iterator[None]:
    """Within the block, ``observer(key, result)`` after each stage :func:`write_result` stores (a
    command's TensorBoard log); None: nothing."""
    if observer is None:
        yield
        return
    _OBSERVERS.append(observer)
    try:
        yield
    finally:
        _OBSERVERS.remove(observer)


def start(store: RunStore, key: StageKey, force: bool = False) -> str:
    """Record ``key`` running; ``force`` (compute it again) drops the checkpoint a new attempt would
    otherwise continue from."""
    if force:
        store.drop_checkpoint(key.id)
    return store.start(key.kind, key.config, key.parents, seed=key.seed)


def checkpoint_state(data: bytes | None, key: StageKey) -> dict | None:
    """A stored checkpoint's state, or None where the stage has none yet."""
    return decode(data, f"the checkpoint of stage {key.id}") if data else None


def store_checkpoints(store: RunStore, every_s: float) -> Checkpoints:
    """Training checkpoints kept in the run store: a stage continues from its last one, and saves a new one
    at the first episode end after every ``every_s`` seconds (:mod:`abshape_cli.agents.checkpoint`)."""
    def of(key: StageKey) -> Checkpoint:
        return Checkpoint(checkpoint_state(store.checkpoint(key.id), key),
                          lambda data, progress: store.put_checkpoint(key.id, data, progress), every_s)
    return of


def stopped(store: RunStore, stage_ids: list[str], error: BaseException) -> None:
    """Mark the stages that had not finished: ``interrupted`` after Ctrl-C (a rerun continues), else ``failed``."""
    interrupted = isinstance(error, KeyboardInterrupt)
    started = {stage["id"]: stage["status"] for stage in store.stages() if stage["id"] in set(stage_ids)}
    for sid, status in started.items():  # stages the chain never reached were never recorded
        if status in ("running", "stale"):
            store.fail(sid, "interrupted by the user" if interrupted else f"{type(error).__name__}: {error}",
                       status="interrupted" if interrupted else "failed")
