"""The ``abshape`` command line: a thin shell over :mod:`abshape_cli.stages` and :mod:`abshape_cli.results`.

Each command parses its options, makes one call and prints the result (a rich table, or JSON with
``--json``). A user's mistake prints one line, ``error: …``, and exits with code 2. The modules that
need torch or matplotlib are imported inside the commands that use them, so ``abshape --help`` and
every error about the options stay fast.
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from contextlib import contextmanager
from datetime import datetime
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.table import Table
from typer.core import TyperGroup

from abshape_cli.config import FlagPreset, QLambdaConfig
from abshape_cli.errors import AbshapeError
from abshape_cli.presets import FLAG_SOLVE, LPSA_PROFILES, PRESETS, task_preset

INTERRUPTED = 130
"""The exit code of a command stopped by Ctrl-C (128 + SIGINT), as shells expect."""


def _plain_flags(command, ctx) -> None:
    """Show a boolean flag as ``--force``, not ``--force <bool>``: it takes no value."""
    for param in command.get_params(ctx):
        if getattr(param, "is_flag", False) and not getattr(param, "count", False):
            param.metavar = ""


class OneLineErrors(TyperGroup):
    """Usage errors (an unknown option, a value of the wrong type) as one line and exit code 2; boolean
    flags shown without a value in every command's help."""

    def get_command(self, ctx, cmd_name):
        command = super().get_command(ctx, cmd_name)
        if command is not None:
            _plain_flags(command, ctx)
        return command

    def get_params(self, ctx):
        params = super().get_params(ctx)
        for param in params:
            if getattr(param, "is_flag", False) and not getattr(param, "count", False):
                param.metavar = ""
        return params

    def main(self, args=None, prog_name=None, complete_var=None, standalone_mode=True, **extra):
        try:
            result = super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
            code = result if isinstance(result, int) else 0
            if code == INTERRUPTED:  # typer turns Ctrl-C into exit code 130
                raise KeyboardInterrupt
        except typer.TyperException as error:  # typer's (vendored) click usage errors
            if type(error).__name__ == "NoArgsIsHelpError":  # `abshape` alone: the help, not an error
                typer.echo(error.format_message())
                code = 0
            else:
                where = f" (see '{error.ctx.command_path} --help')" if getattr(error, "ctx", None) else ""
                typer.echo(f"error: {' '.join(error.format_message().split())}{where}", err=True)
                code = error.exit_code
        except (typer.Abort, KeyboardInterrupt):
            typer.echo("interrupted: every stage that finished is kept; run the same command again to continue",
                       err=True)
            if standalone_mode:  # the stages are recorded; torch's teardown after an interrupted run
                sys.stdout.flush()  # takes seconds, and Ctrl-C must answer within two
                sys.stderr.flush()
                os._exit(INTERRUPTED)
            code = INTERRUPTED
        if standalone_mode:
            sys.exit(code)
        return code


app = typer.Typer(cls=OneLineErrors, no_args_is_help=True, add_completion=False,
                  help="Automatic abstractions of a task, turned into potential-based reward shaping.")
runs_app = typer.Typer(cls=OneLineErrors, no_args_is_help=True, help="List, show and export stages in the run store.")
app.add_typer(runs_app, name="runs")

# -- the defaults the help shows, read from the presets (torch-free), so the help cannot drift from them.
# Help texts never contain a bare "[": typer's rich help reads "[...]" as markup and drops it ("\\[" shows one).

_DOMAINS = {"MountainCar-v0": "Mountain Car", "abshape/PuddleWorld-v0": "Puddle World", "abshape/Catcher-v0": "Catcher"}
_TASK = task_preset("MountainCar-v0")
"""What a Gymnasium task without a preset gets (ours; presets.task_preset): the same on every task."""
FLAG_OMEGA = FlagPreset.omega


def _text(value) -> str:
    if isinstance(value, tuple):
        return ",".join(map(str, value))  # as --partitions takes them
    if isinstance(value, float):
        return f"{value:g}"
    return str(value)


def _control(get: Callable[[Any], Any], other: str | None = None) -> str:
    """A control preset's value in each thesis domain (Table 4.1) and on any other task (ours, or ``other``)."""
    values = [_text(get(p)) for p in PRESETS.values()]
    rest = other or _text(get(_TASK))
    if len(set(values)) == 1 and values[0] == rest:
        return f"{rest} on every control task"
    return ", ".join([*(f"{_DOMAINS.get(env, env)} {v}" for env, v in zip(PRESETS, values)), f"other tasks {rest}"])


def _profiles(get: Callable[[Any], Any]) -> str:
    """A CarRacing value per profile: ``small 60 / paper 8000`` (or ``128 in both profiles``)."""
    values = {name: _text(get(LPSA_PROFILES[name])) for name in ("small", "paper")}
    if len(set(values.values())) == 1:
        return f"{values['small']} in both profiles"
    return " / ".join(f"{name} {value}" for name, value in values.items())


STORE_HELP = "Run store folder (default: $ABSHAPE_STORE if set, else ./abshape-runs)."
EPISODES_HELP = (f"Training episodes (default: {_control(lambda p: p.dqn.episodes)}; Flag Collection "
                 f"{QLambdaConfig().episodes}; CarRacing, by profile: {_profiles(lambda p: p.ground.episodes)}, "
                 f"--method abstract {_profiles(lambda p: p.abstract.episodes)}).")
PARTITIONS_HELP = (f"Abstract-state bins per dimension (default, Table 4.1 \"Abs. Size\": "
                   f"{_control(lambda p: p.explore.partitions, 'required')}).")
EXPLORE_PARTITIONS_HELP = (f"Exploration-state bins per dimension, coarser (default, Table 4.1 \"Exp. Size\": "
                           f"{_control(lambda p: p.explore.explore_partitions, 'required')}).")
GOAL_HELP = ("Goal expression on abstract-state centres (default, §4.6: "
             f"{_control(lambda p: json.dumps(p.amdp.goal), 'required')}).")
REWARD_HELP = f"AMDP reward: step-penalty or mean-return (default, §4.6.4: {_control(lambda p: p.amdp.reward_mode)})."
EXPLORE_REPEAT_HELP = ("Ground steps per exploratory action (default, Table 4.1 \"Action Rep.\": "
                       f"{_control(lambda p: p.explore.action_repeat)}).")
UNSEEN_HELP = (f"Value of unexplored abstract states: worst, zero (the thesis's, §4.3) or nearest (the mean of the nearest "
               f"valued states in the grid) (default: {_TASK.solve.unseen}).")
SCALE_HELP = (f"upsa: Φ's units: value (Φ = V, the thesis) or auto (V in the ground reward's units, so one ω = 1 "
              f"fits every task; docs/upsa.md) (default: {_TASK.shaping.scale}).")
OMEGA_HELP = (f"Shaping scale ω of the shaped methods (default: {_control(lambda p: p.shaping.omega)}; Flag Collection "
              f"{_text(FLAG_OMEGA)} (§3.4); CarRacing {_text(LPSA_PROFILES['small'].omega)} (Table 5.2)).")
GAMMA_HELP = (f"Discount γ, the learner's (default: {_control(lambda p: p.solve.gamma)}; Flag Collection "
              f"{_text(FLAG_SOLVE.gamma)}).")
DEVICE_HELP = "auto (a GPU when there is one), cpu or cuda (default: auto)."

Store = Annotated[Path | None, typer.Option("--store", help=STORE_HELP)]
Json = Annotated[bool, typer.Option("--json", help="Print a machine-readable JSON answer.")]
Force = Annotated[bool, typer.Option("--force", help="Rerun the stage even if a finished one exists.")]
Env = Annotated[str, typer.Option("--env", help="Environment id: a thesis domain, a Flag Collection map, CarRacing, "
                                                "or any Gymnasium task with a Box observation and discrete actions.")]
