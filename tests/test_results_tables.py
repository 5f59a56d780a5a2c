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
])
def test_every_bootstrap_cell_a_script_prints_is_on_its_page(script, stored, page, monkeypatch, capsys):
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks" / "results"))
    monkeypatch.setattr(sys, "argv", [script, "--tables-from", str(ROOT / "docs" / "results" / f"{stored}.json")])
    importlib.import_module(script).main()
    cells = INTERVAL.findall(capsys.readouterr().out)
    assert cells
    text = (ROOT / "docs" / f"{page}.md").read_text().replace("−", "-")  # pages may use the minus sign
    assert [c for c in cells if c not in text] == []
