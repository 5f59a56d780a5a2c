"""UPSA with nothing hand-set against the unshaped learner, on six tasks and two learners.

Automatic UPSA is `abshape train --method upsa --env TASK --preset auto`: its partition comes from a budget
of abstract states, its bounds from the states the task visits, its AMDP's terminal states from where the
exploration's episodes terminated, and Φ's scale, offset and range from the task's own rewards
(abshape_cli.presets.automatic; docs/upsa.md). Nothing here is given by hand: no goal, no partition, no ω.

Tasks: the thesis's MountainCar-v0, abshape/PuddleWorld-v0 and abshape/Catcher-v0 (their Table 4.1 DQN and
budgets), and Acrobot-v1, CartPole-v1 and LunarLander-v3 (the task preset's). Learners:

- ``dqn``: abshape's DQN, unshaped (``dqn``) and shaped (``upsa``), every seed's exploration included;
- ``sb3``: stable-baselines3's DQN (``sb3dqn``, ``sb3upsa``; the potential solved with SB3's γ) at
  rl-baselines3-zoo's tuned values on the four tasks the zoo has, and at :class:`SB3Config`'s defaults
  (ours: the zoo's Acrobot and LunarLander values, 100 000 steps) on Puddle World and Catcher.

On the thesis's domains it also trains UPSA under the same rules but with the hand-written goal of
Table 4.1 (``--goal``), to show what the goal-free AMDP costs or gains (``--no-goal`` leaves it out).

Per seed, on the environment-steps axis (exploration steps counted): the steps until the trailing
20-episode mean return first reaches the task's threshold (never: the run's total, and the run "fails"),
the area under the return-against-steps curve over the learner's common horizon on the task (the shortest
of its runs, shaped and unshaped; each learner its own: their budgets differ; the mean return per step,
the most recent episode's return at each step), and the best and final greedy evaluation return. Per task
and learner: each method's IQM with its stratified bootstrap 95 % interval, the difference of means with
Welch's interval, and P(shaped > unshaped) with its bootstrap interval (docs/statistics.md). Writes
docs/results/automatic.json and a figure per task, docs/figures/automatic-<task>.{png,pdf}, and prints
the markdown tables of docs/results-automatic.md.

    python benchmarks/results/automatic_results.py --seeds 0-9 --jobs 2                 # every task, both learners
    python benchmarks/results/automatic_results.py --seeds 100-104 --learners dqn --store design --json design.json
    python benchmarks/results/automatic_results.py --seeds 0-9 --learners dqn --set shaping.interpolate=true
    python benchmarks/results/automatic_results.py --quick                               # a smoke run (CI)
    python benchmarks/results/automatic_results.py --tables-from docs/results/automatic.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

import _path  # noqa: F401  (benchmarks/ on sys.path, for quick and machine)
from abshape_cli import CODE_VERSION
from abshape_cli.config import AnyPreset, ControlPreset, apply_settings, override, parse_seeds, parse_settings
from abshape_cli.pipeline.stages import train_stage
from abshape_cli.presets import PRESETS, automatic_preset, preset
from abshape_cli.report.curves import mean_ci
from abshape_cli.report.statistics import difference, iqm, probability_of_improvement, trailing_means
from abshape_cli.results import draw_groups, metrics_frame, plotted_groups, pretraining_episodes
from abshape_cli.store import env_name, existing_store, open_store
from machine import describe
from quick import add_executor, add_quick, add_settings, add_tables_from, outputs, pick, tiny_control, train_all
from registry import UnknownStage

TASKS = ("CartPole-v1", "MountainCar-v0", "Acrobot-v1", "abshape/Catcher-v0", "LunarLander-v3",
         "abshape/PuddleWorld-v0")
"""In the order they train: the cheapest first, the json written after each (a long run reports as it goes)."""
THRESHOLDS = {
    # Ours, fixed before any run of this script: a level the unshaped learner reaches on some seeds within
    # the budget (docs/results-ch4.md, docs/results-new-tasks.md), so that reaching it separates learners.
    "MountainCar-v0": -150.0, "abshape/PuddleWorld-v0": -60.0, "abshape/Catcher-v0": 5.0, "Acrobot-v1": -150.0,
    "CartPole-v1": 150.0, "LunarLander-v3": -50.0,
}
WINDOW = 20
"""Ours: the trailing window of training returns that must reach the threshold (one lucky episode does not)."""
LEARNERS = {"dqn": ("dqn", "upsa"), "sb3": ("sb3dqn", "sb3upsa")}
"""Each learner's unshaped and shaped method."""
HAND_GOAL = "upsa-goal"
"""The label of UPSA under the automatic rules but with Table 4.1's goal and reward (the thesis's domains)."""


