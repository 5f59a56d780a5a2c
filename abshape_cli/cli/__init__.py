"""The ``abshape`` command line: a thin Typer shell, one module per command group.

Each command parses its options, makes its request through the torch-free request layer
(:mod:`abshape_cli.requests`: the checks, shared with the API, the sweeps and the benchmarks), makes one
call onto the stages layer (:mod:`abshape_cli.pipeline.stages`) or the results (:mod:`abshape_cli.results`),
and prints the answer (a rich table, or JSON with ``--json``). A user's mistake prints one line,
``error: …``, and exits with code 2 (:mod:`~abshape_cli.cli.shell`). The modules that need torch or
matplotlib are imported only once a command's checks have passed, so ``abshape --help`` and every error
about the options stay fast.

* :mod:`~abshape_cli.cli.stage_commands`: ``explore``, ``build-amdp``, ``solve``, ``train-vae``
* :mod:`~abshape_cli.cli.train_commands`: ``train``, ``sweep``
* :mod:`~abshape_cli.cli.plot_commands`: ``plot``
* :mod:`~abshape_cli.cli.evaluate_commands`: ``evaluate``
* :mod:`~abshape_cli.cli.runs_commands`: ``runs list``, ``runs show``, ``runs export``, ``runs rebuild-index``
* :mod:`~abshape_cli.cli.help`: the defaults the help shows and the shared option declarations
"""

import typer

from abshape_cli.cli import evaluate_commands, plot_commands, runs_commands, stage_commands, train_commands
from abshape_cli.cli.shell import OneLineErrors

app = typer.Typer(cls=OneLineErrors, no_args_is_help=True, add_completion=False,
                  help="Automatic abstractions of a task, turned into potential-based reward shaping.")
app.command()(stage_commands.explore)
app.command("build-amdp")(stage_commands.build_amdp)
app.command()(stage_commands.solve)
app.command("train-vae")(stage_commands.train_vae)
app.command()(train_commands.train)
app.command()(train_commands.sweep)
app.command()(plot_commands.plot)
app.command()(evaluate_commands.evaluate)

runs = typer.Typer(cls=OneLineErrors, no_args_is_help=True, help="List, show and export stages in the run store.")
runs.command("list")(runs_commands.runs_list)
runs.command("show")(runs_commands.runs_show)
runs.command("export")(runs_commands.runs_export)
runs.command("rebuild-index")(runs_commands.runs_rebuild_index)
app.add_typer(runs, name="runs")
