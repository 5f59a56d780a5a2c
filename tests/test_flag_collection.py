"""Chapter 3: Flag Collection maps and dynamics, the domain-knowledge AMDPs, Watkins' Q(λ), the CLI."""

import random

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from abshape_cli.abstraction.knowledge_amdp import FLAG_REWARD, knowledge_amdp, room_partition, tile_partition
from abshape_cli.abstraction.value_iteration import value_iteration
from abshape_cli.agents.qlambda import QLambdaConfig, train_qlambda
from abshape_cli.envs import MAPS, env_id
from abshape_cli.envs.flag_collection import FlagCollectionEnv
from abshape_cli.envs.layout import load_layout, parse_layout
from abshape_cli.errors import AbshapeError
from cli_helpers import STORE, assert_user_error, run_json

TINY = """; a 5x3 corridor: S . F . G
#######
#S.F.G#
#######

#######
#aabbb#
#######
"""


@pytest.mark.parametrize("name", MAPS)
def test_every_map_parses_and_passes_the_env_checker(name):
    layout = load_layout(name)
    assert len(layout.flags) == 3 and not layout.walls[layout.start[1], layout.start[0]]
    env = gym.make(env_id(name)).unwrapped
    check_env(env, skip_render_check=False)
    assert env.render().shape == (8 * layout.height, 8 * layout.width, 3)


def test_big_is_standard_with_every_cell_made_3x3():
    standard, big = load_layout("Standard"), load_layout("Big")
    assert big.walls.shape == (3 * standard.height, 3 * standard.width)
    assert (big.walls[1::3, 1::3] == standard.walls).all()
    assert big.flags == tuple((3 * x + 1, 3 * y + 1) for x, y in standard.flags)


def test_low_connectivity_is_high_connectivity_with_doors_closed():
    high, low = load_layout("HighConnectivity"), load_layout("LowConnectivity")
    assert (low.walls >= high.walls).all() and low.walls.sum() - high.walls.sum() == 9
    assert (low.start, low.goal, low.flags) == (high.start, high.goal, high.flags)


def test_known_action_sequence_gives_known_states_and_rewards():
    env = FlagCollectionEnv(parse_layout(TINY))
    obs, _ = env.reset(seed=0)
    assert obs.tolist() == [1, 1, 0]
    trace = [env.step(a)[:3] for a in (3, 0, 1, 1, 3, 1, 1, 1)]
    states = [o.tolist() for o, _, _ in trace]
    assert states == [[1, 1, 0], [1, 1, 0], [2, 1, 0], [3, 1, 1], [2, 1, 1], [3, 1, 1], [4, 1, 1], [5, 1, 1]]
    assert [r for _, r, _ in trace] == [-1.0] * 7 + [1000.0]  # 1000 × one flag, instead of the −1
    assert [t for _, _, t in trace] == [False] * 7 + [True]
    obs, _ = env.reset()
    assert obs.tolist() == [1, 1, 0]  # flags reset with the episode


def test_goal_without_flags_pays_nothing():
    env = FlagCollectionEnv(parse_layout(TINY.replace("S.F.G", "SF..G").replace("aabbb", "aabbb")))
    env.reset()
    assert env.step(1)[0].tolist() == [2, 1, 1]
    layout = parse_layout("#####\n#SG.#\n#####\n\n#####\n#aaa#\n#####\n")
    env = FlagCollectionEnv(layout)
    env.reset()
    assert env.step(1)[1:3] == (0.0, True)


@pytest.mark.parametrize("text, message", [
    ("#S.G#\n", "two grids"),
    ("#S.G#\n#...#\n\n#aaa#\n", "same size"),
    ("#S.X#\n\n#aaa#\n", "unknown layout characters"),
    ("#S.G#\n\n#a#a#\n", "room label"),
    ("#S.S#\n\n#aaa#\n", "exactly one S"),
])
def test_malformed_maps_say_what_is_wrong(text, message):
    with pytest.raises(AbshapeError, match=message):
        parse_layout(text)


def test_tiling_counts_the_leftover_strip_as_extra_tiles():
    layout = load_layout("Standard")  # 22 × 15
    # k = 7: x 0-6, 7-13, 14-20 and the strip 21; y 0-6, 7-13 and the strip 14: the strips are walls only
    assert tile_partition(layout, 7).n_regions == 3 * 2
    # k = 5: 22 = 4·5 + 2, so the strip x 20-21 is a fifth tile per row, and it holds open cells
    assert tile_partition(layout, 5).n_regions == 5 * 3
    assert room_partition(layout).n_regions == 6


