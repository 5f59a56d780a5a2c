"""The Python API in three lines, with any agent, any environment object, any abstraction."""

import re
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import abshape_cli as abshape
from abshape_cli.errors import AbshapeError
from cli_helpers import run_json

DOC = Path(__file__).parent.parent / "docs" / "python-api.md"


@pytest.mark.parametrize("title", ["stable-baselines3's DQN", "A CleanRL-style loop of your own"])
def test_the_documented_examples_run(title):
    text = DOC.read_text()
    section = text[text.index(f"## {title}"):]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    scope: dict = {}
    exec(compile(code, f"{DOC.name}: {title}", "exec"), scope)
    assert isinstance(scope["env"], gym.Wrapper) and scope["env"].unwrapped.spec is not None
    assert scope["potential"].gamma == pytest.approx(0.995 if "DQN" in title else 0.99)


def test_a_stored_potential_is_the_clis_stages(cli, tmp_path):
    store = tmp_path / "abshape-runs"
    kwargs = dict(goal="position > 0.4", partitions=(10, 10), explore_partitions=(5, 5), explore_episodes=200,
                  action_repeat=16, store=store)
    potential = abshape.upsa_potential("MountainCar-v0", **kwargs)
    solves = run_json(cli, "runs", "list", "--kind", "solve")
    assert len(solves) == 1 and len(set(potential.values)) > 1
    again = abshape.load_potential(solves[0]["id"][:8], store=store)
    assert again.values == potential.values and again.gamma == 0.995 and again.reward_mode == "mean-return"
    [run] = run_json(cli, "train", "--method", "upsa", "--solve", solves[0]["id"], "--episodes", "1")
    assert run["parents"] == [solves[0]["id"]]
    abshape.upsa_potential("MountainCar-v0", **kwargs)  # reused: still one solve
    assert len(run_json(cli, "runs", "list", "--kind", "solve")) == 1


def test_an_environment_object_and_a_goal_expression(corridor):
    env = gym.wrappers.TimeLimit(corridor(6), 30)
    potential = abshape.upsa_potential(env, goal="x0 > 4", partitions=(6,), explore_partitions=(3,),
                                       explore_episodes=10, action_repeat=1, reward_mode="step-penalty")
    # the corridor's values: −k abstract steps from the goal cell (γ = 0.99), highest at the goal
    z = [potential.abstract_state(np.array([float(x)])) for x in range(6)]
    values = [potential.value(s) for s in z]
    assert values == sorted(values) and values[-1] == 0.0 and values[0] < values[1]


def test_an_abstraction_function_of_ones_own_and_its_goal_predicate(corridor):
    env = gym.wrappers.TimeLimit(corridor(6), 30)
    potential = abshape.upsa_potential(env, goal=lambda z: z == 2, abstract_state=lambda obs: int(obs[0]) // 2,
                                       n_states=3, explore_episodes=10, action_repeat=1, reward_mode="step-penalty")
    # V in abstract steps (Φ = scale·V: a task without a preset puts V into the ground reward's units)
    assert [potential.value(z) / potential.scale for z in range(3)] == pytest.approx([-1.99, -1.0, 0.0])
    shaped = abshape.shaped(env, potential, omega=2.0)
    shaped.reset(seed=0)
    _, reward, *_, info = shaped.step(1)
    c = potential.scale
    assert info["raw_reward"] == -1.0 and reward == pytest.approx(-1.0 + 2.0 * c * (0.99 * -1.99 + 1.99))


def test_mrl_and_the_errors_a_user_can_make(tmp_path):
    mrl = abshape.mrl_potential("MountainCar-v0", partitions=(5, 5))
    assert mrl.gamma == 0.99 and mrl.partition.n_states == 25
    with pytest.raises(AbshapeError, match="no run store"):
        abshape.load_potential("deadbeef", store=tmp_path / "nowhere")
    assert not (tmp_path / "nowhere").exists()
    with pytest.raises(AbshapeError, match="n_states"):
        abshape.upsa_potential(gym.make("Acrobot-v1"), goal=lambda z: True, abstract_state=lambda o: 0)
    with pytest.raises(AbshapeError, match="bounds"):
        abshape.mrl_potential("CartPole-v1", partitions=(3, 3, 3, 3))
    assert sorted(abshape.__all__) == ["FunctionAbstraction", "load_agent", "load_potential", "lpsa_shaped",
                                       "mrl_potential", "shaped", "upsa_potential"]
