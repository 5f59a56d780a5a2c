"""The upstream stages as pure computations: a configuration and the upstream results in, a
:class:`~abshape_cli.pipeline.records.StageResult` (artifacts as bytes, metrics, summary) out, and the
checks that refuse an input a stage would fail on, before anything is written. No run store here: these
functions also run in worker processes. :data:`abshape_cli.methods.STAGES` names them.

UPSA (thesis §4.1): explore → amdp → solve, then the training. Chapter 3: knowledge-amdp (§3.2) → solve.
Chapter 5: rollouts → vae, then abstract-agent (LPSA) or mdn-rnn (World Models).
"""

from __future__ import annotations

import dataclasses
import json
import time
from typing import cast

import gymnasium as gym
import numpy as np
import torch

from abshape_cli.abstraction.amdp import build_amdp, coverage, end_state_amdp, terminal_states
from abshape_cli.abstraction.bounds import resolve_bounds
from abshape_cli.abstraction.exploration import CoverageStop, explore
from abshape_cli.abstraction.goal import goal_mask, parse_goal
from abshape_cli.abstraction.knowledge_amdp import knowledge_amdp, room_partition, tile_partition
from abshape_cli.abstraction.mdn_rnn import encode_frames, split_episodes, train_mdn_rnn
from abshape_cli.abstraction.partition import StateAbstraction, UniformPartition
from abshape_cli.abstraction.rollouts import collect
from abshape_cli.abstraction.vae import ConvVAE, train_vae
from abshape_cli.abstraction.value_iteration import value_iteration
from abshape_cli.config import ControlPreset, ExploreConfig, FlagPreset, LPSAPreset
from abshape_cli.envs.layout import parse_layout
from abshape_cli.envs.make import make_env
from abshape_cli.errors import AbshapeError
from abshape_cli.machine import this_machine
from abshape_cli.pipeline.artifacts import long_metrics, npz_bytes, torch_bytes
from abshape_cli.pipeline.records import (
    Abstraction,
    BuiltAMDP,
    Explored,
    LatentModel,
    MemoryModel,
    Report,
    RolloutSteps,
    StageResult,
    Upstream,
    flat_potential,
    progress,
)
from abshape_cli.report.vae import loss_figure, reconstruction_figure


def partitions(cfg: ExploreConfig, low, high) -> tuple[UniformPartition, UniformPartition]:
    """The abstract and the exploration partition over ``low``/``high``: the configured bins, or those the
    state budgets choose (:attr:`ExploreConfig.abstract_bins`)."""
    return (UniformPartition(low, high, cfg.abstract_bins, cfg.names),
            UniformPartition(low, high, cfg.exploration_bins, cfg.names))


def configured_bounds(cfg: ExploreConfig) -> tuple[tuple[float, ...], tuple[float, ...]] | None:
    """``(low, high)`` as configured when every dimension has both (``cfg.bounded``), else None."""
    if not cfg.bounded:
        return None
    return tuple(b for b in cfg.low if b is not None), tuple(b for b in cfg.high if b is not None)


# -- the upstream stages: (preset, seed, upstream, report) -> (result, upstream) ----------------------

def compute_explore(preset: ControlPreset, seed: int, upstream: Upstream, report: Report | None, stage_id: str, *,
                    env: gym.Env | None = None, abstraction: tuple[StateAbstraction, StateAbstraction] | None = None
                    ) -> tuple[StageResult, Upstream]:
    """UPSA's exploration (thesis §4.2.2): least-count ε-greedy, every abstract transition recorded.
    ``env`` (an environment object) and ``abstraction`` (the abstract and the exploration states' functions)
    replace the configured ones: the Python API's in-memory runs."""
    cfg = preset.explore
    t0 = time.perf_counter()
    env = env or make_env(cfg.env)  # one environment: the bounds' random episodes are the exploration's first
    bounds_record: dict = {}
    first: list = []  # episodes played to measure the bounds: the exploration's first
    if abstraction:  # an abstraction of one's own stands in for the partition (no centres: its goal is a mask)
        partition, explore_partition = cast(tuple[UniformPartition, UniformPartition], abstraction)
    else:
        bounds, bounds_record, first = resolve_bounds(cfg, seed, env)
        partition, explore_partition = partitions(cfg, *bounds)
    stop = None
    if cfg.stop == "coverage":
        stop = CoverageStop(goal_mask(preset.amdp.goal, partition.names, partition.centres()), cfg.goal_visits,
                            cfg.patience, cfg.min_growth)
    result = explore(env, partition, explore_partition, episodes=cfg.episodes, epsilon=cfg.epsilon,
                     action_repeat=cfg.action_repeat, seed=seed, first=first, stop=stop,
                     on_episode=progress(report, f"explore seed {seed}", cfg.episodes))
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
                 "abstract_transitions_observed": int((result.src != result.dst).sum()),
                 "abstract_states_seen": int(seen.sum()),
                 "fraction_seen": float(seen.mean()), "seconds": duration,
                 "env_steps": int(result.episode_length.sum()), "goal_episodes": int(result.episode_terminated.sum()),
                 "steps_per_s": float(result.episode_length.sum() / duration),
                 **({"goal_entries": int(stop.goal[result.dst].sum())} if stop else {}),
                 **({"bounds": bounds_record} if bounds_record else {})},
        duration_s=duration,
    )
    return out, dataclasses.replace(upstream, explored=Explored(stage_id, result, partition))


