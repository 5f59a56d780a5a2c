"""AMDPs built from domain knowledge on Flag Collection gridworlds (thesis §3.2).

The abstract state is (region, flags held), plus one absorbing goal state. A region is a k×k tile
tiled from the origin — the leftover strip at the right and bottom edges is one more tile per column
and row — or a hand-labelled room. Abstract actions: move to an adjacent region (joined by at least
one open cell edge; walls block), pick up a flag that lies in the current region (+100), and enter the
goal from the goal's region (1000 × flags held). Everything else is 0; transitions are deterministic.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from abshape_cli.abstraction.amdp import AMDP
from abshape_cli.envs.layout import GOAL_REWARD_PER_FLAG, Layout

FLAG_REWARD = 100.0


@dataclass(frozen=True)
class RegionPartition:
    """Z_S for a gridworld: the region of the agent's cell × its flag bits; the last state is the goal.

    Example:
        >>> from abshape_cli.envs.layout import load_layout
        >>> p = tile_partition(load_layout("Standard"), 7)
        >>> p.n_regions, p.n_states                   # 3×2 tiles with open cells, × 2³ flags, + goal
        (6, 49)
        >>> p.index(np.array([1, 1, 1, 0, 0]))         # region 0, flag bits 001
        1
    """

    labels: tuple[tuple[int, ...], ...]
    """Region of every cell (row by row), −1 on walls."""
    n_regions: int
    n_flags: int

    @property
    def n_states(self) -> int:
        return self.n_regions * 2 ** self.n_flags + 1

    @property
    def goal_state(self) -> int:
        return self.n_states - 1

    def index(self, obs) -> int:
        x, y, *bits = obs.tolist()
        return self.labels[y][x] * 2 ** self.n_flags + sum(b << i for i, b in enumerate(bits))

    def to_dict(self) -> dict:
        return {"type": "regions", "labels": [list(row) for row in self.labels], "n_regions": self.n_regions,
                "n_flags": self.n_flags}

    @classmethod
    def from_dict(cls, d: dict) -> RegionPartition:
        return cls(tuple(tuple(row) for row in d["labels"]), d["n_regions"], d["n_flags"])


def _compact(raw: np.ndarray, walls: np.ndarray, n_flags: int) -> RegionPartition:
    """Number the regions that hold an open cell 0, 1, … in reading order; walls get −1."""
    labels: np.ndarray = np.full(raw.shape, -1, dtype=np.int64)  # raw's rank, not known statically
    order: dict = {}
    for y, x in zip(*np.nonzero(~walls)):
        labels[y, x] = order.setdefault(raw[y, x], len(order))
    return RegionPartition(tuple(map(tuple, labels.tolist())), len(order), n_flags)


def tile_partition(layout: Layout, k: int) -> RegionPartition:
    """k×k tiles from the origin; the leftover strip is one more tile per row and column (§3.2)."""
    ys, xs = np.indices((layout.height, layout.width))
    tiles_per_row = -(-layout.width // k)
    return _compact((ys // k) * tiles_per_row + xs // k, layout.walls, len(layout.flags))


def room_partition(layout: Layout) -> RegionPartition:
    """The hand-labelled abstraction: one region per room of the map's rooms grid."""
    return _compact(layout.rooms, layout.walls, len(layout.flags))


def knowledge_amdp(layout: Layout, partition: RegionPartition) -> AMDP:
    """The AMDP of §3.2 over ``partition``'s (region, flags) states."""
    labels = np.array(partition.labels)
    adjacent = set()
    for y, x in zip(*np.nonzero(~layout.walls)):
        for dx, dy in ((1, 0), (0, 1)):
            nx, ny = x + dx, y + dy
            if nx < layout.width and ny < layout.height and not layout.walls[ny, nx] and labels[y, x] != labels[ny, nx]:
                adjacent |= {(labels[y, x], labels[ny, nx]), (labels[ny, nx], labels[y, x])}
    flags_in = [[i for i, (x, y) in enumerate(layout.flags) if labels[y, x] == r] for r in range(partition.n_regions)]
    goal_region = labels[layout.goal[1], layout.goal[0]]
    n_masks = 2 ** partition.n_flags
    edges: list[tuple[int, int, float]] = []
    for mask in range(n_masks):
        edges += [(r * n_masks + mask, r2 * n_masks + mask, 0.0) for r, r2 in adjacent]
        for r, flags in enumerate(flags_in):
            edges += [(r * n_masks + mask, r * n_masks + (mask | 1 << i), FLAG_REWARD)
                      for i in flags if not mask >> i & 1]
        edges.append((goal_region * n_masks + mask, partition.goal_state, GOAL_REWARD_PER_FLAG * mask.bit_count()))
    src, dst, reward = (np.array(column) for column in zip(*sorted(edges)))
    goal = np.zeros(partition.n_states, dtype=bool)
    goal[partition.goal_state] = True
    return AMDP(n_states=partition.n_states, src=src.astype(np.int64), dst=dst.astype(np.int64),
                reward=reward.astype(np.float64), goal=goal, seen=np.ones(partition.n_states, dtype=bool))
