"""``abshape plot --stats``: one table of every group against the baseline: mean ± t, the difference of means
with its Welch interval, IQM and P(improvement), each with its interval; with ``--threshold`` the steps to it."""

import numpy as np
import pytest

from abshape_cli import CODE_VERSION
from cli_helpers import STORE, assert_user_error, run_json
from registry import RunStore

DQN = [[-12.0, -10.0, -8.0], [-11.0, -11.0, -11.0], [-30.0, -10.0, -5.0], [-9.0, -9.0, -9.0]]
MRL = [[0.0, 1.0, 2.0], [3.0, 3.0, 3.0], [-1.0, 0.0, 1.0], [5.0, 6.0, 7.0]]
"""Returns per seed: every MRL run beats every DQN run."""


def _store(root, runs: dict[str, list[list[float]]], configs: dict[str, dict] | None = None) -> None:
    """A store holding finished training runs with the given returns (no training: the numbers are known);
    ``runs`` maps a method (or a key of ``configs``, a configuration) to each seed's returns."""
    store = RunStore(root, code_version=CODE_VERSION)
    for key, seeds in runs.items():
        config = (configs or {}).get(key, {"method": key, "env": "CartPole-v1"})
        for seed, returns in enumerate(seeds):
            sid = store.start("train", {**config, "seed": seed}, seed=seed)
            store.add_metrics(sid, [{"step": i, "key": key, "value": value} for i, r in enumerate(returns)
                                    for key, value in (("return", r), ("time_s", i + 1.0), ("env_steps", 10 * i))])
            store.finish(sid, duration_s=len(returns))
    store.close()


@pytest.fixture
def two_methods(tmp_path):
    _store(tmp_path / STORE, {"dqn": DQN, "mrl": MRL})
    return tmp_path / STORE


def test_stats_give_mean_iqm_and_improvement_over_dqn(cli, two_methods):
    answer = run_json(cli, "plot", "--stats", "--out", "f", "--window", "1")
    rows = {row["label"]: row for row in answer["statistics"]}
    assert set(rows) == {"dqn", "mrl"} and all(row["baseline"] == "dqn" for row in rows.values())
    assert rows["mrl"]["seeds"] == [0, 1, 2, 3]
    mrl = rows["mrl"]["scores"]
    # a run of 3 episodes: its best 100-episode mean is its whole mean: 1, 3, 0, 6
    assert mrl["best_mean_100"]["mean"] == pytest.approx(2.5)
    sd = np.std([1.0, 3.0, 0.0, 6.0], ddof=1)
    assert mrl["best_mean_100"]["half_width"] == pytest.approx(3.182446 * sd / 2, rel=1e-5)  # t(0.975, 3)
    assert mrl["best_mean_100"]["iqm"]["value"] == pytest.approx(2.0)  # the middle two of 0, 1, 3, 6
    assert mrl["best_mean_100"]["improvement"] == {"value": 1.0, "low": 1.0, "high": 1.0}
    assert mrl["mean_return"]["improvement"]["value"] == 1.0
    assert rows["dqn"]["scores"]["mean_return"]["improvement"] is None  # the baseline itself
    low, high = (mrl["mean_return"]["iqm"][k] for k in ("low", "high"))
    assert low <= mrl["mean_return"]["iqm"]["value"] <= high
    assert run_json(cli, "plot", "--stats", "--out", "f", "--window", "1")["statistics"] == answer["statistics"]


def test_baseline_by_method_or_label_and_the_table(cli, two_methods):
    rows = run_json(cli, "plot", "--stats", "--baseline", "mrl", "--out", "f", "--window", "1")["statistics"]
    dqn = next(row for row in rows if row["label"] == "dqn")
    assert dqn["baseline"] == "mrl" and dqn["scores"]["best_mean_100"]["improvement"]["value"] == 0.0
    code, out, err = cli("plot", "--stats", "--out", "f", "--window", "1")
    assert code == 0, err
    assert "baseline dqn on CartPole-v1" in out and "IQM [bootstrap]" in out and "Δ vs baseline [Welch]" in out
    assert "1.00 [1.00, 1.00]" in out and "P(better)" in out and "dqn (baseline)" in out
    assert out.count("Δ vs baseline") == 1  # one table for every curve


