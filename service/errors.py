"""Exceptions of the service package. Each also subclasses a builtin so callers can catch either."""
from __future__ import annotations

from ffcomp.schemas.errors import FfcompError

__all__ = ["FfcompError", "ConfigError", "InputError", "StateError", "UnavailableError"]


class ConfigError(FfcompError, ValueError):
    """A parameter or configuration value is invalid or unknown; the message names it."""


class InputError(FfcompError, ValueError):
    """A sample given to a learner or compensator is malformed (shape, NaN/Inf, type)."""


class StateError(FfcompError, ValueError):
    """A saved state dict cannot be restored (wrong learner, format version or content)."""


class UnavailableError(FfcompError, RuntimeError):
    """An operation whose backing feature this server does not have (e.g. snapshots turned off)."""
