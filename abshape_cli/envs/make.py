"""Making environments with Gymnasium: a task's spaces as an :class:`~abshape_cli.envs.EnvSpec`, and an
environment wrapped for training.

Composition is through Gymnasium wrappers: the base environment, then ``RecordEpisodeStatistics`` (so
the unshaped ground return and the ground step count reach the metrics), then an optional
:class:`~abshape_cli.envs.wrappers.ActionRepeat`. Shaping, when used, wraps the result.
"""

from __future__ import annotations

import math

import gymnasium as gym

import abshape_cli.envs.registration  # noqa: F401  (the abshape/ ids, for gym.make)
from abshape_cli.envs import CAR_RACING, KNOWN, EnvSpec
from abshape_cli.envs.layout import MAPS, parse_layout
from abshape_cli.envs.wrappers import ActionRepeat
from abshape_cli.errors import AbshapeError


def task_spec(env: str) -> EnvSpec:
    """A registered Gymnasium task's names (``x0, x1, …``) and bounds (its observation box; ``None``
    where unbounded), or a one-line error for an unknown id or a task abshape's control methods cannot run."""
    try:
        made = gym.make(env)
    except gym.error.Error as error:
        raise AbshapeError(f"unknown environment '{env}' ({error}); give a registered Gymnasium id with a Box "
                           f"observation and discrete actions (e.g. Acrobot-v1), one of {', '.join(KNOWN)}, "
                           f"a Flag Collection map: abshape/FlagCollection-{{{','.join(MAPS)}}}-v0 (or "
                           f"abshape/FlagCollection-v0 --map FILE), or {CAR_RACING}") from None
    observation, actions = made.observation_space, made.action_space
    made.close()
    if not (isinstance(observation, gym.spaces.Box) and len(observation.shape) == 1
            and isinstance(actions, gym.spaces.Discrete)):
        raise AbshapeError(f"{env} has {observation} observations and {actions} actions; abshape's control "
                           "methods need a flat Box observation and Discrete actions")

    def bound(value: float) -> float | None:
        return float(value) if math.isfinite(value) else None

    return EnvSpec(env, tuple(f"x{i}" for i in range(observation.shape[0])),
                   tuple(bound(v) for v in observation.low), tuple(bound(v) for v in observation.high))


def make_env(env: str, *, action_repeat: int = 1, **kwargs) -> gym.Env:
    """``env`` wrapped for training; ``kwargs`` go to ``gym.make`` (a Flag Collection map's ``layout``
    text, CarRacing's ``early_stop``)."""
    if "layout" in kwargs:
        kwargs["layout"] = parse_layout(kwargs["layout"])
    base = gym.make(env, **kwargs)
    wrapped: gym.Env = gym.wrappers.RecordEpisodeStatistics(base)
    return ActionRepeat(wrapped, action_repeat) if action_repeat > 1 else wrapped