Seed = Annotated[int | None, typer.Option("--seed", help="Seed (default: 0).")]
CheckpointEvery = Annotated[float, typer.Option("--checkpoint-every", min=0.0, metavar="SECONDS", help="DQN trainings (World Models: at generation ends): save a checkpoint at the first episode end after this many seconds (and never sooner than 20× a checkpoint's own cost); a rerun after Ctrl-C or a crash continues from the last one, to the same result. 0: every episode.")]
Partitions = Annotated[str | None, typer.Option("--partitions", help=PARTITIONS_HELP)]
ExplorePartitions = Annotated[str | None, typer.Option("--explore-partitions", help=EXPLORE_PARTITIONS_HELP)]
NAMES_HELP = "Names of the state's dimensions for goal expressions, e.g. x,v (default: the thesis domain's, or x0,x1,…)."
Names = Annotated[str | None, typer.Option("--names", help=NAMES_HELP)]
Settings = Annotated[list[str] | None, typer.Option("--set", help="Change any configuration value, e.g. --set dqn.learning_rate=3e-4 --set dqn.hidden=128,128 (repeatable; a bad key lists the valid ones).")]
ConfigFile = Annotated[Path | None, typer.Option("--config", help="A TOML file of settings, e.g. \\[dqn] learning_rate = 3e-4 (applied before --set).")]

TILING_HELP = "Flag Collection: k×k tiles as the abstraction (thesis §3.2)."
ABSTRACTION_HELP = "Flag Collection: tiling or rooms (the map's hand labels); default: none (unshaped), or tiling with --tiling."
PROFILE_HELP = "CarRacing: small (a 2-core CPU, < 30 min) or paper (Table 5.2; World Models: its ~24 h budget)."
MAP_HELP = "A map file of your own (with --env abshape/FlagCollection-v0); the format: docs/environments.md."
Tiling = Annotated[int | None, typer.Option("--tiling", help=TILING_HELP)]
Abstraction = Annotated[str | None, typer.Option("--abstraction", help=ABSTRACTION_HELP)]
Profile = Annotated[str, typer.Option("--profile", help=PROFILE_HELP)]
MapFile = Annotated[str | None, typer.Option("--map", help=MAP_HELP)]


# train's help panels, by method (options in none apply to every method)
CONTROL = "UPSA and MRL (control tasks)"
UPSA = "UPSA"
FLAG = "Q(λ) on Flag Collection"
CAR = "CarRacing: abstract, dqn, lpsa"
BUILT = "Stages you built: upsa, qlambda"

console = Console(stderr=True)


@contextmanager
def user_errors():
    """A user's mistake → ``error: <message>`` on one line and exit code 2; nothing written."""
    try:
        yield
    except AbshapeError as error:
        _fail(error)
    except Exception as error:
        import sqlite3

        from registry import StoreError  # the store's own user errors: an unknown id, a corrupt artifact

        if isinstance(error, sqlite3.DatabaseError):  # an index damaged where opening it did not read
            _fail(AbshapeError(f"the run store's index is unreadable ({error}): it is damaged; move it away "
                               "(a new store starts empty) or restore it from a backup"))
        if not isinstance(error, StoreError):
            raise
        _fail(error)


def _fail(error: Exception):
    typer.echo(f"error: {' '.join(str(error).split())}", err=True)
    raise typer.Exit(code=2) from None


@contextmanager
def progress_bars(quiet: bool, prune: bool = False):
    """A rich progress bar per task label (explore seed 0, upsa seed 0, …); nothing when ``quiet``.
    The bars appear with the first report, so a command that fails its checks prints only its error.
    ``prune``: a bar goes once its task is complete (a sweep's many stages), but a ``sweep:`` bar."""
    if quiet:
        yield None
        return
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
    bars = Progress(*columns, console=console, transient=False)
    tasks: dict[str, Any] = {}
    started: list[bool] = []

    def report(label: str, done: int, total: int) -> None:
        if not started:
            bars.start()
            started.append(True)
        if label not in tasks:
            tasks[label] = bars.add_task(label, total=total)
        bars.update(tasks[label], completed=done)
        if prune and done >= total and not label.startswith("sweep:"):
            bars.remove_task(tasks.pop(label))

    try:
        yield report
    finally:
        if started:
            bars.stop()


def show(result, as_json: bool, columns: tuple[str, ...] = ("id", "kind", "status", "seed", "duration_s", "reused")) -> None:
    records = result if isinstance(result, list) else [result]
    for record in records:  # a stage whose result cannot help says so, also under --json (on stderr)
        for warning in (record.get("summary") or {}).get("warnings", []):
            typer.echo(f"warning: {record['id'][:8]}: {warning}", err=True)
    if as_json:
        typer.echo(json.dumps(result, default=str, indent=2))
        return
    table = Table(*columns)
    for record in records:
        table.add_row(*(_cell(record.get(c)) for c in columns))
    Console().print(table)
    for record in records:
        if record.get("summary"):
            Console().print(f"[bold]{record['id']}[/bold] " + ", ".join(f"{k}={_cell(v)}" for k, v in record["summary"].items()))


def _cell(value) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    return "" if value is None else str(value)


def _stages():
    """The stages layer, imported only once a command's checks have passed (it brings torch)."""
    from abshape_cli import stages

    return stages


def _bins(text: str | None) -> tuple[int, ...] | None:
    from abshape_cli.abstraction.partition import parse_bins

    return parse_bins(text) if text is not None else None


def _snapshots(text: str | None) -> tuple[int, ...] | None:
    """train-vae's ``--snapshots 50,150,300``: the batch counts after which reconstructions are kept."""
    if text is None:
        return None
    try:
        counts = tuple(int(part) for part in text.split(","))
    except ValueError:
        raise AbshapeError(f"--snapshots '{text}' is malformed; give comma-separated batch counts, e.g. "
                           "--snapshots 50,150,300") from None
    if any(n < 1 for n in counts):
        raise AbshapeError(f"--snapshots '{text}' has a batch count below 1; every count must be a positive integer")
    return counts


def _names(text: str | None) -> tuple[str, ...] | None:
    if text is None:
        return None
    names = tuple(part.strip() for part in text.split(","))
    if not all(name.isidentifier() for name in names):
        raise AbshapeError(f"--names '{text}' must be comma-separated identifiers, e.g. --names x,velocity")
    return names


def configure(base, env: str, options: dict[str, Any], keys: Mapping[str, str | None], config_file: Path | None,
              settings: list[str] | None) -> tuple[Any, dict[str, str]]:
    """``base`` with the options the user gave (each mapped to its setting by ``keys``: ``None`` for an
    option the caller uses itself), then the TOML file, then ``--set``; and, for each setting changed,
    where it came from. An option that has no meaning on ``env`` is refused, not ignored."""
    from abshape_cli.config import apply_settings, flatten, parse_settings
    from abshape_cli.envs import FAMILIES, env_family

    given = {name: value for name, value in options.items() if value is not None}
    for name in given:
        if name not in keys:
            raise AbshapeError(f"{_option(name)} does not apply to {env} ({FAMILIES[env_family(env)]}); there "
                               f"the options are: {', '.join(map(_option, keys))}")
    changes: dict[str, Any] = {}
    sources: dict[str, str] = {}
    if config_file is not None:
        import tomllib

        try:
            from_file = flatten(tomllib.loads(config_file.read_text()))
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as error:
            raise AbshapeError(f"--config {config_file} is not a readable TOML file ({error})") from None
        changes |= from_file
        sources |= dict.fromkeys(from_file, f"--config {config_file}")
    for name, key in keys.items():
        if key is not None and name in given:
            changes[key], sources[key] = given[name], _option(name)
    from_set = parse_settings(settings or [])
    changes |= from_set
    sources |= {key: f"--set {key}" for key in from_set}
    return apply_settings(base, changes), sources


