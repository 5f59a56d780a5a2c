"""Every ``abshape/`` environment, registered with Gymnasium: importing this module registers them.

``import abshape_cli`` makes this happen as soon as Gymnasium is loaded (see :mod:`abshape_cli`), so
``gym.make("abshape/Catcher-v0")`` works after it, as after ``import ale_py`` for Atari; abshape's
configuration and ``abshape --help`` never load Gymnasium for it.
"""

import gymnasium as gym

from abshape_cli.envs import CAR_RACING, MAPS, env_id
from abshape_cli.envs.layout import MAX_EPISODE_STEPS

gym.register(id="abshape/PuddleWorld-v0", entry_point="abshape_cli.envs.puddle_world:PuddleWorldEnv",
             max_episode_steps=250)  # thesis §4.6.2
gym.register(id="abshape/Catcher-v0", entry_point="abshape_cli.envs.catcher:CatcherEnv",
             max_episode_steps=500)  # thesis §4.6.3
gym.register(id=CAR_RACING, entry_point="abshape_cli.envs.car_racing:car_racing_discrete")  # thesis §5.9
for _name in MAPS:
    gym.register(id=env_id(_name), entry_point="abshape_cli.envs.flag_collection:FlagCollectionEnv",
                 kwargs={"layout": _name}, max_episode_steps=MAX_EPISODE_STEPS)
# a map of the user's own: gym.make("abshape/FlagCollection-v0", layout="path/to/map.txt")
gym.register(id="abshape/FlagCollection-v0", entry_point="abshape_cli.envs.flag_collection:FlagCollectionEnv",
             max_episode_steps=MAX_EPISODE_STEPS)