def requests(task: str, learners: list[str], quick: bool, settings: dict | None = None, goal: bool = True
             ) -> list[tuple[str, str, AnyPreset]]:
    """(label, method, configuration) for every run on ``task``, each with ``settings`` (``--set``) applied: a
    setting changes only the runs whose method reads it (``shaping.*`` the shaped ones). ``goal``: also UPSA
    with Table 4.1's goal on the thesis's domains (abshape's DQN only)."""
    base, automatic = (apply_settings(chosen, settings or {}) for chosen in (preset(task), automatic_preset(task)))
    assert isinstance(base, ControlPreset) and isinstance(automatic, ControlPreset)
    if quick:
        base, automatic = tiny_control(base), tiny_control(automatic)
        # enough steps for a few episodes after a tiny exploration, whose steps the budget counts
        base, automatic = (override(p, sb3=override(p.sb3, n_timesteps=1_000, learning_starts=0, buffer_size=1_000))
                           for p in (base, automatic))
    out: list[tuple[str, str, AnyPreset]] = []
    for learner in learners:
        unshaped, shaped = LEARNERS[learner]
        if learner == "sb3":
            automatic_sb3 = override(automatic, solve=override(automatic.solve, gamma=automatic.sb3.gamma))
            out += [(unshaped, unshaped, base), (shaped, shaped, automatic_sb3)]
        else:
            out += [(unshaped, unshaped, base), (shaped, shaped, automatic)]
            if goal and task in PRESETS and not quick:  # a smoke run's few range episodes may bound the goal out
                thesis = PRESETS[task]
                out.append((HAND_GOAL, shaped, override(automatic, amdp=thesis.amdp)))
    return out



def pretraining_of(store, run: dict) -> tuple[np.ndarray, np.ndarray]:
    """The (returns, cumulative steps) of the episodes a shaped run's chain played before training: its
    exploration (whose first episodes measured its bounds); empty for an unshaped run."""
    stage = run
    while stage["parents"]:
        stage = store.get(stage["parents"][0])
    returns, steps, _ = pretraining_episodes(store, stage if stage["kind"] == "explore" else None)
    return returns, steps


def per_seed(store, run: dict, threshold: float) -> dict:
    """One run's curve on the steps axis (its exploration first) and its scores but the
    area (:func:`areas`)."""
    frame = metrics_frame(store, run["id"])
    returns, lengths = frame["return"].to_numpy(), frame["length"].to_numpy()
    explore_returns, explore_steps = pretraining_of(store, run)
    offset = float(explore_steps[-1]) if len(explore_steps) else 0.0
    steps = offset + np.cumsum(lengths)
    means = trailing_means(returns, WINDOW)
    reached = np.flatnonzero(means >= threshold)
    evaluations = frame["eval_return"].dropna().to_numpy() if "eval_return" in frame else np.zeros(0)
    return {"seed": run["seed"], "id": run["id"], "exploration_steps": offset,
            "steps_to_threshold": float(steps[reached[0]]) if len(reached) else float(steps[-1]),
            "fails": not len(reached), "total_steps": float(steps[-1]),
            "best_mean_20": float(means.max()), "final_mean_20": float(means[-1]),
            "best_eval": float(evaluations.max()) if len(evaluations) else None,
            "final_eval": float(evaluations[-1]) if len(evaluations) else None,
            "train_seconds": run["summary"]["train_seconds"],
            "curve": {"steps": np.concatenate([explore_steps, steps]).tolist(),
                      "returns": np.concatenate([explore_returns, returns]).tolist()}}


