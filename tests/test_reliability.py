"""Issue 15: every bad input is refused up front (one line, exit 2, the store unchanged), nothing hangs,
and reading works on a store that cannot be written. One test (or case) per finding of the issue, most
severe first."""

import gc
import hashlib
import os
import sqlite3
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from abshape_cli.config import ShapingConfig
from abshape_cli.envs.flag_collection import (
    MAPS,
    MAX_EPISODE_STEPS,
    MAX_GROUND_STATES,
    MAX_SIDE,
    env_id,
    load_layout,
    parse_layout,
)
from abshape_cli.errors import AbshapeError
from cli_helpers import SMALL, STORE, assert_user_error, run_json, store_state
from registry import CorruptArtifact, RunStore, UnknownStage


def grid_map(layout: list[str]) -> str:
    """A map's text from its layout rows; every open cell in one room."""
    rooms = ["".join("#" if ch == "#" else "a" for ch in row) for row in layout]
    return "\n".join(layout) + "\n\n" + "\n".join(rooms) + "\n"


def files_state(root: Path) -> dict[str, str]:
    """Every file under ``root`` by sha256, the index included (for stores whose index SQLite cannot read);
    SQLite's own -wal and -shm files aside."""
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and not p.name.endswith(("-wal", "-shm"))}


def settle(root: Path) -> Path:
    """Close the earlier commands' connections (in this process) and checkpoint the WAL, so that everything
    is in the index file itself and nothing writes it later; returns its path."""
    index = root / "index.db"
    gc.collect()
    conn = sqlite3.connect(index)
    conn.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    conn.close()
    for side in ("-wal", "-shm"):
        Path(f"{index}{side}").unlink(missing_ok=True)
    return index


def one_line_error(cli, args, message: str) -> str:
    code, out, err = cli(*args)
    assert code == 2, (out, err)
    assert err.startswith("error:") and message in err and "Traceback" not in err, err
    assert len(err.strip().splitlines()) == 1, err
    return err


@pytest.fixture
def explored(cli):
    """A store with one tiny exploration in the temporary folder."""
    return run_json(cli, "explore", *SMALL, "--episodes", "2", "--seed", "1")


# -- 1. Flag Collection: unreachable goals, huge maps, no step limit ----------------------------------

UNREACHABLE = "#####\n#S#G#\n#####\n\n#####\n#A#B#\n#####\n"


def test_a_map_whose_goal_cannot_be_reached_is_refused_not_trained_forever(cli, tmp_path):
    (tmp_path / "m.txt").write_text(UNREACHABLE)  # the reproduction: it used to hang
    assert_user_error(cli, tmp_path / STORE, ["train", "--method", "qlambda", "--env", "abshape/FlagCollection-v0",
                                              "--map", "m.txt", "--episodes", "2"],
                      "the goal G at column 3, row 1 cannot be reached")
    assert not (tmp_path / STORE).exists()


def test_an_unreachable_flag_is_refused():
    with pytest.raises(AbshapeError, match=r"flag 2 \(F\) at column 4, row 1 cannot be reached"):
        parse_layout(grid_map(["#######", "#SF#F.#", "#..#..#", "#G.####", "#######"]))
    reachable = parse_layout(grid_map(["#######", "#SF.F.#", "#..#..#", "#G.####", "#######"]))
    assert len(reachable.flags) == 2


def test_maps_larger_than_the_cap_are_refused_at_once(cli, tmp_path):
    side = MAX_SIDE + 1
    rows = ["#" * side] + ["#S" + "." * (side - 4) + "G#"] + ["#" * side]
    (tmp_path / "wide.txt").write_text(grid_map(rows))
    assert_user_error(cli, tmp_path / STORE, ["train", "--method", "qlambda", "--env", "abshape/FlagCollection-v0",
                                              "--map", "wide.txt"], f"at most {MAX_SIDE}×{MAX_SIDE}")
    tall = ["###"] + ["#S#"] + ["#.#"] * (side - 4) + ["#G#", "###"]
    with pytest.raises(AbshapeError, match=f"the map is 3×{side} cells"):
        parse_layout(grid_map(tall))
    fits = ["#" * MAX_SIDE] + ["#S" + "." * (MAX_SIDE - 4) + "G#"] + ["#" * MAX_SIDE]
    assert parse_layout(grid_map(fits)).width == MAX_SIDE