def _option(name: str) -> str:
    return "--map" if name == "map_file" else "--" + name.replace("_", "-")


# Which option sets which setting, per environment family ("{agent}": the method's learner section;
# None: an option the command uses itself, e.g. to choose the map).
TRAIN_OPTIONS: dict[str, dict[str, str | None]] = {
    "control": {"episodes": "{agent}.episodes", "explore_episodes": "explore.episodes",
                "partitions": "explore.partitions", "explore_partitions": "explore.explore_partitions",
                "names": None, "explore_action_repeat": "explore.action_repeat",
                "action_repeat": "shaping.action_repeat", "unseen": "solve.unseen", "revise": "shaping.revise",
                "shape_on": "shaping.shape_on", "omega": "shaping.omega", "scale": "shaping.scale", "goal": "amdp.goal",
                "reward": "amdp.reward_mode"},
    "flag": {"episodes": "{agent}.episodes", "omega": "omega", "tiling": None, "abstraction": None, "map_file": None},
    "car": {"episodes": "{agent}.episodes", "abstract_episodes": "abstract.episodes", "omega": "omega",
            "device": "device", "vae": None, "profile": None, "generations": "controller.generations",
            "population": "controller.population", "episodes_per_member": "controller.episodes_per_member"},
}


EXPLORE_OPTIONS: dict[str, tuple[str, dict[str, str | None]]] = {
    "control": ("explore", {"partitions": "explore.partitions", "explore_partitions": "explore.explore_partitions",
                            "episodes": "explore.episodes", "epsilon": "explore.epsilon",
                            "action_repeat": "explore.action_repeat", "names": None}),
    "car": ("rollouts", {"episodes": "rollouts.episodes"}),
}
"""The exploration stage of each family that has one, and which option sets which of its settings."""


@app.command()
def explore(env: Env = "MountainCar-v0", partitions: Partitions = None, explore_partitions: ExplorePartitions = None,
            episodes: Annotated[int | None, typer.Option(help=f"Exploration episodes (default, Table 4.1: {_control(lambda p: p.explore.episodes)}; CarRacing rollouts, by profile: {_profiles(lambda p: p.rollouts.episodes)}).")] = None,
            epsilon: Annotated[float | None, typer.Option(help=f"ε of the least-count policy (default: {_text(_TASK.explore.epsilon)}, ours).")] = None,
            action_repeat: Annotated[int | None, typer.Option(help=EXPLORE_REPEAT_HELP)] = None,
            names: Names = None,
            profile: Annotated[str, typer.Option("--profile", rich_help_panel="CarRacing", help=PROFILE_HELP)] = "small",
            settings: Settings = None,
            config_file: ConfigFile = None,
            seed: Seed = None, force: Force = False, store: Store = None, as_json: Json = False) -> None:
    """Explore without learning and record every abstract transition (thesis §4.2.2); on CarRacing,
    random rollouts for the VAE (§5.10)."""
    with user_errors():
        from abshape_cli.config import parse_seeds
        from abshape_cli.envs import env_family
        from abshape_cli.presets import preset
        from abshape_cli.store import open_store

        [chosen] = parse_seeds(seed, None)
        if env_family(env) not in EXPLORE_OPTIONS:
            raise AbshapeError("Flag Collection AMDPs come from domain knowledge, not exploration: "
                               f"abshape build-amdp --env {env} --tiling 5")
        stage, keys = EXPLORE_OPTIONS[env_family(env)]
        options = {"partitions": _bins(partitions), "explore_partitions": _bins(explore_partitions),
                   "episodes": episodes, "epsilon": epsilon, "action_repeat": action_repeat, "names": names}
        base = preset(env, names=_names(names), profile=profile)
        cfg, _ = configure(base, env, options, keys, config_file, settings)
        _stages().check_stage(stage, cfg)  # before the store is opened (and so created)
        with progress_bars(as_json) as report:
            result = _stages().run_stage(open_store(store), stage, cfg, chosen, force=force, report=report)
    show(result, as_json)


@app.command("build-amdp")
def build_amdp(explore_id: Annotated[str | None, typer.Option("--explore", help="Id of a finished explore stage (UPSA).")] = None,
               reward: Annotated[str | None, typer.Option(help=REWARD_HELP)] = None,
               goal: Annotated[str | None, typer.Option(help=GOAL_HELP)] = None,
               env: Annotated[str | None, typer.Option("--env", help="Flag Collection map to build a domain-knowledge AMDP for.")] = None,
               tiling: Tiling = None, abstraction: Abstraction = None, map_file: MapFile = None,
               settings: Settings = None, config_file: ConfigFile = None,
               force: Force = False, store: Store = None, as_json: Json = False) -> None:
    """Build the AMDP: from an exploration (thesis §4.2.3–4.2.5) or, on Flag Collection, from domain knowledge (§3.2)."""
    with user_errors():
        from abshape_cli.envs import env_family
        from abshape_cli.presets import preset
        from abshape_cli.store import existing_store, open_store, stored_preset

        if explore_id is not None:
            if env or tiling or abstraction or map_file:
                raise AbshapeError("--explore builds a UPSA AMDP; --env/--tiling/--abstraction/--map are for Flag Collection")
            run_store = existing_store(store)
            base = stored_preset(run_store, explore_id, "explore")
            if getattr(base, "amdp", None) is None:  # CarRacing's rollouts: frames for the VAE, no abstract states
                raise AbshapeError(f"run {run_store.get(explore_id)['id']} is a CarRacing exploration (random rollouts, the "
                                   f"VAE's frames): it feeds train-vae, not build-amdp: abshape train-vae --explore {explore_id}")
            cfg, _ = configure(base, base.env, {"reward": reward, "goal": goal},
                               {"reward": "amdp.reward_mode", "goal": "amdp.goal"}, config_file, settings)
            result = _stages().run_stage(run_store, "amdp", cfg, parent=explore_id, force=force)
        elif env is not None and env_family(env) == "flag":
            if reward or goal:
                raise AbshapeError("--reward and --goal are for UPSA AMDPs; a Flag Collection AMDP's are fixed (§3.2)")
            cfg, _ = configure(preset(env, map_file=map_file, abstraction=abstraction, tile=tiling), env, {}, {},
                               config_file, settings)
            _stages().check_stage("knowledge-amdp", cfg)  # before the store is opened (and so created)
            result = _stages().run_stage(open_store(store), "knowledge-amdp", cfg, force=force)
        else:
            raise AbshapeError("give --explore ID (UPSA) or --env abshape/FlagCollection-<map>-v0 with --tiling K or "
                               "--abstraction rooms" + (f"; '{env}' is not a Flag Collection map" if env else ""))
    show(result, as_json)


@app.command()
def solve(amdp_id: Annotated[str, typer.Option("--amdp", help="Id of a finished build-amdp stage.")],
          gamma: Annotated[float | None, typer.Option(help=GAMMA_HELP)] = None,
          tol: Annotated[float | None, typer.Option(help=f"Stop when no value changes by more than this (default: {_text(_TASK.solve.tol)}).")] = None,
          unseen: Annotated[str | None, typer.Option(help=UNSEEN_HELP)] = None,
          settings: Settings = None, config_file: ConfigFile = None,
          force: Force = False, store: Store = None, as_json: Json = False) -> None:
    """Solve the AMDP by value iteration: V over abstract states (thesis §4.3)."""
    with user_errors():
        from abshape_cli.store import existing_store, stored_preset

        run_store = existing_store(store)
        base = stored_preset(run_store, amdp_id, "amdp")
        cfg, _ = configure(base, base.env, {"gamma": gamma, "tol": tol, "unseen": unseen},
                           {"gamma": "solve.gamma", "tol": "solve.tol", "unseen": "solve.unseen"}, config_file, settings)
        result = _stages().run_stage(run_store, "solve", cfg, parent=amdp_id, force=force)
    show(result, as_json)


