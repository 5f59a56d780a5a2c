"""``train --tensorboard DIR`` and ``sweep --tensorboard DIR``: SB3's and CleanRL's scalars, one TensorBoard run
per training stage, against environment steps, read back by TensorBoard's own reader."""

import importlib.util

import numpy as np
import pytest

from abshape_cli.pipeline.tensorboard import columns, run_folder, scalars
from cli_helpers import STORE, assert_user_error, run_json

pytest.importorskip("tensorboard")


def _read(folder):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    accumulator = EventAccumulator(str(folder))
    accumulator.Reload()
    return {tag: [(e.step, e.value) for e in accumulator.Scalars(tag)] for tag in accumulator.Tags()["scalars"]}


def test_train_writes_the_scalars_against_environment_steps(cli, tmp_path):
    [run] = run_json(cli, "train", "--method", "dqn", "--env", "CartPole-v1", "--episodes", "10",
                     "--tensorboard", "tb")
    folder = tmp_path / "tb" / run_folder(run["id"], run["config"])
    assert folder.name == f"dqn-CartPole-seed0-{run['id'][:8]}"
    logged = _read(folder)
    assert {"charts/episodic_return", "charts/episodic_length", "charts/SPS", "charts/epsilon",
            "charts/eval_return"} <= set(logged)
    assert "charts/shaped_return" not in logged  # unshaped: the learner's return is the task's
    returns = logged["charts/episodic_return"]
    assert len(returns) == 10 and returns[-1][0] == run["summary"]["env_steps"]
    steps = [s for s, _ in returns]
    assert steps == sorted(steps) and all(v == float(n) for (s, v), n in zip(returns, np.diff([0, *steps])))
    assert len(logged["charts/eval_return"]) == 1 and logged["charts/eval_return"][0][0] == steps[-1]
    assert logged["charts/eval_return"][0][1] == pytest.approx(run["summary"]["final_eval_return"])
    # a reused stage is logged from the store, its event file replaced
    run_json(cli, "train", "--method", "dqn", "--env", "CartPole-v1", "--episodes", "10", "--tensorboard", "tb")
    assert len(list(folder.glob("events.out.tfevents.*"))) == 1 and _read(folder) == logged


def test_a_shaped_run_logs_its_shaped_return_and_td_loss(cli, tmp_path):
    [run] = run_json(cli, "train", "--method", "mrl", "--env", "MountainCar-v0", "--episodes", "2",
                     "--partitions", "10,10", "--set", "dqn.learning_starts=50", "--tensorboard", "tb")
    logged = _read(tmp_path / "tb" / run_folder(run["id"], run["config"]))
    assert len(logged["charts/shaped_return"]) == 2 and len(logged["losses/td_loss"]) == 2
    assert [s for s, _ in logged["charts/shaped_return"]] == [200, 400]
    assert logged["charts/shaped_return"] != logged["charts/episodic_return"]


def test_sweep_logs_every_point(cli, tmp_path):
    records = run_json(cli, "sweep", "--method", "dqn", "--env", "CartPole-v1", "--episodes", "2", "--seeds", "0-1",
                       "--grid", "dqn.learning_rate=1e-3,3e-4", "--tensorboard", "tb")["points"]
    runs = sorted(p.name for p in (tmp_path / "tb").iterdir())
    assert len(runs) == len(records) == 4 and all(r.startswith("dqn-CartPole-seed") for r in runs)


def test_scalars_of_world_models_and_missing_values():
    rows = [{"step": g, "key": k, "value": v} for g, (best, steps) in enumerate([(1.0, 30), (None, 70)])
            for k, v in (("generation_best", best), ("generation_env_steps", steps), ("return", 0.5))]
    assert scalars(columns(rows)) == [("charts/generation_best", 1.0, 30)]
    assert scalars({}) == []


def test_tensorboard_mistakes_are_one_line_errors(cli, tmp_path, monkeypatch):
    (tmp_path / "file").write_text("")
    args = ["train", "--method", "dqn", "--env", "CartPole-v1", "--episodes", "1"]
    assert_user_error(cli, tmp_path / STORE, [*args, "--tensorboard", "file"], "--tensorboard file is a file")
    assert_user_error(cli, tmp_path / STORE, ["sweep", "--method", "dqn", "--env", "CartPole-v1", "--dry-run",
                                              "--tensorboard", "tb"], "--dry-run")
    find = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "tensorboard" else find(name, *a))
    assert_user_error(cli, tmp_path / STORE, [*args, "--tensorboard", "tb"], "pip install 'abshape[tensorboard]'")
