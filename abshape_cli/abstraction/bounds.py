"""The partition's bounds, from the observation space or from the states the task visits (ours).

A uniform partition (thesis §4.2.1) cuts each dimension into equal bins between a lower and an upper
bound. The observation space's declared box is a poor bound where it is infinite (CartPole's velocities)
or far wider than what the task visits (LunarLander-v3 declares velocities of ±10 and an angle of ±2π;
its episodes stay within about ±2 and ±1): most bins are then empty and the few visited ones are coarse.

The rule (``explore.bounds``):

- ``declared``: the declared box; a dimension declared unbounded takes the smallest and largest value
  that ``explore.range_episodes`` random episodes observe (widened by 1 where it never moved). The
  thesis's domains, whose boxes are their state spaces, keep it.
- ``observed``: every dimension from the observed states (:func:`robust_range`).
- ``auto``: per dimension, the observed range where the declared bound is missing or the declared width
  exceeds ``explore.bounds_ratio`` × the observed width; the declared bound otherwise (it is then
  about as tight as what the task visits, and it is the task's own).

The observed range (:func:`robust_range`) is the ``q`` and ``1 − q`` quantiles of the visited values,
widened on each side by ``margin`` × their distance: quantiles so that one rare excursion does not
stretch every bin, a margin so that the states a learner reaches beyond random play still get their own
bins before the edge bins (which take every value outside) absorb them.

The observed states under ``observed`` and ``auto`` are those of the exploration's first episodes
(``explore.range_episodes`` of uniformly random actions): measuring the bounds costs no step of its own.
"""

from __future__ import annotations

from typing import cast

import gymnasium as gym
import numpy as np

from abshape_cli.abstraction.exploration import GroundEpisode, observed_range, random_episodes
from abshape_cli.config import ExploreConfig

Bounds = tuple[tuple[float, ...], tuple[float, ...]]


def robust_range(states: np.ndarray, *, quantile: float, margin: float) -> tuple[np.ndarray, np.ndarray]:
    """The ``quantile`` and ``1 − quantile`` quantiles of each column of ``states``, widened by ``margin`` ×
    their distance on each side. A column whose quantiles coincide (a flag that is mostly 0) takes its
    smallest and largest value instead, and one that never moved is widened by 1 each side.

    Example:
        >>> states = np.c_[np.r_[np.linspace(0, 1, 999), 100.0], np.zeros(1000)]  # one excursion to 100
        >>> low, high = robust_range(states, quantile=0.01, margin=0.1)
        >>> np.round(low, 3).tolist(), np.round(high, 3).tolist()
        ([-0.088, -1.0], [1.089, 1.0])
    """
    states = np.asarray(states, dtype=np.float64)
    low, high = np.quantile(states, quantile, axis=0), np.quantile(states, 1.0 - quantile, axis=0)
    flat = high <= low
    low[flat], high[flat] = states.min(axis=0)[flat], states.max(axis=0)[flat]
    width = high - low
    low, high = low - margin * width, high + margin * width
    still = high <= low
    low[still], high[still] = low[still] - 1.0, high[still] + 1.0
    return low, high


def choose_bounds(declared_low: tuple[float | None, ...], declared_high: tuple[float | None, ...],
                  seen_low: np.ndarray, seen_high: np.ndarray, *, rule: str,
                  ratio: float) -> tuple[Bounds, tuple[str, ...]]:
    """The bounds per dimension under ``rule`` (module docstring), and for each dimension which bound it
    took: ``"declared"`` or ``"observed"``."""
    low, high, source = [], [], []
    for dl, dh, sl, sh in zip(declared_low, declared_high, seen_low.tolist(), seen_high.tolist()):
        missing = dl is None or dh is None
        wide = not missing and (cast(float, dh) - cast(float, dl)) > ratio * (sh - sl)
        observed = rule == "observed" or (rule == "auto" and (missing or wide))
        if observed:
            low.append(float(sl))
            high.append(float(sh))
        else:
            # the declared box, with a missing side observed (``declared``'s rule for an unbounded dimension)
            low.append(float(sl) if dl is None else float(dl))
            high.append(float(sh) if dh is None else float(dh))
        source.append("observed" if observed else "declared")
    return (tuple(low), tuple(high)), tuple(source)


def resolve_bounds(cfg: ExploreConfig, seed: int, env: gym.Env) -> tuple[Bounds, dict, list[GroundEpisode]]:
    """The partition's bounds for ``cfg`` (``cfg.bounds``, module docstring), measured on ``env`` where a
    rule needs observed states; a record of the choice for the exploration's summary (the rule, and per
    dimension which bound was taken); and the episodes played to measure them.

    Under ``observed`` and ``auto`` those are ``range_episodes`` random episodes (at most the exploration's
    ``episodes``), each action held for ``action_repeat`` steps (:func:`random_episodes`): they are the
    exploration's first episodes, and ``env`` goes on from them. ``declared`` computes exactly what the
    thesis's presets always got: the declared box, untouched when every dimension has both bounds;
    otherwise the raw smallest and largest values of ``range_episodes`` random episodes (one step per
    action) on the unbounded sides, which are not the exploration's: what they cost is in the record
    (:class:`~abshape_cli.abstraction.exploration.RandomEpisodes`) and counts on a comparison's steps axis
    before the exploration."""
    if cfg.bounds == "declared":
        if cfg.bounded:
            bounds = (tuple(cast(float, b) for b in cfg.low), tuple(cast(float, b) for b in cfg.high))
            return bounds, {"rule": "declared", "source": ["declared"] * len(cfg.low)}, []
        seen_low, seen_high, cost = observed_range(env, episodes=cfg.range_episodes, seed=seed)
        low = tuple(float(s) if b is None else b for b, s in zip(cfg.low, seen_low))
        high = tuple(float(s) if b is None else b for b, s in zip(cfg.high, seen_high))
        high = tuple(h if h > lo else lo + 1.0 for lo, h in zip(low, high))
        unbounded = ["observed" if lo is None or hi is None else "declared" for lo, hi in zip(cfg.low, cfg.high)]
        return (low, high), {"rule": "declared", "source": unbounded, **cost.record()}, []
    first = random_episodes(env, episodes=max(1, min(cfg.range_episodes, cfg.episodes)), seed=seed,
                            action_repeat=cfg.action_repeat)
    states = np.concatenate([episode.obs for episode in first])
    seen_low, seen_high = robust_range(states, quantile=cfg.bounds_quantile, margin=cfg.bounds_margin)
    bounds, source = choose_bounds(cfg.low, cfg.high, seen_low, seen_high, rule=cfg.bounds, ratio=cfg.bounds_ratio)
    low, high = bounds
    if any(h <= lo for lo, h in zip(low, high)):  # a declared side beyond the observed other side
        bounds, source = choose_bounds(cfg.low, cfg.high, seen_low, seen_high, rule="observed", ratio=cfg.bounds_ratio)
    return bounds, {"rule": cfg.bounds, "source": list(source), "exploration_episodes": len(first)}, first
