"""Requests, validated: what a command's options, ``--config`` file and ``--set`` settings ask for, as a
checked configuration, before any store is opened or torch is loaded.

Each function here raises :class:`~abshape_cli.errors.AbshapeError` for a user's mistake, naming the
option; none prints or exits, so the CLI, the sweeps and the benchmarks share them and tests call them
without Typer. The CLI (:mod:`abshape_cli.cli`) parses options into these calls and prints what comes back.
"""

from __future__ import annotations

import dataclasses
import math
import re
import typing
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import tomllib

from abshape_cli.config import AnyPreset, apply_settings, flatten, parse_seeds, parse_settings, setting_keys
from abshape_cli.envs import FAMILIES, env_family
from abshape_cli.errors import AbshapeError
from abshape_cli.methods import Recipe, fixed_sections, method, read_sections, reads
from abshape_cli.presets import automatic_preset, preset
from abshape_cli.store import existing_store, stored_preset

TRAIN_OPTIONS: dict[str, dict[str, str | None]] = {
    "control": {"episodes": "{agent}.episodes", "explore_episodes": "explore.episodes",
                "partitions": "explore.partitions", "explore_partitions": "explore.explore_partitions",
                "names": None, "explore_action_repeat": "explore.action_repeat",
                "action_repeat": "shaping.action_repeat", "unseen": "solve.unseen", "revise": "shaping.revise",
                "shape_on": "shaping.shape_on", "omega": "shaping.omega", "scale": "shaping.scale", "goal": "amdp.goal",
                "reward": "amdp.reward_mode", "bounds": "explore.bounds", "preset": None},
    "flag": {"episodes": "{agent}.episodes", "omega": "omega", "tiling": None, "abstraction": None, "map_file": None},
    "car": {"episodes": "{agent}.episodes", "abstract_episodes": "abstract.episodes", "omega": "omega",
            "device": "device", "vae": None, "profile": None, "generations": "controller.generations",
            "population": "controller.population", "episodes_per_member": "controller.episodes_per_member"},
}
"""Which ``train`` option sets which setting, per environment family (``{agent}``: the method's learner
section; None: an option that chooses the preset itself, e.g. the map)."""

OWN_OPTIONS = {"names": "explore.names", "tiling": "amdp", "abstraction": "amdp", "map_file": "amdp",
               "preset": "explore"}
"""The setting each ``train`` option that chooses the preset itself configures, for
:func:`check_method_options` (``--profile`` chooses every CarRacing setting; ``--vae`` is an input)."""

EXPLORE_OPTIONS: dict[str, tuple[str, dict[str, str | None]]] = {
    "control": ("explore", {"partitions": "explore.partitions", "explore_partitions": "explore.explore_partitions",
                            "episodes": "explore.episodes", "epsilon": "explore.epsilon",
                            "action_repeat": "explore.action_repeat", "names": None, "bounds": "explore.bounds",
                            "preset": None}),
    "car": ("rollouts", {"episodes": "rollouts.episodes"}),
}
"""The exploration stage of each family that has one, and which ``explore`` option sets which setting."""

BUILT = ("explore", "amdp", "solve")
"""The stored stages ``train`` may start after (``--explore``, ``--amdp``, ``--solve``)."""


PRESET_RULES = ("thesis", "auto")
"""``--preset``: ``thesis`` (Table 4.1 on the thesis's domains; every other task gets the automatic rules)
or ``auto`` (UPSA's automatic rules everywhere: :func:`abshape_cli.presets.automatic`)."""


def base_preset(env: str, *, rules: str | None = None, names_text: str | None = None, map_file: str | None = None,
                abstraction: str | None = None, tile: int | None = None, profile: str | None = None) -> AnyPreset:
    """The preset a command starts from: ``env``'s (:func:`abshape_cli.presets.preset`), or with ``rules``
    ``auto`` the automatic rules on a control task (:func:`abshape_cli.presets.automatic_preset`)."""
    check_env(env)
    if rules is not None and rules not in PRESET_RULES:
        raise AbshapeError(f"--preset {rules} is unknown; choose one of: {', '.join(PRESET_RULES)}")
    if rules == "auto":
        if env_family(env) != "control":
            raise AbshapeError(f"--preset auto chooses UPSA's partition, bounds, terminal states and scale; {env} is "
                               f"{FAMILIES[env_family(env)]}, which UPSA does not train on")
        return automatic_preset(env, names(names_text))
    return preset(env, names=names(names_text), map_file=map_file, abstraction=abstraction, tile=tile,
                  profile=profile or "small")


