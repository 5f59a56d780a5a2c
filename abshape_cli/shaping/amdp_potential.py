"""UPSA's potential: Φ(s) = V(Z(s)) from a solved AMDP, revised as the learner finds new transitions."""

from __future__ import annotations

import numpy as np

from abshape_cli.abstraction.amdp import AMDP, extend
from abshape_cli.abstraction.partition import StateAbstraction
from abshape_cli.abstraction.value_iteration import value_iteration
from abshape_cli.errors import AbshapeError


class AMDPPotential:
    """Φ from a solved AMDP over a uniform partition: UPSA's potential (thesis §4.3).

    With ``revise=True`` every abstract transition the learner makes that the AMDP lacks is added to it,
    and the AMDP is re-solved at the end of the episode: the thesis's re-solve on meeting an unseen
    abstract state (§4.3), applied to every new transition (its future work, §6.4.1). A new transition's
    reward is the ground reward accumulated over it (``mean-return``) or −1 (``step-penalty``). In an
    END-state AMDP the learner's terminating step is the move into END, and the abstract state its
    observation fell in joins :attr:`AMDP.ended` as exploration's do.

    Φ(s) = clip(``scale``·(V(Z(s)) + ``offset``), ``bounds``): scale 1, offset 0 and no bounds are the
    thesis's potential; :func:`potential_scale`, :func:`potential_offset` and :func:`potential_clip` give
    those of a rule. Offset and bounds are fixed when the potential is made and kept through the revisions.
    With ``interpolate`` (ours) Φ at a ground state is interpolated multilinearly between the values of the
    abstract states whose centres surround it (:meth:`UniformPartition.corners`), so that it changes
    within an abstract state instead of jumping at its boundary.
    """

    def __init__(self, partition: StateAbstraction, amdp: AMDP, values: np.ndarray, *, gamma: float,
                 reward_mode: str, unseen: str, tol: float, revise: bool, scale: float = 1.0,
                 offset: float = 0.0, bounds: tuple[float, float] | None = None, interpolate: bool = False):
        self._corners = getattr(partition, "corners", None) if interpolate else None
        if interpolate and self._corners is None:
            raise AbshapeError("shaping.interpolate needs a uniform partition (its abstract states' centres)")
        self.partition, self.amdp, self.scale, self.offset, self.bounds = partition, amdp, scale, offset, bounds
        self._set_potential(values)
        self.gamma, self.reward_mode, self.unseen, self.tol, self.revise = gamma, reward_mode, unseen, tol, revise
        self.grid: tuple[int, ...] | None = getattr(partition, "bins", None)  # unseen="nearest" fills over it
        self._known = set(zip(amdp.src.tolist(), amdp.dst.tolist()))
        self._pending: dict[tuple[int, int], float] = {}
        # the states whose value a learner's episode ending there cannot change: seen, or already ended in
        self._seen_or_ended = set(np.flatnonzero(amdp.seen | amdp.ended).tolist())
        self._pending_ended: set[int] = set()
        self.revisions = 0

    def _set_potential(self, values: np.ndarray) -> None:
        """Φ from V: ``values`` a list (its indexing is faster than numpy scalar indexing), ``_array`` the same
        as an array, for the interpolation's lookups."""
        phi = self.scale * (values + self.offset)
        phi = phi if self.bounds is None else np.clip(phi, *self.bounds)
        self._array, self.values = phi, phi.tolist()

    def abstract_state(self, obs) -> int:
        return self.partition.index(obs)

    def summary(self) -> dict:
        """What the revision did over a training run, for the stage's summary."""
        return {"revisions": self.revisions, "abstract_transitions_after": int(len(self.amdp.src)),
                "potential_scale": self.scale, "potential_offset": self.offset,
                "potential_bounds": None if self.bounds is None else list(self.bounds)}

    def value(self, z: int) -> float:
        return self.values[z]

    def value_at(self, obs, z: int) -> float:
        """Φ at the ground state ``obs`` (in abstract state ``z``): V(z), or interpolated (``interpolate``)."""
        if self._corners is None:
            return self.values[z]
        index, weight = self._corners(obs)
        return float(weight @ self._array[index])

    def along(self, observations) -> np.ndarray:
        """Φ at each of some ground ``observations`` (an episode's, a replay batch's), as the shaping wrapper
        reads it; vectorised over a partition with :meth:`~UniformPartition.indices` when not interpolated."""
        indices = getattr(self.partition, "indices", None)
        if self._corners is None and indices is not None:
            return self._array[indices(np.asarray(observations))]
        return np.array([self.value_at(obs, self.abstract_state(obs)) for obs in observations])

    def observe(self, z: int, z_next: int, reward: float, steps: int, terminated: bool) -> None:
        if terminated and self.amdp.end:  # the task ended: in an END-state AMDP that is the move into END
            if self.revise and z_next not in self._seen_or_ended:
                self._pending_ended.add(z_next)
            z_next = self.amdp.n_states - 1
        if self.revise and z_next != z and (z, z_next) not in self._known:
            self._pending.setdefault((z, z_next), reward if self.reward_mode == "mean-return" else -1.0)

    def end_episode(self) -> None:
        if not self._pending and not self._pending_ended:
            return
        pairs = np.array(list(self._pending), dtype=np.int64).reshape(-1, 2)
        self.amdp = extend(self.amdp, pairs[:, 0], pairs[:, 1], np.array(list(self._pending.values())),
                           ended_states=np.array(sorted(self._pending_ended), dtype=np.int64))
        self._known.update(self._pending)
        self._seen_or_ended.update(self._pending_ended)
        self._pending.clear()
        self._pending_ended.clear()
        solved = value_iteration(self.amdp, self.gamma, tol=self.tol, unseen=self.unseen, grid=self.grid)
        self._set_potential(solved.values)
        self.revisions += 1


