"""``runs list``, ``runs show`` and ``runs export``: reading the run store's stages."""

from __future__ import annotations

import json
import os
import time
from collections.abc import Sequence
from datetime import datetime
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

from abshape_cli.cli.help import Json, Store
from abshape_cli.cli.shell import cell, user_errors, writing
from abshape_cli.errors import AbshapeError
from abshape_cli.store import env_name, existing_store, rebuild_index

KINDS = ("explore", "amdp", "solve", "vae", "mdn-rnn", "train", "evaluate")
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
    names = {env: env_name(env) for env in set(envs)}
    clashes = {name for name in names.values() if list(names.values()).count(name) > 1}
    return {env: env.removeprefix("abshape/") if name in clashes else name for env, name in names.items()}


def runs_list(kind: Annotated[str | None, typer.Option(help=f"Only stages of this kind ({', '.join(KINDS)}).")] = None,
              status: Annotated[str | None, typer.Option(help="Only stages with this status (running, done, failed, interrupted, stale).")] = None,
              store: Store = None, as_json: Json = False) -> None:
    """List the stages, newest first: a unique id prefix (any command takes it), when each was created
    (local time), its kind, method, environment, seed, status, computation seconds and parents."""
    with user_errors(as_json):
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
             cell(r["seed"]), _status(r), _seconds(r["duration_s"]), "\n".join(prefix.get(p, p) for p in r["parents"]))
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


def runs_show(run_id: Annotated[str, typer.Argument(help="Stage id (a unique prefix is enough).")],
              store: Store = None, as_json: Json = False) -> None:
    """Show one stage: configuration, lineage, status, times (local; epoch seconds with --json), summary,
    artifacts, and the machine that computed it (computed_on: host, CPU, torch's CPU capability; host is the
    machine that recorded it, a cluster's driver). Runs repeat to the digit only on one kind of CPU.

    duration_s is the stage's own computation, as it measured it (a seed trained in one batch with others, by train --seeds: its share of the batch's time). finished − started is the wall time from being recorded running to done: it also counts writing the results (milliseconds), a batch's whole time, and any wait: train --jobs N records every stage of its chains running when it begins, so a stage there also waits for a worker process and for the stages before it."""
    with user_errors(as_json):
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
        table.add_row(key, cell(value))
    Console().print(table)


def runs_export(run_id: Annotated[str, typer.Argument(help="Stage id (a unique prefix is enough).")],
                out: Annotated[Path | None, typer.Option(help="Folder to write into (default: ./export-<id>); it must be new or empty, unless --force.")] = None,
                force: Annotated[bool, typer.Option("--force", help="Write into a folder that has files already, replacing those of the same names.")] = False,
                store: Store = None, as_json: Json = False) -> None:
    """Export a stage as files a notebook reads: metrics.csv (pandas), *.npz (numpy), stage.json."""
    with user_errors(as_json):
        from abshape_cli import results  # pandas: only for an export

        run_store = existing_store(store, read_only=True)
        record = run_store.get(run_id)
        folder = out or Path(f"export-{record['id']}")
        if writing(folder, lambda: folder.exists() and not folder.is_dir()):
            raise AbshapeError(f"--out {folder} is a file, not a folder; give a folder to export into")
        if writing(folder, lambda: folder.is_dir() and any(folder.iterdir())) and not force:
            raise AbshapeError(f"--out {folder} has files already; give a new or empty folder, or --force to write "
                               "into it (replacing files of the same names)")
        paths = writing(folder, lambda: results.export_stage(run_store, record["id"], folder))
    if as_json:
        typer.echo(json.dumps([str(p) for p in paths]))
    else:
        typer.echo("\n".join(f"wrote {p}" for p in paths))


def runs_rebuild_index(store: Store = None, as_json: Json = False) -> None:
    """Rebuild a run store's lost or emptied index from its stages' folders: every finished stage comes back
    with its configuration, lineage, artifacts (checksums verified) and metrics. Unfinished stages cannot
    come back; their folders are kept and a rerun computes them again."""
    with user_errors(as_json):
        answer = rebuild_index(store)
    if as_json:
        typer.echo(json.dumps(answer, indent=2))
        return
    typer.echo(f"rebuilt the index: {answer['stages']} stages, {answer['metrics']} metric rows")
    if answer["skipped"]:
        typer.echo(f"skipped {len(answer['skipped'])} unfinished stage folders (rerun their commands)")
    if answer["damaged"]:
        typer.echo(f"damaged, whose files no longer match their records (rerun with --force): "
                   f"{', '.join(answer['damaged'])}")