def check_env(env: str | None) -> None:
    """An empty ``--env`` is refused, not read as the default task."""
    if env is not None and not env.strip():
        raise AbshapeError("--env is empty; give an environment id, e.g. --env MountainCar-v0")


def option(name: str) -> str:
    """A parameter's option as the user types it: ``explore_episodes`` → ``--explore-episodes``."""
    return "--map" if name == "map_file" else "--" + name.replace("_", "-")


# -- option values ------------------------------------------------------------------------------------

def bins(text: str | None, name: str) -> tuple[int, ...] | None:
    """``--partitions 20,20`` → (20, 20); ``name`` is the option, which a malformed value's error names."""
    if text is None:
        return None
    from abshape_cli.abstraction.partition import parse_bins  # numpy: not for --help

    try:
        return parse_bins(text)
    except AbshapeError as error:
        raise AbshapeError(f"{option(name)}: {error}") from None


def names(text: str | None) -> tuple[str, ...] | None:
    """``--names x,velocity``: comma-separated identifiers."""
    if text is None:
        return None
    parts = tuple(part.strip() for part in text.split(","))
    if not all(part.isidentifier() for part in parts):
        raise AbshapeError(f"--names '{text}' must be comma-separated identifiers, e.g. --names x,velocity")
    return parts


def snapshots(text: str | None) -> tuple[int, ...] | None:
    """train-vae's ``--snapshots 50,150,300``: the batch counts after which reconstructions are kept."""
    if text is None:
        return None
    try:
        counts = tuple(int(part) for part in text.split(","))
    except ValueError:
        raise AbshapeError(f"--snapshots '{text}' is malformed; give comma-separated batch counts, e.g. "
                           "--snapshots 50,150,300") from None
    if any(n < 1 for n in counts):
        raise AbshapeError(f"--snapshots '{text}' has a batch count below 1; every count must be a positive integer")
    return counts


def listed(values: list[str] | None) -> list[str]:
    """Repeatable options that also take comma-separated lists: ``--method dqn,upsa --method mrl``."""
    return [part.strip() for value in values or [] for part in value.split(",") if part.strip()]


def seeds(seed: int | None, many: str | None) -> list[int]:
    """``--seed`` or ``--seeds``, not both."""
    if seed is not None and many is not None:
        raise AbshapeError(f"give --seed {seed} or --seeds {many}, not both")
    return parse_seeds(seed, many)


def check_executor(jobs: int | None, executor: str, ray_address: str | None) -> None:
    """``--jobs``, ``--executor`` and ``--ray-address``: asking for Ray where it is not installed is a
    one-line error that says how to install it."""
    from abshape_cli.executors import choose  # multiprocessing: not for --help

    if jobs is not None and jobs < 1:
        raise AbshapeError(f"--jobs must be at least 1, got {jobs}")
    choose(executor, ray_address)


# -- configurations -----------------------------------------------------------------------------------

