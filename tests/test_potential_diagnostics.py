"""The potential diagnostics on a trained learner's greedy play (``--policy-store``): what the potential
says where the learner goes, measured on the play itself."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).parent.parent


@pytest.fixture
def diagnostics(monkeypatch):
    """The script as a module. Its ``import _path`` puts benchmarks/ on sys.path, which the monkeypatch's
    teardown takes off again: ``_path`` leaves the module cache too, so that a later script's import of it
    puts the folder back."""
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks" / "results"))
    import potential_diagnostics

    yield potential_diagnostics
    sys.modules.pop("_path", None)


def test_the_potential_is_measured_on_a_stored_learner_s_play(cli, tmp_path, monkeypatch, capsys, diagnostics):
    code, _, err = cli("train", "--method", "dqn", "--env", "CartPole-v1", "--episodes", "3", "--seed", "100",
                       "--store", str(tmp_path / "S"), "--json")
    assert code == 0, err
    monkeypatch.setattr(sys, "argv", ["potential_diagnostics", "--quick", "--env", "CartPole-v1", "--automatic",
                                      "--policy-store", str(tmp_path / "S"), "--policy-episodes", "2"])
    capsys.readouterr()
    diagnostics.main()
    row = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert row["seed"] == 100
    assert 0.0 <= row["learner_unseen_share"] <= 1.0
    assert row["learner_loudness"] is not None and row["learner_loudness"] >= 0.0
    assert row["learner_worst_step"] <= 0.0 or row["learner_loudness"] == 0.0
    assert np.isfinite(row["learner_return_mean"]) and row["learner_return_mean"] >= 1.0  # CartPole pays 1 a step


def test_a_seed_without_a_stored_learner_is_one_line(cli, tmp_path, monkeypatch, diagnostics):
    code, _, err = cli("train", "--method", "dqn", "--env", "CartPole-v1", "--episodes", "2", "--seed", "7",
                       "--store", str(tmp_path / "S"), "--json")
    assert code == 0, err
    monkeypatch.setattr(sys, "argv", ["potential_diagnostics", "--quick", "--env", "CartPole-v1", "--automatic",
                                      "--policy-store", str(tmp_path / "S")])
    with pytest.raises(SystemExit, match="no finished dqn training of CartPole-v1 with seed 100 there"):
        diagnostics.main()
