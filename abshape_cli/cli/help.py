"""The help the options show: each default read from the presets (torch-free), so the help cannot drift
from them, and the option declarations the commands share.

Help texts never contain a bare "[": typer's rich help reads "[...]" as markup and drops it ("\\[" shows one).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

import typer

from abshape_cli.config import FlagPreset, QLambdaConfig
from abshape_cli.presets import FLAG_SOLVE, LPSA_PROFILES, PRESETS, task_preset

_DOMAINS = {"MountainCar-v0": "Mountain Car", "abshape/PuddleWorld-v0": "Puddle World", "abshape/Catcher-v0": "Catcher"}
TASK = task_preset("MountainCar-v0")
"""What a Gymnasium task without a preset gets (ours; presets.task_preset): the same on every task."""
FLAG_OMEGA = FlagPreset.omega


def text(value) -> str:
    if isinstance(value, tuple):
        return ",".join(map(str, value))  # as --partitions takes them
    if isinstance(value, float):
        return f"{value:g}"
    return str(value)


def control(get: Callable[[Any], Any], other: str | None = None) -> str:
    """A control preset's value in each thesis domain (Table 4.1) and on any other task (ours, or ``other``)."""
    values = [text(get(p)) for p in PRESETS.values()]
    rest = other or text(get(TASK))
    if len(set(values)) == 1 and values[0] == rest:
        return f"{rest} on every control task"
    return ", ".join([*(f"{_DOMAINS.get(env, env)} {v}" for env, v in zip(PRESETS, values)), f"other tasks {rest}"])


def profiles(get: Callable[[Any], Any]) -> str:
    """A CarRacing value per profile: ``small 60 / paper 8000`` (or ``128 in both profiles``)."""
    values = {name: text(get(LPSA_PROFILES[name])) for name in ("small", "paper")}
    if len(set(values.values())) == 1:
        return f"{values['small']} in both profiles"
    return " / ".join(f"{name} {value}" for name, value in values.items())


STORE_HELP = "Run store folder (default: $ABSHAPE_STORE if set, else ./abshape-runs)."
EPISODES_HELP = (f"Training episodes (default: {control(lambda p: p.dqn.episodes)}; Flag Collection "
                 f"{QLambdaConfig().episodes}; CarRacing, by profile: {profiles(lambda p: p.ground.episodes)}, "
                 f"--method abstract {profiles(lambda p: p.abstract.episodes)}). Under the automatic rules "
                 "UPSA's exploration episodes count among them (dqn.exploration_in_budget).")
PARTITIONS_HELP = (f"Abstract-state bins per dimension (default, Table 4.1 \"Abs. Size\": "
                   f"{control(lambda p: p.explore.partitions, 'required')}).")
EXPLORE_PARTITIONS_HELP = (f"Exploration-state bins per dimension, coarser (default, Table 4.1 \"Exp. Size\": "
                           f"{control(lambda p: p.explore.explore_partitions, 'required')}).")
GOAL_HELP = ("Goal expression on abstract-state centres (default, §4.6: "
             f"{control(lambda p: json.dumps(p.amdp.goal), 'required')}).")
REWARD_HELP = f"AMDP reward: step-penalty or mean-return (default, §4.6.4: {control(lambda p: p.amdp.reward_mode)})."
EXPLORE_REPEAT_HELP = ("Ground steps per exploratory action (default, Table 4.1 \"Action Rep.\": "
                       f"{control(lambda p: p.explore.action_repeat)}).")
UNSEEN_HELP = (f"Value of unexplored abstract states: worst, zero (the thesis's, §4.3), nearest (the value of the nearest "
               f"valued state in the grid) or best (the best value of any) (default: {TASK.solve.unseen}).")
SCALE_HELP = (f"upsa: Φ's units: value (Φ = V, the thesis) or auto (V in the ground reward's units, so one ω = 1 "
              f"fits every task; docs/upsa.md) (default: {TASK.shaping.scale}).")
OMEGA_HELP = (f"Shaping scale ω of the shaped methods (default: {control(lambda p: p.shaping.omega)}; Flag Collection "
              f"{text(FLAG_OMEGA)} (§3.4); CarRacing {text(LPSA_PROFILES['small'].omega)} (Table 5.2)).")
GAMMA_HELP = (f"Discount γ, the learner's (default: {control(lambda p: p.solve.gamma)}; Flag Collection "
              f"{text(FLAG_SOLVE.gamma)}).")
DEVICE_HELP = "auto (a GPU when there is one), cpu or cuda (default: auto)."