def test_tiny_amdp_has_moves_pickups_and_the_goal():
    layout = parse_layout(TINY)
    partition = room_partition(layout)  # rooms a (cells 1-2) and b (cells 3-5); the flag is in b
    amdp = knowledge_amdp(layout, partition)
    edges = {(int(s), int(d)): float(r) for s, d, r in zip(amdp.src, amdp.dst, amdp.reward)}
    a, b, goal = 0, 1, partition.goal_state
    assert edges == {(2 * a, 2 * b): 0.0, (2 * b, 2 * a): 0.0, (2 * a + 1, 2 * b + 1): 0.0,
                     (2 * b + 1, 2 * a + 1): 0.0, (2 * b, 2 * b + 1): FLAG_REWARD,
                     (2 * b, goal): 0.0, (2 * b + 1, goal): 1000.0}
    values = value_iteration(amdp, 0.99).values
    assert values[2 * b + 1] == pytest.approx(1000.0)
    assert values[2 * b] == pytest.approx(FLAG_REWARD + 0.99 * 1000.0)
    assert values[2 * a] == pytest.approx(0.99 * values[2 * b])


def test_walls_between_tiles_block_adjacency():
    layout = parse_layout("#####\n#S#G#\n#.#.#\n#...#\n#####\n\n#####\n#a#b#\n#a#b#\n#aab#\n#####\n")
    amdp = knowledge_amdp(layout, tile_partition(layout, 2))  # tiles: x 0-1 | 2-3 | 4, y 0-1 | 2-3 | 4
    labels = np.array(tile_partition(layout, 2).labels)
    top_left, top_right = labels[1, 1], labels[1, 3]
    moves = {(int(s), int(d)) for s, d in zip(amdp.src, amdp.dst)}
    assert (top_left, top_right) not in moves  # a wall column between them, no open edge
    assert (top_left, labels[3, 1]) in moves  # down through the open cells


def chain_env(n: int = 8):
    """A corridor as a one-row map with the goal at the far end, no flags: optimal return −(n−2)."""
    row = "#S" + "." * (n - 3) + "G#"
    text = "#" * len(row) + "\n" + row + "\n" + "#" * len(row) + "\n\n"
    text += "#" * len(row) + "\n#" + "a" * (n - 1) + "#\n" + "#" * len(row) + "\n"
    return FlagCollectionEnv(parse_layout(text))


def test_qlambda_learns_the_shortest_path_and_is_seeded():
    cfg = QLambdaConfig(episodes=200, epsilon_start=0.3, epsilon_end=0.0)
    first = train_qlambda(chain_env(), cfg, seed=3)
    assert first.length[-1] == 6  # S at x=1, G at x=7: six moves right
    assert first.q.shape == (9 * 3, 4)
    again = train_qlambda(chain_env(), cfg, seed=3)
    assert np.array_equal(first.episode_return, again.episode_return)


def dense_watkins(env, cfg: QLambdaConfig, seed: int) -> np.ndarray:
    """Algorithm 4 as printed (with Watkins' δ): a sweep over every (s, a) per step, same random draws."""
    rng = random.Random(seed)
    nvec = env.observation_space.nvec
    q, n = np.zeros((int(np.prod(nvec)), 4)), 4

    def greedy(s):
        ties = [a for a in range(n) if q[s, a] == q[s].max()]
        return ties[0] if len(ties) == 1 else rng.choice(ties)

    obs, _ = env.reset(seed=seed)
    for episode in range(cfg.episodes):
        if episode:
            obs, _ = env.reset()
        eps = cfg.epsilon_start + episode / max(cfg.episodes - 1, 1) * (cfg.epsilon_end - cfg.epsilon_start)
        s = int(np.ravel_multi_index(obs, nvec))
        a = rng.randrange(n) if rng.random() < eps else greedy(s)
        e = np.zeros_like(q)
        done = False
        while not done:
            obs, r, terminated, truncated, _ = env.step(a)
            done = terminated or truncated
            s2 = int(np.ravel_multi_index(obs, nvec))
            a_star = greedy(s2)
            a2 = rng.randrange(n) if rng.random() < eps else a_star
            if q[s2, a2] == q[s2, a_star]:
                a_star = a2
            delta = (r if terminated else r + cfg.gamma * q[s2, a_star]) - q[s, a]
            e[s, a] += 1
            q += cfg.alpha * delta * e
            e = e * cfg.gamma * cfg.lam if a2 == a_star else np.zeros_like(e)
            s, a = s2, a2
    return q


def test_sparse_traces_match_the_full_sweep_of_algorithm_4():
    layout = parse_layout(TINY.replace("S.F.G", "S...F.G").replace("aabbb", "aabbbbb").replace("#######", "#########"))
    cfg = QLambdaConfig(episodes=30)
    sparse = train_qlambda(FlagCollectionEnv(layout), cfg, seed=5).q
    assert np.allclose(sparse, dense_watkins(FlagCollectionEnv(layout), cfg, seed=5))