def configure(base: AnyPreset, env: str, options: dict[str, Any], keys: Mapping[str, str | None],
              config_file: Path | None, settings: list[str] | None) -> tuple[Any, dict[str, str]]:
    """``base`` with the options the user gave (each mapped to its setting by ``keys``: ``None`` for an
    option the caller uses itself), then the TOML file, then ``--set``; and, for each setting changed,
    where it came from. An option that has no meaning on ``env`` is refused, not ignored."""
    given = {name: value for name, value in options.items() if value is not None}
    if isinstance(given.get("goal"), str) and not given["goal"].strip():
        raise AbshapeError("--goal is empty; give a condition on the state's dimensions (e.g. --goal \"position > "
                           "0.5\"), or leave it out for the preset's goal (an AMDP without a goal, whose terminal "
                           "states are where episodes ended: --set amdp.goal= with amdp.reward_mode=mean-return)")
    for name in given:
        if name not in keys:
            raise AbshapeError(f"{option(name)} does not apply to {env} ({FAMILIES[env_family(env)]}); there "
                               f"the options are: {', '.join(map(option, keys))}")
    changes: dict[str, Any] = {}
    sources: dict[str, str] = {}
    if config_file is not None:
        try:
            from_file = flatten(tomllib.loads(config_file.read_text()))
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as error:
            raise AbshapeError(f"--config {config_file} is not a readable TOML file ({error})") from None
        changes |= from_file
        sources |= dict.fromkeys(from_file, f"--config {config_file}")
    for name, key in keys.items():
        if key is not None and name in given:
            changes[key], sources[key] = given[name], option(name)
    from_set = parse_settings(settings or [])
    changes |= from_set
    sources |= {key: f"--set {key}" for key in from_set}
    if "explore.episodes" in changes and "explore.episode_share" not in changes and hasattr(base, "explore"):
        changes["explore.episode_share"] = 0.0  # episodes given: they are not sized by the learner's budget
    return apply_settings(base, changes), sources


def check_settings_exist(method_name: str, base: AnyPreset, options: dict[str, Any],
                         keys: Mapping[str, str | None]) -> None:
    """Refuse an option whose setting the method's preset lacks (``--episodes`` for World Models, which
    counts CMA-ES generations)."""
    valid = set(setting_keys(base))
    missing = [name for name, value in options.items() if value is not None and name in keys
               and keys.get(name) not in (None, *valid)]
    if missing:
        raise AbshapeError(f"{', '.join(map(option, missing))} does not apply to --method {method_name}"
                           f" ({', '.join(str(keys[name]) for name in missing)} is no setting of it); see its options "
                           "in abshape train --help")


def check_method_options(method_name: str, recipe: Recipe, config: AnyPreset, options: dict[str, Any],
                         keys: Mapping[str, str | None]) -> None:
    """Refuse an option that does not apply to ``method_name`` (``--partitions`` with ``--method dqn``): its
    setting is in none of the preset sections the method's training records or its upstream stages read."""
    sections = read_sections(recipe, config)
    valid = set(setting_keys(config))

    def applies(name: str) -> bool:
        if name == "vae":
            return "vae" in recipe.inputs or "vae" in recipe.upstream(config)
        if keys.get(name) is not None and keys[name] not in valid:  # --episodes for World Models' generations
            return False
        key = keys.get(name) or OWN_OPTIONS.get(name)
        return key is None or reads(key, sections)

    refused = [name for name, value in options.items() if value is not None and name in keys and not applies(name)]
    if refused:
        taken = [option(name) for name in keys if applies(name)]
        unshaped = (" (this run is not shaped: ω needs --tiling or --abstraction)"
                    if "omega" in refused and env_family(config.env) == "flag" else "")
        raise AbshapeError(f"{', '.join(map(option, refused))} {'does' if len(refused) == 1 else 'do'} not apply to "
                           f"--method {method_name} on {config.env}{unshaped}; its options there are: "
                           f"{', '.join(taken)}")


def check_settings_read(method_name: str, recipe: Recipe, config: AnyPreset, sources: Mapping[str, str]) -> None:
    """Refuse a ``--set`` or ``--config`` setting the method never reads (``--set shaping.omega=5`` for
    ``dqn``; a TOML ``[explore]`` table for it): it would change nothing of the run, silently."""
    sections = read_sections(recipe, config)
    ignored = [(key, source) for key, source in sources.items()
               if source.startswith(("--set", "--config")) and not reads(key, sections)]
    if ignored:
        key, source = ignored[0]
        where = source if source.startswith("--set") else f"{key} in {source}"
        raise AbshapeError(f"{where} is not read by --method {method_name} on {config.env}: it would change nothing; "
                           f"drop it (the method reads the sections: {', '.join(dict.fromkeys(sections))})")


