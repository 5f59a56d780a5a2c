"""Where abshape's run store lives, and reading its stages' records: light enough (no torch) for the
CLI's reading commands and its checks of a user's ids."""

from __future__ import annotations

import os
from pathlib import Path

from abshape_cli import CODE_VERSION
from abshape_cli.config import AnyPreset
from abshape_cli.errors import AbshapeError
from abshape_cli.presets import preset
from registry import RunStore

STORE_ENV = "ABSHAPE_STORE"
DEFAULT_STORE = "abshape-runs"


def store_path(path: str | Path | None) -> Path:
    return Path(path or os.environ.get(STORE_ENV) or DEFAULT_STORE)


def open_store(path: str | Path | None = None) -> RunStore:
    return RunStore(store_path(path), code_version=CODE_VERSION)


def existing_store(path: str | Path | None = None) -> RunStore:
    """Open a store that must already exist (for reading commands): never create one by mistake."""
    root = store_path(path)
    if not (root / "index.db").exists():
        raise AbshapeError(f"no run store at {root}; run a stage first or pass --store / set {STORE_ENV}")
    return open_store(root)


def done_stage(store: RunStore, stage_id: str, kind: str) -> dict:
    stage = store.get(stage_id)
    if stage["kind"] != kind:
        raise AbshapeError(f"run {stage['id']} is a {stage['kind']} stage, not a {kind} stage")
    if stage["status"] != "done":
        raise AbshapeError(f"run {stage['id']} is {stage['status']}, not done; rerun it with --force")
    return stage


def stored_preset(store: RunStore, stage_id: str, kind: str) -> AnyPreset:
    """The preset of the environment a finished ``kind`` stage ran on, as its chain's root recorded it
    (a control task's dimension names; a Flag Collection map's text and abstraction)."""
    stage = done_stage(store, stage_id, kind)
    while stage["parents"]:
        stage = store.get(stage["parents"][0])
    root = stage["config"]
    names = tuple(root["names"]) if "names" in root else None
    return preset(root["env"], names=names, layout=root.get("layout"), abstraction=root.get("abstraction"),
                  tile=root.get("tile"))
