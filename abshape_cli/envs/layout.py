"""Flag Collection maps (thesis §3.1): the plain-text format, parsed and checked, without Gymnasium.

A map is plain text (see ``abshape_cli/envs/maps/``): optional ``;`` comment lines, the layout (``#`` wall,
``.`` open, ``S`` start, ``G`` goal, ``F`` flag), a blank line, then the same grid with the room of
every open cell (any character but ``#``): the hand-labelled abstraction of §3.4.

A map is checked when it is parsed: at most :data:`MAX_SIDE` cells a side, at most :data:`MAX_FLAGS` flags
and :data:`MAX_GROUND_STATES` ground states (cells × 2^flags), and the goal and every flag reachable from
the start. The environment on a map is :class:`abshape_cli.envs.flag_collection.FlagCollectionEnv`.
"""


from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from importlib import resources
from pathlib import Path

import numpy as np

from abshape_cli.envs import MAPS
from abshape_cli.errors import AbshapeError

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
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as error:
        raise AbshapeError(f"the map file {path} is not a readable text file ({type(error).__name__}: {error}); a map "
                           "is lines of text, one character per cell") from None
    return parse_layout(text, str(path))
