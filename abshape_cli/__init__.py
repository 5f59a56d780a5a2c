"""abshape: automatic abstractions of a task turned into potential-based reward shaping."""

import hashlib
import importlib.abc
import importlib.machinery
import os
import re
import sys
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


CODE_VERSION_SHAPE = re.compile(r"\d+\.\d+\.\d+\+[0-9a-f]+")
"""What a code version looks like: the package version and a hex digest. ``ABSHAPE_CODE_VERSION`` must have
this shape (:func:`abshape_cli.store.check_code_version` refuses another before a store is opened)."""

CODE_VERSION = os.environ.get("ABSHAPE_CODE_VERSION") or _code_version()
"""Recorded with every stage and part of its id. ``ABSHAPE_CODE_VERSION`` pins it to an earlier version
(as ``abshape runs show`` lists it), to reuse that version's runs after an edit that cannot change them:
a report, a plot, a docstring. The new stages then record that version too; use it knowingly."""


class _RegisterAfterGymnasium(importlib.abc.MetaPathFinder):
    """Registers abshape's environments (:mod:`abshape_cli.envs.registration`) the moment Gymnasium has
    been imported, wherever that import happens."""

    def find_spec(self, name, path=None, target=None):
        if name != "gymnasium":
            return None
        sys.meta_path.remove(self)
        spec = importlib.machinery.PathFinder.find_spec(name, path)
        if spec is None or spec.loader is None:
            return spec
        load = spec.loader.exec_module

        def exec_module(module) -> None:
            load(module)
            import abshape_cli.envs.registration  # noqa: F401

        spec.loader.exec_module = exec_module  # type: ignore[method-assign]
        return spec


# Gymnasium's convention (as `import ale_py`): after `import abshape_cli`, gym.make("abshape/Catcher-v0")
# works. Registering needs Gymnasium, which abshape's configuration and `abshape --help` never load: so it
# happens now where Gymnasium is loaded already, else as soon as it is.
if "gymnasium" in sys.modules:
    import abshape_cli.envs.registration  # noqa: F401
elif not any(isinstance(finder, _RegisterAfterGymnasium) for finder in sys.meta_path):
    sys.meta_path.insert(0, _RegisterAfterGymnasium())


def __getattr__(name: str):
    """The Python API (:mod:`abshape_cli.api`), loaded on first use: ``abshape.upsa_potential(...)``
    costs nothing to ``abshape --help``."""
    if name in __all__:
        from abshape_cli import api

        return getattr(api, name)
    raise AttributeError(f"module 'abshape_cli' has no attribute {name!r}")


__all__ = ["upsa_potential", "load_potential", "mrl_potential", "shaped", "lpsa_shaped", "load_agent",
           "FunctionAbstraction"]
