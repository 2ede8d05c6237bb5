"""Exceptions of the wire contract. Each subclasses a builtin so callers can catch either."""
from __future__ import annotations

# Error codes carried by ErrorReply.code (docs/wire.md). "unknown_robot" and "unavailable" extend the
# v1 list additively: an admin op on a robot the server has never seen, and an op whose backing
# feature is not configured (e.g. snapshot without a snapshot directory).
ERROR_CODES: tuple[str, ...] = (
    "bad_payload",  # not msgpack / not JSON / not a map
    "bad_field",  # missing, wrong type, wrong length, non-finite or unknown field; message names it
    "bad_version",  # schema version field "v" missing or not 1
    "bad_robot_id",  # robot id in the key does not match ROBOT_ID_PATTERN
    "unknown_op",  # admin op not in ADMIN_OPS
    "unknown_robot",  # admin op on a robot the server does not hold
    "unavailable",  # op exists but is not available on this server
    "overloaded",  # the server shed this work
    "internal",  # a bug on the server side; the message says what failed
)


class FfcompError(Exception):
    """The root of every error ffcomp raises on purpose: the wire contract's, the service's (and its
    recording's) and the client's. Here, at the bottom of the imports, so that every package can
    derive from it; each subclass also subclasses the builtin its callers may already catch."""


class MessageError(FfcompError, ValueError):
    """A message does not satisfy the wire contract.

    ``code`` is one of :data:`ERROR_CODES`; ``field`` is the offending field path (e.g.
    ``"v_des[2]"``) when there is one; ``seq`` is the request's seq when it could be read, so an
    error reply can still be matched to its request.
    """

    def __init__(self, code: str, message: str, *, field: str | None = None, seq: int | None = None) -> None:
        super().__init__(message)
        self.code = code
        self.message = message
        self.field = field
        self.seq = seq

    def __reduce__(self):  # keep code/field/seq through pickling (multiprocessing, pytest-xdist)
        return (_rebuild, (self.code, self.message, self.field, self.seq))


def _rebuild(code: str, message: str, field: str | None, seq: int | None) -> MessageError:
    return MessageError(code, message, field=field, seq=seq)
