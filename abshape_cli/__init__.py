"""abshape: automatic abstractions of a task turned into potential-based reward shaping."""

import hashlib
import os
from pathlib import Path

__version__ = "0.1.0"


def _code_version() -> str:
    """The package version plus a hash of its whole source, sub-packages and shipped maps included: a
    stage computed by other code is never reused."""
    root = Path(__file__).parent
    digest = hashlib.sha256()
    for path in sorted([*root.rglob("*.py"), *root.rglob("*.txt")]):
        digest.update(path.relative_to(root).as_posix().encode() + path.read_bytes())
    return f"{__version__}+{digest.hexdigest()[:10]}"


CODE_VERSION = os.environ.get("ABSHAPE_CODE_VERSION") or _code_version()
"""Recorded with every stage and part of its id. ``ABSHAPE_CODE_VERSION`` pins it to an earlier version
(as ``abshape runs show`` lists it), to reuse that version's runs after an edit that cannot change them:
a report, a plot, a docstring. The new stages then record that version too; use it knowingly."""

# Gymnasium's convention (as `import ale_py`): importing the package registers its environments, so
# `import abshape_cli; gym.make("abshape/Catcher-v0")` works.
from abshape_cli import envs as envs  # noqa: E402


def __getattr__(name: str):
    """The Python API (:mod:`abshape_cli.api`), loaded on first use: ``abshape.upsa_potential(...)``
    costs nothing to ``abshape --help``."""
    if name in __all__:
        from abshape_cli import api

        return getattr(api, name)
    raise AttributeError(f"module 'abshape_cli' has no attribute {name!r}")


__all__ = ["upsa_potential", "load_potential", "mrl_potential", "shaped", "lpsa_shaped", "FunctionAbstraction"]
