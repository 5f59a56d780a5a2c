"""A user's mistake is one line, exit code 2, and leaves the run store unchanged: values that cannot run,
ω, goals, options that do not apply, unknown environments, paths that cannot be written."""

import warnings

import pytest

from abshape_cli.config import ShapingConfig
from abshape_cli.errors import AbshapeError
from cli_helpers import SMALL, STORE, assert_user_error, one_line_error, run_json, store_state


def test_an_out_path_that_cannot_be_written_is_one_line(cli, tmp_path, explored):
    run_json(cli, "train", "--method", "dqn", "--episodes", "2")
    (tmp_path / "afile").write_text("x")
    before = store_state(tmp_path / STORE)
    one_line_error(cli, ["plot", "--out", "afile/fig", "--window", "1"], "cannot write")
    one_line_error(cli, ["plot", "--figure", "maps", "--out", "afile/maps"], "cannot write")
    one_line_error(cli, ["runs", "export", explored["id"], "--out", "afile"], "is a file")
    one_line_error(cli, ["runs", "export", explored["id"], "--out", "afile/sub"], "cannot write")
    assert store_state(tmp_path / STORE) == before and (tmp_path / "afile").read_text() == "x"


@pytest.mark.parametrize("args, message", [
    (["train", "--method", "dqn", "--seed", "-1"], "--seed must be between 0 and"),
    (["explore", *SMALL, "--seed", "-1"], "--seed must be between 0 and"),
    (["train", "--method", "dqn", "--seed", "18446744073709551616"], "--seed must be between 0 and"),
    (["train", "--method", "dqn", "--episodes", "100000000000000000000"], "episodes must be between 1 and"),
    (["explore", *SMALL, "--episodes", "100000000000000000000"], "explore.episodes must be between"),
    (["train", "--method", "dqn", "--seeds", "0-1000000000000"], "between 0 and 4,294,967,295"),
    (["train", "--method", "dqn", "--seeds", "0-1000000"], "are 1,000,001 seeds; one command trains at most 1,000"),
    (["train", "--method", "dqn", "--seeds", "4294967295-4294967296"], "between 0 and 4,294,967,295"),
    (["train", "--method", "upsa", "--partitions", "1000000,1000000"], "1,000,000,000,000 abstract states"),
    (["explore", "--partitions", "1000000,1000000"], "TiB"),
    (["train", "--method", "upsa", "--explore-partitions", "100000,100000"], "at most 4,194,304 states"),
    (["train", "--method", "dqn", "--set", "dqn.learning_rate=inf"], "finite"),
    (["sweep", "--method", "dqn", "--set", "shaping.omega=5"], "read by none of the swept methods (dqn)"),
])
def test_values_that_cannot_run_are_refused_before_anything_is_written(cli, tmp_path, args, message):
    assert_user_error(cli, tmp_path / STORE, args, message)
    assert not (tmp_path / STORE).exists()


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


def test_options_that_apply_still_work(cli):
    [run] = run_json(cli, "train", "--method", "mrl", "--episodes", "1", "--partitions", "5,5", "--omega", "0.5")
    assert run["config"]["shaping"]["omega"] == 0.5 and run["config"]["explore"]["partitions"] == [5, 5]


@pytest.mark.parametrize("args, message", [
    (["train", "--env", "abshape/CarRacingDiscrete-v0", "--method", "dqn", "--device", "tpu"], "device"),
    (["train", "--env", "abshape/CarRacingDiscrete-v0", "--method", "lpsa"], "needs --vae"),
    (["explore", "--env", "Acrobot-v1", "--set", "explore.abstract_states=0"], "no preset partition"),
    (["build-amdp", "--env", "abshape/FlagCollection-Standard-v0"], "needs an abstraction"),
    (["train", "--method", "mrl", "--env", "CartPole-v1", "--partitions", "2,2,2,2"], "bounds on every dimension"),
])
def test_a_refused_command_creates_no_store(cli, tmp_path, args, message):
    (tmp_path / "emptydir").mkdir()
    assert_user_error(cli, tmp_path / "emptydir", [*args, "--store", "emptydir"], message)
    assert list((tmp_path / "emptydir").iterdir()) == []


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


@pytest.mark.parametrize("args, message", [
    (["train", "--method", "upsa", "--env", "CartPole-v1", "--set", "amdp.reward_mode=step-penalty"],
     "an AMDP without a goal needs --set amdp.reward_mode=mean-return"),
    (["train", "--method", "upsa", "--env", "CartPole-v1", "--goal", "x0 > 0", "--set", "explore.abstract_states=0"],
     "no preset partition"),
    (["train", "--method", "upsa", "--env", "CartPole-v1", "--preset", "fancy"], "--preset fancy is unknown"),
    (["train", "--method", "upsa", "--env", "CartPole-v1", "--goal", "x0 > 0", "--set", "amdp.terminal_share=0.5"],
     "amdp.terminal_share is a rule of an AMDP without a goal"),
    (["train", "--method", "upsa", "--env", "CartPole-v1", "--set", "amdp.terminal_share=1.5"],
     "amdp.terminal_share"),
    (["train", "--method", "qlambda", "--env", "abshape/FlagCollection-Standard-v0", "--preset", "auto"],
     "--preset auto"),
    (["train", "--method", "sb3upsa", "--env", "MountainCar-v0"], "--set solve.gamma=0.98"),
    (["train", "--method", "sb3upsa", "--env", "CartPole-v1", "--set", "shaping.relabel=true"],
     "drop --set shaping.relabel"),
    (["train", "--method", "upsa", "--set", "shaping.relabel=true", "--set", "shaping.shape_on=abstract-change"],
     "shaping.relabel shapes each sampled transition"),
    (["train", "--method", "sb3dqn", "--episodes", "3"], "--episodes does not apply to --method sb3dqn"),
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


def test_build_amdp_on_a_car_racing_exploration_is_a_one_line_error(cli, tmp_path):
    car = run_json(cli, "explore", "--env", "abshape/CarRacingDiscrete-v0", "--episodes", "1",
                   "--set", "rollouts.steps=2")
    assert_user_error(cli, tmp_path / STORE, ["build-amdp", "--explore", car["id"][:8]], "feeds train-vae")
    assert_user_error(cli, tmp_path / STORE, ["build-amdp", "--explore", car["id"], "--goal", "x > 0"],
                      "CarRacing exploration")


def test_seed_with_seeds_is_refused(cli, tmp_path):
    run_json(cli, "explore", *SMALL, "--episodes", "2")
    assert_user_error(cli, tmp_path / STORE, ["train", "--method", "dqn", "--seed", "3", "--seeds", "0-1"],
                      "--seed 3 or --seeds 0-1, not both")


def test_kind_messages_take_the_right_article(cli, tmp_path):
    explored = run_json(cli, "explore", *SMALL, "--episodes", "2")
    assert_user_error(cli, tmp_path / STORE, ["solve", "--amdp", explored["id"]],
                      "is an explore stage, not an amdp stage")
    assert_user_error(cli, tmp_path / STORE, ["runs", "list", "--kind", "vaes"],
                      "explore, amdp, solve, vae, mdn-rnn, train")


def test_a_where_value_that_matches_no_run_is_named_with_the_values_there_are(cli, tmp_path):
    run_json(cli, "train", "--method", "dqn", "--episodes", "1")
    err = one_line_error(cli, ["plot", "--where", "dqn.learning_rate=7"], "--where dqn.learning_rate=7 matches none")
    assert "0.001" in err
