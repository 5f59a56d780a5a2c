"""The results pages' IQM and P(improvement) cells are what the scripts compute from the stored per-seed
numbers (``--tables-from``): a page cannot drift from its json, nor from the statistics' code."""

import importlib
import re
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).parent.parent
INTERVAL = re.compile(r"-?\d+\.\d+ \[-?\d+\.\d+, -?\d+\.\d+\]")
"""A bootstrap cell: ``-169.8 [-189.8, -151.1]``."""


@pytest.mark.parametrize("script, stored, page", [
    ("chapter3_results", "chapter3", "results-ch3"),
    ("chapter3_results", "chapter3-big", "results-ch3"),
    ("chapter4_results", "chapter4", "results-ch4"),
    ("chapter4_results", "mountaincar", "results-mountaincar"),
    ("chapter5_results", "chapter5-small", "results-ch5"),
    ("new_tasks_results", "new-tasks", "results-new-tasks"),
    ("automatic_results", "automatic", "results-automatic"),
    ("automatic_results", "automatic-sb3", "results-automatic"),
    ("automatic_results", "automatic-interpolated", "results-automatic"),
    ("automatic_results", "automatic-interpolated-sb3", "results-automatic"),
    ("automatic_results", "automatic-end-state", "results-automatic"),
    ("automatic_results", "automatic-replay", "results-automatic"),
    ("automatic_results", "automatic-budget-replay", "results-automatic"),
    ("automatic_results", "automatic-budget", "results-automatic"),
    ("automatic_results", "automatic-sb3-budget-replay", "results-automatic"),
    ("automatic_results", "automatic-sb3-budget-replay-pw-catcher", "results-automatic"),
    ("automatic_results", "automatic-terminal-share", "results-automatic"),
    ("automatic_results", "automatic-loudness", "results-automatic"),
    ("automatic_results", "automatic-sb3-loudness", "results-automatic"),
    ("automatic_results", "automatic-unseen-best", "results-automatic"),
    ("automatic_results", "automatic-unseen-best-cap", "results-automatic"),
])
def test_every_bootstrap_cell_a_script_prints_is_on_its_page(script, stored, page, monkeypatch, capsys):
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks" / "results"))
    monkeypatch.setattr(sys, "argv", [script, "--tables-from", str(ROOT / "docs" / "results" / f"{stored}.json")])
    importlib.import_module(script).main()
    cells = INTERVAL.findall(capsys.readouterr().out)
    assert cells
    text = (ROOT / "docs" / f"{page}.md").read_text().replace("−", "-")  # pages may use the minus sign
    assert [c for c in cells if c not in text] == []


def test_versus_compares_each_shaped_method_with_the_earlier_runs_of_that_method(monkeypatch):
    """``automatic_results.py --versus``: a shaped method against the same method of an earlier json, seed for
    seed, at both runs' common horizon; unshaped methods and methods the earlier run lacks are left out."""
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks" / "results"))
    script = importlib.import_module("automatic_results")

    def run(seed: int, level: float, steps: float = 1000.0) -> dict:
        return {"seed": seed, "id": f"{level}-{seed}", "fails": False, "total_steps": steps,
                "steps_to_threshold": steps / 2, "best_eval": level, "final_eval": level,
                "curve": {"steps": [steps / 2, steps], "returns": [level + seed, level + seed]}}

    class Store:
        def get(self, run_id: str) -> dict:
            if run_id.startswith("missing"):
                raise script.UnknownStage(run_id)
            return {"id": run_id}

    earlier_runs = {f"{level}-{seed}": run(seed, level, 800.0) for level in (1.0,) for seed in range(3)}
    monkeypatch.setattr(script, "per_seed", lambda store, stored, threshold: dict(earlier_runs[stored["id"]]))
    now = {"upsa": [run(seed, 3.0) for seed in range(3)], "dqn": [run(seed, 0.0) for seed in range(3)],
           "upsa-goal": [run(seed, 2.0) for seed in range(3)]}
    earlier = {"tasks": {"CartPole-v1": {"runs": {"upsa": [{"id": f"1.0-{s}"} for s in range(3)],
                                                  "dqn": [{"id": "missing-0"}]}}}}
    out = script.versus("CartPole-v1", now, earlier, Store())
    assert list(out) == ["upsa"]  # the unshaped dqn and the earlier run's missing upsa-goal left out
    assert out["upsa"]["area"]["difference"] == pytest.approx(2.0)  # 3 + seed against 1 + seed, every step
    assert out["upsa"]["best_eval"]["difference"] == pytest.approx(2.0)
    assert "area" not in now["upsa"][0]  # this run's own areas (its common horizon) are not overwritten
    earlier["tasks"]["CartPole-v1"]["runs"]["upsa"] = [{"id": "missing-1"}]
    with pytest.raises(SystemExit, match="--versus-store"):
        script.versus("CartPole-v1", now, earlier, Store())


def test_requests_leave_out_the_hand_goal_variant_when_asked(monkeypatch):
    """``automatic_results.py --no-goal``: the thesis's domains train UPSA with Table 4.1's goal beside the
    goal-free one unless it is left out; a task without a thesis preset never has it."""
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks" / "results"))
    script = importlib.import_module("automatic_results")
    labels = [label for label, _, _ in script.requests("abshape/Catcher-v0", ["dqn", "sb3"], quick=False)]
    assert labels == ["dqn", "upsa", "upsa-goal", "sb3dqn", "sb3upsa"]
    labels = [label for label, _, _ in script.requests("abshape/Catcher-v0", ["dqn"], quick=False, goal=False)]
    assert labels == ["dqn", "upsa"]
    assert [label for label, _, _ in script.requests("Acrobot-v1", ["dqn"], quick=False)] == ["dqn", "upsa"]


def test_an_unknown_task_is_refused_before_anything_trains(monkeypatch, capsys, tmp_path):
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks" / "results"))
    script = importlib.import_module("automatic_results")
    monkeypatch.setattr(sys, "argv", ["automatic_results", "--tasks", "Catcher", "--store", str(tmp_path / "store")])
    with pytest.raises(SystemExit) as refused:
        script.main()
    assert refused.value.code == 2 and "abshape/Catcher-v0" in capsys.readouterr().err
    assert not (tmp_path / "store").exists()


def test_each_learner_has_its_own_horizon(monkeypatch):
    """Both learners in one run: abshape's DQN's areas over its runs' shortest total, SB3's over its own (their
    budgets differ), not over the shortest run of all."""
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks" / "results"))
    script = importlib.import_module("automatic_results")

    def run(early: float, late: float, steps: float) -> dict:  # episodes ending at a quarter, a half, the end
        return {"total_steps": steps, "curve": {"steps": [steps / 4, steps / 2, steps], "returns": [early, late, late]}}

    by_label = {"dqn": [run(0.0, 0.0, 1000.0)], "upsa": [run(1.0, 1.0, 1200.0)],
                "sb3dqn": [run(0.0, 10.0, 8000.0)], "sb3upsa": [run(0.0, 10.0, 8000.0)]}
    assert script.learner_horizons(by_label) == {"dqn": 1000.0, "sb3": 8000.0}
    # SB3's area sees its whole run (0 until its second episode ends, 10 after), not its first 1 000 steps
    assert by_label["sb3dqn"][0]["area"] == pytest.approx(5.0, abs=0.05)
    assert by_label["upsa"][0]["area"] == 1.0
