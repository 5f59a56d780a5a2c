"""Value iteration on a deterministic AMDP (thesis §4.3), vectorised over the edge list.

V(s̄) = max_{s̄' ∈ A(s̄)} R(s̄, s̄') + γ·V(s̄'), with goal states fixed at V = 0.

Values start at −∞ outside the goals, so after sweep k each value is the best return over paths of at
most k abstract transitions; values only rise. A sweep therefore only needs the edges *into* states
whose value rose in the previous sweep: with the edges indexed by successor, each sweep gathers those
edges, takes r + γ·V(s̄') and a segmented max per source (``np.maximum.reduceat``), and keeps the sources
that rose by more than ``tol``. No loop over states, and a sweep costs the size of the changing frontier,
not of the AMDP (docs/benchmarks.md has the timings).

A state with no path to a goal keeps −∞ and then gets a value by rule, never the goal's 0 (docs/readings.md):

- *seen in exploration but no way to a goal* (a dead end, or a trap): the worst finite value, so it
  looks no better than the worst state that can reach a goal;
- *never seen in exploration*: ``unseen="zero"`` is the thesis's rule (§4.3: value 0, and such a state
  with no observed exit is fixed at 0 like a goal when re-solving); ``unseen="worst"`` treats it like a
  dead end, which learned far better on Mountain Car (docs/readings.md: unseen states);
  ``unseen="nearest"`` (ours, docs/upsa.md) gives it the value of the nearest state in the partition's
  grid that has one (seen, or reaching a goal) (:func:`fill_nearest`); ``unseen="best"`` (ours) the best
  value any of those has, an optimist's guess: where exploration could not go is worth what its best
  state is (CartPole: the states a balancing learner drifts to, which random play never reaches).

In an END-state AMDP a state that exploration saw only as the place an episode ended (:attr:`AMDP.ended`,
never entered otherwise: the terminating step leads to END) is no unseen state: the task has been there,
and its neighbours' values are the best guess of what it is worth. It takes the value of the nearest
state in the grid that reaches a goal (ours, docs/upsa.md), so that where episodes end at the goal
(Puddle World's corner) Φ stays near 0 instead of dropping to the worst value at the goal's edge. The
unseen rule then counts it as seen.
"""

from __future__ import annotations

import time
from typing import NamedTuple, cast

import numpy as np
from scipy import ndimage

from abshape_cli.abstraction.amdp import AMDP
from abshape_cli.config import UNSEEN_RULES


class VIResult(NamedTuple):
    values: np.ndarray
    """V over the partition's abstract states, float64 (:attr:`AMDP.abstract_states`,), after the rules above:
    every entry finite. An END state's value is 0 and is left out."""
    reaches_goal: np.ndarray
    """bool (abstract_states,): the state has a path to a goal in the AMDP (its value is not a rule's)."""
    iterations: int
    residual: float
    """The largest rise of a finite value in the last sweep that changed anything."""
    seconds: float
    worst: float
    """The worst finite value, given to dead ends (and to unseen states under ``unseen="worst"``)."""


