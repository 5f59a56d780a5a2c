"""Helpers shared by the CLI tests (on the path through pytest's ``pythonpath = tests``)."""

import hashlib
import json
import sqlite3
from pathlib import Path

STORE = "abshape-runs"
SMALL = ["--partitions", "10,10", "--explore-partitions", "3,3"]


def store_state(root: Path):
    """Everything a command could change in a store: its rows and its files (None if there is none)."""
    if not root.exists():
        return None
    rows = {}
    if (root / "index.db").exists():
        conn = sqlite3.connect(f"file:{root / 'index.db'}?mode=ro", uri=True)
        for table in ("stages", "lineage", "artifacts", "metrics"):
            rows[table] = sorted(map(repr, conn.execute(f"SELECT * FROM {table}").fetchall()))
        conn.close()
    files = {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
             for p in root.rglob("*") if p.is_file() and "index.db" not in p.name}
    return rows, files


def run_json(cli, *args):
    code, out, err = cli(*args, "--json")
    assert code == 0, err
    return json.loads(out)


def assert_user_error(cli, root: Path, args, message: str) -> None:
    """A user's mistake: exit 2, one line ``error: …`` containing ``message``, the store at ``root`` unchanged."""
    before = store_state(root)
    code, out, err = cli(*args)
    assert code == 2, (out, err)
    assert err.startswith("error:") and message in err and "Traceback" not in err, err
    assert len(err.strip().splitlines()) == 1, err
    assert store_state(root) == before


def one_line_error(cli, args, message: str) -> str:
    """A command that fails with exit code 2 and one line ``error: …`` containing ``message``; that line."""
    code, out, err = cli(*args)
    assert code == 2, (out, err)
    assert err.startswith("error:") and message in err and "Traceback" not in err, err
    assert len(err.strip().splitlines()) == 1, err
    return err
