"""One line describing the machine, for the head of every benchmark's output."""

import os
import platform

from abshape_cli.machine import cpu_model


def describe() -> str:
    return f"{cpu_model()}, {os.cpu_count()} cores, Python {platform.python_version()}"