def test_the_shipped_maps_fit_every_cap_and_keep_their_shape():
    for name in MAPS:
        layout = load_layout(name)
        assert layout.walls.size * 2 ** len(layout.flags) <= MAX_GROUND_STATES
        assert max(layout.walls.shape) <= MAX_SIDE


def test_flag_collection_has_a_step_limit_that_can_be_changed():
    env = gym.make(env_id("Standard"))
    assert env.spec.max_episode_steps == MAX_EPISODE_STEPS
    assert gym.make("abshape/FlagCollection-v0", layout="Standard").spec.max_episode_steps == MAX_EPISODE_STEPS
    short = gym.make(env_id("Standard"), max_episode_steps=5)
    short.reset(seed=0)
    ends = [short.step(0)[2:4] for _ in range(5)]  # up, into the wall: never the goal
    assert ends == [(False, False)] * 4 + [(False, True)]


def test_qlambda_ends_episodes_at_the_step_limit():
    from abshape_cli.agents.qlambda import QLambdaConfig, train_qlambda
    from abshape_cli.envs import make_env

    env = make_env(env_id("Big"), max_episode_steps=50)  # Big's first episodes take thousands of steps
    result = train_qlambda(env, QLambdaConfig(episodes=3), seed=0)
    assert result.length.tolist() == [50, 50, 50]


def test_too_many_flags_are_refused_with_the_state_count():
    row = "#S" + "F" * 38 + "G#"
    with pytest.raises(AbshapeError, match=r"38 flags on 42×3 cells make .*the state space doubles with each flag"):
        parse_layout(grid_map(["#" * len(row), row, "#" * len(row)]))


# -- 2. store and output paths ----------------------------------------------------------------------

def test_a_store_that_is_a_file_or_cannot_be_made_is_one_line(cli, tmp_path, monkeypatch):
    (tmp_path / "plain").write_text("not a folder")
    for args in (["explore", *SMALL, "--episodes", "2"], ["runs", "list"],
                 ["train", "--method", "dqn", "--episodes", "1"]):
        one_line_error(cli, [*args, "--store", "plain"], "plain")
    assert (tmp_path / "plain").read_text() == "not a folder"
    monkeypatch.setenv("ABSHAPE_STORE", "/proc/x")
    one_line_error(cli, ["explore", *SMALL, "--episodes", "2"], "cannot use /proc/x as a run store")
    one_line_error(cli, ["runs", "list"], "no run store at /proc/x")


@pytest.mark.parametrize("damage", ["random", "first half", "second half"])
def test_a_damaged_index_is_one_line(cli, tmp_path, explored, damage):
    run_json(cli, "train", "--method", "dqn", "--episodes", "2")  # some metrics: more pages to damage
    index = settle(tmp_path / STORE)
    data = index.read_bytes()
    rng = np.random.default_rng(0)
    noise = rng.integers(0, 256, len(data), dtype=np.uint8).tobytes()
    half = len(data) // 2
    index.write_bytes({"random": noise, "first half": noise[:half] + data[half:],
                       "second half": data[:half] + noise[half:]}[damage])
    before = files_state(tmp_path / STORE)
    for args in (["runs", "list"], ["runs", "show", explored["id"]], ["plot", "--out", "fig"],
                 ["runs", "export", explored["id"], "--out", "exp"]):
        code, _, err = cli(*args)
        if damage == "second half" and code == 0:
            continue  # the pages this command reads survived
        assert code == 2 and err.startswith("error:") and len(err.strip().splitlines()) == 1, (args, err)
        assert "unreadable" in err or "damaged" in err or "does not exist" in err, err
    assert files_state(tmp_path / STORE) == before


