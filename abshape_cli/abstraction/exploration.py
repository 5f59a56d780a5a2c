"""UPSA's exploration phase (thesis §4.2.2, Algorithm 5): no ground learning, only observation.

In the current *exploration state* (a coarse partition) the agent takes the action it has chosen least
often there, ε-greedy, ties broken at random, and repeats it ``action_repeat`` ground steps (our reading
of Table 4.1's "Action Rep.", docs/readings.md). Every change of *abstract state* (the fine AMDP partition)
s̄ → s̄' is recorded with the ground reward accumulated since s̄ was entered and the number of steps, and
so is the step that terminates an episode, whether or not it changes the abstract state (flagged
``terminal``: an AMDP in which termination is an abstract action reads it).

It runs a fixed number of episodes (Table 4.1), or, given a :class:`CoverageStop` (ours, docs/upsa.md),
stops as soon as the goal abstract states have been entered often enough and the abstract states seen have
stopped growing, with the episode count as the budget's cap.
"""

from __future__ import annotations

import random
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple, cast

import gymnasium as gym
import numpy as np

from abshape_cli.abstraction.partition import StateAbstraction


class Exploration(NamedTuple):
    """The observed abstract transitions (one row per change of abstract state) and the episodes."""

    src: np.ndarray
    """Abstract state left, int64 (n_transitions,)."""
    dst: np.ndarray
    """Abstract state entered."""
    reward: np.ndarray
    """Ground reward accumulated from entering ``src`` to entering ``dst``, float64."""
    steps: np.ndarray
    """Ground steps taken in ``src`` before leaving it, int64."""
    starts: np.ndarray
    """Abstract state of each episode's first observation, int64 (n_episodes,)."""
    episode_return: np.ndarray
    episode_length: np.ndarray
    episode_time: np.ndarray
    """Seconds since exploration began, at the end of each episode."""
    episode_terminated: np.ndarray
    """True where the episode ended by termination (the task's goal or failure), not by the time limit."""
    episode_end: np.ndarray = np.empty(0, dtype=np.int64)
    """Abstract state of each episode's last observation, int64 (n_episodes,): with ``episode_terminated``
    it says where the task ends, which a goal-free AMDP takes as its terminal abstract states. Empty in an
    exploration stored before it was recorded (:meth:`from_arrays`); :attr:`has_episode_ends` tells."""
    terminal: np.ndarray = np.empty(0, dtype=bool)
    """True on the row of the step that terminated an episode, bool (n_transitions,); that row's ``dst`` equals
    its ``src`` where the step stayed in one abstract state (no change of abstract state, so no abstract
    transition: :func:`~abshape_cli.abstraction.amdp.build_amdp` drops such rows). Empty in an exploration
    stored before it was recorded; :attr:`has_terminal_rows` tells."""

    @classmethod
    def from_arrays(cls, arrays) -> Exploration:
        """An exploration from its stored arrays (``transitions.npz``); one stored before ``episode_end`` was
        recorded loads with it empty."""
        return cls(**{k: arrays[k] for k in cls._fields if k in arrays})

    @property
    def has_episode_ends(self) -> bool:
        """True when ``episode_end`` holds one abstract state per episode."""
        return len(self.episode_end) == len(self.starts)

    @property
    def has_terminal_rows(self) -> bool:
        """True when ``terminal`` flags every row."""
        return len(self.terminal) == len(self.src)


@dataclass(frozen=True)
class CoverageStop:
    """Coverage-aware exploration: stop after an episode once the goal abstract states have been entered
    ``goal_visits`` times in all and the last ``patience`` episodes added fewer new abstract states than
    ``min_growth`` × the states seen before them."""

    goal: np.ndarray
    """Goal mask over the abstract states, bool (n_states,)."""
    goal_visits: int
    patience: int
    min_growth: float

    def done(self, goal_visits: int, seen_after: list[int]) -> bool:
        """``seen_after[i]``: abstract states seen by the end of episode i."""
        if goal_visits < self.goal_visits or len(seen_after) <= self.patience:
            return False
        before = seen_after[-1 - self.patience]
        return seen_after[-1] - before < self.min_growth * before


