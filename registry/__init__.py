"""registry: an SQLite-indexed run store (stages, lineage, artifacts, metrics). Knows nothing of RL."""

from registry.store import (
    BadLayout,
    CorruptArtifact,
    LostIndex,
    NoSpace,
    NotHolder,
    ReadOnlyStore,
    RunStore,
    StageBusy,
    StoreError,
    StoreIOError,
    StoreLocked,
    UnknownStage,
    UnreadableStore,
    canonical_json,
    derive_id,
    store_error,
)

__all__ = ["BadLayout", "CorruptArtifact", "LostIndex", "NoSpace", "NotHolder", "ReadOnlyStore", "RunStore",
           "StageBusy", "StoreError", "StoreIOError", "StoreLocked", "UnknownStage", "UnreadableStore",
           "canonical_json", "derive_id", "store_error"]
