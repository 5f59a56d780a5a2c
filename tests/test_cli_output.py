"""What the commands show: every default in the help, options grouped by method, local times and unique
id prefixes, narrow terminals, figure names, exports."""

import csv
import re
from datetime import datetime
from pathlib import Path

import pandas as pd
import pytest

from abshape_cli.cli.runs_commands import local_time, short_envs, short_ids
from abshape_cli.presets import LPSA_PROFILES, PRESETS
from cli_helpers import SMALL, run_json

ROOT = Path(__file__).parent.parent


STANDARD = "abshape/FlagCollection-Standard-v0"


def help_text(cli, monkeypatch, *command: str) -> str:
    """A command's ``--help`` as one line of words: the panels' borders gone, wrapped lines joined."""
    monkeypatch.setenv("COLUMNS", "200")
    code, out, err = cli(*command, "--help")
    assert code == 0, err
    lines = (line.strip().strip("│╭╮╰╯─").strip() for line in out.splitlines())
    return " ".join(" ".join(lines).split())


def _per_domain(get) -> list[str]:
    names = {"MountainCar-v0": "Mountain Car", "abshape/PuddleWorld-v0": "Puddle World",
             "abshape/Catcher-v0": "Catcher"}
    return [f"{names[env]} {get(p)}" for env, p in PRESETS.items()]


STORE_DEFAULTS = ["ABSHAPE_STORE", "./abshape-runs"]


EXPECTED = {
    "train": [*_per_domain(lambda p: p.dqn.episodes), "Mountain Car 500", "Catcher 1000", "other tasks 300",
              "Flag Collection 1000", "small 60 / paper 8000",  # episodes
              "Mountain Car 50,50", "Catcher 20,10,20,10", "Catcher 10,5,10,5",  # partitions (Table 4.1)
              'Mountain Car "position > 0.5"', "Mountain Car mean-return", "Catcher 16",  # goal, reward, repeat
              "Flag Collection 20", "CarRacing 0.0025", "default: --revise", "default: worst", "default: auto",
              "default: upsa", "e.g. [dqn] learning_rate = 3e-4", "small 30 / paper 1000", "small 16 / paper 64",
              "small 2 / paper 4", *STORE_DEFAULTS],
    "explore": [*_per_domain(lambda p: p.explore.episodes), "Puddle World 1000", "Catcher 500", "small 20 / paper 100",
                "Mountain Car 50,50", "Mountain Car 5,5", "Mountain Car 64", "default: 0.1",
                "default: MountainCar-v0", "default: small", *STORE_DEFAULTS],
    "solve": [*_per_domain(lambda p: p.solve.gamma), "Mountain Car 0.995", "Catcher 0.95", "Flag Collection 0.99",
              "default: 1e-06", "default: worst", *STORE_DEFAULTS],
    "train-vae": ["small 300 / paper 5000", "128 in both profiles", "small 50,150,300 / paper 50,500,5000",
                  f"paper {LPSA_PROFILES['paper'].vae.batches}", "default: auto", *STORE_DEFAULTS],
    "plot": ["figures/mountaincar-curves", "figures/maps", "default: 25", "default: curves", *STORE_DEFAULTS],
    "runs export": ["./export-<id>", *STORE_DEFAULTS],
    "runs list": ["explore, amdp, solve, vae, mdn-rnn, train", *STORE_DEFAULTS],
}


@pytest.mark.parametrize("command", list(EXPECTED))
def test_the_help_shows_every_default(cli, monkeypatch, command):
    text = help_text(cli, monkeypatch, *command.split())
    missing = [value for value in EXPECTED[command] if value not in text]
    assert not missing, (missing, text)
    assert not re.search(r" \.( |$)", text) and "()" not in text, text  # nothing eaten as markup
    assert "<bool>" not in text  # a flag takes no value


