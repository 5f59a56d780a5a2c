"""TensorBoard logs of training stages (``train --tensorboard DIR``, ``sweep --tensorboard DIR``): the
scalars stable-baselines3 and CleanRL write, one TensorBoard run per training stage, against environment
steps.

=========================  ==========================================================================
tag                        value, at the environment steps done when the episode ended
=========================  ==========================================================================
``charts/episodic_return`` the episode's return on the task (unshaped)
``charts/shaped_return``   the return the learner saw, where it differs (a shaped run's)
``charts/episodic_length`` its environment steps
``charts/SPS``             environment steps per second of training so far
``charts/epsilon``         the exploration rate
``losses/td_loss``         the mean TD (Huber) loss of the episode's updates
``charts/eval_return``     the mean greedy evaluation return, where one ran
=========================  ==========================================================================

World Models' runs log per generation instead: ``charts/generation_best``, ``charts/generation_mean`` and
``charts/generation_cma_mean`` (the CMA mean's score) at the generation's cumulative environment steps.

A run's folder is ``<method>-<env>-seed<seed>-<id prefix>`` (``upsa-MountainCar-seed0-3fa2b1c0``); a stage
logged again (``--force``) replaces its event files.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import numpy as np

from abshape_cli.errors import AbshapeError
from abshape_cli.pipeline.records import StageKey, StageResult
from abshape_cli.store import env_name

PER_EPISODE = {"return": "charts/episodic_return", "learner_return": "charts/shaped_return",
               "length": "charts/episodic_length", "epsilon": "charts/epsilon", "td_loss": "losses/td_loss",
               "eval_return": "charts/eval_return"}
"""A training's per-episode metric → its TensorBoard tag (``charts/SPS`` is computed)."""
PER_GENERATION = {"generation_best": "charts/generation_best", "generation_mean": "charts/generation_mean",
                  "generation_cma_mean": "charts/generation_cma_mean"}


def run_folder(stage_id: str, config: dict) -> str:
    """A training stage's TensorBoard run: its method, environment, seed and id prefix."""
    return f"{config['method']}-{env_name(config['env'])}-seed{config.get('seed', 0)}-{stage_id[:8]}"


def columns(rows: Iterable[dict]) -> dict[str, np.ndarray]:
    """Long-format metric rows (``step``, ``key``, ``value``; None for a missing value) → one float column per
    key, nan where a step has none."""
    rows = list(rows)
    steps = 1 + max((int(r["step"]) for r in rows), default=-1)
    out: dict[str, np.ndarray] = {}
    for r in rows:
        column = out.setdefault(r["key"], np.full(steps, np.nan))
        column[int(r["step"])] = np.nan if r["value"] is None else float(r["value"])
    return out


def scalars(metrics: dict[str, np.ndarray]) -> list[tuple[str, float, int]]:
    """(tag, value, environment step) of every scalar a training's metrics give (see the module's table)."""
    out: list[tuple[str, float, int]] = []
    if "generation_env_steps" in metrics:  # World Models: a point per generation
        steps = metrics["generation_env_steps"]
        for key, tag in PER_GENERATION.items():
            for value, step in zip(metrics.get(key, []), steps):
                if np.isfinite(value) and np.isfinite(step):
                    out.append((tag, float(value), int(step)))
        return out
    if "return" not in metrics:
        return out
    if "env_steps" in metrics:
        steps = metrics["env_steps"]
    else:
        steps = np.cumsum(np.nan_to_num(metrics.get("length", np.ones(len(metrics["return"])))))
    shaped = "learner_return" in metrics and not np.allclose(metrics["learner_return"], metrics["return"],
                                                              equal_nan=True)
    for key, tag in PER_EPISODE.items():
        if key not in metrics or (key == "learner_return" and not shaped):
            continue
        out += [(tag, float(v), int(s)) for v, s in zip(metrics[key], steps) if np.isfinite(v) and np.isfinite(s)]
    if "time_s" in metrics:
        out += [("charts/SPS", float(s / t), int(s)) for s, t in zip(steps, metrics["time_s"])
                if np.isfinite(t) and t > 0 and np.isfinite(s)]
    return out


def write_run(folder: Path, stage_id: str, config: dict, rows: Iterable[dict]) -> Path:
    """Write a training stage's scalars (from its long-format metric rows) as the TensorBoard run
    :func:`run_folder` under ``folder``; returns the run's folder."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # requests.check_tensorboard said so before anything ran
        raise AbshapeError(f"--tensorboard {folder} needs the tensorboard package: "
                           "pip install 'abshape[tensorboard]'") from None
    run = folder / run_folder(stage_id, config)
    for old in run.glob("events.out.tfevents.*"):
        old.unlink()
    writer = SummaryWriter(log_dir=str(run))
    try:
        for tag, value, step in scalars(columns(rows)):
            writer.add_scalar(tag, value, global_step=step)
    finally:
        writer.close()
    return run


class TensorBoardLog:
    """``(key, result)`` after each stage is written (:func:`abshape_cli.pipeline.writing.observing`): a
    training stage's TensorBoard run under ``folder``; other kinds are left out."""

    def __init__(self, folder: Path):
        self.folder = folder
        self.written: set[str] = set()

    def __call__(self, key: StageKey, result: StageResult) -> None:
        if key.kind != "train":
            return
        write_run(self.folder, key.id, key.config, result.metrics)
        self.written.add(key.id)

    def stored(self, store, stage_ids: Iterable[str]) -> None:
        """Log the training stages of ``stage_ids`` not written in this command (reused ones) from the store."""
        for sid in stage_ids:
            if sid in self.written:
                continue
            stage = store.get(sid)
            if stage["kind"] == "train" and stage["status"] == "done":
                write_run(self.folder, sid, stage["config"], store.metrics(sid))
                self.written.add(sid)
