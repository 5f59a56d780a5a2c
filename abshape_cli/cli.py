"""The ``abshape`` command line: a thin shell over :mod:`abshape_cli.stages`.

Each command parses its options, makes one stages call and prints the result (a rich table, or JSON
with ``--json``). A user's mistake prints one line, ``error: …``, and exits with code 2.
"""

from __future__ import annotations

import json
import sys
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table
from typer.core import TyperGroup

from abshape_cli import stages
from abshape_cli.errors import AbshapeError
from abshape_cli.abstraction.partition import parse_bins
from abshape_cli.envs import CAR_RACING
from abshape_cli.presets import flag_preset, is_flag_env, lpsa_preset, preset, replace, solve_preset
from registry import StoreError


class OneLineErrors(TyperGroup):
    """Usage errors (an unknown option, a value of the wrong type) as one line and exit code 2."""

    def main(self, args=None, prog_name=None, complete_var=None, standalone_mode=True, **extra):
        try:
            result = super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
            code = result if isinstance(result, int) else 0
        except typer.TyperException as error:  # typer's (vendored) click usage errors
            if type(error).__name__ == "NoArgsIsHelpError":  # `abshape` alone: the help, not an error
                typer.echo(error.format_message())
                code = 0
            else:
                where = f" (see '{error.ctx.command_path} --help')" if getattr(error, "ctx", None) else ""
                typer.echo(f"error: {' '.join(error.format_message().split())}{where}", err=True)
                code = error.exit_code
        except typer.Abort:
            typer.echo("aborted", err=True)
            code = 1
        if standalone_mode:
            sys.exit(code)
        return code


app = typer.Typer(cls=OneLineErrors, no_args_is_help=True, add_completion=False,
                  help="Automatic abstractions of a task, turned into potential-based reward shaping.")
runs_app = typer.Typer(cls=OneLineErrors, no_args_is_help=True, help="List, show and export stages in the run store.")
app.add_typer(runs_app, name="runs")

Store = Annotated[Path | None, typer.Option("--store", help="Run store folder [env: ABSHAPE_STORE; default: ./abshape-runs]")]
Json = Annotated[bool, typer.Option("--json", help="Print a machine-readable JSON answer.")]
Force = Annotated[bool, typer.Option("--force", help="Rerun the stage even if a finished one exists.")]
Env = Annotated[str, typer.Option("--env", help="Environment id, e.g. MountainCar-v0.")]
Seed = Annotated[int | None, typer.Option("--seed", help="Seed (default 0).")]
Partitions = Annotated[str | None, typer.Option("--partitions", help="Abstract-state bins per dimension, e.g. 50,50 [preset].")]
ExplorePartitions = Annotated[str | None, typer.Option("--explore-partitions", help="Exploration-state bins, e.g. 5,5 [preset].")]

Tiling = Annotated[int | None, typer.Option("--tiling", help="Flag Collection: k×k tiles as the abstraction (thesis §3.2).")]
Abstraction = Annotated[str | None, typer.Option("--abstraction", help="Flag Collection: tiling or rooms (the map's hand labels).")]
Profile = Annotated[str, typer.Option("--profile", help="CarRacing: small (a 2-core CPU, < 30 min) or paper (Table 5.2).")]
MapFile = Annotated[str | None, typer.Option("--map", help="A map file of your own (with --env abshape/FlagCollection-v0).")]

console = Console(stderr=True)


@contextmanager
def user_errors():
    """A user's mistake → ``error: <message>`` on one line and exit code 2; nothing written."""
    try:
        yield
    except (AbshapeError, StoreError) as error:
        typer.echo(f"error: {error}", err=True)
        raise typer.Exit(code=2) from None