def check_stage_settings(sources: Mapping[str, str], sections: tuple[str, ...], stage: str, fixed_by: str) -> None:
    """A single stage's command reads only its own sections: a setting of another (``--set explore.episodes``
    on ``build-amdp --explore ID``, whose exploration is stored) would change nothing, so it is refused."""
    for key, source in sources.items():
        if key.split(".")[0] not in sections:
            where = source if source.startswith("--set") else f"{key} in {source}"
            raise AbshapeError(f"{where} does not apply to {stage}: {fixed_by}; it reads only "
                               f"{', '.join(f'{s}.*' for s in sections)}")


def check_run_options(method_name: str, env: str | None, *, checkpoint_every: float, default_checkpoint_every: float,
                      batch_seeds: bool) -> None:
    """``--checkpoint-every`` and ``--no-batch-seeds`` for a method whose training neither checkpoints nor
    batches seeds (Q(λ)) would change nothing: refused."""
    if not math.isfinite(checkpoint_every) or checkpoint_every < 0:
        raise AbshapeError(f"--checkpoint-every must be a finite number of seconds, 0 or more, got {checkpoint_every}")
    recipe = method(method_name).recipe(env or "MountainCar-v0")
    if checkpoint_every != default_checkpoint_every and not recipe.resumable:
        raise AbshapeError(f"--checkpoint-every does not apply to --method {method_name}: its training saves no "
                           "checkpoints (a rerun computes it again); drop it")
    if not batch_seeds and not recipe.batched:
        raise AbshapeError(f"--no-batch-seeds does not apply to --method {method_name}: it trains each seed on its "
                           "own anyway; drop it")


@dataclass(frozen=True)
class TrainRequest:
    """``train``'s request, checked: the method, its whole configuration and seeds, the stored stages it
    reads (``inputs``: ``{"vae": id}``) and the one every seed's chain starts after (``after``: ``(kind, id)``)."""

    method: str
    preset: AnyPreset
    seeds: list[int]
    inputs: dict[str, str | None]
    after: tuple[str, str] | None = None

    @property
    def reads_store(self) -> bool:
        """Whether the request names stored stages, so that its store must exist already."""
        return self.after is not None or any(self.inputs.values())


def train_request(method_name: str, env: str | None, chosen: list[int], options: dict[str, Any], *,
                  built: dict[str, str | None], config_file: Path | None = None, settings: list[str] | None = None,
                  store: str | Path | None = None) -> TrainRequest:
    """``train``'s options → a checked :class:`TrainRequest`. ``options`` are its setting options by name
    (``episodes``, ``omega``, … as :data:`TRAIN_OPTIONS` maps them; ``partitions`` already parsed); ``built``
    the stored stages given (``{"explore": id, "amdp": None, "solve": None, "vae": None}``), read in the
    existing ``store``."""
    check_env(env)
    given = [(kind, sid) for kind, sid in built.items() if kind in BUILT and sid]
    vae = built.get("vae")
    if len(given) > 1:
        raise AbshapeError("give at most one of --explore, --amdp and --solve (each brings the stages before it)")
    if given:  # the environment and the upstream configuration are the stored stage's
        base = stored_preset(existing_store(store, read_only=True), given[0][1], given[0][0])
        if env is not None and env != base.env:
            raise AbshapeError(f"--env {env} contradicts --{given[0][0]} {given[0][1]}, a stage on {base.env}")
        env = base.env
    else:
        env = env or "MountainCar-v0"
        base = base_preset(env, rules=options.get("preset"), names_text=options.get("names"),
                           map_file=options.get("map_file"), abstraction=options.get("abstraction"),
                           tile=options.get("tiling"), profile=options.get("profile"))
    recipe = method(method_name).recipe(env)
    keys = {name: key and key.format(agent=recipe.agent) for name, key in TRAIN_OPTIONS[env_family(env)].items()}
    options = {**options, "vae": vae}
    check_settings_exist(method_name, base, options, keys)
    config, sources = configure(base, env, options, keys, config_file, settings)
    check_method_options(method_name, recipe, config, options, keys)
    check_settings_read(method_name, recipe, config, sources)
    if vae is not None and "vae" not in recipe.inputs:  # a method that trains its own VAE unless given one
        if given:
            raise AbshapeError(f"give --vae or --{given[0][0]}, not both (the VAE brings the rollouts it learnt)")
        given = [("vae", vae)]
    after = None
    if given:
        kind, sid = given[0]
        fixed = fixed_sections(method_name, config, kind)
        for key, source in sources.items():
            if key.split(".")[0] in fixed:
                raise AbshapeError(f"{source} contradicts --{kind} {sid}: that stage (and those before it) fixed "
                                   f"the {key.split('.')[0]} configuration; drop the option or build a new stage")
        after = (kind, sid)
    return TrainRequest(method_name, config, chosen, {"vae": vae}, after)


