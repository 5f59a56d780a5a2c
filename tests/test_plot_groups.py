"""A figure never averages runs of different configurations, and says what each curve is."""

from abshape_cli.results import group_runs
from cli_helpers import run_json


def _run(config: dict, seed: int, version: str = "v1") -> dict:
    return {"id": f"{version}-{seed}-{hash(str(config)) % 1000}", "seed": seed, "code_version": version,
            "config": {**config, "seed": seed}}


UPSA = {"method": "upsa", "env": "MountainCar-v0", "dqn": {"learning_rate": 1e-3}, "shaping": {"omega": 1.0},
        "explore": {"partitions": [50, 50], "action_repeat": 64}, "amdp": {"goal": "x0 > 0.5"}}


def _with(path: str, value) -> dict:
    section, key = path.split(".")
    return {**UPSA, section: {**UPSA[section], key: value}}


def test_each_kind_of_difference_is_its_own_labelled_group():
    variants = {"explore.partitions": ([20, 20], "partitions 20×20"), "shaping.omega": (0.1, "ω = 0.1"),
                "explore.action_repeat": (16, "action_repeat 16"), "dqn.learning_rate": (3e-4, "learning_rate 0.0003"),
                "amdp.goal": ("", "goal none")}
    for path, (value, shown) in variants.items():
        runs = [_run(UPSA, s) for s in (0, 1)] + [_run(_with(path, value), s) for s in (0, 1)]
        groups = group_runs(runs)
        assert [len(g.runs) for g in groups] == [2, 2] and all(g.seeds == [0, 1] for g in groups), path
        assert f"upsa, {shown}" in [g.label for g in groups], (path, [g.label for g in groups])


def test_tilings_and_omegas_of_q_lambda_are_apart():
    def q(tile, omega):
        return {"method": "qlambda", "env": "abshape/FlagCollection-Standard-v0",
                "amdp": {"abstraction": "tiling", "tile": tile, "layout": "x" * 100}, "omega": omega}
    runs = [_run(q(5, 20.0), 100), _run(q(5, 1.0), 100), _run(q(5, 20.0), 101), _run(q(5, 1.0), 101),
            _run(q(7, 1.0), 0)]
    labels = {g.label: g.seeds for g in group_runs(runs)}
    assert labels == {"5×5 tiles, ω = 1": [100, 101], "5×5 tiles, ω = 20": [100, 101], "7×7 tiles": [0]}


def test_code_versions_are_apart_unless_merged_and_a_seed_is_never_counted_twice():
    runs = [_run(UPSA, 0, "v1"), _run(UPSA, 1, "v1"), _run(UPSA, 0, "v2")]
    apart = group_runs(runs)
    assert sorted(g.label for g in apart) == ["upsa, code v1", "upsa, code v2"]
    assert all(len(set(g.seeds)) == len(g.seeds) for g in apart)
    merged = group_runs([_run(UPSA, 0, "v1"), _run(UPSA, 1, "v2")], merge_versions=True)
    assert [(g.label, g.seeds) for g in merged] == [("upsa", [0, 1])]
    assert [g.label for g in group_runs(runs[:2], label_keys=["shaping.omega"])] == ["upsa, ω = 1"]


def test_plot_json_lists_the_groups_and_filters_pick_runs(cli):
    common = ["--method", "upsa", "--env", "MountainCar-v0", "--episodes", "1", "--explore-episodes", "2",
              "--seeds", "0-1", "--explore-partitions", "3,3", "--allow-flat-potential"]
    run_json(cli, "train", *common, "--partitions", "10,10")
    # 12 bins, not 6: 6 bins over Mountain Car's -1.2 … 0.6 have no centre above the goal's 0.5 (refused)
    run_json(cli, "train", *common, "--partitions", "12,12")
    run_json(cli, "train", "--method", "dqn", "--episodes", "1")
    drawn = run_json(cli, "plot", "--env", "MountainCar-v0", "--out", "cmp", "--window", "1")
    assert {(g["label"], tuple(g["seeds"])) for g in drawn["groups"]} == {
        ("upsa, partitions 10×10", (0, 1)), ("upsa, partitions 12×12", (0, 1)), ("dqn", (0,))}
    only = run_json(cli, "plot", "--where", "explore.partitions=12,12", "--out", "only", "--window", "1")
    assert [(g["label"], len(g["runs"])) for g in only["groups"]] == [("upsa", 2)]
    dqn_only = run_json(cli, "plot", "--method", "dqn", "--out", "d", "--window", "1")["groups"]
    assert [g["method"] for g in dqn_only] == ["dqn"]