def test_an_out_path_that_cannot_be_written_is_one_line(cli, tmp_path, explored):
    run_json(cli, "train", "--method", "dqn", "--episodes", "2")
    (tmp_path / "afile").write_text("x")
    before = store_state(tmp_path / STORE)
    one_line_error(cli, ["plot", "--out", "afile/fig", "--window", "1"], "cannot write")
    one_line_error(cli, ["plot", "--figure", "maps", "--out", "afile/maps"], "cannot write")
    one_line_error(cli, ["runs", "export", explored["id"], "--out", "afile"], "is a file")
    one_line_error(cli, ["runs", "export", explored["id"], "--out", "afile/sub"], "cannot write")
    assert store_state(tmp_path / STORE) == before and (tmp_path / "afile").read_text() == "x"


def test_reading_commands_open_the_store_read_only(cli, tmp_path, explored):
    from abshape_cli.store import existing_store

    run_json(cli, "train", "--method", "dqn", "--episodes", "2")
    root = tmp_path / STORE
    settle(root)
    before = files_state(root)
    for args in (["runs", "list"], ["runs", "show", explored["id"]], ["runs", "export", explored["id"], "--out", "e"],
                 ["plot", "--out", "f", "--window", "1"]):
        run_json(cli, *args)
    assert files_state(root) == before
    with existing_store(root, read_only=True) as store:
        assert store.get(explored["id"][:6])["status"] == "done"
        with pytest.raises(sqlite3.OperationalError, match="readonly"):
            store.db.execute("DELETE FROM stages")


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes to read-only folders anyway")
def test_reading_commands_work_on_a_store_nobody_may_write(cli, tmp_path, explored):
    root = tmp_path / STORE
    paths = [root, *root.rglob("*")]
    for path in paths:
        path.chmod(0o555 if path.is_dir() else 0o444)
    try:
        assert [r["id"] for r in run_json(cli, "runs", "list")] == [explored["id"]]
        assert run_json(cli, "runs", "show", explored["id"])["status"] == "done"
    finally:
        for path in paths:
            path.chmod(0o755 if path.is_dir() else 0o644)


# -- 3. values that passed the checks and then crashed inside a stage ----------------------------------

@pytest.mark.parametrize("args, message", [
    (["train", "--method", "dqn", "--seed", "-1"], "--seed must be between 0 and"),
    (["explore", *SMALL, "--seed", "-1"], "--seed must be between 0 and"),
    (["train", "--method", "dqn", "--seed", "18446744073709551616"], "--seed must be between 0 and"),
    (["train", "--method", "dqn", "--episodes", "100000000000000000000"], "episodes must be between 1 and"),
    (["explore", *SMALL, "--episodes", "100000000000000000000"], "exploration episodes must be between"),
    (["train", "--method", "dqn", "--seeds", "0-1000000000000"], "between 0 and 4,294,967,295"),
    (["train", "--method", "dqn", "--seeds", "0-1000000"], "are 1,000,001 seeds; one command trains at most 1,000"),
    (["train", "--method", "dqn", "--seeds", "4294967295-4294967296"], "between 0 and 4,294,967,295"),
    (["train", "--method", "upsa", "--partitions", "1000000,1000000"], "1,000,000,000,000 abstract states"),
    (["explore", "--partitions", "1000000,1000000"], "TiB"),
    (["train", "--method", "upsa", "--explore-partitions", "100000,100000"], "at most 4,194,304 states"),
    (["train", "--method", "dqn", "--set", "dqn.learning_rate=inf"], "finite"),
])
def test_values_that_cannot_run_are_refused_before_anything_is_written(cli, tmp_path, args, message):
    assert_user_error(cli, tmp_path / STORE, args, message)
    assert not (tmp_path / STORE).exists()


def test_a_map_with_38_flags_is_refused(cli, tmp_path):
    row = "#S" + "F" * 38 + "G#"
    (tmp_path / "flags.txt").write_text(grid_map(["#" * len(row), row, "#" * len(row)]))
    assert_user_error(cli, tmp_path / STORE, ["train", "--method", "qlambda", "--env", "abshape/FlagCollection-v0",
                                              "--map", "flags.txt", "--tiling", "3"], "doubles with each flag")


# -- 4. ω ---------------------------------------------------------------------------------------------

FLAG = ["--env", "abshape/FlagCollection-Standard-v0"]


