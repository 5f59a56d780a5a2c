"""The one exception type for a user's mistake: the CLI prints its message on one line, exit code 2."""


class AbshapeError(Exception):
    """Bad input from the user. The message says what is wrong and what to do."""


class ConfigError(AbshapeError, ValueError):
    """A configuration value out of range: "Expect X, actually: Y"."""


def check(ok: bool, expect: str, actual) -> None:
    """Raise ``ConfigError("Expect <expect>, actually: <actual>")`` unless ``ok``."""
    if not ok:
        raise ConfigError(f"Expect {expect}, actually: {actual}")
