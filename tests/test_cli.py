import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import typer

from abshape_cli import CODE_VERSION
from abshape_cli.cli import app
from cli_helpers import SMALL, STORE, run_json, store_state


@pytest.fixture
def pipeline(cli):
    """A tiny explore → build-amdp → solve in the temporary folder's default store."""
    explored = run_json(cli, "explore", *SMALL, "--episodes", "3", "--seed", "1")
    amdp = run_json(cli, "build-amdp", "--explore", explored["id"])
    solved = run_json(cli, "solve", "--amdp", amdp["id"])
    return explored, amdp, solved


def test_every_command_has_help(cli):
    group = typer.main.get_command(app)
    commands = [name for name in group.commands if name != "runs"] + ["runs list", "runs show", "runs export"]
    assert {"explore", "build-amdp", "solve", "train", "plot"} <= set(commands)
    for command in commands:
        code, out, _ = cli(*command.split(), "--help")
        assert code == 0 and "Usage" in out, command


def test_stages_chain_and_are_reused(cli, pipeline):
    explored, amdp, solved = pipeline
    assert explored["status"] == amdp["status"] == solved["status"] == "done"
    assert amdp["parents"] == [explored["id"]] and solved["parents"] == [amdp["id"]]
    assert amdp["summary"]["abstract_states"] == 100
    # 3 exploration episodes never reach Mountain Car's goal: nothing to iterate, and the solve says so
    assert solved["summary"]["iterations"] == 0 and solved["summary"]["seen_states_reaching_goal"] == 0
    assert "same value" in solved["summary"]["warnings"][0]
    again = run_json(cli, "explore", *SMALL, "--episodes", "3", "--seed", "1")
    assert again["id"] == explored["id"] and again["reused"]
    forced = run_json(cli, "explore", *SMALL, "--episodes", "3", "--seed", "1", "--force")
    assert forced["id"] == explored["id"] and not forced["reused"]


def test_goal_and_reward_options_make_a_new_amdp(cli, pipeline):
    explored, amdp, _ = pipeline
    other = run_json(cli, "build-amdp", "--explore", explored["id"], "--reward", "step-penalty",
                     "--goal", "position > 0.3 and velocity > 0")
    assert other["id"] != amdp["id"] and other["config"] == {"reward_mode": "step-penalty",
                                                             "goal": "position > 0.3 and velocity > 0",
                                                             "termination": "states", "terminal_share": 0.0}


def test_tiny_end_to_end_train_plot_and_export(cli, tmp_path):
    common = ["--env", "MountainCar-v0", "--episodes", "2", "--seeds", "0-1"]
    tiny = ["--explore-episodes", "2", *SMALL, "--allow-flat-potential"]  # 2 episodes never reach the goal
    upsa = run_json(cli, "train", "--method", "upsa", *common, *tiny)
    dqn = run_json(cli, "train", "--method", "dqn", *common)
    assert [r["seed"] for r in upsa] == [0, 1] and all(r["status"] == "done" for r in upsa + dqn)
    assert all(len(r["parents"]) == 1 for r in upsa) and all(r["parents"] == [] for r in dqn)
    # the upstream stages exist, and a second request reuses everything
    assert {s["kind"] for s in run_json(cli, "runs", "list")} == {"explore", "amdp", "solve", "train"}
    again = run_json(cli, "train", "--method", "upsa", *common, *tiny)
    assert all(r["reused"] for r in again)

    paths = run_json(cli, "plot", "--out", "figs/cmp", "--window", "2")["files"]
    assert sorted(Path(p).suffix for p in paths) == [".pdf", ".png"] and all(Path(p).stat().st_size for p in paths)

    shown = run_json(cli, "runs", "show", upsa[0]["id"][:8])
    assert shown["id"] == upsa[0]["id"] and [a["name"] for a in shown["artifacts"]] == ["q_network.pt"]
    exported = run_json(cli, "runs", "export", upsa[0]["id"], "--out", "exp")
    metrics = pd.read_csv(tmp_path / "exp" / "metrics.csv")
    assert len(metrics) == 2 and {"return", "time_s", "env_steps", "td_loss"} <= set(metrics.columns)
    amdp_id = run_json(cli, "runs", "show", shown["parents"][0])["parents"][0]
    run_json(cli, "runs", "export", amdp_id, "--out", "amdp")
    with np.load(tmp_path / "amdp" / "amdp.npz") as npz:
        assert npz["goal"].shape == (100,) and len(npz["src"]) == len(npz["reward"])
    assert len(exported) >= 3