def areas(runs: list[dict], horizon: float) -> None:
    """Each run's area under its return-against-steps curve up to ``horizon``, per step: the mean, over the
    steps 0 … horizon, of the return of the most recent episode (before the first one ends, the first's)."""
    grid = np.linspace(0.0, horizon, 1000)
    for run in runs:
        steps, returns = np.asarray(run["curve"]["steps"]), np.asarray(run["curve"]["returns"])
        index = np.clip(np.searchsorted(steps, grid, side="right") - 1, 0, len(returns) - 1)
        run["area"] = float(returns[index].mean())


def learner_horizons(by_label: dict[str, list[dict]]) -> dict[str, float]:
    """Each learner's areas (:func:`areas`) over its common horizon on a task: the shortest of its runs'
    total steps, the unshaped method's, the shaped one's and, for abshape's DQN, the hand goal's. A learner's
    horizon is its own, since the learners' budgets differ (CartPole: 300 episodes, some 13 000 steps, for
    abshape's DQN; the zoo's 50 000 steps for SB3's)."""
    horizons = {}
    for learner, pair in LEARNERS.items():
        labels = [label for label in (*pair, HAND_GOAL if learner == "dqn" else None) if label in by_label]
        if labels:
            horizons[learner] = min(run["total_steps"] for label in labels for run in by_label[label])
            for label in labels:
                areas(by_label[label], horizons[learner])
    return horizons


SCORES = {"steps_to_threshold": "steps to threshold", "area": "area (mean return per step)",
          "best_eval": "best greedy evaluation", "final_eval": "final greedy evaluation"}
"""The per-seed scores compared; steps to threshold is better lower, the others higher."""


def compare(shaped: list[dict], unshaped: list[dict]) -> dict:
    """A shaped method's scores against the unshaped ones: the mean difference with Welch's interval, each
    side's IQM, and P(shaped better), on every score; fails counted."""
    out: dict = {"fails": [sum(r["fails"] for r in shaped), sum(r["fails"] for r in unshaped)]}
    for key in SCORES:
        a = np.array([np.nan if r[key] is None else r[key] for r in shaped], dtype=float)
        b = np.array([np.nan if r[key] is None else r[key] for r in unshaped], dtype=float)
        if not np.isfinite(a).any() or not np.isfinite(b).any():
            continue
        sign = -1.0 if key == "steps_to_threshold" else 1.0  # fewer steps is better
        d = difference(a, b)
        out[key] = {"difference": d.difference, "half_width": d.half_width,
                    "iqm": list(iqm(a)), "baseline_iqm": list(iqm(b)),
                    "p_better": list(probability_of_improvement((sign * a, sign * b)))}
    return out


def versus(task: str, by_label: dict[str, list[dict]], earlier: dict, store) -> dict:
    """Each shaped method of this run against the same method of an ``earlier`` results json of this script
    (its runs read from ``store``): a rule's change, all else equal. The area is over both runs' common
    horizon; needs the curves, so it runs before they are dropped."""
    unshaped = {pair[0] for pair in LEARNERS.values()}
    theirs = earlier["tasks"].get(task, {}).get("runs", {})
    out = {}
    for label in [label for label in by_label if label in theirs and label not in unshaped]:
        try:
            stored = [store.get(run["id"]) for run in theirs[label]]
        except UnknownStage:
            raise SystemExit(f"--versus: {task}'s {label} runs are not in that store; give the store they trained "
                             "in (--versus-store)") from None
        then = [per_seed(store, run, THRESHOLDS[task]) for run in stored]
        now = [dict(run) for run in by_label[label]]
        areas(now + then, min(run["total_steps"] for run in now + then))
        out[label] = compare(now, then)
    return out


def verdict(comparison: dict) -> str:
    """better / worse / no difference, by the area's Welch interval (the score that sees the whole run)."""
    area = comparison.get("area")
    if area is None or not np.isfinite(area["half_width"]):
        return "—"
    low, high = area["difference"] - area["half_width"], area["difference"] + area["half_width"]
    return "better" if low > 0 else "worse" if high < 0 else "no difference"