# -- sweep grids --------------------------------------------------------------------------------------

def grid(pairs: list[str], configs: list[AnyPreset], settings: list[str] | None = None,
         config_file: Path | None = None) -> dict[str, list[str]]:
    """``--grid KEY=V1,V2`` → ``{KEY: [V1, V2]}``; a tuple-valued key's values are separated by ``|`` or ``;``.
    The values stay text: the sweep applies them as ``--set`` would (and refuses an unknown key). A key that
    ``--set`` or ``--config`` also sets is refused: the grid's values would replace it at every point."""
    values_of: dict[str, list[str]] = {}
    fixed = {key: f"--set {key}" for key in parse_settings(settings or [])}
    if config_file is not None:
        try:
            fixed |= dict.fromkeys(flatten(tomllib.loads(config_file.read_text())), f"--config {config_file}")
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
            pass  # configure has refused an unreadable file already
    for pair in pairs:
        [(key, text)] = parse_settings([pair], option="--grid").items()
        if key in fixed:
            raise AbshapeError(f"--grid {key} and {fixed[key]} both set {key}: the grid's values would replace it at "
                               "every point; give it once")
        if key in values_of:
            raise AbshapeError(f"--grid {key} is given twice; give its values once: --grid {key}=V1,V2")
        values = [value.strip() for value in re.split(r"[|;]" if _tuple_setting(configs, key) else ",", text)]
        if not all(values):
            raise AbshapeError(f"--grid '{pair}' has an empty value; write --grid KEY=V1,V2")
        values_of[key] = values
    return values_of


def _tuple_setting(configs: list[AnyPreset], key: str) -> bool:
    """Whether ``key`` (``explore.partitions``) names a tuple field in one of ``configs``."""
    *path, name = key.split(".")
    for config in configs:
        section: Any = config
        for part in path:
            section = getattr(section, part, None)
        if dataclasses.is_dataclass(section) and name in {f.name for f in dataclasses.fields(section)}:
            hint = typing.get_type_hints(type(section))[name]
            return any(typing.get_origin(h) is tuple for h in (hint, *typing.get_args(hint)))
    return False


def sweep_requests(methods: list[str], envs: list[str], *, episodes: int | None, profile: str,
                   config_file: Path | None, settings: list[str] | None,
                   rules: str | None = None) -> list[tuple[str, AnyPreset]]:
    """``sweep``'s methods × environments, each with its configuration (``--episodes`` its learner's;
    ``rules``: ``--preset``). A ``--set`` or ``--config`` setting that none of them reads is refused: it
    would change nothing of the sweep (one that some read is theirs; the others run without it)."""
    requests, unread = [], None
    for env_id in envs or ["MountainCar-v0"]:
        base = base_preset(env_id, rules=rules, profile=profile)
        for name in methods or ["upsa"]:
            recipe = method(name).recipe(env_id)
            config, sources = configure(base, env_id, {"episodes": episodes}, {"episodes": f"{recipe.agent}.episodes"},
                                        config_file, settings)
            sections = read_sections(recipe, config)
            ignored = {key: source for key, source in sources.items()
                       if source.startswith(("--set", "--config")) and not reads(key, sections)}
            unread = ignored if unread is None else {k: v for k, v in unread.items() if k in ignored}
            requests.append((name, config))
    if unread:
        key, source = next(iter(unread.items()))
        where = source if source.startswith("--set") else f"{key} in {source}"
        raise AbshapeError(f"{where} is read by none of the swept methods ({', '.join(methods or ['upsa'])}): it "
                           "would change nothing; drop it")
    return requests


