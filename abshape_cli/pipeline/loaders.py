"""Reading finished stages from the run store: each stored kind becomes the next stage's
:class:`~abshape_cli.pipeline.records.Upstream`, its artifacts checksum-verified as they are read."""

from __future__ import annotations

import dataclasses
import json

from abshape_cli.abstraction.amdp import AMDP
from abshape_cli.abstraction.exploration import Exploration
from abshape_cli.abstraction.knowledge_amdp import RegionPartition
from abshape_cli.abstraction.partition import UniformPartition
from abshape_cli.config import SolveConfig
from abshape_cli.pipeline.artifacts import load_npz, torch_artifact
from abshape_cli.pipeline.records import (
    AbstractAgent,
    Abstraction,
    BuiltAMDP,
    Explored,
    LatentModel,
    MemoryModel,
    RolloutSteps,
    StageKey,
    Upstream,
)
from abshape_cli.store import done_stage
from registry import RunStore


def _load_explore(store: RunStore, stage: dict, upstream: Upstream) -> Upstream:
    sid = stage["id"]
    if "frames.npz" in {a["name"] for a in store.artifacts(sid)}:  # Chapter 5's rollouts
        rollouts = load_npz(store.read_artifact(sid, "frames.npz"), f"frames {sid}")
        steps = RolloutSteps(rollouts["episode"], rollouts["action"]) if "action" in rollouts else None
        return dataclasses.replace(upstream, frames=rollouts["frames"], rollout_steps=steps)
    arrays = load_npz(store.read_artifact(sid, "transitions.npz"), f"exploration {sid}")
    partition = UniformPartition.from_dict(json.loads(store.read_artifact(sid, "partition.json"))["abstract"])
    exploration = Exploration.from_arrays(arrays)
    return dataclasses.replace(upstream, explored=Explored(sid, exploration, partition))


def _load_amdp(store: RunStore, stage: dict, upstream: Upstream) -> Upstream:
    sid = stage["id"]
    amdp = AMDP.from_arrays(load_npz(store.read_artifact(sid, "amdp.npz"), f"AMDP {sid}"))
    partition = json.loads(store.read_artifact(sid, "partition.json"))
    shape = RegionPartition if partition.get("type") == "regions" else UniformPartition
    # Chapter 3's AMDPs (domain knowledge) have no reward mode: theirs is per transition (§3.2)
    reward_mode = stage["config"].get("reward_mode", "step-penalty")
    if stage["parents"]:  # a UPSA AMDP: the exploration it was built from, which Φ's offset and range read
        upstream = _load_explore(store, done_stage(store, stage["parents"][0], "explore"), upstream)
    return dataclasses.replace(upstream, amdp=BuiltAMDP(sid, amdp, shape.from_dict(partition), reward_mode))


def _load_solve(store: RunStore, stage: dict, upstream: Upstream) -> Upstream:
    sid = stage["id"]
    values = load_npz(store.read_artifact(sid, "values.npz"), f"values {sid}")["values"]
    upstream = _load_amdp(store, done_stage(store, stage["parents"][0], "amdp"), upstream)
    built = upstream.need("amdp")
    abstraction = Abstraction(sid, built.partition, built.amdp, values, SolveConfig(**stage["config"]),
                              built.reward_mode)
    return dataclasses.replace(upstream, abstraction=abstraction)


def _load_vae(store: RunStore, stage: dict, upstream: Upstream) -> Upstream:
    model = LatentModel(stage["id"], torch_artifact(store, stage["id"], "vae.pt"), stage["config"]["latent"])
    return dataclasses.replace(upstream, vae=model)


def _load_mdn_rnn(store: RunStore, stage: dict, upstream: Upstream) -> Upstream:
    """An MDN-RNN and the VAE whose latents it learnt (its parent): what World Models' controller reads."""
    upstream = _load_vae(store, done_stage(store, stage["parents"][0], "vae"), upstream)
    model = MemoryModel(stage["id"], torch_artifact(store, stage["id"], "mdn_rnn.pt"))
    return dataclasses.replace(upstream, mdn=model)


def with_rollouts(store: RunStore, keys: list[StageKey], upstream: Upstream) -> Upstream:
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

def load(store: RunStore, stage_id: str, kind: str, upstream: Upstream | None = None) -> tuple[str, Upstream]:
    """A finished ``kind`` stage's full id and its results as an :class:`Upstream`."""
    stage = done_stage(store, stage_id, kind)
    return stage["id"], LOADERS[kind](store, stage, upstream or Upstream())


def load_abstraction(store: RunStore, solve_id: str) -> Abstraction:
    """A finished solve stage as a shaped learner needs it: partition, AMDP, values and the rules they
    were solved under (``abstraction.solve``, ``abstraction.reward_mode``). Open the store for reading
    with :func:`abshape_cli.store.existing_store`, which never creates one."""
    return load(store, solve_id, "solve")[1].need("abstraction")
