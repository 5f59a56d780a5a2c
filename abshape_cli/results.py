"""Reading results out of the run store: metrics, learning curves, figures, tables and exports.

The writers are :mod:`abshape_cli.pipeline.writing`; this module only reads (it changes for other reasons: a new
figure, a new table). The figures themselves are drawn by :mod:`abshape_cli.report`.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from abshape_cli.abstraction.knowledge_amdp import room_partition, tile_partition
from abshape_cli.config import KnowledgeAMDPConfig, flatten
from abshape_cli.envs import env_family
from abshape_cli.envs.layout import MAPS, load_layout, parse_layout
from abshape_cli.errors import AbshapeError
from abshape_cli.methods import METHODS
from abshape_cli.report.curves import AXES, RunCurve, mean_ci, plot_comparison, plot_evaluation
from abshape_cli.report.gridworld import EpisodeCurve, plot_episodes, plot_maps, plot_partition, plot_timing
from abshape_cli.report.statistics import (
    difference,
    evaluation_scores,
    iqm,
    probability_of_improvement,
    steps_to_threshold,
    trailing_means,
)
from abshape_cli.report.world_models import GenerationCurve
from abshape_cli.store import done_stage, env_name
from registry import RunStore


def metrics_frame(store: RunStore, stage_id: str) -> pd.DataFrame:
    """A stage's metrics, wide: one row per step (episode), one column per key."""
    rows = store.metrics(stage_id)
    if not rows:
        return pd.DataFrame()
    return pd.DataFrame(rows).pivot(index="step", columns="key", values="value").rename_axis(columns=None)


def upstream(store: RunStore, train: dict) -> list[dict]:
    """The stages a training run's chain consists of before it (explore, amdp, solve for UPSA), root first."""
    chain: list[dict] = []
    stage = train
    while stage["parents"]:
        stage = store.get(stage["parents"][0])
        chain.insert(0, stage)
    return chain


def run_label(config: dict) -> str:
    """A training run's method, as legends name it (``upsa``, ``5×5 tiles``): its method's label."""
    return METHODS[config["method"]].label(config)


@dataclass(frozen=True)
class RunGroup:
    """Runs of one configuration (everything but the seed) and one code version: one curve."""

    label: str
    config: dict
    """The shared configuration, seed left out."""
    code_version: str
    runs: tuple[dict, ...]

    @property
    def seeds(self) -> list[int]:
        return sorted(run["seed"] for run in self.runs)

    def as_json(self) -> dict:
        return {"label": self.label, "env": self.config["env"], "method": self.config["method"],
                "code_version": self.code_version, "seeds": self.seeds, "runs": [run["id"] for run in self.runs]}


def _shown(value) -> str:
    """A configuration value as a legend shows it: ``[20, 20]`` → ``20×20``, a map's text → its hash."""
    if isinstance(value, list):
        return "×".join(_shown(v) for v in value)
    if isinstance(value, bool):
        return "on" if value else "off"
    if isinstance(value, float):
        return f"{value:g}"
    if value == "":
        return "none"  # an empty goal: the goal-free AMDP
    if isinstance(value, str) and len(value) > 24:
        return "#" + hashlib.sha256(value.encode()).hexdigest()[:6]
    return str(value)


def _name(key: str, keys: list[str]) -> str:
    """The shortest unambiguous name of ``key`` among ``keys`` (its last part, unless two share it)."""
    last = key.rsplit(".", 1)[-1]
    name = key if sum(k.rsplit(".", 1)[-1] == last for k in keys) > 1 else last
    return "ω =" if name == "omega" else name


def full_config(store: RunStore, train: dict) -> dict:
    """A training run's configuration with its upstream stages' (by kind, seed left out): UPSA's partition
    is its exploration's, so two UPSA runs that differ only there must still be told apart."""
    config = dict(train["config"])
    for stage in upstream(store, train):
        key = stage["kind"] if stage["kind"] not in config else f"{stage['kind']}_stage"
        config[key] = {k: v for k, v in stage["config"].items() if k != "seed"}
    return config


