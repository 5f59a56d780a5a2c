"""Configurations: the thesis's presets pinned, any Gymnasium task's names and bounds, settings typed and
validated."""

import pytest

from abshape_cli.config import ControlPreset, DQNConfig, apply_settings, setting_keys
from abshape_cli.envs import env_family
from abshape_cli.errors import AbshapeError
from abshape_cli.presets import PRESETS, lpsa_preset, preset


def test_table_4_1_presets_are_pinned():
    """Thesis Table 4.1 (and §4.6): a change to these is a change to the reproduction."""
    rows = {env: (p.explore.partitions, p.explore.explore_partitions, p.explore.episodes, p.explore.action_repeat,
                  p.dqn.episodes, p.dqn.learning_rate, p.dqn.gamma, p.dqn.tau, p.dqn.epsilon_start, p.dqn.epsilon_end,
                  p.shaping.omega, p.solve.gamma, p.amdp.reward_mode, p.amdp.goal) for env, p in PRESETS.items()}
    assert rows == {
        "MountainCar-v0": ((50, 50), (5, 5), 500, 64, 500, 1e-3, 0.995, 1e-2, 0.1, 0.01, 1.0, 0.995,
                           "mean-return", "position > 0.5"),
        "abshape/PuddleWorld-v0": ((50, 50), (5, 5), 1000, 64, 1000, 5e-4, 0.99, 1e-2, 0.2, 0.05, 1.0, 0.99,
                                   "step-penalty", "x > 0.9 and y > 0.9"),
        "abshape/Catcher-v0": ((20, 10, 20, 10), (10, 5, 10, 5), 500, 16, 1000, 1e-5, 0.95, 1e-2, 0.1, 0.01, 1.0,
                               0.95, "step-penalty", "abs(paddle_x - fruit_x) < 10 and abs(paddle_velocity) < 3"),
    }
    paper = lpsa_preset("paper")  # Table 5.2
    assert (paper.ground.learning_rate, paper.ground.gamma, paper.ground.batch_size, paper.ground.episodes,
            paper.ground.learning_starts, paper.omega, paper.vae.latent, paper.vae.batches) == \
        (4e-4, 0.95, 128, 8000, 10_000, 2.5e-3, 128, 5000)


def test_any_gymnasium_task_gets_names_and_bounds_from_its_spaces():
    acrobot, cartpole = preset("Acrobot-v1"), preset("CartPole-v1")
    assert env_family("Acrobot-v1") == "control" and acrobot.explore.names == tuple(f"x{i}" for i in range(6))
    assert acrobot.explore.low[:4] == (-1.0,) * 4 and acrobot.explore.bounded
    assert cartpole.explore.low[1] is None and cartpole.explore.high[3] is None and not cartpole.explore.bounded
    assert preset("Acrobot-v1", names=tuple("abcdef")).explore.names == tuple("abcdef")


def test_settings_are_typed_validated_and_list_the_valid_keys():
    config = preset("MountainCar-v0")
    changed = apply_settings(config, {"dqn.learning_rate": "3e-4", "dqn.hidden": "128,128", "shaping.revise": "false",
                                      "dqn.max_grad_norm": "none", "explore.partitions": [20, 20]})
    assert (changed.dqn.learning_rate, changed.dqn.hidden, changed.shaping.revise, changed.dqn.max_grad_norm,
            changed.explore.partitions) == (3e-4, (128, 128), False, None, (20, 20))
    assert "dqn.learning_rate" in setting_keys(config) and "explore.env" not in setting_keys(config)
    with pytest.raises(AbshapeError, match="valid keys: .*dqn.learning_rate"):
        apply_settings(config, {"dqn.lr": "1"})
    with pytest.raises(AbshapeError, match="expects comma-separated ints"):
        apply_settings(config, {"dqn.hidden": "wide"})
    with pytest.raises(AbshapeError, match="gamma"):
        apply_settings(config, {"dqn.gamma": "2"})
    assert isinstance(changed, ControlPreset) and isinstance(changed.dqn, DQNConfig)
