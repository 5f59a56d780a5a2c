"""Flag Collection gridworlds (thesis §3.1): walk from S to G, picking up flags on the way.

State (x, y, flag bits): x the column, y the row from the top, one bit per flag (flags numbered in
reading order). Four moves (0 up, 1 right, 2 down, 3 left); walls and the map's edge block (no
wrap-around). Every step costs −1; stepping onto a flag picks it up; reaching G ends the episode with
a reward of 1000 × flags held (instead of the −1). Episodes end at the goal, or are cut (truncated) after
:data:`MAX_EPISODE_STEPS` steps: the registered ids carry that limit as Gymnasium's ``max_episode_steps``
(a ``TimeLimit`` wrapper; ``gym.make(id, max_episode_steps=N)`` sets another).

A map is checked when it is parsed: at most :data:`MAX_SIDE` cells a side, at most :data:`MAX_FLAGS` flags
and :data:`MAX_GROUND_STATES` ground states (cells × 2^flags), and the goal and every flag reachable from
the start.

A map is plain text (see ``abshape_cli/envs/maps/``): optional ``;`` comment lines, the layout (``#`` wall,
``.`` open, ``S`` start, ``G`` goal, ``F`` flag), a blank line, then the same grid with the room of
every open cell (any character but ``#``): the hand-labelled abstraction of §3.4.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from importlib import resources
from pathlib import Path

import gymnasium as gym
import numpy as np

from abshape_cli.errors import AbshapeError

MAPS = ("Standard", "Big", "Open", "Strips", "HighConnectivity", "LowConnectivity")
MOVES = ((0, -1), (1, 0), (0, 1), (-1, 0))  # up, right, down, left
STEP_REWARD = -1.0
GOAL_REWARD_PER_FLAG = 1000.0
MAX_EPISODE_STEPS = 1_000_000
"""The registered step limit. Ours: 15× the longest episode we measured on the shipped maps (65 619 steps, an
early unshaped Q(λ) episode on Big; Standard's longest is 7 618), so no run of theirs is ever cut, while a
learner that cannot find the goal still ends each episode (about a second of Q(λ) steps)."""
MAX_SIDE = 200
"""Cells per side of a map at most. Ours: three times Big's 66×45, the thesis's largest map; the step
table, the pictures (8 px a cell: 1 600 px) and every tiling stay small, and a mistyped file (a megabyte of
text on one line) is refused at once."""
MAX_FLAGS = 16
"""Flags at most: the state space (and the knowledge AMDP's) doubles with each flag."""
MAX_GROUND_STATES = 2 ** 20
"""Ground states (width × height × 2^flags) at most: Q(λ)'s table holds 4 values for each (32 MiB as the Python
list it is), the knowledge AMDP of 1×1 tiles as many states. The shipped maps have 2 640 (Standard) to
23 760 (Big)."""


@dataclass(frozen=True)
class Layout:
    """A parsed map: the open cells, start, goal, flags and the room of every open cell."""

    text: str
    walls: np.ndarray
    """bool (height, width)."""
    rooms: np.ndarray
    """Room label of every cell, ``"#"`` on walls."""
    start: tuple[int, int]
    goal: tuple[int, int]
    flags: tuple[tuple[int, int], ...]

    @property
    def width(self) -> int:
        return self.walls.shape[1]

    @property
    def height(self) -> int:
        return self.walls.shape[0]

    @cached_property
    def neighbours(self) -> list[list[int]]:
        """``neighbours[cell][move]``: the cell (y·width + x) a move leads to (itself when blocked)."""
        table = []
        for y in range(self.height):
            for x in range(self.width):
                row = []
                for dx, dy in MOVES:
                    nx, ny = x + dx, y + dy
                    inside = 0 <= nx < self.width and 0 <= ny < self.height
                    row.append(ny * self.width + nx if inside and not self.walls[ny, nx] else y * self.width + x)
                table.append(row)
        return table


def parse_layout(text: str, where: str = "map") -> Layout:
    """Parse a map's text; a malformed map raises :class:`AbshapeError` saying what is wrong."""
    lines = [line.rstrip("\n") for line in text.splitlines() if not line.startswith(";")]
    while lines and not lines[0].strip():
        lines.pop(0)
    blocks, block = [], []
    for line in lines + [""]:
        if line.strip():
            block.append(line.rstrip())
        elif block:
            blocks.append(block)
            block = []
    if len(blocks) != 2:
        raise AbshapeError(f"{where}: expected two grids (the layout, a blank line, the rooms), found {len(blocks)}")
    height, width = len(blocks[0]), max(len(row) for row in blocks[0])
    if height > MAX_SIDE or width > MAX_SIDE:
        raise AbshapeError(f"{where}: the map is {width}×{height} cells; at most {MAX_SIDE}×{MAX_SIDE} "
                           "(see docs/environments.md)")

    def grid(block: list[str]) -> np.ndarray | None:
        return np.array([list(row) for row in block]) if len({len(row) for row in block}) == 1 else None

    layout, rooms = grid(blocks[0]), grid(blocks[1])
    if layout is None or rooms is None or layout.shape != rooms.shape:
        raise AbshapeError(f"{where}: the layout and rooms grids must be rectangles of the same size")
    unknown = set(layout.ravel()) - set("#.SGF")
    if unknown:
        shown = ", ".join(repr(str(ch)) for ch in sorted(unknown))
        raise AbshapeError(f"{where}: unknown layout characters {shown}; use # . S G F")
    walls = layout == "#"
    if ((rooms == "#") != walls).any():
        raise AbshapeError(f"{where}: every open cell needs a room label and every wall '#' in the rooms grid")

    def cells(ch: str) -> list[tuple[int, int]]:
        return [(int(x), int(y)) for y, x in zip(*np.nonzero(layout == ch))]

    starts, goals, flags = cells("S"), cells("G"), cells("F")
    if len(starts) != 1 or len(goals) != 1:
        raise AbshapeError(f"{where}: needs exactly one S and one G, found {len(starts)} and {len(goals)}")
    states = walls.size * 2 ** len(flags)
    if len(flags) > MAX_FLAGS or states > MAX_GROUND_STATES:
        raise AbshapeError(f"{where}: {len(flags)} flags on {walls.shape[1]}×{walls.shape[0]} cells make "
                           f"{walls.size}·2^{len(flags)} = {states:,} states (the state space doubles with each flag); "
                           f"at most {MAX_FLAGS} flags and {MAX_GROUND_STATES:,} states")
    reached = _reachable(walls, starts[0])
    for what, (x, y) in [("the goal G", goals[0]), *((f"flag {i + 1} (F)", cell) for i, cell in enumerate(flags))]:
        if not reached[y, x]:
            raise AbshapeError(f"{where}: {what} at column {x}, row {y} cannot be reached from S at column "
                               f"{starts[0][0]}, row {starts[0][1]}: walls close it off")
    return Layout(text=text, walls=walls, rooms=rooms, start=starts[0], goal=goals[0], flags=tuple(flags))


def _reachable(walls: np.ndarray, start: tuple[int, int]) -> np.ndarray:
    """The open cells a walk from ``start`` (x, y) reaches: a breadth-first search over the four moves."""
    height, width = walls.shape
    reached = np.zeros_like(walls)
    reached[start[1], start[0]] = True
    frontier = [start]
    while frontier:
        following = []
        for x, y in frontier:
            for dx, dy in MOVES:
                nx, ny = x + dx, y + dy
                if 0 <= nx < width and 0 <= ny < height and not walls[ny, nx] and not reached[ny, nx]:
                    reached[ny, nx] = True
                    following.append((nx, ny))
        frontier = following
    return reached


def load_layout(name_or_path: str) -> Layout:
    """A shipped map by name (``Standard``, …) or a map file of the user's own."""
    if name_or_path in MAPS:
        text = resources.files("abshape_cli.envs").joinpath(f"maps/{name_or_path.lower()}.txt").read_text()
        return parse_layout(text, name_or_path)
    path = Path(name_or_path)
    if not path.is_file():
        raise AbshapeError(f"no map '{name_or_path}': give one of {', '.join(MAPS)} or the path of a map file")
    return parse_layout(path.read_text(), str(path))


class FlagCollectionEnv(gym.Env):
    """Flag Collection (thesis §3.1) on a :class:`Layout`.

    Example:
        >>> env = FlagCollectionEnv("Standard")
        >>> obs, _ = env.reset(seed=0)
        >>> obs.tolist()                       # (x, y, flag bits): at S, no flags
        [1, 1, 0, 0, 0]
        >>> obs, reward, terminated, truncated, _ = env.step(0)   # up: the wall blocks
        >>> obs.tolist(), reward, terminated
        ([1, 1, 0, 0, 0], -1.0, False)
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, layout: str | Layout = "Standard", render_mode: str | None = None):
        self.layout = layout if isinstance(layout, Layout) else load_layout(layout)
        lay = self.layout
        self.n_flags = len(lay.flags)
        self.observation_space = gym.spaces.MultiDiscrete([lay.width, lay.height] + [2] * self.n_flags)
        self.action_space = gym.spaces.Discrete(4)
        self.render_mode = render_mode
        self._neighbours = lay.neighbours
        self._flag_bit = {y * lay.width + x: 1 << i for i, (x, y) in enumerate(lay.flags)}
        self._goal = lay.goal[1] * lay.width + lay.goal[0]
        self._start = lay.start[1] * lay.width + lay.start[0]
        self._cell, self._flags = self._start, 0

    def _obs(self) -> np.ndarray:
        y, x = divmod(self._cell, self.layout.width)
        return np.array([x, y] + [(self._flags >> i) & 1 for i in range(self.n_flags)], dtype=np.int64)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)  # the dynamics are deterministic; the seed is for the spaces
        self._cell, self._flags = self._start, 0
        return self._obs(), {}

    def step(self, action):
        self._cell = cell = self._neighbours[self._cell][int(action)]
        self._flags |= self._flag_bit.get(cell, 0)
        if cell == self._goal:
            return self._obs(), GOAL_REWARD_PER_FLAG * self._flags.bit_count(), True, False, {}
        return self._obs(), STEP_REWARD, False, False, {}

    def render(self):
        """An RGB picture, 8 px per cell: walls dark, S red, G green, flags yellow (grey once taken), agent blue."""
        lay = self.layout
        colours = np.full((lay.height, lay.width, 3), 235, dtype=np.uint8)
        colours[lay.walls] = (40, 40, 40)
        colours[lay.start[1], lay.start[0]] = (220, 50, 50)
        colours[lay.goal[1], lay.goal[0]] = (40, 170, 60)
        for i, (x, y) in enumerate(lay.flags):
            colours[y, x] = (160, 160, 160) if (self._flags >> i) & 1 else (240, 200, 30)
        y, x = divmod(self._cell, lay.width)
        colours[y, x] = (40, 90, 220)
        return np.repeat(np.repeat(colours, 8, axis=0), 8, axis=1)


def env_id(name: str) -> str:
    return f"abshape/FlagCollection-{name}-v0"


for _name in MAPS:
    gym.register(id=env_id(_name), entry_point="abshape_cli.envs.flag_collection:FlagCollectionEnv",
                 kwargs={"layout": _name}, max_episode_steps=MAX_EPISODE_STEPS)
# a map of the user's own: gym.make("abshape/FlagCollection-v0", layout="path/to/map.txt")
gym.register(id="abshape/FlagCollection-v0", entry_point="abshape_cli.envs.flag_collection:FlagCollectionEnv",
             max_episode_steps=MAX_EPISODE_STEPS)
