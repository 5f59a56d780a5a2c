"""`abshape sweep`: methods × environments × --grid values × seeds in one session, stages
already in the store reused, --dry-run writing nothing; grid values parsed as --set takes them."""

from __future__ import annotations

import pytest

from cli_helpers import STORE, assert_user_error, run_json, store_state

TINY = ["--episodes", "2", "--set", "explore.episodes=3", "--set", "explore.partitions=10,10",
        "--set", "explore.explore_partitions=3,3", "--allow-flat-potential"]
GRID = ["sweep", "--method", "dqn,upsa", "--grid", "shaping.omega=0.1,1", "--seeds", "0-1", *TINY]


def test_a_sweep_lists_runs_and_then_reuses_its_stages(cli, tmp_path):
    """A grid of 2 ω × 2 seeds on MountainCar; ω means nothing to plain DQN (one point, 2 seeds),
    UPSA gets 4 trainings on 2 explorations (each computed once, shared by both ω)."""
    answer = run_json(cli, *GRID, "--dry-run")
    planned = answer["points"]
    assert not (tmp_path / STORE).exists() and answer["statistics"] is None  # a dry run creates no store
    upsa = [r for r in planned if r["method"] == "upsa"]
    dqn = [r for r in planned if r["method"] == "dqn"]
    assert [(r["grid"], r["seed"]) for r in upsa] == [({"shaping.omega": w}, s) for w in ("0.1", "1") for s in (0, 1)]
    assert [(r["grid"], r["seed"]) for r in dqn] == [({}, 0), ({}, 1)]
    assert all(r["action"] == "run" for r in planned)
    assert [s["action"] for s in upsa[0]["stages"]] == ["run"] * 4
    assert [s["action"] for s in upsa[2]["stages"]] == ["shared"] * 3 + ["run"]  # ω = 1 reads ω = 0.1's chain
    assert upsa[0]["stages"][:3] == [{**s, "action": "run"} for s in upsa[2]["stages"][:3]]

    answer = run_json(cli, *GRID)
    ran = answer["points"]
    assert [r["id"] for r in ran] == [r["id"] for r in planned]
    rows = {row["label"]: row for row in answer["statistics"]}  # the table the sweep prints without --json
    assert set(rows) == {"dqn", "upsa, ω = 0.1", "upsa, ω = 1"} and {r["baseline"] for r in rows.values()} == {"dqn"}
    assert rows["dqn"]["seeds"] == [0, 1] and rows["upsa, ω = 1"]["scores"]["mean_return"]["difference"] is not None
    stages = {s["id"]: s for r in ran for s in r["stages"]}
    assert len(stages) == 2 + 4 + 2 * 3 and all(s["status"] == "done" and not s["reused"] for s in stages.values())

    before = store_state(tmp_path / STORE)
    again = run_json(cli, *GRID)["points"]
    assert [r["id"] for r in again] == [r["id"] for r in ran] and all(r["reused"] for r in again)
    assert all(s["reused"] for r in again for s in r["stages"])
    assert store_state(tmp_path / STORE) == before
    assert all(r["action"] == "reuse" for r in run_json(cli, *GRID, "--dry-run")["points"])

    code, out, err = cli(*GRID)  # the table and the count
    assert code == 0 and "0 stages computed, 12 reused" in out, (out, err)


def test_an_interrupted_sweep_continues_from_the_stages_in_the_store(cli):
    """A point's seed trained before (by train, or a sweep stopped half way) is reused, with its chain."""
    [done] = run_json(cli, "train", "--method", "upsa", "--seed", "1", "--set", "shaping.omega=0.1", *TINY)
    planned = run_json(cli, "sweep", "--grid", "shaping.omega=0.1,1", "--seeds", "0-1", *TINY, "--dry-run")["points"]
    by_point = {(r["grid"]["shaping.omega"], r["seed"]): r for r in planned}
    assert by_point["0.1", 1]["id"] == done["id"]
    assert [s["action"] for s in by_point["0.1", 1]["stages"]] == ["reuse"] * 4
    assert [s["action"] for s in by_point["1", 1]["stages"]] == ["reuse"] * 3 + ["run"]
    assert [s["action"] for s in by_point["0.1", 0]["stages"]] == ["run"] * 4
    ran = run_json(cli, "sweep", "--grid", "shaping.omega=0.1,1", "--seeds", "0-1", *TINY)["points"]
    assert [r["reused"] for r in ran] == [False, True, False, False]


def test_tuple_values_are_separated_by_a_bar(cli):
    planned = run_json(cli, "sweep", "--grid", "explore.partitions=10,10|20,20", "--grid", "dqn.hidden=32;16,16",
                       "--seeds", "0", *TINY[:2], "--dry-run")["points"]
    assert [r["grid"] for r in planned] == [{"explore.partitions": p, "dqn.hidden": h}
                                            for p in ("10,10", "20,20") for h in ("32", "16,16")]
    assert len({r["stages"][0]["id"] for r in planned}) == 2  # the exploration depends on the partition only


@pytest.mark.parametrize("args, message", [
    (["--grid", "dqn.lr=1,2"], "valid keys"),
    (["--grid", "shaping.omega=0.1,1", "--method", "dqn"], "--grid shaping.omega changes no stage of dqn"),
    (["--grid", "shaping.omega=0.1", "--grid", "shaping.omega=1"], "given twice"),
    (["--grid", "shaping.omega=0.1,"], "empty value"),
    (["--grid", "shaping.omega"], "KEY=VALUE"),
    (["--grid", "dqn.episodes=1,many"], "expects int"),
    (["--method", "qlambda"], "does not train on MountainCar-v0"),
    (["--env", "abshape/FlagCollection-Standard-v0", "--grid", "shaping.omega=1,2", "--method", "qlambda"],
     "unknown setting 'shaping.omega'"),
    (["--jobs", "0"], "--jobs"),
])
def test_bad_sweeps_are_one_line_exit_2_and_write_nothing(cli, tmp_path, args, message):
    run_json(cli, "train", "--method", "dqn", "--episodes", "1")
    assert_user_error(cli, tmp_path / STORE, ["sweep", *args], message)
    assert_user_error(cli, tmp_path / STORE, ["sweep", *args, "--dry-run"], message)


def test_the_readings_script_runs_on_sweep(tmp_path):
    """benchmarks/results/upsa_readings.py trains its variants in one sweep: its quick mode gives every row."""
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, str(root / "benchmarks" / "results" / "upsa_readings.py"), "--quick",
                          "--variants", "preset,no-revise,repeat-quarter"], capture_output=True, text=True,
                         cwd=tmp_path, timeout=600)
    assert out.returncode == 0, out.stderr
    rows = [line for line in out.stdout.splitlines() if line.startswith("| ") and "variant" not in line]
    assert len(rows) == 3 and "no revision" in rows[1], out.stdout


def test_a_setting_some_swept_method_reads_is_theirs_and_one_none_reads_is_refused():
    from abshape_cli.errors import AbshapeError
    from abshape_cli.requests import sweep_requests

    asked = sweep_requests(["dqn", "upsa"], ["MountainCar-v0"], episodes=None, profile="small", config_file=None,
                           settings=["shaping.omega=5"])
    assert [config.shaping.omega for _, config in asked] == [5.0, 5.0]  # dqn runs as it would without it
    with pytest.raises(AbshapeError, match="read by none of the swept methods"):
        sweep_requests(["dqn", "upsa"], ["MountainCar-v0"], episodes=None, profile="small", config_file=None,
                       settings=["mrl.alpha=0.5"])
