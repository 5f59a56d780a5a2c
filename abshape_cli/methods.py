"""The method table: every training method, declared once.

A method says, per environment family it serves (:data:`abshape_cli.envs.FAMILIES`), which stages come
before its training (:data:`abshape_cli.pipeline.STAGES` names them), which sections of the preset its
training records as configuration, which section is its learning agent, which stored stages the user
must name (``--vae``), and the :mod:`abshape_cli.pipeline` function that trains it. The CLI's checks
and help, the stage chain, the pipeline and the plot labels all read this table, so adding a method is
one entry here plus its algorithm module.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field

from abshape_cli.config import AnyPreset, ControlPreset, FlagPreset
from abshape_cli.envs import FAMILIES, env_family
from abshape_cli.errors import AbshapeError


def _always(*stages: str) -> Callable[[AnyPreset], tuple[str, ...]]:
    return lambda preset: stages


def _shaped(preset: AnyPreset) -> bool:
    """Q(λ) is shaped only when the map has an abstraction (tiles or rooms)."""
    return isinstance(preset, FlagPreset) and preset.amdp.abstraction != "none"


def _qlambda_upstream(preset: AnyPreset) -> tuple[str, ...]:
    return ("knowledge-amdp", "solve") if _shaped(preset) else ()


def _qlambda_sections(preset: AnyPreset) -> tuple[str, ...]:
    return ("amdp", "qlambda", "omega") if _shaped(preset) else ("amdp", "qlambda")  # no ω without shaping


@dataclass(frozen=True)
class Recipe:
    """How a method trains on one environment family."""

    train: str
    """The :mod:`abshape_cli.pipeline` function that trains it: ``(preset, seed, upstream, report) -> StageResult``."""
    agent: str
    """The preset section of the learner (``--episodes`` sets its ``episodes``)."""
    sections: tuple[str, ...] | Callable[[AnyPreset], tuple[str, ...]]
    """Preset sections (``dqn``) or fields (``explore.partitions``) its training stage records (or a
    function of the preset that says which)."""
    upstream: Callable[[AnyPreset], tuple[str, ...]] = _always()
    """Stages computed (or reused) before training, in order; each is the next one's parent."""
    inputs: tuple[str, ...] = ()
    """Stored stages the user names by id (``vae``): the first stage's parent."""
    check: Callable[[AnyPreset], None] = lambda preset: None
    """Refuses a preset the training cannot run on, before anything is written."""


@dataclass(frozen=True)
class Method:
    name: str
    summary: str
    """One line for the help and the docs."""
    recipes: dict[str, Recipe]
    """Environment family → how it trains there."""
    label: Callable[[dict], str] = field(default=lambda config: config["method"])
    """Its legend in figures, from a training stage's configuration."""
    smoothing: int | None = None
    """The episodes its reward curve is smoothed over where the thesis fixes it (Fig 5.10's caption: World
    Models over 20, the other agents over the figure's window, 200); None: the figure's window."""

    def recipe(self, env: str) -> Recipe:
        family = env_family(env)
        if family not in self.recipes:
            serving = [m.name for m in METHODS.values() if family in m.recipes]
            raise AbshapeError(f"--method {self.name} does not train on {env} ({FAMILIES[family]}); there choose "
                               f"one of: {', '.join(serving)}")
        return self.recipes[family]


def _qlambda_label(config: dict) -> str:
    amdp = config["amdp"]
    return {"none": "Q(λ)", "rooms": "rooms"}.get(amdp["abstraction"], f"{amdp['tile']}×{amdp['tile']} tiles")


_MRL_TILES = ("explore.partitions", "explore.names", "explore.low", "explore.high")
"""MRL's coarse tiles are the preset's abstract partition, "the same way that we do" (thesis §4.4)."""


def _check_mrl_tiles(preset: AnyPreset) -> None:
    """MRL learns over fixed tiles from the first step: it needs partitions and bounds on every dimension."""
    if isinstance(preset, ControlPreset):
        cfg = preset.explore
        cfg.require_partitions(exploration=False)
        if not cfg.bounded:
            raise AbshapeError(f"MRL's tiles need bounds on every dimension of {cfg.env}; give them with "
                               f"--set explore.low=... --set explore.high=... ({len(cfg.names)} values each)")

_MRL_SHAPING = ("shaping.omega", "shaping.shape_on", "shaping.action_repeat")
"""What MRL reads of the shaping section (``pipeline.train_control``'s wrapper)."""