@pytest.mark.parametrize("env", ["abshape/PuddleWorld-v0", "abshape/Catcher-v0", "MountainCar-v0"])
def test_every_method_runs_on_every_environment(cli, env):
    for method in ("dqn", "mrl", "upsa"):
        # only UPSA explores (an option a method does not read is refused); 2 exploration episodes may reach no goal
        upsa = ["--explore-episodes", "2", "--allow-flat-potential"] if method == "upsa" else []
        [run] = run_json(cli, "train", "--method", method, "--env", env, "--episodes", "1", *upsa)
        assert run["status"] == "done" and run["config"]["method"] == method and run["summary"]["episodes"] == 1


def test_runs_list_table(cli, pipeline):
    code, out, _ = cli("runs", "list")
    assert code == 0 and "explore" in out and "solve" in out


BAD_INPUTS = [
    (["explore", "--env", "NoSuchEnv-v9"], "unknown environment"),
    (["train", "--method", "ppo"], "unknown method"),
    (["explore", "--partitions", "5,x"], "malformed"),
    (["explore", "--partitions", "5,5,5"], "one count per dimension"),
    (["train", "--method", "upsa", "--explore-partitions", "4"], "one count per dimension"),
    (["explore", "--episodes", "-3"], "episodes"),
    (["train", "--episodes", "-1"], "episodes"),
    (["train", "--explore-episodes", "0"], "episodes"),
    (["train", "--seeds", "3-x"], "seeds"),
    (["train", "--jobs", "0"], "--jobs"),
    (["train", "--episodes", "abc"], "valid integer"),
    (["train", "--no-such-option"], "No such option"),
    (["build-amdp", "--explore", "deadbeef"], "does not exist"),
    (["solve", "--amdp", "deadbeef"], "does not exist"),
    (["runs", "show", "deadbeef"], "does not exist"),
    (["runs", "export", "deadbeef"], "does not exist"),
    (["plot", "--env", "MountainCar-v0", "--window", "0"], "--window"),
]


@pytest.mark.parametrize("args, message", BAD_INPUTS)
@pytest.mark.parametrize("with_store", [False, True])
def test_bad_input_is_one_line_exit_2_and_store_unchanged(cli, tmp_path, args, message, with_store):
    if with_store:
        run_json(cli, "explore", *SMALL, "--episodes", "2")
    before = store_state(tmp_path / STORE)
    code, out, err = cli(*args)
    assert code == 2, (out, err)
    no_store = not with_store and "no run store" in err  # a reading command, before any store exists
    assert err.startswith("error:") and (message in err or no_store) and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1
    assert store_state(tmp_path / STORE) == before


def test_user_errors_about_stages_leave_the_store_unchanged(cli, tmp_path, pipeline):
    explored, amdp, _ = pipeline
    cases = [
        (["build-amdp", "--explore", explored["id"], "--goal", "__import__('os').system('x')"], "not allow"),
        (["build-amdp", "--explore", explored["id"], "--goal", "height > 3"], "unknown dimension"),
        (["build-amdp", "--explore", explored["id"], "--reward", "bonus"], "amdp.reward_mode"),
        (["solve", "--amdp", explored["id"]], "not an amdp stage"),
        (["solve", "--amdp", amdp["id"], "--unseen", "optimistic"], "solve.unseen"),
        (["solve", "--amdp", amdp["id"], "--gamma", "2"], "gamma"),
    ]
    for args, message in cases:
        before = store_state(tmp_path / STORE)
        code, _, err = cli(*args)
        assert code == 2 and message in err and len(err.strip().splitlines()) == 1, (args, err)
        assert store_state(tmp_path / STORE) == before


