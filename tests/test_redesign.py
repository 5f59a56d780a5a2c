"""The method table, any Gymnasium task, typed settings, the presets pinned, and the layers' promises."""

import json
import subprocess
import sys

import pytest

from abshape_cli.config import ControlPreset, DQNConfig, apply_settings, setting_keys
from abshape_cli.envs import env_family
from abshape_cli.errors import AbshapeError
from abshape_cli.methods import METHODS, train_config
from abshape_cli.presets import PRESETS, lpsa_preset, preset
from cli_helpers import STORE, assert_user_error, run_json

ACROBOT = ["--env", "Acrobot-v1", "--partitions", "3,3,3,3,3,3", "--explore-partitions", "2,2,2,2,2,2",
           "--goal", "-x0 - (x0*x2 - x1*x3) > 1", "--episodes", "1", "--explore-episodes", "2",
           "--allow-flat-potential"]


def test_import_registers_every_abshape_environment():
    """Gymnasium's convention: `import abshape_cli` is all `gym.make("abshape/…")` needs."""
    code = ("import gymnasium as gym, abshape_cli; "
            "print(sorted(k for k in gym.registry if k.startswith('abshape/')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert "abshape/Catcher-v0" in out and "abshape/PuddleWorld-v0" in out and "abshape/CarRacingDiscrete-v0" in out
    assert "abshape/FlagCollection-Standard-v0" in out


def test_the_cli_help_loads_neither_torch_nor_matplotlib():
    code = ("import sys; from abshape_cli.cli import app; from typer.testing import CliRunner; "
            "CliRunner().invoke(app, ['train', '--help']); CliRunner().invoke(app, ['train', '--method', 'ppo']); "
            "print(sorted(m for m in ('torch', 'matplotlib', 'pandas') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_table_4_1_presets_are_pinned():
    """Thesis Table 4.1 (and §4.6): a change to these is a change to the reproduction."""
    rows = {env: (p.explore.partitions, p.explore.explore_partitions, p.explore.episodes, p.explore.action_repeat,
                  p.dqn.episodes, p.dqn.learning_rate, p.dqn.gamma, p.dqn.tau, p.dqn.epsilon_start, p.dqn.epsilon_end,
                  p.shaping.omega, p.solve.gamma, p.amdp.reward_mode, p.amdp.goal) for env, p in PRESETS.items()}
    assert rows == {
        "MountainCar-v0": ((50, 50), (5, 5), 500, 64, 500, 1e-3, 0.995, 1e-2, 0.1, 0.01, 1.0, 0.995,
                           "mean-return", "position > 0.5"),
        "abshape/PuddleWorld-v0": ((50, 50), (5, 5), 1000, 64, 1000, 5e-4, 0.99, 1e-2, 0.2, 0.05, 1.0, 0.99,
                                   "step-penalty", "x > 0.9 and y > 0.9"),
        "abshape/Catcher-v0": ((20, 10, 20, 10), (10, 5, 10, 5), 500, 16, 1000, 1e-5, 0.95, 1e-2, 0.1, 0.01, 1.0,
                               0.95, "step-penalty", "abs(paddle_x - fruit_x) < 10 and abs(paddle_velocity) < 3"),
    }
    paper = lpsa_preset("paper")  # Table 5.2
    assert (paper.ground.learning_rate, paper.ground.gamma, paper.ground.batch_size, paper.ground.episodes,
            paper.ground.learning_starts, paper.omega, paper.vae.latent, paper.vae.batches) == \
        (4e-4, 0.95, 128, 8000, 10_000, 2.5e-3, 128, 5000)


def test_every_method_declares_families_and_a_train_function():
    from abshape_cli.pipeline import STAGES, TRAIN

    for method in METHODS.values():
        assert method.recipes and set(method.recipes) <= {"control", "flag", "car"}
        for recipe in method.recipes.values():
            assert recipe.train in TRAIN
            for family_env in {"control": "MountainCar-v0", "flag": "abshape/FlagCollection-Standard-v0",
                               "car": "abshape/CarRacingDiscrete-v0"}.items():
                if family_env[0] in method.recipes:
                    assert set(method.recipes[family_env[0]].upstream(preset(family_env[1]))) <= set(STAGES)


def test_a_training_config_holds_exactly_the_sections_its_method_records():
    config = preset("MountainCar-v0")
    assert set(train_config("dqn", config, 3)) == {"method", "env", "seed", "dqn"}
    assert set(train_config("upsa", config, 3)) == {"method", "env", "seed", "dqn", "shaping"}
    mrl = train_config("mrl", config, 3)
    assert mrl["explore"] == {"partitions": (50, 50), "names": ("position", "velocity"), "low": (-1.2, -0.07),
                              "high": (0.6, 0.07)}


def test_any_gymnasium_task_gets_names_and_bounds_from_its_spaces():
    acrobot, cartpole = preset("Acrobot-v1"), preset("CartPole-v1")
    assert env_family("Acrobot-v1") == "control" and acrobot.explore.names == tuple(f"x{i}" for i in range(6))
    assert acrobot.explore.low[:4] == (-1.0,) * 4 and acrobot.explore.bounded
    assert cartpole.explore.low[1] is None and cartpole.explore.high[3] is None and not cartpole.explore.bounded
    assert preset("Acrobot-v1", names=tuple("abcdef")).explore.names == tuple("abcdef")


def test_settings_are_typed_validated_and_list_the_valid_keys():
    config = preset("MountainCar-v0")
    changed = apply_settings(config, {"dqn.learning_rate": "3e-4", "dqn.hidden": "128,128", "shaping.revise": "false",
                                      "dqn.max_grad_norm": "none", "explore.partitions": [20, 20]})
    assert (changed.dqn.learning_rate, changed.dqn.hidden, changed.shaping.revise, changed.dqn.max_grad_norm,
            changed.explore.partitions) == (3e-4, (128, 128), False, None, (20, 20))
    assert "dqn.learning_rate" in setting_keys(config) and "explore.env" not in setting_keys(config)
    with pytest.raises(AbshapeError, match="valid keys: .*dqn.learning_rate"):
        apply_settings(config, {"dqn.lr": "1"})
    with pytest.raises(AbshapeError, match="expects comma-separated ints"):
        apply_settings(config, {"dqn.hidden": "wide"})
    with pytest.raises(AbshapeError, match="gamma"):
        apply_settings(config, {"dqn.gamma": "2"})
    assert isinstance(changed, ControlPreset) and isinstance(changed.dqn, DQNConfig)


def test_upsa_and_dqn_train_on_acrobot_from_the_cli(cli, tmp_path):
    [upsa] = run_json(cli, "train", "--method", "upsa", *ACROBOT)
    [dqn] = run_json(cli, "train", "--method", "dqn", *ACROBOT[:2], "--episodes", "1")
    assert upsa["status"] == dqn["status"] == "done" and upsa["summary"]["episodes"] == 1
    solve = run_json(cli, "runs", "show", upsa["parents"][0])
    amdp = run_json(cli, "runs", "show", solve["parents"][0])
    assert amdp["config"]["goal"] == "-x0 - (x0*x2 - x1*x3) > 1" and amdp["summary"]["abstract_states"] == 3 ** 6


def test_unbounded_dimensions_take_the_explorations_observed_range(cli, tmp_path):
    explored = run_json(cli, "explore", "--env", "CartPole-v1", "--partitions", "4,4,4,4", "--explore-partitions",
                        "2,2,2,2", "--episodes", "2", "--names", "x,v,angle,spin")
    partition = json.loads((tmp_path / STORE / "artifacts" / explored["id"] / "partition.json").read_text())["abstract"]
    assert partition["names"] == ["x", "v", "angle", "spin"] and partition["low"][0] == pytest.approx(-4.8)
    assert -10 < partition["low"][1] < 0 < partition["high"][1] < 10  # observed, not ±inf
    # 4 bins over ±0.42 rad: the centres are ±0.105 and ±0.314, so "abs(angle) < 0.1" would select none
    amdp = run_json(cli, "build-amdp", "--explore", explored["id"], "--goal", "abs(angle) < 0.2")
    assert amdp["status"] == "done"


def test_set_and_config_file_reach_the_stored_configuration(cli, tmp_path):
    (tmp_path / "mine.toml").write_text("[dqn]\nhidden = [32, 32]\nlearning_rate = 3e-4\n")
    [run] = run_json(cli, "train", "--method", "dqn", "--episodes", "1", "--config", "mine.toml",
                     "--set", "dqn.learning_rate=1e-4")
    assert run["config"]["dqn"]["hidden"] == [32, 32] and run["config"]["dqn"]["learning_rate"] == 1e-4


def test_two_jobs_train_seeds_in_worker_processes(cli):
    runs = run_json(cli, "train", "--method", "upsa", "--episodes", "1", "--explore-episodes", "2", "--seeds", "0-1",
                    "--allow-flat-potential",
                    "--jobs", "2", "--partitions", "10,10", "--explore-partitions", "3,3")
    assert [r["seed"] for r in runs] == [0, 1] and all(r["status"] == "done" and not r["reused"] for r in runs)
    serial = run_json(cli, "train", "--method", "upsa", "--episodes", "1", "--explore-episodes", "2",
                      "--allow-flat-potential",
                      "--seeds", "0-1", "--partitions", "10,10", "--explore-partitions", "3,3")
    assert [r["id"] for r in serial] == [r["id"] for r in runs] and all(r["reused"] for r in serial)


def test_a_stage_records_the_machine_of_the_process_that_computed_it(cli, monkeypatch):
    """A worker process started with torch's kernels lowered (ATEN_CPU_CAPABILITY=default) records that, not
    the driver's: ``computed_on`` is made where the stage is computed (runs repeat only on one kind of CPU)."""
    import torch

    from abshape_cli.machine import this_machine

    if torch.backends.cpu.get_cpu_capability() == "DEFAULT":
        pytest.skip("this CPU has no vector instructions torch uses: the worker's and the driver's look the same")
    monkeypatch.setenv("ATEN_CPU_CAPABILITY", "default")  # read by the spawned workers' torch, not this one's
    runs = run_json(cli, "train", "--method", "dqn", "--episodes", "1", "--seeds", "0-1", "--no-batch-seeds",
                    "--jobs", "2")
    shown = [run_json(cli, "runs", "show", r["id"])["computed_on"] for r in runs]
    assert shown == [this_machine() | {"cpu_capability": "DEFAULT"}] * 2


@pytest.mark.parametrize("args, message", [
    (["train", "--method", "upsa", "--env", "CartPole-v1", "--partitions", "4,4,4,4", "--explore-partitions",
      "2,2,2,2"], "no preset goal"),
    (["train", "--method", "upsa", "--env", "CartPole-v1", "--goal", "x0 > 0"], "no preset partition"),
    (["train", "--method", "mrl", "--env", "CartPole-v1", "--partitions", "4,4,4,4"], "need bounds"),
    (["train", "--method", "dqn", "--env", "ALE/Pong-v5"], "unknown environment"),
    (["train", "--method", "dqn", "--env", "CarRacing-v3"], "Box observation and Discrete actions"),
    (["train", "--method", "dqn", "--set", "dqn.lr=1"], "valid keys"),
    (["train", "--method", "dqn", "--set", "nonsense"], "KEY=VALUE"),
    (["train", "--method", "dqn", "--config", "missing.toml"], "not a readable TOML"),
    (["train", "--method", "dqn", "--env", "Acrobot-v1", "--names", "a,b"], "6 distinct names"),
    # MRL records only the shaping wrapper's fields: UPSA's scale and revision would change its id for nothing
    (["train", "--method", "mrl", "--scale", "auto"], "--scale does not apply to --method mrl"),
])
def test_bad_task_input_is_one_line_exit_2_and_store_unchanged(cli, tmp_path, args, message):
    run_json(cli, "train", "--method", "dqn", "--episodes", "1")
    assert_user_error(cli, tmp_path / STORE, args, message)


def test_train_on_the_stages_a_user_built(cli, tmp_path):
    """Issue 17: explore → build-amdp → solve by hand, then `train --solve`; contradicting options refused."""
    explored = run_json(cli, "explore", "--partitions", "10,10", "--explore-partitions", "5,5", "--episodes", "200",
                        "--action-repeat", "16")
    amdp = run_json(cli, "build-amdp", "--explore", explored["id"], "--goal", "position > 0.4", "--reward",
                    "step-penalty")
    solved = run_json(cli, "solve", "--amdp", amdp["id"])
    assert amdp["summary"]["goal_states_reached"] > 0 and "warnings" not in solved["summary"]
    [run] = run_json(cli, "train", "--method", "upsa", "--solve", solved["id"][:8], "--episodes", "1")
    assert run["parents"] == [solved["id"]] and run["config"]["env"] == "MountainCar-v0"
    [from_amdp] = run_json(cli, "train", "--method", "upsa", "--amdp", amdp["id"], "--episodes", "1")
    assert from_amdp["id"] == run["id"] and from_amdp["reused"]  # the same solve, found again
    [other_solve] = run_json(cli, "train", "--method", "upsa", "--amdp", amdp["id"], "--episodes", "1",
                             "--set", "solve.tol=1e-3")
    assert other_solve["parents"] != [solved["id"]]
    for args, message in [
        (["--solve", solved["id"], "--partitions", "20,20"], "--partitions contradicts --solve"),
        (["--solve", solved["id"], "--goal", "position > 0"], "--goal contradicts --solve"),
        (["--amdp", amdp["id"], "--set", "amdp.goal=position>0"], "contradicts --amdp"),
        (["--solve", solved["id"], "--env", "abshape/Catcher-v0"], "contradicts --solve"),
        (["--solve", amdp["id"]], "not a solve stage"),
        (["--solve", solved["id"], "--amdp", amdp["id"]], "at most one of"),
        (["--method", "mrl", "--solve", solved["id"]], "reads no solve stage"),
    ]:
        method = [] if "--method" in args else ["--method", "upsa"]
        assert_user_error(cli, tmp_path / STORE, ["train", *method, *args], message)


def test_a_flat_potential_is_reported_and_refused(cli, tmp_path):
    explored = run_json(cli, "explore", "--partitions", "10,10", "--explore-partitions", "3,3", "--episodes", "2")
    amdp = run_json(cli, "build-amdp", "--explore", explored["id"])
    solved = run_json(cli, "solve", "--amdp", amdp["id"])
    assert "never reached a goal" in amdp["summary"]["warnings"][0]
    assert "same value" in solved["summary"]["warnings"][0]
    code, _, err = cli("solve", "--amdp", amdp["id"], "--force")
    assert code == 0 and err.count("warning:") == 1
    assert_user_error(cli, tmp_path / STORE, ["train", "--solve", solved["id"], "--episodes", "1"], "same value")
    [run] = run_json(cli, "train", "--solve", solved["id"], "--episodes", "1", "--allow-flat-potential")
    assert run["status"] == "done"


def _interrupt_during_training(tmp_path, extra: list[str]) -> tuple[int, float, str, dict]:
    """Start a UPSA run, press Ctrl-C once training is under way; (exit code, seconds to exit, stderr,
    status of every stage by kind)."""
    import os
    import signal
    import sqlite3
    import time

    store = tmp_path / "interrupt-store"
    process = subprocess.Popen([os.path.join(os.path.dirname(sys.executable), "abshape"), "train", "--method", "upsa",
                                "--store", str(store), "--episodes", "500", "--explore-episodes", "3",
                                "--partitions", "10,10", "--explore-partitions", "3,3", "--allow-flat-potential",
                                "--json", *extra], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                               # a Ctrl-C at a terminal reaches a foreground process; a test suite started in
                               # the background of a script (as CI may be) runs with SIGINT ignored, and every
                               # child inherits that: give the child the default disposition a terminal's has
                               preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.time() + 120
    while time.time() < deadline:
        time.sleep(0.5)
        try:
            with sqlite3.connect(store / "index.db") as conn:
                rows = conn.execute("SELECT kind, status FROM stages").fetchall()
        except sqlite3.OperationalError:  # the store is not made yet
            continue
        if {kind for kind, status in rows if status == "done"} == {"explore", "amdp", "solve"} and all(
                status == "running" for kind, status in rows if kind == "train"):
            break
    time.sleep(1.5)  # well inside training's first episodes
    process.send_signal(signal.SIGINT)
    t0 = time.time()
    _, err = process.communicate(timeout=60)
    seconds = time.time() - t0
    with sqlite3.connect(store / "index.db") as conn:
        statuses = {}
        for kind, status in conn.execute("SELECT kind, status FROM stages"):
            statuses.setdefault(kind, set()).add(status)
    return process.returncode, seconds, err, statuses


@pytest.mark.parametrize("extra", [["--seed", "0"], ["--seeds", "0-1", "--jobs", "2"]], ids=["serial", "two-jobs"])
def test_ctrl_c_keeps_finished_stages_and_marks_the_running_ones_interrupted(tmp_path, extra):
    """Issue 18: exit 130 within 2 s; exploration, AMDP and solve stay done; training is `interrupted`."""
    code, seconds, err, statuses = _interrupt_during_training(tmp_path, extra)
    assert code == 130 and seconds < 2.0, (code, seconds, err)
    assert "run the same command again" in err and "Traceback" not in err, err
    assert statuses == {"explore": {"done"}, "amdp": {"done"}, "solve": {"done"}, "train": {"interrupted"}}, statuses