def tables(results: dict) -> str:
    settings = "".join(f"; --set {key}={value}" for key, value in results.get("settings", {}).items())
    lines = [f"Seeds {results['seeds']}{settings}; threshold reached by the trailing {WINDOW}-episode mean; 95 % "
             "intervals (Welch for differences, stratified bootstrap for IQM and P).", ""]
    for learner, label in (("dqn", "abshape's DQN"), ("sb3", "SB3's DQN (rl-baselines3-zoo values)")):
        rows = [(task, data) for task, data in results["tasks"].items() if learner in data["comparisons"]]
        if not rows:
            continue
        lines += [f"**{label}**", "",
                  "| task | fails (UPSA / unshaped) | steps to threshold, UPSA − unshaped | area, UPSA − unshaped "
                  "| P(UPSA better), area | best eval, UPSA − unshaped | verdict |",
                  "|---|---|---|---|---|---|---|"]
        for task, data in rows:
            c = data["comparisons"][learner]
            lines.append(f"| {env_name(task)} | {c['fails'][0]} / {c['fails'][1]} "
                         f"| {_diff(c, 'steps_to_threshold', 0)} | {_diff(c, 'area', 1)} | {_p(c, 'area')} "
                         f"| {_diff(c, 'best_eval', 1)} | {verdict(c)} |")
        lines.append("")
    goal_rows = [(task, data["comparisons"]["goal"]) for task, data in results["tasks"].items()
                 if "goal" in data["comparisons"]]
    if goal_rows:
        lines += ["**Goal-free against Table 4.1's goal (abshape's DQN, both under the automatic rules)**", "",
                  "| task | fails (goal-free / goal) | area, goal-free − goal | P(goal-free better), area | verdict |",
                  "|---|---|---|---|---|"]
        for task, c in goal_rows:
            lines.append(f"| {env_name(task)} | {c['fails'][0]} / {c['fails'][1]} | {_diff(c, 'area', 1)} "
                         f"| {_p(c, 'area')} | {verdict(c)} |")
    versus_rows = [(task, label, c) for task, data in results["tasks"].items()
                   for label, c in data.get("versus", {}).items()]
    if versus_rows:
        lines += ["", f"**Against {results['versus']} (each shaped method, this run − that one's, at their common "
                  "horizon)**", "",
                  "| task | method | fails (this / that) | steps to threshold, this − that | area, this − that "
                  "| P(this better), area | best eval, this − that | verdict |", "|---|---|---|---|---|---|---|---|"]
        for task, label, c in versus_rows:
            lines.append(f"| {env_name(task)} | {label} | {c['fails'][0]} / {c['fails'][1]} "
                         f"| {_diff(c, 'steps_to_threshold', 0)} | {_diff(c, 'area', 1)} | {_p(c, 'area')} "
                         f"| {_diff(c, 'best_eval', 1)} | {verdict(c)} |")
    lines += ["", "Per method, mean ± 95 % CI (Student t) over the seeds:", "",
              "| task | method | best trailing-20 mean | best greedy eval | final greedy eval | exploration steps "
              "| total steps | fails |", "|---|---|---|---|---|---|---|---|"]
    for task, data in results["tasks"].items():
        for label, runs in data["runs"].items():
            cells = [_mean_ci([r[key] for r in runs]) for key in ("best_mean_20", "best_eval", "final_eval")]
            lines.append(f"| {env_name(task)} | {label} | {' | '.join(cells)} "
                         f"| {np.mean([r['exploration_steps'] for r in runs]):,.0f} "
                         f"| {np.mean([r['total_steps'] for r in runs]):,.0f} "
                         f"| {sum(r['fails'] for r in runs)} of {len(runs)} |")
    return "\n".join(lines)


def _mean_ci(values: list) -> str:
    finite = np.array([np.nan if v is None else v for v in values], dtype=float)
    if not np.isfinite(finite).any():
        return "—"
    mean, half = mean_ci(finite[:, None])
    return f"{mean[0]:.1f} ± {half[0]:.1f}" if np.isfinite(half[0]) else f"{mean[0]:.1f}"


def _diff(c: dict, key: str, digits: int) -> str:
    if key not in c or not np.isfinite(c[key]["difference"]):
        return "—"
    return f"{c[key]['difference']:+.{digits}f} ± {c[key]['half_width']:.{digits}f}"