METHODS: dict[str, Method] = {m.name: m for m in (
    Method("dqn", "DQN, unshaped (thesis §2.4): the baseline of Chapters 4 and 5", {
        "control": Recipe("train_dqn", "dqn", ("dqn",)),
        "car": Recipe("train_cnn_dqn", "ground", ("ground", "device")),
    }),
    Method("upsa", "DQN shaped by UPSA: explore, build the AMDP, solve it, shape (thesis Chapter 4)", {
        "control": Recipe("train_upsa", "dqn", ("dqn", "shaping"), _always("explore", "amdp", "solve")),
    }),
    Method("mrl", "DQN shaped by MultiGrid RL's online coarse-tile values (thesis §2.6.4, §4.4)", {
        # the shaping wrapper's fields only: UPSA's scale and revision mean nothing to MRL's learned potential
        "control": Recipe("train_mrl", "dqn", ("dqn", *_MRL_SHAPING, "mrl", *_MRL_TILES), check=_check_mrl_tiles),
    }),
    Method("qlambda", "Watkins' Q(λ), unshaped or shaped by a tiling or the rooms (thesis Chapter 3)", {
        "flag": Recipe("train_qlambda", "qlambda", _qlambda_sections, _qlambda_upstream),
    }, label=_qlambda_label),
    Method("abstract", "the abstract agent: a DQN on the VAE's stacked latents (thesis §5.11)", {
        "car": Recipe("train_abstract", "abstract", ("abstract",), inputs=("vae",)),
    }),
    Method("lpsa", "the CNN DQN shaped by the abstract agent's values (LPSA, thesis §5.12)", {
        "car": Recipe("train_lpsa", "ground", ("ground", "device", "omega"), _always("abstract-agent"),
                      inputs=("vae",)),
    }),
    Method("worldmodels", "World Models: the VAE, an MDN-RNN over its latents, a linear controller by CMA-ES "
                          "(thesis §5.5.1, §5.13.1)", {
        "car": Recipe("train_world_models", "controller", ("controller",), _always("rollouts", "vae", "mdn-rnn")),
    }, smoothing=20),
)}


STAGE_SECTIONS = {"explore": "explore", "rollouts": "rollouts", "amdp": "amdp", "knowledge-amdp": "amdp",
                  "solve": "solve", "vae": "vae", "abstract-agent": "abstract",
                  "mdn-rnn": "mdn"}
"""The preset section each upstream stage (:data:`abshape_cli.pipeline.STAGES`) is configured by: here too,
torch-free, for the CLI's checks (tests/test_reliability.py keeps the two equal)."""


def read_sections(recipe: Recipe, preset: AnyPreset) -> tuple[str, ...]:
    """The preset sections (or fields: ``explore.partitions``) a method's run on ``preset`` reads: those its
    training records and those its upstream stages are configured by. A setting outside them changes
    nothing of the run."""
    sections = recipe.sections(preset) if callable(recipe.sections) else recipe.sections
    return (*sections, *(STAGE_SECTIONS[name] for name in recipe.upstream(preset)))


def reads(key: str, sections: tuple[str, ...]) -> bool:
    """Whether the setting ``key`` (``explore.episodes``, ``omega``) is in one of ``sections``."""
    return key in sections or key.split(".")[0] in sections


def method(name: str) -> Method:
    try:
        return METHODS[name]
    except KeyError:
        raise AbshapeError(f"unknown method '{name}'; choose one of: {', '.join(METHODS)}") from None


def train_config(name: str, preset: AnyPreset, seed: int) -> dict:
    """A training stage's configuration: the method, the environment, the seed and the preset sections
    the method records (nothing else, so runs that differ only elsewhere share an id)."""
    config: dict = {"method": name, "env": preset.env, "seed": seed}
    sections = method(name).recipe(preset.env).sections
    for section in sections(preset) if callable(sections) else sections:
        head, _, tail = section.partition(".")
        value = section_value(preset, head)
        if tail:
            config.setdefault(head, {})[tail] = value[tail]
        else:
            config[head] = value
    return config


def section_value(preset: AnyPreset, name: str):
    """A preset section as stored: a dict for a configuration, the plain value for a field (``omega``)."""
    value = getattr(preset, name)
    return dataclasses.asdict(value) if dataclasses.is_dataclass(value) and not isinstance(value, type) else value
