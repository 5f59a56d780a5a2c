"""Uniform partition of a box state space into abstract states (thesis §4.2.1).

Each dimension i is cut into ``bins[i]`` equal bins between ``low[i]`` and ``high[i]``; values outside
the bounds fall into the edge bins. The abstract state Z_S(s) is the flat (row-major) index of the bin
tuple, so abstract states are the integers ``0 .. n_states - 1``.

>>> p = UniformPartition(low=(0.0, 0.0), high=(1.0, 1.0), bins=(2, 4), names=("x", "y"))
>>> p.n_states, p.index([0.9, 0.1]), p.index([-5.0, 7.0])
(8, 4, 3)
>>> p.centres()[4].tolist()
[0.75, 0.125]
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from abshape_cli.errors import AbshapeError


class StateAbstraction(Protocol):
    """What exploration and the AMDP potential need of an abstraction: Z(s) as ``index(obs)`` in
    ``range(n_states)``. :class:`UniformPartition` is one; a researcher's own function can be another."""

    @property
    def n_states(self) -> int: ...

    def index(self, obs) -> int: ...


@dataclass(frozen=True)
class UniformPartition:
    low: tuple[float, ...]
    """Lower bound of each dimension; smaller values fall into bin 0."""
    high: tuple[float, ...]
    """Upper bound of each dimension; larger values fall into the last bin."""
    bins: tuple[int, ...]
    """Number of bins D_i per dimension (thesis Table 4.1, "Abs. Size" and "Exp. Size")."""
    names: tuple[str, ...]
    """Dimension names, used by goal expressions (``"position > 0.5"``)."""
    _scale: tuple[float, ...] = field(init=False, repr=False, compare=False)
    _strides: tuple[int, ...] = field(init=False, repr=False, compare=False)
    _corner_pick: np.ndarray = field(init=False, repr=False, compare=False)
    """(2^d, d): which of its two neighbouring centres each corner takes on each dimension (:meth:`corners`)."""
    _arrays: tuple[np.ndarray, ...] = field(init=False, repr=False, compare=False)
    """low, _scale, the last bin and _strides as arrays, for :meth:`corners` on every step."""

    def __post_init__(self) -> None:
        for name in ("low", "high", "bins", "names"):
            object.__setattr__(self, name, tuple(getattr(self, name)))
        d = len(self.bins)
        if not (len(self.low) == len(self.high) == len(self.names) == d) or d == 0:
            raise AbshapeError(
                f"partition has {d} bin counts for a {len(self.low)}-dimensional state "
                f"({', '.join(self.names)}); give one count per dimension, e.g. --partitions "
                + ",".join(["10"] * len(self.low))
            )
        for n, lo, hi, name in zip(self.bins, self.low, self.high, self.names):
            if int(n) != n or n < 1:
                raise AbshapeError(f"bin count for '{name}' must be a positive integer, got {n}")
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise AbshapeError(f"bounds for '{name}' must be finite with low < high, got [{lo}, {hi}]")
        object.__setattr__(self, "bins", tuple(int(n) for n in self.bins))
        object.__setattr__(self, "_scale", tuple(n / (hi - lo) for n, lo, hi in zip(self.bins, self.low, self.high)))
        strides = np.cumprod((1,) + self.bins[:0:-1])[::-1]
        object.__setattr__(self, "_strides", tuple(int(s) for s in strides))
        object.__setattr__(self, "_corner_pick", (np.arange(2 ** d)[:, None] >> np.arange(d)) & 1 == 1)
        object.__setattr__(self, "_arrays", (np.array(self.low), np.array(self._scale),
                                             np.array(self.bins, dtype=np.float64) - 1, np.array(self._strides)))

    @property
    def n_states(self) -> int:
        return math.prod(self.bins)

    def index(self, obs) -> int:
        """Z_S(s) for one state. Plain Python on purpose: on a 2-dimensional state it is ~5x faster
        than the numpy expression, and it runs on every environment step."""
        z = 0
        for x, lo, scale, n, stride in zip(obs.tolist() if hasattr(obs, "tolist") else obs,
                                           self.low, self._scale, self.bins, self._strides):
            b = int((x - lo) * scale)  # int() truncates towards 0, so values just below low land in bin 0
            z += (0 if b < 0 else n - 1 if b >= n else b) * stride
        return z

    def indices(self, states: np.ndarray) -> np.ndarray:
        """Z_S over a batch of states, shape (N, d) -> (N,)."""
        b = np.floor((np.asarray(states, dtype=np.float64) - self.low) * self._scale).astype(np.int64)
        return np.clip(b, 0, np.array(self.bins) - 1) @ np.array(self._strides)

    def corners(self, obs) -> tuple[np.ndarray, np.ndarray]:
        """The 2^d abstract states whose centres surround ``obs`` and their multilinear weights (ours, for an
        interpolated potential): the weights sum to 1, and at a centre its own state has weight 1. Beyond
        the outermost centres a dimension takes the outermost's value (a state then appears twice)."""
        low, scale, last, strides = self._arrays
        u = np.clip((np.asarray(obs, dtype=np.float64) - low) * scale - 0.5, 0.0, last)
        lower = np.floor(u)
        frac = u - lower
        # a corner's index: the lower centres' plus a stride on each dimension it takes the upper one (none
        # on a dimension already at its last centre)
        index = int(lower @ strides) + self._corner_pick @ ((lower < last) * strides)
        return index, np.prod(np.where(self._corner_pick, frac, 1.0 - frac), axis=1)

    def centres(self) -> np.ndarray:
        """The central ground state s* of every abstract state, shape (n_states, d) (thesis §4.2.1)."""
        axes = [lo + (np.arange(n) + 0.5) / scale for lo, n, scale in zip(self.low, self.bins, self._scale)]
        grid = np.meshgrid(*axes, indexing="ij")
        return np.stack([g.ravel() for g in grid], axis=1)

    def to_dict(self) -> dict:
        return {"low": list(self.low), "high": list(self.high), "bins": list(self.bins), "names": list(self.names)}

    @classmethod
    def from_dict(cls, d: dict) -> UniformPartition:
        return cls(low=tuple(d["low"]), high=tuple(d["high"]), bins=tuple(d["bins"]), names=tuple(d["names"]))


