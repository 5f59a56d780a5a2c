"""Comparison figures whose axes scheduling cannot game: environment steps (exploration included) by
default, each run's own time (its method's median cost per step, so batching does not move a seed's
clock), each curve to its method's median finish and the axis to the latest; one colour per method."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np
import pytest

from abshape_cli import CODE_VERSION
from abshape_cli.report.colours import METHOD_COLOURS, colour, styles
from abshape_cli.report.curves import RunCurve, _draw_row, evaluation_panels, panel, plot_comparison, seconds_per_step
from abshape_cli.report.gridworld import EpisodeCurve, plot_episodes

ENV = "MountainCar-v0"
LONE, BATCHED = 4.5e-4, 2e-4
"""Seconds per step charged to a seed alone in a batch and to one in a batch of many."""


def curve(label: str, seed: int, lengths: np.ndarray, cost: float, *, explore_episodes: int = 0,
          upstream_seconds: float = 0.0) -> RunCurve:
    """A Mountain Car run: return = −length; ``cost`` seconds per step; an exploration of 200-step
    episodes at 0.25 ms a step before it, and ``upstream_seconds`` in all before the learner began."""
    explore = np.full(explore_episodes, 200.0)
    steps = np.cumsum(lengths).astype(float)
    return RunCurve(ENV, label, seed, returns=-lengths.astype(float) - seed, steps=steps, seconds=cost * steps,
                    explore_returns=-explore, explore_steps=np.cumsum(explore),
                    explore_seconds=2.5e-4 * np.cumsum(explore), offset_steps=float(explore.sum()),
                    offset_seconds=upstream_seconds, upstream=explore_episodes > 0)


def sweep() -> list[RunCurve]:
    """DQN improves slowly, UPSA fast after 4 000 exploration steps; one seed of each ran alone in its
    batch (its clock 2.25x the others'); ``upsa, ω = 0.1`` fails fast: 10 episodes, done in under a second."""
    episodes = np.arange(300)
    dqn = np.full(300, 200) - (30 * episodes / 299).astype(int)
    upsa = np.full(300, 200) - (80 * episodes / 299).astype(int)
    return ([curve("dqn", s, dqn, cost) for s, cost in zip(range(3), (BATCHED, BATCHED, LONE))]
            + [curve("upsa", s, upsa, cost, explore_episodes=20, upstream_seconds=2.0)
               for s, cost in zip(range(3), (LONE, BATCHED, BATCHED))]
            + [curve("upsa, ω = 0.1", s, np.full(10, 200), BATCHED, explore_episodes=1, upstream_seconds=0.5)
               for s in range(3)])


def ahead_at_the_end(drawn, labels=("dqn", "upsa")) -> str:
    """The label whose mean is highest at the last grid point where every one of ``labels`` is drawn."""
    both = np.flatnonzero(np.all([np.isfinite(drawn.bands[m].mean) for m in labels], axis=0))[-1]
    return max(labels, key=lambda m: drawn.bands[m].mean[both])


def test_time_and_steps_agree_and_one_failing_configuration_cuts_no_axis():
    curves = sweep()
    steps, time = panel(curves, "steps", window=25), panel(curves, "time", window=25)
    assert ahead_at_the_end(steps) == ahead_at_the_end(time) == "upsa"
    for drawn in (steps, time):
        # the axis ends at the latest median finish, far past the failing configuration's
        assert drawn.end == max(drawn.finishes.values()) > 10 * drawn.finishes["upsa, ω = 0.1"]
        assert drawn.end >= drawn.finishes["dqn"] and drawn.end >= drawn.finishes["upsa"]
        # a curve is drawn to its method's median finish, and no further
        failing = drawn.bands["upsa, ω = 0.1"].mean
        assert np.isnan(failing[drawn.grid > drawn.finishes["upsa, ω = 0.1"]]).all()
    # every seed of a method runs on the method's median cost, so the lone seed's clock is no longer
    assert seconds_per_step([c for c in curves if c.label == "upsa"]) == pytest.approx(BATCHED)
    assert time.finishes["dqn"] == pytest.approx(60_000 * BATCHED - 30 * BATCHED * 150, rel=0.05)
    # the exploration counts: UPSA's steps start at its 4 000 exploration steps
    assert steps.finishes["upsa"] == 4000 + np.cumsum(np.full(300, 200) - (80 * np.arange(300) / 299).astype(int))[-1]


def test_evaluations_are_cut_by_the_same_rule():
    curves = [RunCurve(**{**c.__dict__, "eval_episodes": np.arange(10, len(c.returns) + 1, 10),
                          "eval_returns": c.returns[9::10] + 10}) for c in sweep()]
    drawn, by_episode = evaluation_panels(curves)
    assert drawn.end == max(drawn.finishes.values()) > 10 * drawn.finishes["upsa, ω = 0.1"]
    assert ahead_at_the_end(drawn) == "upsa"
    episodes, band = by_episode["dqn"]
    assert list(episodes[:3]) == [10, 20, 30] and len(episodes) == 30
    explored = next(c for c in curves if c.label == "upsa").explore_episodes
    assert explored > 0 and list(by_episode["upsa"][0][:2]) == [explored + 10, explored + 20]  # exploration's first
    np.testing.assert_allclose(band.mean, np.mean([c.eval_returns for c in curves if c.label == "dqn"], axis=0))


def test_the_figure_draws_steps_by_default_and_bands_fit(tmp_path):
    curves = sweep()
    fig, axes = plt.subplots(1, 4)
    panels = _draw_row(axes, curves, window=25, points=200)
    assert set(panels) == {"raw", "steps", "time"}
    assert "environment steps" in axes[0].get_xlabel() and "seconds" in axes[2].get_xlabel()
    firsts = {line.get_label().split(" (")[0]: line.get_xdata()[0] for line in axes[3].get_lines()
              if " (n=" in line.get_label()}
    assert firsts["DQN"] == 1 and firsts["UPSA"] == 21  # episodes: UPSA's 20 exploration episodes first
    for ax, drawn in zip(axes[:3], panels.values()):
        low, high = ax.get_ylim()
        for band in drawn.bands.values():
            finite = np.isfinite(band.half)
            assert low <= np.min((band.mean - band.half)[finite]) and np.max((band.mean + band.half)[finite]) <= high
    plt.close(fig)
    assert [p.suffix for p in plot_comparison(curves, tmp_path / "cmp")] == [".png", ".pdf"]
    assert plot_comparison(curves, tmp_path / "fig44", axis="time")[0].exists()
    with pytest.raises(ValueError, match="axis"):
        plot_comparison(curves, tmp_path / "x", axis="episodes")


def _line_colours(ax) -> dict[str, str]:
    return {line.get_label().split(" (")[0]: line.get_color() for line in ax.get_lines() if " (n=" in line.get_label()}


def test_a_method_keeps_its_colour_in_every_figure(tmp_path):
    """UPSA is UPSA's colour beside DQN, beside MRL, alone, and as the variants of an ω sweep (told
    apart by line style); Chapter 3's labels keep theirs in Fig 3.3 alike."""
    seen = []
    for subset in (("dqn", "upsa"), ("upsa", "mrl"), ("upsa",), ("upsa, ω = 0.1", "upsa, ω = 1", "dqn")):
        curves = [RunCurve(**{**c.__dict__, "label": label}) for label in subset for c in sweep()[:3]]
        fig, axes = plt.subplots(1, 4)
        _draw_row(axes, curves, window=5, points=50)
        drawn = _line_colours(axes[3])
        plt.close(fig)
        seen.append(drawn)
        assert len(drawn) == len(subset) and all(c == colour(label.lower()) for label, c in drawn.items())
    import matplotlib.colors as mcolors
    upsa = {mcolors.to_hex(d[k]) for d in seen for k in d if k.startswith("UPSA")}
    assert upsa == {mcolors.to_hex(METHOD_COLOURS["upsa"])}
    sweep_styles = styles(["upsa, ω = 0.1", "upsa, ω = 1", "upsa"])
    assert len({s.linestyle for s in sweep_styles.values()}) == 3 and sweep_styles["upsa"].linestyle == "-"
    assert colour("5×5 tiles") != colour("7×7 tiles") and colour("5×5 tiles") == colour("5×5 tiles, ω = 20")
    assert colour("some new method") == colour("some new method")
    for labels in (("Q(λ)", "rooms"), ("rooms", "5×5 tiles")):
        curves = [EpisodeCurve("abshape/FlagCollection-Standard-v0", label, s, -np.arange(20.0) - s, 1.0)
                  for label in labels for s in range(2)]
        plot_episodes(curves, tmp_path / "fig33")


def test_results_read_a_store_into_curves_and_statistics(tmp_path):
    """Through the store: UPSA's exploration steps, after the random episodes that measured its bounds
    (recorded in the exploration's summary), and its seconds are its offset; evaluation returns (stored only
    where an evaluation ran) become the curve's and the statistics' final and best evaluation."""
    from abshape_cli.results import draw_evaluation, group_runs, group_statistics, run_curve
    from registry import RunStore

    store = RunStore(tmp_path / "store", code_version=CODE_VERSION)
    runs = []
    for method in ("dqn", "upsa"):
        for seed in range(3):
            parents: list[str] = []
            if method == "upsa":
                explore = store.start("explore", {"env": ENV, "seed": seed}, seed=seed)
                store.add_metrics(explore, [{"step": i, "key": k, "value": v} for i in range(4) for k, v in
                                            (("return", -200.0), ("time_s", 0.1 * (i + 1)),
                                             ("env_steps", 200 * (i + 1)))])
                bounds = {"rule": "declared", "source": ["observed"], "observed_steps": 300,
                          "episode_return": [-100.0, -200.0], "episode_length": [100, 200],
                          "episode_time": [0.01, 0.03]}
                store.finish(explore, summary={"env_steps": 800, "bounds": bounds}, duration_s=0.4)
                parents = [explore]
            sid = store.start("train", {"method": method, "env": ENV, "seed": seed}, parents, seed=seed)
            rows = []
            for i in range(20):
                rows += [{"step": i, "key": "return", "value": -200.0 + (5 * i if method == "upsa" else i)},
                         {"step": i, "key": "time_s", "value": 0.04 * (i + 1)},
                         {"step": i, "key": "env_steps", "value": 200.0 * (i + 1)}]
                if (i + 1) % 5 == 0:
                    rows.append({"step": i, "key": "eval_return", "value": -150.0 + i + seed})
            store.add_metrics(sid, rows)
            store.finish(sid, duration_s=0.8)
            runs.append(store.get(sid))
    upsa = run_curve(store, runs[3], "upsa")
    assert upsa.offset_steps == 1100 and upsa.offset_seconds == pytest.approx(0.4) and upsa.upstream
    assert list(upsa.explore_steps) == [100, 300, 500, 700, 900, 1100]
    assert list(upsa.explore_returns[:3]) == [-100.0, -200.0, -200.0]
    assert upsa.explore_seconds == pytest.approx([0.01, 0.03, 0.13, 0.23, 0.33, 0.43])
    from abshape_cli.results import run_scores
    never = run_scores(store, runs[3], threshold=1000.0)  # never reached: every step counts, the bounds' too
    assert never["steps_to_threshold"] == 1100 + 20 * 200 and never["reached"] == 0
    assert list(upsa.eval_episodes) == [5, 10, 15, 20] and list(upsa.eval_returns) == [-146.0, -141.0, -136.0, -131.0]
    assert run_curve(store, runs[0], "dqn").offset_steps == 0
    groups = group_runs(runs)
    table = {row["label"]: row["scores"] for row in group_statistics(store, groups)}
    assert table["upsa"]["final_eval"]["mean"] == pytest.approx(-131.0 + 1)  # seeds 0, 1, 2: −131, −130, −129
    assert table["upsa"]["best_eval"]["mean"] == pytest.approx(-130.0)
    assert table["upsa"]["final_eval"]["improvement"]["value"] == 0.5  # the same evaluations as DQN's
    paths = draw_evaluation(store, groups, tmp_path / "eval")
    assert paths[0].exists()
    store.close()
