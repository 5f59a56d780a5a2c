"""The abstract MDP built from observed abstract transitions (thesis §4.2.3–4.2.5).

A(s̄) = {s̄' : s̄ → s̄' was observed}; P is deterministic; the reward of an abstract transition is either
a step penalty of −1 (Puddle World, Catcher) or the mean ground reward accumulated over it (Mountain
Car, §4.6.4). Goal states are given by a mask (a predicate on abstract-state centres, §4.2.4), or, in a
goal-free AMDP (ours), are the abstract states in which the task terminated (:func:`terminal_states`), or
are one added END state that the task's terminating steps lead to (:func:`end_state_amdp`).
The AMDP is stored as an edge list sorted by source: ``src``, ``dst``, ``reward``.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from abshape_cli.config import REWARD_MODES


@dataclass(frozen=True)
class AMDP:
    n_states: int
    src: np.ndarray
    """Source abstract state of each abstract action, int64, sorted ascending."""
    dst: np.ndarray
    """Successor abstract state s̄' (the abstract action *is* its successor)."""
    reward: np.ndarray
    """R(s̄, s̄'), float64."""
    goal: np.ndarray
    """Goal mask, bool (n_states,): goals absorb with V = 0."""
    seen: np.ndarray
    """Abstract states observed during exploration (as a start, a source or a successor)."""
    reward_unit: float = 1.0
    """The ground reward one unit of ``reward`` stands for: 1 where the rewards are ground rewards
    (``mean-return``, Chapter 3's AMDPs), the mean |ground reward| accumulated over an observed abstract
    transition for a ``step-penalty`` AMDP; nan in an AMDP stored before it was recorded. ``shaping.scale
    = auto`` multiplies V by it (docs/upsa.md)."""
    end: bool = False
    """True when the last state (index ``n_states − 1``) is the END state of :func:`end_state_amdp`, not an
    abstract state of the partition: the partition's states are the first :attr:`abstract_states`."""
    ended: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    """In an END-state AMDP, the abstract states that a terminating step's observation fell in, bool
    (n_states,); none where not given. Such a state is not entered (the step leads to END), so where nothing else
    entered it, it is seen only as the place an episode ended; value iteration values it from its
    neighbours (:func:`~abshape_cli.abstraction.value_iteration.value_iteration`)."""

    def __post_init__(self) -> None:
        if not len(self.ended):  # none given: a mask of none, so that every AMDP has one of n_states
            object.__setattr__(self, "ended", np.zeros(self.n_states, dtype=bool))

    @property
    def abstract_states(self) -> int:
        """The partition's abstract states: ``n_states`` less the END state, if there is one."""
        return self.n_states - self.end

    @property
    def abstract_seen(self) -> np.ndarray:
        """``seen`` over the partition's abstract states (an END state left out)."""
        return self.seen[:self.abstract_states]

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {"n_states": np.array(self.n_states), "src": self.src, "dst": self.dst,
                "reward": self.reward, "goal": self.goal, "seen": self.seen, "reward_unit": np.array(self.reward_unit),
                "end": np.array(self.end), "ended": self.ended}

    @classmethod
    def from_arrays(cls, arrays) -> AMDP:
        unit = float(arrays["reward_unit"]) if "reward_unit" in arrays else float("nan")
        return cls(n_states=int(arrays["n_states"]), src=arrays["src"], dst=arrays["dst"],
                   reward=arrays["reward"], goal=arrays["goal"], seen=arrays["seen"], reward_unit=unit,
                   end="end" in arrays and bool(arrays["end"]),
                   ended=arrays["ended"] if "ended" in arrays else np.zeros(0, dtype=bool))


def build_amdp(
    n_states: int, src: np.ndarray, dst: np.ndarray, reward: np.ndarray, starts: np.ndarray,
    goal: np.ndarray, reward_mode: str,
) -> AMDP:
    """Aggregate observed transitions (one row per occurrence) into the AMDP's edges. A row whose step stayed
    in one abstract state (an exploration records the step that terminates an episode wherever it lands)
    is no abstract transition and is left out."""
    if reward_mode not in REWARD_MODES:
        raise ValueError(f"Expect reward_mode in {REWARD_MODES}, actually: {reward_mode!r}")
    moved = src != dst
    src, dst, reward = src[moved], dst[moved], reward[moved]
    keys, inverse = np.unique(src * n_states + dst, return_inverse=True)
    if reward_mode == "mean-return":
        edge_reward = np.bincount(inverse, weights=reward, minlength=len(keys)) / np.bincount(inverse)
        unit = 1.0
    else:
        edge_reward = np.full(len(keys), -1.0)
        # each abstract step costs 1 unit; in ground reward it cost this much, on average over the observed steps
        unit = float(np.abs(reward).mean()) if len(reward) else 1.0
    seen = np.zeros(n_states, dtype=bool)
    seen[src] = seen[dst] = seen[starts] = True
    # np.unique sorts the keys, so the edges come out sorted by source
    return AMDP(n_states=n_states, src=keys // n_states, dst=keys % n_states, reward=edge_reward,
                goal=np.asarray(goal, dtype=bool), seen=seen, reward_unit=unit)