Store = Annotated[str | None, typer.Option("--store", help=STORE_HELP)]  # text: an empty one is refused, not "."
Json = Annotated[bool, typer.Option("--json", help="Print a machine-readable JSON answer.")]
Force = Annotated[bool, typer.Option("--force", help="Rerun the stage even if a finished one exists.")]
Env = Annotated[str, typer.Option("--env", help="Environment id: a thesis domain, a Flag Collection map, CarRacing, "
                                                "or any Gymnasium task with a Box observation and discrete actions.")]
Seed = Annotated[int | None, typer.Option("--seed", help="Seed (default: 0).")]
CheckpointEvery = Annotated[float, typer.Option("--checkpoint-every", metavar="SECONDS", help="DQN trainings (World Models: at generation ends): save a checkpoint at the first episode end after this many seconds (and never sooner than 20× a checkpoint's own cost); a rerun after Ctrl-C or a crash continues from the last one, to the same result. 0: every episode.")]
Partitions = Annotated[str | None, typer.Option("--partitions", help=PARTITIONS_HELP)]
ExplorePartitions = Annotated[str | None, typer.Option("--explore-partitions", help=EXPLORE_PARTITIONS_HELP)]
NAMES_HELP = "Names of the state's dimensions for goal expressions, e.g. x,v (default: the thesis domain's, or x0,x1,…)."
Names = Annotated[str | None, typer.Option("--names", help=NAMES_HELP)]
Settings = Annotated[list[str] | None, typer.Option("--set", help="Change any configuration value, e.g. --set dqn.learning_rate=3e-4 --set dqn.hidden=128,128 (repeatable; a bad key lists the valid ones).")]
ConfigFile = Annotated[Path | None, typer.Option("--config", help="A TOML file of settings, e.g. \\[dqn] learning_rate = 3e-4 (applied before --set).")]

TILING_HELP = "Flag Collection: k×k tiles as the abstraction (thesis §3.2)."
ABSTRACTION_HELP = "Flag Collection: tiling or rooms (the map's hand labels); default: none (unshaped), or tiling with --tiling."
PROFILE_HELP = "CarRacing: small (a 2-core CPU, < 30 min) or paper (Table 5.2; World Models: its ~24 h budget)."
MAP_HELP = "A map file of your own (with --env abshape/FlagCollection-v0); the format: docs/environments.md."
Tiling = Annotated[int | None, typer.Option("--tiling", help=TILING_HELP)]
Abstraction = Annotated[str | None, typer.Option("--abstraction", help=ABSTRACTION_HELP)]
Profile = Annotated[str, typer.Option("--profile", help=PROFILE_HELP)]
MapFile = Annotated[str | None, typer.Option("--map", help=MAP_HELP)]


# train's help panels, by method (options in none apply to every method)
CONTROL = "UPSA and MRL (control tasks)"
UPSA = "UPSA"
FLAG = "Q(λ) on Flag Collection"
CAR = "CarRacing: abstract, dqn, lpsa"
BUILT = "Stages you built: upsa, qlambda"

JOBS_HELP = ("Tasks at once for several seeds (worldmodels: for a generation's episodes): worker processes "
             "(default: 1), or with --executor ray Ray tasks (default: the cluster's CPUs).")
EXECUTOR_HELP = ("Where the seeds run: local (this machine) or ray (a Ray cluster: --ray-address or $RAY_ADDRESS; "
                 "neither: a Ray instance on this machine; needs pip install 'abshape\\[ray]'). Only this process "
                 "writes the store either way.")
RAY_ADDRESS_HELP = ("--executor ray: the address of a running Ray cluster, e.g. 10.0.0.5:6379, or auto for the one "
                    "`ray start` began on this machine (default: $RAY_ADDRESS).")


GRID_HELP = ("KEY=V1,V2,…: a configuration key (as --set takes it) and the values to sweep; repeatable: every "
             "combination runs. A key whose value is a tuple separates its values with | (or ;), e.g. "
             "--grid 'explore.partitions=20,20|50,50'.")

PRESET_HELP = ("thesis: Table 4.1 on the thesis's domains, and UPSA's automatic rules on any other task; auto: the "
               "automatic rules everywhere (a partition from a budget of abstract states, bounds from the states "
               "the task visits, the AMDP's terminal states where episodes ended, Φ in the reward's units; "
               "docs/upsa.md) (default: thesis).")
BOUNDS_HELP = (f"The partition's bounds: declared (the observation space's; unbounded sides observed), observed or "
               f"auto (observed where the declared box is missing or much wider than what the task visits) "
               f"(default: {control(lambda p: p.explore.bounds)}).")
Preset = Annotated[str | None, typer.Option("--preset", help=PRESET_HELP)]
Bounds = Annotated[str | None, typer.Option("--bounds", help=BOUNDS_HELP)]