@contextmanager
def progress_bars(quiet: bool):
    """A rich progress bar per task label (explore seed 0, upsa seed 0, …); nothing when ``quiet``.
    The bars appear with the first report, so a command that fails its checks prints only its error."""
    if quiet:
        yield None
        return
    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
    bars = Progress(*columns, console=console, transient=False)
    tasks: dict[str, int] = {}

    def report(label: str, done: int, total: int) -> None:
        if not tasks:
            bars.start()
        if label not in tasks:
            tasks[label] = bars.add_task(label, total=total)
        bars.update(tasks[label], completed=done)

    try:
        yield report
    finally:
        if tasks:
            bars.stop()


def show(result, as_json: bool, columns: tuple[str, ...] = ("id", "kind", "status", "seed", "duration_s", "reused")) -> None:
    records = result if isinstance(result, list) else [result]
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


def _bins(text: str | None) -> tuple[int, ...] | None:
    return parse_bins(text) if text is not None else None


@app.command()
def explore(env: Env = "MountainCar-v0", partitions: Partitions = None, explore_partitions: ExplorePartitions = None,
            episodes: Annotated[int | None, typer.Option(help="Exploration episodes [preset].")] = None,
            epsilon: Annotated[float | None, typer.Option(help="ε of the least-count policy [preset].")] = None,
            action_repeat: Annotated[int | None, typer.Option(help="Ground steps per exploratory action [preset].")] = None,
            profile: Profile = "small",
            seed: Seed = None, force: Force = False, store: Store = None, as_json: Json = False) -> None:
    """Explore without learning and record every abstract transition (thesis §4.2.2)."""
    with user_errors():
        if is_flag_env(env):
            raise AbshapeError("Flag Collection AMDPs come from domain knowledge, not exploration: "
                               f"abshape build-amdp --env {env} --tiling 5")
        if env == CAR_RACING:
            if partitions or explore_partitions or epsilon is not None or action_repeat is not None:
                raise AbshapeError("CarRacing's exploration is random rollouts for the VAE: only --episodes and --seed apply")
            cfg = replace(lpsa_preset(profile).rollouts, episodes=episodes)
            with progress_bars(as_json) as report:
                result = stages.rollout_stage(stages.open_store(store), cfg, seed or 0, force=force, report=report)
            show(result, as_json)
            return
        cfg = replace(preset(env).explore, partitions=_bins(partitions), explore_partitions=_bins(explore_partitions),
                      episodes=episodes, epsilon=epsilon, action_repeat=action_repeat)
        with progress_bars(as_json) as report:
            result = stages.explore_stage(stages.open_store(store), cfg, seed or 0, force=force, report=report)
    show(result, as_json)


@app.command("build-amdp")
def build_amdp(explore_id: Annotated[str | None, typer.Option("--explore", help="Id of a finished explore stage (UPSA).")] = None,
               reward: Annotated[str | None, typer.Option(help="step-penalty or mean-return [preset].")] = None,
               goal: Annotated[str | None, typer.Option(help="Goal expression on state centres, e.g. \"position > 0.5\" [preset].")] = None,
               env: Annotated[str | None, typer.Option("--env", help="Flag Collection map to build a domain-knowledge AMDP for.")] = None,
               tiling: Tiling = None, abstraction: Abstraction = None, map_file: MapFile = None,
               force: Force = False, store: Store = None, as_json: Json = False) -> None:
    """Build the AMDP: from an exploration (thesis §4.2.3–4.2.5) or, on Flag Collection, from domain knowledge (§3.2)."""
    with user_errors():
        if explore_id is not None:
            if env or tiling or abstraction or map_file:
                raise AbshapeError("--explore builds a UPSA AMDP; --env/--tiling/--abstraction/--map are for Flag Collection")
            run_store = stages.existing_store(store)
            cfg = replace(preset(stages.env_of(run_store, explore_id, "explore")).amdp, reward_mode=reward, goal=goal)
            result = stages.build_amdp_stage(run_store, explore_id, cfg, force=force)
        elif env is not None and is_flag_env(env):
            if reward or goal:
                raise AbshapeError("--reward and --goal are for UPSA AMDPs; a Flag Collection AMDP's are fixed (§3.2)")
            cfg = flag_preset(env, map_file=map_file, abstraction=abstraction, tile=tiling).amdp
            result = stages.knowledge_amdp_stage(stages.open_store(store), cfg, force=force)
        else:
            raise AbshapeError("give --explore ID (UPSA) or --env abshape/FlagCollection-<map>-v0 with --tiling K or "
                               "--abstraction rooms" + (f"; '{env}' is not a Flag Collection map" if env else ""))
    show(result, as_json)


