"""One colour per method in every figure, whatever else the figure holds.

A label's colour is its method's (the label's part before the first ``", "``: ``upsa, ω = 0.1`` is
UPSA's), from a fixed map; a label the map does not name takes a colour chosen by a hash of its text.
So a method keeps its colour from one figure to the next, with or without the others beside it.
Variants of one method in one figure share its colour and are told apart by their line style.
"""

from __future__ import annotations

import hashlib
import re
from typing import NamedTuple

METHOD_COLOURS = {
    "dqn": "tab:blue", "Q(λ)": "tab:blue",  # the unshaped learners (Chapters 3-5's baseline)
    "upsa": "tab:orange", "mrl": "tab:green",  # Chapter 4's shaped learners
    "rooms": "tab:purple",  # Chapter 3's hand-made abstraction
    "abstract": "tab:cyan", "lpsa": "tab:red", "worldmodels": "tab:brown",  # Chapter 5
}
"""Method (or Chapter 3 abstraction) → its colour in every figure."""
TILE_COLOURS = ("tab:olive", "tab:pink", "tab:gray", "tab:cyan", "tab:brown", "tab:purple")
"""Chapter 3's ``K×K tiles``: colour ``K mod 6``, so the usual tilings 3 … 8 each have their own."""
OTHER_COLOURS = ("tab:olive", "tab:pink", "tab:gray", "darkgoldenrod", "teal", "slateblue", "indigo")
"""For a method the map does not name: one of these, by a hash of its name."""
LINE_STYLES = ("-", "--", "-.", ":", (0, (5, 1, 1, 1, 1, 1)), (0, (1, 1)))
"""A method's variants in one figure, in the order of their labels (the method alone always solid)."""


class Style(NamedTuple):
    colour: str
    linestyle: str | tuple


def method_of(label: str) -> str:
    """The method a legend label belongs to: ``upsa, ω = 0.1`` → ``upsa``."""
    return label.partition(", ")[0]


def colour(label: str) -> str:
    """``label``'s colour: its method's, the same in every figure."""
    name = method_of(label)
    if name in METHOD_COLOURS:
        return METHOD_COLOURS[name]
    tiles = re.fullmatch(r"(\d+)×\d+ tiles", name)
    if tiles:
        return TILE_COLOURS[int(tiles.group(1)) % len(TILE_COLOURS)]
    return OTHER_COLOURS[int(hashlib.sha256(name.encode()).hexdigest(), 16) % len(OTHER_COLOURS)]


def styles(labels: list[str]) -> dict[str, Style]:
    """The colour and line style of each label of one figure: its method's colour; a method's variants
    dashed apart in the order of ``labels`` (the method alone, or its first variant, solid)."""
    out: dict[str, Style] = {}
    seen: dict[str, int] = {}
    for label in sorted(labels, key=lambda m: (m != method_of(m), m)):
        name = method_of(label)
        k = seen.get(name, 0)
        seen[name] = k + 1
        out[label] = Style(colour(label), LINE_STYLES[k % len(LINE_STYLES)])
    return {label: out[label] for label in labels}
