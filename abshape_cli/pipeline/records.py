"""What the pipeline passes around, torch-free: a stage's identity, its computed result, what a finished
stage hands the next (:class:`Upstream`), and the one unit of work, :class:`SeedRun`.

A :class:`SeedRun` is one seed's remaining stages of one training request. The planner makes them
(:mod:`~abshape_cli.pipeline.planning`), the scheduler deals them into executor tasks
(:mod:`~abshape_cli.pipeline.scheduler`), a worker computes them (:mod:`~abshape_cli.pipeline.compute`)
and the batched trainer trains several of them at once (:mod:`~abshape_cli.pipeline.training`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from abshape_cli import CODE_VERSION
from abshape_cli.config import AnyPreset, SolveConfig
from abshape_cli.machine import this_machine
from registry import derive_id

if TYPE_CHECKING:
    from abshape_cli.abstraction.amdp import AMDP
    from abshape_cli.abstraction.exploration import Exploration
    from abshape_cli.abstraction.knowledge_amdp import RegionPartition
    from abshape_cli.abstraction.partition import UniformPartition

Report = Callable[[str, int, int], None]
"""A progress callback: (task label, done, total)."""


@dataclass(frozen=True)
class StageKey:
    """A stage's identity, built once by the planner: what it is (a name in
    :data:`abshape_cli.methods.STAGES`, or ``train``), its stored kind, its whole configuration and its
    parents. Its id is derived from them and the code version."""

    name: str
    kind: str
    config: dict
    parents: tuple[str, ...] = ()
    seed: int | None = None

    @property
    def id(self) -> str:
        return derive_id(self.kind, self.config, self.parents, CODE_VERSION)


@dataclass
class StageResult:
    """A computed stage, before it is stored: its artifacts (bytes), per-step metrics, summary and the
    seconds its computation took."""

    artifacts: dict[str, bytes] = field(default_factory=dict)
    metrics: list[dict] = field(default_factory=list)
    summary: dict = field(default_factory=dict)
    duration_s: float = 0.0
    computed_on: dict = field(default_factory=this_machine)
    """The machine that computed it (made where the result is: a worker's, not the driver's)."""


# -- what a stage hands the next ---------------------------------------------------------------------

@dataclass(frozen=True)
class Explored:
    stage_id: str
    exploration: Exploration
    partition: UniformPartition


@dataclass(frozen=True)
class BuiltAMDP:
    stage_id: str
    amdp: AMDP
    partition: UniformPartition | RegionPartition
    reward_mode: str


@dataclass(frozen=True)
class Abstraction:
    """What an AMDP-shaped learner needs: the solve stage's id, the partition (uniform, or Chapter 3's
    regions), the AMDP, its values, and the rules they were solved under (so the potential's re-solves
    follow them)."""

    stage_id: str
    partition: UniformPartition | RegionPartition
    amdp: AMDP
    values: np.ndarray
    solve: SolveConfig
    reward_mode: str


@dataclass(frozen=True)
class LatentModel:
    """A trained VAE: Chapter 5's abstraction function."""

    stage_id: str
    weights: dict
    latent: int


@dataclass(frozen=True)
class AbstractAgent:
    stage_id: str
    weights: dict


@dataclass(frozen=True)
class RolloutSteps:
    """What the rollouts record beside their frames: each frame's rollout and the action taken on it."""

    episode: np.ndarray
    action: np.ndarray


@dataclass(frozen=True)
class MemoryModel:
    """A trained MDN-RNN: World Models' M."""

    stage_id: str
    weights: dict


@dataclass(frozen=True)
class Upstream:
    """The finished stages a computation may read; each stage fills in its own field."""

    frames: np.ndarray | None = None
    rollout_steps: RolloutSteps | None = None
    explored: Explored | None = None
    amdp: BuiltAMDP | None = None
    abstraction: Abstraction | None = None
    vae: LatentModel | None = None
    abstract_agent: AbstractAgent | None = None
    mdn: MemoryModel | None = None

    def need(self, name: str):
        value = getattr(self, name)
        if value is None:  # a chain built wrongly, never a user's mistake
            raise RuntimeError(f"stage needs upstream '{name}', which the chain did not provide")
        return value


def flat_potential(upstream: Upstream) -> bool:
    """True when the solved AMDP's values are all equal: F = ω(γΦ(s') − Φ(s)) then only rescales the
    step reward by a constant, and the "shaped" learner is the plain one under another name."""
    a = upstream.abstraction
    return a is not None and bool(np.ptp(a.values) == 0)


def progress(report: Report | None, label: str, total: int) -> Callable[[int], None] | None:
    """``report`` as an algorithm's per-episode callback (``done`` → ``report(label, done, total)``)."""
    return (lambda done: report(label, done, total)) if report else None


# -- the unit of work ---------------------------------------------------------------------------------

@dataclass(frozen=True)
class SeedRun:
    """One seed's remaining stages of one training request (picklable: it travels to a worker).

    ``keys`` are the stages still to compute, upstream first and the training last (a request whose
    upstream stage is the last one, ``run_stage``, has that one alone); ``upstream`` is what the deepest
    finished stage of the seed's chain produced, the first key's input."""

    method: str
    preset: AnyPreset
    seed: int
    keys: tuple[StageKey, ...]
    upstream: Upstream
    allow_flat_potential: bool = False
    """Train even when the solved AMDP's values are all equal (the check before each stage refuses it)."""
    tag: str = ""
    """What its progress bars begin with (a sweep's point: ``MountainCar shaping.omega=0.1``)."""
