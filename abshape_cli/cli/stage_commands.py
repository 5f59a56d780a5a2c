"""The single-stage commands: ``explore``, ``build-amdp``, ``solve`` and ``train-vae``, each one stage
computed (or reused) and printed."""

from __future__ import annotations

from typing import Annotated

import typer

from abshape_cli import requests
from abshape_cli.cli.help import (
    DEVICE_HELP,
    EXPLORE_REPEAT_HELP,
    GAMMA_HELP,
    GOAL_HELP,
    PROFILE_HELP,
    REWARD_HELP,
    TASK,
    UNSEEN_HELP,
    Abstraction,
    Bounds,
    ConfigFile,
    Env,
    ExplorePartitions,
    Force,
    Json,
    MapFile,
    Names,
    Partitions,
    Preset,
    Profile,
    Seed,
    Settings,
    Store,
    Tiling,
    control,
    profiles,
    text,
)
from abshape_cli.cli.shell import pipeline, progress_bars, show, user_errors
from abshape_cli.envs import env_family
from abshape_cli.errors import AbshapeError
from abshape_cli.presets import lpsa_preset, preset
from abshape_cli.store import existing_store, open_store, stored_preset


def explore(env: Env = "MountainCar-v0", partitions: Partitions = None, explore_partitions: ExplorePartitions = None,
            episodes: Annotated[int | None, typer.Option(help=f"Exploration episodes (default, Table 4.1: {control(lambda p: p.explore.episodes)}; CarRacing rollouts, by profile: {profiles(lambda p: p.rollouts.episodes)}).")] = None,
            epsilon: Annotated[float | None, typer.Option(help=f"ε of the least-count policy (default: {text(TASK.explore.epsilon)}, ours).")] = None,
            action_repeat: Annotated[int | None, typer.Option(help=EXPLORE_REPEAT_HELP)] = None,
            names: Names = None, bounds: Bounds = None, preset_rules: Preset = None,
            profile: Annotated[str, typer.Option("--profile", rich_help_panel="CarRacing", help=PROFILE_HELP)] = "small",
            settings: Settings = None,
            config_file: ConfigFile = None,
            seed: Seed = None, force: Force = False, store: Store = None, as_json: Json = False) -> None:
    """Explore without learning and record every abstract transition (thesis §4.2.2); on CarRacing,
    random rollouts for the VAE (§5.10)."""
    with user_errors(as_json):
        [chosen] = requests.seeds(seed, None)
        if env_family(env) not in requests.EXPLORE_OPTIONS:
            raise AbshapeError("Flag Collection AMDPs come from domain knowledge, not exploration: "
                               f"abshape build-amdp --env {env} --tiling 5")
        stage, keys = requests.EXPLORE_OPTIONS[env_family(env)]
        options = {"partitions": requests.bins(partitions, "partitions"),
                   "explore_partitions": requests.bins(explore_partitions, "explore_partitions"),
                   "episodes": episodes, "epsilon": epsilon, "action_repeat": action_repeat, "names": names,
                   "bounds": bounds, "preset": preset_rules}
        base = requests.base_preset(env, rules=preset_rules, names_text=names, profile=profile)
        cfg, sources = requests.configure(base, env, options, keys, config_file, settings)
        requests.check_stage_settings(sources, (stage, "amdp") if stage == "explore" and cfg.explore.stop == "coverage"
                                      else (stage,), "explore", "it explores only (build-amdp and solve come next)")
        pipeline().check_upstream_stage(stage, cfg)  # before the store is opened (and so created)
        with progress_bars(as_json) as report:
            result = pipeline().run_stage(open_store(store), stage, cfg, chosen, force=force, report=report)
    show(result, as_json)


