"""An SQLite-indexed store of stages and their artifacts.

A *stage* is one unit of work (an exploration, a solve, a training run): a row with its kind, full
configuration, parents, status, timings and summary. Its *artifacts* are files beside the database,
written atomically and checked by sha256 when read back. Per-step numbers go to a long-format
``metrics`` table (``stage_id, step, key, value``).

The store knows nothing of what a stage computes: callers pass dicts in and get dicts out.

One stage has one writer: :meth:`RunStore.start` claims the stage for this ``RunStore`` (its *owner*:
host, pid and a random token) in one transaction, and refuses (:class:`StageBusy`) while another live
process holds it. Only the holder may write the stage's artifacts, metrics, checkpoint and end
(:class:`NotHolder` otherwise). A finished stage's folder holds ``stage.json`` (its whole row and its
artifacts' checksums) and ``metrics.jsonl``, from which :meth:`RunStore.rebuild_index` rebuilds a lost index.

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

import errno
import functools
import hashlib
import json
import os
import secrets
import shutil
import socket
import sqlite3
import tempfile
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any, ParamSpec, TypeVar

import sqlite_utils

DB_NAME = "index.db"
ARTIFACT_DIR = "artifacts"
CHECKPOINT_DIR = "checkpoints"
ID_LENGTH = 16
# A running stage whose heartbeat is older than this is shown as "stale": its process has most
# likely died. Writers beat every few seconds, so a minute leaves a wide margin.
STALE_AFTER_S = 60.0
STAGE_RECORD = "stage.json"
"""A finished stage's row, beside its artifacts: what :meth:`RunStore.rebuild_index` restores it from."""
METRICS_RECORD = "metrics.jsonl"
"""A finished stage's metric rows, one JSON array ``[step, key, value]`` a line, beside its artifacts."""
RECORDS = (STAGE_RECORD, METRICS_RECORD)
RECORD_FORMAT = 1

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
    # who holds a running stage (JSON: host, pid, token): the one process that may write it
    """
    ALTER TABLE stages ADD COLUMN owner TEXT;
    """,
)
RECORDS_FROM = 4
"""The schema from which every finished stage writes its records (``stage.json``, ``metrics.jsonl``): a
store migrated from an older one writes them for its finished stages once, as it is migrated."""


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


class StageBusy(StoreError):
    """Another live process holds the stage (it is computing it): this one may not start it."""


class NotHolder(StoreError):
    """A write to a stage that this ``RunStore`` does not hold (never started here, taken over, or done)."""


class LostIndex(StoreError):
    """The index is missing or empty while stage folders remain: a new index would orphan them."""


class StoreLocked(StoreError):
    """Another command kept the index locked for longer than SQLite's busy timeout."""


class StoreIOError(StoreError, OSError):
    """The file system refused a write to the store (also an ``OSError``, as the error it stands for)."""


class ReadOnlyStore(StoreIOError):
    """The store may be read but not written (a read-only disk or opening, no permission)."""


class NoSpace(StoreIOError):
    """The store's device is full."""


class BadLayout(StoreIOError):
    """A path the store keeps its files in (``artifacts``, ``checkpoints``) is not a folder."""


_NO_SPACE = (errno.ENOSPC, getattr(errno, "EDQUOT", errno.ENOSPC))
_READ_ONLY = (errno.EROFS, errno.EACCES, errno.EPERM)