def potential_scale(amdp: AMDP, rule: str) -> float:
    """The factor c of Φ = c·V under ``shaping.scale = rule``: 1 for ``value`` (the thesis); for ``auto``
    the ground reward one unit of the AMDP's reward stands for (:attr:`AMDP.reward_unit`), so that Φ
    estimates ground returns (docs/upsa.md: Φ is the shaped learner's initial Q, Wiewiora 2003)."""
    if rule == "value":
        return 1.0
    if not np.isfinite(amdp.reward_unit):
        raise AbshapeError("this AMDP was stored before its reward unit was recorded, which shaping.scale=auto "
                           "needs; rebuild it (train without --amdp/--solve, or build-amdp --force)")
    return amdp.reward_unit


def potential_offset(values: np.ndarray, episode_end: np.ndarray, episode_terminated: np.ndarray, rule: str) -> float:
    """The offset b of Φ = c·(V + b) under ``shaping.offset = rule`` (in V's units): 0 for ``none`` (the
    thesis); for ``terminal`` minus the mean of V over the abstract states in which exploration episodes
    terminated (one term per terminated episode), 0 where none terminated (ours).

    Why (PBRS, Ng et al. 1999): the shaping is F = γΦ(s') − Φ(s) with Φ(s') = 0 when s' is terminal, so the
    step that ends an episode pays −Φ(s), and Φ should be about 0 where the task ends. A solved AMDP whose
    goal is where the task terminates (Mountain Car, Puddle World, a goal-free AMDP) already has V = 0
    there, and b is 0 or nearly. Where the goal is not where the task ends (Catcher's goal is the paddle
    under the fruit, its episodes end when the lives run out) V is negative at the end, and the last step
    pays the learner +|V|: a bonus for ending, dwarfing the game's own penalty. Shifting by b removes it.

    The shift keeps the optimal policy: on every step that does not end the episode it adds −(1 − γ)·c·b,
    on the step that ends it −c·b, and from any state these sum, discounted, to −c·b whichever way and
    whenever the episode ends (and in the limit for one that never ends, γ < 1) — a constant, like any
    potential with Φ(terminal) = 0. With γ = 1 the non-ending steps add nothing and only ending pays −c·b,
    so the shift then favours or disfavours ending; the thesis's domains and our defaults have γ < 1.
    What it changes is learning: the shaped learner is an unshaped one whose Q starts at Φ (Wiewiora
    2003), and the shift moves that start to agree with the 0 that terminal states have in every update.

    Example:
        >>> ends, terminated = np.array([2, 2, 0]), np.array([True, True, False])
        >>> potential_offset(np.array([-5.0, -2.0, -9.0]), ends, terminated, "terminal")
        9.0
    """
    if rule == "none":
        return 0.0
    if rule != "terminal":
        raise ValueError(f"Expect rule in ('none', 'terminal'), actually: {rule!r}")
    episode_end, episode_terminated = np.asarray(episode_end), np.asarray(episode_terminated, dtype=bool)
    if len(episode_end) != len(episode_terminated):
        raise AbshapeError("this exploration was stored before the abstract state of each episode's end was "
                           "recorded, which shaping.offset=terminal needs; re-explore (explore --force)")
    ends = episode_end[episode_terminated]
    return float(-np.asarray(values)[ends].mean()) if len(ends) else 0.0


