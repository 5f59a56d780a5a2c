"""abshape's environments, and what UPSA needs of any task — without loading Gymnasium.

This package says which environments exist (:func:`env_family`) and what a control task's dimensions
are called and bounded by (:func:`env_spec`), from facts alone, so that abshape's configuration and
``abshape --help`` stay light. The environments themselves: :mod:`~abshape_cli.envs.flag_collection`,
:mod:`~abshape_cli.envs.puddle_world`, :mod:`~abshape_cli.envs.catcher`,
:mod:`~abshape_cli.envs.car_racing`; their Gymnasium ids: :mod:`~abshape_cli.envs.registration`; making
one for training: :func:`abshape_cli.envs.make.make_env`.

Any other Gymnasium task with a Box observation and discrete actions works too: its dimension names
default to ``x0, x1, …`` and its bounds come from its observation space.
"""

from __future__ import annotations

from dataclasses import dataclass

from abshape_cli.errors import AbshapeError

MAPS = ("Standard", "Big", "Open", "Strips", "HighConnectivity", "LowConnectivity")
"""The shipped Flag Collection maps (``abshape_cli/envs/maps/``; the format: :mod:`abshape_cli.envs.layout`)."""


def env_id(name: str) -> str:
    return f"abshape/FlagCollection-{name}-v0"


CAR_RACING = "abshape/CarRacingDiscrete-v0"
FLAG_COLLECTION = {env_id(name) for name in MAPS} | {"abshape/FlagCollection-v0"}
"""The shipped maps' ids, and the id that takes a map of the user's own (registered in registration.py)."""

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
    if env in KNOWN:
        spec = KNOWN[env]
    else:
        from abshape_cli.envs.make import task_spec  # Gymnasium, for a task's spaces

        spec = task_spec(env)
    if names is None:
        return spec
    if len(names) != len(spec.names) or len(set(names)) != len(names):
        raise AbshapeError(f"--names needs {len(spec.names)} distinct names for {env}'s dimensions, "
                           f"got {','.join(names)}")
    return EnvSpec(env, tuple(names), spec.low, spec.high)
