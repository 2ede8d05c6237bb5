"""Key expressions of the wire contract (docs/wire.md) and their builders.

    <prefix>/robot/<id>/predict        queryable   PredictRequest -> PredictReply | ErrorReply
    <prefix>/robot/<id>/observe        subscriber  Observe
    <prefix>/robot/<id>/errors         publisher   ErrorReply for a malformed Observe (or ObserveBatch item)
    <prefix>/errors                    publisher   ErrorReply for an observe that names no valid robot: a bad
                                                   id in an ObserveBatch or an observe key, a bad envelope
    <prefix>/robot/<id>/admin/<op>     queryable   JSON AdminInfo | AdminAck | AdminConfig
    <prefix>/fleet                     queryable   JSON FleetListing, sorted by robot id; selector parameters
                                                   offset, limit page it (<prefix>/fleet?offset=200;limit=100)
    <prefix>/fleet/<server-id>         queryable   JSON FleetListing of that server (<prefix>/fleet/*: every one)
    <prefix>/batch/predict             queryable   PredictBatchRequest -> PredictBatchReply | ErrorReply
    <prefix>/batch/observe             subscriber  ObserveBatch
    <prefix>/server/<server-id>        liveliness token: a server is up (and shares the fleet)
    <prefix>/owner/<id>/<server-id>    liveliness token: that server owns (serves and learns) robot <id>
    <prefix>/robot/<id>/model          publisher + queryable   the owner's latest model of the robot
                                                   (ModelRecord; servers keep and answer the latest)
"""
from __future__ import annotations

import re

from ffcomp.schemas.errors import MessageError

DEFAULT_PREFIX = "ffcomp"
ROBOT_ID_PATTERN = r"^[A-Za-z0-9_-]{1,64}$"
_ROBOT_ID = re.compile(r"[A-Za-z0-9_-]{1,64}")  # used with fullmatch: "$" would accept a trailing "\n"
_CHUNK = re.compile(r"[^*$?#/]+")  # one key-expression chunk without wildcards or special chars

ADMIN_OPS: tuple[str, ...] = ("info", "reset", "freeze", "unfreeze", "snapshot", "config")
ENC_MSGPACK = "application/msgpack"
ENC_JSON = "application/json"


def is_robot_id(robot: object) -> bool:
    return type(robot) is str and _ROBOT_ID.fullmatch(robot) is not None


def check_robot_id(robot: object) -> str:
    """Return ``robot`` if it is a valid robot id, else raise MessageError("bad_robot_id")."""
    if not is_robot_id(robot):
        raise MessageError("bad_robot_id", f"robot id {robot!r:.80} must match {ROBOT_ID_PATTERN}")
    return robot  # type: ignore[return-value]


def check_prefix(prefix: str) -> str:
    """A prefix is one or more '/'-separated chunks without wildcards; raises ValueError."""
    if not isinstance(prefix, str) or not prefix or not all(_CHUNK.fullmatch(c) for c in prefix.split("/")):
        raise ValueError(f"key prefix {prefix!r} must be non-empty '/'-separated chunks without * $ ? #")
    return prefix


def check_server_id(server_id: str) -> str:
    if not is_robot_id(server_id):
        raise ValueError(f"server id {server_id!r} must match {ROBOT_ID_PATTERN}")
    return server_id


# --------------------------------------------------------------------------- concrete keys
def robot_key(robot: str, leaf: str, prefix: str = DEFAULT_PREFIX) -> str:
    return f"{prefix}/robot/{check_robot_id(robot)}/{leaf}"


def predict_key(robot: str, prefix: str = DEFAULT_PREFIX) -> str:
    return robot_key(robot, "predict", prefix)


def observe_key(robot: str, prefix: str = DEFAULT_PREFIX) -> str:
    return robot_key(robot, "observe", prefix)


def errors_key(robot: str, prefix: str = DEFAULT_PREFIX) -> str:
    return robot_key(robot, "errors", prefix)


def global_errors_key(prefix: str = DEFAULT_PREFIX) -> str:
    """Where errors go that cannot be addressed to a robot (its id is not valid, or there is none)."""
    return f"{prefix}/errors"


def admin_key(robot: str, op: str, prefix: str = DEFAULT_PREFIX) -> str:
    if op not in ADMIN_OPS:
        raise MessageError("unknown_op", f"unknown admin op {op!r}; known: {', '.join(ADMIN_OPS)}")
    return robot_key(robot, f"admin/{op}", prefix)