def build_amdp(explore_id: Annotated[str | None, typer.Option("--explore", help="Id of a finished explore stage (UPSA).")] = None,
               reward: Annotated[str | None, typer.Option(help=REWARD_HELP)] = None,
               goal: Annotated[str | None, typer.Option(help=GOAL_HELP)] = None,
               env: Annotated[str | None, typer.Option("--env", help="Flag Collection map to build a domain-knowledge AMDP for.")] = None,
               tiling: Tiling = None, abstraction: Abstraction = None, map_file: MapFile = None,
               settings: Settings = None, config_file: ConfigFile = None,
               force: Force = False, store: Store = None, as_json: Json = False) -> None:
    """Build the AMDP: from an exploration (thesis §4.2.3–4.2.5) or, on Flag Collection, from domain knowledge (§3.2)."""
    with user_errors(as_json):
        if explore_id is not None:
            if env or tiling or abstraction or map_file:
                raise AbshapeError("--explore builds a UPSA AMDP; --env/--tiling/--abstraction/--map are for Flag Collection")
            run_store = existing_store(store)
            base = stored_preset(run_store, explore_id, "explore")
            if getattr(base, "amdp", None) is None:  # CarRacing's rollouts: frames for the VAE, no abstract states
                raise AbshapeError(f"run {run_store.get(explore_id)['id']} is a CarRacing exploration (random rollouts, the "
                                   f"VAE's frames): it feeds train-vae, not build-amdp: abshape train-vae --explore {explore_id}")
            cfg, sources = requests.configure(base, base.env, {"reward": reward, "goal": goal},
                                              {"reward": "amdp.reward_mode", "goal": "amdp.goal"}, config_file, settings)
            requests.check_stage_settings(sources, ("amdp",), "build-amdp --explore", "the exploration is stored")
            result = pipeline().run_stage(run_store, "amdp", cfg, parent=explore_id, force=force)
        elif env is not None and env_family(env) == "flag":
            if reward or goal:
                raise AbshapeError("--reward and --goal are for UPSA AMDPs; a Flag Collection AMDP's are fixed (§3.2)")
            cfg, sources = requests.configure(preset(env, map_file=map_file, abstraction=abstraction, tile=tiling), env,
                                              {}, {}, config_file, settings)
            requests.check_stage_settings(sources, ("amdp",), "build-amdp", "it builds the map's AMDP only")
            pipeline().check_upstream_stage("knowledge-amdp", cfg)  # before the store is opened (and so created)
            result = pipeline().run_stage(open_store(store), "knowledge-amdp", cfg, force=force)
        else:
            raise AbshapeError("give --explore ID (UPSA) or --env abshape/FlagCollection-<map>-v0 with --tiling K or "
                               "--abstraction rooms" + (f"; '{env}' is not a Flag Collection map" if env else ""))
    show(result, as_json)


def solve(amdp_id: Annotated[str, typer.Option("--amdp", help="Id of a finished build-amdp stage.")],
          gamma: Annotated[float | None, typer.Option(help=GAMMA_HELP)] = None,
          tol: Annotated[float | None, typer.Option(help=f"Stop when no value changes by more than this (default: {text(TASK.solve.tol)}).")] = None,
          unseen: Annotated[str | None, typer.Option(help=UNSEEN_HELP)] = None,
          settings: Settings = None, config_file: ConfigFile = None,
          force: Force = False, store: Store = None, as_json: Json = False) -> None:
    """Solve the AMDP by value iteration: V over abstract states (thesis §4.3)."""
    with user_errors(as_json):
        run_store = existing_store(store)
        base = stored_preset(run_store, amdp_id, "amdp")
        cfg, sources = requests.configure(base, base.env, {"gamma": gamma, "tol": tol, "unseen": unseen},
                                          {"gamma": "solve.gamma", "tol": "solve.tol", "unseen": "solve.unseen"},
                                          config_file, settings)
        requests.check_stage_settings(sources, ("solve",), "solve", "the AMDP is stored")
        result = pipeline().run_stage(run_store, "solve", cfg, parent=amdp_id, force=force)
    show(result, as_json)


def train_vae(explore_id: Annotated[str, typer.Option("--explore", help="Id of a finished CarRacing exploration (its frames).")],
              batches: Annotated[int | None, typer.Option(help=f"Training batches (default, by profile: {profiles(lambda p: p.vae.batches)}; §5.10: 5000).")] = None,
              batch_size: Annotated[int | None, typer.Option(help=f"Frames per batch (default: {profiles(lambda p: p.vae.batch_size)}; §5.10).")] = None,
              latent: Annotated[int | None, typer.Option(help=f"Latent dimensions (default: {profiles(lambda p: p.vae.latent)}; §5.10).")] = None,
              snapshots: Annotated[str | None, typer.Option(help=f"Batches after which to keep reconstructions (default: {profiles(lambda p: p.vae.snapshots)}).")] = None,
              device: Annotated[str | None, typer.Option(help=f"Where the VAE learns: {DEVICE_HELP}")] = None,
              profile: Profile = "small", settings: Settings = None, config_file: ConfigFile = None,
              seed: Seed = None, force: Force = False, store: Store = None, as_json: Json = False) -> None:
    """Train the VAE whose encoder is LPSA's abstraction (thesis §5.10): loss curve and reconstructions as
    artifacts (Figs 5.5-5.7: see them with abshape runs export <vae-id>)."""
    with user_errors(as_json):
        [chosen] = requests.seeds(seed, None)
        options = {"batches": batches, "batch_size": batch_size, "latent": latent,
                   "snapshots": requests.snapshots(snapshots), "device": device}
        keys = {name: f"vae.{name}" for name in options} | {"device": "device"}
        cfg, sources = requests.configure(lpsa_preset(profile), "abshape/CarRacingDiscrete-v0", options, keys,
                                          config_file, settings)
        requests.check_stage_settings(sources, ("vae", "device"), "train-vae", "the rollouts are stored")
        run_store = existing_store(store)  # the settings checked first: a refusal needs no store
        with progress_bars(as_json) as report:
            result = pipeline().run_stage(run_store, "vae", cfg, chosen, parent=explore_id, force=force, report=report)
    show(result, as_json)