def group_runs(runs: list[dict], *, label_keys: list[str] | None = None,
               merge_versions: bool = False) -> list[RunGroup]:
    """Runs grouped by their whole configuration but the seed (and by code version unless
    ``merge_versions``). Each group's label is its method's, followed by the values in which it differs
    from the other groups of that method on that environment (or the values of ``label_keys``)."""
    grouped: dict[str, list[dict]] = {}
    for run in runs:
        shared = {k: v for k, v in run.get("full_config", run["config"]).items() if k != "seed"}
        version = "" if merge_versions else run["code_version"]
        grouped.setdefault(json.dumps([shared, version], sort_keys=True), []).append(run)
    groups = []
    for members in grouped.values():
        config = {k: v for k, v in members[0].get("full_config", members[0]["config"]).items() if k != "seed"}
        versions = sorted({m["code_version"] for m in members})
        groups.append((config, ",".join(versions), members))
    labelled = []
    for config, version, members in groups:
        rivals = [(c, v) for c, v, _ in groups if c["env"] == config["env"] and run_label(c) == run_label(config)]
        mine = flatten(config) | {"code": version}
        if label_keys:
            keys = [k for k in label_keys if k in mine]
        else:
            theirs = [flatten(c) | {"code": v} for c, v in rivals]
            keys = sorted(k for k in mine if len({json.dumps(other.get(k)) for other in theirs}) > 1)
        parts = [f"{_name(k, keys)} {_shown(mine[k])}" for k in keys]
        label = ", ".join([run_label(config), *parts])
        labelled.append(RunGroup(label, config, version, tuple(sorted(members, key=lambda m: m["seed"]))))
    return sorted(labelled, key=lambda g: (g.config["env"], g.label))


def _matches(config: dict, where: dict[str, str]) -> bool:
    """Whether ``config`` has each ``where`` value, written as the legend shows it or as ``--set`` takes it."""
    values = flatten(config)

    def spellings(value) -> set[str]:
        return {str(value), _shown(value), ",".join(map(str, value)) if isinstance(value, list) else str(value)}

    return all(key in values and where[key] in spellings(values[key]) for key in where)


def _env_steps(frame: pd.DataFrame) -> np.ndarray:
    """Cumulative environment steps at each episode's end: the ``env_steps`` metric, else the lengths summed."""
    if "env_steps" in frame:
        return frame["env_steps"].to_numpy(dtype=float)
    return np.cumsum(frame["length"].to_numpy(dtype=float)) if "length" in frame else np.zeros(len(frame))


def evaluations(frame: pd.DataFrame) -> tuple[np.ndarray, np.ndarray]:
    """A training run's greedy evaluations from its metrics: (training episodes done at each, 1-based;
    mean greedy return). ``eval_return`` is stored at the episode after which the evaluation ran (none
    elsewhere: the store keeps NULL for nan); empty arrays for a run without evaluations."""
    if "eval_return" not in frame:
        return np.zeros(0, dtype=int), np.zeros(0)
    values = frame["eval_return"].to_numpy(dtype=float)
    ran = np.flatnonzero(np.isfinite(values))
    return frame.index.to_numpy()[ran].astype(int) + 1, values[ran]