@pytest.mark.parametrize("omega", ["nan", "inf", "1e400", "-inf"])
@pytest.mark.parametrize("where", [["--method", "upsa", *SMALL], ["--method", "qlambda", *FLAG, "--tiling", "5"],
                                   ["--method", "lpsa", "--env", "abshape/CarRacingDiscrete-v0", "--vae", "x"]])
def test_omega_must_be_finite(cli, tmp_path, omega, where):
    assert_user_error(cli, tmp_path / STORE, ["train", *where, "--omega", omega], "finite")


def test_a_negative_omega_is_refused_everywhere(cli, tmp_path):
    assert_user_error(cli, tmp_path / STORE, ["train", "--method", "upsa", *SMALL, "--omega", "-1"],
                      "ω (--omega) must be at least 0")
    assert_user_error(cli, tmp_path / STORE, ["train", "--method", "upsa", *SMALL, "--set", "shaping.omega=-0.5"],
                      "must be at least 0")
    with pytest.raises(AbshapeError, match="finite"):
        ShapingConfig(omega=float("nan"))
    assert ShapingConfig(omega=0.0).omega == 0.0  # ω = 0: the unshaped learner


# -- 5. goal expressions ------------------------------------------------------------------------------

@pytest.mark.parametrize("goal, message", [
    ("0/0 > 1", "divides by zero"),
    ("position / 0 > 1", "divides by zero"),
    ("not " * 3000 + "position > 0", "characters long"),
    ("not " * 400 + "position > 0", "nested too deeply"),
    ("position * 1e308 * 1e308 > 0", "not a finite number"),
    ("position > 1e400", "numbers must be finite"),
    ("-(position > 0) > 1", "needs a number"),
    ("position > 100", "selects no abstract state; the dimensions range position -1.2 … 0.6"),
    ("position > 0.59", "selects no abstract state"),  # above every centre of 10 bins (the last is 0.51)
])
def test_bad_goals_are_one_line_errors(cli, tmp_path, explored, goal, message):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # and no numpy warning leaks
        assert_user_error(cli, tmp_path / STORE, ["build-amdp", "--explore", explored["id"], "--goal", goal], message)


def test_a_goal_that_selects_nothing_is_refused_before_a_store_is_made(cli, tmp_path):
    assert_user_error(cli, tmp_path / STORE, ["train", "--method", "upsa", *SMALL, "--goal", "velocity > 1"],
                      "selects no abstract state")
    assert not (tmp_path / STORE).exists()


def test_the_goal_is_judged_on_every_centre_not_on_the_visited_ones(cli, tmp_path, explored):
    # 2 exploration episodes never reach position 0.5; the goal still selects states, so the AMDP is built
    amdp = run_json(cli, "build-amdp", "--explore", explored["id"], "--goal", "position > 0.5")
    assert amdp["status"] == "done" and amdp["summary"]["goal_states_reached"] == 0


# -- 6. options that do not apply to the method ---------------------------------------------------------

@pytest.mark.parametrize("args, message", [
    (["train", "--method", "dqn", "--partitions", "5,5"], "--partitions does not apply to --method dqn"),
    (["train", "--method", "dqn", "--goal", "position > 0", "--omega", "2"], "--goal, --omega do not apply"),
    (["train", "--method", "mrl", "--explore-episodes", "3"], "--explore-episodes does not apply to --method mrl"),
    (["train", "--method", "dqn", "--names", "a,b"], "--names does not apply"),
    (["train", "--method", "qlambda", "--env", "abshape/FlagCollection-Standard-v0", "--omega", "3"], "not shaped"),
    (["train", "--method", "qlambda", "--env", "abshape/FlagCollection-Standard-v0", "--partitions", "3,3"],
     "--partitions does not apply to abshape/FlagCollection-Standard-v0"),
    (["train", "--method", "abstract", "--env", "abshape/CarRacingDiscrete-v0", "--device", "cpu"],
     "--device does not apply to --method abstract"),
    (["train", "--method", "dqn", "--env", "abshape/CarRacingDiscrete-v0", "--vae", "abc"], "--vae does not apply"),
    (["train", "--method", "dqn", "--env", "MountainCar-v0", "--profile", "huge"], "--profile does not apply"),
    (["plot", "--figure", "maps", "--map", "bad.txt"], "--map does not apply"),
    (["plot", "--figure", "curves", "--tiling", "5"], "--tiling does not apply"),
    (["runs", "list", "--kind", "bogus"], "unknown kind 'bogus'"),
    (["runs", "list", "--status", "bogus"], "unknown status 'bogus'"),
])
def test_an_option_that_does_not_apply_is_refused(cli, tmp_path, explored, args, message):
    assert_user_error(cli, tmp_path / STORE, args, message)


