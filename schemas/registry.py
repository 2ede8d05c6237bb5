"""The JSON Schemas of the wire contract, shipped as package data (schemas/*.json)."""
from __future__ import annotations

import copy
import json
from functools import lru_cache
from importlib import resources
from typing import Any

# message name -> schema file stem (the MCAP record kinds are a subset: service/recording/layout.py).
SCHEMA_NAMES: tuple[str, ...] = (
    "predict_request",
    "predict_reply",
    "error_reply",
    "observe",
    "admin_info",
    "admin_ack",
    "admin_config",
    "fleet_listing",
    "sample",
    "summary",
    "event",
    "predict_batch_request",
    "predict_batch_reply",
    "observe_batch",
)


def schema_names() -> tuple[str, ...]:
    return SCHEMA_NAMES


@lru_cache(maxsize=None)
def schema_bytes(name: str) -> bytes:
    """The schema file's exact bytes (what an MCAP Schema record with encoding "jsonschema" holds)."""
    if name not in SCHEMA_NAMES:
        raise KeyError(f"unknown schema {name!r}; known: {', '.join(SCHEMA_NAMES)}")
    return resources.files("ffcomp.schemas").joinpath(f"{name}.json").read_bytes()


@lru_cache(maxsize=None)
def _parsed(name: str) -> dict[str, Any]:
    return json.loads(schema_bytes(name))


def json_schema(name: str) -> dict[str, Any]:
    """The JSON Schema of message ``name`` (a fresh copy: callers may modify it)."""
    return copy.deepcopy(_parsed(name))


def schema_title(name: str) -> str:
    """e.g. "ffcomp.PredictRequest": the schema's title, a good MCAP schema name."""
    return str(_parsed(name)["title"])