@app.command("train-vae")
def train_vae(explore_id: Annotated[str, typer.Option("--explore", help="Id of a finished CarRacing exploration (its frames).")],
              batches: Annotated[int | None, typer.Option(help=f"Training batches (default, by profile: {_profiles(lambda p: p.vae.batches)}; §5.10: 5000).")] = None,
              batch_size: Annotated[int | None, typer.Option(help=f"Frames per batch (default: {_profiles(lambda p: p.vae.batch_size)}; §5.10).")] = None,
              latent: Annotated[int | None, typer.Option(help=f"Latent dimensions (default: {_profiles(lambda p: p.vae.latent)}; §5.10).")] = None,
              snapshots: Annotated[str | None, typer.Option(help=f"Batches after which to keep reconstructions (default: {_profiles(lambda p: p.vae.snapshots)}).")] = None,
              device: Annotated[str | None, typer.Option(help=f"Where the VAE learns: {DEVICE_HELP}")] = None,
              profile: Profile = "small", settings: Settings = None, config_file: ConfigFile = None,
              seed: Seed = None, force: Force = False, store: Store = None, as_json: Json = False) -> None:
    """Train the VAE whose encoder is LPSA's abstraction (thesis §5.10): loss curve and reconstructions as
    artifacts (Figs 5.5-5.7: see them with abshape runs export <vae-id>)."""
    with user_errors():
        from abshape_cli.config import parse_seeds
        from abshape_cli.presets import lpsa_preset
        from abshape_cli.store import existing_store

        [chosen] = parse_seeds(seed, None)
        run_store = existing_store(store)
        options = {"batches": batches, "batch_size": batch_size, "latent": latent, "snapshots": _snapshots(snapshots),
                   "device": device}
        keys = {name: f"vae.{name}" for name in options} | {"device": "device"}
        cfg, _ = configure(lpsa_preset(profile), "abshape/CarRacingDiscrete-v0", options, keys, config_file, settings)
        with progress_bars(as_json) as report:
            result = _stages().run_stage(run_store, "vae", cfg, chosen, parent=explore_id, force=force, report=report)
    show(result, as_json)


JOBS_HELP = ("Tasks at once for several seeds (worldmodels: for a generation's episodes): worker processes "
             "(default: 1), or with --executor ray Ray tasks (default: the cluster's CPUs).")
EXECUTOR_HELP = ("Where the seeds run: local (this machine) or ray (a Ray cluster: --ray-address or $RAY_ADDRESS; "
                 "neither: a Ray instance on this machine; needs pip install 'abshape\\[ray]'). Only this process "
                 "writes the store either way.")
RAY_ADDRESS_HELP = ("--executor ray: the address of a running Ray cluster, e.g. 10.0.0.5:6379, or auto for the one "
                    "`ray start` began on this machine (default: $RAY_ADDRESS).")


def _check_executor(jobs: int | None, executor: str, ray_address: str | None) -> None:
    """``--jobs``, ``--executor`` and ``--ray-address``, before any store is opened: asking for Ray where it
    is not installed is a one-line error that says how to install it."""
    from abshape_cli.executors import choose

    if jobs is not None and jobs < 1:
        raise AbshapeError(f"--jobs must be at least 1, got {jobs}")
    choose(executor, ray_address)