def fleet_key(prefix: str = DEFAULT_PREFIX) -> str:
    return f"{prefix}/fleet"


def server_fleet_key(server_id: str, prefix: str = DEFAULT_PREFIX) -> str:
    """One server's FleetListing on a key of its own: ``<prefix>/fleet/*`` gets every server's."""
    return f"{prefix}/fleet/{check_server_id(server_id)}"


def batch_predict_key(prefix: str = DEFAULT_PREFIX) -> str:
    """One query, many robots' predicts (an AI host driving a fleet: one round trip per tick)."""
    return f"{prefix}/batch/predict"


def batch_observe_key(prefix: str = DEFAULT_PREFIX) -> str:
    return f"{prefix}/batch/observe"


def server_token_key(server_id: str, prefix: str = DEFAULT_PREFIX) -> str:
    return f"{prefix}/server/{check_server_id(server_id)}"


def owner_token_key(robot: str, server_id: str, prefix: str = DEFAULT_PREFIX) -> str:
    return f"{prefix}/owner/{check_robot_id(robot)}/{check_server_id(server_id)}"


def model_key(robot: str, prefix: str = DEFAULT_PREFIX) -> str:
    return robot_key(robot, "model", prefix)


# --------------------------------------------------------------------------- wildcards (server side)
def predict_wildcard(prefix: str = DEFAULT_PREFIX) -> str:
    return f"{prefix}/robot/*/predict"


def observe_wildcard(prefix: str = DEFAULT_PREFIX) -> str:
    return f"{prefix}/robot/*/observe"


def admin_wildcard(prefix: str = DEFAULT_PREFIX) -> str:
    """Matches every admin key, including unknown or malformed ops, so they get an "unknown_op" answer."""
    return f"{prefix}/robot/*/admin/**"


def errors_wildcard(prefix: str = DEFAULT_PREFIX) -> str:
    return f"{prefix}/robot/*/errors"


def server_wildcard(prefix: str = DEFAULT_PREFIX) -> str:
    return f"{prefix}/server/*"


def owner_wildcard(prefix: str = DEFAULT_PREFIX) -> str:
    return f"{prefix}/owner/*/*"


def model_wildcard(prefix: str = DEFAULT_PREFIX) -> str:
    return f"{prefix}/robot/*/model"


def split_owner_key(key: str, prefix: str = DEFAULT_PREFIX) -> tuple[str, str]:
    """``"<prefix>/owner/<robot>/<server>"`` -> ``(robot, server)``; ValueError if it is not one."""
    head = f"{prefix}/owner/"
    robot, _, server = key[len(head):].partition("/") if key.startswith(head) else ("", "", "")
    if not (is_robot_id(robot) and is_robot_id(server)):
        raise ValueError(f"key {key!r:.120} is not {head}<robot>/<server>")
    return robot, server


# --------------------------------------------------------------------------- parsing
def split_robot_key(key: str, prefix: str = DEFAULT_PREFIX) -> tuple[str, str]:
    """``"<prefix>/robot/<id>/<rest>"`` -> ``(id, rest)``; the id is checked (bad_robot_id).

    A query sent to a wildcard key (e.g. ``ffcomp/robot/*/predict``) reaches a wildcard queryable
    with the wildcard in place of the id, which fails the id check: one clear error, no guessing.
    """
    head = f"{prefix}/robot/"
    if not key.startswith(head):
        raise MessageError("bad_robot_id", f"key {key!r:.120} is not under {head}")
    robot, sep, rest = key[len(head):].partition("/")
    if not sep:
        raise MessageError("bad_robot_id", f"key {key!r:.120} has no robot id")
    return check_robot_id(robot), rest


__all__ = [
    "DEFAULT_PREFIX", "ROBOT_ID_PATTERN", "ADMIN_OPS", "ENC_MSGPACK", "ENC_JSON",
    "is_robot_id", "check_robot_id", "check_prefix", "check_server_id",
    "robot_key", "predict_key", "observe_key", "errors_key", "global_errors_key", "admin_key", "fleet_key", "server_token_key",
    "owner_token_key", "model_key", "server_fleet_key", "owner_wildcard", "model_wildcard", "split_owner_key",
    "batch_predict_key", "batch_observe_key",
    "predict_wildcard", "observe_wildcard", "admin_wildcard", "errors_wildcard", "server_wildcard",
    "split_robot_key",
]