@app.command()
def solve(amdp_id: Annotated[str, typer.Option("--amdp", help="Id of a finished build-amdp stage.")],
          gamma: Annotated[float | None, typer.Option(help="Discount γ [preset].")] = None,
          tol: Annotated[float | None, typer.Option(help="Stop when no value changes by more than this [preset].")] = None,
          unseen: Annotated[str | None, typer.Option(help="Value of unexplored states: worst or zero (thesis) [preset].")] = None,
          force: Force = False, store: Store = None, as_json: Json = False) -> None:
    """Solve the AMDP by value iteration: V over abstract states (thesis §4.3)."""
    with user_errors():
        run_store = stages.existing_store(store)
        cfg = replace(solve_preset(stages.env_of(run_store, amdp_id, "amdp")), gamma=gamma, tol=tol, unseen=unseen)
        result = stages.solve_stage(run_store, amdp_id, cfg, force=force)
    show(result, as_json)


@app.command("train-vae")
def train_vae(explore_id: Annotated[str, typer.Option("--explore", help="Id of a finished CarRacing exploration (its frames).")],
              batches: Annotated[int | None, typer.Option(help="Training batches (thesis §5.10: 5 000) [profile: small 300, paper 5000].")] = None,
              batch_size: Annotated[int | None, typer.Option(help="Frames per batch (§5.10: 128) [128].")] = None,
              latent: Annotated[int | None, typer.Option(help="Latent dimensions (§5.10: 128) [128].")] = None,
              snapshots: Annotated[str | None, typer.Option(help="Batches after which to keep reconstructions [profile: 50,150,300 / 50,500,5000].")] = None,
              device: Annotated[str | None, typer.Option(help="auto (a GPU when there is one), cpu or cuda [auto].")] = None,
              profile: Profile = "small", seed: Seed = None, force: Force = False, store: Store = None, as_json: Json = False) -> None:
    """Train the VAE whose encoder is LPSA's abstraction (thesis §5.10): loss curve and reconstructions as artifacts."""
    with user_errors():
        run_store = stages.existing_store(store)
        cfg = replace(lpsa_preset(profile).vae, batches=batches, batch_size=batch_size, latent=latent,
                      snapshots=_bins(snapshots))
        with progress_bars(as_json) as report:
            result = stages.vae_stage(run_store, explore_id, cfg, seed or 0, device or "auto", force=force, report=report)
    show(result, as_json)


