"""The run store as the commands meet it: a store that is a file, a damaged index, a damaged or missing
artifact of a reused stage, read-only stores, literal id prefixes; reading never creates a store."""

import gc
import hashlib
import os
import sqlite3
from pathlib import Path

import numpy as np
import pytest

from abshape_cli.errors import AbshapeError
from cli_helpers import SMALL, STORE, assert_user_error, one_line_error, run_json
from registry import CorruptArtifact, RunStore, UnknownStage


def files_state(root: Path) -> dict[str, str]:
    """Every file under ``root`` by sha256, the index included (for stores whose index SQLite cannot read);
    SQLite's own -wal and -shm files aside."""
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and not p.name.endswith(("-wal", "-shm"))}


def settle(root: Path) -> Path:
    """Close the earlier commands' connections (in this process) and checkpoint the WAL, so that everything
    is in the index file itself and nothing writes it later; returns its path."""
    index = root / "index.db"
    gc.collect()
    conn = sqlite3.connect(index)
    conn.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    conn.close()
    for side in ("-wal", "-shm"):
        Path(f"{index}{side}").unlink(missing_ok=True)
    return index






def test_a_store_that_is_a_file_or_cannot_be_made_is_one_line(cli, tmp_path, monkeypatch):
    (tmp_path / "plain").write_text("not a folder")
    for args in (["explore", *SMALL, "--episodes", "2"], ["runs", "list"],
                 ["train", "--method", "dqn", "--episodes", "1"]):
        one_line_error(cli, [*args, "--store", "plain"], "plain")
    assert (tmp_path / "plain").read_text() == "not a folder"
    monkeypatch.setenv("ABSHAPE_STORE", "/proc/x")
    one_line_error(cli, ["explore", *SMALL, "--episodes", "2"], "cannot use /proc/x as a run store")
    one_line_error(cli, ["runs", "list"], "no run store at /proc/x")


@pytest.mark.parametrize("damage", ["random", "first half", "second half"])
def test_a_damaged_index_is_one_line(cli, tmp_path, explored, damage):
    run_json(cli, "train", "--method", "dqn", "--episodes", "2")  # some metrics: more pages to damage
    index = settle(tmp_path / STORE)
    data = index.read_bytes()
    rng = np.random.default_rng(0)
    noise = rng.integers(0, 256, len(data), dtype=np.uint8).tobytes()
    half = len(data) // 2
    index.write_bytes({"random": noise, "first half": noise[:half] + data[half:],
                       "second half": data[:half] + noise[half:]}[damage])
    before = files_state(tmp_path / STORE)
    for args in (["runs", "list"], ["runs", "show", explored["id"]], ["plot", "--out", "fig"],
                 ["runs", "export", explored["id"], "--out", "exp"]):
        code, _, err = cli(*args)
        if damage == "second half" and code == 0:
            continue  # the pages this command reads survived
        assert code == 2 and err.startswith("error:") and len(err.strip().splitlines()) == 1, (args, err)
        assert "unreadable" in err or "damaged" in err or "does not exist" in err, err
    assert files_state(tmp_path / STORE) == before


def test_reading_commands_open_the_store_read_only(cli, tmp_path, explored):
    from abshape_cli.store import existing_store

    run_json(cli, "train", "--method", "dqn", "--episodes", "2")
    root = tmp_path / STORE
    settle(root)
    before = files_state(root)
    for args in (["runs", "list"], ["runs", "show", explored["id"]], ["runs", "export", explored["id"], "--out", "e"],
                 ["plot", "--out", "f", "--window", "1"]):
        run_json(cli, *args)
    assert files_state(root) == before
    with existing_store(root, read_only=True) as store:
        assert store.get(explored["id"][:6])["status"] == "done"
        with pytest.raises(sqlite3.OperationalError, match="readonly"):
            store.db.execute("DELETE FROM stages")


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes to read-only folders anyway")
def test_reading_commands_work_on_a_store_nobody_may_write(cli, tmp_path, explored):
    root = tmp_path / STORE
    paths = [root, *root.rglob("*")]
    for path in paths:
        path.chmod(0o555 if path.is_dir() else 0o444)
    try:
        assert [r["id"] for r in run_json(cli, "runs", "list")] == [explored["id"]]
        assert run_json(cli, "runs", "show", explored["id"])["status"] == "done"
    finally:
        for path in paths:
            path.chmod(0o755 if path.is_dir() else 0o644)


