"""Every setting validated, nothing silently ignored: each configuration field's type and range, memory
estimated before allocating, settings the run would not read refused, checks before a stage is recorded,
and a user's mistake as one line (the CLI) or a clean exception (the API)."""

import dataclasses
import math

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import abshape_cli as abshape
from abshape_cli import config as C
from abshape_cli.errors import AbshapeError
from abshape_cli.presets import flag_preset, lpsa_preset, preset
from cli_helpers import SMALL, STORE, assert_user_error, run_json

CLASSES = [cls for cls in vars(C).values() if isinstance(cls, type) and dataclasses.is_dataclass(cls)
           and cls.__module__ == C.__name__ and cls is not C.Rule]
BASES = {cls: None for cls in CLASSES}
for top in (preset("MountainCar-v0"), flag_preset("abshape/FlagCollection-Standard-v0", tile=5, abstraction="tiling"),
            lpsa_preset("small")):
    BASES[type(top)] = top
    for f in dataclasses.fields(top):
        value = getattr(top, f.name)
        if dataclasses.is_dataclass(value):
            BASES[type(value)] = value


def test_every_field_of_every_configuration_has_a_rule():
    assert len(CLASSES) >= 16 and all(BASES.values())
    for cls in CLASSES:
        assert set(cls.RULES) == {f.name for f in dataclasses.fields(cls)}, cls


BAD = st.sampled_from([-1, 0, -100, 10 ** 30, 2 ** 64, -0.5, 1e308, math.nan, math.inf, -math.inf, "", "x", "1",
                       True, False, None, (), (0,), (-1, 2), ("a",), [1, 1], (10 ** 8, 10 ** 8), {"a": 1}, object()])
FIELDS = [(cls, f.name) for cls in CLASSES for f in dataclasses.fields(cls)]


@settings(max_examples=400, deadline=None, database=None, derandomize=True)
@given(where=st.sampled_from(FIELDS), value=BAD)
def test_any_bad_value_of_any_field_is_a_clean_refusal_or_a_valid_object(where, value):
    cls, name = where
    try:
        made = dataclasses.replace(BASES[cls], **{name: value})
    except AbshapeError:
        return
    C.validate(made)  # accepted: of its declared type and in its range


@pytest.mark.parametrize("change, message", [
    ({"hidden": 0}, "dqn.hidden"), ({"hidden": (0,)}, "dqn.hidden"), ({"max_grad_norm": -1.0}, "dqn.max_grad_norm"),
    ({"learning_starts": -100}, "dqn.learning_starts"), ({"episodes": "5"}, "dqn.episodes"),
    ({"episodes": True}, "dqn.episodes"), ({"hidden": (100_000_000, 100_000_000)}, "needs about"),
    ({"buffer_size": 10 ** 11}, "needs about"),
])
def test_dqn_values_that_could_not_train_are_refused(change, message):
    with pytest.raises(AbshapeError, match=message):
        dataclasses.replace(C.DQNConfig(), **change)


def test_a_setting_refusal_names_the_key_as_typed():
    with pytest.raises(AbshapeError, match="ground.hidden"):
        C.apply_settings(lpsa_preset("small"), {"ground.hidden": "0"})
    with pytest.raises(AbshapeError, match="GiB"):
        C.apply_settings(lpsa_preset("small"), {"vae.latent": "1e8"})
    with pytest.raises(AbshapeError, match="needs about"):
        C.apply_settings(lpsa_preset("small"), {"vae.batch_size": "100000"})


def test_a_toml_int_where_a_tuple_is_meant_is_one_item():
    assert C.apply_settings(preset("MountainCar-v0"), {"dqn.hidden": 128}).dqn.hidden == (128,)


def test_low_and_high_move_together_and_must_be_ordered():
    moved = C.apply_settings(preset("MountainCar-v0"), {"explore.low": "1,1", "explore.high": "2,2"})
    assert moved.explore.low == (1.0, 1.0)
    with pytest.raises(AbshapeError, match="below explore.high"):
        C.apply_settings(preset("MountainCar-v0"), {"explore.low": "1,1", "explore.high": "0,0"})


@pytest.mark.parametrize("names, message", [("x,x", "distinct"), ("and,or", "keyword"), ("a,b,c", "--names")])
def test_bad_names_are_refused(names, message):
    with pytest.raises(AbshapeError, match=message):
        C.apply_settings(preset("MountainCar-v0"), {"explore.names": names})


