"""The repository as a newcomer meets it: nothing tracked is ignored, and the README says how to start."""

import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).parent.parent


def test_no_tracked_file_is_ignored():
    if not (ROOT / ".git").exists():
        pytest.skip("not a git checkout")
    try:
        ignored = subprocess.run(["git", "ls-files", "-ci", "--exclude-standard"], cwd=ROOT, capture_output=True,
                                 text=True, check=True).stdout.split()
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("git is not available")
    assert ignored == []


def test_the_readme_says_how_to_reach_the_command_and_what_a_newcomer_needs():
    text = (ROOT / "README.md").read_text()
    first_command = text.index("\nabshape ")
    assert text.index("source .venv/bin/activate") < first_command and ".venv/bin/abshape" in text[:first_command]
    assert "runs export <vae-id>" in text
    map_line = next(line for line in text.splitlines() if "--map my-map.txt" in line)
    assert "docs/environments.md#flag-collection-chapter-3" in map_line
    assert "about 10 minutes" not in text
