"""The README's promises, run as a user would."""

import re
from pathlib import Path

import gymnasium as gym

README = Path(__file__).parent.parent / "README.md"


def test_the_readme_snippet_shapes_any_agents_environment(tmp_path, monkeypatch):
    monkeypatch.setenv("ABSHAPE_STORE", str(tmp_path / "store"))
    text = README.read_text()
    code = re.search(r"## Shaping your own agent.*?```python\n(.*?)```", text, re.S).group(1)
    scope: dict = {}
    exec(compile(code, "README.md", "exec"), scope)
    env, potential = scope["env"], scope["potential"]
    assert potential.gamma == 0.995 and potential.reward_mode == "mean-return" and len(set(potential.values)) > 1
    obs, _ = env.reset(seed=0)
    _, shaped, _, _, info = env.step(2)
    assert info["raw_reward"] == -1.0 and shaped != -1.0 and (tmp_path / "store" / "index.db").exists()
    assert isinstance(env, gym.Wrapper)