def value_iteration(amdp: AMDP, gamma: float, *, tol: float = 1e-6, max_iterations: int = 100_000,
                    unseen: str = "worst", grid: tuple[int, ...] | None = None) -> VIResult:
    """Solve ``amdp``; ``grid`` is the partition's bins per dimension, which ``unseen="nearest"`` and an
    END-state AMDP's states seen only where episodes ended need."""
    if unseen not in UNSEEN_RULES:
        raise ValueError(f"Expect unseen in {UNSEEN_RULES}, actually: {unseen!r}")
    n, k = amdp.n_states, amdp.abstract_states
    ended_only = amdp.ended & ~amdp.seen  # seen only where episodes ended: no unseen state (module docstring)
    ended_only[k:] = False  # an END state is no abstract state
    if (unseen == "nearest" or ended_only.any()) and (grid is None or int(np.prod(grid)) != k):
        raise ValueError(f"Expect a grid of {k} states for unseen='nearest' or for the states seen only where "
                         f"episodes ended, actually: {grid}")
    if not 0.0 < gamma <= 1.0:
        raise ValueError(f"Expect 0 < gamma <= 1, actually: {gamma}")
    t0 = time.perf_counter()
    fixed = amdp.goal.copy()
    if unseen == "zero":
        has_exit = np.zeros(n, dtype=bool)
        has_exit[amdp.src] = True
        fixed |= ~amdp.seen & ~has_exit & ~ended_only
    keep = ~fixed[amdp.src]  # fixed states absorb: their own exits play no part
    by_successor = np.argsort(amdp.dst[keep], kind="stable")
    src, dst, reward = (a[keep][by_successor] for a in (amdp.src, amdp.dst, amdp.reward))
    first_in = np.searchsorted(dst, np.arange(n + 1))  # edges into s̄' are first_in[s̄'] : first_in[s̄' + 1]

    values = np.full(n, -np.inf)
    values[fixed] = 0.0
    rose = np.flatnonzero(fixed)
    iterations, residual = 0, 0.0
    while len(rose) and iterations < max_iterations:
        # the edges into the states that rose, as one index array (concatenated ranges)
        counts = first_in[rose + 1] - first_in[rose]
        total = int(counts.sum())
        if total == 0:
            break
        iterations += 1
        edges = np.repeat(first_in[rose] - np.cumsum(counts) + counts, counts) + np.arange(total)
        edges = edges[np.argsort(src[edges], kind="stable")]
        sorted_src = src[edges]
        first = np.flatnonzero(np.r_[True, sorted_src[1:] != sorted_src[:-1]])  # each source's first edge
        sources = sorted_src[first]
        # Bellman backup over those edges: max of R(s̄, s̄') + γ·V(s̄') per source
        best = np.maximum.reduceat(reward[edges] + gamma * values[dst[edges]], first)
        old = values[sources]
        improved = best > old + tol
        rose = sources[improved]
        rise = best[improved] - old[improved]
        residual = float(np.max(rise[np.isfinite(rise)], initial=0.0))  # a first value, from −∞, is no residual
        values[rose] = best[improved]

    reaches_goal = np.isfinite(values)
    finite = values[reaches_goal & ~fixed]
    worst = float(finite.min()) if len(finite) else 0.0
    values[~reaches_goal] = worst
    to_goal = (reaches_goal & ~(fixed & ~amdp.goal))[:k]  # reaching a goal, not fixed at 0 by unseen="zero"
    values, reaches_goal, seen = values[:k], reaches_goal[:k], amdp.abstract_seen  # END's 0 is no state's value
    ended_only = ended_only[:k] & ~reaches_goal  # a revision may have given it exits of its own
    if ended_only.any() and to_goal.any():
        grid = cast(tuple[int, ...], grid)
        values = np.where(ended_only, fill_nearest(values, to_goal, grid), values)
        seen = seen | ended_only
    if unseen == "zero":
        values[~seen & ~reaches_goal] = 0.0
    elif unseen == "nearest" and grid is not None:
        values = fill_nearest(values, seen | reaches_goal, grid)
    elif unseen == "best" and (seen | reaches_goal).any():
        values[~seen & ~reaches_goal] = values[seen | reaches_goal].max()
    return VIResult(values=values, reaches_goal=reaches_goal, iterations=iterations, residual=residual,
                    seconds=time.perf_counter() - t0, worst=worst)


def fill_nearest(values: np.ndarray, known: np.ndarray, grid: tuple[int, ...]) -> np.ndarray:
    """``values`` with each state outside ``known`` given the value of the known state nearest to it in the
    partition's grid (row-major, ``grid`` bins per dimension; Euclidean distance in bins, one exact
    distance transform; of equally near states one is taken).

    Example:
        >>> fill_nearest(np.array([-4.0, 0.0, 0.0, 0.0, 0.0, -2.0]), np.array([1, 0, 0, 0, 0, 1], dtype=bool),
        ...              (6,)).tolist()
        [-4.0, -4.0, -4.0, -2.0, -2.0, -2.0]
    """
    if not known.any():
        return values.copy()
    nearest = ndimage.distance_transform_edt(~known.reshape(grid), return_distances=False, return_indices=True)
    return values.reshape(grid)[tuple(nearest)].ravel()