def test_baseline_mistakes_are_one_line_errors(cli, two_methods, tmp_path):
    assert_user_error(cli, two_methods, ["plot", "--stats", "--baseline", "upsa", "--out", "f"],
                      "--baseline upsa names no group on CartPole-v1; give one of: dqn, mrl")
    assert not list(tmp_path.glob("f.*"))  # refused before drawing
    assert_user_error(cli, two_methods, ["plot", "--baseline", "dqn", "--out", "f"], "add --stats")
    assert_user_error(cli, two_methods, ["plot", "--figure", "maps", "--stats"], "--stats")


def test_unshaped_q_lambda_is_the_default_baseline_of_flag_collection_runs(cli, tmp_path):
    def q(amdp: dict) -> dict:
        return {"method": "qlambda", "env": "abshape/FlagCollection-Standard-v0", "amdp": amdp}
    configs = {"tiles": q({"abstraction": "tiling", "tile": 3}), "unshaped": q({"abstraction": "none", "tile": None})}
    _store(tmp_path / STORE, {"tiles": MRL, "unshaped": DQN}, configs)
    rows = run_json(cli, "plot", "--stats", "--out", "f", "--window", "1")["statistics"]
    assert [(row["label"], row["baseline"]) for row in rows] == [("3×3 tiles", "Q(λ)"), ("Q(λ)", "Q(λ)")]
    assert rows[0]["scores"]["mean_return"]["improvement"]["value"] == 1.0


def test_the_difference_from_the_baseline_is_welchs(cli, two_methods):
    from abshape_cli.report.statistics import difference

    rows = {row["label"]: row for row in run_json(cli, "plot", "--stats", "--out", "f", "--window", "1")["statistics"]}
    best = {label: [np.mean(r) for r in runs] for label, runs in (("mrl", MRL), ("dqn", DQN))}
    expected = difference(best["mrl"], best["dqn"])
    got = rows["mrl"]["scores"]["best_mean_100"]["difference"]
    assert got["value"] == pytest.approx(expected.difference)
    assert got["half_width"] == pytest.approx(expected.half_width)
    assert got["low"] == pytest.approx(expected.difference - expected.half_width) and got["verdict"] == "higher"
    assert rows["dqn"]["scores"]["best_mean_100"]["difference"] is None


FAST = [[10.0] * 150, [0.0] * 70 + [10.0] * 80, [10.0] * 150]
SLOW = [[0.0] * 150, [0.0] * 100 + [10.0] * 50, [0.0] * 150]
"""150 episodes of 10 steps each: the fast runs' trailing 100-episode mean reaches 4.45 (45 good episodes in
100) at episode 100 (seeds 0 and 2) and 115 (seed 1); of the slow runs only seed 1's does, at episode 145."""


def test_steps_to_a_threshold_count_a_run_that_never_reaches_it_at_its_total(cli, tmp_path):
    _store(tmp_path / STORE, {"dqn": SLOW, "mrl": FAST})
    rows = {row["label"]: row for row in run_json(cli, "plot", "--stats", "--threshold", "4.45", "--out", "f",
                                                  "--window", "1")["statistics"]}
    # env_steps is 10 × the episode index (0-based) in these runs
    assert rows["mrl"]["scores"]["steps_to_threshold"]["mean"] == pytest.approx(np.mean([990, 1140, 990]))
    assert rows["dqn"]["scores"]["steps_to_threshold"]["mean"] == pytest.approx(np.mean([1490, 1440, 1490]))
    assert rows["dqn"]["unreached"] == [0, 2] and rows["mrl"]["unreached"] == [] and rows["mrl"]["threshold"] == 4.45
    assert rows["mrl"]["scores"]["steps_to_threshold"]["improvement"]["value"] == 1.0  # fewer steps is better
    assert rows["mrl"]["scores"]["steps_to_threshold"]["difference"]["verdict"] == "lower"
    code, out, err = cli("plot", "--stats", "--threshold", "4.45", "--out", "f", "--window", "1")
    assert code == 0 and "never reached by seeds 0,2" in out and "threshold" in out, err
    assert_user_error(cli, tmp_path / STORE, ["plot", "--threshold", "5", "--out", "f"], "add --stats")


def test_a_sweep_prints_the_table_of_its_grid(cli):
    code, out, err = cli("sweep", "--method", "dqn,mrl", "--env", "MountainCar-v0", "--episodes", "1", "--seeds", "0-1",
                         "--set", "explore.partitions=10,10")
    assert code == 0, err
    assert "baseline dqn on MountainCar-v0" in out and "Δ vs baseline [Welch]" in out and "mrl" in out