def store_error(error: BaseException, root: str | Path) -> StoreError:
    """The one-line :class:`StoreError` a failed SQLite call or file operation on the store at ``root`` stands
    for: read-only, full, locked, a file where a folder belongs, damaged. A :class:`StoreError` is itself."""
    if isinstance(error, StoreError):
        return error
    text = str(error)
    if isinstance(error, OSError):
        if error.errno in _NO_SPACE:
            return NoSpace(f"no space left on the device of {root}: free space and rerun; finished stages are kept")
        if error.errno in _READ_ONLY:
            return ReadOnlyStore(f"the run store at {root} is read-only: {error.strerror or text} "
                                 f"({error.filename}); reading it (runs, plot) still works; give another --store "
                                 "to write stages")
        if error.errno in (errno.ENOTDIR, errno.EEXIST, errno.EISDIR):
            return BadLayout(f"{error.filename or root} is not what the run store at {root} expects "
                             f"({error.strerror or text}): its artifacts and checkpoints must be folders; move the "
                             "file away (or give another --store) and rerun")
        return StoreIOError(f"cannot write the run store at {root}: {error.strerror or text}"
                            f"{f' ({error.filename})' if error.filename else ''}; check its disk and rerun")
    lowered = text.lower()
    if "readonly" in lowered or "read-only" in lowered:
        return ReadOnlyStore(f"the run store at {root} is read-only: {text}; reading it (runs, plot) still works; "
                             "give another --store to write stages")
    if "disk is full" in lowered or "disk full" in lowered:
        return NoSpace(f"no space left on the device of {root}: free space and rerun; finished stages are kept")
    if "locked" in lowered or "busy" in lowered:
        return StoreLocked(f"the run store at {root} stayed locked by another command ({text}); rerun when it is "
                           "less busy")
    if "unable to open" in lowered:
        return UnreadableStore(f"cannot open the run store's index in {root} ({text}); give the path of a folder "
                               "you may write (--store PATH)")
    return UnreadableStore(f"the run store's index {Path(root) / DB_NAME} is unreadable ({text}): it is damaged or "
                           "not a run store; move it away and rebuild it from the stages' folders "
                           "(`abshape runs rebuild-index`), or restore it from a backup")


_P = ParamSpec("_P")
_R = TypeVar("_R")


def _store_errors(method: Callable[_P, _R]) -> Callable[_P, _R]:
    """A method of :class:`RunStore` whose SQLite and file errors become one-line :class:`StoreError` s."""
    @functools.wraps(method)
    def wrapper(*args: _P.args, **kwargs: _P.kwargs) -> _R:
        try:
            return method(*args, **kwargs)
        except (sqlite3.Error, OSError) as error:
            if isinstance(error, StoreError):
                raise
            raise store_error(error, args[0].root) from error  # type: ignore[attr-defined]
    return wrapper


BUSY_TIMEOUT_S = 30.0
"""How long a command waits for another's lock on the index before it gives up (SQLite's busy timeout)."""


def _enable_wal(conn: sqlite3.Connection) -> None:
    """Switch the index to write-ahead logging (persistent: once switched it stays so). SQLite answers "locked"
    at once, without its busy timeout, while another connection holds a lock (two commands opening a new
    store together), so the switch is retried here until :data:`BUSY_TIMEOUT_S` has passed."""
    deadline = time.monotonic() + BUSY_TIMEOUT_S
    while True:
        try:
            conn.execute("PRAGMA journal_mode=wal").fetchone()
            return
        except sqlite3.OperationalError as error:
            if not ("locked" in str(error) or "busy" in str(error)) or time.monotonic() > deadline:
                raise
        time.sleep(0.01)


