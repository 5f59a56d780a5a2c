"""Puts ``benchmarks/`` on ``sys.path``, so that a script of this folder run as a file (``python
benchmarks/<folder>/<script>.py`` from the repository root) imports the helpers every script shares:
``quick`` (``--quick`` and the other common options) and ``machine`` (the machine a number was measured
on). Each script imports it first: ``import _path  # noqa: F401``."""

import sys
from pathlib import Path

_BENCHMARKS = str(Path(__file__).resolve().parent.parent)
if _BENCHMARKS not in sys.path:
    sys.path.insert(1, _BENCHMARKS)  # after the script's own folder, which imports its siblings
