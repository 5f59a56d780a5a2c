"""A training run's resumable state, taken at an episode's end, and where new ones are sent.

A checkpoint is a plain dict (weights, optimiser moments, replay, random generator states, the episode
metrics so far, and the environment's state at an episode boundary) that :func:`encode` turns into bytes
and :func:`decode` back. A trainer given a :class:`Checkpoint` continues from its ``state`` (or starts
afresh when it is None) and hands a new state to ``save`` at the first episode end after every
``every_s`` seconds: a resumed run is the uninterrupted one, bit for bit (time aside).

Why an episode's end: there the environment's whole state is its random generator (every abshape and
Gymnasium task draws its next episode from ``np_random`` at ``reset``; a Box2D world mid-episode cannot
be saved at all), and the shaping wrappers' state is their potential. The pause between checkpoints
grows with what a checkpoint costs (20x its own time, so writing one takes at most ~5 % of training):
Chapter 5's frame replay, ~1 GB, is then written every few minutes, Mountain Car's 2 MB every ``every_s``.
"""

from __future__ import annotations

import io
import pickle
import time
from collections.abc import Callable
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
import torch

from abshape_cli.errors import AbshapeError

COST_FACTOR = 20.0
"""Our choice: at least this many times a checkpoint's own cost passes before the next one (≤ ~5 %)."""


class Checkpoint:
    """One seed's checkpoint: ``state`` to resume from (None: start at episode 0), and ``save``, called
    with each new one encoded and its progress (``{"episode": k, "episodes": n}``). ``due()`` says whether
    one is due now."""

    def __init__(self, state: dict | None = None, save: Callable[[bytes, dict], None] | None = None,
                 every_s: float = 60.0):
        self.state, self.every_s = state, every_s
        self._save = save
        self._last, self._cost = time.perf_counter(), 0.0

    def due(self) -> bool:
        """``every_s`` seconds since the last one, and 20x its cost; with ``every_s`` 0, at every episode end."""
        if self._save is None:
            return False
        wait = max(self.every_s, COST_FACTOR * self._cost) if self.every_s > 0 else 0.0
        return time.perf_counter() - self._last >= wait

    def save(self, state: dict) -> None:
        """Encode ``state`` at once (it may hold views of a replay that the next step changes) and send it."""
        t0 = time.perf_counter()
        if self._save is not None:
            self._save(encode(state), {"episode": state["episode"], "episodes": state["episodes"]})
        self._last = time.perf_counter()
        self._cost = self._last - t0


class _Array(NamedTuple):
    """A numpy array travelling as a tensor over the same memory: torch.save writes a tensor's bytes as
    they are, ten times faster than it pickles an array (a 180 MB frame replay: 0.4 s against 4.8 s)."""

    tensor: torch.Tensor


def _map_leaves(value: Any, leaf: Callable[[Any], Any]) -> Any:
    """``value`` with ``leaf`` applied to everything that is not a dict or a list (a checkpoint's tree)."""
    if isinstance(value, dict):
        return {key: _map_leaves(item, leaf) for key, item in value.items()}
    if isinstance(value, list):
        return [_map_leaves(item, leaf) for item in value]
    return leaf(value)


def _pack(value: Any) -> Any:
    return _map_leaves(value, lambda v: _Array(torch.from_numpy(np.ascontiguousarray(v)))
                       if isinstance(v, np.ndarray) else v)


def _unpack(value: Any) -> Any:
    return _map_leaves(value, lambda v: v.tensor.numpy() if isinstance(v, _Array) else v)


def encode(state: dict) -> bytes:
    buffer = io.BytesIO()
    torch.save(_pack(state), buffer)
    return buffer.getvalue()


def decode(data: bytes, what: str) -> dict:
    """The state :func:`encode` wrote; a one-line error naming ``what`` if the bytes are not one."""
    try:
        state = _unpack(torch.load(io.BytesIO(data), weights_only=False))
    except Exception as error:
        raise AbshapeError(f"{what} is unreadable ({type(error).__name__}); rerun with --force to start it "
                           "again") from None
    if not isinstance(state, dict) or not {"episode", "episodes"} <= set(state):
        raise AbshapeError(f"{what} is not a training checkpoint; rerun with --force to start it again")
    return state


def generator_state(rng: np.random.Generator) -> dict:
    return dict(rng.bit_generator.state)


def restored_generator(state: dict) -> np.random.Generator:
    """A generator in the saved state (of the same bit generator: PCG64 for ``default_rng``)."""
    bit_generator = getattr(np.random, state["bit_generator"])()
    bit_generator.state = state
    return np.random.Generator(bit_generator)


def _wrappers(env: gym.Env) -> list[Any]:
    chain: list[Any] = []
    while isinstance(env, gym.Wrapper):
        chain.append(env)
        env = env.env
    return chain


def env_state(env: gym.Env) -> dict:
    """The environment's state at an episode's end: the random generator its next ``reset`` draws from,
    and the state of every wrapper that keeps one across episodes (``checkpoint_state()``: a shaping
    wrapper's potential, which UPSA revises and MRL learns as training goes)."""
    return {"np_random": generator_state(env.unwrapped.np_random),
            "wrappers": [pickle.dumps(w.checkpoint_state()) if hasattr(w, "checkpoint_state") else None
                         for w in _wrappers(env)]}


def restore_env(env: gym.Env, state: dict) -> None:
    """Put ``env`` (built as the saved one was, and reset once) back into ``state``: its next ``reset``
    starts the episode the saved run would have played next."""
    wrappers = _wrappers(env)
    if len(wrappers) != len(state["wrappers"]):
        raise AbshapeError("the checkpoint was taken on another wrapper stack; rerun with --force to start again")
    env.unwrapped.np_random = restored_generator(state["np_random"])
    for wrapper, saved in zip(wrappers, state["wrappers"]):
        if saved is not None:
            wrapper.restore_state(pickle.loads(saved))