def _pid_alive(pid: int) -> bool:
    """Whether process ``pid`` runs on this machine (a zombie, dead but not yet reaped, does not)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass  # another user's: it exists
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return True  # no /proc (macOS): it exists
    return stat.rpartition(")")[2].split()[:1] != ["Z"]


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
    """A store at ``path`` (a folder: ``index.db``, ``artifacts/`` and ``checkpoints/``), or in memory for tests.

    ``read_only``: open an existing store for reading only (SQLite's ``mode=ro``): nothing is created,
    migrated or switched to WAL, so a store on a read-only disk, or one the user may not write, can be read.
    A store that cannot be opened or read raises :class:`UnreadableStore`, saying why. A store whose index is
    missing or empty while stage folders remain raises :class:`LostIndex` (see :meth:`rebuild_index`).

    Each ``RunStore`` is one *owner*: the stages it :meth:`start` s are its own to write until they end."""

    def __init__(self, path: str | Path | None = None, *, memory: bool = False, code_version: str,
                 read_only: bool = False):
        if (path is None) == (not memory):
            raise ValueError("Expect exactly one of path or memory=True")
        self.code_version = code_version
        self.read_only = read_only and not memory
        self._token = secrets.token_hex(8)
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
            self._check_index_file(index)
            if self.read_only:
                self.db = sqlite_utils.Database(self._connect_read_only(index))
                self._check_schema()
            else:
                self.root.mkdir(parents=True, exist_ok=True)
                self._check_layout()
                # timeout is SQLite's busy timeout: concurrent writers wait instead of failing.
                self.db = sqlite_utils.Database(sqlite3.connect(index, timeout=BUSY_TIMEOUT_S))
                _enable_wal(self.db.conn)
                if self.db.execute("PRAGMA user_version").fetchone()[0] == 0 and self._stage_folders():
                    self.db.close()
                    raise LostIndex(self._lost_index_message(index, "empty"))
                migrated_from = self._migrate()
                self._check_schema()
                if migrated_from < RECORDS_FROM:
                    self._write_missing_records()
        except StoreError:
            raise
        except OSError as error:
            if error.errno in _NO_SPACE:
                raise store_error(error, self.root) from None
            raise UnreadableStore(f"cannot use {self.root} as a run store: {error.strerror or error}; give the path "
                                  "of a folder you may write (--store PATH)") from None
        except sqlite3.DatabaseError as error:
            if not self.read_only and ("readonly" in str(error) or not os.access(self.root, os.W_OK)):
                raise ReadOnlyStore(f"the run store at {self.root} is read-only ({error}): reading it (runs, plot) "
                                    "still works; give another --store to write stages") from None
            if "full" in str(error) or "locked" in str(error):
                raise store_error(error, self.root) from None
            raise UnreadableStore(f"the run store's index {index} is unreadable ({error}): it is damaged or not a "
                                  "run store; move it away and rebuild it from the stages' folders (`abshape runs "
                                  "rebuild-index`), or restore it from a backup") from None

    # -- opening -----------------------------------------------------------------------------------

    def _stage_folders(self) -> list[Path]:
        """The stage folders under ``artifacts/`` (and the checkpoints): what an index would describe."""
        folders: list[Path] = []
        for sub, pattern in ((ARTIFACT_DIR, "*"), (CHECKPOINT_DIR, "*.ckpt")):
            where = self.root / sub
            if where.is_dir():
                folders += [p for p in where.glob(pattern) if not p.name.startswith(".")]
        return folders

    def _lost_index_message(self, index: Path, what: str) -> str:
        return (f"the run store at {self.root} holds stages ({len(self._stage_folders())} folders in "
                f"{self.root / ARTIFACT_DIR}) but its index {index} is {what}: a new index would orphan them; "
                f"rebuild it from them with `abshape runs rebuild-index --store {self.root}` "
                f"(RunStore.rebuild_index), or move {self.root} away to start an empty store")

    def _check_index_file(self, index: Path) -> None:
        """Refuse to start a new index beside stages that an index used to describe."""
        try:
            size = index.stat().st_size
        except FileNotFoundError:
            size = -1
        except NotADirectoryError:
            return  # the store's path is a file: opening says so
        if size <= 0 and self.root.is_dir() and self._stage_folders():
            raise LostIndex(self._lost_index_message(index, "missing" if size < 0 else "empty (0 bytes)"))

    def _check_layout(self) -> None:
        for sub in (ARTIFACT_DIR, CHECKPOINT_DIR):
            where = self.root / sub
            if where.exists() and not where.is_dir():
                raise BadLayout(f"{where} is a file, not a folder: the run store at {self.root} keeps its stages' "
                                f"{sub} there; move that file away (or give another --store) and rerun")

    def _connect_read_only(self, index: Path) -> sqlite3.Connection:
        """``index`` opened read-only. A WAL database needs its ``-shm`` file; where the folder is read-only
        and that file is gone, SQLite can only read the file as immutable (no writer can exist there)."""
        if not index.is_file():
            raise sqlite3.OperationalError(f"there is no {DB_NAME}")
        uri = index.resolve().as_uri()
        try:
            conn = sqlite3.connect(f"{uri}?mode=ro", uri=True, timeout=BUSY_TIMEOUT_S)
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
        if version == 0 and self.read_only:
            raise sqlite3.DatabaseError("it holds no tables: it is empty")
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

    def _migrate(self) -> int:
        """Bring the schema to this code's; returns the version it was at."""
        with self.db.conn:
            self.db.execute("BEGIN IMMEDIATE")
            version = self.db.execute("PRAGMA user_version").fetchone()[0]
            for number in range(version, len(MIGRATIONS)):
                for statement in MIGRATIONS[number].split(";"):
                    if statement.strip():
                        self.db.execute(statement)
                self.db.execute(f"PRAGMA user_version = {number + 1}")
        return version

    # -- who may write a stage ---------------------------------------------------------------------

    @property
    def owner(self) -> dict:
        """This store's identity as a writer: the machine, the process and a token of this ``RunStore``."""
        return {"host": socket.gethostname(), "pid": os.getpid(), "token": self._token}

    @property
    def _owner_text(self) -> str:
        return canonical_json(self.owner)

    def _holder(self, row: dict) -> dict | None:
        """The live process other than this ``RunStore`` that holds the stage of ``row``, or None.

        A ``running`` stage is held while its heartbeat is fresh (under :data:`STALE_AFTER_S`) and, on this
        machine, its process lives. This process's other ``RunStore`` s never hold a stage against it (one
        process runs one command; a stage its earlier command left running is taken over)."""
        if row["status"] != "running" or time.time() - row["heartbeat"] > STALE_AFTER_S:
            return None
        owner: dict[str, Any] = json.loads(row["owner"]) if row.get("owner") else {"host": row["host"], "pid": None}
        if owner.get("token") == self._token:
            return None
        if owner.get("host") == socket.gethostname():
            if owner.get("pid") == os.getpid():
                return None
            if owner.get("pid") is not None and not _pid_alive(int(owner["pid"])):
                return None
        return owner

    def _busy(self, stage_id: str, row: dict, owner: dict) -> StageBusy:
        since = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(row["started"]))
        who = f"pid {owner['pid']} on {owner['host']}" if owner.get("pid") is not None else f"on {owner['host']}"
        return StageBusy(f"stage {stage_id} is being computed by another command ({who} since {since}); wait for it "
                         "to finish, then run this again to reuse it")

    def _check_holder(self, stage_id: str) -> dict:
        """The stage's row, if this ``RunStore`` holds it (started it, and it is still running); else
        :class:`NotHolder` (or :class:`UnknownStage`), saying why."""
        row = self._row(stage_id)
        if row is None:
            raise UnknownStage(f"stage {stage_id} was never started in {self.root}; start it before writing it")
        if row["status"] == "running" and row.get("owner") == self._owner_text:
            return row
        if row["status"] == "running":
            other = json.loads(row["owner"]) if row.get("owner") else {"host": row["host"], "pid": "?"}
            raise NotHolder(f"stage {stage_id} was taken over by another command (pid {other.get('pid')} on "
                            f"{other.get('host')}) after this one stopped beating: this command's result for it is "
                            "not written; run the command again to reuse that one's")
        raise NotHolder(f"stage {stage_id} is {row['status']}, not running under this command: its result is not "
                        "written again; start it again (--force) to recompute it")

    @contextmanager
    def _write(self) -> Iterator[None]:
        """One write transaction that takes SQLite's write lock at once (``BEGIN IMMEDIATE``), so that what
        it checks (who holds a stage) still holds when it writes."""
        with self.db.conn:
            if not self.db.conn.in_transaction:  # else a caller's open transaction: it holds the lock already
                self.db.execute("BEGIN IMMEDIATE")
            yield

    # -- stages ------------------------------------------------------------------------------------

    def stage_id(self, kind: str, config: dict, parents: Sequence[str] = ()) -> str:
        return derive_id(kind, config, parents, self.code_version)

    @_store_errors
    def find_done(self, kind: str, config: dict, parents: Sequence[str] = ()) -> str | None:
        """The id of the finished stage for this request, or None."""
        sid = self.stage_id(kind, config, parents)
        row = self._row(sid)
        return sid if row is not None and row["status"] == "done" else None

    @_store_errors
    def start(self, kind: str, config: dict, parents: Sequence[str] = (), *, seed: int | None = None) -> str:
        """Claim the stage for this ``RunStore`` and record it running (replacing any earlier attempt at the
        same id: its artifacts, metrics and records go; its checkpoint stays); returns its id.

        The claim is one transaction: while another live process holds the stage (see :meth:`_holder`) it
        raises :class:`StageBusy` and changes nothing; a stale or dead holder's stage is taken over."""
        sid = self.stage_id(kind, config, parents)
        now = time.time()
        values = {"id": sid, "kind": kind, "config": canonical_json(config), "seed": seed, "status": "running",
                  "code_version": self.code_version, "host": socket.gethostname(), "created": now, "started": now,
                  "finished": None, "heartbeat": now, "duration_s": None, "error": None, "summary": None,
                  "computed_on": None, "owner": self._owner_text}
        with self._write():
            row = self._row(sid)
            if row is not None and (holder := self._holder(row)) is not None:
                raise self._busy(sid, row, holder)
            old_paths = [r["path"] for r in self.db["artifacts"].rows_where("stage_id = ?", [sid])]
            for table, column in (("artifacts", "stage_id"), ("metrics", "stage_id"), ("lineage", "child")):
                self.db.execute(f"DELETE FROM {table} WHERE {column} = ?", [sid])
            columns = ", ".join(values)
            updates = ", ".join(f"{c} = excluded.{c}" for c in values if c != "id")
            self.db.execute(f"INSERT INTO stages ({columns}) VALUES ({', '.join('?' * len(values))}) "
                            f"ON CONFLICT(id) DO UPDATE SET {updates}", list(values.values()))
            self.db.conn.executemany("INSERT OR IGNORE INTO lineage (child, parent) VALUES (?, ?)",
                                     [(sid, p) for p in parents])
        folder = self.root / ARTIFACT_DIR / sid
        for name in RECORDS:  # no longer the stage's: a rebuilt index must not take it as done
            (folder / name).unlink(missing_ok=True)
        for rel in old_paths:
            (self.root / rel).unlink(missing_ok=True)
        # an earlier attempt killed while writing (SIGKILL skips _atomic_write's cleanup) left temporary files
        for tmp in folder.glob(".*.tmp"):
            tmp.unlink(missing_ok=True)
        return sid

    @_store_errors
    def heartbeat(self, *stage_ids: str) -> None:
        """Refresh the heartbeat of those of ``stage_ids`` that this ``RunStore`` holds."""
        with self.db.conn:
            for sid in stage_ids:
                self.db.execute("UPDATE stages SET heartbeat = ? WHERE id = ? AND owner = ?",
                                [time.time(), sid, self._owner_text])

    @contextmanager
    def beating(self, stage_ids: Sequence[str], every_s: float = 5.0) -> Iterator[None]:
        """Keep the heartbeats of the stages (those this ``RunStore`` holds) fresh from a background thread
        while the block runs, so a stage whose process died shows as stale. The thread uses its own
        connection; a beat that fails (the index locked, the disk full) is skipped."""
        if self._tmp or not stage_ids:  # an in-memory store lives and dies with this process
            yield
            return
        stop = threading.Event()
        owner = self._owner_text

        def beat() -> None:
            try:
                conn = sqlite3.connect(self.root / DB_NAME, timeout=BUSY_TIMEOUT_S)
            except sqlite3.Error:
                return
            try:
                while not stop.wait(every_s):
                    try:
                        with conn:
                            conn.executemany("UPDATE stages SET heartbeat = ? WHERE id = ? AND owner = ?",
                                             [(time.time(), sid, owner) for sid in stage_ids])
                    except sqlite3.Error:
                        continue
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

    @_store_errors
    def finish(self, stage_id: str, *, summary: dict | None = None, duration_s: float | None = None,
               computed_on: dict | None = None) -> None:
        """Mark a stage this ``RunStore`` holds done (its checkpoint is no longer needed); ``duration_s``
        defaults to the time since ``start``. ``computed_on`` describes the machine that computed it (the
        caller's dict): ``host`` names the one that recorded it, which may be another (a cluster's driver).

        First its records go beside its artifacts (``metrics.jsonl``, then ``stage.json``, each atomically),
        then its row says done: a stage the index says is done always has them."""
        row = self._check_holder(stage_id)
        now = time.time()
        update = {"status": "done", "finished": now, "heartbeat": now,
                  "duration_s": now - row["started"] if duration_s is None else duration_s,
                  "summary": canonical_json(summary or {}),
                  "computed_on": None if computed_on is None else canonical_json(computed_on)}
        self._write_records({**row, **update})
        with self._write():
            self._check_holder(stage_id)
            self.db.execute(f"UPDATE stages SET {', '.join(f'{c} = ?' for c in update)} WHERE id = ?",
                            [*update.values(), stage_id])
        self.drop_checkpoint(stage_id)

    # -- the records of a finished stage: what rebuilds its row when the index is lost -------------------

    def _write_records(self, row: dict) -> None:
        """``metrics.jsonl`` and ``stage.json`` of the finished stage of ``row`` (its raw row, done)."""
        sid = row["id"]
        folder = self.root / ARTIFACT_DIR / sid
        if self._tmp is None and self.read_only:
            return
        rows = self.db.execute("SELECT step, key, value FROM metrics WHERE stage_id = ? ORDER BY key, step",
                               [sid]).fetchall()
        lines = "".join(json.dumps([step, key, value]) + "\n" for step, key, value in rows).encode()
        _atomic_write(folder / METRICS_RECORD, lines)
        record = self._decode(row, stale=False)
        record.pop("progress", None)
        record["owner"] = json.loads(row["owner"]) if row.get("owner") else None
        record["artifacts"] = self.artifacts(sid)
        record["metrics"] = {"file": METRICS_RECORD, "rows": len(rows), "size": len(lines),
                             "sha256": hashlib.sha256(lines).hexdigest()}
        record["format"] = RECORD_FORMAT
        _atomic_write(folder / STAGE_RECORD, (json.dumps(record, sort_keys=True, indent=1) + "\n").encode())

    def _write_missing_records(self) -> None:
        """The records of every finished stage that has none (a store of an older schema, once)."""
        for row in self.db["stages"].rows_where("status = 'done'"):
            if not (self.root / ARTIFACT_DIR / row["id"] / STAGE_RECORD).exists():
                self._write_records(row)

    @classmethod
    def rebuild_index(cls, path: str | Path) -> dict:
        """Rebuild the lost index of the store at ``path`` from its stage folders: every finished stage comes
        back from its ``stage.json`` (row, parents, artifacts with their checksums) and ``metrics.jsonl``.

        Refuses (:class:`StoreError`) where ``index.db`` exists and is not empty: move it away first. The new
        index is built beside it and renamed into place, so a command that opens the store meanwhile sees
        no index or the whole new one. Stages that were not finished (no ``stage.json``) cannot come back:
        their folders are kept, and the next attempt at such a stage computes it again.
        Returns ``{"stages": n, "metrics": rows, "skipped": [folder names], "damaged": [stage ids]}``, damaged
        being those whose files no longer match their records (reusing them says so; ``--force`` recomputes)."""
        root = Path(path)
        index = root / DB_NAME
        if not root.is_dir():
            raise UnreadableStore(f"there is no run store at {root} to rebuild the index of")
        if index.exists() and index.stat().st_size > 0:
            raise StoreError(f"{index} exists ({index.stat().st_size} bytes): rebuilding replaces it; move it away "
                             f"first (mv {index} {index}.old) and rebuild again")
        try:
            return cls._rebuild(root, index)
        except (sqlite3.Error, OSError) as error:
            if isinstance(error, StoreError):
                raise
            raise store_error(error, root) from error

    @classmethod
    def _rebuild(cls, root: Path, index: Path) -> dict:
        stamp = time.strftime("%Y%m%d-%H%M%S")
        for side in ("-wal", "-shm", "-journal"):  # an old index's, which SQLite would apply to the new one
            old = Path(f"{index}{side}")
            if old.exists():
                old.rename(Path(f"{index}{side}.orphaned-{stamp}"))
        tmp = root / f".{DB_NAME}.rebuild-{os.getpid()}.tmp"
        tmp.unlink(missing_ok=True)
        conn = sqlite3.connect(tmp)
        report: dict[str, Any] = {"stages": 0, "metrics": 0, "skipped": [], "damaged": []}
        try:
            with conn:
                conn.execute("BEGIN IMMEDIATE")
                for number in range(len(MIGRATIONS)):
                    for statement in MIGRATIONS[number].split(";"):
                        if statement.strip():
                            conn.execute(statement)
                    conn.execute(f"PRAGMA user_version = {number + 1}")
                folders = sorted(p for p in (root / ARTIFACT_DIR).glob("*") if p.is_dir()) \
                    if (root / ARTIFACT_DIR).is_dir() else []
                for folder in folders:
                    restored = cls._restore(conn, root, folder)
                    if restored is None:
                        report["skipped"].append(folder.name)
                        continue
                    report["stages"] += 1
                    report["metrics"] += restored[0]
                    if restored[1]:
                        report["damaged"].append(folder.name)
            conn.close()
            os.replace(tmp, index)
        except BaseException:
            conn.close()
            tmp.unlink(missing_ok=True)
            raise
        return report

    @staticmethod
    def _restore(conn: sqlite3.Connection, root: Path, folder: Path) -> tuple[int, bool] | None:
        """Insert the stage of ``folder`` from its records: (metric rows, damaged), or None without records."""
        try:
            record = json.loads((folder / STAGE_RECORD).read_text())
            metrics_data = (folder / METRICS_RECORD).read_bytes()
        except (OSError, ValueError):
            return None
        if record.get("id") != folder.name or record.get("status") != "done":
            return None
        damaged = hashlib.sha256(metrics_data).hexdigest() != record["metrics"]["sha256"]
        rows = [] if damaged else [json.loads(line) for line in metrics_data.decode().splitlines() if line]
        encode = {"config": canonical_json, "summary": canonical_json,
                  "computed_on": lambda v: None if v is None else canonical_json(v),
                  "owner": lambda v: None if v is None else canonical_json(v)}
        columns = ["id", "kind", "config", "seed", "status", "code_version", "host", "created", "started",
                   "finished", "heartbeat", "duration_s", "error", "summary", "computed_on", "owner"]
        values = [encode[c](record.get(c)) if c in encode else record.get(c) for c in columns]
        conn.execute(f"INSERT INTO stages ({', '.join(columns)}) VALUES ({', '.join('?' * len(columns))})", values)
        conn.executemany("INSERT OR IGNORE INTO lineage (child, parent) VALUES (?, ?)",
                         [(record["id"], p) for p in record.get("parents", [])])
        for art in record.get("artifacts", []):
            conn.execute("INSERT INTO artifacts (stage_id, name, path, sha256, size) VALUES (?, ?, ?, ?, ?)",
                         [record["id"], art["name"], art["path"], art["sha256"], art["size"]])
            file = root / art["path"]
            if not file.is_file() or file.stat().st_size != art["size"]:
                damaged = True
        conn.executemany("INSERT INTO metrics (stage_id, step, key, value) VALUES (?, ?, ?, ?)",
                         [(record["id"], step, key, value) for step, key, value in rows])
        return len(rows), damaged

    # -- checkpoints: a running stage's resumable state, kept across attempts until it is done ---------

    def _checkpoint_path(self, stage_id: str) -> Path:
        return self.root / CHECKPOINT_DIR / f"{stage_id}.ckpt"

    @_store_errors
    def put_checkpoint(self, stage_id: str, data: bytes, progress: dict) -> None:
        """Keep ``data`` as the checkpoint of a stage this ``RunStore`` holds (replacing the last one,
        atomically) and ``progress`` (how far it got) in its row. ``start`` keeps both, so a new attempt can
        continue from them."""
        self._check_holder(stage_id)
        _atomic_write(self._checkpoint_path(stage_id), data)
        with self._write():
            self._check_holder(stage_id)
            self.db.execute("UPDATE stages SET progress = ?, checkpoint_sha256 = ? WHERE id = ?",
                            [canonical_json(progress), hashlib.sha256(data).hexdigest(), stage_id])

    @_store_errors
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

    @_store_errors
    def drop_checkpoint(self, stage_id: str) -> None:
        """Forget the stage's checkpoint; :class:`StageBusy` while another live process holds the stage."""
        if self.read_only:
            return
        with self._write():
            row = self._row(stage_id)
            if row is not None and (holder := self._holder(row)) is not None:
                raise self._busy(stage_id, row, holder)
            self.db.execute("UPDATE stages SET progress = NULL, checkpoint_sha256 = NULL WHERE id = ?", [stage_id])
        self._checkpoint_path(stage_id).unlink(missing_ok=True)

    @_store_errors
    def fail(self, stage_id: str, error: str, *, status: str = "failed") -> bool:
        """Mark a stage this ``RunStore`` holds ``failed`` (or ``interrupted``: stopped by the user, to be
        continued by a rerun). Another's stage (one this store never started, or lost) is left as it is:
        returns whether the stage was marked."""
        if status not in ("failed", "interrupted"):
            raise ValueError(f"Expect status failed or interrupted, actually: {status!r}")
        now = time.time()
        with self.db.conn:
            cursor = self.db.execute("UPDATE stages SET status = ?, finished = ?, heartbeat = ?, error = ? "
                                     "WHERE id = ? AND status = 'running' AND owner = ?",
                                     [status, now, now, error, stage_id, self._owner_text])
        return cursor.rowcount > 0

    def _row(self, stage_id: str) -> dict | None:
        rows = list(self.db["stages"].rows_where("id = ?", [stage_id]))
        return rows[0] if rows else None

    @_store_errors
    def get(self, id_or_prefix: str) -> dict:
        """A stage as a dict (config and summary decoded); a unique id prefix is enough. The prefix is
        compared literally (``%`` and ``_`` are characters, not patterns), ignoring case as ids are hex."""
        rows = list(self.db["stages"].rows_where("lower(substr(id, 1, ?)) = lower(?)",
                                                 [len(id_or_prefix), id_or_prefix], limit=2)) if id_or_prefix else []
        if len(rows) != 1:
            what = "matches several stages; give more characters" if rows else "does not exist"
            raise UnknownStage(f"run id '{id_or_prefix}' {what} (see `abshape runs list`)")
        return self._decode(rows[0])

    def _decode(self, row: dict, stale: bool = True) -> dict:
        row = dict(row)
        row["config"] = json.loads(row["config"])
        row["summary"] = json.loads(row["summary"]) if row["summary"] else None
        # absent from an older store read without migrating: no checkpoints, no machine recorded there
        row["progress"] = json.loads(row["progress"]) if row.get("progress") else None
        row["computed_on"] = json.loads(row["computed_on"]) if row.get("computed_on") else None
        row.pop("checkpoint_sha256", None)  # the store's own check
        owner = json.loads(row.pop("owner")) if row.get("owner") else None
        if stale and row["status"] == "running" and (
                time.time() - row["heartbeat"] > STALE_AFTER_S
                or owner is not None and owner.get("host") == socket.gethostname()
                and not _pid_alive(int(owner["pid"]))):
            row["status"] = "stale"
        row["parents"] = self.parents(row["id"])
        return row

    @_store_errors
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

    @_store_errors
    def put_artifact(self, stage_id: str, name: str, data: bytes) -> dict:
        """Write ``data`` atomically (temporary file + rename) for a stage this ``RunStore`` holds, and index it
        with its sha256 (replacing an artifact of that name)."""
        if "/" in name or name.startswith(".") or name in RECORDS:
            raise ValueError(f"Expect a plain file name other than {', '.join(RECORDS)}, actually: {name!r}")
        self._check_holder(stage_id)
        rel = f"{ARTIFACT_DIR}/{stage_id}/{name}"
        _atomic_write(self.root / rel, data)
        record = {"stage_id": stage_id, "name": name, "path": rel,
                  "sha256": hashlib.sha256(data).hexdigest(), "size": len(data)}
        with self._write():
            self._check_holder(stage_id)
            self.db.execute("INSERT OR REPLACE INTO artifacts (stage_id, name, path, sha256, size) "
                            "VALUES (?, ?, ?, ?, ?)", list(record.values()))
        return record

    @_store_errors
    def artifacts(self, stage_id: str) -> list[dict]:
        return list(self.db["artifacts"].rows_where("stage_id = ?", [stage_id], order_by="name"))

    @_store_errors
    def verify(self, stage_id: str, hash_limit: int = HASH_ON_VERIFY) -> None:
        """Check that every artifact of a stage is there with its recorded size, and its sha256 where it is
        at most ``hash_limit`` bytes: a cheap check before a finished stage is reused without being read.
        Raises :class:`CorruptArtifact` saying which file and how to recover."""
        for row in self.artifacts(stage_id):
            path = self.root / row["path"]
            try:
                size = path.stat().st_size
            except (FileNotFoundError, NotADirectoryError):
                raise CorruptArtifact(f"artifact {path} of finished stage {stage_id} is missing; rerun the same "
                                      "command with --force to compute that stage again") from None
            if size != row["size"]:
                raise CorruptArtifact(f"artifact {path} of finished stage {stage_id} is {size} bytes, its record says "
                                      f"{row['size']}: it is damaged; rerun the same command with --force to "
                                      "compute that stage again")
            if size <= hash_limit and hashlib.sha256(path.read_bytes()).hexdigest() != row["sha256"]:
                raise CorruptArtifact(f"artifact {path} of finished stage {stage_id} fails its checksum; rerun the "
                                      "same command with --force to compute that stage again")

    @_store_errors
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

    @_store_errors
    def add_metrics(self, stage_id: str, rows: Iterable[dict]) -> None:
        """Set the long-format rows ``{"step", "key", "value"}`` of a stage this ``RunStore`` holds,
        replacing any it had: writing a stage's metrics again (a retried write) never doubles them."""
        values = [(stage_id, int(r["step"]), r["key"], r["value"]) for r in rows]
        with self._write():
            self._check_holder(stage_id)
            self.db.execute("DELETE FROM metrics WHERE stage_id = ?", [stage_id])
            self.db.conn.executemany("INSERT INTO metrics (stage_id, step, key, value) VALUES (?, ?, ?, ?)", values)

    @_store_errors
    def metrics(self, stage_id: str) -> list[dict]:
        return list(self.db["metrics"].rows_where("stage_id = ?", [stage_id], order_by="key, step",
                                                  select="step, key, value"))
