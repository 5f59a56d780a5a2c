"""The pipeline end to end: any Gymnasium task, observed bounds, settings reaching the stored configuration,
training on stages a user built, and the flat-potential refusal."""

import json

import pytest

from cli_helpers import STORE, assert_user_error, run_json

ACROBOT = ["--env", "Acrobot-v1", "--partitions", "3,3,3,3,3,3", "--explore-partitions", "2,2,2,2,2,2",
           "--goal", "-x0 - (x0*x2 - x1*x3) > 1", "--episodes", "1", "--explore-episodes", "2",
           "--allow-flat-potential"]


def test_upsa_and_dqn_train_on_acrobot_from_the_cli(cli, tmp_path):
    [upsa] = run_json(cli, "train", "--method", "upsa", *ACROBOT)
    [dqn] = run_json(cli, "train", "--method", "dqn", *ACROBOT[:2], "--episodes", "1")
    assert upsa["status"] == dqn["status"] == "done" and upsa["summary"]["episodes"] == 1
    solve = run_json(cli, "runs", "show", upsa["parents"][0])
    amdp = run_json(cli, "runs", "show", solve["parents"][0])
    assert amdp["config"]["goal"] == "-x0 - (x0*x2 - x1*x3) > 1" and amdp["summary"]["abstract_states"] == 3 ** 6


def test_unbounded_dimensions_take_the_explorations_observed_range(cli, tmp_path):
    explored = run_json(cli, "explore", "--env", "CartPole-v1", "--partitions", "4,4,4,4", "--explore-partitions",
                        "2,2,2,2", "--episodes", "2", "--names", "x,v,angle,spin", "--bounds", "declared")
    partition = json.loads((tmp_path / STORE / "artifacts" / explored["id"] / "partition.json").read_text())["abstract"]
    assert partition["names"] == ["x", "v", "angle", "spin"] and partition["low"][0] == pytest.approx(-4.8)
    assert -10 < partition["low"][1] < 0 < partition["high"][1] < 10  # observed, not ±inf
    # 4 bins over ±0.42 rad: the centres are ±0.105 and ±0.314, so "abs(angle) < 0.1" would select none
    amdp = run_json(cli, "build-amdp", "--explore", explored["id"], "--goal", "abs(angle) < 0.2")
    assert amdp["status"] == "done"


def test_set_and_config_file_reach_the_stored_configuration(cli, tmp_path):
    (tmp_path / "mine.toml").write_text("[dqn]\nhidden = [32, 32]\nlearning_rate = 3e-4\n")
    [run] = run_json(cli, "train", "--method", "dqn", "--episodes", "1", "--config", "mine.toml",
                     "--set", "dqn.learning_rate=1e-4")
    assert run["config"]["dqn"]["hidden"] == [32, 32] and run["config"]["dqn"]["learning_rate"] == 1e-4


def test_train_on_the_stages_a_user_built(cli, tmp_path):
    """explore → build-amdp → solve by hand, then `train --solve`; contradicting options refused."""
    explored = run_json(cli, "explore", "--partitions", "10,10", "--explore-partitions", "5,5", "--episodes", "200",
                        "--action-repeat", "16")
    amdp = run_json(cli, "build-amdp", "--explore", explored["id"], "--goal", "position > 0.4", "--reward",
                    "step-penalty")
    solved = run_json(cli, "solve", "--amdp", amdp["id"])
    assert amdp["summary"]["goal_states_reached"] > 0 and "warnings" not in solved["summary"]
    [run] = run_json(cli, "train", "--method", "upsa", "--solve", solved["id"][:8], "--episodes", "1")
    assert run["parents"] == [solved["id"]] and run["config"]["env"] == "MountainCar-v0"
    [from_amdp] = run_json(cli, "train", "--method", "upsa", "--amdp", amdp["id"], "--episodes", "1")
    assert from_amdp["id"] == run["id"] and from_amdp["reused"]  # the same solve, found again
    [other_solve] = run_json(cli, "train", "--method", "upsa", "--amdp", amdp["id"], "--episodes", "1",
                             "--set", "solve.tol=1e-3")
    assert other_solve["parents"] != [solved["id"]]
    for args, message in [
        (["--solve", solved["id"], "--partitions", "20,20"], "--partitions contradicts --solve"),
        (["--solve", solved["id"], "--goal", "position > 0"], "--goal contradicts --solve"),
        (["--amdp", amdp["id"], "--set", "amdp.goal=position>0"], "contradicts --amdp"),
        (["--solve", solved["id"], "--env", "abshape/Catcher-v0"], "contradicts --solve"),
        (["--solve", amdp["id"]], "not a solve stage"),
        (["--solve", solved["id"], "--amdp", amdp["id"]], "at most one of"),
        (["--method", "mrl", "--solve", solved["id"]], "reads no solve stage"),
    ]:
        method = [] if "--method" in args else ["--method", "upsa"]
        assert_user_error(cli, tmp_path / STORE, ["train", *method, *args], message)


