"""A lost index is refused, not silently replaced, and rebuilt from the stages' own records; a store that is
read-only, full, or has a file where a folder belongs says so in one line (not "damaged")."""

from __future__ import annotations

import errno
import json
import sqlite3

import pytest

from registry import BadLayout, LostIndex, NoSpace, ReadOnlyStore, RunStore, StoreError, store_error
from registry.store import MIGRATIONS


def _fill(path) -> dict[str, dict]:
    """A store with a chain of two finished stages and one left running; returns what it holds."""
    store = RunStore(path, code_version="t")
    a = store.start("explore", {"episodes": 5}, seed=1)
    store.put_artifact(a, "t.npz", b"transitions")
    store.add_metrics(a, [{"step": s, "key": "return", "value": -1.5 * s} for s in range(4)]
                      + [{"step": 0, "key": "nan", "value": float("nan")}])
    store.finish(a, summary={"states": 7}, computed_on={"cpu": "x"})
    b = store.start("solve", {"gamma": 0.9}, [a])
    store.put_artifact(b, "values.npz", b"values")
    store.add_metrics(b, [{"step": 0, "key": "delta", "value": 0.25}])
    store.finish(b)
    c = store.start("train", {"seed": 0}, [b], seed=0)
    store.put_artifact(c, "partial.bin", b"unfinished")
    held = {sid: {**store.get(sid), "metrics": store.metrics(sid), "artifacts": store.artifacts(sid)} for sid in (a, b)}
    store.close()
    return held


def _same(store: RunStore, held: dict[str, dict]) -> None:
    for sid, before in held.items():
        after = {**store.get(sid), "metrics": store.metrics(sid), "artifacts": store.artifacts(sid)}
        assert after == before  # (SQLite keeps a NaN as NULL: it comes back as None, as before)
        store.verify(sid)


def test_a_finished_stage_keeps_its_record_beside_its_artifacts(tmp_path):
    held = _fill(tmp_path / "s")
    a = next(iter(held))
    record = json.loads((tmp_path / "s" / "artifacts" / a / "stage.json").read_text())
    assert {k: record[k] for k in ("id", "kind", "config", "parents", "seed", "status", "code_version", "summary",
                                   "computed_on")} == {
        "id": a, "kind": "explore", "config": {"episodes": 5}, "parents": [], "seed": 1, "status": "done",
        "code_version": "t", "summary": {"states": 7}, "computed_on": {"cpu": "x"}}
    assert [r["name"] for r in record["artifacts"]] == ["t.npz"] and record["metrics"]["rows"] == 5
    assert record["owner"]["pid"] and record["duration_s"] >= 0 and record["finished"] >= record["started"]
    assert (tmp_path / "s" / "artifacts" / a / "metrics.jsonl").read_text().count("\n") == 5
    with RunStore(tmp_path / "s", code_version="t") as store:
        assert [r["name"] for r in store.artifacts(a)] == ["t.npz"]  # the records are the store's, not artifacts
        with pytest.raises(ValueError, match="stage.json"):
            store.put_artifact(store.start("x", {}), "stage.json", b"{}")
        store.start("explore", {"episodes": 5})  # a new attempt: no longer done, so no longer recorded
        assert not (tmp_path / "s" / "artifacts" / a / "stage.json").exists()


@pytest.mark.parametrize("loss", ["deleted", "emptied"])
def test_a_lost_index_is_refused_and_rebuilt_from_the_stages(tmp_path, loss):
    root = tmp_path / "s"
    held = _fill(root)
    index = root / "index.db"
    for side in ("-wal", "-shm"):
        (root / f"index.db{side}").unlink(missing_ok=True)
    index.unlink() if loss == "deleted" else index.write_bytes(b"")
    files = sorted(p for p in root.rglob("*") if p.is_file())
    for read_only in (False, True):
        with pytest.raises(LostIndex, match=r"holds stages .* rebuild it from them with `abshape runs rebuild-index"):
            RunStore(root, code_version="t", read_only=read_only)
    assert sorted(p for p in root.rglob("*") if p.is_file()) == files  # no new index beside them
    assert (index.exists(), index.stat().st_size if index.exists() else None) == \
        ((False, None) if loss == "deleted" else (True, 0))

    report = RunStore.rebuild_index(root)
    assert report["stages"] == 2 and report["metrics"] == 6 and report["damaged"] == []
    assert len(report["skipped"]) == 1  # the stage that never finished
    with RunStore(root, code_version="t") as store:
        _same(store, held)
        assert len(store.stages()) == 2
        b = list(held)[1]
        assert store.get(b)["parents"] == [list(held)[0]]
        assert store.find_done("solve", {"gamma": 0.9}, [list(held)[0]]) == b
    with pytest.raises(StoreError, match="exists .* move it away first"):
        RunStore.rebuild_index(root)


