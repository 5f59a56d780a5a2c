"""Property tests: random options, goals, ids and filters never give a traceback, and a refusal never
changes the store."""

import warnings
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cli_helpers import SMALL, STORE, run_json, store_state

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
