"""Value iteration on a deterministic AMDP (thesis §4.3), vectorised over the edge list.

V(s̄) = max_{s̄' ∈ A(s̄)} R(s̄, s̄') + γ·V(s̄'), with goal states fixed at V = 0.

Each sweep is three numpy calls over the edges (gather V at the successors, multiply-add, a segmented
max per source with ``np.maximum.reduceat``): no loop over states. Values start at −∞ outside the goals,
so sweep k holds the best return over paths of at most k abstract transitions; the iteration is
monotone and stops when no value rises by more than ``tol``. A state with no path to a goal keeps −∞
and then gets a value by rule, never the goal's 0 (SPEC §2):

- *seen in exploration but no way to a goal* (a dead end, or a trap): the worst finite value, so it
  looks no better than the worst state that can reach a goal;
- *never seen in exploration*: ``unseen="zero"`` is the thesis's rule (§4.3: value 0, and such a state
  with no observed exit is fixed at 0 like a goal when re-solving); ``unseen="worst"`` treats it like a
  dead end, which SPEC §2 found to learn far better on Mountain Car.
"""

from __future__ import annotations

import time
from typing import NamedTuple

import numpy as np

from abshape_cli.amdp import AMDP

UNSEEN_RULES = ("worst", "zero")


class VIResult(NamedTuple):
    values: np.ndarray
    """V over all abstract states, float64 (n_states,), after the rules above: every entry finite."""
    reaches_goal: np.ndarray
    """bool (n_states,): the state has a path to a goal in the AMDP (its value is not a rule's)."""
    iterations: int
    residual: float
    """The largest change of a value in the last sweep."""
    seconds: float
    worst: float
    """The worst finite value, given to dead ends (and to unseen states under ``unseen="worst"``)."""


def value_iteration(amdp: AMDP, gamma: float, *, tol: float = 1e-6, max_iterations: int = 100_000,
                    unseen: str = "worst") -> VIResult:
    if unseen not in UNSEEN_RULES:
        raise ValueError(f"Expect unseen in {UNSEEN_RULES}, actually: {unseen!r}")
    if not 0.0 < gamma <= 1.0:
        raise ValueError(f"Expect 0 < gamma <= 1, actually: {gamma}")
    t0 = time.perf_counter()
    n = amdp.n_states
    fixed = amdp.goal.copy()
    if unseen == "zero":
        has_exit = np.zeros(n, dtype=bool)
        has_exit[amdp.src] = True
        fixed |= ~amdp.seen & ~has_exit
    keep = ~fixed[amdp.src]  # fixed states absorb: their own exits play no part
    src, dst, reward = amdp.src[keep], amdp.dst[keep], amdp.reward[keep]
    sources, starts = np.unique(src, return_index=True)  # src is sorted, so each source is a segment

    values = np.full(n, -np.inf)
    values[fixed] = 0.0
    q = np.empty(len(dst))
    iterations, residual = 0, 0.0
    with np.errstate(invalid="ignore"):  # (−∞) − (−∞) for states still without a path: nan, ignored
        while len(sources) and iterations < max_iterations:
            iterations += 1
            np.take(values, dst, out=q)
            q *= gamma
            q += reward
            best = np.maximum.reduceat(q, starts)
            rise = best - values[sources]
            values[sources] = best
            residual = float(np.max(rise, initial=0.0, where=~np.isnan(rise)))
            if residual <= tol:
                break

    reaches_goal = np.isfinite(values)
    finite = values[reaches_goal & ~fixed]
    worst = float(finite.min()) if len(finite) else 0.0
    values[~reaches_goal] = worst
    if unseen == "zero":
        values[~amdp.seen & ~reaches_goal] = 0.0
    return VIResult(values=values, reaches_goal=reaches_goal, iterations=iterations, residual=residual,
                    seconds=time.perf_counter() - t0, worst=worst)
