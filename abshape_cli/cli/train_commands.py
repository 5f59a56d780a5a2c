"""``train`` (a method, some seeds, every upstream stage run or reused) and ``sweep`` (a grid of them)."""

from __future__ import annotations

import json
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, cast

import typer
from rich.console import Console
from rich.table import Table

from abshape_cli import CODE_VERSION, requests
from abshape_cli.cli.help import (
    ABSTRACTION_HELP,
    BOUNDS_HELP,
    BUILT,
    CAR,
    CONTROL,
    DEVICE_HELP,
    EPISODES_HELP,
    EXECUTOR_HELP,
    EXPLORE_PARTITIONS_HELP,
    EXPLORE_REPEAT_HELP,
    FLAG,
    GOAL_HELP,
    GRID_HELP,
    JOBS_HELP,
    MAP_HELP,
    NAMES_HELP,
    OMEGA_HELP,
    PARTITIONS_HELP,
    PRESET_HELP,
    PROFILE_HELP,
    RAY_ADDRESS_HELP,
    REWARD_HELP,
    SCALE_HELP,
    TASK,
    TILING_HELP,
    UNSEEN_HELP,
    UPSA,
    CheckpointEvery,
    ConfigFile,
    Force,
    Json,
    Seed,
    Settings,
    Store,
    control,
    profiles,
)
from abshape_cli.cli.runs_commands import short_envs
from abshape_cli.cli.shell import pipeline, progress_bars, show, user_errors
from abshape_cli.errors import AbshapeError
from abshape_cli.store import existing_store, open_store, store_exists, store_path

Seeds = Annotated[str | None, typer.Option(help="Several seeds, instead of --seed: 0-9 or 1,4,7.")]
Jobs = Annotated[int | None, typer.Option(help=JOBS_HELP)]
Executor = Annotated[str, typer.Option(help=EXECUTOR_HELP)]
RayAddress = Annotated[str | None, typer.Option(help=RAY_ADDRESS_HELP)]
TensorBoard = Annotated[Path | None, typer.Option("--tensorboard", metavar="DIR", help="Also write each training stage's episodic return, shaped return, length, SPS, TD loss and evaluation return as a TensorBoard run under DIR, against environment steps (needs pip install 'abshape\\[tensorboard]').")]


@contextmanager
def tensorboard_log(folder: Path | None, store) -> Iterator[list]:
    """Within the block, each training stage written is logged to TensorBoard under ``folder``; the ids put
    in the list it yields (the command's training stages) are logged at its end where they were reused."""
    if folder is None:
        yield []
        return
    from abshape_cli.pipeline.tensorboard import TensorBoardLog
    from abshape_cli.pipeline.writing import observing

    log, ids = TensorBoardLog(folder), cast(list[str], [])
    with observing(log):
        yield ids
    log.stored(store, ids)