def parse_bins(text: str) -> tuple[int, ...]:
    """``"50,50"`` -> ``(50, 50)``, with a one-line error for anything else."""
    try:
        bins = tuple(int(part) for part in text.split(","))
    except ValueError:
        raise AbshapeError(f"partition '{text}' is malformed; give comma-separated bin counts, e.g. 50,50") from None
    if any(n < 1 for n in bins):
        raise AbshapeError(f"partition '{text}' has a bin count below 1; every count must be a positive integer")
    return bins


def auto_bins(d: int, budget: int, *, minimum: int = 2) -> tuple[int, ...]:
    """Bins per dimension for a ``d``-dimensional state and a budget of about ``budget`` abstract states
    (ours): the same count n = ⌊budget^(1/d)⌋ on every dimension (a uniform partition knows no reason to
    cut one dimension finer than another), at least ``minimum``, so that n^d ≤ budget wherever
    ``minimum``^d ≤ budget. On the thesis's two-dimensional domains a budget of 2 500 gives their 50×50
    (Table 4.1) and 25 their exploration's 5×5.

    Example:
        >>> auto_bins(2, 2500), auto_bins(4, 2500), auto_bins(8, 2500), auto_bins(2, 25)
        ((50, 50), (7, 7, 7, 7), (2, 2, 2, 2, 2, 2, 2, 2), (5, 5))
    """
    if d < 1 or budget < 1 or minimum < 1:
        raise ValueError(f"Expect d, budget and minimum >= 1, actually: {d}, {budget}, {minimum}")
    n = int(round(budget ** (1.0 / d)))
    while n > 1 and n ** d > budget:  # floor of the d-th root, safe from floating-point error
        n -= 1
    while (n + 1) ** d <= budget:
        n += 1
    return (max(n, minimum),) * d