# -- the CLI ------------------------------------------------------------------------------------------

FLAG = ["--env", "abshape/FlagCollection-Standard-v0"]


@pytest.mark.parametrize("args, message", [
    (["train", "--method", "dqn", "--set", "dqn.max_grad_norm=-1"], "dqn.max_grad_norm"),
    (["train", "--method", "dqn", "--set", "dqn.hidden=0"], "dqn.hidden"),
    (["train", "--method", "dqn", "--set", "dqn.hidden=100000000,100000000"], "needs about"),
    (["train", "--method", "dqn", "--set", "dqn.buffer_size=1e11"], "needs about"),
    (["train", "--method", "upsa", *SMALL, "--names", "and,or"], "keyword"),
    (["train", "--method", "upsa", *SMALL, "--set", "explore.names=x,x"], "distinct"),
    (["train", "--method", "dqn", "--set", "shaping.omega=5"], "--set shaping.omega is not read by --method dqn"),
    (["train", "--method", "qlambda", *FLAG, "--checkpoint-every", "5"], "--checkpoint-every does not apply"),
    (["train", "--method", "qlambda", *FLAG, "--no-batch-seeds"], "--no-batch-seeds does not apply"),
    (["train", "--method", "dqn", "--checkpoint-every", "nan"], "finite number of seconds"),
    (["train", "--method", "dqn", "--env", ""], "--env is empty"),
    (["train", "--method", "upsa", *SMALL, "--goal", ""], "--goal is empty"),
    (["train", "--method", "dqn", "--env", "abshape/CarRacingDiscrete-v0", "--device", "cuda:99"], "--device"),
    (["explore", *SMALL, "--set", "explore.low=1,1", "--set", "explore.high=0,0"], "below explore.high"),
    (["explore", *SMALL, "--set", "dqn.episodes=3"], "does not apply to explore"),
    (["sweep", "--grid", "shaping.omega=1,2", "--set", "shaping.omega=3"], "both set shaping.omega"),
    (["train-vae", "--explore", "x", "--latent", "100000000"], "needs about"),
])
def test_settings_that_would_not_run_as_asked_are_refused(cli, tmp_path, args, message):
    assert_user_error(cli, tmp_path / STORE, args, message)
    assert not (tmp_path / STORE).exists()


def test_a_toml_section_the_method_does_not_read_is_refused(cli, tmp_path):
    (tmp_path / "c.toml").write_text("[explore]\nepisodes = 3\n")
    assert_user_error(cli, tmp_path / STORE, ["train", "--method", "dqn", "--config", "c.toml"],
                      "explore.episodes in --config c.toml is not read by --method dqn")


def test_an_empty_store_and_bad_environment_paths_are_refused(cli, tmp_path, monkeypatch):
    assert_user_error(cli, tmp_path / STORE, ["runs", "list", "--store", ""], "--store is empty")
    monkeypatch.setenv("ABSHAPE_STORE", "~/abs-nowhere")
    from abshape_cli.store import store_path

    assert "~" not in str(store_path(None))
    import abshape_cli.store as store_module

    monkeypatch.setattr(store_module, "CODE_VERSION", "../../etc")
    with pytest.raises(AbshapeError, match="ABSHAPE_CODE_VERSION"):
        store_module.open_store(tmp_path / "s")
    assert not (tmp_path / "s").exists()


def test_stage_commands_refuse_settings_of_stored_stages(cli, tmp_path, explored):
    root = tmp_path / STORE
    assert_user_error(cli, root, ["build-amdp", "--explore", explored["id"], "--set", "explore.episodes=5"],
                      "does not apply to build-amdp --explore")
    amdp = run_json(cli, "build-amdp", "--explore", explored["id"])
    assert_user_error(cli, root, ["solve", "--amdp", amdp["id"], "--set", "amdp.goal=position > 0"],
                      "does not apply to solve")


def test_unseen_nearest_on_a_flag_amdp_is_refused_before_it_is_recorded(cli, tmp_path):
    amdp = run_json(cli, "build-amdp", *FLAG, "--tiling", "5")
    assert_user_error(cli, tmp_path / STORE, ["solve", "--amdp", amdp["id"], "--unseen", "nearest"], "nearest")


