"""The wire contract v1: JSON Schemas, key expressions, and the one msgpack codec.

* :mod:`ffcomp.schemas.keys`     key-expression table and builders (prefix default "ffcomp")
* :mod:`ffcomp.schemas.registry` ``json_schema(name)``, ``schema_names()``, ``schema_bytes(name)``
* :mod:`ffcomp.schemas.codec`    encode/decode/validate (the only module that imports msgpack)
* :mod:`ffcomp.schemas.checks`   the fast hand-written validators that agree with the JSON Schemas
* :mod:`ffcomp.schemas.zconf`    shared Zenoh connectivity flags and config builder
* :mod:`ffcomp.schemas.errors`   ``MessageError(ValueError)`` with ``.code``; ``ERROR_CODES``
"""
from ffcomp.schemas.errors import ERROR_CODES, MessageError
from ffcomp.schemas.registry import json_schema, schema_bytes, schema_names, schema_title

__all__ = ["ERROR_CODES", "MessageError", "json_schema", "schema_bytes", "schema_names", "schema_title"]
