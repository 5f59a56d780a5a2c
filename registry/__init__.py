"""registry: an SQLite-indexed run store (stages, lineage, artifacts, metrics). Knows nothing of RL."""

from registry.store import (
    CorruptArtifact,
    RunStore,
    StoreError,
    UnknownStage,
    UnreadableStore,
    canonical_json,
    derive_id,
)

__all__ = ["CorruptArtifact", "RunStore", "StoreError", "UnknownStage", "UnreadableStore", "canonical_json",
           "derive_id"]