def test_a_flat_potential_is_reported_and_refused(cli, tmp_path):
    explored = run_json(cli, "explore", "--partitions", "10,10", "--explore-partitions", "3,3", "--episodes", "2")
    amdp = run_json(cli, "build-amdp", "--explore", explored["id"])
    solved = run_json(cli, "solve", "--amdp", amdp["id"])
    assert "never reached a goal" in amdp["summary"]["warnings"][0]
    assert "same value" in solved["summary"]["warnings"][0]
    code, _, err = cli("solve", "--amdp", amdp["id"], "--force")
    assert code == 0 and err.count("warning:") == 1
    assert_user_error(cli, tmp_path / STORE, ["train", "--solve", solved["id"], "--episodes", "1"], "same value")
    [run] = run_json(cli, "train", "--solve", solved["id"], "--episodes", "1", "--allow-flat-potential")
    assert run["status"] == "done"


def test_upsa_runs_on_lunar_lander_with_nothing_hand_set(cli):
    """No goal, no partition, no bounds, no ω: every part of UPSA from a rule, each recorded with its stage."""
    [run] = run_json(cli, "train", "--method", "upsa", "--env", "LunarLander-v3", "--episodes", "1",
                     "--explore-episodes", "3")
    assert run["status"] == "done" and run["config"]["shaping"]["offset"] == "terminal"
    solve = run_json(cli, "runs", "show", run["parents"][0])
    amdp = run_json(cli, "runs", "show", solve["parents"][0])
    explored = run_json(cli, "runs", "show", amdp["parents"][0])
    assert amdp["config"] == {"reward_mode": "mean-return", "goal": "", "termination": "states", "terminal_share": 0.0}
    assert explored["config"]["bounds"] == "auto" and explored["config"]["abstract_states"] == 2500
    assert len(explored["summary"]["bounds"]["source"]) == 8  # which bound each dimension took
    # the random episodes that measured the bounds are the exploration's own, within its 3 episodes
    assert explored["summary"]["bounds"]["exploration_episodes"] == explored["summary"]["episodes"] == 3


def test_the_learner_updates_on_the_replayed_exploration_before_its_first_episode(cli, tmp_path):
    """``dqn.replay_exploration``: the learner's replay starts with every step of the exploration, and with
    them past the warm-up the first training episode already updates (a TD loss); without the replay it
    cannot (its own steps are fewer than the warm-up)."""
    from abshape_cli import CODE_VERSION
    from registry import RunStore

    args = ["--method", "upsa", "--env", "CartPole-v1", "--episodes", "1", "--explore-episodes", "10",
            "--set", "dqn.learning_starts=120"]
    [replayed] = run_json(cli, "train", *args)  # an automatic rule on a task without a preset
    [plain] = run_json(cli, "train", *args, "--set", "dqn.replay_exploration=false")
    explored = run_json(cli, "runs", "show", run_json(cli, "runs", "show", run_json(
        cli, "runs", "show", replayed["parents"][0])["parents"][0])["parents"][0])
    assert replayed["summary"]["replayed_steps"] == explored["summary"]["env_steps"]
    assert replayed["summary"]["replayed_steps"] > 120 > replayed["summary"]["env_steps"]
    assert "replayed_steps" not in plain["summary"]
    assert replayed["parents"] == plain["parents"]  # one exploration, one AMDP, one solve
    with RunStore(tmp_path / STORE, code_version=CODE_VERSION) as store:
        loss = {run["id"]: [row["value"] for row in store.metrics(run["id"]) if row["key"] == "td_loss"]
                for run in (replayed, plain)}
    assert loss[replayed["id"]][0] > 0 and loss[plain["id"]][0] is None  # none: no update


