"""UPSA's stages as pure functions: configuration in, :class:`StageOutput` (artifacts as bytes, metrics,
summary) out. No run store here — :mod:`abshape_cli.stages` decides what to run and writes the outputs;
these functions also run in worker processes, which never touch the store.

explore → amdp → solve → train (thesis §4.1: partition, explore, build the AMDP, value iteration, shape).
Chapter 3's Flag Collection runs skip exploration: amdp (from domain knowledge, §3.2) → solve → train.
"""

from __future__ import annotations

import dataclasses
import io
import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import torch

from abshape_cli import CODE_VERSION
from abshape_cli.abstraction.amdp import AMDP, build_amdp, coverage
from abshape_cli.report.statistics import trailing_means
from abshape_cli.agents.dqn import train_dqn
from abshape_cli.envs import env_spec, make_env
from abshape_cli.errors import AbshapeError
from abshape_cli.abstraction.exploration import Exploration, explore
from abshape_cli.envs.flag_collection import parse_layout
from abshape_cli.abstraction.goal import goal_mask
from abshape_cli.abstraction.knowledge_amdp import RegionPartition, knowledge_amdp, room_partition, tile_partition
from abshape_cli.shaping.mrl import MRLPotential
from abshape_cli.abstraction.partition import UniformPartition
from abshape_cli.envs.car_racing import ground_observations
from abshape_cli.shaping.latent import LatentEncoder, LatentObservations, LatentShaping
from abshape_cli.presets import (
    AMDPConfig, ExploreConfig, FlagPreset, KnowledgeAMDPConfig, LPSAPreset, Preset, SolveConfig,
)
from abshape_cli.agents.qlambda import train_qlambda
from abshape_cli.abstraction.rollouts import RolloutConfig, collect
from abshape_cli.abstraction.vae import VAEConfig, train_vae
from abshape_cli.report.vae import loss_figure, reconstruction_figure
from abshape_cli.shaping.wrapper import AMDPPotential, PotentialShaping
from abshape_cli.abstraction.value_iteration import VIResult, value_iteration
from registry import derive_id

METHODS = ("dqn", "upsa", "mrl", "qlambda", "abstract", "lpsa")
Report = Callable[[str, int, int], None]
"""A progress callback: (task label, done, total)."""


@dataclass
class StageOutput:
    kind: str
    config: dict
    parents: tuple[str, ...] = ()
    seed: int | None = None
    artifacts: dict[str, bytes] = field(default_factory=dict)
    metrics: list[dict] = field(default_factory=list)
    summary: dict = field(default_factory=dict)
    duration_s: float = 0.0

    @property
    def id(self) -> str:
        return derive_id(self.kind, self.config, self.parents, CODE_VERSION)


def npz_bytes(**arrays: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **arrays)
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


# -- configurations as stored (complete: everything that determines the result) -----------------------

def partitions(cfg: ExploreConfig) -> tuple[UniformPartition, UniformPartition]:
    spec = env_spec(cfg.env)
    return (UniformPartition(spec.low, spec.high, cfg.partitions, spec.names),
            UniformPartition(spec.low, spec.high, cfg.explore_partitions, spec.names))


def explore_config(cfg: ExploreConfig, seed: int) -> dict:
    spec = env_spec(cfg.env)
    return {**dataclasses.asdict(cfg), "seed": seed, "low": list(spec.low), "high": list(spec.high),
            "names": list(spec.names)}


# -- the stages -------------------------------------------------------------------------------------

def run_explore(cfg: ExploreConfig, seed: int, report: Report | None = None) -> tuple[StageOutput, Exploration]:
    t0 = time.perf_counter()
    partition, explore_partition = partitions(cfg)
    label = f"explore seed {seed}"
    result = explore(make_env(cfg.env), partition, explore_partition, episodes=cfg.episodes, epsilon=cfg.epsilon,
                     action_repeat=cfg.action_repeat, seed=seed,
                     on_episode=(lambda done: report(label, done, cfg.episodes)) if report else None)
    duration = time.perf_counter() - t0
    arrays = result._asdict()
    out = StageOutput(
        kind="explore", config=explore_config(cfg, seed), seed=seed,
        artifacts={"transitions.npz": npz_bytes(**arrays),
                   "partition.json": json.dumps({"abstract": partition.to_dict(),
                                                 "exploration": explore_partition.to_dict()}).encode()},
        metrics=long_metrics({"return": result.episode_return, "length": result.episode_length,
                              "time_s": result.episode_time, "env_steps": np.cumsum(result.episode_length),
                              "terminated": result.episode_terminated}),
        summary={"episodes": cfg.episodes, "abstract_transitions_observed": int(len(result.src)),
                 "env_steps": int(result.episode_length.sum()), "goal_episodes": int(result.episode_terminated.sum()),
                 "steps_per_s": float(result.episode_length.sum() / duration)},
        duration_s=duration,
    )
    return out, result


