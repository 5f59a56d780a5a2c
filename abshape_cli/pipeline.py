"""The stages as pure computations: a configuration and the upstream results in, a :class:`StageResult`
(artifacts as bytes, metrics, summary) out. No run store here: :mod:`abshape_cli.stages` decides what to
run, owns each stage's identity (:class:`StageKey`) and writes the results; these functions also run in
worker processes, which never touch the store.

UPSA (thesis §4.1): explore → amdp → solve → train. Chapter 3: knowledge-amdp (§3.2) → solve → train.
Chapter 5: rollouts → vae, then abstract-agent → train (LPSA), or mdn-rnn → train (World Models).
"""

from __future__ import annotations

import dataclasses
import io
import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import NamedTuple, cast

import gymnasium as gym
import numpy as np
import torch

from abshape_cli import CODE_VERSION
from abshape_cli.abstraction.amdp import AMDP, build_amdp, coverage
from abshape_cli.abstraction.exploration import CoverageStop, Exploration, explore, observed_range
from abshape_cli.abstraction.goal import goal_mask, parse_goal
from abshape_cli.abstraction.knowledge_amdp import RegionPartition, knowledge_amdp, room_partition, tile_partition
from abshape_cli.abstraction.mdn_rnn import encode_frames, split_episodes, train_mdn_rnn
from abshape_cli.abstraction.partition import UniformPartition
from abshape_cli.abstraction.rollouts import collect
from abshape_cli.abstraction.vae import ConvVAE, train_vae
from abshape_cli.abstraction.value_iteration import value_iteration
from abshape_cli.agents.batched_dqn import train_dqn_batched
from abshape_cli.agents.checkpoint import Checkpoint
from abshape_cli.agents.dqn import DQNResult, train_dqn
from abshape_cli.agents.qlambda import train_qlambda
from abshape_cli.agents.world_models import (
    ControllerResult,
    EpisodeEvaluator,
    MapFn,
    controller_size,
    failed_episode,
    train_controller,
)
from abshape_cli.config import AnyPreset, ControlPreset, DQNConfig, ExploreConfig, FlagPreset, LPSAPreset, SolveConfig
from abshape_cli.envs import make_env
from abshape_cli.envs.car_racing import ground_observations
from abshape_cli.envs.flag_collection import parse_layout
from abshape_cli.errors import AbshapeError
from abshape_cli.machine import this_machine
from abshape_cli.methods import method, section_value, train_config
from abshape_cli.report.statistics import trailing_means
from abshape_cli.report.vae import loss_figure, reconstruction_figure
from abshape_cli.shaping import AMDPPotential, MRLPotential, PotentialShaping
from abshape_cli.shaping.amdp_potential import potential_scale
from abshape_cli.shaping.latent import LatentEncoder, LatentObservations, LatentShaping
from registry import derive_id

Report = Callable[[str, int, int], None]
"""A progress callback: (task label, done, total)."""


@dataclass(frozen=True)
class StageKey:
    """A stage's identity, built once by its caller: what it is (``name`` in :data:`STAGES`, or
    ``train``), its stored kind, its whole configuration and its parents."""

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
    artifacts: dict[str, bytes] = field(default_factory=dict)
    metrics: list[dict] = field(default_factory=list)
    summary: dict = field(default_factory=dict)
    duration_s: float = 0.0
    computed_on: dict = field(default_factory=this_machine)
    """The machine that computed it (made where the result is: a worker's, not the driver's)."""


# -- what a stage hands the next: the typed upstream record ------------------------------------------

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


# -- helpers ------------------------------------------------------------------------------------------

