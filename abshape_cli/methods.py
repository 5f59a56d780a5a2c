"""The method table and the stage table: every training method and every upstream stage, declared once.

A method says, per environment family it serves (:data:`abshape_cli.envs.FAMILIES`), which stages come
before its training (named in :data:`STAGES`), which sections of the preset its training records as
configuration, which section is its learning agent, which stored stages the user must name (``--vae``),
the function of :mod:`abshape_cli.pipeline.training` that trains it, and what that training can do:
continue from a checkpoint, train several seeds in one batch, run in the driver, learn on a GPU. The
CLI's checks and help, the planner, the scheduler, the executors' resources and the plot labels all read
these tables, so adding a method is one :class:`Recipe` here plus its training function.

Both tables name their functions rather than hold them, so that this module stays torch-free (the CLI
checks a request against it before it loads torch).
"""

from __future__ import annotations

import dataclasses
import importlib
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
    """How a method trains on one environment family, and what its training can do."""

    train: str
    """The function that trains it (``training.train_control``: :func:`resolve` finds it):
    ``(preset, seed, upstream, report) -> StageResult``, with a fifth argument, the seed's checkpoint, where
    ``resumable``; where ``batched``, ``(runs, checkpoints, reports) -> [StageResult]`` for any number of
    seeds at once."""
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
    check_upstream: str | None = None
    """Refuses a training that its upstream stages' results make impossible, once they are done and before
    the training stage is recorded (``training.check_sb3_budget``: :func:`resolve` finds it):
    ``(preset, upstream) -> None``."""
    resumable: bool = True
    """Its training saves checkpoints and a rerun continues from the last one, to the same result (the
    DQN trainings, hours long at the paper's budgets, and World Models' CMA-ES). Q(λ)'s runs take seconds
    to minutes: a rerun computes them again."""
    batched: bool = False
    """Several seeds (of any methods with a batched recipe, on one environment and DQN configuration) train
    in one process, one batched update for all, bit for bit as one by one."""
    potential: str | None = None
    """A batched training's shaping potential: the function that makes it from the preset and the seed's
    upstream (``training.upsa_potential``; None: unshaped)."""
    in_driver: bool = False
    """Its training is a loop over many small tasks (World Models' episodes): it runs in the driver, its
    tasks on the executor."""
    gpu: bool = False
    """It learns on ``preset.device``: a task of it asks the executor for a GPU when that is ``cuda``."""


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


_MRL_TILES = ("explore.partitions", "explore.abstract_states", "explore.names", "explore.low", "explore.high")
"""MRL's coarse tiles are the preset's abstract partition, "the same way that we do" (thesis §4.4)."""


def _check_mrl_tiles(preset: AnyPreset) -> None:
    """MRL learns over fixed tiles from the first step: it needs partitions and bounds on every dimension."""
    if isinstance(preset, ControlPreset):
        cfg = preset.explore
        cfg.require_partitions(exploration=False)
        if not cfg.bounded:
            raise AbshapeError(f"MRL's tiles need bounds on every dimension of {cfg.env}; give them with "
                               f"--set explore.low=... --set explore.high=... ({len(cfg.names)} values each)")

def _check_sb3_shaping(preset: AnyPreset) -> None:
    """PBRS keeps the optimal policy only for a learner with the potential's γ: SB3's must be the solve's.
    SB3's replay keeps the rewards it was given: it cannot shape what it samples (``shaping.relabel``)."""
    if not isinstance(preset, ControlPreset):
        return
    if preset.shaping.relabel:
        raise AbshapeError("shaping.relabel shapes the transitions abshape's DQN samples from its replay; "
                           "stable-baselines3's DQN keeps the rewards it was given: drop --set shaping.relabel")
    if preset.solve.gamma != preset.sb3.gamma:
        raise AbshapeError(f"SB3's γ is {preset.sb3.gamma:g} on {preset.env} but the AMDP is solved with "
                           f"{preset.solve.gamma:g}; shaping keeps the optimal policy only with one γ: "
                           f"--set solve.gamma={preset.sb3.gamma:g} (or --set sb3.gamma={preset.solve.gamma:g})")


