"""The stages layer: ties the pure stage functions of :mod:`abshape_cli.pipeline` to the run store.

Each public function validates its inputs and loads (checksum-verified) upstream artifacts *before* it
writes anything, so a user's mistake leaves the store unchanged. A finished stage with the same id
(kind + configuration + parents + code version) is reused unless ``force``. With ``jobs > 1`` seeds
run in worker processes; only this, the coordinating process, writes to the store.
"""

from __future__ import annotations

import dataclasses
import io
import json
import multiprocessing
import os
import queue as queue_module
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from abshape_cli import CODE_VERSION
from abshape_cli.abstraction.amdp import AMDP
from abshape_cli.errors import AbshapeError
from abshape_cli.abstraction.exploration import Exploration
from abshape_cli.envs.flag_collection import MAPS, load_layout, parse_layout
from abshape_cli.abstraction.goal import goal_mask
from abshape_cli.report.gridworld import EpisodeCurve, plot_episodes, plot_maps, plot_partition, plot_timing
from abshape_cli.abstraction.knowledge_amdp import RegionPartition, room_partition, tile_partition
from abshape_cli.abstraction.partition import UniformPartition
from abshape_cli.report.curves import RunCurve, mean_ci, plot_comparison
from abshape_cli.pipeline import (
    METHODS, Abstraction, LatentAbstraction, Report, StageOutput, explore_config, load_npz, partitions, run_amdp, run_explore,
    run_knowledge_amdp, run_rollouts, run_solve, run_train, run_vae, train_config,
)
from abshape_cli.envs import CAR_RACING
from abshape_cli.presets import (
    AMDPConfig, ExploreConfig, FlagPreset, KnowledgeAMDPConfig, LPSAPreset, Preset, SolveConfig, is_flag_env, replace,
)
from abshape_cli.presets import preset as domain_preset  # here `preset` names the Preset arguments
from abshape_cli.abstraction.rollouts import RolloutConfig
from abshape_cli.abstraction.vae import VAEConfig, pick_device
from registry import RunStore

STORE_ENV = "ABSHAPE_STORE"
DEFAULT_STORE = "abshape-runs"


def store_path(path: str | Path | None) -> Path:
    return Path(path or os.environ.get(STORE_ENV) or DEFAULT_STORE)


def open_store(path: str | Path | None = None) -> RunStore:
    return RunStore(store_path(path), code_version=CODE_VERSION)


def existing_store(path: str | Path | None = None) -> RunStore:
    """Open a store that must already exist (for reading commands): never create one by mistake."""
    root = store_path(path)
    if not (root / "index.db").exists():
        raise AbshapeError(f"no run store at {root}; run a stage first or pass --store / set {STORE_ENV}")
    return open_store(root)


# -- reading upstream stages ------------------------------------------------------------------------

def done_stage(store: RunStore, stage_id: str, kind: str) -> dict:
    stage = store.get(stage_id)
    if stage["kind"] != kind:
        raise AbshapeError(f"run {stage['id']} is a {stage['kind']} stage, not a {kind} stage")
    if stage["status"] != "done":
        raise AbshapeError(f"run {stage['id']} is {stage['status']}, not done; rerun it with --force")
    return stage


def env_of(store: RunStore, stage_id: str, kind: str) -> str:
    """The environment of a finished ``kind`` stage, read from the exploration at its lineage's root."""
    stage = done_stage(store, stage_id, kind)
    while stage["parents"]:
        stage = store.get(stage["parents"][0])
    return stage["config"]["env"]


def load_exploration(store: RunStore, explore_id: str) -> tuple[Exploration, UniformPartition]:
    sid = done_stage(store, explore_id, "explore")["id"]
    arrays = load_npz(store.read_artifact(sid, "transitions.npz"), f"exploration {sid}")
    partition = json.loads(store.read_artifact(sid, "partition.json"))["abstract"]
    return Exploration(**{k: arrays[k] for k in Exploration._fields}), UniformPartition.from_dict(partition)


def load_amdp(store: RunStore, amdp_id: str) -> tuple[AMDP, UniformPartition | RegionPartition]:
    sid = done_stage(store, amdp_id, "amdp")["id"]
    amdp = AMDP.from_arrays(load_npz(store.read_artifact(sid, "amdp.npz"), f"AMDP {sid}"))
    partition = json.loads(store.read_artifact(sid, "partition.json"))
    kind = RegionPartition if partition.get("type") == "regions" else UniformPartition
    return amdp, kind.from_dict(partition)