@app.command()
def train(method: Annotated[str, typer.Option(help="dqn, upsa, mrl; qlambda (Flag Collection); abstract or lpsa (CarRacing).")] = "upsa",
          env: Annotated[str | None, typer.Option("--env", help="Environment id (default: MountainCar-v0, or the environment of the stage given with --explore/--amdp/--solve).")] = None,
          seed: Seed = None,
          seeds: Annotated[str | None, typer.Option(help="Several seeds, instead of --seed: 0-9 or 1,4,7.")] = None,
          jobs: Annotated[int | None, typer.Option(help=JOBS_HELP)] = None,
          executor: Annotated[str, typer.Option(help=EXECUTOR_HELP)] = "local",
          ray_address: Annotated[str | None, typer.Option(help=RAY_ADDRESS_HELP)] = None,
          batch_seeds: Annotated[bool, typer.Option("--batch-seeds/--no-batch-seeds", help="dqn, upsa, mrl: train several seeds in one process, one batched update for all (bit for bit the same runs, several times faster); with --jobs, one batch per worker.")] = True,
          checkpoint_every: CheckpointEvery = 60.0,
          episodes: Annotated[int | None, typer.Option(help=EPISODES_HELP)] = None,
          omega: Annotated[float | None, typer.Option(help=OMEGA_HELP)] = None,
          partitions: Annotated[str | None, typer.Option("--partitions", rich_help_panel=CONTROL, help=PARTITIONS_HELP)] = None,
          names: Annotated[str | None, typer.Option("--names", rich_help_panel=CONTROL, help=NAMES_HELP)] = None,
          action_repeat: Annotated[int | None, typer.Option(rich_help_panel=CONTROL, help=f"Ground steps per learner action (default: {_TASK.shaping.action_repeat}).")] = None,
          shape_on: Annotated[str | None, typer.Option(rich_help_panel=CONTROL, help=f"When the shaping is paid: every-step or abstract-change (default: {_TASK.shaping.shape_on}).")] = None,
          explore_episodes: Annotated[int | None, typer.Option(rich_help_panel=UPSA, help=f"Exploration episodes (default, Table 4.1: {_control(lambda p: p.explore.episodes)}).")] = None,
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
          abstract_episodes: Annotated[int | None, typer.Option(rich_help_panel=CAR, help=f"lpsa: the abstract agent's episodes (default, by profile: {_profiles(lambda p: p.abstract.episodes)}).")] = None,
          generations: Annotated[int | None, typer.Option(rich_help_panel=CAR, help=f"worldmodels: CMA-ES generations (default, by profile: {_profiles(lambda p: p.controller.generations)}).")] = None,
          population: Annotated[int | None, typer.Option(rich_help_panel=CAR, help=f"worldmodels: CMA-ES population, at least 2 (default, by profile: {_profiles(lambda p: p.controller.population)}; World Models: 64).")] = None,
          episodes_per_member: Annotated[int | None, typer.Option(rich_help_panel=CAR, help=f"worldmodels: episodes averaged into a member's fitness (default, by profile: {_profiles(lambda p: p.controller.episodes_per_member)}; §5.13.1: 4).")] = None,
          device: Annotated[str | None, typer.Option(rich_help_panel=CAR, help=f"dqn / lpsa: where the CNN ground agent learns: {DEVICE_HELP}")] = None,
          explore_id: Annotated[str | None, typer.Option("--explore", rich_help_panel=BUILT, help="upsa: train on this finished exploration (its AMDP and solve are built or reused).")] = None,
          amdp_id: Annotated[str | None, typer.Option("--amdp", rich_help_panel=BUILT, help="upsa, qlambda: train on this finished AMDP (solved or reused first).")] = None,
          solve_id: Annotated[str | None, typer.Option("--solve", rich_help_panel=BUILT, help="upsa, qlambda: shape with this finished solve.")] = None,
          settings: Settings = None, config_file: ConfigFile = None,
          force: Force = False, store: Store = None, as_json: Json = False) -> None:
    """Train DQN (plain, UPSA, MRL) on a control task, Q(λ) on Flag Collection (plain, tiles, rooms), or on
    CarRacing the abstract agent, the CNN DQN, LPSA and World Models.

    Upstream stages (explore → build-amdp → solve) are run or reused first."""
    with user_errors():
        from abshape_cli.config import parse_seeds
        from abshape_cli.envs import env_family
        from abshape_cli.methods import method as find_method
        from abshape_cli.presets import preset

        built = [(kind, sid) for kind, sid in (("explore", explore_id), ("amdp", amdp_id), ("solve", solve_id)) if sid]
        if len(built) > 1:
            raise AbshapeError("give at most one of --explore, --amdp and --solve (each brings the stages before it)")
        if seed is not None and seeds is not None:
            raise AbshapeError(f"give --seed {seed} or --seeds {seeds}, not both")
        chosen = parse_seeds(seed, seeds)
        _check_executor(jobs, executor, ray_address)
        options = {"episodes": episodes, "explore_episodes": explore_episodes, "partitions": _bins(partitions),
                   "explore_partitions": _bins(explore_partitions), "names": names, "goal": goal, "reward": reward,
                   "explore_action_repeat": explore_action_repeat, "action_repeat": action_repeat, "unseen": unseen,
                   "revise": revise, "shape_on": shape_on, "omega": omega, "scale": scale, "tiling": tiling,
                   "abstraction": abstraction, "map_file": map_file, "vae": vae, "abstract_episodes": abstract_episodes,
                   "device": device, "profile": profile, "generations": generations, "population": population,
                   "episodes_per_member": episodes_per_member}
        if built:  # the environment and the upstream configuration are the stored stage's
            from abshape_cli.store import existing_store, stored_preset

            run_store = existing_store(store)
            base = stored_preset(run_store, built[0][1], built[0][0])
            if env is not None and env != base.env:
                raise AbshapeError(f"--env {env} contradicts --{built[0][0]} {built[0][1]}, a stage on {base.env}")
            env = base.env
        else:
            env = env or "MountainCar-v0"
            base = preset(env, names=_names(names), map_file=map_file, abstraction=abstraction, tile=tiling,
                          profile=profile or "small")
        recipe = find_method(method).recipe(env)
        keys = {name: key and key.format(agent=recipe.agent) for name, key in TRAIN_OPTIONS[env_family(env)].items()}
        _check_settings_exist(method, base, options, keys)
        config, sources = configure(base, env, options, keys, config_file, settings)
        _check_method_options(method, recipe, config, options, keys)
        after = None
        if vae is not None and "vae" not in recipe.inputs:  # a method that trains its own VAE unless given one
            if built:
                raise AbshapeError(f"give --vae or --{built[0][0]}, not both (the VAE brings the rollouts it learnt)")
            built = [("vae", vae)]
        if built:
            kind, sid = built[0]
            fixed = _stages().fixed_sections(method, config, kind)
            for key, source in sources.items():
                if key.split(".")[0] in fixed:
                    raise AbshapeError(f"{source} contradicts --{kind} {sid}: that stage (and those before it) fixed "
                                       f"the {key.split('.')[0]} configuration; drop the option or build a new stage")
            after = (kind, sid)
            if kind == "vae":
                from abshape_cli.store import existing_store

                run_store = existing_store(store)
        else:
            from abshape_cli.store import existing_store, open_store, store_exists

            # an input's id prefix is resolved in an existing store, before any store is created
            if vae is None and not store_exists(store):  # a refusal creates no store: check against an empty one
                _plan_in_memory(method, config, chosen, force, allow_flat_potential)
            run_store = existing_store(store) if vae is not None else open_store(store)
        with progress_bars(as_json) as report:
            result = _stages().train_stage(run_store, method, config, chosen, inputs={"vae": vae}, after=after,
                                           jobs=jobs, batch_seeds=batch_seeds, force=force,
                                           allow_flat_potential=allow_flat_potential, report=report,
                                           executor=executor, ray_address=ray_address,
                                           checkpoint_every=checkpoint_every)
    show(result, as_json)


OWN_OPTIONS = {"names": "explore.names", "tiling": "amdp", "abstraction": "amdp", "map_file": "amdp"}
"""The setting each train option that chooses the preset itself configures, for :func:`_check_method_options`
(``--profile`` chooses every CarRacing setting; ``--vae`` is a method's input)."""


def _check_settings_exist(method: str, base, options: dict[str, Any], keys: Mapping[str, str | None]) -> None:
    """Refuse an option whose setting the method's preset lacks (``--episodes`` for World Models, which
    counts CMA-ES generations)."""
    from abshape_cli.config import setting_keys

    valid = set(setting_keys(base))
    missing = [name for name, value in options.items() if value is not None and keys.get(name) not in (None, *valid)
               and name in keys]
    if missing:
        raise AbshapeError(f"{', '.join(map(_option, missing))} does not apply to --method {method}"
                           f" ({', '.join(str(keys[name]) for name in missing)} is no setting of it); see its options "
                           "in abshape train --help")


def _check_method_options(method: str, recipe, config, options: dict[str, Any], keys: Mapping[str, str | None]) -> None:
    """Refuse an option that does not apply to ``method`` (``--partitions`` with ``--method dqn``): its setting
    is in none of the preset sections the method's training records or its upstream stages read."""
    from abshape_cli.config import setting_keys
    from abshape_cli.envs import env_family as env_family_of
    from abshape_cli.methods import read_sections, reads

    sections = read_sections(recipe, config)
    valid = set(setting_keys(config))

    def applies(name: str) -> bool:
        if name == "vae":
            return "vae" in recipe.inputs or "vae" in recipe.upstream(config)
        if keys.get(name) is not None and keys[name] not in valid:  # --episodes for World Models' generations
            return False
        key = keys.get(name) or OWN_OPTIONS.get(name)
        return key is None or reads(key, sections)

    refused = [name for name, value in options.items() if value is not None and name in keys and not applies(name)]
    if refused:
        taken = [_option(name) for name in keys if applies(name)]
        unshaped = " (this run is not shaped: ω needs --tiling or --abstraction)" if "omega" in refused and \
            env_family_of(config.env) == "flag" else ""
        raise AbshapeError(f"{', '.join(map(_option, refused))} {'does' if len(refused) == 1 else 'do'} not apply to "
                           f"--method {method} on {config.env}{unshaped}; its options there are: {', '.join(taken)}")


def _plan_in_memory(method: str, config, seeds: list[int], force: bool, allow_flat_potential: bool) -> None:
    """Check a training request against an empty store in memory (every stage to run), so that a request
    that would be refused is refused before a store is created for it."""
    from abshape_cli import CODE_VERSION
    from registry import RunStore

    with RunStore(memory=True, code_version=CODE_VERSION) as empty:
        _stages().plan_training(empty, method, config, seeds, force=force, allow_flat_potential=allow_flat_potential)


GRID_HELP = ("KEY=V1,V2,…: a configuration key (as --set takes it) and the values to sweep; repeatable: every "
             "combination runs. A key whose value is a tuple separates its values with | (or ;), e.g. "
             "--grid 'explore.partitions=20,20|50,50'.")


