"""Exceptions of the client. Each subclasses a builtin so callers can catch either.

Only construction, configuration and admin calls raise; the control-loop calls (predict,
observe) never do: they fall back and count instead.
"""
from __future__ import annotations

from ffcomp.schemas.errors import FfcompError


class ClientConfigError(FfcompError, ValueError):
    """Bad client configuration: robot id, prefix, timeout, Zenoh config."""


class ServerUnavailable(FfcompError, ConnectionError):
    """No server answered an admin request within its timeout."""


class AdminError(FfcompError, RuntimeError):
    """The server answered an admin request with an ErrorReply (``code``, ``message``)."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message