_MRL_SHAPING = ("shaping.omega", "shaping.shape_on", "shaping.action_repeat", "shaping.relabel")
"""What MRL reads of the shaping section (``pipeline.train_control``'s wrapper)."""

METHODS: dict[str, Method] = {m.name: m for m in (
    Method("dqn", "DQN, unshaped (thesis §2.4): the baseline of Chapters 4 and 5", {
        "control": Recipe("training.train_control", "dqn", ("dqn",), batched=True),
        "car": Recipe("training.train_cnn_dqn", "ground", ("ground", "device"), gpu=True),
    }),
    Method("upsa", "DQN shaped by UPSA: explore, build the AMDP, solve it, shape (thesis Chapter 4)", {
        "control": Recipe("training.train_control", "dqn", ("dqn", "shaping"), _always("explore", "amdp", "solve"),
                          batched=True, potential="training.upsa_potential"),
    }),
    Method("mrl", "DQN shaped by MultiGrid RL's online coarse-tile values (thesis §2.6.4, §4.4)", {
        # the shaping wrapper's fields only: UPSA's scale and revision mean nothing to MRL's learned potential
        "control": Recipe("training.train_control", "dqn", ("dqn", *_MRL_SHAPING, "mrl", *_MRL_TILES),
                          check=_check_mrl_tiles, batched=True, potential="training.mrl_potential"),
    }),
    Method("sb3dqn", "stable-baselines3's DQN, unshaped, at rl-baselines3-zoo's tuned values: a strong baseline", {
        "control": Recipe("training.train_sb3", "sb3", ("sb3",), resumable=False),
    }),
    Method("sb3upsa", "stable-baselines3's DQN shaped by UPSA's potential (through abshape.shaped)", {
        "control": Recipe("training.train_sb3", "sb3", ("sb3", "shaping"), _always("explore", "amdp", "solve"),
                          check=_check_sb3_shaping, check_upstream="training.check_sb3_budget", resumable=False),
    }),
    Method("qlambda", "Watkins' Q(λ), unshaped or shaped by a tiling or the rooms (thesis Chapter 3)", {
        "flag": Recipe("training.train_qlambda", "qlambda", _qlambda_sections, _qlambda_upstream, resumable=False),
    }, label=_qlambda_label),
    Method("abstract", "the abstract agent: a DQN on the VAE's stacked latents (thesis §5.11)", {
        "car": Recipe("training.train_abstract", "abstract", ("abstract",), inputs=("vae",)),
    }),
    Method("lpsa", "the CNN DQN shaped by the abstract agent's values (LPSA, thesis §5.12)", {
        "car": Recipe("training.train_lpsa", "ground", ("ground", "device", "omega"), _always("abstract-agent"),
                      inputs=("vae",), gpu=True),
    }),
    Method("worldmodels", "World Models: the VAE, an MDN-RNN over its latents, a linear controller by CMA-ES "
                          "(thesis §5.5.1, §5.13.1)", {
        "car": Recipe("training.train_world_models", "controller", ("controller",),
                      _always("rollouts", "vae", "mdn-rnn"), in_driver=True),
    }, smoothing=20),
)}


# -- the upstream stages ------------------------------------------------------------------------------

@dataclass(frozen=True)
class Stage:
    """An upstream stage: its stored kind, the preset section it is configured by, its configuration
    (from the preset and seed), and the functions that compute it and that refuse an input it would fail
    on, before anything is written: ``module.function`` in :mod:`abshape_cli.pipeline` (``upstream``, or
    ``training`` for the abstract agent LPSA trains first)."""

    kind: str
    section: str
    config: Callable[[AnyPreset, int], dict]
    compute: str
    """``(preset, seed, upstream, report, stage_id) -> (StageResult, Upstream)``."""
    check: str | None = None
    """``(preset, upstream) -> None``, raising :class:`AbshapeError`."""
    parent: str | None = None
    """The stored kind it reads, run on its own (``build-amdp --explore ID``, ``solve``, ``train-vae``)."""
    also: tuple[str, ...] = ()
    """Other preset fields its configuration records (the VAE: the device it learns on)."""