def run_amdp(explore_id: str, exploration: Exploration, partition: UniformPartition,
             cfg: AMDPConfig) -> tuple[StageOutput, AMDP]:
    t0 = time.perf_counter()
    goal = goal_mask(cfg.goal, partition.names, partition.centres())
    amdp = build_amdp(partition.n_states, exploration.src, exploration.dst, exploration.reward,
                      exploration.starts, goal, cfg.reward_mode)
    out = StageOutput(
        kind="amdp", config=dataclasses.asdict(cfg), parents=(explore_id,),
        artifacts={"amdp.npz": npz_bytes(**amdp.to_arrays()),
                   "partition.json": json.dumps(partition.to_dict()).encode()},
        summary=coverage(amdp), duration_s=time.perf_counter() - t0,
    )
    return out, amdp


def run_rollouts(cfg: RolloutConfig, seed: int, report: Report | None = None) -> StageOutput:
    """Chapter 5's exploration: random rollouts for the VAE's frames (§5.10)."""
    t0 = time.perf_counter()
    label = f"rollouts seed {seed}"
    env = make_env(cfg.env, early_stop=False)
    result = collect(env, cfg, seed=seed, on_episode=(lambda done: report(label, done, cfg.episodes)) if report else None)
    duration = time.perf_counter() - t0
    return StageOutput(
        kind="explore", config={**dataclasses.asdict(cfg), "seed": seed}, seed=seed,
        artifacts={"frames.npz": npz_bytes(frames=result.frames, episode=result.episode)},
        metrics=long_metrics({"return": result.episode_return, "length": result.episode_length,
                              "time_s": result.episode_time}),
        summary={"frames": int(len(result.frames)), "env_steps": int(result.episode_length.sum()),
                 "steps_per_s": float(result.episode_length.sum() / duration)},
        duration_s=duration,
    )


def run_vae(explore_id: str, frames: np.ndarray, cfg: VAEConfig, seed: int, device: str,
            report: Report | None = None) -> StageOutput:
    """``train-vae``: the VAE on an exploration's frames, with Figs 5.5–5.7 as artifacts."""
    t0 = time.perf_counter()
    label = f"vae seed {seed}"
    result = train_vae(frames, cfg, seed=seed, device=device,
                       on_batch=(lambda done: report(label, done, cfg.batches)) if report else None)
    weights = io.BytesIO()
    torch.save(result.weights, weights)
    artifacts = {"vae.pt": weights.getvalue(),
                 "reconstructions.npz": npz_bytes(sample=result.sample, batches=np.array(list(result.snapshots)),
                                                  reconstructions=np.stack(list(result.snapshots.values()))),
                 "loss.png": loss_figure(result.loss, result.reconstruction_error, result.kl)}
    for batches, images in result.snapshots.items():
        artifacts[f"reconstructions-{batches}.png"] = reconstruction_figure(result.sample, images, batches)
    seconds = float(result.seconds[-1])
    return StageOutput(
        kind="vae", config={**dataclasses.asdict(cfg), "seed": seed, "device": device}, parents=(explore_id,),
        seed=seed, artifacts=artifacts,
        metrics=long_metrics({"loss": result.loss, "reconstruction_error": result.reconstruction_error,
                              "kl": result.kl, "time_s": result.seconds}),
        summary={"batches": cfg.batches, "final_loss_50": float(result.loss[-50:].mean()),
                 "batches_per_s": cfg.batches / seconds, "frames": int(len(frames))},
        duration_s=time.perf_counter() - t0,
    )


def run_knowledge_amdp(cfg: KnowledgeAMDPConfig) -> tuple[StageOutput, AMDP, RegionPartition]:
    """Chapter 3's AMDP (§3.2) over k×k tiles or the map's rooms."""
    t0 = time.perf_counter()
    layout = parse_layout(cfg.layout, cfg.env)
    partition = tile_partition(layout, cfg.tile) if cfg.abstraction == "tiling" else room_partition(layout)
    amdp = knowledge_amdp(layout, partition)
    out = StageOutput(
        kind="amdp", config=dataclasses.asdict(cfg),
        artifacts={"amdp.npz": npz_bytes(**amdp.to_arrays()),
                   "partition.json": json.dumps(partition.to_dict()).encode()},
        summary={"abstract_states": amdp.n_states, "regions": partition.n_regions,
                 "abstract_actions": int(len(amdp.src))},
        duration_s=time.perf_counter() - t0,
    )
    return out, amdp, partition


