"""Flag Collection maps: a map that cannot be solved or is too large is refused at once, with what is wrong;
the shipped maps fit every cap; episodes end at the step limit."""

import gymnasium as gym
import pytest

from abshape_cli.envs import MAPS, env_id
from abshape_cli.envs.layout import MAX_EPISODE_STEPS, MAX_GROUND_STATES, MAX_SIDE, load_layout, parse_layout
from abshape_cli.errors import AbshapeError
from cli_helpers import STORE, assert_user_error


def grid_map(layout: list[str]) -> str:
    """A map's text from its layout rows; every open cell in one room."""
    rooms = ["".join("#" if ch == "#" else "a" for ch in row) for row in layout]
    return "\n".join(layout) + "\n\n" + "\n".join(rooms) + "\n"


UNREACHABLE = "#####\n#S#G#\n#####\n\n#####\n#A#B#\n#####\n"


def test_a_map_whose_goal_cannot_be_reached_is_refused_not_trained_forever(cli, tmp_path):
    (tmp_path / "m.txt").write_text(UNREACHABLE)  # a goal walled off from the start: refused, not trained for ever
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
    from abshape_cli.envs.make import make_env

    env = make_env(env_id("Big"), max_episode_steps=50)  # Big's first episodes take thousands of steps
    result = train_qlambda(env, QLambdaConfig(episodes=3), seed=0)
    assert result.length.tolist() == [50, 50, 50]


def test_too_many_flags_are_refused_with_the_state_count():
    row = "#S" + "F" * 38 + "G#"
    with pytest.raises(AbshapeError, match=r"38 flags on 42×3 cells make .*the state space doubles with each flag"):
        parse_layout(grid_map(["#" * len(row), row, "#" * len(row)]))


def test_a_map_with_38_flags_is_refused(cli, tmp_path):
    row = "#S" + "F" * 38 + "G#"
    (tmp_path / "flags.txt").write_text(grid_map(["#" * len(row), row, "#" * len(row)]))
    assert_user_error(cli, tmp_path / STORE, ["train", "--method", "qlambda", "--env", "abshape/FlagCollection-v0",
                                              "--map", "flags.txt", "--tiling", "3"], "doubles with each flag")


def test_an_unknown_map_character_is_shown_plainly():
    with pytest.raises(AbshapeError) as error:
        parse_layout("#S.X#\n\n#aaa#\n")
    assert "'X'" in str(error.value) and "np.str_" not in str(error.value)