def pretraining_episodes(store: RunStore, explore: dict | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The episodes a run's chain played before its training, in order: the random episodes that measured
    a ``declared`` box's unbounded sides (their cost, recorded in the exploration's summary) and the
    exploration's own (which under the ``observed`` and ``auto`` bounds begin with the random episodes
    that measured them).
    (returns, cumulative environment steps at each one's end, seconds since the first began); empty
    without an exploration stage."""
    if explore is None:
        return np.zeros(0), np.zeros(0), np.zeros(0)
    bounds = (explore.get("summary") or {}).get("bounds") or {}
    frame = metrics_frame(store, explore["id"])
    b_returns = np.asarray(bounds.get("episode_return", []), dtype=float)
    b_steps = np.cumsum(np.asarray(bounds.get("episode_length", []), dtype=float))
    b_seconds = np.asarray(bounds.get("episode_time", []), dtype=float)
    b_total, b_time = (b_steps[-1], b_seconds[-1]) if len(b_steps) else (0.0, 0.0)
    if frame.empty:
        return b_returns, b_steps, b_seconds
    return (np.concatenate([b_returns, frame["return"].to_numpy(dtype=float)]),
            np.concatenate([b_steps, b_total + _env_steps(frame)]),
            np.concatenate([b_seconds, b_time + frame["time_s"].to_numpy(dtype=float)]))


def run_curve(store: RunStore, train: dict, label: str) -> RunCurve:
    """A training run's curve: its episodes, and before them its upstream stages' cost: their seconds
    and the episodes and environment steps they played (:func:`pretraining_episodes`)."""
    m = metrics_frame(store, train["id"])
    stages = upstream(store, train)
    explore_returns, explore_steps, explore_seconds = pretraining_episodes(
        store, next((s for s in stages if s["kind"] == "explore"), None))
    eval_episodes, eval_returns = evaluations(m)
    return RunCurve(env=train["config"]["env"], label=label, seed=train["seed"],
                    returns=m["return"].to_numpy(dtype=float), steps=_env_steps(m),
                    seconds=m["time_s"].to_numpy(dtype=float),
                    explore_returns=explore_returns, explore_steps=explore_steps, explore_seconds=explore_seconds,
                    offset_steps=float(explore_steps[-1]) if len(explore_steps) else 0.0,
                    offset_seconds=float(sum(s["duration_s"] for s in stages)),
                    upstream=bool(stages), eval_episodes=eval_episodes, eval_returns=eval_returns)


def episode_curve(store: RunStore, train: dict, label: str | None = None) -> EpisodeCurve:
    seconds = train["duration_s"] + sum(s["duration_s"] for s in upstream(store, train))
    returns = metrics_frame(store, train["id"])["return"].dropna().to_numpy()  # a failed episode (NaN) left out
    return EpisodeCurve(env=train["config"]["env"], label=label or run_label(train["config"]), seed=train["seed"],
                        returns=returns, seconds=seconds, window=METHODS[train["config"]["method"]].smoothing)


def generation_curve(store: RunStore, train: dict) -> GenerationCurve:
    """A World Models run's scores per generation (best member, members' mean, CMA mean)."""
    m = metrics_frame(store, train["id"])
    columns = {name: m[f"generation_{name}"].dropna().to_numpy() for name in ("best", "mean", "cma_mean")}
    return GenerationCurve(seed=train["seed"], **columns)


def select_runs(store: RunStore, run_ids: list[str] | None, env: str | None, *, method: list[str] | None = None,
                where: dict[str, str] | None = None) -> list[dict]:
    """The given training runs, or every finished one on ``env`` (all environments when None) whose
    method is one of ``method`` (any when empty) and whose configuration has each ``where`` value
    (``dqn.learning_rate=3e-4``)."""
    if run_ids:
        runs = [{**stage, "full_config": full_config(store, stage)}
                for stage in (done_stage(store, rid, "train") for rid in run_ids)]
    else:
        runs = [{**stage, "full_config": full_config(store, stage)}
                for stage in store.stages(kind="train", status="done")
                if (env is None or stage["config"]["env"] == env)
                and (not method or stage["config"]["method"] in method)]
        before = runs
        runs = [run for run in runs if _matches(run["full_config"], where or {})]
        if before and not runs:  # the env and methods match runs; a --where value matches none of them
            raise AbshapeError(_unmatched(before, where or {}))
    if not runs:
        filters = {"env": env, "method": ",".join(method or []), **(where or {})}
        where_text = "".join(f" {k}={v}" for k, v in filters.items() if v)
        raise AbshapeError(f"no finished training runs{' with' + where_text if where_text else ''}; "
                           "run `abshape train` first or widen the filters")
    return runs


def _unmatched(runs: list[dict], where: dict[str, str]) -> str:
    """Which ``--where`` filter leaves no run, and the values the runs have for it."""
    for key, value in where.items():
        if not any(_matches(run["full_config"], {key: value}) for run in runs):
            have = sorted({_shown(flatten(run["full_config"]).get(key)) for run in runs})
            shown = ", ".join(have[:8]) + (", …" if len(have) > 8 else "")
            return (f"--where {key}={value} matches none of the {len(runs)} finished training runs; their "
                    f"{key} values: {shown}")
    return "the --where filters together match no finished training run; drop one of them"


# -- figures ----------------------------------------------------------------------------------------

def _flag_curves(store: RunStore, groups: list[RunGroup], out: Path, window: int, figure: str,
                 axis: str = AXES[0]) -> list[Path]:
    """Fig 3.3 (return against episodes) or, with ``timing``, Fig 3.4 (seconds per run)."""
    curves = [episode_curve(store, run, g.label) for g in groups for run in g.runs]
    return plot_timing(curves, out) if figure == "timing" else plot_episodes(curves, out)


def _car_curves(store: RunStore, groups: list[RunGroup], out: Path, window: int, figure: str,
                axis: str = AXES[0]) -> list[Path]:
    """Fig 5.10 (return against episodes) and Table 5.3 (agent steps per second)."""
    curves = [episode_curve(store, run, g.label) for g in groups for run in g.runs]
    return plot_episodes(curves, out, window) + [steps_table(groups, out)]


def _control_curves(store: RunStore, groups: list[RunGroup], out: Path, window: int, figure: str,
                    axis: str = AXES[0]) -> list[Path]:
    """Fig 4.4: return against environment steps (``axis``, the default) and each run's own time,
    exploration included, and against episodes (:mod:`abshape_cli.report.curves` gives the rules)."""
    if axis not in AXES:
        raise AbshapeError(f"unknown axis '{axis}'; choose one of: {', '.join(AXES)}")
    return plot_comparison([run_curve(store, run, g.label) for g in groups for run in g.runs], out, window=window,
                           axis=axis)


FAMILY_FIGURES: dict[str, tuple[Callable[..., list[Path]], tuple[str, ...]]] = {
    "flag": (_flag_curves, ("curves", "timing")),
    "car": (_car_curves, ("curves",)),
    "control": (_control_curves, ("curves",)),
}
"""Environment family → how its runs are drawn, and the ``--figure`` kinds it has."""
FIGURES = ("curves", "timing", "maps", "partition")


def default_figure(env: str | None, figure: str) -> Path:
    """Where a figure goes without ``--out``: ``figures/<env>-<figure>`` (``figures/mountaincar-curves``,
    ``figures/flagcollection-standard-partition-7``), or ``figures/<figure>`` for several environments."""
    return Path("figures") / (f"{env_name(env).lower()}-{figure}" if env else figure)


def plotted_groups(store: RunStore, run_ids: list[str] | None, env: str | None, figure: str = "curves", *,
                   method: list[str] | None = None, where: dict[str, str] | None = None,
                   label_keys: list[str] | None = None, merge_versions: bool = False) -> list[RunGroup]:
    """The groups of runs one ``figure`` draws, one curve each (:func:`group_runs`); runs of different
    families have different axes, so one figure holds one family."""
    if figure not in ("curves", "timing"):
        raise AbshapeError(f"unknown figure '{figure}'; choose one of: {', '.join(FIGURES)}")
    runs = select_runs(store, run_ids, env, method=method, where=where)
    families = sorted({env_family(run["config"]["env"]) for run in runs})
    if len(families) > 1:
        raise AbshapeError(f"these runs are of different kinds ({', '.join(families)}) with different axes; "
                           "plot them apart with --env")
    if figure not in FAMILY_FIGURES[families[0]][1]:
        raise AbshapeError(f"--figure {figure} is Fig 3.4, for Q(λ) runs on Flag Collection")
    return group_runs(runs, label_keys=label_keys, merge_versions=merge_versions)


def draw_groups(store: RunStore, groups: list[RunGroup], out: Path | None, window: int,
                figure: str = "curves", axis: str = AXES[0]) -> list[Path]:
    """Draw :func:`plotted_groups`' groups; ``out`` None: :func:`default_figure`. Returns the files written.
    ``axis``: the x axis of a control task's return panels (``steps``, the default, or ``time``)."""
    if out is None:
        envs = sorted({g.config["env"] for g in groups})
        out = default_figure(envs[0] if len(envs) == 1 else None, figure)
    draw, _ = FAMILY_FIGURES[env_family(groups[0].config["env"])]
    return draw(store, groups, out, window, figure, axis)