def load_abstraction(store: RunStore, solve_id: str) -> Abstraction:
    stage = done_stage(store, solve_id, "solve")
    values = load_npz(store.read_artifact(stage["id"], "values.npz"), f"values {stage['id']}")["values"]
    amdp, partition = load_amdp(store, stage["parents"][0])
    return Abstraction(stage["id"], partition, amdp, values)


# -- writing ----------------------------------------------------------------------------------------

def write_output(store: RunStore, out: StageOutput) -> None:
    """Store a computed stage (already ``start``-ed under the same id) and mark it done."""
    for name, data in out.artifacts.items():
        store.put_artifact(out.id, name, data)
    store.add_metrics(out.id, out.metrics)
    store.finish(out.id, summary=out.summary, duration_s=out.duration_s)


def _record(store: RunStore, kind: str, config: dict, parents: tuple[str, ...], seed: int | None,
            force: bool, compute) -> dict:
    """Reuse the finished stage for this request, or start it, compute it and store it."""
    found = store.find_done(kind, config, parents)
    if found and not force:
        return {**store.get(found), "reused": True}
    sid = store.start(kind, config, parents, seed=seed)
    try:
        with store.beating([sid]):
            out = compute()
        assert out.id == sid, "a stage's output must have the id it was started under"
        write_output(store, out)
    except BaseException as error:
        store.fail(sid, f"{type(error).__name__}: {error}")
        raise
    return {**store.get(sid), "reused": False}


# -- the stages -------------------------------------------------------------------------------------

def explore_stage(store: RunStore, cfg: ExploreConfig, seed: int, *, force: bool = False,
                  report: Report | None = None) -> dict:
    return _record(store, "explore", explore_config(cfg, seed), (), seed, force,
                   lambda: run_explore(cfg, seed, report)[0])


def build_amdp_stage(store: RunStore, explore_id: str, cfg: AMDPConfig, *, force: bool = False) -> dict:
    exploration, partition = load_exploration(store, explore_id)
    sid = store.get(explore_id)["id"]
    goal_mask(cfg.goal, partition.names, partition.centres())  # a bad goal fails here, before any write
    return _record(store, "amdp", dataclasses.asdict(cfg), (sid,), None, force,
                   lambda: run_amdp(sid, exploration, partition, cfg)[0])


def rollout_stage(store: RunStore, cfg: RolloutConfig, seed: int, *, force: bool = False,
                  report: Report | None = None) -> dict:
    """Chapter 5: random rollouts on CarRacing, the VAE's frame dataset (§5.10)."""
    return _record(store, "explore", {**dataclasses.asdict(cfg), "seed": seed}, (), seed, force,
                   lambda: run_rollouts(cfg, seed, report))


def load_frames(store: RunStore, explore_id: str) -> tuple[str, np.ndarray]:
    stage = done_stage(store, explore_id, "explore")
    names = {a["name"] for a in store.artifacts(stage["id"])}
    if "frames.npz" not in names:
        raise AbshapeError(f"exploration {stage['id']} has no frames: train-vae needs a CarRacing exploration "
                           "(abshape explore --env abshape/CarRacingDiscrete-v0)")
    return stage["id"], load_npz(store.read_artifact(stage["id"], "frames.npz"), f"frames {stage['id']}")["frames"]


def vae_stage(store: RunStore, explore_id: str, cfg: VAEConfig, seed: int, device: str = "auto", *,
              force: bool = False, report: Report | None = None) -> dict:
    """``train-vae``: the VAE on an exploration's frames; loss curve and reconstructions as artifacts."""
    device = pick_device(device)
    sid, frames = load_frames(store, explore_id)
    config = {**dataclasses.asdict(cfg), "seed": seed, "device": device}
    return _record(store, "vae", config, (sid,), seed, force, lambda: run_vae(sid, frames, cfg, seed, device, report))


def knowledge_amdp_stage(store: RunStore, cfg: KnowledgeAMDPConfig, *, force: bool = False) -> dict:
    """Chapter 3: the AMDP of a Flag Collection map from domain knowledge (§3.2)."""
    if cfg.abstraction == "none":
        raise AbshapeError("build-amdp needs an abstraction: --tiling K or --abstraction rooms")
    return _record(store, "amdp", dataclasses.asdict(cfg), (), None, force, lambda: run_knowledge_amdp(cfg)[0])


