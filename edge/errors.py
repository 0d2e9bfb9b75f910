"""The project's error hierarchy.

Every error a user can cause (bad YAML, a bad checkpoint, a driver that cannot reach
its device, a bad CLI argument) is one of these, so the CLI can print one clear line
and exit with a defined code instead of a traceback.
"""

from __future__ import annotations


class EdgeError(Exception):
    """Base of every error the edge controller raises on purpose."""


class ConfigError(EdgeError):
    """The configuration is invalid. The message names the key path and the line."""


class DriverError(EdgeError):
    """A driver could not connect, read or write. Mapped to value quality where it can be."""


class CheckpointError(EdgeError):
    """A checkpoint file is unreadable, truncated or incompatible."""


class ScenarioError(EdgeError):
    """A scenario (built-in or CSV) is malformed."""