def test_a_rebuilt_index_names_a_stage_whose_files_are_damaged(tmp_path):
    root = tmp_path / "s"
    held = _fill(root)
    a = next(iter(held))
    (root / "artifacts" / a / "t.npz").write_bytes(b"short")
    (root / "index.db").unlink()
    assert RunStore.rebuild_index(root)["damaged"] == [a]


def test_an_empty_index_without_stages_is_a_new_store(tmp_path):
    (tmp_path / "s").mkdir()
    (tmp_path / "s" / "index.db").write_bytes(b"")
    with RunStore(tmp_path / "s", code_version="t") as store:
        assert store.stages() == []


def test_messages_for_a_read_only_or_full_store(tmp_path, monkeypatch):
    root = tmp_path / "s"
    _fill(root)
    reader = RunStore(root, code_version="t", read_only=True)  # SQLite's mode=ro: as a store nobody may write
    with pytest.raises(ReadOnlyStore, match=f"the run store at {root} is read-only: .*reading it .* still works"):
        reader.start("explore", {"episodes": 9})
    reader.close()

    store = RunStore(root, code_version="t")
    sid = store.start("explore", {"episodes": 9})

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device", "x.tmp")

    with monkeypatch.context() as patch:
        patch.setattr("registry.store.os.fsync", full)
        with pytest.raises(NoSpace, match=f"^no space left on the device of {root}: free space and rerun; finished "
                                          "stages are kept$"):
            store.put_artifact(sid, "a.bin", b"data")
    assert store.artifacts(sid) == [] and not list((root / "artifacts" / sid).glob(".*.tmp"))
    store.close()

    for error, kind, text in [
        (OSError(errno.ENOSPC, "No space left on device"), NoSpace, "no space left on the device of S"),
        (sqlite3.OperationalError("database or disk is full"), NoSpace, "no space left on the device of S"),
        (OSError(errno.EROFS, "Read-only file system", "S/index.db"), ReadOnlyStore, "the run store at S is read-only"),
        (sqlite3.OperationalError("attempt to write a readonly database"), ReadOnlyStore, "is read-only"),
        (sqlite3.DatabaseError("database disk image is malformed"), StoreError, "damaged"),
    ]:
        mapped = store_error(error, "S")
        assert isinstance(mapped, kind) and text in str(mapped) and "\n" not in str(mapped), mapped
        if kind is not StoreError:
            assert "damaged" not in str(mapped) and "backup" not in str(mapped)


@pytest.mark.parametrize("folder", ["artifacts", "checkpoints"])
def test_a_file_where_the_store_keeps_a_folder_is_one_line(tmp_path, folder):
    root = tmp_path / "s"
    RunStore(root, code_version="t").close()
    (root / folder).write_text("not a folder")
    with pytest.raises(BadLayout, match=f"{root / folder} is a file, not a folder: .* move that file away"):
        RunStore(root, code_version="t")


def test_a_full_disk_while_opening_is_not_called_damage(tmp_path, monkeypatch):
    def full(self, *args, **kwargs):
        raise sqlite3.OperationalError("database or disk is full")

    monkeypatch.setattr(RunStore, "_migrate", full)
    with pytest.raises(NoSpace, match="no space left on the device"):
        RunStore(tmp_path / "s", code_version="t")


def test_an_older_store_is_read_and_its_finished_stages_get_records_when_migrated(tmp_path):
    """A store of schema 3 (before owners and records) reads as it is, and a writing open writes the records
    of its finished stages, so that its index too can be rebuilt."""
    conn = sqlite3.connect(tmp_path / "index.db")
    for number in range(3):
        conn.executescript(MIGRATIONS[number])
    conn.execute("PRAGMA user_version = 3")
    conn.execute("INSERT INTO stages (id, kind, config, status, code_version, host, created, started, heartbeat, "
                 "summary) VALUES ('a1', 'train', '{}', 'done', 't', 'h', 0, 0, 0, '{}')")
    conn.execute("INSERT INTO metrics VALUES ('a1', 0, 'return', 2.0)")
    conn.commit()
    conn.close()
    with RunStore(tmp_path, code_version="t", read_only=True) as reader:
        assert reader.get("a1")["status"] == "done"
    RunStore(tmp_path, code_version="t").close()
    assert json.loads((tmp_path / "artifacts" / "a1" / "stage.json").read_text())["metrics"]["rows"] == 1
    for path in tmp_path.glob("index.db*"):
        path.unlink()
    RunStore.rebuild_index(tmp_path)
    with RunStore(tmp_path, code_version="t") as store:
        assert store.metrics("a1") == [{"step": 0, "key": "return", "value": 2.0}]