@app.command()
def sweep(method: Annotated[list[str] | None, typer.Option("--method", help="Methods to train (repeatable, or comma-separated): dqn, upsa, mrl; qlambda (Flag Collection); abstract, lpsa (CarRacing) (default: upsa).")] = None,
          env: Annotated[list[str] | None, typer.Option("--env", help="Environments (repeatable, or comma-separated) (default: MountainCar-v0).")] = None,
          grid: Annotated[list[str] | None, typer.Option("--grid", help=GRID_HELP)] = None,
          seed: Seed = None,
          seeds: Annotated[str | None, typer.Option(help="Several seeds, instead of --seed: 0-9 or 1,4,7.")] = None,
          episodes: Annotated[int | None, typer.Option(help="Training episodes of every method's learner (default: each preset's, as train --episodes).")] = None,
          executor: Annotated[str, typer.Option(help=EXECUTOR_HELP)] = "local",
          ray_address: Annotated[str | None, typer.Option(help=RAY_ADDRESS_HELP)] = None,
          jobs: Annotated[int | None, typer.Option(help=JOBS_HELP)] = None,
          batch_seeds: Annotated[bool, typer.Option("--batch-seeds/--no-batch-seeds", help="dqn, upsa, mrl: train seeds batched, as train does, those of every point on one environment and DQN configuration together (one batch per task).")] = True,
          checkpoint_every: CheckpointEvery = 60.0,
          allow_flat_potential: Annotated[bool, typer.Option("--allow-flat-potential", help="upsa, qlambda: train even when a solved AMDP's values are all equal.")] = False,
          dry_run: Annotated[bool, typer.Option("--dry-run", help="List every stage the sweep would run and every one it would reuse; write nothing.")] = False,
          profile: Annotated[str, typer.Option("--profile", rich_help_panel=CAR, help=PROFILE_HELP)] = "small",
          vae: Annotated[str | None, typer.Option("--vae", rich_help_panel=CAR, help="abstract / lpsa: id of a finished train-vae.")] = None,
          settings: Settings = None, config_file: ConfigFile = None,
          store: Store = None, as_json: Json = False) -> None:
    """Train a grid in one call: methods × environments × --grid values × seeds, on either executor.

    Stages already in the store are reused, so an interrupted sweep continues where it stopped, and a
    stage that several points share (one exploration under several ω) is computed once. A --grid key
    that changes none of a method's stages (ω for plain DQN) leaves that method one point; one that
    changes no stage at all is refused. --json lists every stage id of every point."""
    with user_errors():
        from abshape_cli.config import parse_seeds
        from abshape_cli.methods import method as find_method
        from abshape_cli.presets import preset

        if seed is not None and seeds is not None:
            raise AbshapeError(f"give --seed {seed} or --seeds {seeds}, not both")
        chosen = parse_seeds(seed, seeds)
        _check_executor(jobs, executor, ray_address)
        requests = []
        for env_id in _listed(env) or ["MountainCar-v0"]:
            base = preset(env_id, profile=profile)
            for name in _listed(method) or ["upsa"]:
                agent = find_method(name).recipe(env_id).agent
                config, _ = configure(base, env_id, {"episodes": episodes}, {"episodes": f"{agent}.episodes"},
                                      config_file, settings)
                requests.append((name, config))
        points = _stages().sweep_points(requests, _grid(grid or [], [config for _, config in requests]))
        run_store = _sweep_store(store, dry_run, vae is not None)  # the grid's values checked: now a store
        with progress_bars(as_json or dry_run, prune=True) as report:
            records = _stages().sweep(run_store, points, chosen, inputs={"vae": vae}, executor=executor,
                                      ray_address=ray_address, jobs=jobs, batch_seeds=batch_seeds,
                                      allow_flat_potential=allow_flat_potential, dry_run=dry_run, report=report,
                                      checkpoint_every=checkpoint_every)
    _show_sweep(records, as_json, dry_run)


def _listed(values: list[str] | None) -> list[str]:
    """Repeatable options that also take comma-separated lists: ``--method dqn,upsa --method mrl``."""
    return [part.strip() for value in values or [] for part in value.split(",") if part.strip()]


def _grid(pairs: list[str], configs: list) -> dict[str, list[str]]:
    """``--grid KEY=V1,V2`` → ``{KEY: [V1, V2]}``; a tuple-valued key's values are separated by ``|`` or ``;``.
    The values stay text: the stages layer applies them as ``--set`` would (and refuses an unknown key)."""
    import re

    from abshape_cli.config import parse_settings

    grid: dict[str, list[str]] = {}
    for pair in pairs:
        [(key, text)] = parse_settings([pair], option="--grid").items()
        if key in grid:
            raise AbshapeError(f"--grid {key} is given twice; give its values once: --grid {key}=V1,V2")
        values = [value.strip() for value in re.split(r"[|;]" if _tuple_setting(configs, key) else ",", text)]
        if not all(values):
            raise AbshapeError(f"--grid '{pair}' has an empty value; write --grid KEY=V1,V2")
        grid[key] = values
    return grid


def _tuple_setting(configs: list, key: str) -> bool:
    """Whether ``key`` (``explore.partitions``) names a tuple field in one of ``configs``."""
    import dataclasses
    import typing

    *path, name = key.split(".")
    for config in configs:
        for part in path:
            config = getattr(config, part, None)
        if dataclasses.is_dataclass(config) and name in {f.name for f in dataclasses.fields(config)}:
            hint = typing.get_type_hints(type(config))[name]
            return any(typing.get_origin(h) is tuple for h in (hint, *typing.get_args(hint)))
    return False


def _sweep_store(path: Path | None, dry_run: bool, needs_existing: bool):
    """A dry run reads the store if there is one and creates none; a sweep on --vae needs the store it is in."""
    from abshape_cli.store import existing_store, open_store, store_path

    if dry_run and not (store_path(path) / "index.db").exists() and not needs_existing:
        from abshape_cli import CODE_VERSION
        from registry import RunStore

        return RunStore(memory=True, code_version=CODE_VERSION)  # nothing stored yet: everything would run
    return existing_store(path) if dry_run or needs_existing else open_store(path)


def _show_sweep(records: list[dict], as_json: bool, dry_run: bool) -> None:
    if as_json:
        typer.echo(json.dumps(records, default=str, indent=2))
        return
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