def solve_stage(store: RunStore, amdp_id: str, cfg: SolveConfig, *, force: bool = False) -> dict:
    amdp, _ = load_amdp(store, amdp_id)
    sid = store.get(amdp_id)["id"]
    return _record(store, "solve", dataclasses.asdict(cfg), (sid,), None, force,
                   lambda: run_solve(sid, amdp, cfg)[0])


def check_method(method: str, env: str | None = None) -> None:
    if method not in METHODS:
        raise AbshapeError(f"unknown method '{method}'; choose one of: {', '.join(METHODS)}")
    if env is None:
        return
    kind = "flag" if is_flag_env(env) else "car" if env == CAR_RACING else "control"
    allowed = {"flag": ("qlambda",), "car": ("dqn", "abstract", "lpsa"), "control": ("dqn", "upsa", "mrl")}[kind]
    if method not in allowed:
        raise AbshapeError(f"--method {method} does not train on {env}; there choose one of: {', '.join(allowed)}")


def load_vae(store: RunStore, vae_id: str | None) -> tuple[str, dict, int]:
    """A finished VAE's id, weights and latent size."""
    if vae_id is None:
        raise AbshapeError("--method abstract and lpsa need --vae ID (a finished `abshape train-vae`)")
    stage = done_stage(store, vae_id, "vae")
    return stage["id"], torch_artifact(store, stage["id"], "vae.pt"), stage["config"]["latent"]


def torch_artifact(store: RunStore, stage_id: str, name: str) -> dict:
    """A stored torch artifact (a state_dict), or a one-line error to rerun its stage if it is corrupt."""
    try:
        return torch.load(io.BytesIO(store.read_artifact(stage_id, name)))
    except (RuntimeError, EOFError, ValueError) as error:
        raise AbshapeError(f"artifact {name} of {stage_id} is unreadable ({error}); rerun that stage with --force") from None


def seed_job(method: str, preset: Preset, seed: int, loaded: dict, progress=None,
             code_version: str = CODE_VERSION) -> list[StageOutput]:
    """Everything one seed still needs, computed without the store (so it can run in a worker).

    ``loaded`` holds the deepest finished upstream stage: ``{"abstraction": Abstraction}``,
    ``{"amdp": (id, AMDP, partition)}``, ``{"exploration": (id, Exploration, partition)}`` or nothing.
    ``progress`` is a callback, or a queue when this runs in a worker process. ``code_version`` is the
    coordinator's: a worker started after abshape's source changed must not store under old ids.
    """
    if code_version != CODE_VERSION:
        raise AbshapeError("abshape's source changed while this command was running; run it again")
    report = progress
    if hasattr(progress, "put_nowait"):
        def report(label: str, done: int, total: int) -> None:
            progress.put_nowait((label, done, total))
    outputs: list[StageOutput] = []
    if isinstance(preset, LPSAPreset):
        return _lpsa_job(method, preset, seed, loaded, report)
    abstraction = loaded.get("abstraction")
    if abstraction is None and _shaped_by_amdp(method, preset):
        if "amdp" in loaded:
            amdp_id, amdp, partition = loaded["amdp"]
        elif method == "qlambda":
            out, amdp, partition = run_knowledge_amdp(preset.amdp)
            amdp_id = out.id
            outputs.append(out)
        else:
            if "exploration" in loaded:
                explore_id, exploration, partition = loaded["exploration"]
            else:
                out, exploration = run_explore(preset.explore, seed, report)
                explore_id = out.id
                partition = partitions(preset.explore)[0]
                outputs.append(out)
            out, amdp = run_amdp(explore_id, exploration, partition, preset.amdp)
            amdp_id = out.id
            outputs.append(out)
        out, solved = run_solve(amdp_id, amdp, preset.solve)
        outputs.append(out)
        abstraction = Abstraction(out.id, partition, amdp, solved.values)
    outputs.append(run_train(method, preset, seed, abstraction, report))
    return outputs


def _shaped_by_amdp(method: str, preset: Preset | FlagPreset | LPSAPreset) -> bool:
    return method == "upsa" or (method == "qlambda" and preset.amdp.abstraction != "none")