def test_corrupted_artifact_is_a_user_error(cli, tmp_path, pipeline):
    explored, amdp, _ = pipeline
    artifact = tmp_path / STORE / "artifacts" / explored["id"] / "transitions.npz"
    artifact.write_bytes(artifact.read_bytes()[:-10])
    before = store_state(tmp_path / STORE)
    code, _, err = cli("build-amdp", "--explore", explored["id"], "--reward", "step-penalty")
    assert code == 2 and "checksum" in err and "--force" in err
    code, _, err = cli("runs", "export", explored["id"], "--out", "x")
    assert code == 2 and "checksum" in err and not (tmp_path / "x").exists()
    # training reuses the finished solve stage, so it reads the AMDP, not the exploration: corrupt that too
    amdp_file = tmp_path / STORE / "artifacts" / amdp["id"] / "amdp.npz"
    amdp_file.write_bytes(b"not an npz")
    before = store_state(tmp_path / STORE)
    code, _, err = cli("train", "--method", "upsa", "--episodes", "2", "--seeds", "1", "--explore-episodes", "3",
                       "--allow-flat-potential",
                       *SMALL)
    assert code == 2 and "checksum" in err
    assert store_state(tmp_path / STORE) == before


def test_store_option_and_environment_variable(cli, tmp_path, monkeypatch):
    run_json(cli, "explore", *SMALL, "--episodes", "2", "--store", "elsewhere")
    assert (tmp_path / "elsewhere" / "index.db").exists() and not (tmp_path / STORE).exists()
    monkeypatch.setenv("ABSHAPE_STORE", str(tmp_path / "from-env"))
    run_json(cli, "explore", *SMALL, "--episodes", "2")
    assert (tmp_path / "from-env" / "index.db").exists()


def test_an_omega_other_than_the_presets_is_a_curve_of_its_own(cli, tmp_path):
    common = ["--method", "upsa", "--env", "MountainCar-v0", "--episodes", "1", "--explore-episodes", "2", *SMALL,
              "--allow-flat-potential"]
    run_json(cli, "train", *common)
    run_json(cli, "train", *common, "--omega", "0.1")
    drawn = run_json(cli, "plot", "--out", "variants", "--window", "1")
    assert [g["label"] for g in drawn["groups"]] == ["upsa, ω = 0.1", "upsa, ω = 1"] and len(drawn["files"]) == 2


def test_plot_draws_one_row_per_environment(cli, tmp_path):
    import matplotlib.image

    for env in ("MountainCar-v0", "abshape/PuddleWorld-v0"):
        run_json(cli, "train", "--method", "dqn", "--env", env, "--episodes", "2", "--seeds", "0-1")
    one = run_json(cli, "plot", "--env", "MountainCar-v0", "--out", "one", "--window", "1")["files"]
    both = run_json(cli, "plot", "--out", "both", "--window", "1")["files"]
    height = {name: matplotlib.image.imread(tmp_path / f"{name}.png").shape[0] for name in ("one", "both")}
    assert len(one) == len(both) == 2 and height["both"] > 1.8 * height["one"]


@pytest.mark.parametrize("pinned", [None, "0.1.0+0123456789"])
def test_the_code_version_is_the_source_hash_unless_pinned(pinned):
    env = {k: v for k, v in os.environ.items() if k != "ABSHAPE_CODE_VERSION"}
    if pinned:
        env["ABSHAPE_CODE_VERSION"] = pinned
    out = subprocess.run([sys.executable, "-c", "import abshape_cli; print(abshape_cli.CODE_VERSION)"],
                         env=env, capture_output=True, text=True, check=True).stdout.strip()
    assert out == (pinned or CODE_VERSION) and (pinned or out).startswith("0.1.0+")


