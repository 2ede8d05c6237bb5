"""ffcomp: adaptive compensation feedforward velocity control as a Zenoh microservice.

Subpackages: ``ffcomp.schemas`` (the wire contract), ``ffcomp.service`` (the server and its pure
learning core), ``ffcomp.clients`` (the client library and admin tools), ``ffcomp.sim``
(simulators and experiments), ``ffcomp.bench`` (benchmarks).

``from ffcomp import CompensationClient`` is the short form of
``from ffcomp.clients import CompensationClient``; it is resolved on first use, so importing
``ffcomp`` (the CLI dispatcher does) does not load Zenoh. ``ffcomp.FfcompError`` is the root of
every error ffcomp raises on purpose (``ffcomp.schemas.errors``).
"""
from __future__ import annotations

from typing import Any

__version__ = "0.1.0"

_LAZY = {"CompensationClient": "ffcomp.clients", "FfcompError": "ffcomp.schemas.errors"}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'ffcomp' has no attribute {name!r}")