def _lpsa_job(method: str, preset: LPSAPreset, seed: int, loaded: dict, report) -> list[StageOutput]:
    """Chapter 5: the abstract agent (for ``abstract``, or first for ``lpsa`` when none is stored), then LPSA."""
    if method == "dqn":
        return [run_train(method, preset, seed, None, report)]
    vae_id, vae_weights, latent = loaded["vae"]
    outputs = []
    abstract = loaded.get("abstract")
    if abstract is None:
        outputs.append(run_train("abstract", preset, seed, LatentAbstraction(vae_id, vae_weights, latent), report))
        if method == "abstract":
            return outputs
        abstract = (outputs[0].id, torch.load(io.BytesIO(outputs[0].artifacts["q_network.pt"])))
    outputs.append(run_train(method, preset, seed, LatentAbstraction(abstract[0], vae_weights, latent, abstract[1]),
                             report))
    return outputs


def _chain(store: RunStore, method: str, preset: Preset, seed: int) -> list[tuple]:
    """The stages (kind, config, parents) that one seed's training consists of, upstream first."""
    chain: list[tuple] = []
    parents: tuple[str, ...] = ()
    upstream_stages = []
    if isinstance(preset, LPSAPreset):
        if method == "dqn":
            return [("train", train_config(method, preset, seed), ())]
        abstract = ("train", train_config("abstract", preset, seed), (store.get(preset.vae_id)["id"],))
        if method == "abstract":
            return [abstract]
        return [abstract, ("train", train_config(method, preset, seed), (store.stage_id(*abstract),))]
    if method == "upsa":
        upstream_stages = [("explore", explore_config(preset.explore, seed)), ("amdp", dataclasses.asdict(preset.amdp)),
                           ("solve", dataclasses.asdict(preset.solve))]
    elif _shaped_by_amdp(method, preset):
        upstream_stages = [("amdp", dataclasses.asdict(preset.amdp)), ("solve", dataclasses.asdict(preset.solve))]
    for kind, config in upstream_stages:
        chain.append((kind, config, parents))
        parents = (store.stage_id(kind, config, parents),)
    return [*chain, ("train", train_config(method, preset, seed), parents)]


def _plan(store: RunStore, chain: list[tuple], force: bool) -> tuple[list[tuple], dict]:
    """The stages of ``chain`` still to compute, and the deepest finished upstream stage, loaded."""
    done = [store.find_done(*link) is not None for link in chain]
    if done[-1] and not force:
        return [], {}
    loaded: dict = {}
    last_done = max((i for i, d in enumerate(done[:-1]) if d), default=-1)
    if last_done >= 0:
        sid = store.stage_id(*chain[last_done])
        kind = chain[last_done][0]
        if kind == "train":  # LPSA's abstract agent
            loaded["abstract"] = (sid, torch_artifact(store, sid, "q_network.pt"))
        elif kind == "solve":
            loaded["abstraction"] = load_abstraction(store, sid)
        elif kind == "amdp":
            loaded["amdp"] = (sid, *load_amdp(store, sid))
        else:
            loaded["exploration"] = (sid, *load_exploration(store, sid))
    return chain[last_done + 1:], loaded


def train_stage(store: RunStore, method: str, preset: Preset | FlagPreset | LPSAPreset, seeds: list[int], *,
                jobs: int = 1, force: bool = False, report: Report | None = None) -> list[dict]:
    """Train ``method`` for each seed, running (or reusing) the upstream stages it needs."""
    check_method(method, preset.explore.env if isinstance(preset, Preset) else preset.env)
    if isinstance(preset, LPSAPreset):
        preset = replace(preset, device=pick_device(preset.device))
    vae = load_vae(store, preset.vae_id) if method in ("abstract", "lpsa") else None  # may raise, writes nothing
    chains = {seed: _chain(store, method, preset, seed) for seed in seeds}
    plans = {seed: _plan(store, chains[seed], force) for seed in seeds}  # loads: may raise, writes nothing
    if vae is not None:
        for _, loaded in plans.values():
            loaded["vae"] = vae
    to_run = {seed: plan for seed, plan in plans.items() if plan[0]}
    started = {seed: [store.start(kind, config, parents, seed=seed) for kind, config, parents in chain]
               for seed, (chain, _) in to_run.items()}

    def finish(outputs: list[StageOutput]) -> None:
        for out in outputs:
            write_output(store, out)

    def failed(seed: int, error: BaseException) -> None:
        for sid in started[seed]:
            if store.get(sid)["status"] != "done":
                store.fail(sid, f"{type(error).__name__}: {error}")

    with store.beating([sid for ids in started.values() for sid in ids]):
        if jobs <= 1 or len(to_run) <= 1:
            for seed, (_, loaded) in to_run.items():
                try:
                    finish(seed_job(method, preset, seed, loaded, report))
                except BaseException as error:
                    failed(seed, error)
                    raise
        else:
            _run_parallel(method, preset, to_run, jobs, report, finish, failed)

    return [{**store.get(store.stage_id(*chains[seed][-1])), "reused": seed not in to_run} for seed in seeds]


