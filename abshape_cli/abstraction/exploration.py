"""UPSA's exploration phase (thesis §4.2.2, Algorithm 5): no ground learning, only observation.

In the current *exploration state* (a coarse partition) the agent takes the action it has chosen least
often there, ε-greedy, ties broken at random, and repeats it ``action_repeat`` ground steps (our reading
of Table 4.1's "Action Rep.", docs/readings.md). Every change of *abstract state* (the fine AMDP partition)
s̄ → s̄' is recorded with the ground reward accumulated since s̄ was entered and the number of steps, and
so is the step that terminates an episode, whether or not it changes the abstract state (flagged
``terminal``: an AMDP in which termination is an abstract action reads it).

It runs a fixed number of episodes (Table 4.1), or, given a :class:`CoverageStop` (ours, docs/upsa.md),
stops as soon as the goal abstract states have been entered often enough and the abstract states seen have
stopped growing, with the episode count as the budget's cap. Where the partition's bounds were measured
from the task (``explore.bounds`` observed or auto), the exploration's first episodes are the random
episodes that measured them (:func:`random_episodes`). Episodes are recorded as the environment played
them (:class:`GroundEpisode`) and read into abstract transitions once the partition is known
(:func:`abstract_transitions`).
"""

from __future__ import annotations

import random
import time
from collections.abc import Callable, Sequence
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
    ground_obs: np.ndarray = np.empty((0, 0))
    """Every episode's observations as the environment gave them, the episodes one after another, float64
    (Σ (length + 1), d): with ``ground_action`` and ``ground_reward`` what a learner can replay
    (:meth:`ground_episodes`). Empty in an exploration stored before it was recorded."""
    ground_action: np.ndarray = np.empty(0, dtype=np.int64)
    """The action of every ground step, int64 (Σ length,)."""
    ground_reward: np.ndarray = np.empty(0)
    """The ground reward of every ground step, float64 (Σ length,)."""

    @classmethod
    def from_arrays(cls, arrays) -> Exploration:
        """An exploration from its stored arrays (``transitions.npz``); one stored before ``episode_end`` was
        recorded loads with it empty."""
        return cls(**{k: arrays[k] for k in cls._fields if k in arrays})

    def entries(self, n_states: int) -> np.ndarray:
        """How often the exploration entered each abstract state, int64 (n_states,): the episodes that
        started in it and the abstract transitions into it (a terminating step's row that stayed in its
        state is no entry)."""
        moved = self.dst[self.dst != self.src]
        return np.bincount(self.starts, minlength=n_states) + np.bincount(moved, minlength=n_states)

    @property
    def has_episode_ends(self) -> bool:
        """True when ``episode_end`` holds one abstract state per episode."""
        return len(self.episode_end) == len(self.starts)

    @property
    def has_terminal_rows(self) -> bool:
        """True when ``terminal`` flags every row."""
        return len(self.terminal) == len(self.src)

    @property
    def has_ground_steps(self) -> bool:
        """True when the ground steps of every episode are recorded."""
        steps = int(self.episode_length.sum())
        return len(self.ground_action) == len(self.ground_reward) == steps == len(self.ground_obs) - len(self.starts)

    def ground_episodes(self) -> list[GroundEpisode]:
        """The episodes as the environment played them (needs :attr:`has_ground_steps`)."""
        if not self.has_ground_steps:
            raise ValueError("Expect an exploration with its ground steps recorded, actually: none")
        steps = np.r_[0, np.cumsum(self.episode_length)]
        return [GroundEpisode(self.ground_obs[a + k:b + k + 1], self.ground_action[a:b], self.ground_reward[a:b],
                              bool(terminated), float(seconds))
                for k, (a, b, terminated, seconds) in enumerate(zip(steps[:-1], steps[1:], self.episode_terminated,
                                                                      self.episode_time))]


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


