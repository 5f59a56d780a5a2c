"""What importing costs: `import abshape_cli` registers the environments; the CLI's help loads no torch,
matplotlib or pandas."""

import subprocess
import sys


def test_import_registers_every_abshape_environment():
    """Gymnasium's convention: `import abshape_cli` is all `gym.make("abshape/…")` needs."""
    code = ("import gymnasium as gym, abshape_cli; "
            "print(sorted(k for k in gym.registry if k.startswith('abshape/')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert "abshape/Catcher-v0" in out and "abshape/PuddleWorld-v0" in out and "abshape/CarRacingDiscrete-v0" in out
    assert "abshape/FlagCollection-Standard-v0" in out


def test_the_cli_help_loads_neither_torch_nor_matplotlib():
    code = ("import sys; from abshape_cli.cli import app; from typer.testing import CliRunner; "
            "CliRunner().invoke(app, ['train', '--help']); CliRunner().invoke(app, ['train', '--method', 'ppo']); "
            "print(sorted(m for m in ('torch', 'matplotlib', 'pandas') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