def test_the_methods_option_check_reads_the_stage_table():
    from abshape_cli.methods import STAGE_SECTIONS
    from abshape_cli.pipeline import STAGES

    assert STAGE_SECTIONS == {name: stage.section for name, stage in STAGES.items()}


def test_options_that_apply_still_work(cli):
    [run] = run_json(cli, "train", "--method", "mrl", "--episodes", "1", "--partitions", "5,5", "--omega", "0.5")
    assert run["config"]["shaping"]["omega"] == 0.5 and run["config"]["explore"]["partitions"] == [5, 5]


# -- 7. id prefixes are literal -----------------------------------------------------------------------

def test_id_prefixes_are_not_sql_patterns(cli, tmp_path, explored):
    for prefix in ("%", "_", explored["id"][:2] + "%", "_" * 4, explored["id"][:3] + "_"):
        assert_user_error(cli, tmp_path / STORE, ["runs", "show", prefix], "does not exist")
    assert run_json(cli, "runs", "show", explored["id"][:5].upper())["id"] == explored["id"]


def test_the_store_compares_prefixes_literally(fresh_store):
    sid = fresh_store.start("k", {"a": 1})
    assert fresh_store.get(sid[:4])["id"] == sid
    for pattern in ("%", sid[:2] + "_" + sid[3:6], "_"):
        with pytest.raises(UnknownStage):
            fresh_store.get(pattern)


# -- 8. a refused command creates no store ------------------------------------------------------------

@pytest.mark.parametrize("args, message", [
    (["train", "--env", "abshape/CarRacingDiscrete-v0", "--method", "dqn", "--device", "tpu"], "device"),
    (["train", "--env", "abshape/CarRacingDiscrete-v0", "--method", "lpsa"], "needs --vae"),
    (["explore", "--env", "Acrobot-v1"], "no preset partition"),
    (["build-amdp", "--env", "abshape/FlagCollection-Standard-v0"], "needs an abstraction"),
    (["train", "--method", "mrl", "--env", "CartPole-v1", "--partitions", "2,2,2,2"], "bounds on every dimension"),
])
def test_a_refused_command_creates_no_store(cli, tmp_path, args, message):
    (tmp_path / "emptydir").mkdir()
    assert_user_error(cli, tmp_path / "emptydir", [*args, "--store", "emptydir"], message)
    assert list((tmp_path / "emptydir").iterdir()) == []


# -- 9. a damaged artifact of a reused stage -----------------------------------------------------------