class GroundEpisode(NamedTuple):
    """One episode as the environment played it: what an exploration records before it knows the partition
    (:func:`abstract_transitions` reads the abstract transitions from it)."""

    obs: np.ndarray
    """Every observation, the reset's first, float64 (length + 1, d)."""
    actions: np.ndarray
    """The action of each step, int64 (length,)."""
    rewards: np.ndarray
    """The ground reward of each step, float64 (length,)."""
    terminated: bool
    """True where the last step terminated the episode (the task's goal or failure), not the time limit."""
    seconds: float
    """Seconds since the exploration began, at the episode's end."""


def abstract_transitions(partition: StateAbstraction, episodes: Sequence[GroundEpisode]) -> Exploration:
    """The exploration's record of ``episodes`` in ``partition``'s abstract states: a row for every change of
    abstract state and for the step that terminates an episode, with the ground reward accumulated since
    the row's source state was entered (a difference of the episode's running sum: equal to summing the
    row's rewards up to rounding, about 1e-14 on Puddle World's and LunarLander's rewards, exact on
    integer ones) and the steps taken in it."""
    rows: dict[str, list] = {k: [] for k in ("src", "dst", "reward", "steps", "terminal", "starts", "ends")}
    indices = getattr(partition, "indices", None)  # a uniform partition's batch Z; any abstraction's one by one
    for episode in episodes:
        z = indices(episode.obs) if indices else np.array([partition.index(o) for o in episode.obs], dtype=np.int64)
        row = z[1:] != z[:-1]
        row[-1:] |= episode.terminated  # the terminating step is a row wherever it lands
        at = np.flatnonzero(row) + 1  # the steps (1-based) that end a row
        since = np.r_[0, at[:-1]]  # the step at which each row's source state was entered
        accumulated = np.r_[0.0, np.cumsum(episode.rewards)]
        rows["src"].append(z[at - 1])
        rows["dst"].append(z[at])
        rows["reward"].append(accumulated[at] - accumulated[since])
        rows["steps"].append(at - since)
        rows["terminal"].append((at == len(episode.rewards)) & episode.terminated)
        rows["starts"].append(z[:1])
        rows["ends"].append(z[-1:])
    joined = {k: np.concatenate(v) if v else np.zeros(0) for k, v in rows.items()}
    return Exploration(
        src=joined["src"].astype(np.int64), dst=joined["dst"].astype(np.int64),
        reward=joined["reward"].astype(np.float64), steps=joined["steps"].astype(np.int64),
        starts=joined["starts"].astype(np.int64),
        episode_return=np.array([e.rewards.sum() for e in episodes], dtype=np.float64),
        episode_length=np.array([len(e.rewards) for e in episodes], dtype=np.int64),
        episode_time=np.array([e.seconds for e in episodes], dtype=np.float64),
        episode_terminated=np.array([e.terminated for e in episodes], dtype=bool),
        episode_end=joined["ends"].astype(np.int64), terminal=joined["terminal"].astype(bool),
        ground_obs=np.concatenate([e.obs for e in episodes] or [np.empty((0, 0))]),
        ground_action=np.concatenate([e.actions for e in episodes] or [np.empty(0)]).astype(np.int64),
        ground_reward=np.concatenate([e.rewards for e in episodes] or [np.empty(0)]).astype(np.float64),
    )


def play_episode(env: gym.Env, choose: Callable[[np.ndarray], int], *, action_repeat: int, seed: int | None,
                 t0: float) -> GroundEpisode:
    """One episode on ``env`` (reset with ``seed``, or unseeded where None), each action ``choose(obs)``
    held for ``action_repeat`` steps; ``t0``: when the exploration began (``time.perf_counter()``)."""
    obs, _ = env.reset(seed=seed)
    observations, actions, rewards = [np.array(obs, dtype=np.float64)], [], []
    terminated = truncated = False
    while not (terminated or truncated):
        action = choose(obs)
        for _ in range(action_repeat):
            obs, r, terminated, truncated, _ = env.step(action)
            observations.append(np.array(obs, dtype=np.float64))
            actions.append(action)
            rewards.append(float(r))
            if terminated or truncated:
                break
    return GroundEpisode(np.stack(observations), np.array(actions, dtype=np.int64), np.array(rewards),
                         bool(terminated), time.perf_counter() - t0)