def run_solve(amdp_id: str, amdp: AMDP, cfg: SolveConfig) -> tuple[StageOutput, VIResult]:
    result = value_iteration(amdp, cfg.gamma, tol=cfg.tol, unseen=cfg.unseen)
    out = StageOutput(
        kind="solve", config=dataclasses.asdict(cfg), parents=(amdp_id,),
        artifacts={"values.npz": npz_bytes(values=result.values, reaches_goal=result.reaches_goal)},
        summary={"iterations": result.iterations, "residual": result.residual, "seconds": result.seconds,
                 "worst_value": result.worst,
                 "seen_states_reaching_goal": int((result.reaches_goal & amdp.seen).sum())},
        duration_s=result.seconds,
    )
    return out, result


class Abstraction(NamedTuple):
    """What a shaped learner needs from upstream: the solve stage's id, the partition (uniform, or
    Chapter 3's regions), the AMDP and its values."""

    solve_id: str
    partition: UniformPartition | RegionPartition
    amdp: AMDP
    values: np.ndarray


class LatentAbstraction(NamedTuple):
    """What Chapter 5's agents need from upstream: the parent stage's id (the VAE for the abstract
    agent, the abstract agent for LPSA), the VAE's weights and latent size, the abstract agent's weights."""

    parent_id: str
    vae_weights: dict
    latent: int
    abstract_weights: dict | None = None


def train_config(method: str, preset: Preset | FlagPreset | LPSAPreset, seed: int) -> dict:
    if isinstance(preset, LPSAPreset):
        agent = preset.abstract if method == "abstract" else preset.ground
        config = {"method": method, "env": preset.env, "seed": seed, "dqn": dataclasses.asdict(agent)}
        return config | ({"device": preset.device} if method != "abstract" else {}) | (
            {"omega": preset.omega} if method == "lpsa" else {})
    if method == "qlambda":
        config = {"method": method, "env": preset.env, "seed": seed, "layout": preset.amdp.layout,
                  "abstraction": preset.amdp.abstraction, "tile": preset.amdp.tile,
                  "qlambda": dataclasses.asdict(preset.qlambda)}
        return config | ({"omega": preset.omega} if preset.amdp.abstraction != "none" else {})
    config = {"method": method, "env": preset.explore.env, "seed": seed, "dqn": dataclasses.asdict(preset.dqn)}
    if method in ("upsa", "mrl"):
        config["shaping"] = dataclasses.asdict(preset.shaping)
    if method == "mrl":
        config["mrl"] = {**dataclasses.asdict(preset.mrl), "partitions": list(preset.explore.partitions)}
    return config


def run_train(method: str, preset: Preset | FlagPreset, seed: int, abstraction: Abstraction | None = None,
              report: Report | None = None) -> StageOutput:
    if method == "qlambda":
        return run_train_qlambda(preset, seed, abstraction, report)
    if isinstance(preset, LPSAPreset):
        return run_train_car_racing(method, preset, seed, abstraction, report)
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    env = make_env(preset.explore.env, action_repeat=preset.shaping.action_repeat)
    potential = None
    if method == "upsa":
        potential = AMDPPotential(abstraction.partition, abstraction.amdp, abstraction.values,
                                  gamma=preset.solve.gamma, reward_mode=preset.amdp.reward_mode,
                                  unseen=preset.solve.unseen, tol=preset.solve.tol, revise=preset.shaping.revise)
    elif method == "mrl":
        potential = MRLPotential(partitions(preset.explore)[0], gamma=preset.dqn.gamma, alpha=preset.mrl.alpha)
    if potential is not None:
        env = PotentialShaping(env, potential, gamma=preset.dqn.gamma, omega=preset.shaping.omega,
                               shape_on=preset.shaping.shape_on)
    label = f"{method} seed {seed}"
    result = train_dqn(env, preset.dqn, seed=seed,
                       on_episode=(lambda done: report(label, done, preset.dqn.episodes)) if report else None)
    weights = io.BytesIO()
    torch.save(result.q_network, weights)
    ep = result.episodes
    returns = ep.episode_return
    means = trailing_means(returns, 100)
    summary = {"episodes": len(returns), "env_steps": int(ep.length.sum()), "train_seconds": float(ep.time[-1]),
               "best_mean_return_100": float(means.max()), "final_mean_return_100": float(means[-1])}
    if method == "upsa":
        summary |= {"revisions": potential.revisions, "abstract_transitions_after": int(len(potential.amdp.src))}
    elif method == "mrl":
        summary |= {"td_updates": potential.updates}
    return StageOutput(
        kind="train", config=train_config(method, preset, seed),
        parents=(abstraction.solve_id,) if abstraction else (), seed=seed,
        artifacts={"q_network.pt": weights.getvalue()},
        metrics=long_metrics({"return": returns, "learner_return": ep.learner_return, "length": ep.length,
                              "time_s": ep.time, "env_steps": np.cumsum(ep.length), "epsilon": ep.epsilon,
                              "td_loss": ep.td_loss}),
        summary=summary, duration_s=time.perf_counter() - t0,
    )


