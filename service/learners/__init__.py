"""Online multi-output regressors behind one protocol (:class:`Learner`), and their registry.

    >>> from service.learners import make
    >>> lw = make("lwpr", n_in=6, n_out=3, init_D=10.0)
"""
from __future__ import annotations

import importlib
import inspect
from typing import Any

from ffcomp.service.errors import ConfigError, StateError
from ffcomp.service.learners.base import Learner

# name -> "module:Class"; imported lazily so that e.g. RLS users never compile LWPR kernels.
REGISTRY: dict[str, str] = {
    "lwpr": "ffcomp.service.learners.lwpr:LWPR",
    "rls": "ffcomp.service.learners.rls:RLS",
    "sogp": "ffcomp.service.learners.sogp:SOGP",
}


def learner_class(name: str) -> type[Learner]:
    if name not in REGISTRY:
        raise ConfigError(f"unknown learner {name!r}; known: {', '.join(sorted(REGISTRY))}")
    module_name, cls_name = REGISTRY[name].split(":")
    return getattr(importlib.import_module(module_name), cls_name)


def learner_params(name: str) -> dict[str, Any]:
    """The keyword parameters of a learner with their defaults."""
    sig = inspect.signature(learner_class(name).__init__)
    return {
        p.name: p.default
        for p in sig.parameters.values()
        if p.kind is inspect.Parameter.KEYWORD_ONLY
    }


def make(name: str, n_in: int, n_out: int, **params: Any) -> Learner:
    """Build a learner by name; unknown parameter names are a ConfigError that lists them."""
    known = learner_params(name)
    unknown = sorted(set(params) - set(known))
    if unknown:
        raise ConfigError(
            f"unknown parameter(s) for learner {name!r}: {', '.join(unknown)}; "
            f"known: {', '.join(sorted(known))}"
        )
    return learner_class(name)(n_in, n_out, **params)


def from_state(state: dict[str, Any]) -> Learner:
    if not isinstance(state, dict) or "learner" not in state:
        raise StateError("state must be a dict with a 'learner' field")
    return learner_class(str(state["learner"])).from_state(state)


__all__ = ["Learner", "REGISTRY", "make", "from_state", "learner_class", "learner_params"]
