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
CHECKPOINT_DIR = "checkpoints"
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
    # a running stage's checkpoint: how far it got (JSON, the caller's) and the checkpoint file's sha256
    """
    ALTER TABLE stages ADD COLUMN progress TEXT;
    ALTER TABLE stages ADD COLUMN checkpoint_sha256 TEXT;
    """,
    # where a finished stage was computed (JSON, the caller's): ``host`` is the machine that recorded it
    """
    ALTER TABLE stages ADD COLUMN computed_on TEXT;
    """,
)


READABLE_FROM = 1
"""The oldest schema a read-only store is read in without migrating: the later migrations only add columns,
which reading takes as empty. (A read-only open cannot migrate; a user upgrading abshape can still list and
plot a colleague's store.)"""


class StoreError(Exception):
    """A problem the user can fix: the message says what to do."""


class UnknownStage(StoreError):
    pass


class CorruptArtifact(StoreError):
    pass


class UnreadableStore(StoreError):
    """The store's folder or index cannot be opened or read: not a folder, no permission, not a database."""


HASH_ON_VERIFY = 64 * 2 ** 20
"""Artifacts up to this size are hashed by :meth:`RunStore.verify` (a few tens of milliseconds); larger ones
(network weights, frame sets) are checked by size only there, and by sha256 whenever they are read."""


def canonical_json(value: Any) -> str:
    """JSON with sorted keys and no whitespace: equal configurations give equal text."""
    return json.dumps(value, sort_keys=True, separators=(",", ":"), allow_nan=False)


def derive_id(kind: str, config: dict, parents: Sequence[str], code_version: str) -> str:
    """A stage's id: a hash of what determines its result, so the same request finds the same stage."""
    text = canonical_json([kind, config, sorted(parents), code_version])
    return hashlib.sha256(text.encode()).hexdigest()[:ID_LENGTH]


_UMASK = os.umask(0o022)
os.umask(_UMASK)  # read once: the process's umask, which artifacts are created under as any file is


def _atomic_write(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, 0o666 & ~_UMASK)  # mkstemp's 0600 would hide a shared store's artifacts from its readers
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


