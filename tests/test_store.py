import json
import multiprocessing
import sqlite3
import time

import pytest

from registry import CorruptArtifact, RunStore, UnknownStage
from registry.store import MIGRATIONS, STALE_AFTER_S, derive_id


def test_a_stage_row_is_whole(fresh_store):
    sid = fresh_store.start("explore", {"episodes": 5}, seed=3)
    fresh_store.finish(sid, summary={"states": 7}, duration_s=1.5)
    row = fresh_store.get(sid)
    assert {k: row[k] for k in ("id", "kind", "config", "seed", "status", "duration_s", "summary", "parents",
                                "error", "code_version")} == {
        "id": sid, "kind": "explore", "config": {"episodes": 5}, "seed": 3, "status": "done", "duration_s": 1.5,
        "summary": {"states": 7}, "parents": [], "error": None, "code_version": fresh_store.code_version}
    assert row["host"] and row["created"] <= row["finished"]


def test_a_finished_stage_records_the_machine_that_computed_it(fresh_store):
    """``computed_on`` is the caller's description of the computing machine; a new attempt clears it."""
    sid = fresh_store.start("train", {"seed": 0})
    assert fresh_store.get(sid)["computed_on"] is None
    fresh_store.finish(sid, computed_on={"host": "node-7", "cpu_capability": "AVX2"})
    assert fresh_store.get(sid)["computed_on"] == {"host": "node-7", "cpu_capability": "AVX2"}
    fresh_store.start("train", {"seed": 0})
    assert fresh_store.get(sid)["computed_on"] is None


def test_id_derives_from_kind_config_parents_and_code_version():
    base = derive_id("solve", {"gamma": 0.9}, ["a"], "1")
    assert base == derive_id("solve", {"gamma": 0.9}, ["a"], "1")
    assert len({base, derive_id("train", {"gamma": 0.9}, ["a"], "1"), derive_id("solve", {"gamma": 0.99}, ["a"], "1"),
                derive_id("solve", {"gamma": 0.9}, ["b"], "1"), derive_id("solve", {"gamma": 0.9}, ["a"], "2")}) == 5


def test_finished_stage_is_found_for_reuse_and_force_reruns_it(fresh_store):
    assert fresh_store.find_done("explore", {"x": 1}) is None
    sid = fresh_store.start("explore", {"x": 1})
    assert fresh_store.find_done("explore", {"x": 1}) is None  # running is not reusable
    fresh_store.put_artifact(sid, "a.bin", b"old")
    fresh_store.add_metrics(sid, [{"step": 0, "key": "return", "value": -1.0}])
    fresh_store.finish(sid)
    assert fresh_store.find_done("explore", {"x": 1}) == sid
    # a forced rerun starts the same id afresh: old artifacts and metrics go
    assert fresh_store.start("explore", {"x": 1}) == sid
    assert fresh_store.get(sid)["status"] == "running"
    assert fresh_store.artifacts(sid) == [] and fresh_store.metrics(sid) == []


def test_lineage(fresh_store):
    a = fresh_store.start("explore", {})
    b = fresh_store.start("amdp", {}, [a])
    c = fresh_store.start("solve", {}, [b])
    assert fresh_store.get(c)["parents"] == [b]
    assert fresh_store.children(a) == [b]
    assert fresh_store.parents(a) == []


def test_artifacts_are_checked_on_load(fresh_store):
    sid = fresh_store.start("explore", {})
    record = fresh_store.put_artifact(sid, "t.npz", b"payload")
    assert record["size"] == 7 and len(record["sha256"]) == 64
    assert fresh_store.read_artifact(sid, "t.npz") == b"payload"
    (fresh_store.root / record["path"]).write_bytes(b"tampered")
    with pytest.raises(CorruptArtifact, match="checksum"):
        fresh_store.read_artifact(sid, "t.npz")
    (fresh_store.root / record["path"]).unlink()
    with pytest.raises(CorruptArtifact, match="missing"):
        fresh_store.read_artifact(sid, "t.npz")


def test_artifact_writes_are_atomic(fresh_store, monkeypatch):
    sid = fresh_store.start("explore", {})
    fresh_store.put_artifact(sid, "t.bin", b"first")

    def crash(*args):
        raise OSError("disk full")

    monkeypatch.setattr("registry.store.os.replace", crash)
    with pytest.raises(OSError):
        fresh_store.put_artifact(sid, "t.bin", b"second, never complete")
    assert fresh_store.read_artifact(sid, "t.bin") == b"first"
    assert [p.name for p in (fresh_store.root / "artifacts" / sid).iterdir()] == ["t.bin"]  # no temp left


def test_unknown_ids_and_prefixes(fresh_store):
    sid = fresh_store.start("explore", {})
    assert fresh_store.get(sid[:6])["id"] == sid
    with pytest.raises(UnknownStage, match="does not exist"):
        fresh_store.get("nope")


