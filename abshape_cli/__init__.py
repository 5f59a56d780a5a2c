"""abshape: automatic abstractions of a task turned into potential-based reward shaping."""

import hashlib
from pathlib import Path

__version__ = "0.1.0"


def _code_version() -> str:
    """The package version plus a hash of its source: a stage computed by other code is never reused."""
    digest = hashlib.sha256()
    for path in sorted(Path(__file__).parent.glob("*.py")):
        digest.update(path.name.encode() + path.read_bytes())
    return f"{__version__}+{digest.hexdigest()[:10]}"


CODE_VERSION = _code_version()