def test_a_truncated_artifact_of_a_reused_stage_is_found(cli, tmp_path):
    args = ["train", "--method", "dqn", "--episodes", "2"]
    [run] = run_json(cli, *args)
    weights = tmp_path / STORE / "artifacts" / run["id"] / "q_network.pt"
    whole = weights.read_bytes()
    weights.write_bytes(whole[: len(whole) // 2])
    assert_user_error(cli, tmp_path / STORE, args, "--force")
    weights.write_bytes(bytes(len(whole)))  # the right size, the wrong bytes: the checksum finds it
    assert_user_error(cli, tmp_path / STORE, args, "fails its checksum")
    [again] = run_json(cli, *args, "--force")
    assert again["id"] == run["id"] and weights.read_bytes() == whole  # the same seed gives the same weights
    [reused] = run_json(cli, *args)
    assert reused["reused"]


def test_a_missing_artifact_of_a_reused_exploration_is_found(cli, tmp_path, explored):
    (tmp_path / STORE / "artifacts" / explored["id"] / "transitions.npz").unlink()
    assert_user_error(cli, tmp_path / STORE, ["explore", *SMALL, "--episodes", "2", "--seed", "1"], "is missing")


def test_verify_checks_sizes_and_small_checksums(fresh_store):
    sid = fresh_store.start("k", {})
    record = fresh_store.put_artifact(sid, "a.bin", b"12345678")
    fresh_store.finish(sid)
    fresh_store.verify(sid)
    path = fresh_store.root / record["path"]
    path.write_bytes(b"87654321")
    with pytest.raises(CorruptArtifact, match="checksum"):
        fresh_store.verify(sid)
    fresh_store.verify(sid, hash_limit=4)  # a large artifact: its size only
    path.write_bytes(b"1234")
    with pytest.raises(CorruptArtifact, match="is 4 bytes, its record says 8"):
        fresh_store.verify(sid, hash_limit=4)


# -- 10. cosmetics --------------------------------------------------------------------------------------

def test_an_unknown_map_character_is_shown_plainly():
    with pytest.raises(AbshapeError) as error:
        parse_layout("#S.X#\n\n#aaa#\n")
    assert "'X'" in str(error.value) and "np.str_" not in str(error.value)


def test_snapshots_have_their_own_message(cli, tmp_path, explored):
    err = one_line_error(cli, ["train-vae", "--explore", explored["id"], "--snapshots", "5,x"], "--snapshots '5,x'")
    assert "batch counts" in err and "partition" not in err
    one_line_error(cli, ["train-vae", "--explore", explored["id"], "--snapshots", "0"], "below 1")


def test_the_unknown_environment_message_names_car_racing(cli, tmp_path):
    assert_user_error(cli, tmp_path / STORE, ["explore", "--env", "NoSuchEnv-v9"], "abshape/CarRacingDiscrete-v0")


def test_export_refuses_a_folder_with_files_unless_forced(cli, tmp_path, explored):
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "stage.json").write_text("mine")
    assert_user_error(cli, tmp_path / STORE, ["runs", "export", explored["id"], "--out", "out"], "--force")
    assert (tmp_path / "out" / "stage.json").read_text() == "mine"
    run_json(cli, "runs", "export", explored["id"], "--out", "out", "--force")
    assert (tmp_path / "out" / "stage.json").read_text() != "mine"
    run_json(cli, "runs", "export", explored["id"], "--out", "new")  # a new folder, or an empty one
    (tmp_path / "empty").mkdir()
    run_json(cli, "runs", "export", explored["id"], "--out", "empty")


def test_a_truncated_run_store_memory_case_is_untouched():
    """The in-memory store (tests, dry runs) still opens and migrates."""
    with RunStore(memory=True, code_version="t") as store:
        assert store.stages() == []


# -- property: random options and goals never give a traceback, and a refusal never changes the store ----

from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

NUMBERS = st.sampled_from(["0", "-1", "1", "0.5", "1e400", "-1e400", "nan", "inf", "-0", "1e-320", "3", "2.5",
                           "18446744073709551616", "100000000000000000000", "-9223372036854775809", "0x10", "1_0",
                           "", " ", "abc", "1,2", "%", "\x00", "é"])
TOKENS = st.sampled_from(["position", "velocity", "x", "abs", "(", ")", "abs(", "not", "and", "or", "+", "-", "*",
                          "/", "**", "//", "%", "<", ">", "<=", "==", "!=", "=", "0", "1", "0.5", "1e400", "1e308",
                          "nan", "inf", "True", "None", "'a'", "[", "]", ",", ".", "lambda", "__import__", ";", "if",
                          "else", "\\", "\n", "é", "\x00"])
GOALS = st.one_of(st.lists(TOKENS, max_size=12).map(" ".join), st.text(max_size=40),
                  st.integers(0, 3000).map(lambda n: "not " * n + "position > 0"),
                  st.integers(0, 300).map(lambda n: "(" * n + "position" + ")" * n + " > 0"))
SOME_TEXT = st.one_of(NUMBERS, st.text(max_size=12), st.lists(NUMBERS, min_size=1, max_size=4).map(",".join))


@pytest.fixture(scope="module")
def prepared(tmp_path_factory):
    """A tiny store (one exploration, its AMDP) the property tests run against, and a runner."""
    from typer.testing import CliRunner

    from abshape_cli.cli import app

    root = tmp_path_factory.mktemp("property") / STORE
    runner = CliRunner()

    def invoke(*args):
        result = runner.invoke(app, [*args, "--store", str(root)])
        return result.exit_code, result.stdout, result.stderr

    explore_id = run_json(invoke, "explore", *SMALL, "--episodes", "2")["id"]
    amdp_id = run_json(invoke, "build-amdp", "--explore", explore_id)["id"]
    return invoke, root, explore_id, amdp_id


def check_contract(invoke, root: Path, args: list[str]) -> None:
    """Exit 0, or exit 2 with one line ``error: …`` and the store as it was; never a traceback (exit 1)."""
    before = store_state(root)
    code, out, err = invoke(*args)
    assert code in (0, 2), (args, code, out, err)
    if code == 2:
        assert err.startswith("error:") and len(err.strip().splitlines()) == 1, (args, err)
        assert store_state(root) == before, args


# derandomize: `make test` (and CI) tries the same examples every run, so a red build always names a real
# bug that reproduces; to search further, set derandomize=False and raise max_examples for a local run
PROPERTY = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture],
                    database=None, derandomize=True)