def compute_amdp(preset: ControlPreset, seed: int, upstream: Upstream, report: Report | None, stage_id: str, *,
                 goal: np.ndarray | None = None) -> tuple[StageResult, Upstream]:
    """UPSA's AMDP from an exploration (thesis §4.2.3–4.2.5). ``goal`` (a mask over the abstract states)
    replaces the configured goal expression: the Python API's goal predicate on abstract states."""
    cfg, explored = preset.amdp, upstream.need("explored")
    t0 = time.perf_counter()
    partition, e = explored.partition, explored.exploration
    if goal is None and cfg.goal_free and cfg.termination == "end-state":  # termination as an abstract action (ours)
        if not e.has_terminal_rows:
            raise AbshapeError(f"exploration {explored.stage_id} was stored before the steps that terminated its "
                               "episodes were recorded, which amdp.termination=end-state needs; re-explore "
                               "(explore --force)")
        amdp = end_state_amdp(partition.n_states, e.src, e.dst, e.reward, e.terminal, e.starts)
    else:
        if goal is None and cfg.goal_free:  # the task's own ends (ours): where exploration episodes terminated
            if not e.has_episode_ends:
                raise AbshapeError(f"exploration {explored.stage_id} was stored before the abstract state of each "
                                   "episode's end was recorded, which an AMDP without a goal needs; re-explore "
                                   "(explore --force)")
            goal = terminal_states(partition.n_states, e.episode_end, e.episode_terminated,
                                   e.entries(partition.n_states), cfg.terminal_share)
        elif goal is None:
            goal = goal_mask(cfg.goal, partition.names, partition.centres())
        amdp = build_amdp(partition.n_states, e.src, e.dst, e.reward, e.starts, goal, cfg.reward_mode)
    summary = coverage(amdp)
    if not summary["goal_states_reached"]:
        summary["warnings"] = [("no exploration episode terminated: the AMDP has no terminal state, and its values "
                                "are the returns of its cycles" if cfg.goal_free else
                                "the exploration never reached a goal abstract state: no seen state has a path "
                                "to a goal, so the potential will be flat; explore longer, coarser, or with a "
                                "larger --action-repeat, or check the goal")]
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
                 "seen_states_reaching_goal": int((result.reaches_goal & built.amdp.abstract_seen).sum())},
        duration_s=result.seconds,
    )
    abstraction = Abstraction(stage_id, built.partition, built.amdp, result.values, cfg, built.reward_mode)
    upstream = dataclasses.replace(upstream, abstraction=abstraction)
    out.summary["flat"] = flat_potential(upstream)  # what a reused training's check reads (planning)
    if out.summary["flat"]:
        out.summary["warnings"] = ["every abstract state has the same value: shaping with this potential changes "
                                   "nothing (train refuses it unless --allow-flat-potential)"]
    return out, upstream


def compute_rollouts(preset: LPSAPreset, seed: int, upstream: Upstream, report: Report | None,
                     stage_id: str) -> tuple[StageResult, Upstream]:
    """Chapter 5's exploration: random rollouts for the VAE's frames (§5.10)."""
    cfg = preset.rollouts
    t0 = time.perf_counter()
    result = collect(make_env(cfg.env, early_stop=False), cfg, seed=seed,
                     on_episode=progress(report, f"rollouts seed {seed}", cfg.episodes))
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
                       on_batch=progress(report, f"vae seed {seed}", cfg.batches))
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
                           seed=seed, on_batch=progress(report, f"mdn-rnn seed {seed}", cfg.steps))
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


def check_explore(preset: ControlPreset, upstream: Upstream) -> None:
    preset.explore.require_partitions()
    if preset.explore.stop == "coverage":  # it stops on the goal: refuse a bad one before exploring
        if preset.amdp.goal_free:
            raise AbshapeError("--set explore.stop=coverage stops on entries into the goal; an AMDP without a goal "
                               "has none: give --goal, or explore a fixed number of episodes (explore.stop=episodes)")
        check_amdp(preset, upstream)


def check_amdp(preset: ControlPreset, upstream: Upstream) -> None:
    """A goal that is missing, malformed, names no dimension of the partition, or selects none of its
    abstract states (judged on every state's centre, seen or not; where the partition is not known yet,
    its bounds coming from the exploration, only the expression is checked)."""
    cfg = preset.explore
    preset.amdp.require_goal(preset.env)
    if preset.amdp.goal_free:  # its terminal states are where exploration episodes terminated
        return
    bounds = configured_bounds(cfg)
    if upstream.explored:
        partition = upstream.explored.partition
    elif bounds is not None and cfg.bounds == "declared" and cfg.abstract_bins:
        partition = UniformPartition(*bounds, cfg.abstract_bins, cfg.names)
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


def check_solve(preset: ControlPreset | FlagPreset, upstream: Upstream) -> None:
    """``unseen = nearest`` needs a uniform partition's grid (refused before the solve is recorded)."""
    built = upstream.amdp
    if preset.solve.unseen == "nearest" and built is not None and getattr(built.partition, "bins", None) is None:
        raise AbshapeError("--unseen nearest needs a uniform partition's grid; Chapter 3's regions have none "
                           "(every region is known there): use worst or zero")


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