def draw_evaluation(store: RunStore, groups: list[RunGroup], out: Path | None = None) -> list[Path]:
    """The greedy evaluations of :func:`plotted_groups`' groups (``plot --evaluation``): mean greedy
    return against environment steps (exploration included) and against training episodes; ``out``
    None: ``figures/<env>-evaluation``. Runs without evaluations are left out; none with any is an error."""
    curves = [run_curve(store, run, g.label) for g in groups for run in g.runs
              if env_family(run["config"]["env"]) == "control"]
    if not any(len(c.eval_episodes) for c in curves):
        raise AbshapeError("none of these runs has greedy evaluations; train with --set dqn.eval_every=N (N > 0)")
    if out is None:
        envs = sorted({g.config["env"] for g in groups})
        out = default_figure(envs[0] if len(envs) == 1 else None, "evaluation")
    return plot_evaluation(curves, out)


def plot_stage(store: RunStore, run_ids: list[str] | None, env: str | None, out: Path | None, window: int,
               figure: str = "curves", *, method: list[str] | None = None, where: dict[str, str] | None = None,
               label_keys: list[str] | None = None, merge_versions: bool = False) -> tuple[list[Path], list[RunGroup]]:
    """``curves``: Fig 4.4 for control runs, Fig 3.3 for Q(λ) runs, Fig 5.10 for CarRacing; ``timing``:
    Fig 3.4. One curve per :class:`RunGroup`. Returns the files written and the groups drawn."""
    groups = plotted_groups(store, run_ids, env, figure, method=method, where=where, label_keys=label_keys,
                            merge_versions=merge_versions)
    return draw_groups(store, groups, out, window, figure), groups