def test_crashed_stage_shows_as_stale(fresh_store):
    sid = fresh_store.start("train", {})
    fresh_store.db.execute("UPDATE stages SET heartbeat = ? WHERE id = ?", [time.time() - STALE_AFTER_S - 1, sid])
    assert fresh_store.get(sid)["status"] == "stale"
    fresh_store.heartbeat(sid)
    assert fresh_store.get(sid)["status"] == "running"


def test_beating_refreshes_the_heartbeat(tmp_path):
    store = RunStore(tmp_path / "s", code_version="t")
    sid = store.start("train", {})
    store.db.execute("UPDATE stages SET heartbeat = 0 WHERE id = ?", [sid])
    store.db.conn.commit()
    with store.beating([sid], every_s=0.05):
        time.sleep(0.3)
    assert store.get(sid)["heartbeat"] > time.time() - 5


def test_schema_is_migrated_once_and_reopens(tmp_path):
    RunStore(tmp_path / "s", code_version="t").close()
    store = RunStore(tmp_path / "s", code_version="t")
    assert store.db.execute("PRAGMA user_version").fetchone()[0] == len(MIGRATIONS)
    assert store.db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"


def test_a_store_of_the_first_schema_is_migrated_with_its_stages(tmp_path):
    """A store written before checkpoints existed (schema 1) opens, keeps its stages, and takes checkpoints."""
    conn = sqlite3.connect(tmp_path / "index.db")
    conn.executescript(MIGRATIONS[0] + ";PRAGMA user_version = 1;")
    conn.execute("INSERT INTO stages (id, kind, config, status, code_version, host, created, started, heartbeat) "
                 "VALUES ('a1', 'train', '{}', 'done', 't', 'h', 0, 0, 0)")
    conn.commit()
    conn.close()
    reader = RunStore(tmp_path, code_version="t", read_only=True)  # read as it is, not migrated
    assert reader.get("a1")["progress"] is None and reader.checkpoint("a1") is None
    assert reader.get("a1")["computed_on"] is None
    assert reader.db.execute("PRAGMA user_version").fetchone()[0] == 1
    reader.close()
    store = RunStore(tmp_path, code_version="t")
    assert store.get("a1")["status"] == "done" and store.get("a1")["progress"] is None
    assert json.loads((tmp_path / "artifacts" / "a1" / "stage.json").read_text())["status"] == "done"  # its record
    sid = store.start("train", {"seed": 0})
    store.put_checkpoint(sid, b"state", {"episode": 3, "episodes": 10})
    assert store.checkpoint(sid) == b"state" and store.get(sid)["progress"] == {"episode": 3, "episodes": 10}
    store.finish(sid, computed_on={"cpu": "x"})
    assert store.get(sid)["computed_on"] == {"cpu": "x"} and store.get("a1")["computed_on"] is None


def test_checkpoints_outlive_a_restart_and_go_when_the_stage_is_done(fresh_store):
    """A new attempt (start) keeps the last checkpoint to continue from; finishing drops it; a damaged one is
    a one-line error that says how to recover."""
    sid = fresh_store.start("train", {"seed": 0})
    assert fresh_store.checkpoint(sid) is None
    fresh_store.put_checkpoint(sid, b"one", {"episode": 1, "episodes": 4})
    fresh_store.put_checkpoint(sid, b"two", {"episode": 2, "episodes": 4})
    fresh_store.fail(sid, "interrupted by the user", status="interrupted")
    assert fresh_store.start("train", {"seed": 0}) == sid
    assert fresh_store.checkpoint(sid) == b"two" and fresh_store.get(sid)["progress"]["episode"] == 2
    (fresh_store.root / "checkpoints" / f"{sid}.ckpt").write_bytes(b"tw0")
    with pytest.raises(CorruptArtifact, match="--force"):
        fresh_store.checkpoint(sid)
    fresh_store.finish(sid)
    assert fresh_store.checkpoint(sid) is None and fresh_store.get(sid)["progress"] is None
    assert not (fresh_store.root / "checkpoints" / f"{sid}.ckpt").exists()


def _writer(path, worker, n):
    store = RunStore(path, code_version="t")
    for i in range(n):
        sid = store.start("explore", {"worker": worker, "i": i})
        store.put_artifact(sid, "a.bin", f"{worker}-{i}".encode())
        store.add_metrics(sid, [{"step": s, "key": "return", "value": float(s)} for s in range(20)])
        store.finish(sid, summary={"i": i})
    store.close()


def test_concurrent_writers(tmp_path):
    path = tmp_path / "shared"
    RunStore(path, code_version="t").close()
    context = multiprocessing.get_context("spawn")
    workers = [context.Process(target=_writer, args=(path, w, 15)) for w in range(4)]
    for p in workers:
        p.start()
    for p in workers:
        p.join(timeout=120)
    assert [p.exitcode for p in workers] == [0, 0, 0, 0]
    store = RunStore(path, code_version="t")
    done = store.stages(status="done")
    assert len(done) == 60
    assert all(store.read_artifact(s["id"], "a.bin") == f"{s['config']['worker']}-{s['config']['i']}".encode()
               for s in done)
    assert sqlite3.connect(path / "index.db").execute("SELECT count(*) FROM metrics").fetchone()[0] == 60 * 20
