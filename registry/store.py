"""An SQLite-indexed store of stages and their artifacts.

A *stage* is one unit of work (an exploration, a solve, a training run): a row with its kind, full
configuration, parents, status, timings and summary. Its *artifacts* are files beside the database,
written atomically and checked by sha256 when read back. Per-step numbers go to a long-format
``metrics`` table (``stage_id, step, key, value``).

The store knows nothing of what a stage computes: callers pass dicts in and get dicts out.

>>> store = RunStore(memory=True, code_version="test")
>>> sid = store.start("square", {"x": 3})
>>> _ = store.put_artifact(sid, "result.txt", b"9")
>>> store.finish(sid, summary={"value": 9})
>>> store.get(sid)["status"], store.read_artifact(sid, "result.txt")
('done', b'9')
>>> store.find_done("square", {"x": 3}) == sid
True
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import socket
import sqlite3
import tempfile
import threading
import time
from collections.abc import Iterable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import sqlite_utils

DB_NAME = "index.db"
ARTIFACT_DIR = "artifacts"
ID_LENGTH = 16
# A running stage whose heartbeat is older than this is shown as "stale": its process has most
# likely died. Writers beat every few seconds, so a minute leaves a wide margin.
STALE_AFTER_S = 60.0

# Numbered migrations: migration i brings the schema from user_version i to i + 1.
MIGRATIONS: tuple[str, ...] = (
    """
    CREATE TABLE stages (
        id TEXT PRIMARY KEY,
        kind TEXT NOT NULL,
        config TEXT NOT NULL,
        seed INTEGER,
        status TEXT NOT NULL,
        code_version TEXT NOT NULL,
        host TEXT NOT NULL,
        created REAL NOT NULL,
        started REAL NOT NULL,
        finished REAL,
        heartbeat REAL NOT NULL,
        duration_s REAL,
        error TEXT,
        summary TEXT
    );
    CREATE INDEX stages_kind ON stages(kind, created);
    CREATE TABLE lineage (
        child TEXT NOT NULL,
        parent TEXT NOT NULL,
        PRIMARY KEY (child, parent)
    );
    CREATE TABLE artifacts (
        stage_id TEXT NOT NULL,
        name TEXT NOT NULL,
        path TEXT NOT NULL,
        sha256 TEXT NOT NULL,
        size INTEGER NOT NULL,
        PRIMARY KEY (stage_id, name)
    );
    CREATE TABLE metrics (
        stage_id TEXT NOT NULL,
        step INTEGER NOT NULL,
        key TEXT NOT NULL,
        value REAL
    );
    CREATE INDEX metrics_stage ON metrics(stage_id, key, step);
    """,
)


class StoreError(Exception):
    """A problem the user can fix: the message says what to do."""


class UnknownStage(StoreError):
    pass


class CorruptArtifact(StoreError):
    pass


def canonical_json(value: Any) -> str:
    """JSON with sorted keys and no whitespace: equal configurations give equal text."""
    return json.dumps(value, sort_keys=True, separators=(",", ":"), allow_nan=False)


def derive_id(kind: str, config: dict, parents: Sequence[str], code_version: str) -> str:
    """A stage's id: a hash of what determines its result, so the same request finds the same stage."""
    text = canonical_json([kind, config, sorted(parents), code_version])
    return hashlib.sha256(text.encode()).hexdigest()[:ID_LENGTH]