def shaping_differences(phi: list[np.ndarray], terminated: list[bool], gamma: float) -> list[np.ndarray]:
    """Each episode's γΦ(s') − Φ(s) a step (``phi``: Φ at its observations; Φ = 0 after a step that
    ``terminated`` it, as the shaping gives it)."""
    differences = []
    for values, end in zip(phi, terminated):
        following = np.array(values[1:], dtype=np.float64)
        if end and len(following):
            following[-1] = 0.0
        differences.append(gamma * following - values[:-1])
    return differences


def loudness(phi: list[np.ndarray], terminated: list[bool], rewards: list[np.ndarray],
             gamma: float) -> tuple[float, float]:
    """The root mean squares of Φ's step differences (:func:`shaping_differences`) and of the task's rewards
    over some episodes (``phi``: Φ at each episode's observations, one more than its ``rewards``): how loud
    the shaping is against the rewards.

    Example:
        >>> loudness([np.array([0.0, 4.0, 8.0])], [False], [np.array([1.0, 1.0])], 1.0)
        (4.0, 1.0)
    """
    shaping_rms, reward_rms = (float(np.sqrt(np.mean(np.square(np.concatenate(x))))) if x else 0.0
                               for x in (shaping_differences(phi, terminated, gamma), rewards))
    return shaping_rms, reward_rms


def loudness_factor(phi: list[np.ndarray], terminated: list[bool], rewards: list[np.ndarray], gamma: float,
                    cap: float) -> float:
    """The factor f ≤ 1 that brings Φ's step differences down to at most ``cap`` times the task's rewards,
    both measured by :func:`loudness`. 1 where ``cap`` is 0 (no cap) or the episodes paid no reward (nothing
    to measure against: a sparse task whose exploration never reached a reward keeps its potential).

    Why (ours): the shaped learner must learn Q − Φ, and a network fits jumps of Φ at abstract states'
    boundaries only approximately; where those jumps are many times the rewards (CartPole: about 4 to 9
    times its reward of 1 per step) the error can exceed the gaps between actions' values that the rewards
    create. Any positive multiple of a potential is a potential, so the cap keeps policy invariance.

    Example:
        >>> loudness_factor([np.array([0.0, 4.0, 8.0])], [False], [np.array([1.0, 1.0])], 1.0, 1.0)
        0.25
    """
    shaping_rms, reward_rms = loudness(phi, terminated, rewards, gamma)
    if cap == 0 or reward_rms == 0 or shaping_rms <= cap * reward_rms:
        return 1.0
    return cap * reward_rms / shaping_rms


def potential_clip(episode_return: np.ndarray, rule: str) -> tuple[float, float] | None:
    """The range Φ is clipped to under ``shaping.clip = rule``: None for ``none`` (the thesis); for
    ``returns`` (ours) from the smallest to the largest episode return the exploration observed, widened to
    include 0 (the potential of the states where the task ends).

    Why: Φ is the shaped learner's effective initial Q (Wiewiora 2003) and no return the task pays lies
    outside what its episodes pay, so a Φ beyond that range is an initial Q the learner must unlearn. It
    arises where the AMDP's rewards are mean ground rewards: V takes the best successor of every abstract
    state, so two abstract states whose mean rewards into each other sum to more than 0 form a cycle worth
    r/(1 − γ), though no ground policy can earn it (LunarLander-v3, whose rewards are themselves a
    potential's differences: V up to 2 562 on seed 100, episodes around −200). Clipping is a potential like
    any other, so policy invariance holds. Exploration returns are the random-like policy's, so the upper
    end is low for tasks a learner masters (CartPole: about 50 against 500): states better than any the
    exploration saw share the top value.

    Example:
        >>> potential_clip(np.array([-200.0, -120.0, -180.0]), "returns")
        (-200.0, 0.0)
    """
    if rule == "none":
        return None
    if rule != "returns":
        raise ValueError(f"Expect rule in ('none', 'returns'), actually: {rule!r}")
    returns = np.asarray(episode_return, dtype=np.float64)
    if not len(returns):
        return None
    return float(min(returns.min(), 0.0)), float(max(returns.max(), 0.0))
