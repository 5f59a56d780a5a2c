"""Stopped runs: kill -9 at random points leaves a whole store and the rerun completes; Ctrl-C keeps the
finished stages and marks the running ones interrupted; a killed driver takes its worker processes with it,
and SIGTERM stops it as Ctrl-C does."""

import hashlib
import json
import os
import random
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

from cli_helpers import SMALL, STORE

HARNESS = """
import sys
import abshape_cli.pipeline.stages  # torch and the rest: imported before the clock starts
from abshape_cli.cli import app
print("ready", flush=True)
app(sys.argv[1:], prog_name="abshape")
"""


KILL_REQUEST = ["train", "--method", "upsa", "--env", "MountainCar-v0", *SMALL, "--explore-episodes", "40",
                "--episodes", "8", "--seeds", "0-1", "--no-batch-seeds", "--allow-flat-potential", "--json"]


def start(cwd: Path) -> subprocess.Popen:
    env = {**os.environ, "ABSHAPE_CODE_VERSION": "0.1.0+0b1c2d3e4f"}  # one id per stage, whatever is edited meanwhile
    env.pop("ABSHAPE_STORE", None)
    proc = subprocess.Popen([sys.executable, "-c", HARNESS, *KILL_REQUEST], cwd=cwd, env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
    assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
    return proc


def assert_whole(root: Path) -> list[dict]:
    """The index passes SQLite's integrity check and every done stage's artifacts match their sha256."""
    conn = sqlite3.connect(root / "index.db")
    try:
        assert conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        done = [sid for (sid,) in conn.execute("SELECT id FROM stages WHERE status = 'done'")]
        for sid in done:
            for path, sha in conn.execute("SELECT path, sha256 FROM artifacts WHERE stage_id = ?", [sid]):
                assert hashlib.sha256((root / path).read_bytes()).hexdigest() == sha, (sid, path)
        return [dict(zip(("id", "kind", "status"), row)) for row in conn.execute("SELECT id, kind, status FROM stages")]
    finally:
        conn.close()


def train_metrics(root: Path) -> dict:
    conn = sqlite3.connect(root / "index.db")
    try:
        return {seed: conn.execute("SELECT step, key, value FROM metrics WHERE stage_id = ? AND key != 'time_s' "
                                   "ORDER BY key, step", [sid]).fetchall()  # every metric but the wall clock
                for sid, seed in conn.execute("SELECT id, seed FROM stages WHERE kind = 'train'")}
    finally:
        conn.close()


def kill_many_times(tmp_path: Path, kills: int, seed: int = 0) -> None:
    clean = tmp_path / "clean"
    clean.mkdir()
    proc = start(clean)
    t0 = time.perf_counter()
    assert proc.wait(timeout=600) == 0
    work = time.perf_counter() - t0  # from ready to done: the span the kills fall in
    killed = tmp_path / "killed"
    killed.mkdir()
    rng = random.Random(seed)
    for _ in range(kills):
        proc = start(killed)
        time.sleep(rng.uniform(0, work))
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=60)
        if (killed / STORE / "index.db").exists():
            assert_whole(killed / STORE)
    proc = start(killed)
    assert proc.wait(timeout=600) == 0  # the rerun completes
    stages = assert_whole(killed / STORE)
    assert {s["status"] for s in stages} == {"done"}  # explore, amdp, solve and train for each seed: as clean
    assert sorted(s["id"] for s in stages) == sorted(s["id"] for s in assert_whole(clean / STORE))
    assert not list((killed / STORE).rglob("*.tmp"))
    assert train_metrics(killed / STORE) == train_metrics(clean / STORE)  # the same numbers as never killed


def test_sigkill_at_random_points_leaves_a_whole_store_and_the_rerun_completes(tmp_path):
    kill_many_times(tmp_path, kills=int(os.environ.get("ABSHAPE_KILLS", "2")))


@pytest.mark.slow
def test_sigkill_many_times(tmp_path):
    kill_many_times(tmp_path, kills=30, seed=1)


def _interrupt_during_training(tmp_path, extra: list[str]) -> tuple[int, float, str, dict]:
    """Start a UPSA run, press Ctrl-C once training is under way; (exit code, seconds to exit, stderr,
    status of every stage by kind)."""
    import os
    import signal
    import sqlite3
    import time

    store = tmp_path / "interrupt-store"
    process = subprocess.Popen([os.path.join(os.path.dirname(sys.executable), "abshape"), "train", "--method", "upsa",
                                "--store", str(store), "--episodes", "500", "--explore-episodes", "3",
                                "--partitions", "10,10", "--explore-partitions", "3,3", "--allow-flat-potential",
                                "--json", *extra], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                               # a Ctrl-C at a terminal reaches a foreground process; a test suite started in
                               # the background of a script (as CI may be) runs with SIGINT ignored, and every
                               # child inherits that: give the child the default disposition a terminal's has
                               preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.time() + 120
    while time.time() < deadline:
        time.sleep(0.5)
        try:
            with sqlite3.connect(store / "index.db") as conn:
                rows = conn.execute("SELECT kind, status FROM stages").fetchall()
        except sqlite3.OperationalError:  # the store is not made yet
            continue
        if {kind for kind, status in rows if status == "done"} == {"explore", "amdp", "solve"} and all(
                status == "running" for kind, status in rows if kind == "train"):
            break
    time.sleep(1.5)  # well inside training's first episodes
    process.send_signal(signal.SIGINT)
    t0 = time.time()
    _, err = process.communicate(timeout=60)
    seconds = time.time() - t0
    with sqlite3.connect(store / "index.db") as conn:
        statuses = {}
        for kind, status in conn.execute("SELECT kind, status FROM stages"):
            statuses.setdefault(kind, set()).add(status)
    return process.returncode, seconds, err, statuses


@pytest.mark.parametrize("extra", [["--seed", "0"], ["--seeds", "0-1", "--jobs", "2"]], ids=["serial", "two-jobs"])
def test_ctrl_c_keeps_finished_stages_and_marks_the_running_ones_interrupted(tmp_path, extra):
    """Ctrl-C: exit 130 within 2 s; exploration, AMDP and solve stay done; training is `interrupted`."""
    code, seconds, err, statuses = _interrupt_during_training(tmp_path, extra)
    assert code == 130 and seconds < 2.0, (code, seconds, err)
    assert "run the same command again" in err and "Traceback" not in err, err
    assert statuses == {"explore": {"done"}, "amdp": {"done"}, "solve": {"done"}, "train": {"interrupted"}}, statuses


DRIVER = """
import json, time
from abshape_cli.executors import PoolExecutor, Resources, apply_job
pool = PoolExecutor(2)
for i in range(2):
    pool.submit(apply_job, (time.sleep, i, 300), Resources())  # a long job on each worker
time.sleep(3)  # the workers started and their jobs running
try:  # the test signals once it has read the pids: the print is inside the handled block
    print(json.dumps([*pool._pool._processes, pool._manager._process.pid]), flush=True)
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