def run_train_qlambda(preset: FlagPreset, seed: int, abstraction: Abstraction | None,
                      report: Report | None = None) -> StageOutput:
    """Watkins' Q(λ) on a Flag Collection map, unshaped or shaped by a solved AMDP (§3.3)."""
    t0 = time.perf_counter()
    env = make_env(preset.env, layout=preset.amdp.layout)
    if abstraction is not None:
        potential = AMDPPotential(abstraction.partition, abstraction.amdp, abstraction.values,
                                  gamma=preset.solve.gamma, reward_mode="step-penalty", unseen=preset.solve.unseen,
                                  tol=preset.solve.tol, revise=False)
        env = PotentialShaping(env, potential, gamma=preset.qlambda.gamma, omega=preset.omega)
    label = f"qlambda {preset.amdp.abstraction}{preset.amdp.tile or ''} seed {seed}"
    episodes = preset.qlambda.episodes
    result = train_qlambda(env, preset.qlambda, seed=seed,
                           on_episode=(lambda done: report(label, done, episodes)) if report else None)
    means = trailing_means(result.episode_return, 100)
    return StageOutput(
        kind="train", config=train_config("qlambda", preset, seed),
        parents=(abstraction.solve_id,) if abstraction else (), seed=seed,
        artifacts={"q_table.npz": npz_bytes(q=result.q)},
        metrics=long_metrics({"return": result.episode_return, "learner_return": result.learner_return,
                              "length": result.length, "time_s": result.time,
                              "env_steps": np.cumsum(result.length), "epsilon": result.epsilon}),
        summary={"episodes": episodes, "env_steps": int(result.length.sum()), "train_seconds": float(result.time[-1]),
                 "steps_per_s": float(result.length.sum() / result.time[-1]),
                 "best_mean_return_100": float(means.max()), "final_mean_return_100": float(means[-1])},
        duration_s=time.perf_counter() - t0,
    )


def run_train_car_racing(method: str, preset: LPSAPreset, seed: int, upstream: LatentAbstraction | None,
                         report: Report | None = None) -> StageOutput:
    """Chapter 5's agents on CarRacing: ``abstract`` (DQN on stacked latents, §5.11), ``dqn`` (the CNN
    ground agent, §5.12.1) and ``lpsa`` (the same, shaped by the abstract agent's values, §5.12)."""
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    env = make_env(preset.env)
    cfg = preset.abstract if method == "abstract" else preset.ground
    if method == "abstract":
        env = LatentObservations(env, LatentEncoder(upstream.vae_weights, upstream.latent))
    else:
        if method == "lpsa":
            weights = [w.numpy() for w in upstream.abstract_weights.values()]
            env = LatentShaping(env, LatentEncoder(upstream.vae_weights, upstream.latent), weights,
                                gamma=cfg.gamma, omega=preset.omega)
        env = ground_observations(env)
    label = f"{method} seed {seed}"
    result = train_dqn(env, cfg, seed=seed, frames=method != "abstract",
                       device="cpu" if method == "abstract" else preset.device,
                       on_episode=(lambda done: report(label, done, cfg.episodes)) if report else None)
    weights = io.BytesIO()
    torch.save(result.q_network, weights)
    ep = result.episodes
    means = trailing_means(ep.episode_return, 100)
    seconds = float(ep.time[-1])
    return StageOutput(
        kind="train", config=train_config(method, preset, seed),
        parents=(upstream.parent_id,) if upstream else (), seed=seed,
        artifacts={"q_network.pt": weights.getvalue()},
        metrics=long_metrics({"return": ep.episode_return, "learner_return": ep.learner_return, "length": ep.length,
                              "time_s": ep.time, "env_steps": np.cumsum(ep.length), "epsilon": ep.epsilon,
                              "td_loss": ep.td_loss}),
        summary={"episodes": len(ep.episode_return), "env_steps": int(ep.length.sum()), "train_seconds": seconds,
                 "steps_per_s": float(ep.length.sum() / seconds),
                 "best_mean_return_100": float(means.max()), "final_mean_return_100": float(means[-1])},
        duration_s=time.perf_counter() - t0,
    )
