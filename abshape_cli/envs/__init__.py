"""The environments abshape knows, with what UPSA needs of each: dimension names and bounds.

Composition is through Gymnasium wrappers: the base environment, then ``RecordEpisodeStatistics`` (so
the unshaped ground return and the ground step count reach the metrics), then an optional
:class:`ActionRepeat`. Shaping, when used, wraps the result.
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym

from abshape_cli.errors import AbshapeError
from abshape_cli.envs.flag_collection import MAPS, parse_layout


@dataclass(frozen=True)
class EnvSpec:
    env_id: str
    names: tuple[str, ...]
    """State dimension names, for partitions and goal expressions."""
    low: tuple[float, ...]
    high: tuple[float, ...]
    """Partition bounds; values outside fall into the edge bins (thesis §4.2.1)."""


ENVS: dict[str, EnvSpec] = {
    # bounds: each environment's own observation-space box
    "MountainCar-v0": EnvSpec("MountainCar-v0", ("position", "velocity"), (-1.2, -0.07), (0.6, 0.07)),
    "abshape/PuddleWorld-v0": EnvSpec("abshape/PuddleWorld-v0", ("x", "y"), (0.0, 0.0), (1.0, 1.0)),
    "abshape/Catcher-v0": EnvSpec("abshape/Catcher-v0", ("paddle_x", "paddle_velocity", "fruit_x", "fruit_y"),
                                  (0.0, -12.1, 8.0, -28.0), (51.0, 12.1, 52.0, 66.0)),
}

# Gymnasium's convention: registering is what importing an environment package does.
gym.register(id="abshape/PuddleWorld-v0", entry_point="abshape_cli.envs.puddle_world:PuddleWorldEnv",
             max_episode_steps=250)  # thesis §4.6.2
gym.register(id="abshape/Catcher-v0", entry_point="abshape_cli.envs.catcher:CatcherEnv",
             max_episode_steps=500)  # thesis §4.6.3
CAR_RACING = "abshape/CarRacingDiscrete-v0"
gym.register(id=CAR_RACING, entry_point="abshape_cli.envs.car_racing:car_racing_discrete")  # thesis §5.9


def env_spec(env_id: str) -> EnvSpec:
    try:
        return ENVS[env_id]
    except KeyError:
        raise AbshapeError(f"unknown environment '{env_id}'; choose one of: {', '.join(ENVS)}, "
                           f"or a Flag Collection map: abshape/FlagCollection-{{{','.join(MAPS)}}}-v0") from None


class ActionRepeat(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Repeat each action ``repeat`` times (stopping early at the episode's end) and sum the rewards.

    Example:
        >>> env = ActionRepeat(gym.make("MountainCar-v0"), repeat=4)
        >>> _ = env.reset(seed=0)
        >>> env.step(1)[1]
        -4.0

    Change logs:
        v0.1.0 - first version.
    """

    def __init__(self, env: gym.Env, repeat: int):
        if repeat < 1:
            raise ValueError(f"Expect repeat >= 1, actually: {repeat}")
        gym.utils.RecordConstructorArgs.__init__(self, repeat=repeat)
        gym.Wrapper.__init__(self, env)
        self.repeat = repeat

    def step(self, action):
        total = 0.0
        for _ in range(self.repeat):
            obs, reward, terminated, truncated, info = self.env.step(action)
            total += reward
            if terminated or truncated:
                break
        return obs, total, terminated, truncated, info


def make_env(env: str, *, action_repeat: int = 1, **kwargs) -> gym.Env:
    """``env`` wrapped for training; ``kwargs`` go to ``gym.make`` (a Flag Collection map's ``layout``
    text, CarRacing's ``early_stop``)."""
    if "layout" in kwargs:
        kwargs["layout"] = parse_layout(kwargs["layout"])
    elif env != CAR_RACING:
        env_spec(env)
    base = gym.make(env, **kwargs)
    env = gym.wrappers.RecordEpisodeStatistics(base)
    return ActionRepeat(env, action_repeat) if action_repeat > 1 else env
