"""One stage, one writer: two processes that start the same stage at once get one winner; the other is
refused (StageBusy) and cannot write the stage's results; a stage's metrics are never doubled."""

from __future__ import annotations

import json
import multiprocessing
import os
import signal
import socket
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

from registry import NotHolder, RunStore, StageBusy
from registry.store import STALE_AFTER_S

ROUNDS = 20
STEPS = 20


def _contender(path: str, name: str, barrier, outcomes) -> None:
    """Each round: start the round's stage together with the other contender; the winner writes it whole,
    the loser tries to write it anyway (every write must be refused)."""
    store = RunStore(path, code_version="t")
    for r in range(ROUNDS):
        barrier.wait()  # both about to start
        try:
            sid = store.start("race", {"round": r})
            won = True
        except StageBusy as error:
            sid, won = store.stage_id("race", {"round": r}), False
            assert "being computed by another command" in str(error) and "\n" not in str(error)
        barrier.wait()  # both have tried: the winner still holds the stage
        rows = [{"step": s, "key": "return", "value": float(s)} for s in range(STEPS)]
        if won:
            store.put_artifact(sid, "who.txt", name.encode())
            store.add_metrics(sid, rows)
            store.finish(sid, summary={"by": name})
            outcomes.put((r, name, "won"))
        else:
            refused = 0
            for write, args in ((store.add_metrics, (sid, rows)), (store.put_artifact, (sid, "who.txt", b"x")),
                                (store.finish, (sid,))):
                try:
                    write(*args)  # type: ignore[operator]
                except NotHolder:
                    refused += 1
            outcomes.put((r, name, f"busy, {refused} writes refused, failed: {store.fail(sid, 'lost')}"))
        barrier.wait()  # the round's stage is done before the next round
    store.close()


def test_two_processes_starting_one_stage_get_one_writer(tmp_path):
    path = tmp_path / "s"
    RunStore(path, code_version="t").close()
    context = multiprocessing.get_context("spawn")
    barrier, outcomes = context.Barrier(2, timeout=60), context.Queue()
    workers = [context.Process(target=_contender, args=(str(path), name, barrier, outcomes)) for name in "ab"]
    for p in workers:
        p.start()
    for p in workers:
        p.join(timeout=180)
    assert [p.exitcode for p in workers] == [0, 0]
    results: dict[int, dict[str, str]] = {}
    while not outcomes.empty():
        r, name, outcome = outcomes.get()
        results.setdefault(r, {})[name] = outcome
    assert len(results) == ROUNDS
    store = RunStore(path, code_version="t")
    for r, by_name in sorted(results.items()):
        winners = [name for name, outcome in by_name.items() if outcome == "won"]
        assert len(winners) == 1, (r, by_name)  # exactly one writer a round
        loser = "b" if winners == ["a"] else "a"
        assert by_name[loser] == "busy, 3 writes refused, failed: False"
        sid = store.stage_id("race", {"round": r})
        stage = store.get(sid)
        assert stage["status"] == "done" and stage["summary"] == {"by": winners[0]}
        assert store.read_artifact(sid, "who.txt") == winners[0].encode()
        assert len(store.metrics(sid)) == STEPS  # never doubled
    total = sqlite3.connect(path / "index.db").execute("SELECT count(*) FROM metrics").fetchone()[0]
    assert total == ROUNDS * STEPS


def _open_new_store(path: str, barrier, outcomes) -> None:
    barrier.wait()  # both open the store that does not exist yet
    try:
        RunStore(path, code_version="t").close()
        outcomes.put("opened")
    except Exception as error:  # noqa: BLE001 - the outcome is what the test reads
        outcomes.put(f"{type(error).__name__}: {error}")


def test_two_processes_opening_a_new_store_at_once_both_open_it(tmp_path):
    """SQLite refuses the switch to write-ahead logging at once (no busy wait) while another connection holds
    a lock: two commands creating one store together must both wait their turn, not say it is locked."""
    context = multiprocessing.get_context("spawn")
    outcomes = context.Queue()
    for attempt in range(12):  # the race is lost in some tenths of attempts without the retry
        barrier = context.Barrier(2, timeout=60)
        workers = [context.Process(target=_open_new_store, args=(str(tmp_path / str(attempt)), barrier, outcomes))
                   for _ in range(2)]
        for p in workers:
            p.start()
        for p in workers:
            p.join(timeout=60)
        assert [outcomes.get(timeout=60) for _ in workers] == ["opened", "opened"], attempt


def test_add_metrics_replaces_a_stage_s_rows(fresh_store):
    sid = fresh_store.start("train", {})
    rows = [{"step": s, "key": "return", "value": -float(s)} for s in range(5)]
    fresh_store.add_metrics(sid, rows)
    fresh_store.add_metrics(sid, rows)  # a retried write
    assert len(fresh_store.metrics(sid)) == 5


def _owner(store: RunStore, sid: str, host: str, pid: int, heartbeat: float | None = None) -> None:
    """Pretend the stage is held by process ``pid`` on ``host``."""
    store.db.execute("UPDATE stages SET owner = ?, heartbeat = ? WHERE id = ?",
                     [json.dumps({"host": host, "pid": pid, "token": "other"}),
                      time.time() if heartbeat is None else heartbeat, sid])
    store.db.conn.commit()


