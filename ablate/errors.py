"""The error a bad setting raises, below every module that validates one (so that vocabularies
such as corruption specs can raise it without importing the config)."""


class ConfigError(ValueError):
    """A config key or value that cannot be used; the message names the key."""
