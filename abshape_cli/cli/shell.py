"""What every command shares: usage errors and a user's mistakes as one line with exit code 2, Ctrl-C as
exit code 130 with the finished stages kept, progress bars, and the tables results are printed in."""

from __future__ import annotations

import json
import os
import sqlite3
import sys
import time
from collections.abc import Callable
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import typer
from rich.console import Console
from rich.table import Table
from typer.core import TyperGroup

from abshape_cli.errors import AbshapeError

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


console = Console(stderr=True)


@contextmanager
def user_errors(as_json: bool = False):
    """A user's mistake → ``error: <message>`` on one line (on stderr; with ``as_json`` also
    ``{"error": "<message>"}`` on stdout, for scripts) and exit code 2; nothing written."""
    try:
        yield
    except AbshapeError as error:
        fail(error, as_json)
    except Exception as error:
        from registry import (
            StoreError,  # the store's own user errors (an unknown id, a corrupt artifact): loaded by now
        )

        if isinstance(error, sqlite3.DatabaseError):  # an index damaged where opening it did not read
            fail(AbshapeError(f"the run store's index is unreadable ({error}): it is damaged; move it away and "
                              "rebuild it from the stages' folders (abshape runs rebuild-index), or restore it "
                              "from a backup"), as_json)
        if not isinstance(error, StoreError):
            raise
        fail(error, as_json)


def fail(error: Exception, as_json: bool = False):
    message = " ".join(str(error).split())
    if as_json:
        typer.echo(json.dumps({"error": message}))
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code=2) from None


@contextmanager
def progress_bars(quiet: bool, prune: bool = False):
    """A rich progress bar per task label (explore seed 0, upsa seed 0, …); nothing when ``quiet``.
    The bars appear with the first report, so a command that fails its checks prints only its error.
    ``prune``: a bar goes once its task is complete (a sweep's many stages), but a ``sweep:`` bar. Where
    stderr is no terminal (a log file, CI), a line per task every :data:`LINE_EVERY_S` seconds instead."""
    if quiet:
        yield None
        return
    if not console.is_terminal:
        yield progress_lines()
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


LINE_EVERY_S = 10.0
"""Seconds between two progress lines of one task where stderr is no terminal."""


def progress_lines(every_s: float = LINE_EVERY_S, clock: Callable[[], float] = time.monotonic):
    """A progress report that prints ``<label>: <done>/<total> (<seconds> s)`` on stderr when a task starts,
    at most every ``every_s`` seconds while it runs, and when it is complete."""
    start: dict[str, float] = {}
    last: dict[str, float] = {}

    def report(label: str, done: int, total: int) -> None:
        now = clock()
        start.setdefault(label, now)
        if label in last and done < total and now - last[label] < every_s:
            return
        if label in last and done >= total and last[label] == float("inf"):
            return  # its last line is printed already
        last[label] = float("inf") if done >= total else now
        typer.echo(f"{label}: {done}/{total} ({now - start[label]:.0f} s)", err=True)

    return report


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
        table.add_row(*(cell(record.get(c)) for c in columns))
    Console().print(table)
    for record in records:
        if record.get("summary"):
            Console().print(f"[bold]{record['id']}[/bold] " + ", ".join(f"{k}={cell(v)}" for k, v in record["summary"].items()))


def cell(value) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    return "" if value is None else str(value)


def writing(out: Path | None, write: Callable[[], Any]):
    """``write()``, with a file that cannot be written (a folder that is a file, no permission) as one line."""
    try:
        return write()
    except OSError as error:
        where = error.filename or out
        raise AbshapeError(f"cannot write {where}: {error.strerror or error}; give --out a path in a folder you may "
                           "write") from None


def pipeline():
    """The stages layer (:mod:`abshape_cli.pipeline.stages`), imported only once a command's checks have
    passed: it brings torch, which ``--help`` and every error about the options do without."""
    from abshape_cli.pipeline import stages

    return stages
