"""Where abshape's run store lives, and reading its stages' records: light enough (no torch) for the
CLI's reading commands and its checks of a user's ids. The store itself (:mod:`registry`, over
sqlite-utils, which loads pandas) is imported only when one is opened, so ``abshape --help`` does without."""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import TYPE_CHECKING

from abshape_cli import CODE_VERSION, CODE_VERSION_SHAPE
from abshape_cli.config import AnyPreset
from abshape_cli.errors import AbshapeError
from abshape_cli.presets import preset

if TYPE_CHECKING:
    from registry import RunStore

STORE_ENV = "ABSHAPE_STORE"
DEFAULT_STORE = "abshape-runs"


def store_path(path: str | Path | None) -> Path:
    """The store's folder: ``path``, else ``$ABSHAPE_STORE``, else ``./abshape-runs``; ``~`` expanded. An empty
    path is refused, not read as the current folder; so is a code version of the wrong shape, which every
    stage would record."""
    check_code_version()
    if path is not None and not str(path).strip():
        raise AbshapeError("--store is empty; give the run store's folder, e.g. --store abshape-runs")
    from_env = os.environ.get(STORE_ENV)
    if path is None and from_env is not None and not from_env.strip():
        raise AbshapeError(f"{STORE_ENV} is set but empty; unset it or give the run store's folder")
    return Path(os.path.expanduser(str(path if path is not None else from_env or DEFAULT_STORE)))


def check_code_version() -> None:
    """``ABSHAPE_CODE_VERSION`` must look like the versions abshape records (``0.1.0+3f2a9c1d0e``)."""
    if not CODE_VERSION_SHAPE.fullmatch(CODE_VERSION):
        raise AbshapeError(f"ABSHAPE_CODE_VERSION={CODE_VERSION!r} is not a code version: give one as `abshape runs "
                           "show` lists it, X.Y.Z+HEX (e.g. 0.1.0+3f2a9c1d0e), or unset it")


def open_store(path: str | Path | None = None) -> RunStore:
    """The store at ``path`` (default: ``$ABSHAPE_STORE``, else ``./abshape-runs``), **created** if there is
    none: for writing stages. To read stages that exist, use :func:`existing_store`."""
    from registry import RunStore

    return RunStore(store_path(path), code_version=CODE_VERSION)


def existing_store(path: str | Path | None = None, *, read_only: bool = False) -> RunStore:
    """The store at ``path`` (default as :func:`open_store`), which must already exist: for stages that read
    stored ones (``build-amdp --explore``, ``solve``), and, ``read_only``, for reading alone (``runs``,
    ``plot``, ``stages.load_abstraction`` in a script): then nothing in the store is written, not even
    SQLite's schema setup, so a read-only store can be read. It never creates a store: where there is none
    it raises :class:`AbshapeError` ("no run store at …"), as the CLI says."""
    root = store_path(path)
    from registry import RunStore

    if not (root / "index.db").is_file() and not (root / "artifacts").is_dir():
        raise AbshapeError(f"no run store at {root}; run a stage first, or give the store's path (--store PATH, "
                           f"{STORE_ENV}, or existing_store(PATH) in Python)")
    return RunStore(root, code_version=CODE_VERSION, read_only=read_only)  # a lost index beside stages: it says so


def store_exists(path: str | Path | None = None) -> bool:
    """Whether there is a store at ``path`` (default as :func:`open_store`) already: an index, or stage
    folders whose index was lost (opening it then says how to rebuild it)."""
    root = store_path(path)
    return (root / "index.db").is_file() or (root / "artifacts").is_dir()


def rebuild_index(path: str | Path | None = None) -> dict:
    """Rebuild the lost index of the store at ``path`` from its stages' folders
    (:meth:`registry.RunStore.rebuild_index`)."""
    from registry import RunStore

    return RunStore.rebuild_index(store_path(path))


def env_name(env: str) -> str:
    """An environment id as tables and file names show it: without the ``abshape/`` namespace and the
    version (``abshape/FlagCollection-Standard-v0`` → ``FlagCollection-Standard``, ``MountainCar-v0`` →
    ``MountainCar``)."""
    return re.sub(r"-v\d+$", "", env.removeprefix("abshape/"))


def _a(kind: str) -> str:
    return f"an {kind}" if kind[:1] in "aeiou" or kind == "mdn-rnn" else f"a {kind}"  # "an em-dee-en"


def done_stage(store: RunStore, stage_id: str, kind: str) -> dict:
    stage = store.get(stage_id)
    if stage["kind"] != kind:
        raise AbshapeError(f"run {stage['id']} is {_a(stage['kind'])} stage, not {_a(kind)} stage")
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