def train(method: Annotated[str, typer.Option(help="dqn, upsa, mrl; qlambda (Flag Collection); abstract or lpsa (CarRacing).")] = "upsa",
          env: Annotated[str | None, typer.Option("--env", help="Environment id (default: MountainCar-v0, or the environment of the stage given with --explore/--amdp/--solve).")] = None,
          seed: Seed = None, seeds: Seeds = None, jobs: Jobs = None, executor: Executor = "local",
          ray_address: RayAddress = None,
          batch_seeds: Annotated[bool, typer.Option("--batch-seeds/--no-batch-seeds", help="dqn, upsa, mrl: train several seeds in one process, one batched update for all (bit for bit the same runs, several times faster); with --jobs, one batch per worker.")] = True,
          checkpoint_every: CheckpointEvery = 60.0,
          episodes: Annotated[int | None, typer.Option(help=EPISODES_HELP)] = None,
          omega: Annotated[float | None, typer.Option(help=OMEGA_HELP)] = None,
          partitions: Annotated[str | None, typer.Option("--partitions", rich_help_panel=CONTROL, help=PARTITIONS_HELP)] = None,
          names: Annotated[str | None, typer.Option("--names", rich_help_panel=CONTROL, help=NAMES_HELP)] = None,
          action_repeat: Annotated[int | None, typer.Option(rich_help_panel=CONTROL, help=f"Ground steps per learner action (default: {TASK.shaping.action_repeat}).")] = None,
          preset_rules: Annotated[str | None, typer.Option("--preset", rich_help_panel=UPSA, help=PRESET_HELP)] = None,
          bounds: Annotated[str | None, typer.Option("--bounds", rich_help_panel=UPSA, help=BOUNDS_HELP)] = None,
          shape_on: Annotated[str | None, typer.Option(rich_help_panel=CONTROL, help=f"When the shaping is paid: every-step or abstract-change (default: {TASK.shaping.shape_on}).")] = None,
          explore_episodes: Annotated[int | None, typer.Option(rich_help_panel=UPSA, help=f"Exploration episodes (default, Table 4.1: {control(lambda p: p.explore.episodes)}).")] = None,
          explore_partitions: Annotated[str | None, typer.Option("--explore-partitions", rich_help_panel=UPSA, help=EXPLORE_PARTITIONS_HELP)] = None,
          explore_action_repeat: Annotated[int | None, typer.Option(rich_help_panel=UPSA, help=EXPLORE_REPEAT_HELP)] = None,
          goal: Annotated[str | None, typer.Option(rich_help_panel=UPSA, help=GOAL_HELP)] = None,
          reward: Annotated[str | None, typer.Option(rich_help_panel=UPSA, help=REWARD_HELP)] = None,
          unseen: Annotated[str | None, typer.Option(rich_help_panel=UPSA, help=UNSEEN_HELP)] = None,
          scale: Annotated[str | None, typer.Option(rich_help_panel=UPSA, help=SCALE_HELP)] = None,
          revise: Annotated[bool | None, typer.Option("--revise/--no-revise", rich_help_panel=UPSA, help="Extend and re-solve the AMDP with the learner's transitions (default: --revise).")] = None,
          allow_flat_potential: Annotated[bool, typer.Option("--allow-flat-potential", rich_help_panel=UPSA, help="upsa, qlambda: train even when the solved AMDP's values are all equal (the shaping then changes nothing).")] = False,
          tiling: Annotated[int | None, typer.Option("--tiling", rich_help_panel=FLAG, help=TILING_HELP)] = None,
          abstraction: Annotated[str | None, typer.Option("--abstraction", rich_help_panel=FLAG, help=ABSTRACTION_HELP)] = None,
          map_file: Annotated[str | None, typer.Option("--map", rich_help_panel=FLAG, help=MAP_HELP)] = None,
          profile: Annotated[str | None, typer.Option("--profile", rich_help_panel=CAR, help=PROFILE_HELP + " (default: small)")] = None,
          vae: Annotated[str | None, typer.Option("--vae", rich_help_panel=CAR, help="abstract / lpsa: id of a finished train-vae (worldmodels: optional, else its rollouts and VAE are run or reused).")] = None,
          abstract_episodes: Annotated[int | None, typer.Option(rich_help_panel=CAR, help=f"lpsa: the abstract agent's episodes (default, by profile: {profiles(lambda p: p.abstract.episodes)}).")] = None,
          generations: Annotated[int | None, typer.Option(rich_help_panel=CAR, help=f"worldmodels: CMA-ES generations (default, by profile: {profiles(lambda p: p.controller.generations)}).")] = None,
          population: Annotated[int | None, typer.Option(rich_help_panel=CAR, help=f"worldmodels: CMA-ES population, at least 2 (default, by profile: {profiles(lambda p: p.controller.population)}; World Models: 64).")] = None,
          episodes_per_member: Annotated[int | None, typer.Option(rich_help_panel=CAR, help=f"worldmodels: episodes averaged into a member's fitness (default, by profile: {profiles(lambda p: p.controller.episodes_per_member)}; §5.13.1: 4).")] = None,
          device: Annotated[str | None, typer.Option(rich_help_panel=CAR, help=f"dqn / lpsa: where the CNN ground agent learns: {DEVICE_HELP}")] = None,
          explore_id: Annotated[str | None, typer.Option("--explore", rich_help_panel=BUILT, help="upsa: train on this finished exploration (its AMDP and solve are built or reused).")] = None,
          amdp_id: Annotated[str | None, typer.Option("--amdp", rich_help_panel=BUILT, help="upsa, qlambda: train on this finished AMDP (solved or reused first).")] = None,
          solve_id: Annotated[str | None, typer.Option("--solve", rich_help_panel=BUILT, help="upsa, qlambda: shape with this finished solve.")] = None,
          settings: Settings = None, config_file: ConfigFile = None, tensorboard: TensorBoard = None,
          force: Force = False, store: Store = None, as_json: Json = False) -> None:
    """Train DQN (plain, UPSA, MRL) on a control task, Q(λ) on Flag Collection (plain, tiles, rooms), or on
    CarRacing the abstract agent, the CNN DQN, LPSA and World Models.

    Upstream stages (explore → build-amdp → solve) are run or reused first."""
    with user_errors(as_json):
        chosen = requests.seeds(seed, seeds)
        requests.check_executor(jobs, executor, ray_address)
        requests.check_tensorboard(tensorboard)
        options = {"episodes": episodes, "explore_episodes": explore_episodes,
                   "partitions": requests.bins(partitions, "partitions"),
                   "explore_partitions": requests.bins(explore_partitions, "explore_partitions"), "names": names,
                   "goal": goal, "reward": reward, "explore_action_repeat": explore_action_repeat,
                   "action_repeat": action_repeat, "unseen": unseen, "revise": revise, "shape_on": shape_on,
                   "omega": omega, "scale": scale, "tiling": tiling, "abstraction": abstraction, "map_file": map_file,
                   "abstract_episodes": abstract_episodes, "device": device, "profile": profile,
                   "generations": generations, "population": population, "episodes_per_member": episodes_per_member,
                   "bounds": bounds, "preset": preset_rules}
        request = requests.train_request(method, env, chosen, options, config_file=config_file, settings=settings,
                                         built={"explore": explore_id, "amdp": amdp_id, "solve": solve_id, "vae": vae},
                                         store=store)
        requests.check_run_options(request.method, request.preset.env, checkpoint_every=checkpoint_every,
                                   default_checkpoint_every=60.0, batch_seeds=batch_seeds)
        if request.reads_store:  # an input's id prefix is resolved in an existing store
            run_store = existing_store(store)
        else:
            if not store_exists(store):  # a refusal creates no store: check against an empty one first
                pipeline().check_training(request.method, request.preset, chosen,
                                          allow_flat_potential=allow_flat_potential)
            run_store = open_store(store)
        with progress_bars(as_json) as report, tensorboard_log(tensorboard, run_store) as logged:
            result = pipeline().train_stage(run_store, request.method, request.preset, chosen, inputs=request.inputs,
                                            after=request.after, jobs=jobs, batch_seeds=batch_seeds, force=force,
                                            allow_flat_potential=allow_flat_potential, report=report,
                                            executor=executor, ray_address=ray_address,
                                            checkpoint_every=checkpoint_every)
            logged += [r["id"] for r in (result if isinstance(result, list) else [result])]
    show(result, as_json)


