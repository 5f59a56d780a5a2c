"""What a training checkpoint costs: its size, the time to build and write it, and to read it back.

For the MLP DQN of Chapter 4 (Mountain Car, replay of 50 000 transitions, full) and Chapter 5's CNN
ground agent (a frame replay of 20 000 frames, the small profile's, and 100 000, Table 5.2's, full):
the checkpoint a trainer writes at an episode's end (networks, Adam's moments, replay, generator and
environment state), encoded (:func:`abshape_cli.agents.checkpoint.encode`), written into a run store
(``put_checkpoint``: atomic, fsync'd, hashed) and read back (``checkpoint`` + ``decode``). The replays are
filled with random data: the cost depends on their sizes, not their contents.
Run: `python benchmarks/speed/checkpoint_cost.py`; `--quick` (CI): small replays, numbers meaningless.
"""

from __future__ import annotations

import argparse
import tempfile
import time

import gymnasium as gym
import numpy as np
import torch

import _path  # noqa: F401  (benchmarks/ on sys.path, for quick and machine)
from abshape_cli import CODE_VERSION
from abshape_cli.agents.checkpoint import decode, encode
from abshape_cli.agents.dqn import learner_state, q_learner, training_state
from abshape_cli.agents.frame_replay import FrameReplay
from abshape_cli.agents.replay import ReplayBuffer
from abshape_cli.config import DQNConfig
from machine import describe
from quick import add_quick
from registry import RunStore


def mlp_state(capacity: int) -> dict:
    env = gym.make("MountainCar-v0")
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    replay = ReplayBuffer(capacity, (2,), rng)
    replay.obs[:] = replay.next_obs[:] = rng.random((capacity, 2), dtype=np.float32)
    replay.size = capacity
    cfg = DQNConfig()
    metrics = {"return": np.zeros(500)}
    return training_state(250, 500, 50_000, 60.0, learner_state(q_learner(2, 3, cfg)), replay.state(), rng,
                          metrics, env)


def frame_state(capacity: int) -> dict:
    env = gym.make("MountainCar-v0")  # only its generator goes in; CarRacing's is the same size
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    replay = FrameReplay(capacity, (96, 96), rng)
    replay.frames[:] = rng.integers(0, 256, replay.frames.shape, dtype=np.uint8)
    replay.total = capacity
    metrics = {"return": np.zeros(500)}
    return training_state(250, 500, capacity, 3600.0, learner_state(q_learner(0, 20, DQNConfig(), frames=True)),
                          replay.state(), rng, metrics, env)


def measure(name: str, state: dict, store: RunStore, sid: str) -> None:
    t0 = time.perf_counter()
    data = encode(state)
    t1 = time.perf_counter()
    store.put_checkpoint(sid, data, {"episode": 250, "episodes": 500})
    t2 = time.perf_counter()
    decode(store.checkpoint(sid) or b"", "checkpoint")
    t3 = time.perf_counter()
    save = t2 - t0
    print(f"{name:<44} {len(data) / 2**20:9.1f} MB  encode {t1 - t0:6.2f} s  write {t2 - t1:6.2f} s  "
          f"read {t3 - t2:6.2f} s  | every 60 s: {100 * save / 60:5.1f} % of training, or "
          f"every {max(60.0, 20 * save):5.0f} s at <= 5 %")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_quick(parser)
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(describe())
    mlp, small, paper = (500, 200, 400) if args.quick else (50_000, 20_000, 100_000)
    with tempfile.TemporaryDirectory() as tmp:
        store = RunStore(tmp, code_version=CODE_VERSION)
        sid = store.start("train", {"benchmark": "checkpoint"})
        measure(f"Mountain Car DQN, replay {mlp}", mlp_state(mlp), store, sid)
        measure(f"CarRacing CNN DQN, frame replay {small}", frame_state(small), store, sid)
        measure(f"CarRacing CNN DQN, frame replay {paper}", frame_state(paper), store, sid)
        store.close()


if __name__ == "__main__":
    main()