PANELS = {  # train's help panels in order, each with the options it holds; the rest apply to every method
    "UPSA and MRL (control tasks)": ["--partitions", "--names", "--action-repeat", "--shape-on"],
    "UPSA": ["--preset", "--bounds", "--explore-episodes", "--explore-partitions", "--explore-action-repeat", "--goal",
             "--reward", "--unseen", "--scale", "--revise", "--allow-flat-potential"],
    "Q(λ) on Flag Collection": ["--tiling", "--abstraction", "--map"],
    "CarRacing: abstract, dqn, lpsa": ["--profile", "--vae", "--abstract-episodes", "--device"],
    "Stages you built: upsa, qlambda": ["--explore", "--amdp", "--solve"],
}


def test_flags_are_plain_and_trains_options_are_grouped_by_method(cli, monkeypatch):
    text = help_text(cli, monkeypatch, "train")
    assert "--force Rerun" in text and "--json Print" in text and "--help Show" in text
    where = [text.index(f" {title} {options[0]} ") for title, options in PANELS.items()]
    assert where == sorted(where)
    for (title, options), begin, end in zip(PANELS.items(), where, [*where[1:], len(text)]):
        section = text[begin:end]
        assert all(f" {option} " in section for option in options), (title, section)
    general = text[:where[0]]
    for option in ("--method", "--env", "--seed", "--seeds", "--jobs", "--episodes", "--omega", "--set", "--config",
                   "--force", "--store", "--json"):
        assert f" {option} " in general, option


def test_the_map_option_points_at_the_map_format(cli, monkeypatch):
    assert "docs/environments.md" in help_text(cli, monkeypatch, "train")
    assert "## Flag Collection (Chapter 3)" in (ROOT / "docs" / "environments.md").read_text()