# -- statistics of the groups (``plot --stats``) -------------------------------------------------------

SCORES = {"best_mean_100": "best 100-episode mean", "mean_return": "mean return over the run"}
"""The per-seed scores ``plot --stats`` summarises: the best trailing 100-episode mean (the whole run's
mean where a run has fewer episodes) and the mean of every training episode's return (the area under
the reward-per-episode curve, divided by the episodes)."""
EVAL_SCORES = {"final_eval": "final greedy evaluation", "best_eval": "best greedy evaluation"}
"""The scores of runs with greedy evaluations, beside :data:`SCORES`: the last evaluation's mean greedy
return and the best one's (:func:`~abshape_cli.report.statistics.evaluation_scores`)."""


THRESHOLD_SCORE = {"steps_to_threshold": "env steps to the threshold"}
"""With ``plot --stats --threshold R``: the environment steps until a run's trailing 100-episode mean first
reaches R, exploration included (:func:`~abshape_cli.report.statistics.steps_to_threshold`; a run that never
does counts all its steps and is flagged). Fewer is better: its P(improvement) is P(fewer steps)."""
LOWER_IS_BETTER = frozenset(THRESHOLD_SCORE)


def _offset_steps(store: RunStore, run: dict) -> float:
    """The environment steps a run's chain spent before its training (:func:`pretraining_episodes`)."""
    explore = next((s for s in upstream(store, run) if s["kind"] == "explore"), None)
    _, steps, _ = pretraining_episodes(store, explore)
    return float(steps[-1]) if len(steps) else 0.0


