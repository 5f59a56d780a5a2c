"""Reading results out of the run store: metrics, learning curves, figures, tables and exports.

The writers are :mod:`abshape_cli.stages`; this module only reads (it changes for other reasons: a new
figure, a new table). The figures themselves are drawn by :mod:`abshape_cli.report`.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pandas as pd

from abshape_cli.abstraction.knowledge_amdp import room_partition, tile_partition
from abshape_cli.config import KnowledgeAMDPConfig
from abshape_cli.envs import env_family
from abshape_cli.envs.flag_collection import MAPS, load_layout, parse_layout
from abshape_cli.errors import AbshapeError
from abshape_cli.methods import METHODS
from abshape_cli.presets import preset as domain_preset
from abshape_cli.report.curves import RunCurve, mean_ci, plot_comparison
from abshape_cli.report.gridworld import EpisodeCurve, plot_episodes, plot_maps, plot_partition, plot_timing
from abshape_cli.store import done_stage
from registry import RunStore


def metrics_frame(store: RunStore, stage_id: str) -> pd.DataFrame:
    """A stage's metrics, wide: one row per step (episode), one column per key."""
    rows = store.metrics(stage_id)
    if not rows:
        return pd.DataFrame()
    return pd.DataFrame(rows).pivot(index="step", columns="key", values="value").rename_axis(columns=None)


def upstream(store: RunStore, train: dict) -> list[dict]:
    """The stages a training run's chain consists of before it (explore, amdp, solve for UPSA), root first."""
    chain, stage = [], train
    while stage["parents"]:
        stage = store.get(stage["parents"][0])
        chain.insert(0, stage)
    return chain


def run_label(config: dict) -> str:
    """What a training run is, for legends: its method's label, with its ω where that is not the
    preset's (a variant is a curve of its own)."""
    label = METHODS[config["method"]].label(config)
    omega = config.get("shaping", {}).get("omega")
    if omega is not None and omega != getattr(domain_preset(config["env"]), "shaping").omega:
        return f"{label} (ω = {omega:g})"
    return label


def run_curve(store: RunStore, train: dict) -> RunCurve:
    m = metrics_frame(store, train["id"])
    stages = upstream(store, train)
    offset = sum(s["duration_s"] for s in stages)
    explore = metrics_frame(store, stages[0]["id"]) if stages else pd.DataFrame({"return": [], "time_s": []})
    return RunCurve(env=train["config"]["env"], label=run_label(train["config"]), seed=train["seed"],
                    returns=m["return"].to_numpy(), times=offset + m["time_s"].to_numpy(),
                    explore_returns=explore["return"].to_numpy(), explore_times=explore["time_s"].to_numpy(),
                    explore_end=offset if stages else None)


def episode_curve(store: RunStore, train: dict) -> EpisodeCurve:
    seconds = train["duration_s"] + sum(s["duration_s"] for s in upstream(store, train))
    return EpisodeCurve(env=train["config"]["env"], label=run_label(train["config"]), seed=train["seed"],
                        returns=metrics_frame(store, train["id"])["return"].to_numpy(), seconds=seconds)


def select_runs(store: RunStore, run_ids: list[str] | None, env: str | None) -> list[dict]:
    """The given training runs, or for each environment and label (:func:`run_label`) the newest group
    of seeds (same configuration but the seed)."""
    if run_ids:
        runs = [done_stage(store, rid, "train") for rid in run_ids]
    else:
        groups: dict[tuple[str, str], list[dict]] = {}
        for stage in store.stages(kind="train", status="done"):  # newest first
            config = stage["config"]
            if env and config["env"] != env:
                continue
            key = json.dumps({k: v for k, v in config.items() if k != "seed"}, sort_keys=True)
            newest = groups.setdefault((config["env"], run_label(config)), [])
            if not newest or newest[0]["group"] == key:
                newest.append({**stage, "group": key})
        runs = [run for group in groups.values() for run in group]
    if not runs:
        where = f" for {env}" if env else ""
        raise AbshapeError(f"no finished training runs{where}; run `abshape train` first")
    return runs


# -- figures ----------------------------------------------------------------------------------------

def _flag_curves(store: RunStore, runs: list[dict], out: Path, window: int, figure: str) -> list[Path]:
    """Fig 3.3 (return against episodes) or, with ``timing``, Fig 3.4 (seconds per run)."""
    curves = [episode_curve(store, run) for run in runs]
    return plot_timing(curves, out) if figure == "timing" else plot_episodes(curves, out)


def _car_curves(store: RunStore, runs: list[dict], out: Path, window: int, figure: str) -> list[Path]:
    """Fig 5.10 (return against episodes) and Table 5.3 (agent steps per second)."""
    return plot_episodes([episode_curve(store, run) for run in runs], out, window) + [steps_table(runs, out)]


def _control_curves(store: RunStore, runs: list[dict], out: Path, window: int, figure: str) -> list[Path]:
    """Fig 4.4: return against wall-clock time (exploration included) and against episodes."""
    return plot_comparison([run_curve(store, run) for run in runs], out, window=window)


FAMILY_FIGURES: dict[str, tuple[Callable[..., list[Path]], tuple[str, ...]]] = {
    "flag": (_flag_curves, ("curves", "timing")),
    "car": (_car_curves, ("curves",)),
    "control": (_control_curves, ("curves",)),
}
"""Environment family → how its runs are drawn, and the ``--figure`` kinds it has."""
FIGURES = ("curves", "timing", "maps", "partition")


def plot_stage(store: RunStore, run_ids: list[str] | None, env: str | None, out: Path, window: int,
               figure: str = "curves") -> list[Path]:
    """``curves``: Fig 4.4 for control runs, Fig 3.3 for Q(λ) runs, Fig 5.10 for CarRacing; ``timing``:
    Fig 3.4. Runs of different families have different axes, so one figure holds one family."""
    if figure not in ("curves", "timing"):
        raise AbshapeError(f"unknown figure '{figure}'; choose one of: {', '.join(FIGURES)}")
    runs = select_runs(store, run_ids, env)
    families = sorted({env_family(run["config"]["env"]) for run in runs})
    if len(families) > 1:
        raise AbshapeError(f"these runs are of different kinds ({', '.join(families)}) with different axes; "
                           "plot them apart with --env")
    draw, kinds = FAMILY_FIGURES[families[0]]
    if figure not in kinds:
        raise AbshapeError(f"--figure {figure} is Fig 3.4, for Q(λ) runs on Flag Collection")
    return draw(store, runs, out, window, figure)


def steps_table(runs: list[dict], out: Path) -> Path:
    """Table 5.3: agent steps per second of each method (mean ± 95 % CI over its runs), as markdown."""
    lines = ["| agent | runs | agent steps per second |", "|---|---|---|"]
    for label in sorted({run_label(r["config"]) for r in runs}):
        rates = np.array([[r["summary"]["steps_per_s"]] for r in runs if run_label(r["config"]) == label])
        mean, half = mean_ci(rates)
        spread = "" if np.isnan(half[0]) else f" ± {half[0]:.2f}"
        lines.append(f"| {label} | {len(rates)} | {mean[0]:.2f}{spread} |")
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
        frame.to_csv(paths[-1], index_label="episode")
    for name, data in contents.items():
        paths.append(out_dir / name)
        paths[-1].write_bytes(data)
    return paths