# -- CLI ------------------------------------------------------------------------------------------

STANDARD = "abshape/FlagCollection-Standard-v0"


def test_build_amdp_solve_and_train_from_the_cli(cli, tmp_path):
    amdp = run_json(cli, "build-amdp", "--env", STANDARD, "--tiling", "5")
    assert amdp["summary"]["regions"] == 15 and amdp["summary"]["abstract_states"] == 15 * 8 + 1
    solved = run_json(cli, "solve", "--amdp", amdp["id"])
    assert solved["config"]["gamma"] == 0.99 and solved["status"] == "done"
    rooms = run_json(cli, "build-amdp", "--env", STANDARD, "--abstraction", "rooms")
    assert rooms["summary"]["regions"] == 6
    runs = run_json(cli, "train", "--method", "qlambda", "--env", STANDARD, "--tiling", "5", "--episodes", "3",
                    "--seeds", "0-1")
    assert [r["seed"] for r in runs] == [0, 1] and runs[0]["parents"] == [solved["id"]]  # the solve is reused
    plain = run_json(cli, "train", "--method", "qlambda", "--env", STANDARD, "--episodes", "3")
    assert plain[0]["parents"] == [] and "omega" not in plain[0]["config"]
    map_file = tmp_path / "mine.txt"
    map_file.write_text(TINY)
    mine = run_json(cli, "train", "--method", "qlambda", "--env", "abshape/FlagCollection-v0", "--map", str(map_file),
                    "--abstraction", "rooms", "--episodes", "2")
    assert mine[0]["config"]["amdp"]["layout"] == TINY and mine[0]["summary"]["episodes"] == 2
    for figure in ("curves", "timing"):
        code, out, err = cli("plot", "--env", STANDARD, "--figure", figure, "--out", f"fig-{figure}")
        assert code == 0, err
        assert (tmp_path / f"fig-{figure}.png").exists()
    assert cli("plot", "--figure", "maps", "--out", "maps")[0] == 0
    assert cli("plot", "--figure", "partition", "--env", STANDARD, "--tiling", "7", "--out", "tiles")[0] == 0
    assert (tmp_path / "maps.png").exists() and (tmp_path / "tiles.pdf").exists()


FLAG_BAD_INPUTS = [
    (["train", "--method", "upsa", "--env", STANDARD], "choose one of: qlambda"),
    (["train", "--method", "qlambda", "--env", "MountainCar-v0"], "does not train on MountainCar-v0"),
    (["train", "--method", "dqn", "--tiling", "5"], "--tiling does not apply"),
    (["train", "--method", "qlambda", "--env", STANDARD, "--abstraction", "boxes"], "amdp.abstraction one of none"),
    (["train", "--method", "qlambda", "--env", STANDARD, "--tiling", "0"], "amdp.tile between 1"),
    (["train", "--method", "qlambda", "--env", STANDARD, "--tiling", "3", "--abstraction", "rooms"], "contradict"),
    (["train", "--method", "qlambda", "--env", "abshape/FlagCollection-v0"], "--map FILE"),
    (["train", "--method", "qlambda", "--env", "abshape/FlagCollection-v0", "--map", "nope.txt"], "no map"),
    (["build-amdp", "--env", STANDARD], "needs an abstraction"),
    (["build-amdp", "--env", "MountainCar-v0", "--tiling", "5"], "not a Flag Collection map"),
    (["build-amdp", "--explore", "deadbeef", "--tiling", "5"], "--explore builds a UPSA AMDP"),
    (["explore", "--env", STANDARD], "domain knowledge"),
    (["plot", "--figure", "partition", "--env", STANDARD], "--tiling K"),
    (["plot", "--figure", "bars"], "unknown figure"),
]


@pytest.mark.parametrize("args, message", FLAG_BAD_INPUTS)
def test_flag_collection_bad_input_is_one_line_exit_2_and_store_unchanged(cli, tmp_path, args, message):
    run_json(cli, "build-amdp", "--env", STANDARD, "--tiling", "7")
    assert_user_error(cli, tmp_path / STORE, args, message)


def test_malformed_map_file_is_a_user_error(cli, tmp_path):
    bad = tmp_path / "bad.txt"
    bad.write_text("#S.G#\n")
    code, _, err = cli("train", "--method", "qlambda", "--env", "abshape/FlagCollection-v0", "--map", str(bad))
    assert code == 2 and "two grids" in err and len(err.strip().splitlines()) == 1