def run_scores(store: RunStore, run: dict, threshold: float | None = None) -> dict[str, float]:
    """A training run's :data:`SCORES` from its unshaped returns, its :data:`EVAL_SCORES` where it
    has evaluations, and with ``threshold`` its :data:`THRESHOLD_SCORE` and ``reached`` (1 or 0) where its
    metrics count environment steps."""
    frame = metrics_frame(store, run["id"])
    returns = frame["return"].to_numpy(dtype=float)
    scores = {"best_mean_100": float(trailing_means(returns, 100).max()), "mean_return": float(returns.mean())}
    _, evaluated = evaluations(frame)
    if threshold is not None and ("env_steps" in frame or "length" in frame):
        finite = np.isfinite(returns)
        steps, reached = steps_to_threshold(returns[finite], _env_steps(frame)[finite], threshold,
                                            offset=_offset_steps(store, run))
        scores |= {"steps_to_threshold": steps, "reached": float(reached)}
    return scores | (evaluation_scores(evaluated) if len(evaluated) else {})


UNSHAPED = ("dqn", "Q(λ)")
"""The labels of the unshaped learners (DQN; Q(λ) without an abstraction): the default baselines."""


def baseline_groups(groups: list[RunGroup], baseline: str | None = None) -> dict[str, RunGroup]:
    """Environment → the group the others are compared with there: the one labelled or of the method
    ``baseline``, else the unshaped learner's group (the one labelled plainly ``dqn`` or ``Q(λ)`` if there
    are several), else the first."""
    chosen = {}
    for env in dict.fromkeys(g.config["env"] for g in groups):
        mine = [g for g in groups if g.config["env"] == env]
        if baseline is not None:
            named = [g for g in mine if g.label == baseline] or [g for g in mine if g.config["method"] == baseline]
            if not named:
                raise AbshapeError(f"--baseline {baseline} names no group on {env}; give one of: "
                                   + ", ".join(g.label for g in mine))
        else:
            named = [g for g in mine if g.label in UNSHAPED] or \
                [g for g in mine if run_label(g.config) in UNSHAPED] or mine
        chosen[env] = named[0]
    return chosen


def group_statistics(store: RunStore, groups: list[RunGroup], baseline: str | None = None,
                     threshold: float | None = None) -> list[dict]:
    """Per group and :data:`SCORES` entry: mean ± the half-width of its 95 % t interval, the difference of
    means from the environment's baseline group (:func:`baseline_groups`) with its Welch 95 % interval, the
    interquartile mean with its bootstrap 95 % interval, and P(a run of the group does better than one of
    the baseline's) with its interval (None for the baseline itself, and for a score the baseline lacks).
    The :data:`EVAL_SCORES` follow where a group's runs have evaluations (its runs without any left out of
    them), and with ``threshold`` the :data:`THRESHOLD_SCORE` (``unreached``: the seeds that never got there)."""
    bases = baseline_groups(groups, baseline)
    scores = {run["id"]: run_scores(store, run, threshold) for group in groups for run in group.runs}

    def of(group: RunGroup, key: str) -> np.ndarray:
        return np.array([scores[run["id"]].get(key, np.nan) for run in group.runs])

    table = []
    for group in groups:
        base = bases[group.config["env"]]
        row: dict = {"label": group.label, "env": group.config["env"], "method": group.config["method"],
                     "seeds": group.seeds, "baseline": base.label, "scores": {}}
        keys = [*SCORES, *EVAL_SCORES, *(THRESHOLD_SCORE if threshold is not None else ())]
        for key in [k for k in keys if k in SCORES or any(k in scores[run["id"]] for run in group.runs)]:
            mine, theirs = of(group, key), of(base, key)
            mean, half = (float(v[0]) for v in mean_ci(mine[:, None]))
            compared = group is not base and bool(np.isfinite(theirs).any())
            sign = -1.0 if key in LOWER_IS_BETTER else 1.0
            improvement = probability_of_improvement((sign * mine, sign * theirs)).as_json() if compared else None
            row["scores"][key] = {"mean": mean, "half_width": half if np.isfinite(half) else None,
                                  "difference": difference(mine, theirs).as_json() if compared else None,
                                  "iqm": iqm(mine).as_json(), "improvement": improvement}
        if threshold is not None and "steps_to_threshold" in row["scores"]:
            row["threshold"] = threshold
            row["unreached"] = [run["seed"] for run in group.runs if not scores[run["id"]].get("reached", 1.0)]
        table.append(row)
    return table


