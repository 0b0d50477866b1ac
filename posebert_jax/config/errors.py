"""The one error type of configuration problems (a leaf: every floor may raise it)."""


class ConfigError(ValueError):
    """A configuration, override or config file that cannot be used."""