def _p(c: dict, key: str) -> str:
    if key not in c:
        return "—"
    value, low, high = c[key]["p_better"]
    return f"{value:.2f} [{low:.2f}, {high:.2f}]"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--store", default="abshape-runs")
    parser.add_argument("--seeds", default=None, help="[0-9; quick: 0-1]")
    parser.add_argument("--tasks", default=",".join(TASKS))
    parser.add_argument("--learners", default="dqn,sb3", help="dqn, sb3 or both [dqn,sb3]")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--figures", default="docs/figures", help="folder of the per-task figures")
    parser.add_argument("--json", default="docs/results/automatic.json")
    parser.add_argument("--versus", metavar="JSON", help="also compare each shaped method with the same method "
                        "in this script's json of an earlier run (another rule, another --set), seed for seed")
    parser.add_argument("--versus-store", metavar="DIR", help="--versus: the store that run trained in [--store]")
    parser.add_argument("--no-goal", action="store_true", help="leave out UPSA with Table 4.1's goal (upsa-goal) on "
                        "the thesis's domains: for a rule that does not change it, whose goal comparison is known")
    add_quick(parser)
    add_settings(parser)
    add_executor(parser)
    add_tables_from(parser)
    args = parser.parse_args()
    if args.tables_from:
        print(tables(json.loads(Path(args.tables_from).read_text())))
        return
    unknown = [task for task in args.tasks.split(",") if task and task not in TASKS]
    if unknown:
        parser.error(f"--tasks {','.join(unknown)}: not one of this page's tasks; give some of {','.join(TASKS)}")
    if args.versus is not None and not Path(args.versus).is_file():
        parser.error(f"--versus {args.versus}: no such file; give a json this script wrote")
    if args.versus_store is not None and args.versus is None:
        parser.error("--versus-store names the store of a --versus json; add --versus")
    with outputs(args, json="automatic.json", figures="figures", store="store"):
        seeds = parse_seeds(None, pick(args.seeds, args.quick, "0-1", "0-9"))
        tasks = [t for t in args.tasks.split(",") if t] if not args.quick else ["MountainCar-v0", "CartPole-v1"]
        learners = [name for name in args.learners.split(",") if name]
        store = open_store(args.store)
        settings = parse_settings(args.settings)
        results: dict = {"code_version": CODE_VERSION, "machine": describe(), "seeds": args.seeds or "0-9",
                         "window": WINDOW, "settings": settings, "tasks": {}}
        earlier = json.loads(Path(args.versus).read_text()) if args.versus else None
        if earlier is not None:
            results["versus"] = f"{Path(args.versus).name} (code version {earlier['code_version']})"
            earlier_store = store if args.versus_store in (None, args.store) else \
                existing_store(args.versus_store, read_only=True)
        for task in tasks:
            runs = requests(task, learners, args.quick, settings, goal=not args.no_goal)
            # a seed whose AMDP came out flat trains as the unshaped learner would: it is one of the results
            train_all(store, [(method, config) for _, method, config in runs], seeds, args, allow_flat_potential=True)
            by_label: dict[str, list[dict]] = {}
            for label, method, config in runs:
                trained = train_stage(store, method, config, seeds, allow_flat_potential=True)  # reused
                by_label[label] = [per_seed(store, run, THRESHOLDS[task]) for run in trained]
            horizons = learner_horizons(by_label)
            comparisons = {learner: compare(by_label[LEARNERS[learner][1]], by_label[LEARNERS[learner][0]])
                           for learner in learners if LEARNERS[learner][0] in by_label}
            if HAND_GOAL in by_label:
                comparisons["goal"] = compare(by_label["upsa"], by_label[HAND_GOAL])
            results["tasks"][task] = {"threshold": THRESHOLDS[task], "horizon": horizons, "runs": by_label,
                                      "comparisons": comparisons}
            if earlier is not None:
                results["tasks"][task]["versus"] = versus(task, by_label, earlier, earlier_store)
            for group in by_label.values():
                for run in group:
                    run.pop("curve")
            figure = Path(args.figures) / f"automatic-{env_name(task).lower()}"
            ids = [run["id"] for group in by_label.values() for run in group]
            draw_groups(store, plotted_groups(store, ids, task), figure, 25)
            Path(args.json).parent.mkdir(parents=True, exist_ok=True)
            Path(args.json).write_text(json.dumps(results, indent=1))
            print(f"{task} done ({len(ids)} runs)", flush=True)
        print(tables(results))


if __name__ == "__main__":
    main()