def steps_table(groups: list[RunGroup], out: Path) -> Path:
    """Table 5.3: agent steps per second of each group (mean ± 95 % CI over its runs), as markdown."""
    lines = ["| agent | runs | agent steps per second |", "|---|---|---|"]
    for group in groups:
        rates = np.array([[r["summary"]["steps_per_s"]] for r in group.runs])
        mean, half = mean_ci(rates)
        spread = "" if np.isnan(half[0]) else f" ± {half[0]:.2f}"
        lines.append(f"| {group.label} | {len(rates)} | {mean[0]:.2f}{spread} |")
    path = out.with_name(out.name + "-steps-per-second.md")
    path.write_text("\n".join(lines) + "\n")
    return path


def plot_maps_stage(out: Path) -> list[Path]:
    """Fig 3.1: the six shipped maps (needs no run store)."""
    return plot_maps({name: load_layout(name) for name in MAPS}, out)


def plot_partition_stage(cfg: KnowledgeAMDPConfig, out: Path) -> list[Path]:
    """Fig 3.2: a map with its tiling (or rooms) drawn over it (needs no run store)."""
    layout = parse_layout(cfg.layout, cfg.env)
    if cfg.tile is not None:
        return plot_partition(layout, tile_partition(layout, cfg.tile), f"{cfg.env}: {cfg.tile}×{cfg.tile} tiles", out)
    if cfg.abstraction == "rooms":
        return plot_partition(layout, room_partition(layout), f"{cfg.env}: hand-labelled rooms", out)
    raise AbshapeError("--figure partition needs --tiling K or --abstraction rooms")


def integral(frame: pd.DataFrame) -> pd.DataFrame:
    """``frame`` with each column whose every value is a whole number as integers (``200``, not ``200.0``;
    a missing value stays empty); the store keeps every metric as a float."""
    out = frame.copy()
    for column in out.columns:
        values = out[column].dropna()
        if len(values) and pd.api.types.is_float_dtype(values) and bool(np.isfinite(values).all()) \
                and bool((values == values.round()).all()):
            out[column] = out[column].astype("Int64")
    return out


def export_stage(store: RunStore, run_id: str, out_dir: Path) -> list[Path]:
    """Write a stage's metrics (CSV), record (JSON) and artifacts (.npz, .json, .pt) into ``out_dir``."""
    stage = store.get(run_id)
    contents = {name: store.read_artifact(stage["id"], name) for name in
                (a["name"] for a in store.artifacts(stage["id"]))}  # verify every checksum before writing
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = [out_dir / "stage.json"]
    paths[0].write_text(json.dumps(stage, indent=2, default=str))
    frame = metrics_frame(store, stage["id"])
    if not frame.empty:
        paths.append(out_dir / "metrics.csv")
        integral(frame).to_csv(paths[-1], index_label="episode")
    for name, data in contents.items():
        paths.append(out_dir / name)
        paths[-1].write_bytes(data)
    return paths
