"""A stage's artifacts as bytes and back, and its per-step metrics in the store's long format."""

from __future__ import annotations

import io

import numpy as np
import torch

from abshape_cli.errors import AbshapeError
from registry import RunStore


def npz_bytes(**arrays: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    # numpy's stub lets **kwds reach allow_pickle: bool, so a dict of arrays does not type-check
    np.savez_compressed(buffer, **arrays)  # type: ignore[arg-type]
    return buffer.getvalue()


def torch_bytes(state_dict: dict) -> bytes:
    buffer = io.BytesIO()
    torch.save(state_dict, buffer)
    return buffer.getvalue()


def load_npz(data: bytes, what: str) -> dict[str, np.ndarray]:
    try:
        with np.load(io.BytesIO(data)) as npz:
            return dict(npz)
    except Exception:  # a truncated or foreign file: any numpy parse error means the same to the user
        raise AbshapeError(f"{what} is not a readable .npz artifact; rerun its stage with --force") from None


def torch_artifact(store: RunStore, stage_id: str, name: str) -> dict:
    """A stored torch artifact (a state_dict), or a one-line error to rerun its stage if it is corrupt."""
    try:
        return torch.load(io.BytesIO(store.read_artifact(stage_id, name)))
    except (RuntimeError, EOFError, ValueError) as error:
        raise AbshapeError(f"artifact {name} of {stage_id} is unreadable ({error}); "
                           "rerun that stage with --force") from None


def long_metrics(columns: dict[str, np.ndarray]) -> list[dict]:
    """Per-episode columns → long-format rows ``{"step": episode, "key", "value"}`` (nan → NULL)."""
    return [{"step": i, "key": key, "value": None if np.isnan(v) else float(v)}
            for key, values in columns.items() for i, v in enumerate(np.asarray(values, dtype=np.float64))]