def _atomic_write(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


class RunStore:
    """A store at ``path`` (a folder: ``index.db`` and ``artifacts/``), or in memory for tests."""

    def __init__(self, path: str | Path | None = None, *, memory: bool = False, code_version: str):
        if (path is None) == (not memory):
            raise ValueError("Expect exactly one of path or memory=True")
        self.code_version = code_version
        self._tmp: str | None
        if path is None:  # memory=True: checked above
            self._tmp = tempfile.mkdtemp(prefix="abshape-store-")
            self.root = Path(self._tmp)
            conn = sqlite3.connect(":memory:")
        else:
            self._tmp = None
            self.root = Path(path)
            self.root.mkdir(parents=True, exist_ok=True)
            # timeout is SQLite's busy timeout: concurrent writers wait instead of failing.
            conn = sqlite3.connect(self.root / DB_NAME, timeout=30.0)
        self.db = sqlite_utils.Database(conn)
        if not memory:
            self.db.enable_wal()
        self._migrate()

    def close(self) -> None:
        self.db.close()
        if self._tmp:
            shutil.rmtree(self._tmp, ignore_errors=True)

    def __enter__(self) -> RunStore:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _migrate(self) -> None:
        with self.db.conn:
            self.db.execute("BEGIN IMMEDIATE")
            version = self.db.execute("PRAGMA user_version").fetchone()[0]
            for number in range(version, len(MIGRATIONS)):
                for statement in MIGRATIONS[number].split(";"):
                    if statement.strip():
                        self.db.execute(statement)
                self.db.execute(f"PRAGMA user_version = {number + 1}")

    # -- stages ------------------------------------------------------------------------------------

    def stage_id(self, kind: str, config: dict, parents: Sequence[str] = ()) -> str:
        return derive_id(kind, config, parents, self.code_version)

    def find_done(self, kind: str, config: dict, parents: Sequence[str] = ()) -> str | None:
        """The id of the finished stage for this request, or None."""
        sid = self.stage_id(kind, config, parents)
        row = self._row(sid)
        return sid if row is not None and row["status"] == "done" else None

    def start(self, kind: str, config: dict, parents: Sequence[str] = (), *, seed: int | None = None) -> str:
        """Record a stage as running (replacing any earlier attempt at the same id) and return its id."""
        sid = self.stage_id(kind, config, parents)
        now = time.time()
        old_paths = [row["path"] for row in self.db["artifacts"].rows_where("stage_id = ?", [sid])]
        with self.db.conn:
            for table, column in (("artifacts", "stage_id"), ("metrics", "stage_id"), ("lineage", "child")):
                self.db.execute(f"DELETE FROM {table} WHERE {column} = ?", [sid])
            self.db.table("stages").upsert(
                {
                    "id": sid, "kind": kind, "config": canonical_json(config), "seed": seed,
                    "status": "running", "code_version": self.code_version, "host": socket.gethostname(),
                    "created": now, "started": now, "finished": None, "heartbeat": now,
                    "duration_s": None, "error": None, "summary": None,
                },
                pk="id",
            )
            self.db.table("lineage").insert_all(({"child": sid, "parent": p} for p in parents), pk=("child", "parent"))
        for rel in old_paths:
            (self.root / rel).unlink(missing_ok=True)
        return sid

    def heartbeat(self, *stage_ids: str) -> None:
        with self.db.conn:
            for sid in stage_ids:
                self.db.execute("UPDATE stages SET heartbeat = ? WHERE id = ?", [time.time(), sid])

    @contextmanager
    def beating(self, stage_ids: Sequence[str], every_s: float = 5.0) -> Iterator[None]:
        """Keep the stages' heartbeats fresh from a background thread while the block runs, so a
        stage whose process died shows as stale. The thread uses its own connection."""
        if self._tmp or not stage_ids:  # an in-memory store lives and dies with this process
            yield
            return
        stop = threading.Event()

        def beat() -> None:
            conn = sqlite3.connect(self.root / DB_NAME, timeout=30.0)
            try:
                while not stop.wait(every_s):
                    with conn:
                        conn.executemany("UPDATE stages SET heartbeat = ? WHERE id = ?",
                                         [(time.time(), sid) for sid in stage_ids])
            finally:
                conn.close()

        thread = threading.Thread(target=beat, daemon=True)
        thread.start()
        try:
            yield
        finally:
            stop.set()
            thread.join()

    def finish(self, stage_id: str, *, summary: dict | None = None, duration_s: float | None = None) -> None:
        """Mark a stage done; ``duration_s`` defaults to the time since ``start``."""
        now = time.time()
        row = self.get(stage_id)
        duration = now - row["started"] if duration_s is None else duration_s
        self.db.table("stages").update(
            stage_id,
            {"status": "done", "finished": now, "heartbeat": now, "duration_s": duration,
             "summary": canonical_json(summary or {})},
        )

    def fail(self, stage_id: str, error: str, *, status: str = "failed") -> None:
        """Mark a stage ``failed`` (or ``interrupted``: stopped by the user, to be continued by a rerun)."""
        if status not in ("failed", "interrupted"):
            raise ValueError(f"Expect status failed or interrupted, actually: {status!r}")
        now = time.time()
        self.db.table("stages").update(stage_id,
                                       {"status": status, "finished": now, "heartbeat": now, "error": error})

    def _row(self, stage_id: str) -> dict | None:
        rows = list(self.db["stages"].rows_where("id = ?", [stage_id]))
        return rows[0] if rows else None

    def get(self, id_or_prefix: str) -> dict:
        """A stage as a dict (config and summary decoded); a unique id prefix is enough."""
        rows = list(self.db["stages"].rows_where("id LIKE ?", [id_or_prefix + "%"], limit=2)) if id_or_prefix else []
        if len(rows) != 1:
            what = "matches several stages; give more characters" if rows else "does not exist"
            raise UnknownStage(f"run id '{id_or_prefix}' {what} (see `abshape runs list`)")
        return self._decode(rows[0])

    def _decode(self, row: dict) -> dict:
        row = dict(row)
        row["config"] = json.loads(row["config"])
        row["summary"] = json.loads(row["summary"]) if row["summary"] else None
        if row["status"] == "running" and time.time() - row["heartbeat"] > STALE_AFTER_S:
            row["status"] = "stale"
        row["parents"] = self.parents(row["id"])
        return row

    def stages(self, kind: str | None = None, status: str | None = None) -> list[dict]:
        """Stages, newest first, optionally of one kind and status."""
        where, args = [], []
        if kind:
            where.append("kind = ?")
            args.append(kind)
        rows = self.db["stages"].rows_where(" AND ".join(where) or None, args, order_by="created DESC")
        decoded = [self._decode(row) for row in rows]
        return [row for row in decoded if status is None or row["status"] == status]

    def parents(self, stage_id: str) -> list[str]:
        return [row["parent"] for row in self.db["lineage"].rows_where("child = ?", [stage_id], order_by="parent")]

    def children(self, stage_id: str) -> list[str]:
        return [row["child"] for row in self.db["lineage"].rows_where("parent = ?", [stage_id], order_by="child")]

    # -- artifacts ---------------------------------------------------------------------------------

    def put_artifact(self, stage_id: str, name: str, data: bytes) -> dict:
        """Write ``data`` atomically (temporary file + rename) and index it with its sha256."""
        if "/" in name or name.startswith("."):
            raise ValueError(f"Expect a plain file name, actually: {name!r}")
        rel = f"{ARTIFACT_DIR}/{stage_id}/{name}"
        _atomic_write(self.root / rel, data)
        record = {"stage_id": stage_id, "name": name, "path": rel,
                  "sha256": hashlib.sha256(data).hexdigest(), "size": len(data)}
        self.db.table("artifacts").upsert(record, pk=("stage_id", "name"))
        return record

    def artifacts(self, stage_id: str) -> list[dict]:
        return list(self.db["artifacts"].rows_where("stage_id = ?", [stage_id], order_by="name"))

    def read_artifact(self, stage_id: str, name: str) -> bytes:
        """An artifact's bytes, after checking them against the recorded sha256."""
        rows = list(self.db["artifacts"].rows_where("stage_id = ? AND name = ?", [stage_id, name]))
        if not rows:
            raise UnknownStage(f"stage {stage_id} has no artifact '{name}'; rerun the stage with --force")
        path = self.root / rows[0]["path"]
        try:
            data = path.read_bytes()
        except FileNotFoundError:
            raise CorruptArtifact(f"artifact {path} is missing; rerun stage {stage_id} with --force") from None
        if hashlib.sha256(data).hexdigest() != rows[0]["sha256"]:
            raise CorruptArtifact(f"artifact {path} fails its checksum; rerun stage {stage_id} with --force")
        return data

    # -- metrics -----------------------------------------------------------------------------------

    def add_metrics(self, stage_id: str, rows: Iterable[dict]) -> None:
        """Append long-format rows ``{"step", "key", "value"}``."""
        with self.db.conn:
            self.db.conn.executemany(
                "INSERT INTO metrics (stage_id, step, key, value) VALUES (?, ?, ?, ?)",
                ((stage_id, int(r["step"]), r["key"], r["value"]) for r in rows),
            )

    def metrics(self, stage_id: str) -> list[dict]:
        return list(self.db["metrics"].rows_where("stage_id = ?", [stage_id], order_by="key, step",
                                                  select="step, key, value"))
