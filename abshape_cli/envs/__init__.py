"""abshape's environments, registered with Gymnasium on import, and what UPSA needs of any task.

Importing this package (which ``import abshape_cli`` does) registers every ``abshape/`` environment,
as ``import ale_py`` does for Atari: Flag Collection's maps, Puddle World, Catcher and the discretised
CarRacing. Any other Gymnasium task with a Box observation and discrete actions works too: its
dimension names default to ``x0, x1, …`` and its bounds come from its observation space.

Composition is through Gymnasium wrappers: the base environment, then ``RecordEpisodeStatistics`` (so
the unshaped ground return and the ground step count reach the metrics), then an optional
:class:`~abshape_cli.envs.wrappers.ActionRepeat`. Shaping, when used, wraps the result.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import gymnasium as gym

from abshape_cli.envs.flag_collection import MAPS, env_id, parse_layout
from abshape_cli.envs.wrappers import ActionRepeat
from abshape_cli.errors import AbshapeError

# Gymnasium's convention: registering is what importing an environment package does.
gym.register(id="abshape/PuddleWorld-v0", entry_point="abshape_cli.envs.puddle_world:PuddleWorldEnv",
             max_episode_steps=250)  # thesis §4.6.2
gym.register(id="abshape/Catcher-v0", entry_point="abshape_cli.envs.catcher:CatcherEnv",
             max_episode_steps=500)  # thesis §4.6.3
CAR_RACING = "abshape/CarRacingDiscrete-v0"
gym.register(id=CAR_RACING, entry_point="abshape_cli.envs.car_racing:car_racing_discrete")  # thesis §5.9
FLAG_COLLECTION = {env_id(name) for name in MAPS} | {"abshape/FlagCollection-v0"}
"""The shipped maps' ids, and the id that takes a map of the user's own (registered in flag_collection)."""

FAMILIES = {"control": "a control task (a Box observation and discrete actions)",
            "flag": "a Flag Collection map", "car": "CarRacing (frames)"}
"""Environment families: each has its own preset table and its own methods (see methods.py)."""


def env_family(env: str) -> str:
    """``flag`` (Chapter 3's maps), ``car`` (Chapter 5's CarRacing) or ``control`` (anything else)."""
    if env in FLAG_COLLECTION:
        return "flag"
    if env == CAR_RACING:
        return "car"
    return "control"


@dataclass(frozen=True)
class EnvSpec:
    env_id: str
    names: tuple[str, ...]
    """State dimension names, for partitions and goal expressions."""
    low: tuple[float | None, ...]
    high: tuple[float | None, ...]
    """Partition bounds; values outside fall into the edge bins (thesis §4.2.1). ``None`` where the
    observation space is unbounded: the exploration's observed range is used there."""


KNOWN: dict[str, EnvSpec] = {
    # bounds: each environment's own observation-space box; names: the thesis's
    "MountainCar-v0": EnvSpec("MountainCar-v0", ("position", "velocity"), (-1.2, -0.07), (0.6, 0.07)),
    "abshape/PuddleWorld-v0": EnvSpec("abshape/PuddleWorld-v0", ("x", "y"), (0.0, 0.0), (1.0, 1.0)),
    "abshape/Catcher-v0": EnvSpec("abshape/Catcher-v0", ("paddle_x", "paddle_velocity", "fruit_x", "fruit_y"),
                                  (0.0, -12.1, 8.0, -28.0), (51.0, 12.1, 52.0, 66.0)),
}


def env_spec(env: str, names: tuple[str, ...] | None = None) -> EnvSpec:
    """Names and bounds of a control task: the thesis's domains from :data:`KNOWN`, any other registered
    Gymnasium task from its spaces. ``names`` replaces the default names."""
    spec = KNOWN.get(env) or _task_spec(env)
    if names is None:
        return spec
    if len(names) != len(spec.names) or len(set(names)) != len(names):
        raise AbshapeError(f"--names needs {len(spec.names)} distinct names for {env}'s dimensions, "
                           f"got {','.join(names)}")
    return EnvSpec(env, tuple(names), spec.low, spec.high)


def _task_spec(env: str) -> EnvSpec:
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
