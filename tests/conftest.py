from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from typer.testing import CliRunner

from abshape_cli import CODE_VERSION
from registry import RunStore


@pytest.fixture
def one_thread():
    """One torch thread, as the trainers run (bitwise comparisons of torch's kernels assume it)."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture
def fresh_store():
    store = RunStore(memory=True, code_version=CODE_VERSION)
    yield store
    store.close()


class Corridor(gym.Env):
    """States 0..n-1 on a line, start at 0; action 1 moves right, 0 left; reaching n-1 terminates.
    Reward −1 per step. Small enough to solve exactly, for shaping and DQN tests."""

    def __init__(self, n: int = 6):
        self.n = n
        self.observation_space = gym.spaces.Box(0.0, float(n - 1), shape=(1,), dtype=np.float32)
        self.action_space = gym.spaces.Discrete(2)
        self.state = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.state = 0 if options is None else options.get("state", 0)
        return np.array([self.state], dtype=np.float32), {}

    def step(self, action):
        self.state = int(np.clip(self.state + (1 if action == 1 else -1), 0, self.n - 1))
        terminated = self.state == self.n - 1
        return np.array([self.state], dtype=np.float32), -1.0, terminated, False, {}


@pytest.fixture
def corridor():
    return Corridor


@pytest.fixture
def cli(tmp_path, monkeypatch):
    """Invoke the abshape CLI in a temporary folder; returns (exit_code, stdout, stderr)."""
    from abshape_cli.cli import app

    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("ABSHAPE_STORE", raising=False)
    runner = CliRunner()

    def invoke(*args: str):
        result = runner.invoke(app, list(args))
        return result.exit_code, result.stdout, result.stderr

    return invoke


@pytest.fixture
def explored(cli):
    """A store with one tiny exploration in the temporary folder."""
    from cli_helpers import SMALL, run_json

    return run_json(cli, "explore", *SMALL, "--episodes", "2", "--seed", "1")
