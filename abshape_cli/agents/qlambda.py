"""Watkins' Q(λ) with accumulating traces, tabular (thesis §2.2, Algorithm 4; Sutton & Barto §7.6).

δ = r + γ·max_a Q(s', a) − Q(s, a); E(s, a) += 1; Q += α·δ·E over the traced pairs; then E ← γλ·E if
the next action is greedy, else E ← 0 (traces are cut after an exploratory action). Algorithm 4 as
printed uses Q(s', a') in δ and "γδE" for the decay; we read both as typos of Watkins' rule above.

The traces are a dict of the pairs visited since the last cut, so a step costs O(pairs traced), never
a sweep over every state–action pair. Q and the traces are plain Python lists and dicts: on one
state's four actions they beat numpy's per-call overhead.
"""

from __future__ import annotations

import random
import time
from collections.abc import Callable
from typing import Any, NamedTuple, cast

import gymnasium as gym
import numpy as np

from abshape_cli.config import QLambdaConfig


class QLambdaResult(NamedTuple):
    q: np.ndarray
    """Q-table, (states, actions); states in ``observation_space`` ravel order."""
    episode_return: np.ndarray
    """Unshaped return (from ``RecordEpisodeStatistics`` when the env has it)."""
    learner_return: np.ndarray
    """Return the learner saw (shaped, when shaping wraps the env)."""
    length: np.ndarray
    time: np.ndarray
    epsilon: np.ndarray


def train_qlambda(env: gym.Env, cfg: QLambdaConfig, *, seed: int,
                  on_episode: Callable[[int], None] | None = None) -> QLambdaResult:
    """Run Watkins' Q(λ) for ``cfg.episodes`` episodes on ``env`` (MultiDiscrete observations)."""
    rng = random.Random(seed)
    n_actions = int(cast(gym.spaces.Discrete, env.action_space).n)
    nvec = cast(gym.spaces.MultiDiscrete, env.observation_space).nvec.tolist()
    strides = [int(np.prod(nvec[i + 1:])) for i in range(len(nvec))]
    q = [0.0] * (int(np.prod(nvec)) * n_actions)
    actions = range(n_actions)
    decay = cfg.gamma * cfg.lam

    def state(obs) -> int:
        return sum(v * s for v, s in zip(obs.tolist(), strides)) * n_actions

    def greedy(base: int) -> int:
        row = q[base:base + n_actions]
        best = max(row)
        ties = [a for a in actions if row[a] == best]
        return ties[0] if len(ties) == 1 else rng.choice(ties)

    metrics = {key: np.zeros(cfg.episodes) for key in QLambdaResult._fields[1:]}
    t0 = time.perf_counter()
    obs, _ = env.reset(seed=seed)
    for episode in range(cfg.episodes):
        if episode:
            obs, _ = env.reset()
        fraction = episode / max(cfg.episodes - 1, 1)
        epsilon = cfg.epsilon_start + fraction * (cfg.epsilon_end - cfg.epsilon_start)
        s = state(obs)
        a = rng.randrange(n_actions) if rng.random() < epsilon else greedy(s)
        traces: dict[int, float] = {}
        info: dict[str, Any]
        learner_return, steps, done, info = 0.0, 0, False, {}
        while not done:
            obs, reward, terminated, truncated, info = env.step(a)
            reward = float(reward)
            done = terminated or truncated
            s_next = state(obs)
            a_star = greedy(s_next)
            a_next = rng.randrange(n_actions) if rng.random() < epsilon else a_star
            if q[s_next + a_next] == q[s_next + a_star]:
                a_star = a_next  # a tie with the maximum is a greedy action: keep the traces
            target = reward if terminated else reward + cfg.gamma * q[s_next + a_star]
            sa = s + a
            step = cfg.alpha * (target - q[sa])
            traces[sa] = traces.get(sa, 0.0) + 1.0
            for pair, e in traces.items():
                q[pair] += step * e
                traces[pair] = e * decay
            if a_next != a_star:
                traces.clear()
            s, a = s_next, a_next
            learner_return += reward
            steps += 1
        stats = info.get("episode", {"r": learner_return})
        row = (float(stats["r"]), learner_return, steps, time.perf_counter() - t0, epsilon)
        for key, value in zip(metrics, row):
            metrics[key][episode] = value
        if on_episode:
            on_episode(episode + 1)
    return QLambdaResult(q=np.array(q).reshape(-1, n_actions), **metrics)
