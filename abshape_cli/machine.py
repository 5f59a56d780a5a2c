"""The machine a computation runs on, as a finished stage records it (``computed_on`` in the run store).

abshape's runs repeat to the digit only on one kind of CPU: torch picks its kernels by the instruction sets
it finds (its *CPU capability*: AVX2, AVX-512, …), and other kernels sum in another order. A DQN amplifies
such last-digit differences into another run within a few hundred episodes; Q(λ), in plain Python floats,
does not. So every stage says which CPU computed it (docs/benchmarks.md, "Reproducible on one kind of CPU").
"""

from __future__ import annotations

import functools
import os
import platform
import socket


def cpu_model() -> str:
    """The CPU's model name (Linux's /proc/cpuinfo), else what the platform says."""
    try:
        with open("/proc/cpuinfo") as cpuinfo:
            return next(line.split(":", 1)[1].strip() for line in cpuinfo if line.startswith("model name"))
    except (OSError, StopIteration):
        return platform.processor() or platform.machine()


@functools.cache
def _facts(device: str) -> tuple[tuple[str, str | int], ...]:
    import torch

    facts: dict[str, str | int] = {"host": socket.gethostname(), "cpu": cpu_model(), "cores": os.cpu_count() or 1,
                                   "cpu_capability": torch.backends.cpu.get_cpu_capability(),
                                   "torch": torch.__version__}
    if device.startswith("cuda"):
        facts["gpu"] = torch.cuda.get_device_name(torch.device(device))
    return tuple(facts.items())


def this_machine(device: str = "cpu") -> dict:
    """This process's machine: host, CPU model, cores, torch's CPU capability (``ATEN_CPU_CAPABILITY``
    lowers it) and version, and the GPU's name where the computation ran on ``device`` ``cuda…``."""
    return dict(_facts(device))