def sweep(method: Annotated[list[str] | None, typer.Option("--method", help="Methods to train (repeatable, or comma-separated): dqn, upsa, mrl; qlambda (Flag Collection); abstract, lpsa (CarRacing) (default: upsa).")] = None,
          env: Annotated[list[str] | None, typer.Option("--env", help="Environments (repeatable, or comma-separated) (default: MountainCar-v0).")] = None,
          grid: Annotated[list[str] | None, typer.Option("--grid", help=GRID_HELP)] = None,
          seed: Seed = None, seeds: Seeds = None,
          episodes: Annotated[int | None, typer.Option(help="Training episodes of every method's learner (default: each preset's, as train --episodes).")] = None,
          executor: Executor = "local", ray_address: RayAddress = None, jobs: Jobs = None,
          batch_seeds: Annotated[bool, typer.Option("--batch-seeds/--no-batch-seeds", help="dqn, upsa, mrl: train seeds batched, as train does, those of every point on one environment and DQN configuration together (one batch per task).")] = True,
          checkpoint_every: CheckpointEvery = 60.0,
          allow_flat_potential: Annotated[bool, typer.Option("--allow-flat-potential", help="upsa, qlambda: train even when a solved AMDP's values are all equal.")] = False,
          dry_run: Annotated[bool, typer.Option("--dry-run", help="List every stage the sweep would run and every one it would reuse; write nothing.")] = False,
          preset_rules: Annotated[str | None, typer.Option("--preset", help=PRESET_HELP)] = None,
          profile: Annotated[str, typer.Option("--profile", rich_help_panel=CAR, help=PROFILE_HELP)] = "small",
          vae: Annotated[str | None, typer.Option("--vae", rich_help_panel=CAR, help="abstract / lpsa: id of a finished train-vae.")] = None,
          settings: Settings = None, config_file: ConfigFile = None, tensorboard: TensorBoard = None,
          store: Store = None, as_json: Json = False) -> None:
    """Train a grid in one call: methods × environments × --grid values × seeds, on either executor.

    Stages already in the store are reused, so an interrupted sweep continues where it stopped, and a
    stage that several points share (one exploration under several ω) is computed once. A --grid key
    that changes none of a method's stages (ω for plain DQN) leaves that method one point; one that
    changes no stage at all is refused. --json gives every point with every stage id of its chain under
    "points", and under "statistics" the table the sweep prints (null for a dry run)."""
    with user_errors(as_json):
        chosen = requests.seeds(seed, seeds)
        requests.check_executor(jobs, executor, ray_address)
        requests.check_tensorboard(tensorboard)
        if tensorboard is not None and dry_run:
            raise AbshapeError("--tensorboard logs the stages a sweep trains; a --dry-run trains none")
        asked = requests.sweep_requests(requests.listed(method), requests.listed(env), episodes=episodes,
                                        profile=profile, config_file=config_file, settings=settings,
                                        rules=preset_rules)
        requests.check_run_options("dqn", None, checkpoint_every=checkpoint_every, default_checkpoint_every=60.0,
                                   batch_seeds=True)  # finite seconds; the sweep's methods differ in the rest
        points = pipeline_sweep().sweep_points(asked, requests.grid(grid or [], [config for _, config in asked],
                                                                    settings, config_file))
        run_store = _sweep_store(store, dry_run, vae is not None)  # the grid's values checked: now a store
        with progress_bars(as_json or dry_run, prune=True) as report, tensorboard_log(tensorboard, run_store) as logged:
            records = pipeline_sweep().sweep(run_store, points, chosen, inputs={"vae": vae}, executor=executor,
                                             ray_address=ray_address, jobs=jobs, batch_seeds=batch_seeds,
                                             allow_flat_potential=allow_flat_potential, dry_run=dry_run,
                                             report=report, checkpoint_every=checkpoint_every)
            logged += [r["id"] for r in records if r.get("status") == "done" or r.get("reused")]
    statistics = None if dry_run else sweep_statistics(run_store, records)
    if as_json:
        typer.echo(json.dumps({"points": records, "statistics": statistics}, default=str, indent=2))
        return
    _show_sweep(records, dry_run)
    if statistics:
        from abshape_cli.cli.plot_commands import print_statistics

        print_statistics(statistics)