def npz_bytes(**arrays: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    # numpy's stub lets **kwds reach allow_pickle: bool, so a dict of arrays does not type-check
    np.savez_compressed(buffer, **arrays)  # type: ignore[arg-type]
    return buffer.getvalue()


def torch_bytes(state_dict: dict) -> bytes:
    buffer = io.BytesIO()
    torch.save(state_dict, buffer)
    return buffer.getvalue()


def load_npz(data: bytes, what: str) -> dict[str, np.ndarray]:
    try:
        with np.load(io.BytesIO(data)) as npz:
            return dict(npz)
    except Exception:  # a truncated or foreign file: any numpy parse error means the same to the user
        raise AbshapeError(f"{what} is not a readable .npz artifact; rerun its stage with --force") from None


def long_metrics(columns: dict[str, np.ndarray]) -> list[dict]:
    """Per-episode columns → long-format rows ``{"step": episode, "key", "value"}`` (nan → NULL)."""
    return [{"step": i, "key": key, "value": None if np.isnan(v) else float(v)}
            for key, values in columns.items() for i, v in enumerate(np.asarray(values, dtype=np.float64))]


def _progress(report: Report | None, label: str, total: int) -> Callable[[int], None] | None:
    return (lambda done: report(label, done, total)) if report else None


def partitions(cfg: ExploreConfig, low=None, high=None) -> tuple[UniformPartition, UniformPartition]:
    """The abstract and the exploration partition, over the configured bounds (or ``low``/``high``)."""
    low, high = low if low is not None else cfg.low, high if high is not None else cfg.high
    return (UniformPartition(low, high, cfg.partitions, cfg.names),
            UniformPartition(low, high, cfg.explore_partitions, cfg.names))


def configured_bounds(cfg: ExploreConfig) -> tuple[tuple[float, ...], tuple[float, ...]] | None:
    """``(low, high)`` as configured when every dimension has both (``cfg.bounded``), else None."""
    if not cfg.bounded:
        return None
    return tuple(b for b in cfg.low if b is not None), tuple(b for b in cfg.high if b is not None)


def resolved_bounds(cfg: ExploreConfig, seed: int,
                    env: gym.Env | None = None) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """The configured bounds, with each unbounded dimension's replaced by the range that
    ``cfg.range_episodes`` random episodes of ``env`` (default: ``cfg.env`` made anew) observe,
    widened by 1 where a dimension never moved."""
    bounds = configured_bounds(cfg)
    if bounds is not None:
        return bounds
    seen_low, seen_high = observed_range(env or make_env(cfg.env), episodes=cfg.range_episodes, seed=seed)
    low = tuple(float(s) if b is None else b for b, s in zip(cfg.low, seen_low))
    high = tuple(float(s) if b is None else b for b, s in zip(cfg.high, seen_high))
    return low, tuple(h if h > lo else lo + 1.0 for lo, h in zip(low, high))


# -- the upstream stages: (preset, seed, upstream, report) -> (result, upstream) ----------------------

def compute_explore(preset: ControlPreset, seed: int, upstream: Upstream, report: Report | None,
                    stage_id: str) -> tuple[StageResult, Upstream]:
    """UPSA's exploration (thesis §4.2.2): least-count ε-greedy, every abstract transition recorded."""
    cfg = preset.explore
    t0 = time.perf_counter()
    partition, explore_partition = partitions(cfg, *resolved_bounds(cfg, seed))
    stop = None
    if cfg.stop == "coverage":
        stop = CoverageStop(goal_mask(preset.amdp.goal, partition.names, partition.centres()), cfg.goal_visits,
                            cfg.patience, cfg.min_growth)
    result = explore(make_env(cfg.env), partition, explore_partition, episodes=cfg.episodes, epsilon=cfg.epsilon,
                     action_repeat=cfg.action_repeat, seed=seed, stop=stop,
                     on_episode=_progress(report, f"explore seed {seed}", cfg.episodes))
    duration = time.perf_counter() - t0
    seen = np.zeros(partition.n_states, dtype=bool)
    seen[result.src] = seen[result.dst] = seen[result.starts] = True
    out = StageResult(
        artifacts={"transitions.npz": npz_bytes(**result._asdict()),
                   "partition.json": json.dumps({"abstract": partition.to_dict(),
                                                 "exploration": explore_partition.to_dict()}).encode()},
        metrics=long_metrics({"return": result.episode_return, "length": result.episode_length,
                              "time_s": result.episode_time, "env_steps": np.cumsum(result.episode_length),
                              "terminated": result.episode_terminated}),
        summary={"episodes": len(result.episode_return), "episode_budget": cfg.episodes, "stop": cfg.stop,
                 "abstract_transitions_observed": int(len(result.src)), "abstract_states_seen": int(seen.sum()),
                 "fraction_seen": float(seen.mean()), "seconds": duration,
                 "env_steps": int(result.episode_length.sum()), "goal_episodes": int(result.episode_terminated.sum()),
                 "steps_per_s": float(result.episode_length.sum() / duration),
                 **({"goal_entries": int(stop.goal[result.dst].sum())} if stop else {})},
        duration_s=duration,
    )
    return out, dataclasses.replace(upstream, explored=Explored(stage_id, result, partition))


def compute_amdp(preset: ControlPreset, seed: int, upstream: Upstream, report: Report | None,
                 stage_id: str) -> tuple[StageResult, Upstream]:
    """UPSA's AMDP from an exploration (thesis §4.2.3–4.2.5)."""
    cfg, explored = preset.amdp, upstream.need("explored")
    t0 = time.perf_counter()
    partition, exploration = explored.partition, explored.exploration
    goal = goal_mask(cfg.goal, partition.names, partition.centres())
    amdp = build_amdp(partition.n_states, exploration.src, exploration.dst, exploration.reward,
                      exploration.starts, goal, cfg.reward_mode)
    summary = coverage(amdp)
    if not summary["goal_states_reached"]:
        summary["warnings"] = ["the exploration never reached a goal abstract state: no seen state has a path to a "
                               "goal, so the potential will be flat; explore longer, coarser, or with a larger "
                               "--action-repeat, or check the goal"]
    out = StageResult(artifacts={"amdp.npz": npz_bytes(**amdp.to_arrays()),
                                 "partition.json": json.dumps(partition.to_dict()).encode()},
                      summary=summary, duration_s=time.perf_counter() - t0)
    return out, dataclasses.replace(upstream, amdp=BuiltAMDP(stage_id, amdp, partition, cfg.reward_mode))


def compute_knowledge_amdp(preset: FlagPreset, seed: int, upstream: Upstream, report: Report | None,
                           stage_id: str) -> tuple[StageResult, Upstream]:
    """Chapter 3's AMDP from domain knowledge (§3.2) over k×k tiles or the map's rooms."""
    cfg = preset.amdp
    t0 = time.perf_counter()
    layout = parse_layout(cfg.layout, cfg.env)
    partition = tile_partition(layout, cfg.tile) if cfg.tile is not None else room_partition(layout)
    amdp = knowledge_amdp(layout, partition)
    out = StageResult(artifacts={"amdp.npz": npz_bytes(**amdp.to_arrays()),
                                 "partition.json": json.dumps(partition.to_dict()).encode()},
                      summary={"abstract_states": amdp.n_states, "regions": partition.n_regions,
                               "abstract_actions": int(len(amdp.src))},
                      duration_s=time.perf_counter() - t0)
    # Chapter 3's abstract rewards are per transition, never a mean of ground returns (§3.2)
    return out, dataclasses.replace(upstream, amdp=BuiltAMDP(stage_id, amdp, partition, "step-penalty"))


def compute_solve(preset: ControlPreset | FlagPreset, seed: int, upstream: Upstream, report: Report | None,
                  stage_id: str) -> tuple[StageResult, Upstream]:
    """Value iteration over the AMDP (thesis §4.3)."""
    cfg, built = preset.solve, upstream.need("amdp")
    grid = getattr(built.partition, "bins", None)
    if cfg.unseen == "nearest" and grid is None:
        raise AbshapeError("--unseen nearest needs a uniform partition's grid; Chapter 3's regions have none "
                           "(every region is known there): use worst or zero")
    result = value_iteration(built.amdp, cfg.gamma, tol=cfg.tol, unseen=cfg.unseen, grid=grid)
    out = StageResult(
        artifacts={"values.npz": npz_bytes(values=result.values, reaches_goal=result.reaches_goal)},
        summary={"iterations": result.iterations, "residual": result.residual, "seconds": result.seconds,
                 "worst_value": result.worst,
                 "seen_states_reaching_goal": int((result.reaches_goal & built.amdp.seen).sum())},
        duration_s=result.seconds,
    )
    abstraction = Abstraction(stage_id, built.partition, built.amdp, result.values, cfg, built.reward_mode)
    upstream = dataclasses.replace(upstream, abstraction=abstraction)
    if flat_potential(upstream):
        out.summary["warnings"] = ["every abstract state has the same value: shaping with this potential changes "
                                   "nothing (train refuses it unless --allow-flat-potential)"]
    return out, upstream


def compute_rollouts(preset: LPSAPreset, seed: int, upstream: Upstream, report: Report | None,
                     stage_id: str) -> tuple[StageResult, Upstream]:
    """Chapter 5's exploration: random rollouts for the VAE's frames (§5.10)."""
    cfg = preset.rollouts
    t0 = time.perf_counter()
    result = collect(make_env(cfg.env, early_stop=False), cfg, seed=seed,
                     on_episode=_progress(report, f"rollouts seed {seed}", cfg.episodes))
    duration = time.perf_counter() - t0
    out = StageResult(
        artifacts={"frames.npz": npz_bytes(frames=result.frames, episode=result.episode, action=result.action)},
        metrics=long_metrics({"return": result.episode_return, "length": result.episode_length,
                              "time_s": result.episode_time}),
        summary={"frames": int(len(result.frames)), "env_steps": int(result.episode_length.sum()),
                 "steps_per_s": float(result.episode_length.sum() / duration)},
        duration_s=duration,
    )
    return out, dataclasses.replace(upstream, frames=result.frames,
                                    rollout_steps=RolloutSteps(result.episode, result.action))


def compute_vae(preset: LPSAPreset, seed: int, upstream: Upstream, report: Report | None,
                stage_id: str) -> tuple[StageResult, Upstream]:
    """``train-vae``: the VAE on an exploration's frames, with Figs 5.5–5.7 as artifacts."""
    cfg, frames = preset.vae, upstream.need("frames")
    t0 = time.perf_counter()
    result = train_vae(frames, cfg, seed=seed, device=preset.device,
                       on_batch=_progress(report, f"vae seed {seed}", cfg.batches))
    artifacts = {"vae.pt": torch_bytes(result.weights),
                 "reconstructions.npz": npz_bytes(sample=result.sample, batches=np.array(list(result.snapshots)),
                                                  reconstructions=np.stack(list(result.snapshots.values()))),
                 "loss.png": loss_figure(result.loss, result.reconstruction_error, result.kl)}
    for batches, images in result.snapshots.items():
        artifacts[f"reconstructions-{batches}.png"] = reconstruction_figure(result.sample, images, batches)
    out = StageResult(
        artifacts=artifacts,
        metrics=long_metrics({"loss": result.loss, "reconstruction_error": result.reconstruction_error,
                              "kl": result.kl, "time_s": result.seconds}),
        summary={"batches": cfg.batches, "final_loss_50": float(result.loss[-50:].mean()),
                 "batches_per_s": cfg.batches / float(result.seconds[-1]), "frames": int(len(frames))},
        duration_s=time.perf_counter() - t0,
        computed_on=this_machine(preset.device),
    )
    return out, dataclasses.replace(upstream, vae=LatentModel(stage_id, result.weights, cfg.latent))


def compute_mdn_rnn(preset: LPSAPreset, seed: int, upstream: Upstream, report: Report | None,
                    stage_id: str) -> tuple[StageResult, Upstream]:
    """World Models' M (§5.5.1): the MDN-RNN on the rollouts' latents (under the VAE) and actions."""
    cfg, vae, steps = preset.mdn, upstream.need("vae"), upstream.need("rollout_steps")
    torch.set_num_threads(1)  # a small LSTM: one thread, as the other CPU stages
    t0 = time.perf_counter()
    model = ConvVAE(vae.latent)
    model.load_state_dict(vae.weights)
    latents = encode_frames(model, upstream.need("frames"))
    result = train_mdn_rnn(split_episodes(latents, steps.episode), split_episodes(steps.action, steps.episode), cfg,
                           seed=seed, on_batch=_progress(report, f"mdn-rnn seed {seed}", cfg.steps))
    seconds = float(result.seconds[-1])
    out = StageResult(
        artifacts={"mdn_rnn.pt": torch_bytes(result.weights)},
        metrics=long_metrics({"loss": result.loss, "time_s": result.seconds}),
        summary={"steps": cfg.steps, "first_loss_10": float(result.loss[:10].mean()),
                 "final_loss_10": float(result.loss[-10:].mean()),
                 "sequences_per_s": cfg.steps * cfg.batch_size / seconds,
                 "transitions": int(len(latents) - len(np.unique(steps.episode))), "latent": vae.latent},
        duration_s=time.perf_counter() - t0,
    )
    return out, dataclasses.replace(upstream, mdn=MemoryModel(stage_id, result.weights))


def compute_abstract_agent(preset: LPSAPreset, seed: int, upstream: Upstream, report: Report | None,
                           stage_id: str) -> tuple[StageResult, Upstream]:
    """LPSA's first stage: the abstract agent, trained (or reused) before the shaped ground agent."""
    out = train_abstract(preset, seed, upstream, report)
    weights = torch.load(io.BytesIO(out.artifacts["q_network.pt"]))
    return out, dataclasses.replace(upstream, abstract_agent=AbstractAgent(stage_id, weights))


def check_explore(preset: ControlPreset, upstream: Upstream) -> None:
    preset.explore.require_partitions()
    if preset.explore.stop == "coverage":  # it stops on the goal: refuse a bad one before exploring
        check_amdp(preset, upstream)


def check_amdp(preset: ControlPreset, upstream: Upstream) -> None:
    """A goal that is missing, malformed, names no dimension of the partition, or selects none of its
    abstract states (judged on every state's centre, seen or not; where the partition is not known yet,
    its bounds coming from the exploration, only the expression is checked)."""
    cfg = preset.explore
    preset.amdp.require_goal(preset.env)
    bounds = configured_bounds(cfg)
    if upstream.explored:
        partition = upstream.explored.partition
    elif bounds is not None and cfg.partitions:
        partition = UniformPartition(*bounds, cfg.partitions, cfg.names)
    else:
        parse_goal(preset.amdp.goal, cfg.names)
        return
    centres = partition.centres()
    if not goal_mask(preset.amdp.goal, partition.names, centres).any():
        ranges = ", ".join(f"{name} {lo:.4g} … {hi:.4g}" for name, lo, hi in zip(partition.names, partition.low,
                                                                               partition.high))
        middles = ", ".join(f"{name} {lo:.4g} … {hi:.4g}" for name, lo, hi in zip(partition.names, centres.min(0),
                                                                                centres.max(0)))
        raise AbshapeError(f"the goal '{preset.amdp.goal}' selects no abstract state; the dimensions range {ranges} "
                           f"(the abstract states' centres, where the goal is judged: {middles})")


def check_knowledge_amdp(preset: FlagPreset, upstream: Upstream) -> None:
    if preset.amdp.abstraction == "none":
        raise AbshapeError("build-amdp needs an abstraction: --tiling K or --abstraction rooms")


def check_vae(preset: LPSAPreset, upstream: Upstream) -> None:
    """An exploration without frames (a control task's); none at all yet: the chain's rollouts come first."""
    if upstream.frames is None and upstream.explored is not None:
        raise AbshapeError("that exploration has no frames: train-vae needs a CarRacing exploration "
                           "(abshape explore --env abshape/CarRacingDiscrete-v0)")


def check_mdn_rnn(preset: LPSAPreset, upstream: Upstream) -> None:
    if upstream.frames is not None and upstream.rollout_steps is None:
        raise AbshapeError("those rollouts recorded no actions, which the MDN-RNN learns from: run them again "
                           "(abshape explore --env abshape/CarRacingDiscrete-v0 --force) and train a VAE on them")


def _no_check(preset: AnyPreset, upstream: Upstream) -> None:
    return None


@dataclass(frozen=True)
class Stage:
    """An upstream stage: its stored kind, the preset section it is configured by, its configuration
    (from the preset and seed), its computation, and the check that refuses an input it would fail on,
    before anything is written."""

    kind: str
    section: str
    config: Callable[[AnyPreset, int], dict]
    compute: Callable[..., tuple[StageResult, Upstream]]
    check: Callable[..., None] = _no_check


def _seeded(section: str) -> Callable[[AnyPreset, int], dict]:
    return lambda preset, seed: {**section_value(preset, section), "seed": seed}


def _unseeded(section: str) -> Callable[[AnyPreset, int], dict]:
    return lambda preset, seed: section_value(preset, section)


def _explore_config(preset: AnyPreset, seed: int) -> dict:
    """The exploration's configuration; a coverage-aware one also records the goal it stops on."""
    config = {**section_value(preset, "explore"), "seed": seed}
    if isinstance(preset, ControlPreset) and preset.explore.stop == "coverage":
        config["goal"] = preset.amdp.goal
    return config


STAGES: dict[str, Stage] = {
    "explore": Stage("explore", "explore", _explore_config, compute_explore, check_explore),
    "rollouts": Stage("explore", "rollouts", _seeded("rollouts"), compute_rollouts),
    "amdp": Stage("amdp", "amdp", _unseeded("amdp"), compute_amdp, check_amdp),
    "knowledge-amdp": Stage("amdp", "amdp", _unseeded("amdp"), compute_knowledge_amdp, check_knowledge_amdp),
    "solve": Stage("solve", "solve", _unseeded("solve"), compute_solve),
    "vae": Stage("vae", "vae", lambda preset, seed: {**section_value(preset, "vae"), "seed": seed,
                                                     "device": section_value(preset, "device")},
                 compute_vae, check_vae),
    "mdn-rnn": Stage("mdn-rnn", "mdn", _seeded("mdn"), compute_mdn_rnn, check_mdn_rnn),
    "abstract-agent": Stage("train", "abstract", lambda preset, seed: train_config("abstract", preset, seed),
                            compute_abstract_agent),
}


def flat_potential(upstream: Upstream) -> bool:
    """True when the solved AMDP's values are all equal: F = ω(γΦ(s') − Φ(s)) then only rescales the
    step reward by a constant, and the "shaped" learner is the plain one under another name."""
    a = upstream.abstraction
    return a is not None and bool(np.ptp(a.values) == 0)


# -- training: (preset, seed, upstream, report) -> StageResult ---------------------------------------

def _dqn_result(result: DQNResult, extra: dict | None = None, device: str = "cpu") -> StageResult:
    ep = result.episodes
    means = trailing_means(ep.episode_return, 100)
    seconds = float(ep.time[-1])
    return StageResult(
        artifacts={"q_network.pt": torch_bytes(result.q_network)},
        metrics=long_metrics({"return": ep.episode_return, "learner_return": ep.learner_return, "length": ep.length,
                              "time_s": ep.time, "env_steps": np.cumsum(ep.length), "epsilon": ep.epsilon,
                              "td_loss": ep.td_loss}),
        summary={"episodes": len(ep.episode_return), "env_steps": int(ep.length.sum()), "train_seconds": seconds,
                 "steps_per_s": float(ep.length.sum() / seconds),
                 "best_mean_return_100": float(means.max()), "final_mean_return_100": float(means[-1]),
                 **(extra or {})},
        computed_on=this_machine(device),
    )


def _timed(train: Callable[..., StageResult]) -> Callable[..., StageResult]:
    def timed(*args, **kwargs) -> StageResult:
        t0 = time.perf_counter()
        out = train(*args, **kwargs)
        out.duration_s = time.perf_counter() - t0
        return out
    timed.__name__, timed.__doc__ = train.__name__, train.__doc__
    return timed


def upsa_potential(preset: ControlPreset, upstream: Upstream) -> AMDPPotential:
    """UPSA's potential: the solved AMDP's values, revised with the learner's new transitions (§4.3),
    in the ground reward's units under ``shaping.scale = auto``."""
    a = upstream.need("abstraction")
    return AMDPPotential(a.partition, a.amdp, a.values, gamma=a.solve.gamma, reward_mode=a.reward_mode,
                         unseen=a.solve.unseen, tol=a.solve.tol, revise=preset.shaping.revise,
                         scale=potential_scale(a.amdp, preset.shaping.scale))


def mrl_potential(preset: ControlPreset, upstream: Upstream) -> MRLPotential:
    """MultiGrid RL's potential: coarse-tile values learned online by TD (§2.6.4, §4.4)."""
    cfg = preset.explore
    bounds = configured_bounds(cfg)
    if bounds is None:  # a chain built wrongly: the method's check refuses such a preset before any stage runs
        raise RuntimeError(f"MRL's tiles need bounds on every dimension of {cfg.env}")
    return MRLPotential(UniformPartition(*bounds, cfg.partitions, cfg.names), gamma=preset.dqn.gamma,
                        alpha=preset.mrl.alpha)


Shaper = Callable[[ControlPreset, Upstream], AMDPPotential | MRLPotential]


class BatchSeed(NamedTuple):
    """One seed of a (batched) MLP DQN training: its method's configuration, what its chain produced, the
    checkpoint it continues from, and how it reports."""

    preset: ControlPreset
    seed: int
    upstream: Upstream
    checkpoint: Checkpoint | None
    report: Report | None
    label: str
    """Its method's name: the progress bar is "<label> seed <seed>"."""
    potential_of: Shaper | None
    """Its shaping potential, from its configuration and chain (None: plain DQN)."""


def batch_key(method_name: str, preset: AnyPreset) -> tuple | None:
    """What seeds must share to train in one batch (:func:`train_control`): the environment and the whole
    DQN configuration; None for a method without a batched form. Seeds of different methods (plain,
    UPSA, MRL; any ω) may share a batch: each has its own environment and shaping wrapper."""
    if not isinstance(preset, ControlPreset) or method(method_name).recipe(preset.env).train not in BATCH_TRAIN:
        return None
    return (preset.env, preset.dqn)


def train_control(seeds: list[BatchSeed]) -> list[StageResult]:
    """The MLP DQN on a control task for each seed, shaped by its own potential when it has one, each
    continuing from its checkpoint. One seed trains alone (:func:`train_dqn`); several (one
    :func:`batch_key`) train together, one batched update for all (:func:`train_dqn_batched`: bit for bit
    the same runs, at a fraction of the cost)."""
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    cfg = seeds[0].preset.dqn
    if any(s.preset.dqn != cfg or s.preset.env != seeds[0].preset.env for s in seeds):
        raise ValueError("seeds of one batch need one environment and one DQN configuration (batch_key)")
    potentials = [s.potential_of(s.preset, s.upstream) if s.potential_of else None for s in seeds]
    envs: list[gym.Env] = []
    for s, potential in zip(seeds, potentials):
        shaping = s.preset.shaping
        env = make_env(s.preset.env, action_repeat=shaping.action_repeat)
        envs.append(env if potential is None else PotentialShaping(
            env, potential, gamma=cfg.gamma, omega=shaping.omega, shape_on=shaping.shape_on))
    progress = [_progress(s.report, f"{s.label} seed {s.seed}", cfg.episodes) for s in seeds]
    checkpoints = [s.checkpoint for s in seeds]
    if len(seeds) == 1:
        results = [train_dqn(envs[0], cfg, seed=seeds[0].seed, on_episode=progress[0], checkpoint=checkpoints[0])]
    else:
        def on_episode(i: int, done: int) -> None:
            tick = progress[i]
            if tick is not None:
                tick(done)

        results = train_dqn_batched(envs, cfg, seeds=[s.seed for s in seeds], on_episode=on_episode,
                                    checkpoints=checkpoints)
    share = (time.perf_counter() - t0) / len(seeds)  # a batched seed's duration: its share of the batch
    batch = {"batch_seeds": len(seeds)} if len(seeds) > 1 else {}
    outs = [_dqn_result(result, (potential.summary() if potential else {}) | batch)
            for result, potential in zip(results, potentials)]
    for out in outs:
        out.duration_s = share
    return outs


def _one_seed(label: str, potential_of: Shaper | None) -> Callable[..., StageResult]:
    def train(preset: ControlPreset, seed: int, upstream: Upstream, report: Report | None,
              checkpoint: Checkpoint | None = None) -> StageResult:
        return train_control([BatchSeed(preset, seed, upstream, checkpoint, report, label, potential_of)])[0]
    return train


@_timed
def train_qlambda_stage(preset: FlagPreset, seed: int, upstream: Upstream, report: Report | None) -> StageResult:
    """Watkins' Q(λ) on a Flag Collection map, unshaped or shaped by a solved AMDP (§3.3)."""
    env = make_env(preset.env, layout=preset.amdp.layout)
    a = upstream.abstraction
    if a is not None:
        potential = AMDPPotential(a.partition, a.amdp, a.values, gamma=a.solve.gamma, reward_mode=a.reward_mode,
                                  unseen=a.solve.unseen, tol=a.solve.tol, revise=False)
        env = PotentialShaping(env, potential, gamma=preset.qlambda.gamma, omega=preset.omega)
    label = f"qlambda {preset.amdp.abstraction}{preset.amdp.tile or ''} seed {seed}"
    result = train_qlambda(env, preset.qlambda, seed=seed, on_episode=_progress(report, label, preset.qlambda.episodes))
    means = trailing_means(result.episode_return, 100)
    return StageResult(
        artifacts={"q_table.npz": npz_bytes(q=result.q)},
        metrics=long_metrics({"return": result.episode_return, "learner_return": result.learner_return,
                              "length": result.length, "time_s": result.time,
                              "env_steps": np.cumsum(result.length), "epsilon": result.epsilon}),
        summary={"episodes": preset.qlambda.episodes, "env_steps": int(result.length.sum()),
                 "train_seconds": float(result.time[-1]), "steps_per_s": float(result.length.sum() / result.time[-1]),
                 "best_mean_return_100": float(means.max()), "final_mean_return_100": float(means[-1])},
    )


def _car_dqn(env, cfg: DQNConfig, seed: int, label: str, report: Report | None, checkpoint: Checkpoint | None, *,
             frames: bool, device: str) -> StageResult:
    torch.set_num_threads(1)
    result = train_dqn(env, cfg, seed=seed, frames=frames, device=device, checkpoint=checkpoint,
                       on_episode=_progress(report, f"{label} seed {seed}", cfg.episodes))
    return _dqn_result(result, device=device)


@_timed
def train_abstract(preset: LPSAPreset, seed: int, upstream: Upstream, report: Report | None,
                   checkpoint: Checkpoint | None = None) -> StageResult:
    """Chapter 5's abstract agent: a DQN on the last 4 latent means (§5.11), on the CPU."""
    vae = upstream.need("vae")
    env = LatentObservations(make_env(preset.env), LatentEncoder(vae.weights, vae.latent))
    return _car_dqn(env, preset.abstract, seed, "abstract", report, checkpoint, frames=False, device="cpu")


@_timed
def train_cnn_dqn(preset: LPSAPreset, seed: int, upstream: Upstream, report: Report | None,
                  checkpoint: Checkpoint | None = None) -> StageResult:
    """Chapter 5's ground agent, unshaped: the CNN DQN on grey frame stacks (§5.12.1)."""
    env = ground_observations(make_env(preset.env))
    return _car_dqn(env, preset.ground, seed, "dqn", report, checkpoint, frames=True, device=preset.device)


@_timed
def train_lpsa(preset: LPSAPreset, seed: int, upstream: Upstream, report: Report | None,
               checkpoint: Checkpoint | None = None) -> StageResult:
    """LPSA (§5.12): the CNN DQN shaped by V(z) = max_a Q_abstract(z, a) over the VAE's latents."""
    vae, agent = upstream.need("vae"), upstream.need("abstract_agent")
    weights = [w.numpy() for w in agent.weights.values()]
    env = LatentShaping(make_env(preset.env), LatentEncoder(vae.weights, vae.latent), weights,
                        gamma=preset.ground.gamma, omega=preset.omega)
    return _car_dqn(ground_observations(env), preset.ground, seed, "lpsa", report, checkpoint, frames=True,
                    device=preset.device)


@_timed
def train_world_models(preset: LPSAPreset, seed: int, upstream: Upstream, report: Report | None,
                       checkpoint: Checkpoint | None = None, *, map_fn: MapFn = map) -> StageResult:
    """World Models' C (§5.5.1, §5.13.1): CMA-ES over the linear controller on [z, h], on the real
    CarRacing without the early stop. Each episode is one task of ``map_fn`` (``map``: here, one after
    another; the stages layer passes its executor's, :class:`~abshape_cli.executors.TaskMap`).
    ``checkpoint``: the state to resume from, and where a generation's end is saved when one is due
    (:func:`controller_checkpoint`)."""
    cfg, vae, mdn = preset.controller, upstream.need("vae"), upstream.need("mdn")
    torch.set_num_threads(1)
    hidden = int(mdn.weights["lstm.weight_hh_l0"].shape[1])
    evaluate = EpisodeEvaluator(vae.weights, vae.latent, mdn.weights, env_id=preset.env, max_steps=cfg.max_steps)
    tick = _progress(report, f"worldmodels seed {seed}", cfg.generations)

    def on_generation(generation, state) -> None:
        if tick:
            tick(generation.generation + 1)
        if checkpoint is not None and checkpoint.due():
            checkpoint.save(controller_checkpoint(generation.generation, cfg.generations, state()))

    resumed = checkpoint.state if checkpoint is not None else None
    result = train_controller(evaluate, controller_size(vae.latent, hidden), cfg, seed=seed, map_fn=map_fn,
                              on_generation=on_generation, state=resumed["cma"] if resumed else None)
    return _controller_result(result, vae.latent, hidden)


def controller_checkpoint(generation: int, generations: int, state: bytes) -> dict:
    """What a World Models run keeps at the end of ``generation`` (of ``generations``): a plain dict,
    ``cma`` the pickled run (the strategy with its generator, the best member, every generation's scores
    and returns), from which :func:`~abshape_cli.agents.world_models.train_controller` goes on exactly as
    if never stopped. Its progress, ``episode`` of ``episodes`` as every checkpoint says it, counts
    generations here."""
    return {"episode": generation + 1, "episodes": generations, "generation": generation, "cma": state}


def _controller_result(result: ControllerResult, latent: int, hidden: int) -> StageResult:
    g = result.generations
    returns = np.concatenate([np.concatenate([members.ravel(), mean])
                              for members, mean in zip(result.member_returns, result.mean_returns)])
    played = result.member_returns[0].size + result.mean_returns[0].size
    seconds = float(g.time[-1])
    return StageResult(
        artifacts={"controller.npz": npz_bytes(best=result.best, mean=result.mean, latent=np.array(latent),
                                               hidden=np.array(hidden)),
                   "cma_state.pkl": result.state},
        metrics=long_metrics({"return": returns, "generation": np.repeat(np.arange(len(g.best)), played),
                              "generation_best": g.best, "generation_mean": g.mean, "generation_cma_mean": g.cma_mean,
                              "generation_sigma": g.sigma, "generation_failures": g.failures,
                              "generation_episodes": g.episodes, "generation_env_steps": g.env_steps,
                              "generation_time_s": g.time}),
        summary={"generations": len(g.best), "episodes": int(g.episodes[-1]), "env_steps": int(g.env_steps[-1]),
                 "train_seconds": seconds, "steps_per_s": float(g.env_steps[-1] / seconds),
                 "episodes_per_s": float(g.episodes[-1] / seconds), "parameters": int(result.best.size),
                 "best_score": _finite(result.best_score), "first_generation_best": _finite(g.best[0]),
                 "final_generation_best": _finite(g.best[-1]), "first_cma_mean": _finite(g.cma_mean[0]),
                 "final_cma_mean": _finite(g.cma_mean[-1]), "failed_members": int(g.failures.sum())},
    )


def _finite(value: float) -> float | None:
    """A summary's number, or None where it is NaN (no CMA-mean episodes; every member failed)."""
    return float(value) if np.isfinite(value) else None


BATCH_TRAIN: dict[str, tuple[str, Shaper | None]] = {
    "train_dqn": ("dqn", None), "train_upsa": ("upsa", upsa_potential), "train_mrl": ("mrl", mrl_potential)}
"""The MLP DQN trainings, which also train several seeds in one process (:func:`train_control`), bit for
bit as one by one: each one's label and potential."""
TRAIN = {**{name: _one_seed(label, potential_of) for name, (label, potential_of) in BATCH_TRAIN.items()},
         "train_qlambda": train_qlambda_stage, "train_abstract": train_abstract, "train_cnn_dqn": train_cnn_dqn,
         "train_lpsa": train_lpsa, "train_world_models": train_world_models}
"""The train functions :data:`abshape_cli.methods.METHODS` names: ``(preset, seed, upstream, report)``, and
for those in :data:`RESUMABLE` a fifth, the seed's :class:`Checkpoint` (continue from it, save new ones)."""
RESUMABLE = {"train_dqn", "train_upsa", "train_mrl", "train_abstract", "train_cnn_dqn", "train_lpsa",
             "train_world_models"}
"""The DQN trainings, hours long at the paper's budgets, and World Models' CMA-ES (a day at the paper's).
Q(λ)'s runs on the Flag Collection maps take seconds to a few minutes: a rerun computes them again."""

Checkpoints = Callable[[StageKey], Checkpoint]
"""A training stage's checkpoint (its state to continue from, where to save new ones), given by the caller
that knows where they are kept (the run store, or a driver's)."""


class DriverTrain(NamedTuple):
    """A training that is a loop over many small tasks, run in the driver (:func:`abshape_cli.stages.drive`)."""

    train: Callable[..., StageResult]
    """``(preset, seed, upstream, report, map_fn=...)``: ``map_fn(fn, items)`` runs each item as a task."""
    task_timeout_s: Callable[..., float | None]
    """How long one task may take before it counts as stalled."""
    failed: Callable[[BaseException], object]
    """The result that stands for a task that never came back."""


def _episode_timeout(preset: LPSAPreset) -> float | None:
    return preset.controller.episode_timeout_s


DRIVER_TRAIN = {"train_world_models": DriverTrain(train_world_models, _episode_timeout, failed_episode)}
"""Those whose training is a loop over many small tasks (World Models' episodes): the stages layer runs
the loop in the driver and hands the tasks to the executor."""


def compute(key: StageKey, method_name: str, preset: AnyPreset, upstream: Upstream,
            report: Report | None, checkpoints: Checkpoints | None = None) -> tuple[StageResult, Upstream]:
    """Compute one stage of a chain: an upstream stage, or the method's training (continuing from its
    checkpoint, where it has one)."""
    seed = key.seed if key.seed is not None else 0
    if key.name == "train":
        train = method(method_name).recipe(preset.env).train
        if checkpoints and train in RESUMABLE:
            return TRAIN[train](preset, seed, upstream, report, checkpoints(key)), upstream
        return TRAIN[train](preset, seed, upstream, report), upstream
    return STAGES[key.name].compute(preset, seed, upstream, report, key.id)


def run_chain(keys: list[StageKey], method_name: str, preset: AnyPreset, upstream: Upstream,
              report: Report | None = None, *,
              before: Callable[[StageKey, Upstream], None] | None = None,
              on_result: Callable[[StageKey, StageResult], None] | None = None,
              checkpoints: Checkpoints | None = None) -> Upstream:
    """Compute ``keys`` in order, each stage reading what the ones before it produced, and return what
    the last one produced. ``before`` is called as each stage is about to start (the driver checks it and
    records it running), ``on_result`` as it finishes (the driver records it done at once)."""
    for key in keys:
        if before:
            before(key, upstream)
        result, upstream = compute(key, method_name, preset, upstream, report, checkpoints)
        if on_result:
            on_result(key, result)
    return upstream


class Part(NamedTuple):
    """Some seeds' remaining stages of one training request, for :func:`run_seeds`."""

    chains: list[tuple[list[StageKey], Upstream]]
    method: str
    preset: AnyPreset
    report: Report | None = None
    before: Callable[[StageKey, Upstream], None] | None = None
    """Called as each stage is about to start (see :func:`run_chain`)."""


def run_seeds(parts: list[Part], *, batch: bool,
              on_result: Callable[[StageKey, StageResult], None] | None = None,
              checkpoints: Checkpoints | None = None) -> None:
    """Several seeds' remaining stages, of one training request or several. With ``batch``, the seeds
    whose trainings share a :func:`batch_key` (two or more of them) run their upstream stages first, then
    one batched training for all of them; every other seed runs chain by chain."""
    def along(part: Part, keys: list[StageKey], upstream: Upstream) -> Upstream:
        return run_chain(keys, part.method, part.preset, upstream, part.report, before=part.before,
                         on_result=on_result, checkpoints=checkpoints)

    groups: dict[tuple, list[tuple[Part, list[StageKey], Upstream]]] = {}
    for part in parts:
        shared = batch_key(part.method, part.preset) if batch else None
        for keys, upstream in part.chains:
            if shared is not None and keys and keys[-1].name == "train":
                groups.setdefault(shared, []).append((part, keys, upstream))
            else:
                along(part, keys, upstream)
    for group in groups.values():
        if len(group) < 2:
            for part, keys, upstream in group:
                along(part, keys, upstream)
            continue
        ready = [(part, keys[-1], along(part, keys[:-1], upstream)) for part, keys, upstream in group]
        seeds = []
        for part, key, upstream in ready:
            if part.before:
                part.before(key, upstream)
            label, potential_of = BATCH_TRAIN[method(part.method).recipe(part.preset.env).train]
            seeds.append(BatchSeed(cast(ControlPreset, part.preset), key.seed if key.seed is not None else 0,
                                   upstream, checkpoints(key) if checkpoints else None, part.report, label,
                                   potential_of))
        for (_, key, _), result in zip(ready, train_control(seeds)):
            if on_result:
                on_result(key, result)