def test_id_prefixes_are_not_sql_patterns(cli, tmp_path, explored):
    for prefix in ("%", "_", explored["id"][:2] + "%", "_" * 4, explored["id"][:3] + "_"):
        assert_user_error(cli, tmp_path / STORE, ["runs", "show", prefix], "does not exist")
    assert run_json(cli, "runs", "show", explored["id"][:5].upper())["id"] == explored["id"]


def test_the_store_compares_prefixes_literally(fresh_store):
    sid = fresh_store.start("k", {"a": 1})
    assert fresh_store.get(sid[:4])["id"] == sid
    for pattern in ("%", sid[:2] + "_" + sid[3:6], "_"):
        with pytest.raises(UnknownStage):
            fresh_store.get(pattern)


def test_a_truncated_artifact_of_a_reused_stage_is_found(cli, tmp_path):
    args = ["train", "--method", "dqn", "--episodes", "2"]
    [run] = run_json(cli, *args)
    weights = tmp_path / STORE / "artifacts" / run["id"] / "q_network.pt"
    whole = weights.read_bytes()
    weights.write_bytes(whole[: len(whole) // 2])
    assert_user_error(cli, tmp_path / STORE, args, "--force")
    weights.write_bytes(bytes(len(whole)))  # the right size, the wrong bytes: the checksum finds it
    assert_user_error(cli, tmp_path / STORE, args, "fails its checksum")
    [again] = run_json(cli, *args, "--force")
    assert again["id"] == run["id"] and weights.read_bytes() == whole  # the same seed gives the same weights
    [reused] = run_json(cli, *args)
    assert reused["reused"]


def test_a_missing_artifact_of_a_reused_exploration_is_found(cli, tmp_path, explored):
    (tmp_path / STORE / "artifacts" / explored["id"] / "transitions.npz").unlink()
    assert_user_error(cli, tmp_path / STORE, ["explore", *SMALL, "--episodes", "2", "--seed", "1"], "is missing")


def test_verify_checks_sizes_and_small_checksums(fresh_store):
    sid = fresh_store.start("k", {})
    record = fresh_store.put_artifact(sid, "a.bin", b"12345678")
    fresh_store.finish(sid)
    fresh_store.verify(sid)
    path = fresh_store.root / record["path"]
    path.write_bytes(b"87654321")
    with pytest.raises(CorruptArtifact, match="checksum"):
        fresh_store.verify(sid)
    fresh_store.verify(sid, hash_limit=4)  # a large artifact: its size only
    path.write_bytes(b"1234")
    with pytest.raises(CorruptArtifact, match="is 4 bytes, its record says 8"):
        fresh_store.verify(sid, hash_limit=4)


def test_a_truncated_run_store_memory_case_is_untouched():
    """The in-memory store (tests, dry runs) still opens and migrates."""
    with RunStore(memory=True, code_version="t") as store:
        assert store.stages() == []


def test_reading_a_store_from_elsewhere_never_creates_one(tmp_path, monkeypatch):
    import abshape_cli as abshape
    from abshape_cli.store import existing_store, open_store

    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("ABSHAPE_STORE", raising=False)
    with pytest.raises(AbshapeError, match="no run store at abshape-runs"):
        existing_store()
    with pytest.raises(AbshapeError, match="no run store"):
        abshape.load_potential("deadbeef")
    assert list(tmp_path.iterdir()) == []
    open_store().close()  # the writer's entry point creates it
    assert (tmp_path / STORE / "index.db").exists()
    assert existing_store().stages() == []