def _run_parallel(method, preset, to_run: dict, jobs: int, report, finish, failed) -> None:
    context = multiprocessing.get_context("spawn")  # fork and torch's threads do not mix
    with context.Manager() as manager, ProcessPoolExecutor(max_workers=jobs, mp_context=context) as pool:
        progress = manager.Queue()
        futures = {pool.submit(seed_job, method, preset, seed, loaded, progress, CODE_VERSION): seed
                   for seed, (_, loaded) in to_run.items()}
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
                    finish(future.result())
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


def parse_seeds(seed: int | None, seeds: str | None) -> list[int]:
    """``--seed 3`` → [3]; ``--seeds 0-9`` → [0..9]; ``--seeds 1,4,7`` → [1, 4, 7]."""
    if seeds is None:
        return [0 if seed is None else seed]
    try:
        result: list[int] = []
        for part in seeds.split(","):
            first, _, last = part.partition("-")
            result += list(range(int(first), int(last or first) + 1))
    except ValueError:
        raise AbshapeError(f"seeds '{seeds}' are malformed; write e.g. --seeds 0-9 or --seeds 1,4,7") from None
    if not result or min(result) < 0:
        raise AbshapeError(f"seeds '{seeds}' must be non-negative integers, e.g. --seeds 0-9")
    return sorted(set(result))

# -- reading results: metrics, curves, figures, exports ---------------------------------------------

def metrics_frame(store: RunStore, stage_id: str) -> pd.DataFrame:
    """A stage's metrics, wide: one row per step (episode), one column per key."""
    rows = store.metrics(stage_id)
    if not rows:
        return pd.DataFrame()
    return pd.DataFrame(rows).pivot(index="step", columns="key", values="value").rename_axis(columns=None)


def upstream(store: RunStore, train: dict) -> list[dict]:
    """A UPSA training run's explore, amdp and solve stages (empty for other methods)."""
    chain, stage = [], train
    while stage["parents"]:
        stage = store.get(stage["parents"][0])
        chain.insert(0, stage)
    return chain


def run_curve(store: RunStore, train: dict) -> RunCurve:
    m = metrics_frame(store, train["id"])
    stages = upstream(store, train)
    offset = sum(s["duration_s"] for s in stages)
    explore = metrics_frame(store, stages[0]["id"]) if stages else pd.DataFrame({"return": [], "time_s": []})
    return RunCurve(env=train["config"]["env"], label=run_label(train["config"]), seed=train["seed"],
                    returns=m["return"].to_numpy(), times=offset + m["time_s"].to_numpy(),
                    explore_returns=explore["return"].to_numpy(), explore_times=explore["time_s"].to_numpy(),
                    explore_end=offset if stages else None)


def select_runs(store: RunStore, run_ids: list[str] | None, env: str | None) -> list[dict]:
    """The given training runs, or for each environment and label (:func:`run_label`) the newest group
    of seeds (same configuration but the seed)."""
    if run_ids:
        runs = [done_stage(store, rid, "train") for rid in run_ids]
    else:
        groups: dict[tuple[str, str], list[dict]] = {}
        for stage in store.stages(kind="train", status="done"):  # newest first
            config = stage["config"]
            if env and config["env"] != env:
                continue
            key = json.dumps({k: v for k, v in config.items() if k != "seed"}, sort_keys=True)
            newest = groups.setdefault((config["env"], run_label(config)), [])
            if not newest or newest[0]["group"] == key:
                newest.append({**stage, "group": key})
        runs = [run for group in groups.values() for run in group]
    if not runs:
        where = f" for {env}" if env else ""
        raise AbshapeError(f"no finished training runs{where}; run `abshape train` first")
    return runs


def run_label(config: dict) -> str:
    """What a training run is, for legends: its method, with its ω where that is not the preset's (a
    variant is a curve of its own), or for Q(λ) its abstraction."""
    method = config["method"]
    if method != "qlambda":
        omega = config.get("shaping", {}).get("omega")
        if omega is not None and omega != domain_preset(config["env"]).shaping.omega:
            return f"{method} (ω = {omega:g})"
        return method
    return {"none": "Q(λ)", "rooms": "rooms"}.get(config["abstraction"], f"{config['tile']}×{config['tile']} tiles")