# -- plot ---------------------------------------------------------------------------------------------

FIGURE_OPTIONS = {"maps": (), "partition": ("env", "tiling", "abstraction", "map_file"),
                  "curves": ("run_ids", "env", "method", "where", "label", "merge_versions", "stats", "baseline",
                             "threshold", "store", "axis", "evaluation")}
"""The options each ``plot --figure`` reads (``timing`` as ``curves``); every other one is refused."""


def check_figure_options(figure: str, given: dict[str, Any]) -> None:
    taken = FIGURE_OPTIONS.get("curves" if figure == "timing" else figure)
    if taken is None:
        return  # an unknown figure: results.plot_stage names the figures
    refused = [name for name, value in given.items() if value not in (None, []) and name not in taken]
    if refused:
        shown = ["RUN_IDS" if name == "run_ids" else option(name) for name in refused]
        what = {"maps": "draws the six shipped maps", "partition": "draws a map and its abstraction"}.get(
            figure, "draws stored training runs")
        raise AbshapeError(f"--figure {figure} {what}; {', '.join(shown)} {'does' if len(shown) == 1 else 'do'} not "
                           f"apply to it (it takes: {', '.join(map(option, taken)) or 'only --out'})")


def configuration_keys() -> set[str]:
    """Every key a stored training's configuration may have: ``method``, ``env``, ``seed`` and each field of
    each family's preset, dotted (``shaping.omega``, ``explore.partitions``, ``omega``)."""
    from abshape_cli.presets import flag_preset, lpsa_preset

    def walk(config, prefix: str = "") -> set[str]:
        keys: set[str] = set()
        for f in dataclasses.fields(config):
            value = getattr(config, f.name)
            keys |= walk(value, f"{prefix}{f.name}.") if dataclasses.is_dataclass(value) else {prefix + f.name}
        return keys

    presets = (preset("MountainCar-v0"), flag_preset("abshape/FlagCollection-Standard-v0"), lpsa_preset("small"))
    return {"method", "env", "seed"}.union(*(walk(p) for p in presets))


def check_plot_filters(methods: list[str] | None, where: Mapping[str, str], labels: list[str] | None) -> None:
    """``plot --method``, ``--where`` and ``--label``: a method that does not exist or a key no configuration
    has is named, rather than answered with "no finished training runs"."""
    for name in [*(methods or []), *([where["method"]] if "method" in where else [])]:
        method(name)
    valid = configuration_keys()
    for option_name, keys in (("--where", list(where)), ("--label", labels or [])):
        for key in keys:
            if key not in valid:
                near = sorted(k for k in valid if k.rpartition(".")[2] == key.rpartition(".")[2])
                hint = f"; did you mean {', '.join(near)}?" if near else " (see abshape runs show ID for a run's keys)"
                raise AbshapeError(f"{option_name} {key}: no training configuration has that key{hint}")


def check_evaluate(episodes: int, video: Path | None, video_episodes: int | None) -> None:
    """``evaluate``'s options, before the store is opened: episodes, and a video file that can be written."""
    if episodes < 1:
        raise AbshapeError(f"--episodes must be at least 1, got {episodes}")
    if video_episodes is not None:
        if video is None:
            raise AbshapeError("--video-episodes says how many episodes --video shows; add --video out.mp4")
        if not 1 <= video_episodes <= episodes:
            raise AbshapeError(f"--video-episodes must be between 1 and --episodes ({episodes}), got {video_episodes}")
    if video is not None:
        from abshape_cli.report.video import video_problem  # numpy only

        problem = video_problem(video)
        if problem:
            raise AbshapeError(problem)


def check_tensorboard(folder: Path | None) -> None:
    """``--tensorboard DIR``: the tensorboard package (the optional extra) and a folder that can be made."""
    if folder is None:
        return
    import importlib.util

    if importlib.util.find_spec("tensorboard") is None:
        raise AbshapeError(f"--tensorboard {folder} needs the tensorboard package: pip install 'abshape[tensorboard]'")
    if folder.exists() and not folder.is_dir():
        raise AbshapeError(f"--tensorboard {folder} is a file; give a folder")
