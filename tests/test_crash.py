"""A local pool's worker processes die with their driver: `kill -9` of the driver leaves no worker
computing on for no one, and SIGTERM stops the driver as Ctrl-C does."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

DRIVER = """
import json, time
from abshape_cli.executors import PoolExecutor, Resources, apply_job
pool = PoolExecutor(2)
for i in range(2):
    pool.submit(apply_job, (time.sleep, i, 300), Resources())  # a long job on each worker
time.sleep(3)  # the workers started and their jobs running
print(json.dumps([*pool._pool._processes, pool._manager._process.pid]), flush=True)
try:
    while True:
        pool.poll(lambda message: None, lambda handle, error: None, 0.5)
except KeyboardInterrupt:
    pool.stop(lambda message: None)
    print("interrupted", flush=True)
"""


def alive(pid: int) -> bool:
    """Whether ``pid`` is a live process (a zombie, dead and waiting to be reaped, is not)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:
        return Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()[0] != "Z"
    except (OSError, IndexError):
        return False


def gone_within(pids: list[int], seconds: float) -> list[int]:
    """The processes of ``pids`` still alive after ``seconds``."""
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline and any(alive(p) for p in pids):
        time.sleep(0.1)
    return [p for p in pids if alive(p)]


def start_driver() -> tuple[subprocess.Popen, list[int]]:
    driver = subprocess.Popen([sys.executable, "-c", DRIVER], stdout=subprocess.PIPE, text=True,
                              cwd=Path(__file__).parents[1])
    assert driver.stdout is not None
    pids = json.loads(driver.stdout.readline())
    assert len(pids) == 3 and all(alive(p) for p in pids)
    return driver, pids


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="reads process states from /proc")
def test_a_killed_driver_takes_its_workers_with_it():
    driver, pids = start_driver()
    try:
        driver.send_signal(signal.SIGKILL)
        driver.wait(timeout=10)
        assert gone_within(pids, 5) == []
    finally:
        for pid in pids:
            if alive(pid):
                os.kill(pid, signal.SIGKILL)


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="reads process states from /proc")
def test_sigterm_stops_the_driver_as_ctrl_c_does():
    driver, pids = start_driver()
    try:
        driver.send_signal(signal.SIGTERM)
        out, _ = driver.communicate(timeout=30)
        assert out.strip() == "interrupted"  # the driver's Ctrl-C path ran: it stopped its workers
        assert gone_within(pids, 5) == []
    finally:
        for pid in pids:
            if alive(pid):
                os.kill(pid, signal.SIGKILL)
