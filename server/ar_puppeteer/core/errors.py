"""One base exception so callers can catch everything this package raises on purpose."""


class ArPuppeteerError(Exception):
    """Base class: every error message says what was wrong and what would be valid."""


class ConfigError(ArPuppeteerError):
    """A robot TOML or CLI option is missing, malformed or names something that does not exist."""


class UnstableGainsError(ArPuppeteerError):
    """Simulation gains that would blow up at the configured time step."""
