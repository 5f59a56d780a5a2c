"""The README's promises, run as a user would."""

import gymnasium as gym
import numpy as np

from cli_helpers import SMALL, STORE, run_json


def test_the_readme_snippet_shapes_any_agents_environment(cli, tmp_path):
    explored = run_json(cli, "explore", *SMALL, "--episodes", "3")
    solved = run_json(cli, "solve", "--amdp", run_json(cli, "build-amdp", "--explore", explored["id"])["id"])

    # the README's "Shaping your own agent", verbatim but for the store path and the id
    import abshape_cli  # noqa: F401  (registers the abshape/ environments)
    from abshape_cli.shaping import AMDPPotential, PotentialShaping
    from abshape_cli.stages import load_abstraction
    from abshape_cli.store import open_store

    a = load_abstraction(open_store(tmp_path / STORE), solved["id"])
    potential = AMDPPotential(a.partition, a.amdp, a.values, gamma=a.solve.gamma, reward_mode=a.reward_mode,
                              unseen=a.solve.unseen, tol=a.solve.tol, revise=True)
    env = PotentialShaping(gym.make("MountainCar-v0"), potential, gamma=a.solve.gamma, omega=1.0)

    obs, _ = env.reset(seed=0)
    _, shaped, _, _, info = env.step(2)
    phi = [potential.value(potential.abstract_state(o)) for o in (obs, env.unwrapped.state)]
    assert info["raw_reward"] == -1.0 and a.reward_mode == "mean-return" and a.solve.gamma == 0.995
    assert np.isclose(shaped, -1.0 + a.solve.gamma * phi[1] - phi[0])