@app.command()
def train(method: Annotated[str, typer.Option(help="dqn, upsa, mrl; qlambda (Flag Collection); abstract or lpsa (CarRacing).")] = "upsa",
          env: Env = "MountainCar-v0",
          seed: Seed = None,
          seeds: Annotated[str | None, typer.Option(help="Several seeds: 0-9 or 1,4,7.")] = None,
          jobs: Annotated[int, typer.Option(help="Worker processes for several seeds.")] = 1,
          episodes: Annotated[int | None, typer.Option(help="Training episodes [preset].")] = None,
          explore_episodes: Annotated[int | None, typer.Option(help="Exploration episodes (upsa) [preset].")] = None,
          partitions: Partitions = None, explore_partitions: ExplorePartitions = None,
          explore_action_repeat: Annotated[int | None, typer.Option(help="Ground steps per exploratory action [preset].")] = None,
          action_repeat: Annotated[int | None, typer.Option(help="Ground steps per learner action [preset].")] = None,
          unseen: Annotated[str | None, typer.Option(help="Value of unexplored states: worst or zero [preset].")] = None,
          revise: Annotated[bool | None, typer.Option("--revise/--no-revise", help="Extend and re-solve the AMDP with the learner's transitions [preset].")] = None,
          shape_on: Annotated[str | None, typer.Option(help="every-step or abstract-change [preset].")] = None,
          omega: Annotated[float | None, typer.Option(help="Shaping scale ω [preset].")] = None,
          tiling: Tiling = None, abstraction: Abstraction = None, map_file: MapFile = None,
          vae: Annotated[str | None, typer.Option("--vae", help="CarRacing abstract / lpsa: id of a finished train-vae.")] = None,
          abstract_episodes: Annotated[int | None, typer.Option(help="CarRacing lpsa: the abstract agent's episodes [profile].")] = None,
          device: Annotated[str | None, typer.Option(help="CarRacing dqn / lpsa: where the CNN ground agent learns: auto (a GPU when there is one), cpu or cuda [auto].")] = None,
          profile: Profile = "small",
          force: Force = False, store: Store = None, as_json: Json = False) -> None:
    """Train DQN (plain, UPSA, MRL), Q(λ) on Flag Collection (plain, tiles, rooms), or on CarRacing the
    abstract agent, the CNN DQN and LPSA.

    Upstream stages (explore → build-amdp → solve) are run or reused first."""
    with user_errors():
        stages.check_method(method, env)
        chosen = stages.parse_seeds(seed, seeds)
        if jobs < 1:
            raise AbshapeError(f"--jobs must be at least 1, got {jobs}")
        if method == "qlambda":
            base = flag_preset(env, map_file=map_file, abstraction=abstraction, tile=tiling)
            config = replace(base, qlambda=replace(base.qlambda, episodes=episodes), omega=omega)
        elif env == CAR_RACING:
            base = lpsa_preset(profile)
            if method == "abstract":
                episodes, abstract_episodes = None, episodes
            config = replace(base, vae_id=vae, omega=omega, device=device, ground=replace(base.ground, episodes=episodes),
                             abstract=replace(base.abstract, episodes=abstract_episodes))
            if vae is not None:  # resolve a prefix in an existing store, before any store is created
                config = replace(config, vae_id=stages.existing_store(store).get(vae)["id"])
        elif tiling or abstraction or map_file:
            raise AbshapeError("--tiling, --abstraction and --map are for --method qlambda on Flag Collection")
        elif device:
            raise AbshapeError(f"--device is for CarRacing's CNN agents ({CAR_RACING}); the MLP agents learn on the CPU")
        else:
            base = preset(env)
            config = replace(base, dqn=replace(base.dqn, episodes=episodes),
                             explore=replace(base.explore, episodes=explore_episodes, partitions=_bins(partitions),
                                             explore_partitions=_bins(explore_partitions),
                                             action_repeat=explore_action_repeat),
                             solve=replace(base.solve, unseen=unseen),
                             shaping=replace(base.shaping, revise=revise, shape_on=shape_on, omega=omega,
                                             action_repeat=action_repeat))
        with progress_bars(as_json) as report:
            result = stages.train_stage(stages.open_store(store), method, config, chosen, jobs=jobs, force=force,
                                        report=report)
    show(result, as_json)