def random_episodes(env: gym.Env, *, episodes: int, seed: int, action_repeat: int = 1) -> list[GroundEpisode]:
    """``episodes`` episodes of uniformly random actions, each held for ``action_repeat`` steps (as the
    exploration holds its actions), the first reset with ``seed``: the exploration's first episodes under a
    rule that measures the partition's bounds (:func:`abshape_cli.abstraction.bounds.resolve_bounds`)."""
    n_actions = int(cast(gym.spaces.Discrete, env.action_space).n)
    rng = np.random.default_rng(seed)
    t0 = time.perf_counter()
    return [play_episode(env, lambda obs: int(rng.integers(n_actions)), action_repeat=action_repeat,
                         seed=None if episode else seed, t0=t0) for episode in range(episodes)]


def explore(
    env: gym.Env,
    partition: StateAbstraction,
    explore_partition: StateAbstraction,
    *,
    episodes: int,
    epsilon: float,
    action_repeat: int,
    seed: int,
    first: Sequence[GroundEpisode] = (),
    on_episode: Callable[[int], None] | None = None,
    stop: CoverageStop | None = None,
) -> Exploration:
    """Run the least-count ε-greedy exploration policy until ``episodes`` episodes are done, or until
    ``stop`` says coverage is enough (then ``episodes`` is the cap). ``first``: at most ``episodes``
    episodes already played on ``env`` with the same ``action_repeat`` (the random episodes that measured
    the bounds), the exploration's first: they count among the ``episodes``, their actions among the
    least-count choices, and ``env`` goes on from them unseeded."""
    if len(first) > episodes:
        raise ValueError(f"Expect at most {episodes} first episodes, actually: {len(first)}")
    # Plain Python counts and generator: the choice runs every ground step at action_repeat 1, and on
    # three-element rows list operations are several times faster than numpy's.
    rng = random.Random(seed)
    n_actions = int(cast(gym.spaces.Discrete, env.action_space).n)
    counts = [[0] * n_actions for _ in range(explore_partition.n_states)]
    e_of = explore_partition.index  # hot loop: bind once
    for episode in first:  # each held action was one choice, at the first of its steps
        for obs, action in zip(episode.obs[:-1:action_repeat], episode.actions[::action_repeat]):
            counts[e_of(obs)][int(action)] += 1

    def least_count(obs) -> int:
        row = counts[e_of(obs)]
        if rng.random() < epsilon:
            action = rng.randrange(n_actions)
        else:
            fewest = min(row)
            least = [a for a, c in enumerate(row) if c == fewest]
            action = least[0] if len(least) == 1 else rng.choice(least)  # ties at random
        row[action] += 1
        return action

    # coverage, for the stop rule: abstract states seen, entries into a goal, states seen after each episode
    seen = np.zeros(partition.n_states, dtype=bool)
    goal_visits, seen_after = 0, []

    def cover(episode: GroundEpisode) -> None:
        nonlocal goal_visits
        if stop:
            rows = abstract_transitions(partition, [episode])
            seen[rows.starts] = seen[rows.dst] = True
            goal_visits += int(stop.goal[rows.dst[rows.src != rows.dst]].sum())
            seen_after.append(int(seen.sum()))

    for episode in first:
        cover(episode)
    played = list(first)
    t0 = time.perf_counter() - (played[-1].seconds if played else 0.0)  # one clock from the first episode
    while len(played) < episodes and not (stop and played and stop.done(goal_visits, seen_after)):
        played.append(play_episode(env, least_count, action_repeat=action_repeat, seed=None if played else seed,
                                   t0=t0))
        cover(played[-1])
        if on_episode:
            on_episode(len(played))
    return abstract_transitions(partition, played)


class RandomEpisodes(NamedTuple):
    """What the random episodes that measure the unbounded sides of a ``declared`` box cost (:func:`observed_range`;
    they are not the exploration's): environment steps a shaped run spends before its exploration, which a
    comparison on the steps axis counts (:meth:`record` goes into the exploration's summary)."""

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