@PROPERTY
@given(goal=GOALS, reward=st.one_of(st.none(), st.sampled_from(["step-penalty", "mean-return"]), SOME_TEXT))
def test_random_goals_never_crash_build_amdp(prepared, goal, reward):
    invoke, root, explore_id, _ = prepared
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # no numpy warning leaks either
        check_contract(invoke, root, ["build-amdp", "--explore", explore_id, "--goal", goal,
                                      *(["--reward", reward] if reward is not None else [])])


@PROPERTY
@given(gamma=st.one_of(st.none(), NUMBERS), tol=st.one_of(st.none(), NUMBERS),
       unseen=st.one_of(st.none(), st.sampled_from(["worst", "zero"]), SOME_TEXT),
       setting=st.one_of(st.none(), st.tuples(st.sampled_from(["solve.gamma", "solve.tol", "solve.unseen", "amdp.goal",
                                                              "dqn.gamma", "bogus", ""]), SOME_TEXT)))
def test_random_solve_options_never_crash(prepared, gamma, tol, unseen, setting):
    invoke, root, _, amdp_id = prepared
    args = ["solve", "--amdp", amdp_id]
    for option, value in (("--gamma", gamma), ("--tol", tol), ("--unseen", unseen)):
        if value is not None:
            args += [option, value]
    if setting is not None:
        args += ["--set", f"{setting[0]}={setting[1]}"]
    check_contract(invoke, root, args)


TRAIN_OPTIONS = st.sampled_from(["--seed", "--seeds", "--omega", "--partitions", "--explore-partitions", "--goal",
                                 "--names", "--explore-episodes", "--action-repeat", "--shape-on", "--unseen",
                                 "--tiling", "--abstraction", "--device", "--profile", "--vae", "--jobs", "--reward",
                                 "--abstract-episodes", "--map", "--set"])


@PROPERTY
@given(method=st.sampled_from(["dqn", "upsa", "mrl", "qlambda", "abstract", "lpsa", "ppo"]),
       env=st.sampled_from(["MountainCar-v0", "abshape/PuddleWorld-v0", "abshape/FlagCollection-Standard-v0",
                            "abshape/FlagCollection-v0", "abshape/CarRacingDiscrete-v0", "CartPole-v1", "Nope-v0"]),
       episodes=st.sampled_from(["0", "-1", "100000000000000000000", "1e400", "x"]),
       options=st.lists(st.tuples(TRAIN_OPTIONS, st.one_of(SOME_TEXT, GOALS)), max_size=4))
def test_random_train_options_never_crash_and_never_write(prepared, method, env, episodes, options):
    """``--episodes`` is always invalid, so nothing trains: every answer is a refusal."""
    invoke, root, _, _ = prepared
    args = ["train", "--method", method, "--env", env, "--episodes", episodes]
    for option, value in options:
        args += [option, value]
    before = store_state(root)
    code, out, err = invoke(*args)
    assert code == 2 and err.startswith("error:") and len(err.strip().splitlines()) == 1, (args, code, out, err)
    assert store_state(root) == before