def test_the_exploration_counted_in_the_budget_leaves_the_learner_the_rest(cli):
    """``dqn.exploration_in_budget`` (an automatic rule): UPSA's learner trains the episodes its exploration
    left of the budget (two seeds in one batch), at least one; the unshaped learner, which does not
    explore, all of them."""
    counted = ["--env", "CartPole-v1", "--episodes", "4", "--seeds", "0-1"]
    upsa = run_json(cli, "train", "--method", "upsa", *counted, "--set", "explore.range_episodes=1")
    dqn = run_json(cli, "train", "--method", "dqn", *counted)
    [short] = run_json(cli, "train", "--method", "upsa", *counted[:4])  # 10 range episodes
    assert [run["summary"]["episodes"] for run in upsa + dqn + [short]] == [3, 3, 4, 4, 1]
    assert upsa[0]["summary"]["batch_seeds"] == 2 and upsa[0]["config"]["dqn"]["exploration_in_budget"]


def test_sb3s_learner_counts_the_explorations_steps_and_replays_them(cli):
    """``sb3.exploration_in_budget`` and ``sb3.replay_exploration`` (automatic rules): SB3's shaped learner
    trains the steps its exploration left of ``sb3.n_timesteps``, its replay started with the exploration's
    steps; the unshaped one, which does not explore, all of them."""
    pytest.importorskip("stable_baselines3")
    sb3 = ["--env", "CartPole-v1", "--set", "sb3.n_timesteps=1500", "--set", "sb3.net_arch=8",
           "--set", "sb3.train_freq=4", "--set", "sb3.gradient_steps=1", "--set", "sb3.eval_every=0"]
    [shaped] = run_json(cli, "train", "--method", "sb3upsa", *sb3)
    [plain] = run_json(cli, "train", "--method", "sb3dqn", *sb3)
    summary = shaped["summary"]
    assert summary["exploration_steps"] == summary["replayed_steps"] > 0
    assert summary["learner_timesteps"] == 1500 - summary["exploration_steps"]
    assert shaped["config"]["sb3"]["exploration_in_budget"] and shaped["config"]["sb3"]["replay_exploration"]
    assert "learner_timesteps" not in plain["summary"] and "replayed_steps" not in plain["summary"]
    assert summary["replayed_updates"] == 0  # sb3.replay_updates = none: SB3 trains on its own steps only
    [updated] = run_json(cli, "train", "--method", "sb3upsa", *sb3, "--set", "sb3.replay_updates=before",
                         "--set", "sb3.learning_starts=0")  # CartPole's zoo values wait 1 000 steps
    assert updated["parents"] == shaped["parents"]  # the same exploration and potential
    assert updated["summary"]["replayed_updates"] == summary["replayed_steps"] // 4  # one per train_freq steps


def test_an_exploration_that_takes_sb3s_whole_budget_records_no_training(cli, tmp_path):
    """Found once the exploration is done, before the training stage is recorded: one line, exit 2; the
    exploration, AMDP and solve stay for the corrected command, and a second try changes nothing."""
    pytest.importorskip("stable_baselines3")
    short = ["train", "--method", "sb3upsa", "--env", "Acrobot-v1", "--set", "sb3.n_timesteps=300",
             "--set", "sb3.net_arch=8"]
    code, _, err = cli(*short, "--json")  # the exploration's progress, then the error
    assert code == 2 and err.strip().splitlines()[-1].endswith("give more steps, or --set "
                                                               "sb3.exploration_in_budget=false"), err
    kinds = [row["kind"] for row in run_json(cli, "runs", "list")]
    assert "train" not in kinds and {"explore", "amdp", "solve"} <= set(kinds)
    assert_user_error(cli, tmp_path / STORE, short, "sb3.exploration_in_budget=false")


def test_preset_auto_applies_the_rules_on_a_thesis_domain(cli):
    [auto] = run_json(cli, "train", "--method", "upsa", "--preset", "auto", "--episodes", "1", "--explore-episodes",
                      "3", "--allow-flat-potential")
    [thesis] = run_json(cli, "train", "--method", "upsa", "--episodes", "1", "--explore-episodes", "3",
                        "--allow-flat-potential")
    assert auto["config"]["shaping"]["scale"] == "auto" and thesis["config"]["shaping"]["scale"] == "value"
    counted = {"replay_exploration": True, "exploration_in_budget": True}  # the exploration is the learner's start
    assert auto["config"]["dqn"] == thesis["config"]["dqn"] | counted  # Table 4.1's learner either way
    amdp = run_json(cli, "runs", "show", run_json(cli, "runs", "show", auto["parents"][0])["parents"][0])
    assert amdp["config"]["goal"] == ""