def episode_curve(store: RunStore, train: dict) -> EpisodeCurve:
    seconds = train["duration_s"] + sum(s["duration_s"] for s in upstream(store, train))
    return EpisodeCurve(env=train["config"]["env"], label=run_label(train["config"]), seed=train["seed"],
                        returns=metrics_frame(store, train["id"])["return"].to_numpy(), seconds=seconds)


FIGURES = ("curves", "timing", "maps", "partition")


def plot_stage(store: RunStore, run_ids: list[str] | None, env: str | None, out: Path, window: int,
               figure: str = "curves") -> list[Path]:
    """``curves``: Fig 4.4 for DQN/MRL/UPSA runs, Fig 3.3 for Q(λ) runs; ``timing``: Fig 3.4."""
    if figure not in ("curves", "timing"):
        raise AbshapeError(f"unknown figure '{figure}'; choose one of: {', '.join(FIGURES)}")
    runs = select_runs(store, run_ids, env)
    tabular = [run["config"]["method"] == "qlambda" for run in runs]
    if any(tabular) and not all(tabular):
        raise AbshapeError("Q(λ) runs (Flag Collection) and DQN runs have different axes; plot them apart with --env")
    if figure == "timing":
        if not all(tabular):
            raise AbshapeError("--figure timing is Fig 3.4, for Q(λ) runs on Flag Collection")
        return plot_timing([episode_curve(store, run) for run in runs], out)
    if all(tabular):
        return plot_episodes([episode_curve(store, run) for run in runs], out)
    car = [run["config"]["env"] == CAR_RACING for run in runs]
    if any(car) and not all(car):
        raise AbshapeError("CarRacing runs are plotted against episodes, the others against time; plot them apart with --env")
    if all(car):
        return plot_episodes([episode_curve(store, run) for run in runs], out, window) + [steps_table(runs, out)]
    return plot_comparison([run_curve(store, run) for run in runs], out, window=window)


def steps_table(runs: list[dict], out: Path) -> Path:
    """Table 5.3: agent steps per second of each method (mean ± 95 % CI over its runs), as markdown."""
    lines = ["| agent | runs | agent steps per second |", "|---|---|---|"]
    for label in sorted({run_label(r["config"]) for r in runs}):
        rates = np.array([[r["summary"]["steps_per_s"]] for r in runs if run_label(r["config"]) == label])
        mean, half = mean_ci(rates)
        spread = "" if np.isnan(half[0]) else f" ± {half[0]:.2f}"
        lines.append(f"| {label} | {len(rates)} | {mean[0]:.2f}{spread} |")
    path = out.with_name(out.name + "-steps-per-second.md")
    path.write_text("\n".join(lines) + "\n")
    return path


def plot_maps_stage(out: Path) -> list[Path]:
    """Fig 3.1: the six shipped maps (needs no run store)."""
    return plot_maps({name: load_layout(name) for name in MAPS}, out)


def plot_partition_stage(cfg: KnowledgeAMDPConfig, out: Path) -> list[Path]:
    """Fig 3.2: a map with its tiling (or rooms) drawn over it (needs no run store)."""
    layout = parse_layout(cfg.layout, cfg.env)
    if cfg.abstraction == "tiling":
        return plot_partition(layout, tile_partition(layout, cfg.tile), f"{cfg.env}: {cfg.tile}×{cfg.tile} tiles", out)
    if cfg.abstraction == "rooms":
        return plot_partition(layout, room_partition(layout), f"{cfg.env}: hand-labelled rooms", out)
    raise AbshapeError("--figure partition needs --tiling K or --abstraction rooms")


def export_stage(store: RunStore, run_id: str, out_dir: Path) -> list[Path]:
    """Write a stage's metrics (CSV), record (JSON) and artifacts (.npz, .json, .pt) into ``out_dir``."""
    stage = store.get(run_id)
    contents = {name: store.read_artifact(stage["id"], name) for name in
                (a["name"] for a in store.artifacts(stage["id"]))}  # verify every checksum before writing
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = [out_dir / "stage.json"]
    paths[0].write_text(json.dumps(stage, indent=2, default=str))
    frame = metrics_frame(store, stage["id"])
    if not frame.empty:
        paths.append(out_dir / "metrics.csv")
        frame.to_csv(paths[-1], index_label="episode")
    for name, data in contents.items():
        paths.append(out_dir / name)
        paths[-1].write_bytes(data)
    return paths