@app.command()
def plot(run_ids: Annotated[list[str] | None, typer.Argument(help="Training runs to plot (default: every finished one the filters keep).")] = None,
         env: Annotated[str | None, typer.Option(help="Only runs on this environment.")] = None,
         method: Annotated[list[str] | None, typer.Option("--method", help="Only runs of these methods (repeatable).")] = None,
         where: Annotated[list[str] | None, typer.Option("--where", help="Only runs whose configuration has KEY=VALUE, e.g. --where dqn.learning_rate=3e-4 or --where explore.partitions=20,20 (repeatable).")] = None,
         label: Annotated[list[str] | None, typer.Option("--label", help="Configuration keys the legend shows, e.g. --label shaping.omega (default: the keys in which the curves differ).")] = None,
         merge_versions: Annotated[bool, typer.Option("--merge-versions", help="Draw runs of one configuration made by different code versions as one curve.")] = False,
         out: Annotated[Path | None, typer.Option(help="Output path without suffix: writes .png and .pdf (default: figures/<env>-<figure>, e.g. figures/mountaincar-curves, figures/maps, figures/flagcollection-standard-partition-7).")] = None,
         window: Annotated[int, typer.Option(help="Smoothing window in episodes (thesis: 25; Q(λ) runs: episodes/10).")] = 25,
         figure: Annotated[str, typer.Option(help="curves (Fig 4.4, or 3.3 for Q(λ) runs), timing (Fig 3.4), "
                                                  "maps (Fig 3.1) or partition (Fig 3.2).")] = "curves",
         stats: Annotated[bool, typer.Option("--stats", help="Also print each curve's statistics over its seeds: mean ± 95 % t interval, interquartile mean and probability of improvement over the baseline, with stratified bootstrap 95 % intervals (docs/statistics.md).")] = False,
         baseline: Annotated[str | None, typer.Option(help="With --stats: the group the others are compared with, by label or method (default: the unshaped learner, DQN or Q(λ), where present, else the first group).")] = None,
         tiling: Tiling = None, abstraction: Abstraction = None, map_file: MapFile = None,
         store: Store = None, as_json: Json = False) -> None:
    """Reward against time and episodes (Figs 4.4, 3.3, 5.10; mean ± 95 % CI), or Figs 3.1, 3.2, 3.4.

    One curve per configuration (everything but the seed) and code version: runs that differ in any
    value are never averaged together; the legend names the values in which the curves differ. With
    --stats, a table of each curve's best 100-episode mean and mean return over the run."""
    with user_errors():
        if window < 1:
            raise AbshapeError(f"--window must be at least 1, got {window}")
        from abshape_cli.config import parse_settings
        from abshape_cli.envs import env_family

        _check_figure_options(figure, {"run_ids": run_ids, "env": env, "method": method, "where": where, "label": label,
                                       "merge_versions": merge_versions or None, "stats": stats or None,
                                       "baseline": baseline, "tiling": tiling, "abstraction": abstraction,
                                       "map_file": map_file, "store": store})
        if baseline is not None and not stats:
            raise AbshapeError("--baseline chooses the group --stats compares with; add --stats")
        groups: list = []
        statistics: list[dict] | None = None
        if figure == "maps":
            from abshape_cli import results

            paths = _writing(out, lambda: results.plot_maps_stage(out or Path("figures/maps")))
        elif figure == "partition":
            if env is None or env_family(env) != "flag":
                raise AbshapeError("--figure partition needs --env abshape/FlagCollection-<map>-v0")
            from abshape_cli import results
            from abshape_cli.presets import flag_preset

            cfg = flag_preset(env, map_file=map_file, abstraction=abstraction, tile=tiling).amdp
            paths = _writing(out, lambda: results.plot_partition_stage(
                cfg, out or results.default_figure(env, f"partition-{cfg.tile or cfg.abstraction}")))
        else:
            filters = parse_settings(where or [], option="--where")
            from abshape_cli import results
            from abshape_cli.store import existing_store

            run_store = existing_store(store, read_only=True)
            groups = results.plotted_groups(run_store, run_ids, env, figure, method=method, where=filters,
                                            label_keys=label, merge_versions=merge_versions)
            if stats:
                statistics = results.group_statistics(run_store, groups, baseline)
            paths = _writing(out, lambda: results.draw_groups(run_store, groups, out, window, figure))
    if as_json:
        answer = {"files": [str(p) for p in paths], "groups": [g.as_json() for g in groups]}
        typer.echo(json.dumps(answer if statistics is None else {**answer, "statistics": statistics}, indent=2))
    else:
        typer.echo("\n".join([*(f"{g.label}: n={len(g.runs)}, seeds {','.join(map(str, g.seeds))}" for g in groups),
                              *(f"wrote {p}" for p in paths)]))
        if statistics is not None:
            _print_statistics(statistics)


def _print_statistics(statistics: list[dict]) -> None:
    """``plot --stats``: a rich table per group, a row per score."""
    from rich.markup import escape

    from abshape_cli.results import SCORES

    def interval(estimate: dict | None, digits: int) -> str:
        if estimate is None or estimate["value"] is None:
            return "—"
        if estimate["low"] is None:
            return f"{estimate['value']:.{digits}f}"
        return f"{estimate['value']:.{digits}f} [{estimate['low']:.{digits}f}, {estimate['high']:.{digits}f}]"

    for row in statistics:
        seeds = ",".join(map(str, row["seeds"]))
        table = Table(title=escape(f"{row['label']} on {row['env']}: {len(row['seeds'])} seeds ({seeds}); 95 % intervals"),
                      title_justify="left")
        for column in ("score", "mean ± t", "IQM [bootstrap]", f"P(> {row['baseline']}) [bootstrap]"):
            table.add_column(escape(column))
        for key, name in SCORES.items():
            score = row["scores"][key]
            spread = "" if score["half_width"] is None else f" ± {score['half_width']:.1f}"
            table.add_row(name, f"{score['mean']:.1f}{spread}", escape(interval(score["iqm"], 1)),
                          escape(interval(score["improvement"], 2)))
        Console().print(table)


FIGURE_OPTIONS = {"maps": (), "partition": ("env", "tiling", "abstraction", "map_file"),
                  "curves": ("run_ids", "env", "method", "where", "label", "merge_versions", "stats", "baseline", "store")}
"""The options each ``plot --figure`` reads (``timing`` as ``curves``); every other one is refused."""


def _check_figure_options(figure: str, given: dict[str, Any]) -> None:
    taken = FIGURE_OPTIONS.get("curves" if figure == "timing" else figure)
    if taken is None:
        return  # an unknown figure: results.plot_stage names the figures
    refused = [name for name, value in given.items() if value not in (None, []) and name not in taken]
    if refused:
        names = ["RUN_IDS" if name == "run_ids" else _option(name) for name in refused]
        what = {"maps": "draws the six shipped maps", "partition": "draws a map and its abstraction"}.get(
            figure, "draws stored training runs")
        raise AbshapeError(f"--figure {figure} {what}; {', '.join(names)} {'does' if len(names) == 1 else 'do'} not "
                           f"apply to it (it takes: {', '.join(map(_option, taken)) or 'only --out'})")


def _writing(out: Path | None, write: Callable[[], Any]):
    """``write()``, with a file that cannot be written (a folder that is a file, no permission) as one line."""
    try:
        return write()
    except OSError as error:
        where = error.filename or out
        raise AbshapeError(f"cannot write {where}: {error.strerror or error}; give --out a path in a folder you may "
                           "write") from None


KINDS = ("explore", "amdp", "solve", "vae", "mdn-rnn", "train")
"""The stored stage kinds (CarRacing's rollouts are explore stages, its abstract agent a train stage)."""
STATUSES = ("running", "done", "failed", "interrupted", "stale")
"""A stage's statuses (``stale``: running, with a heartbeat too old for its process to be alive)."""
TIMES = ("created", "started", "finished", "heartbeat")
"""A stage's times: epoch seconds in the store and under --json, local ISO 8601 in tables."""


def local_time(epoch: float | None, spec: str | None = None) -> str:
    """Epoch seconds as local time: ISO 8601 with its UTC offset (``2026-12-13T20:35:02+00:00``), or ``spec``."""
    if epoch is None:
        return ""
    moment = datetime.fromtimestamp(epoch).astimezone()
    return moment.strftime(spec) if spec else moment.isoformat(timespec="seconds")


def shown_seed(record: dict) -> int | None:
    """The seed a stage's id depends on: its configuration's. An amdp or solve stage has none (a seed does
    not change it, and one such stage can serve several seeds), wherever it was built."""
    return record["config"].get("seed") if isinstance(record.get("config"), dict) else record.get("seed")


def short_ids(ids: list[str], least: int = 8) -> dict[str, str]:
    """Each id's shortest prefix, of at least ``least`` characters, that no other id shares: every command
    takes it in place of the id."""
    ordered = sorted(set(ids))
    shortest = {}
    for i, sid in enumerate(ordered):
        neighbours = ordered[max(i - 1, 0):i] + ordered[i + 1:i + 2]
        common = max((len(os.path.commonprefix([sid, other])) for other in neighbours), default=0)
        shortest[sid] = sid[:max(least, common + 1)]
    return shortest