def test_plot_names_an_unknown_key_or_method(cli, tmp_path, explored):
    root = tmp_path / STORE
    assert_user_error(cli, root, ["plot", "--label", "foo.bar"], "--label foo.bar")
    assert_user_error(cli, root, ["plot", "--where", "omega_x=1"], "--where omega_x")
    assert_user_error(cli, root, ["plot", "--method", "nope"], "unknown method 'nope'")


def test_a_binary_map_file_is_one_line(cli, tmp_path):
    (tmp_path / "map.bin").write_bytes(b"\xff\xfe\x00\x81" * 10)
    assert_user_error(cli, tmp_path / STORE, ["train", "--method", "qlambda", "--env", "abshape/FlagCollection-v0",
                                              "--map", "map.bin"], "not a readable text file")
    assert_user_error(cli, tmp_path / STORE, ["plot", "--figure", "partition", "--env", "abshape/FlagCollection-v0",
                                              "--map", "map.bin", "--tiling", "2"], "not a readable text file")


def test_a_reused_training_on_a_flat_solve_is_refused_as_a_new_one_is(cli, tmp_path):
    """A goal no exploration reaches makes a flat potential: seed 0 trained with --allow-flat-potential, then
    without it the reused run is refused as seed 7's new one is."""
    root = tmp_path / STORE
    flat = ["train", "--method", "upsa", *SMALL, "--explore-episodes", "1", "--episodes", "1",
            "--goal", "position > 0.5", "--set", "dqn.learning_starts=1"]
    run_json(cli, *flat, "--seed", "0", "--allow-flat-potential")
    code, _, err = cli(*flat, "--seed", "7")  # refused once its solve is computed (its exploration kept)
    assert code == 2 and "same value in every abstract state" in err
    assert_user_error(cli, root, [*flat, "--seed", "0"], "same value in every abstract state")
    assert run_json(cli, *flat, "--seed", "0", "--allow-flat-potential")[0]["reused"]


# -- the Python API -----------------------------------------------------------------------------------

@pytest.mark.parametrize("call, error", [
    (lambda: abshape.upsa_potential(42), TypeError),
    (lambda: abshape.upsa_potential(gym.make("Pendulum-v1")), AbshapeError),
    (lambda: abshape.upsa_potential("MountainCar-v0", revise="no", store=None), AbshapeError),
    (lambda: abshape.upsa_potential("MountainCar-v0", settings={"dqn.hidden": 0}, store=None), AbshapeError),
    (lambda: abshape.mrl_potential("MountainCar-v0", partitions=(5, 5), alpha=5), AbshapeError),
    (lambda: abshape.mrl_potential("MountainCar-v0", partitions=(5, 5), gamma=0), AbshapeError),
    (lambda: abshape.mrl_potential("MountainCar-v0", partitions=(100000, 100000)), AbshapeError),
    (lambda: abshape.mrl_potential("MountainCar-v0", partitions=5), TypeError),
    (lambda: abshape.load_potential(123), TypeError),
    (lambda: abshape.upsa_potential(gym.make("CartPole-v1"), abstract_state=lambda obs: 99, n_states=4,
                                    goal=lambda z: z == 3, explore_episodes=1, store=None), AbshapeError),
])
def test_the_api_refuses_wrong_types_and_ranges_cleanly(call, error):
    with pytest.raises(error):
        call()


def test_the_api_names_its_own_keywords_and_creates_no_store_for_a_refusal(tmp_path):
    with pytest.raises(AbshapeError, match="explore_partitions="):
        abshape.upsa_potential("MountainCar-v0", explore_partitions=(), store=None)
    with pytest.raises(AbshapeError, match="selects no abstract state"):
        abshape.upsa_potential("MountainCar-v0", goal="position > 5", store=tmp_path / "new")
    assert not (tmp_path / "new").exists()


def test_shaped_refuses_an_observation_space_the_potential_cannot_cut():
    potential = abshape.mrl_potential("MountainCar-v0", partitions=(5, 5))
    inner = gym.make("MountainCar-v0")
    space = gym.spaces.Dict({"o": inner.observation_space})
    env = gym.wrappers.TransformObservation(inner, lambda obs: {"o": obs}, space)
    with pytest.raises(AbshapeError, match="Box observation"):
        abshape.shaped(env, potential)
    assert np.isfinite(potential.gamma)