@app.command()
def plot(run_ids: Annotated[list[str] | None, typer.Argument(help="Training runs to plot [default: newest of each method].")] = None,
         env: Annotated[str | None, typer.Option(help="Only runs on this environment.")] = None,
         out: Annotated[Path, typer.Option(help="Output path without suffix: writes .png and .pdf.")] = Path("figures/comparison"),
         window: Annotated[int, typer.Option(help="Smoothing window in episodes (thesis: 25; Q(λ) runs: episodes/10).")] = 25,
         figure: Annotated[str, typer.Option(help="curves (Fig 4.4, or 3.3 for Q(λ) runs), timing (Fig 3.4), "
                                                  "maps (Fig 3.1) or partition (Fig 3.2).")] = "curves",
         tiling: Tiling = None, abstraction: Abstraction = None, map_file: MapFile = None,
         store: Store = None, as_json: Json = False) -> None:
    """Reward against time and episodes (Figs 4.4, 3.3, 5.10; mean ± 95 % CI), or Figs 3.1, 3.2, 3.4."""
    with user_errors():
        if window < 1:
            raise AbshapeError(f"--window must be at least 1, got {window}")
        if figure == "maps":
            paths = stages.plot_maps_stage(out)
        elif figure == "partition":
            if env is None or not is_flag_env(env):
                raise AbshapeError("--figure partition needs --env abshape/FlagCollection-<map>-v0")
            paths = stages.plot_partition_stage(flag_preset(env, map_file=map_file, abstraction=abstraction, tile=tiling).amdp, out)
        else:
            paths = stages.plot_stage(stages.existing_store(store), run_ids, env, out, window, figure)
    if as_json:
        typer.echo(json.dumps([str(p) for p in paths]))
    else:
        typer.echo("\n".join(f"wrote {p}" for p in paths))


@runs_app.command("list")
def runs_list(kind: Annotated[str | None, typer.Option(help="Only stages of this kind (explore, amdp, solve, train).")] = None,
              status: Annotated[str | None, typer.Option(help="Only stages with this status (running, done, failed, stale).")] = None,
              store: Store = None, as_json: Json = False) -> None:
    """List the stages, newest first."""
    with user_errors():
        records = stages.existing_store(store).stages(kind=kind, status=status)
    for record in records:
        record["method"] = record["config"].get("method", "")
        record["env"] = record["config"].get("env", "")
    if as_json:
        typer.echo(json.dumps(records, default=str, indent=2))
        return
    table = Table("id", "kind", "method", "env", "seed", "status", "duration_s", "parents")
    for r in records:
        table.add_row(r["id"], r["kind"], r["method"], r["env"], _cell(r["seed"]), r["status"], _cell(r["duration_s"]),
                      ",".join(r["parents"]))
    Console().print(table)


@runs_app.command("show")
def runs_show(run_id: Annotated[str, typer.Argument(help="Stage id (a unique prefix is enough).")],
              store: Store = None, as_json: Json = False) -> None:
    """Show one stage: configuration, lineage, status, timings, summary and artifacts."""
    with user_errors():
        run_store = stages.existing_store(store)
        record = run_store.get(run_id)
        record["artifacts"] = run_store.artifacts(record["id"])
        record["children"] = run_store.children(record["id"])
    if as_json:
        typer.echo(json.dumps(record, default=str, indent=2))
        return
    table = Table("field", "value", show_header=False)
    for key, value in record.items():
        if key == "artifacts":
            value = "\n".join(f"{a['name']}  {a['size']} B  sha256 {a['sha256'][:12]}…" for a in value)
        elif isinstance(value, (dict, list)):
            value = json.dumps(value, indent=1)
        table.add_row(key, _cell(value))
    Console().print(table)


@runs_app.command("export")
def runs_export(run_id: Annotated[str, typer.Argument(help="Stage id (a unique prefix is enough).")],
                out: Annotated[Path | None, typer.Option(help="Folder to write into [default: ./export-<id>].")] = None,
                store: Store = None, as_json: Json = False) -> None:
    """Export a stage as files a notebook reads: metrics.csv (pandas), *.npz (numpy), stage.json."""
    with user_errors():
        run_store = stages.existing_store(store)
        record = run_store.get(run_id)
        paths = stages.export_stage(run_store, record["id"], out or Path(f"export-{record['id']}"))
    if as_json:
        typer.echo(json.dumps([str(p) for p in paths]))
    else:
        typer.echo("\n".join(f"wrote {p}" for p in paths))