class RunStore:
    """A store at ``path`` (a folder: ``index.db`` and ``artifacts/``), or in memory for tests.

    ``read_only``: open an existing store for reading only (SQLite's ``mode=ro``): nothing is created,
    migrated or switched to WAL, so a store on a read-only disk, or one the user may not write, can be read.
    A store that cannot be opened or read raises :class:`UnreadableStore`, saying why."""

    def __init__(self, path: str | Path | None = None, *, memory: bool = False, code_version: str,
                 read_only: bool = False):
        if (path is None) == (not memory):
            raise ValueError("Expect exactly one of path or memory=True")
        self.code_version = code_version
        self.read_only = read_only and not memory
        self._tmp: str | None
        if path is None:  # memory=True: checked above
            self._tmp = tempfile.mkdtemp(prefix="abshape-store-")
            self.root = Path(self._tmp)
            self.db = sqlite_utils.Database(sqlite3.connect(":memory:"))
            self._migrate()
            return
        self._tmp = None
        self.root = Path(path)
        index = self.root / DB_NAME
        try:
            if self.read_only:
                self.db = sqlite_utils.Database(self._connect_read_only(index))
                self._check_schema()
            else:
                self.root.mkdir(parents=True, exist_ok=True)
                # timeout is SQLite's busy timeout: concurrent writers wait instead of failing.
                self.db = sqlite_utils.Database(sqlite3.connect(index, timeout=30.0))
                self.db.enable_wal()
                self._migrate()
                self._check_schema()
        except OSError as error:
            raise UnreadableStore(f"cannot use {self.root} as a run store: {error.strerror or error}; give the path "
                                  "of a folder you may write (--store PATH)") from None
        except sqlite3.DatabaseError as error:
            if not self.read_only and ("readonly" in str(error) or not os.access(self.root, os.W_OK)):
                raise UnreadableStore(f"cannot write the run store at {self.root} ({error}): it is read-only to "
                                      "you; reading it (runs, plot) still works; give another --store to write "
                                      "stages") from None
            raise UnreadableStore(f"the run store's index {index} is unreadable ({error}): it is damaged or not a "
                                  "run store; move it away (a new store starts empty) or restore it from a "
                                  "backup") from None

    def _connect_read_only(self, index: Path) -> sqlite3.Connection:
        """``index`` opened read-only. A WAL database needs its ``-shm`` file; where the folder is read-only
        and that file is gone, SQLite can only read the file as immutable (no writer can exist there)."""
        if not index.is_file():
            raise sqlite3.OperationalError(f"there is no {DB_NAME}")
        uri = index.resolve().as_uri()
        try:
            conn = sqlite3.connect(f"{uri}?mode=ro", uri=True, timeout=30.0)
            conn.execute("SELECT count(*) FROM sqlite_master").fetchone()
            return conn
        except sqlite3.OperationalError:
            if os.access(self.root, os.W_OK):
                raise
            conn = sqlite3.connect(f"{uri}?mode=ro&immutable=1", uri=True)
            conn.execute("SELECT count(*) FROM sqlite_master").fetchone()
            return conn

    def _check_schema(self) -> None:
        """Read the index once, so a damaged file is found when the store is opened, not mid-command."""
        version = self.db.execute("PRAGMA user_version").fetchone()[0]
        if version > len(MIGRATIONS):
            raise sqlite3.DatabaseError(f"its schema version {version} is newer than this code's "
                                        f"{len(MIGRATIONS)}; upgrade abshape")
        if version < (READABLE_FROM if self.read_only else len(MIGRATIONS)):
            raise sqlite3.DatabaseError("its schema is older than this code's; open it once for writing to "
                                        "migrate it")
        for table in ("stages", "lineage", "artifacts", "metrics"):
            self.db.execute(f"SELECT * FROM {table} LIMIT 1").fetchall()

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
                    "duration_s": None, "error": None, "summary": None, "computed_on": None,
                },
                pk="id",
            )
            self.db.table("lineage").insert_all(({"child": sid, "parent": p} for p in parents), pk=("child", "parent"))
        for rel in old_paths:
            (self.root / rel).unlink(missing_ok=True)
        # an earlier attempt killed while writing (SIGKILL skips _atomic_write's cleanup) left temporary files
        for tmp in (self.root / ARTIFACT_DIR / sid).glob(".*.tmp"):
            tmp.unlink(missing_ok=True)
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
            # bounded: a beat waiting on a lock must not hold up an exit (Ctrl-C answers within seconds);
            # the thread is a daemon, and a late beat only refreshes a heartbeat
            thread.join(timeout=1.0)

    def finish(self, stage_id: str, *, summary: dict | None = None, duration_s: float | None = None,
               computed_on: dict | None = None) -> None:
        """Mark a stage done (its checkpoint is no longer needed); ``duration_s`` defaults to the time since
        ``start``. ``computed_on`` describes the machine that computed it (the caller's dict): ``host`` names the
        one that recorded it, which may be another (a cluster's driver)."""
        now = time.time()
        row = self.get(stage_id)
        duration = now - row["started"] if duration_s is None else duration_s
        self.db.table("stages").update(
            stage_id,
            {"status": "done", "finished": now, "heartbeat": now, "duration_s": duration,
             "summary": canonical_json(summary or {}),
             "computed_on": None if computed_on is None else canonical_json(computed_on)},
        )
        self.drop_checkpoint(stage_id)

    # -- checkpoints: a running stage's resumable state, kept across attempts until it is done ---------

    def _checkpoint_path(self, stage_id: str) -> Path:
        return self.root / CHECKPOINT_DIR / f"{stage_id}.ckpt"

    def put_checkpoint(self, stage_id: str, data: bytes, progress: dict) -> None:
        """Keep ``data`` as the stage's checkpoint (replacing the last one, atomically) and ``progress``
        (how far it got) in its row. ``start`` keeps both, so a new attempt can continue from them."""
        _atomic_write(self._checkpoint_path(stage_id), data)
        self.db.table("stages").update(stage_id, {"progress": canonical_json(progress),
                                                  "checkpoint_sha256": hashlib.sha256(data).hexdigest()})

    def checkpoint(self, stage_id: str) -> bytes | None:
        """The stage's last checkpoint, checked against its sha256, or None."""
        row = self._row(stage_id)
        if row is None or row.get("checkpoint_sha256") is None:
            return None
        path = self._checkpoint_path(stage_id)
        try:
            data = path.read_bytes()
        except FileNotFoundError:
            data = b""
        if hashlib.sha256(data).hexdigest() != row["checkpoint_sha256"]:
            raise CorruptArtifact(f"checkpoint {path} of stage {stage_id} is missing or damaged; rerun the same "
                                  "command with --force to start that stage again")
        return data

    def drop_checkpoint(self, stage_id: str) -> None:
        if self.read_only:
            return
        with self.db.conn:
            self.db.execute("UPDATE stages SET progress = NULL, checkpoint_sha256 = NULL WHERE id = ?", [stage_id])
        self._checkpoint_path(stage_id).unlink(missing_ok=True)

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
        """A stage as a dict (config and summary decoded); a unique id prefix is enough. The prefix is
        compared literally (``%`` and ``_`` are characters, not patterns), ignoring case as ids are hex."""
        rows = list(self.db["stages"].rows_where("lower(substr(id, 1, ?)) = lower(?)",
                                                 [len(id_or_prefix), id_or_prefix], limit=2)) if id_or_prefix else []
        if len(rows) != 1:
            what = "matches several stages; give more characters" if rows else "does not exist"
            raise UnknownStage(f"run id '{id_or_prefix}' {what} (see `abshape runs list`)")
        return self._decode(rows[0])

    def _decode(self, row: dict) -> dict:
        row = dict(row)
        row["config"] = json.loads(row["config"])
        row["summary"] = json.loads(row["summary"]) if row["summary"] else None
        # absent from an older store read without migrating: no checkpoints, no machine recorded there
        row["progress"] = json.loads(row["progress"]) if row.get("progress") else None
        row["computed_on"] = json.loads(row["computed_on"]) if row.get("computed_on") else None
        row.pop("checkpoint_sha256", None)  # the store's own check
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

    def verify(self, stage_id: str, hash_limit: int = HASH_ON_VERIFY) -> None:
        """Check that every artifact of a stage is there with its recorded size, and its sha256 where it is
        at most ``hash_limit`` bytes: a cheap check before a finished stage is reused without being read.
        Raises :class:`CorruptArtifact` saying which file and how to recover."""
        for row in self.artifacts(stage_id):
            path = self.root / row["path"]
            try:
                size = path.stat().st_size
            except FileNotFoundError:
                raise CorruptArtifact(f"artifact {path} of finished stage {stage_id} is missing; rerun the same "
                                      "command with --force to compute that stage again") from None
            if size != row["size"]:
                raise CorruptArtifact(f"artifact {path} of finished stage {stage_id} is {size} bytes, its record says "
                                      f"{row['size']}: it is damaged; rerun the same command with --force to "
                                      "compute that stage again")
            if size <= hash_limit and hashlib.sha256(path.read_bytes()).hexdigest() != row["sha256"]:
                raise CorruptArtifact(f"artifact {path} of finished stage {stage_id} fails its checksum; rerun the "
                                      "same command with --force to compute that stage again")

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
        except OSError as error:
            raise UnreadableStore(f"cannot read artifact {path}: {error.strerror or error}") from None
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