def test_scale_auto_is_recorded_and_makes_a_run_of_its_own(cli, tmp_path):
    common = ["--method", "upsa", "--env", "abshape/PuddleWorld-v0", "--episodes", "1", "--explore-episodes", "30",
              "--partitions", "10,10", "--explore-partitions", "2,2", "--allow-flat-potential"]
    [thesis] = run_json(cli, "train", *common)
    [auto] = run_json(cli, "train", *common, "--scale", "auto")
    assert auto["id"] != thesis["id"] and auto["parents"] == thesis["parents"]  # the same solved AMDP
    assert thesis["config"]["shaping"]["scale"] == "value" and auto["config"]["shaping"]["scale"] == "auto"
    assert thesis["summary"]["potential_scale"] == 1.0
    amdp = run_json(cli, "runs", "show", run_json(cli, "runs", "show", auto["parents"][0])["parents"][0])
    assert auto["summary"]["potential_scale"] == amdp["summary"]["reward_unit"] != 1.0
    before = store_state(tmp_path / STORE)
    code, _, err = cli("train", *common, "--scale", "huge")
    assert code == 2 and "shaping.scale" in err and len(err.strip().splitlines()) == 1
    assert store_state(tmp_path / STORE) == before


def test_the_loudness_cap_is_recorded_and_scales_the_potential_down(cli, tmp_path):
    common = ["--method", "upsa", "--env", "CartPole-v1", "--episodes", "2", "--explore-episodes", "10"]
    [default] = run_json(cli, "train", *common)  # a task without a preset: the automatic rules' cap
    [free] = run_json(cli, "train", *common, "--set", "shaping.loudness=0")
    [capped] = run_json(cli, "train", *common, "--set", "shaping.loudness=0.01")
    assert capped["id"] != free["id"] and capped["parents"] == free["parents"] == default["parents"]  # one AMDP
    assert default["config"]["shaping"]["loudness"] == 2.5
    assert capped["config"]["shaping"]["loudness"] == 0.01 and free["config"]["shaping"]["loudness"] == 0.0
    assert 0 < capped["summary"]["potential_scale"] < default["summary"]["potential_scale"] \
        <= free["summary"]["potential_scale"]
    low, high = free["summary"]["potential_bounds"]
    factor = capped["summary"]["potential_scale"] / free["summary"]["potential_scale"]
    assert capped["summary"]["potential_bounds"] == pytest.approx([low * factor, high * factor])
    before = store_state(tmp_path / STORE)
    code, _, err = cli("train", *common, "--set", "shaping.loudness=-1")
    assert code == 2 and "shaping.loudness" in err and len(err.strip().splitlines()) == 1
    assert store_state(tmp_path / STORE) == before


def test_coverage_aware_exploration_reports_coverage_and_records_its_goal(cli):
    common = ["explore", "--env", "abshape/PuddleWorld-v0", "--partitions", "10,10", "--explore-partitions", "2,2",
              "--episodes", "1000"]
    fixed = run_json(cli, *common)
    covered = run_json(cli, *common, "--set", "explore.stop=coverage", "--set", "explore.patience=5")
    assert fixed["summary"]["episodes"] == 1000 and "goal_entries" not in fixed["summary"]
    assert covered["summary"]["episodes"] < 1000 and covered["summary"]["goal_entries"] >= 20
    assert covered["config"]["goal"] == "x > 0.9 and y > 0.9" and "goal" not in fixed["config"]
    assert 0 < covered["summary"]["abstract_states_seen"] <= 100 and covered["summary"]["seconds"] > 0


def test_unseen_nearest_needs_a_grid(cli):
    code, _, err = cli("train", "--method", "qlambda", "--env", "abshape/FlagCollection-Standard-v0", "--tiling", "7",
                       "--episodes", "1", "--set", "solve.unseen=nearest")
    assert code == 2 and "uniform partition" in err and len(err.strip().splitlines()) == 1