def short_envs(envs: list[str]) -> dict[str, str]:
    """Each environment's short name (``MountainCar``, ``FlagCollection-Standard``), with its version where
    two listed environments would otherwise look the same."""
    from abshape_cli.store import env_name

    names = {env: env_name(env) for env in set(envs)}
    clashes = {name for name in names.values() if list(names.values()).count(name) > 1}
    return {env: env.removeprefix("abshape/") if name in clashes else name for env, name in names.items()}


@runs_app.command("list")
def runs_list(kind: Annotated[str | None, typer.Option(help=f"Only stages of this kind ({', '.join(KINDS)}).")] = None,
              status: Annotated[str | None, typer.Option(help="Only stages with this status (running, done, failed, interrupted, stale).")] = None,
              store: Store = None, as_json: Json = False) -> None:
    """List the stages, newest first: a unique id prefix (any command takes it), when each was created
    (local time), its kind, method, environment, seed, status, computation seconds and parents."""
    with user_errors():
        from abshape_cli.store import existing_store

        if kind is not None and kind not in KINDS:
            raise AbshapeError(f"unknown kind '{kind}'; choose one of: {', '.join(KINDS)}")
        if status is not None and status not in STATUSES:
            raise AbshapeError(f"unknown status '{status}'; choose one of: {', '.join(STATUSES)}")
        run_store = existing_store(store, read_only=True)
        everything = {r["id"]: r for r in run_store.stages()}  # newest first
        records = [dict(r) for r in everything.values()
                   if (kind is None or r["kind"] == kind) and (status is None or r["status"] == status)]
    for record in records:
        record["method"] = record["config"].get("method", "")
        record["env"] = chain_env(record, everything)
        record["seed"] = shown_seed(record)
    if as_json:
        typer.echo(json.dumps(records, default=str, indent=2))
        return
    prefix = short_ids(list(everything))
    envs = short_envs([r["env"] for r in records if r["env"]])
    rows = [(prefix[r["id"]], local_time(r["created"], "%m-%d %H:%M"), r["kind"], r["method"], envs.get(r["env"], ""),
             _cell(r["seed"]), _status(r), _seconds(r["duration_s"]), "\n".join(prefix.get(p, p) for p in r["parents"]))
            for r in records]
    out = Console()
    if _width(rows) <= out.width:
        out.print(_list_table(rows, parents=True))
    else:  # a narrow terminal: the lineage is in `runs show`
        out.print(_list_table([row[:-1] for row in rows], parents=False))
        out.print("parents: abshape runs show ID, or a wider terminal")


def _status(record: dict) -> str:
    """A stage's status, and for a training stage with a checkpoint how far it got: a rerun continues there."""
    progress = record.get("progress")
    if record["status"] == "done" or not progress:
        return record["status"]
    return f"{record['status']}, episode {progress['episode']} of {progress['episodes']}"


def chain_env(record: dict, stages: dict[str, dict]) -> str:
    """The environment a stage ran on: its configuration's, or (amdp, solve) its chain root's."""
    while "env" not in record["config"] and record["parents"] and record["parents"][0] in stages:
        record = stages[record["parents"][0]]
    return record["config"].get("env", "")


def _width(rows: Sequence[Sequence[str]]) -> int:
    """The characters a ``runs list`` row needs, unwrapped: each column's widest cell, one space between."""
    columns = list(zip(LIST_COLUMNS, *rows))
    return sum(max(len(line) for cell in column for line in cell.split("\n")) for column in columns) + len(columns) - 1


LIST_COLUMNS = ("id", "created", "kind", "method", "env", "seed", "status", "secs", "parents")


def _list_table(rows: Sequence[Sequence[str]], parents: bool) -> Table:
    table = Table(*(LIST_COLUMNS if parents else LIST_COLUMNS[:-1]), box=None, pad_edge=False, collapse_padding=True, header_style="bold")
    for column in table.columns:  # ids and times whole, never cut to "…"; a long name folds
        column.no_wrap = column.header != "env"
        column.overflow = "fold"
    for row in rows:
        table.add_row(*row)
    return table


def _seconds(value: float | None) -> str:
    if value is None:
        return ""
    return "<0.01" if value < 0.01 else f"{value:.2f}" if value < 100 else f"{value:.0f}"


@runs_app.command("show")
def runs_show(run_id: Annotated[str, typer.Argument(help="Stage id (a unique prefix is enough).")],
              store: Store = None, as_json: Json = False) -> None:
    """Show one stage: configuration, lineage, status, times (local; epoch seconds with --json), summary,
    artifacts, and the machine that computed it (computed_on: host, CPU, torch's CPU capability; host is the
    machine that recorded it, a cluster's driver). Runs repeat to the digit only on one kind of CPU.

    duration_s is the stage's own computation, as it measured it (a seed trained in one batch with others, by train --seeds: its share of the batch's time). finished − started is the wall time from being recorded running to done: it also counts writing the results (milliseconds), a batch's whole time, and any wait: train --jobs N records every stage of its chains running when it begins, so a stage there also waits for a worker process and for the stages before it."""
    with user_errors():
        from abshape_cli.store import existing_store

        run_store = existing_store(store, read_only=True)
        record = run_store.get(run_id)
        record["seed"] = shown_seed(record)
        record["artifacts"] = run_store.artifacts(record["id"])
        record["children"] = run_store.children(record["id"])
    if as_json:
        typer.echo(json.dumps(record, default=str, indent=2))
        return
    table = Table("field", "value", show_header=False)
    for key, value in record.items():
        if key == "artifacts":
            value = "\n".join(f"{a['name']}  {a['size']} B  sha256 {a['sha256'][:12]}…" for a in value)
        elif key in TIMES:
            value = local_time(value)
            if key == "heartbeat" and record["status"] in ("running", "stale"):
                value += f"  ({time.time() - record['heartbeat']:.0f} s ago)"
        elif key == "duration_s" and value is not None:
            value = f"{value:.4g}  (the computation, as the stage measured it; a batched seed: its share)"
            if record["finished"] is not None:
                value += (f"\nfinished − started: {record['finished'] - record['started']:.4g}  (also writing the "
                          "results, a batch's whole time, and any wait: under train --jobs, for a worker and the "
                          "stages before it)")
        elif key == "computed_on" and value:
            value = ", ".join(f"{name} {fact}" for name, fact in value.items())
        elif isinstance(value, (dict, list)):
            value = json.dumps(value, indent=1)
        table.add_row(key, _cell(value))
    Console().print(table)


@runs_app.command("export")
def runs_export(run_id: Annotated[str, typer.Argument(help="Stage id (a unique prefix is enough).")],
                out: Annotated[Path | None, typer.Option(help="Folder to write into (default: ./export-<id>); it must be new or empty, unless --force.")] = None,
                force: Annotated[bool, typer.Option("--force", help="Write into a folder that has files already, replacing those of the same names.")] = False,
                store: Store = None, as_json: Json = False) -> None:
    """Export a stage as files a notebook reads: metrics.csv (pandas), *.npz (numpy), stage.json."""
    with user_errors():
        from abshape_cli import results
        from abshape_cli.store import existing_store

        run_store = existing_store(store, read_only=True)
        record = run_store.get(run_id)
        folder = out or Path(f"export-{record['id']}")
        if _writing(folder, lambda: folder.exists() and not folder.is_dir()):
            raise AbshapeError(f"--out {folder} is a file, not a folder; give a folder to export into")
        if _writing(folder, lambda: folder.is_dir() and any(folder.iterdir())) and not force:
            raise AbshapeError(f"--out {folder} has files already; give a new or empty folder, or --force to write "
                               "into it (replacing files of the same names)")
        paths = _writing(folder, lambda: results.export_stage(run_store, record["id"], folder))
    if as_json:
        typer.echo(json.dumps([str(p) for p in paths]))
    else:
        typer.echo("\n".join(f"wrote {p}" for p in paths))