@settings(PROPERTY, max_examples=75)
@given(prefix=st.text(max_size=10), kind=st.one_of(st.none(), SOME_TEXT), status=st.one_of(st.none(), SOME_TEXT))
def test_random_ids_and_filters_never_crash_the_reading_commands(prepared, prefix, kind, status):
    invoke, root, _, _ = prepared
    check_contract(invoke, root, ["runs", "show", prefix])
    args = ["runs", "list"] + (["--kind", kind] if kind is not None else []) + (["--status", status] if status else [])
    check_contract(invoke, root, args)


# -- kill -9 at random points: the store stays whole and the rerun completes --------------------------

import random  # noqa: E402
import signal  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

HARNESS = """
import sys
import abshape_cli.stages  # torch and the rest: imported before the clock starts
from abshape_cli.cli import app
print("ready", flush=True)
app(sys.argv[1:], prog_name="abshape")
"""
KILL_REQUEST = ["train", "--method", "upsa", "--env", "MountainCar-v0", *SMALL, "--explore-episodes", "40",
                "--episodes", "8", "--seeds", "0-1", "--no-batch-seeds", "--allow-flat-potential", "--json"]


def start(cwd: Path) -> subprocess.Popen:
    env = {**os.environ, "ABSHAPE_CODE_VERSION": "0.1.0+killtest"}  # one id per stage, whatever is edited meanwhile
    env.pop("ABSHAPE_STORE", None)
    proc = subprocess.Popen([sys.executable, "-c", HARNESS, *KILL_REQUEST], cwd=cwd, env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
    assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
    return proc


def assert_whole(root: Path) -> list[dict]:
    """The index passes SQLite's integrity check and every done stage's artifacts match their sha256."""
    conn = sqlite3.connect(root / "index.db")
    try:
        assert conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        done = [sid for (sid,) in conn.execute("SELECT id FROM stages WHERE status = 'done'")]
        for sid in done:
            for path, sha in conn.execute("SELECT path, sha256 FROM artifacts WHERE stage_id = ?", [sid]):
                assert hashlib.sha256((root / path).read_bytes()).hexdigest() == sha, (sid, path)
        return [dict(zip(("id", "kind", "status"), row)) for row in conn.execute("SELECT id, kind, status FROM stages")]
    finally:
        conn.close()


def train_metrics(root: Path) -> dict:
    conn = sqlite3.connect(root / "index.db")
    try:
        return {seed: conn.execute("SELECT step, key, value FROM metrics WHERE stage_id = ? AND key != 'time_s' "
                                   "ORDER BY key, step", [sid]).fetchall()  # every metric but the wall clock
                for sid, seed in conn.execute("SELECT id, seed FROM stages WHERE kind = 'train'")}
    finally:
        conn.close()


def kill_many_times(tmp_path: Path, kills: int, seed: int = 0) -> None:
    clean = tmp_path / "clean"
    clean.mkdir()
    proc = start(clean)
    t0 = time.perf_counter()
    assert proc.wait(timeout=600) == 0
    work = time.perf_counter() - t0  # from ready to done: the span the kills fall in
    killed = tmp_path / "killed"
    killed.mkdir()
    rng = random.Random(seed)
    for _ in range(kills):
        proc = start(killed)
        time.sleep(rng.uniform(0, work))
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=60)
        if (killed / STORE / "index.db").exists():
            assert_whole(killed / STORE)
    proc = start(killed)
    assert proc.wait(timeout=600) == 0  # the rerun completes
    stages = assert_whole(killed / STORE)
    assert {s["status"] for s in stages} == {"done"}  # explore, amdp, solve and train for each seed: as clean
    assert sorted(s["id"] for s in stages) == sorted(s["id"] for s in assert_whole(clean / STORE))
    assert not list((killed / STORE).rglob("*.tmp"))
    assert train_metrics(killed / STORE) == train_metrics(clean / STORE)  # the same numbers as never killed


def test_sigkill_at_random_points_leaves_a_whole_store_and_the_rerun_completes(tmp_path):
    kill_many_times(tmp_path, kills=int(os.environ.get("ABSHAPE_KILLS", "2")))


@pytest.mark.slow
def test_sigkill_many_times(tmp_path):
    kill_many_times(tmp_path, kills=30, seed=1)