def test_a_live_holder_keeps_its_stage_and_a_stale_or_dead_one_is_taken_over(tmp_path):
    store = RunStore(tmp_path / "s", code_version="t")
    sid = store.start("train", {"seed": 0})
    store.put_checkpoint(sid, b"state", {"episode": 1})
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        _owner(store, sid, socket.gethostname(), sleeper.pid)  # a live process on this machine
        with pytest.raises(StageBusy, match=f"pid {sleeper.pid} on {socket.gethostname()} since .*; wait for it"):
            store.start("train", {"seed": 0})
        with pytest.raises(StageBusy):
            store.drop_checkpoint(sid)  # `--force` must not drop a live holder's checkpoint either
        assert store.checkpoint(sid) == b"state"
        with pytest.raises(NotHolder, match="taken over by another command"):
            store.add_metrics(sid, [{"step": 0, "key": "return", "value": 1.0}])
        assert not store.fail(sid, "interrupted") and store.get(sid)["status"] == "running"
        store.heartbeat(sid)  # beats only what it holds
        _owner(store, sid, socket.gethostname(), sleeper.pid, heartbeat=time.time() - STALE_AFTER_S - 1)
        assert store.start("train", {"seed": 0}) == sid  # stale: taken over
        assert store.checkpoint(sid) == b"state"  # and the checkpoint kept to continue from
    finally:
        sleeper.kill()
        sleeper.wait()
    _owner(store, sid, socket.gethostname(), sleeper.pid)  # fresh heartbeat, but its process is gone
    assert store.get(sid)["status"] == "stale"
    assert store.start("train", {"seed": 0}) == sid
    _owner(store, sid, "another-machine", 1)  # elsewhere: only the heartbeat tells
    with pytest.raises(StageBusy, match="on another-machine"):
        store.start("train", {"seed": 0})
    _owner(store, sid, "another-machine", 1, heartbeat=time.time() - STALE_AFTER_S - 1)
    assert store.start("train", {"seed": 0}) == sid
    store.finish(sid)
    with pytest.raises(NotHolder, match="is done"):
        store.add_metrics(sid, [])
    store.close()


def test_a_stage_whose_process_was_killed_is_taken_over_at_once(tmp_path):
    path = tmp_path / "s"
    RunStore(path, code_version="t").close()
    script = ("import sys, time; from registry import RunStore; s = RunStore(sys.argv[1], code_version='t'); "
              "s.start('train', {}); print('started', flush=True); time.sleep(60)")
    proc = subprocess.Popen([sys.executable, "-c", script, str(path)], stdout=subprocess.PIPE, text=True,
                            cwd=Path(__file__).parents[1])
    assert proc.stdout is not None and proc.stdout.readline().strip() == "started"
    store = RunStore(path, code_version="t")
    with pytest.raises(StageBusy, match=f"pid {proc.pid}"):
        store.start("train", {})
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    sid = store.start("train", {})  # its heartbeat is fresh, but its process is gone
    assert store.get(sid)["status"] == "running"
    store.close()


HARNESS = """
import sys
import abshape_cli.pipeline.stages  # torch and the rest: imported before the two start together
from abshape_cli.cli import app
print("ready", flush=True)
sys.stdin.readline()
app(sys.argv[1:], prog_name="abshape")
"""


def test_two_identical_train_commands_at_once_store_one_stage(tmp_path):
    """The same `abshape train` twice at once: one computes the stage, the other says in one line that it
    is being computed (or, had the first already finished, reuses it); its metric rows are not doubled."""
    env = {**os.environ, "ABSHAPE_CODE_VERSION": "0.1.0+0a1b2c3d4e"}
    env.pop("ABSHAPE_STORE", None)
    args = ["train", "--method", "dqn", "--env", "CartPole-v1", "--episodes", "10", "--seed", "0",
            "--store", str(tmp_path / "S"), "--json"]
    procs = [subprocess.Popen([sys.executable, "-c", HARNESS, *args], cwd=tmp_path, env=env, text=True,
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
             for _ in range(2)]
    for proc in procs:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
    for proc in procs:
        assert proc.stdin is not None
        proc.stdin.write("\n")
        proc.stdin.flush()
    answers = [proc.communicate(timeout=300) for proc in procs]
    codes = sorted(proc.returncode for proc in procs)
    assert codes in ([0, 0], [0, 2]), answers
    for proc, (_, err) in zip(procs, answers):
        if proc.returncode == 2:
            lines = err.strip().splitlines()
            assert len(lines) == 1 and lines[0].startswith("error: stage ") and "being computed by another" in err
    conn = sqlite3.connect(tmp_path / "S" / "index.db")
    (sid, status), = conn.execute("SELECT id, status FROM stages").fetchall()
    episodes = conn.execute("SELECT count(*) FROM metrics WHERE stage_id = ? AND key = 'return'", [sid]).fetchone()
    assert status == "done" and episodes == (10,)
    assert conn.execute("SELECT count(*) FROM (SELECT step, key FROM metrics GROUP BY step, key "
                        "HAVING count(*) > 1)").fetchone() == (0,)