def terminal_states(n_states: int, episode_end: np.ndarray, episode_terminated: np.ndarray,
                    entries: np.ndarray | None = None, min_share: float = 0.0) -> np.ndarray:
    """A goal-free AMDP's terminal states (ours): the abstract states in which an exploration episode
    *terminated*, bool (n_states,). An episode cut by the time limit ends nowhere in particular, so its
    last abstract state is not terminal. With ``min_share`` > 0 a state is terminal only where at least
    that share of its ``entries`` (the times the exploration entered it, int (n_states,)) ended in an
    episode terminating there. Given to :func:`build_amdp` as its goal mask, with
    ``mean-return`` rewards: V(s̄) is then the best return of the task's own rewards from s̄ to where the
    task ends. Where termination is the goal (Mountain Car, Acrobot, Puddle World) the terminal states are
    the goal's; where it is failure and the rewards are positive (CartPole's +1 a step), V ≥ 0 rises with
    the reward collected before the end, so the terminal states, fixed at 0, are the lowest, not an
    attractor. A step penalty would make them the highest, which :meth:`AMDPConfig.require_goal` refuses.

    Example:
        >>> terminal_states(4, np.array([3, 1, 3]), np.array([True, False, True])).tolist()
        [False, False, False, True]
        >>> terminal_states(4, np.array([3, 2]), np.array([True, True]), np.array([1, 0, 4, 1]), 0.5).tolist()
        [False, False, False, True]
    """
    episode_end, episode_terminated = np.asarray(episode_end), np.asarray(episode_terminated, dtype=bool)
    if len(episode_end) != len(episode_terminated):
        raise ValueError(f"Expect one end per episode, actually: {len(episode_end)} ends, "
                         f"{len(episode_terminated)} episodes")
    ended = np.bincount(episode_end[episode_terminated], minlength=n_states)
    if min_share <= 0:
        return ended > 0
    if entries is None or len(entries) != n_states:
        raise ValueError(f"Expect the entries into each of the {n_states} abstract states with min_share > 0")
    return (ended > 0) & (ended >= min_share * np.asarray(entries))


def end_state_amdp(n_states: int, src: np.ndarray, dst: np.ndarray, reward: np.ndarray, terminal: np.ndarray,
                   starts: np.ndarray) -> AMDP:
    """A goal-free AMDP in which termination is an abstract action (ours, docs/upsa.md): the ``n_states``
    abstract states and one END state (index ``n_states``), absorbing with V = 0, the only goal. Every step
    that terminated an exploration episode (``terminal``) is an abstract transition from the abstract state
    it was taken in to END, with the ground reward accumulated in that state up to and including the step;
    the state the terminal observation fell in is not entered, and is recorded in :attr:`AMDP.ended`.
    Rewards are the task's own (``mean-return``).

    Unlike :func:`terminal_states` no abstract state is fixed at 0: a state where episodes sometimes end
    keeps the value of its other exits, and ending is worth what the terminating step paid (a lost life, a
    crash, a landing), so that where returns are negative the states where the task ends are not Φ's top.

    Example:
        >>> a = end_state_amdp(2, np.array([0, 1]), np.array([1, 1]), np.array([-1.0, -5.0]),
        ...                    np.array([False, True]), np.array([0]))
        >>> a.n_states, a.dst.tolist(), a.reward.tolist(), a.goal.tolist()
        (3, [1, 2], [-1.0, -5.0], [False, False, True])
    """
    goal = np.zeros(n_states + 1, dtype=bool)
    goal[n_states] = True
    terminal = np.asarray(terminal, dtype=bool)
    ended = np.zeros(n_states + 1, dtype=bool)
    ended[np.asarray(dst)[terminal]] = True
    successor = np.where(terminal, n_states, dst)
    return replace(build_amdp(n_states + 1, src, successor, reward, starts, goal, "mean-return"), end=True,
                   ended=ended)


def extend(amdp: AMDP, src: np.ndarray, dst: np.ndarray, reward: np.ndarray,
           ended_states: np.ndarray | None = None) -> AMDP:
    """The AMDP with new abstract transitions added (§4.3's re-solve, §6.4.1's revision), and the abstract
    states ``ended_states`` (indices: where a learner's episode ended, in an END-state AMDP) added to
    :attr:`AMDP.ended`.

    Transitions already present keep their reward; a new one takes the reward given for it. ``seen``
    stays as exploration left it: it says which states exploration saw, and the unseen rule reads it."""
    old = amdp.src * amdp.n_states + amdp.dst
    new = np.asarray(src) * amdp.n_states + np.asarray(dst)
    keys, first = np.unique(np.concatenate([old, new]), return_index=True)
    rewards = np.concatenate([amdp.reward, np.asarray(reward, dtype=np.float64)])[first]
    mask = amdp.ended.copy()
    if ended_states is not None:
        mask[np.asarray(ended_states, dtype=np.int64)] = True
    return replace(amdp, src=keys // amdp.n_states, dst=keys % amdp.n_states, reward=rewards, ended=mask)


def coverage(amdp: AMDP) -> dict:
    """How much of the abstract state space exploration saw: report it with every AMDP (docs/readings.md).
    An END state counts among the goal states, not among the abstract states."""
    has_exit = np.zeros(amdp.n_states, dtype=bool)
    has_exit[amdp.src] = True
    reached_goals = amdp.goal & amdp.seen
    seen = amdp.abstract_seen
    return {
        "abstract_states": amdp.abstract_states,
        "states_seen": int(seen.sum()),
        "fraction_seen": float(seen.mean()),
        "abstract_transitions": int(len(amdp.src)),
        "goal_states": int(amdp.goal.sum()),
        "goal_states_reached": int(reached_goals.sum()),
        "dead_ends": int((amdp.seen & ~has_exit & ~amdp.goal).sum()),
        "reward_unit": amdp.reward_unit,
        **({"end_state": True, "terminating_transitions": int((amdp.dst == amdp.n_states - 1).sum()),
            "states_seen_only_where_episodes_ended": int((amdp.ended[:amdp.abstract_states] & ~seen).sum())}
           if amdp.end else {}),
    }
