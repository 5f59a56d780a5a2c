"""Slow checks at the preset's scale: `make test-slow` (excluded from `make test`)."""

import numpy as np
import pytest

from abshape_cli.config import override
from abshape_cli.pipeline.compute import run_chain
from abshape_cli.pipeline.planning import chain
from abshape_cli.pipeline.records import SeedRun, Upstream
from abshape_cli.presets import preset

pytestmark = pytest.mark.slow


def test_preset_exploration_reaches_the_goal_and_upsa_learns_early():
    """At the preset (Table 4.1) exploration finds Mountain Car's goal, and within 150 episodes the
    shaped DQN beats the −200 of a car that never gets out (docs/readings.md: action repeat)."""
    config = preset("MountainCar-v0")
    config = override(config, dqn=override(config.dqn, episodes=150))
    results: list = []
    keys = tuple(chain("upsa", config, 0))
    run_chain(SeedRun("upsa", config, 0, keys, Upstream()), keys, on_result=lambda key, result: results.append(result))
    explored, built, solved, trained = results
    assert explored.summary["goal_episodes"] >= 1
    assert built.summary["goal_states_reached"] >= 1
    assert solved.summary["seen_states_reaching_goal"] > 100
    returns = np.array([m["value"] for m in trained.metrics if m["key"] == "return"])
    assert returns.max() > -200 and returns[50:150].mean() > -195