def test_times_are_local_iso_and_prefixes_unique():
    epoch = 1_797_194_363.8
    assert local_time(epoch) == datetime.fromtimestamp(epoch).astimezone().isoformat(timespec="seconds")
    assert re.fullmatch(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d[+-]\d\d:\d\d", local_time(epoch))
    assert local_time(None) == ""
    ids = ["0123456789abcdef", "0123456789abffff", "fedcba9876543210"]
    assert short_ids(ids) == {"0123456789abcdef": "0123456789abc", "0123456789abffff": "0123456789abf",
                              "fedcba9876543210": "fedcba98"}
    assert short_envs(["MountainCar-v0", "abshape/Catcher-v0", STANDARD]) == {
        "MountainCar-v0": "MountainCar", "abshape/Catcher-v0": "Catcher", STANDARD: "FlagCollection-Standard"}
    assert short_envs(["CartPole-v0", "CartPole-v1"]) == {"CartPole-v0": "CartPole-v0", "CartPole-v1": "CartPole-v1"}


def test_runs_list_at_80_columns_and_runs_show(cli, tmp_path, monkeypatch):
    explored = run_json(cli, "explore", *SMALL, "--episodes", "2", "--seed", "1")
    amdp = run_json(cli, "build-amdp", "--explore", explored["id"])
    solved = run_json(cli, "solve", "--amdp", amdp["id"])
    [upsa] = run_json(cli, "train", "--method", "upsa", *SMALL, "--episodes", "1", "--explore-episodes", "2",
                      "--seed", "1", "--allow-flat-potential")
    for env in ("abshape/Catcher-v0", "abshape/PuddleWorld-v0"):
        run_json(cli, "train", "--method", "dqn", "--env", env, "--episodes", "1")
    run_json(cli, "train", "--method", "qlambda", "--env", STANDARD, "--tiling", "5", "--episodes", "2")

    monkeypatch.setenv("COLUMNS", "80")
    code, out, err = cli("runs", "list")
    assert code == 0, err
    lines = out.splitlines()
    assert max(map(len, lines)) <= 80 and "…" not in out, out
    assert lines[0].split()[:8] == ["id", "created", "kind", "method", "env", "seed", "status", "secs"]
    records = {r["id"]: r for r in run_json(cli, "runs", "list")}
    rows = {line.split()[0]: line for line in lines[1:] if line.strip() and not line.startswith("parents")}
    assert len(rows) == len(records)
    for prefix, line in rows.items():  # every prefix shown is usable
        [full] = [sid for sid in records if sid.startswith(prefix)]
        assert run_json(cli, "runs", "show", prefix)["id"] == full
        assert local_time(records[full]["created"], "%m-%d %H:%M") in line
    assert {"MountainCar", "Catcher", "PuddleWorld", "FlagCollection-Standard"} <= set(out.split())

    # seeds: an amdp or solve stage shows none, hand-built or built by train; an explore or train its own
    chain_solve = run_json(cli, "runs", "show", upsa["parents"][0])
    chain_amdp = run_json(cli, "runs", "show", chain_solve["parents"][0])
    for stage in (amdp, solved, chain_solve, chain_amdp):
        assert records[stage["id"]]["seed"] is None and run_json(cli, "runs", "show", stage["id"])["seed"] is None
        assert records[stage["id"]]["env"] == "MountainCar-v0"
    assert records[explored["id"]]["seed"] == 1 and records[upsa["id"]]["seed"] == 1

    shown = run_json(cli, "runs", "show", upsa["id"][:8])
    assert isinstance(shown["created"], float) and isinstance(shown["finished"], float)  # epoch seconds in --json
    monkeypatch.setenv("COLUMNS", "200")
    code, out, _ = cli("runs", "show", upsa["id"][:8])
    assert code == 0 and local_time(shown["created"]) in out and local_time(shown["finished"]) in out
    assert "e+09" not in out and "the computation, as the stage measured it" in out and "finished − started" in out


def test_default_figure_names_say_what_and_where(cli, tmp_path):
    run_json(cli, "train", "--method", "dqn", "--episodes", "2")
    run_json(cli, "train", "--method", "qlambda", "--env", STANDARD, "--tiling", "5", "--episodes", "3",
             "--seeds", "0-1")
    files = {}
    for args in (["--env", "MountainCar-v0", "--window", "1"], ["--env", STANDARD, "--window", "1"],
                 ["--figure", "timing", "--env", STANDARD], ["--figure", "maps"],
                 ["--figure", "partition", "--env", STANDARD, "--tiling", "7"],
                 ["--figure", "partition", "--env", STANDARD, "--abstraction", "rooms"]):
        for path in run_json(cli, "plot", *args)["files"]:
            files[Path(path).as_posix()] = (tmp_path / path).stat().st_size
    assert set(files) == {f"figures/{name}.{suffix}" for suffix in ("png", "pdf") for name in (
        "mountaincar-curves", "flagcollection-standard-curves", "flagcollection-standard-timing", "maps",
        "flagcollection-standard-partition-7", "flagcollection-standard-partition-rooms")}
    assert all(files.values())


def test_metrics_csv_writes_whole_numbers_as_integers(cli, tmp_path):
    [run] = run_json(cli, "train", "--method", "dqn", "--episodes", "2")
    run_json(cli, "runs", "export", run["id"], "--out", "exp")
    with open(tmp_path / "exp" / "metrics.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    # MountainCar's episodes: 200 steps, return −200, written as such (not 200.0); the times stay floats
    assert [row["env_steps"] for row in rows] == ["200", "400"] and {row["return"] for row in rows} == {"-200"}
    metrics = pd.read_csv(tmp_path / "exp" / "metrics.csv")
    assert metrics["env_steps"].dtype.kind == "i" and metrics["time_s"].dtype.kind == "f"

    from abshape_cli.results import integral

    frame = integral(pd.DataFrame({"a": [1.0, 2.0], "b": [1.5, 2.0], "c": [3.0, float("nan")]}))
    assert frame.to_csv(index=False) == "a,b,c\n1,1.5,3\n2,2.0,\n"