def _seeded(section: str) -> Callable[[AnyPreset, int], dict]:
    return lambda preset, seed: {**section_value(preset, section), "seed": seed}


def _unseeded(section: str) -> Callable[[AnyPreset, int], dict]:
    return lambda preset, seed: section_value(preset, section)  # one stage serves every seed's chain


def _explore_config(preset: AnyPreset, seed: int) -> dict:
    """The exploration's configuration; a coverage-aware one also records the goal it stops on."""
    config = {**section_value(preset, "explore"), "seed": seed}
    if isinstance(preset, ControlPreset) and preset.explore.stop == "coverage":
        config["goal"] = preset.amdp.goal
    return config


def _vae_config(preset: AnyPreset, seed: int) -> dict:
    return {**section_value(preset, "vae"), "seed": seed, "device": section_value(preset, "device")}


STAGES: dict[str, Stage] = {
    "explore": Stage("explore", "explore", _explore_config, "upstream.compute_explore", "upstream.check_explore"),
    "rollouts": Stage("explore", "rollouts", _seeded("rollouts"), "upstream.compute_rollouts"),
    "amdp": Stage("amdp", "amdp", _unseeded("amdp"), "upstream.compute_amdp", "upstream.check_amdp", "explore"),
    "knowledge-amdp": Stage("amdp", "amdp", _unseeded("amdp"), "upstream.compute_knowledge_amdp",
                            "upstream.check_knowledge_amdp"),
    "solve": Stage("solve", "solve", _unseeded("solve"), "upstream.compute_solve", "upstream.check_solve", "amdp"),
    "vae": Stage("vae", "vae", _vae_config, "upstream.compute_vae", "upstream.check_vae", "explore",
                 also=("device",)),
    "mdn-rnn": Stage("mdn-rnn", "mdn", _seeded("mdn"), "upstream.compute_mdn_rnn", "upstream.check_mdn_rnn"),
    "abstract-agent": Stage("train", "abstract", lambda preset, seed: train_config("abstract", preset, seed),
                            "training.compute_abstract_agent"),
}
"""Every stage a method's chain may hold before its training (:attr:`Recipe.upstream` names them)."""




def read_sections(recipe: Recipe, preset: AnyPreset) -> tuple[str, ...]:
    """The preset sections (or fields: ``explore.partitions``) a method's run on ``preset`` reads: those its
    training records and those its upstream stages are configured by. A setting outside them changes
    nothing of the run."""
    sections = recipe.sections(preset) if callable(recipe.sections) else recipe.sections
    upstream = [STAGES[name] for name in recipe.upstream(preset)]
    return (*sections, *(stage.section for stage in upstream), *(field for stage in upstream for field in stage.also))


def fixed_sections(method_name: str, preset: AnyPreset, kind: str) -> list[str]:
    """The preset sections a stored stage of ``kind`` (and the stages before it) already fixed: a
    setting of one of them contradicts the stage the user gave."""
    names = list(method(method_name).recipe(preset.env).upstream(preset))
    kinds = [STAGES[n].kind for n in names]
    if kind not in kinds:
        raise AbshapeError(f"--method {method_name} on {preset.env} reads no {kind} stage; "
                           f"it reads: {', '.join(kinds) or 'none'}")
    return [STAGES[n].section for n in names[:kinds.index(kind) + 1]]


def reads(key: str, sections: tuple[str, ...]) -> bool:
    """Whether the setting ``key`` (``explore.episodes``, ``omega``) is in one of ``sections``."""
    return key in sections or key.split(".")[0] in sections


def resolve(ref: str) -> Callable:
    """The function a table names: ``"training.train_control"`` → :func:`abshape_cli.pipeline.training.train_control`
    (its module imported now: torch and the rest load only when a stage runs)."""
    module, _, name = ref.rpartition(".")
    return getattr(importlib.import_module(f"abshape_cli.pipeline.{module}"), name)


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