def sweep_statistics(run_store, records: list[dict]) -> list[dict]:
    """The ``plot --stats`` rows of the sweep's finished training runs: per environment, every point's
    curve against the unshaped learner where the sweep has it (else the first curve)."""
    ids = list(dict.fromkeys(r["id"] for r in records if r.get("reused") or r.get("status") == "done"))
    if not ids:
        return []
    from abshape_cli import results

    groups = results.group_runs(results.select_runs(run_store, ids, None))
    return results.group_statistics(run_store, groups)


def pipeline_sweep():
    """:mod:`abshape_cli.pipeline.sweep`, imported once the options are checked (it brings torch)."""
    from abshape_cli.pipeline import sweep as sweeps

    return sweeps


def _sweep_store(path, dry_run: bool, needs_existing: bool):
    """A dry run reads the store if there is one and creates none; a sweep on --vae needs the store it is in."""
    if dry_run and not (store_path(path) / "index.db").exists() and not needs_existing:
        from registry import RunStore

        return RunStore(memory=True, code_version=CODE_VERSION)  # nothing stored yet: everything would run
    return existing_store(path) if dry_run or needs_existing else open_store(path)


def _show_sweep(records: list[dict], dry_run: bool) -> None:
    table = Table("id", "method", "env", "seed", "grid", "action" if dry_run else "status", "upstream stages",
                  box=None, pad_edge=False, header_style="bold")
    envs = short_envs([r["env"] for r in records])
    for r in records:
        said = [s["action"] if dry_run else "reused" if s["reused"] else s["status"] for s in r["stages"][:-1]]
        table.add_row(r["id"][:8], r["method"], envs[r["env"]], str(r["seed"]),
                      " ".join(f"{k}={v}" for k, v in r["grid"].items()),
                      r["action"] if dry_run else "reused" if r["reused"] else r["status"],
                      ", ".join(f"{said.count(w)} {w}" for w in dict.fromkeys(said)))
    Console().print(table)
    stages = {s["id"]: s for r in records for s in r["stages"]}
    if dry_run:
        run = sum(s["action"] != "reuse" for s in stages.values())
        typer.echo(f"would run {run} stages and reuse {len(stages) - run} (dry run: nothing written)")
    else:
        reused = sum(s["reused"] for s in stages.values())
        typer.echo(f"{len(stages) - reused} stages computed, {reused} reused")