def explore(
    env: gym.Env,
    partition: StateAbstraction,
    explore_partition: StateAbstraction,
    *,
    episodes: int,
    epsilon: float,
    action_repeat: int,
    seed: int,
    on_episode: Callable[[int], None] | None = None,
    stop: CoverageStop | None = None,
) -> Exploration:
    """Run the least-count ε-greedy exploration policy for ``episodes`` episodes, or until ``stop`` says
    coverage is enough (then ``episodes`` is the cap)."""
    # Plain Python counts and generator: the choice runs every ground step at action_repeat 1, and on
    # three-element rows list operations are several times faster than numpy's.
    rng = random.Random(seed)
    n_actions = int(cast(gym.spaces.Discrete, env.action_space).n)
    counts = [[0] * n_actions for _ in range(explore_partition.n_states)]
    src, dst, reward, steps, terminal = [], [], [], [], []
    starts, ends, returns, lengths, times, terminated_flags = [], [], [], [], [], []
    z_of, e_of = partition.index, explore_partition.index  # hot loop: bind once
    seen = bytearray(partition.n_states)  # coverage, for the stop rule
    is_goal = bytes(stop.goal.astype(np.uint8)) if stop else bytes(partition.n_states)
    n_seen, goal_visits, seen_after = 0, 0, []
    t0 = time.perf_counter()
    obs, _ = env.reset(seed=seed)
    for episode in range(episodes):
        if episode:
            obs, _ = env.reset()
        z = z_of(obs)
        starts.append(z)
        if not seen[z]:
            seen[z], n_seen = 1, n_seen + 1
        acc_reward, acc_steps, ep_return, ep_length = 0.0, 0, 0.0, 0
        done = terminated = False
        while not done:
            row = counts[e_of(obs)]
            if rng.random() < epsilon:
                action = rng.randrange(n_actions)
            else:
                fewest = min(row)
                least = [a for a, c in enumerate(row) if c == fewest]
                action = least[0] if len(least) == 1 else rng.choice(least)  # ties at random
            row[action] += 1
            for _ in range(action_repeat):
                obs, r, terminated, truncated, _ = env.step(action)
                acc_reward += float(r)
                acc_steps += 1
                z_next = z_of(obs)
                changed = z_next != z
                if changed or terminated:
                    src.append(z)
                    dst.append(z_next)
                    reward.append(acc_reward)
                    steps.append(acc_steps)
                    terminal.append(terminated)
                    ep_return += acc_reward
                    ep_length += acc_steps
                    acc_reward, acc_steps = 0.0, 0
                if changed:
                    z = z_next
                    if not seen[z]:
                        seen[z], n_seen = 1, n_seen + 1
                    goal_visits += is_goal[z]
                if terminated or truncated:
                    done = True
                    break
        returns.append(ep_return + acc_reward)
        lengths.append(ep_length + acc_steps)
        times.append(time.perf_counter() - t0)
        terminated_flags.append(terminated)
        ends.append(z)  # z is the abstract state of the last observation
        seen_after.append(n_seen)
        if on_episode:
            on_episode(episode + 1)
        if stop and stop.done(goal_visits, seen_after):
            break
    return Exploration(
        src=np.array(src, dtype=np.int64), dst=np.array(dst, dtype=np.int64),
        reward=np.array(reward, dtype=np.float64), steps=np.array(steps, dtype=np.int64),
        starts=np.array(starts, dtype=np.int64), episode_return=np.array(returns, dtype=np.float64),
        episode_length=np.array(lengths, dtype=np.int64), episode_time=np.array(times, dtype=np.float64),
        episode_terminated=np.array(terminated_flags, dtype=bool), episode_end=np.array(ends, dtype=np.int64),
        terminal=np.array(terminal, dtype=bool),
    )


class RandomEpisodes(NamedTuple):
    """What the random episodes that measure the bounds cost: environment steps a shaped run spends before
    its exploration, which a comparison on the steps axis counts (:meth:`record` goes into the exploration's
    summary)."""

    returns: list[float]
    lengths: list[int]
    times: list[float]
    """Seconds since the first of them began, at the end of each."""

    def add(self, episode_return: float, length: int, t0: float) -> None:
        """One more episode, ended now (``t0``: when the first began, ``time.perf_counter()``)."""
        self.returns.append(episode_return)
        self.lengths.append(length)
        self.times.append(time.perf_counter() - t0)

    def record(self) -> dict:
        return {"observed_steps": int(sum(self.lengths)), "episode_return": self.returns,
                "episode_length": self.lengths, "episode_time": self.times}


def observed_range(env: gym.Env, *, episodes: int, seed: int) -> tuple[np.ndarray, np.ndarray, RandomEpisodes]:
    """The smallest and largest value of each observation dimension over ``episodes`` episodes of
    uniformly random actions (the bounds of a dimension the observation space leaves unbounded), and what
    those episodes cost."""
    env.action_space.seed(seed)
    obs, _ = env.reset(seed=seed)
    low = high = np.asarray(obs, dtype=np.float64)
    cost, t0 = RandomEpisodes([], [], []), time.perf_counter()
    for _ in range(episodes):
        done, ep_return, ep_length = False, 0.0, 0
        while not done:
            obs, reward, terminated, truncated, _ = env.step(env.action_space.sample())
            low, high = np.minimum(low, obs), np.maximum(high, obs)
            ep_return, ep_length = ep_return + float(reward), ep_length + 1
            done = terminated or truncated
        cost.add(ep_return, ep_length, t0)
        obs, _ = env.reset()
        low, high = np.minimum(low, obs), np.maximum(high, obs)
    return low, high, cost
