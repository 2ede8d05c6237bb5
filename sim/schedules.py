"""Disturbances that change while the robot drives: a schedule maps the plant's driven time to
the disturbance in force then.

A schedule is any callable ``(t) -> OmniDisturbance`` (t: seconds of driving since the plant was
built; the clock keeps running across iterations, standstill between them does not count). The
builders below cover the usual cases and compose with ``then``:

    wear = linear(base, 0.0, 80.0, wheel_gain=(1.0, 1.0, 1.0, 0.75))      # one wheel wears out
    sag = linear(base, 0.0, 80.0, wheel_gain=(0.85,) * 4)                  # the battery sags
    floor = step(base, 40.0, slip_x=0.6, slip_y_forward=0.8)              # onto another carpet
    both = then(wear, 40.0, lambda t, d: replace(d, blocked_wheel=3))     # and a wheel dies

Numeric fields interpolate linearly (tuples element by element); ``linear`` holds the start value
before t0 and the end value after t1.
"""
from __future__ import annotations

from dataclasses import fields, replace
from typing import Any, Callable, Protocol

from ffcomp.sim.omni import OmniDisturbance


class Schedule(Protocol):
    def __call__(self, t: float) -> OmniDisturbance: ...


def constant(dist: OmniDisturbance) -> Schedule:
    return lambda t: dist


def _check_fields(changes: dict[str, Any], numeric: bool = False) -> None:
    known = {f.name for f in fields(OmniDisturbance)}
    unknown = sorted(set(changes) - known)
    if unknown:
        raise ValueError(f"unknown disturbance field(s): {', '.join(unknown)}; known: {', '.join(sorted(known))}")
    if numeric:
        base = OmniDisturbance()
        odd = sorted(k for k in changes if not isinstance(getattr(base, k), (float, tuple)))
        if odd:
            raise ValueError(f"cannot interpolate {', '.join(odd)} (not a number or a tuple of numbers): use step()")


def _lerp(a: Any, b: Any, u: float) -> Any:
    if isinstance(a, tuple):
        if len(a) != len(b):
            raise ValueError(f"cannot interpolate {a!r} to {b!r}: lengths differ")
        return tuple(x + (y - x) * u for x, y in zip(a, b))
    return a + (b - a) * u


def linear(base: OmniDisturbance, t0: float, t1: float, **end: Any) -> Schedule:
    """From ``base`` at t0 to ``base`` with the ``end`` fields at t1, linearly (float and tuple fields)."""
    _check_fields(end, numeric=True)
    if not t1 > t0:
        raise ValueError(f"linear schedule needs t1 > t0, got t0={t0}, t1={t1}")
    start = {k: getattr(base, k) for k in end}
    for k, v in end.items():
        if isinstance(start[k], tuple):
            end[k] = tuple(float(x) for x in v)
    final = replace(base, **end)

    def at(t: float) -> OmniDisturbance:
        if t <= t0:
            return base
        if t >= t1:
            return final
        u = (t - t0) / (t1 - t0)
        return replace(base, **{k: _lerp(start[k], end[k], u) for k in end})

    return at


def step(base: OmniDisturbance, at: float, **after: Any) -> Schedule:
    """``base`` before ``at``, ``base`` with the ``after`` fields from then on."""
    _check_fields(after)
    changed = replace(base, **after)
    return lambda t: base if t < at else changed


def then(first: Schedule, at: float, modify: Callable[[float, OmniDisturbance], OmniDisturbance]) -> Schedule:
    """``first``, and from ``at`` on ``modify(t, first(t))``: stack a later change on a schedule."""
    return lambda t: first(t) if t < at else modify(t, first(t))
