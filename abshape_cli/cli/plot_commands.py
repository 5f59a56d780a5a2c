"""``plot``: learning curves and the thesis's other figures from the run store, and ``--stats``'s table."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from abshape_cli import requests
from abshape_cli.cli.help import Abstraction, Json, MapFile, Store, Tiling
from abshape_cli.cli.shell import user_errors, writing
from abshape_cli.config import parse_settings
from abshape_cli.envs import env_family
from abshape_cli.errors import AbshapeError
from abshape_cli.presets import flag_preset
from abshape_cli.store import existing_store


def results():
    """:mod:`abshape_cli.results`, imported once the options are checked (it brings pandas and matplotlib)."""
    from abshape_cli import results as reading

    return reading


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
         threshold: Annotated[float | None, typer.Option("--threshold", metavar="R", help="With --stats: also compare the environment steps until each run's trailing 100-episode mean return first reaches R (exploration steps counted; a run that never does counts all its steps, flagged).")] = None,
         axis: Annotated[str, typer.Option(help="The x axis of a control task's return panels: steps (every environment step each method spent, exploration included) or time (each run's own time: its steps × its method's measured cost per step).")] = "steps",
         evaluation: Annotated[bool, typer.Option("--evaluation", help="Draw the greedy evaluation returns (every dqn.eval_every training episodes) against environment steps and training episodes, instead of the training returns.")] = False,
         tiling: Tiling = None, abstraction: Abstraction = None, map_file: MapFile = None,
         store: Store = None, as_json: Json = False) -> None:
    """Reward against environment steps, time and episodes (Figs 4.4, 3.3, 5.10; mean ± 95 % CI), or Figs 3.1, 3.2, 3.4.

    One curve per configuration (everything but the seed) and code version: runs that differ in any
    value are never averaged together; the legend names the values in which the curves differ. With
    --stats, one table of every curve against the baseline: mean ± t, the difference with its Welch interval,
    IQM and P(better), each score of the runs (and with --threshold R the steps to reach R)."""
    with user_errors(as_json):
        if window < 1:
            raise AbshapeError(f"--window must be at least 1, got {window}")
        requests.check_figure_options(figure, {"run_ids": run_ids, "env": env, "method": method, "where": where,
                                               "label": label, "merge_versions": merge_versions or None,
                                               "stats": stats or None, "baseline": baseline, "threshold": threshold,
                                               "tiling": tiling,
                                               "abstraction": abstraction, "map_file": map_file, "store": store,
                                               "axis": None if axis == "steps" else axis,
                                               "evaluation": evaluation or None})
        if baseline is not None and not stats:
            raise AbshapeError("--baseline chooses the group --stats compares with; add --stats")
        if threshold is not None and not stats:
            raise AbshapeError("--threshold adds the steps to a return to the --stats table; add --stats")
        groups: list = []
        statistics: list[dict] | None = None
        if figure == "maps":
            paths = writing(out, lambda: results().plot_maps_stage(out or Path("figures/maps")))
        elif figure == "partition":
            if env is None or env_family(env) != "flag":
                raise AbshapeError("--figure partition needs --env abshape/FlagCollection-<map>-v0")
            cfg = flag_preset(env, map_file=map_file, abstraction=abstraction, tile=tiling).amdp
            paths = writing(out, lambda: results().plot_partition_stage(
                cfg, out or results().default_figure(env, f"partition-{cfg.tile or cfg.abstraction}")))
        else:
            filters = parse_settings(where or [], option="--where")
            requests.check_plot_filters(method, filters, label)
            run_store = existing_store(store, read_only=True)
            groups = results().plotted_groups(run_store, run_ids, env, figure, method=method, where=filters,
                                            label_keys=label, merge_versions=merge_versions)
            if stats:
                statistics = results().group_statistics(run_store, groups, baseline, threshold)
            if evaluation:
                paths = writing(out, lambda: results().draw_evaluation(run_store, groups, out))
            else:
                paths = writing(out, lambda: results().draw_groups(run_store, groups, out, window, figure, axis))
    if as_json:
        answer = {"files": [str(p) for p in paths], "groups": [g.as_json() for g in groups]}
        typer.echo(json.dumps(answer if statistics is None else {**answer, "statistics": statistics}, indent=2))
    else:
        typer.echo("\n".join([*(f"{g.label}: n={len(g.runs)}, seeds {','.join(map(str, g.seeds))}" for g in groups),
                              *(f"wrote {p}" for p in paths)]))
        if statistics is not None:
            print_statistics(statistics)


def print_statistics(statistics: list[dict]) -> None:
    """``plot --stats``: one table, a row per curve and score: mean ± t, the difference from the baseline with
    its Welch interval, the IQM and P(better than the baseline), each with its bootstrap interval."""
    reading = results()
    names = reading.SCORES | reading.EVAL_SCORES | reading.THRESHOLD_SCORE

    def interval(estimate: dict | None, digits: int) -> str:
        if estimate is None or estimate["value"] is None:
            return "—"
        if estimate["low"] is None:
            return f"{estimate['value']:.{digits}f}"
        return f"{estimate['value']:.{digits}f} [{estimate['low']:.{digits}f}, {estimate['high']:.{digits}f}]"

    def shown(value: float, digits: int = 1) -> str:
        return f"{value:.{digits}f}" if abs(value) < 1e5 else f"{value:.3g}"

    def mean_text(score: dict) -> str:
        spread = "" if score["half_width"] is None else f" ± {shown(score['half_width'])}"
        return f"{shown(score['mean'])}{spread}"

    def difference_text(d: dict | None) -> str:
        if d is None or d["value"] is None:
            return "—"
        if d["half_width"] is None:
            return shown(d["value"])
        return f"{shown(d['value'])} [{shown(d['low'])}, {shown(d['high'])}] {d['verdict']}"

    baselines = sorted({(row["env"], row["baseline"]) for row in statistics})
    title = "95 % intervals; baseline " + "; ".join(f"{base} on {env}" for env, base in baselines)
    threshold = next((row["threshold"] for row in statistics if "threshold" in row), None)
    if threshold is not None:
        title += f"; threshold: trailing 100-episode mean ≥ {threshold:g}, exploration steps counted"
    several = len({row["env"] for row in statistics}) > 1
    table = Table(title=escape(title), title_justify="left")
    for column in (*(("env",) if several else ()), "curve", "seeds", "score", "mean ± t", "Δ vs baseline [Welch]",
                   "IQM [bootstrap]", "P(better) [bootstrap]"):
        table.add_column(escape(column))
    for key, name in names.items():
        rows = [row for row in statistics if key in row["scores"]]
        for row in rows:
            score = row["scores"][key]
            label = row["label"] + (" (baseline)" if row["label"] == row["baseline"] else "")
            what = name
            if key == "steps_to_threshold" and row.get("unreached"):
                what += f"; never reached by seeds {','.join(map(str, row['unreached']))} (their total steps)"
            table.add_row(*((reading.env_name(row["env"]),) if several else ()), escape(label), str(len(row["seeds"])),
                          escape(what), mean_text(score), escape(difference_text(score.get("difference"))),
                          escape(interval(score["iqm"], 1)), escape(interval(score["improvement"], 2)))
        if rows:
            table.add_section()
    out = Console()
    (out if out.is_terminal else Console(width=240)).print(table)  # a log or a pipe: unwrapped rows
