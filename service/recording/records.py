"""Builders of the records the server logs for rebuilding models (see rebuild.py for why each).

Using these keeps what the server writes and what replay/recovery read in one place.
"""
from __future__ import annotations

from typing import Any, Callable, NamedTuple, Sequence

import numpy as np


class LearnedSample(NamedTuple):
    """One sample as the learning worker hands it to the recorder (Recorder.record_samples): the
    robot and the values of its "sample" record (see :func:`sample_record`)."""

    robot: str
    n: int
    t_cmd: float
    t_meas: float
    seq: int
    state: np.ndarray
    delta_v: np.ndarray
    v_meas: np.ndarray
    label: np.ndarray
    error: np.ndarray
    learned: bool


_FLOAT64 = np.dtype(np.float64)


def _floats(v: Any) -> list[float]:
    """float64 → Python floats (exact in msgpack). The learning worker's arrays are float64
    already: for them tolist() alone, a third of the cost (the writer builds one record per sample)."""
    if type(v) is np.ndarray and v.dtype is _FLOAT64:
        return v.tolist()
    return np.asarray(v, dtype=np.float64).tolist()


def sample_record(
    n: int,
    *,
    t_cmd: float,
    t_meas: float,
    seq: int,
    state: Sequence[float] | np.ndarray,
    delta_v: Sequence[float] | np.ndarray,
    v_meas: Sequence[float] | np.ndarray,
    label: Sequence[float] | np.ndarray,
    error: Sequence[float] | np.ndarray,
    learned: bool,
) -> dict[str, Any]:
    """The "sample" record of the n-th sample given to Compensator.learn (1-based)."""
    return _record(int(n), float(t_cmd), float(t_meas), int(seq), _floats(state), _floats(delta_v),
                   _floats(v_meas), _floats(label), _floats(error), bool(learned))


def _record(n: int, t_cmd: float, t_meas: float, seq: int, state: list[float], delta_v: list[float],
            v_meas: list[float], label: list[float], error: list[float], learned: bool) -> dict[str, Any]:
    """The sample record's layout, from values already of its types (the one place it is spelt)."""
    return {"v": 1, "n": n, "t_cmd": t_cmd, "t_meas": t_meas, "seq": seq, "state": state, "delta_v": delta_v,
            "v_meas": v_meas, "label": label, "error": error, "learned": learned}


def sample_record_of(values: Sequence[Any]) -> dict[str, Any]:
    """sample_record from the values (n, t_cmd, t_meas, seq, state, delta_v, v_meas, label, error,
    learned): a LearnedSample without its robot."""
    n, t_cmd, t_meas, seq, state, delta_v, v_meas, label, error, learned = values
    return sample_record(n, t_cmd=t_cmd, t_meas=t_meas, seq=seq, state=state, delta_v=delta_v, v_meas=v_meas,
                         label=label, error=error, learned=learned)


def robot_event(event: str, n: int, message: str | None = None, **detail: Any) -> dict[str, Any]:
    """A robot event (kind "event", robot set): reset, freeze, unfreeze, snapshot, restore, error…

    ``n`` = the robot's last sample index when the event took effect; record it while holding the
    same lock as learning so that no sample slips between the two."""
    out: dict[str, Any] = {"v": 1, "event": event, "detail": {"n": int(n), **detail}}
    if message is not None:
        out["message"] = message
    return out


def config_event(
    n: int,
    *,
    robot_class: str | None,
    learner: str,
    params: dict[str, Any],
    settings: dict[str, Any],
    tau: float | None = None,
    tolerance: float | None = None,
    restored: bool = False,
) -> dict[str, Any]:
    """The "config" robot event recorded when a robot's model comes to life.

    ``params`` must be the learner's full ``learner.params`` and ``settings`` the compensator's
    ``settings.to_dict()``: with them (and the samples) replay builds the identical model. ``n`` is 0
    for a fresh model, else the index the restored model has reached (``restored=True``)."""
    return robot_event(
        "config",
        n,
        **{
            "class": robot_class,
            "config": {"learner": learner, "params": dict(params), "settings": dict(settings), "tau": tau, "tolerance": tolerance},
            "restored": bool(restored),
        },
    )


def encode_sample(sample: Sequence[Any], encode: Callable[[Any], bytes]) -> bytes:
    """``encode(sample_record_of(sample[1:]))`` for a LearnedSample (or a plain tuple of its fields):
    the same bytes, cheaper for what the learning worker hands over (Python ints,
    floats and bools, float64 arrays), because the writer encodes one per learned sample and
    sample_record's conversions were most of that. Anything else goes the general way."""
    _robot, n, t_cmd, t_meas, seq, state, delta_v, v_meas, label, error, learned = sample
    a, f = np.ndarray, _FLOAT64
    if (type(n) is int and type(seq) is int and type(t_cmd) is float and type(t_meas) is float
            and type(learned) is bool and type(state) is a and state.dtype is f and type(delta_v) is a
            and delta_v.dtype is f and type(v_meas) is a and v_meas.dtype is f and type(label) is a
            and label.dtype is f and type(error) is a and error.dtype is f):
        return encode(_record(n, t_cmd, t_meas, seq, state.tolist(), delta_v.tolist(), v_meas.tolist(),
                              label.tolist(), error.tolist(), learned))
    if (type(n) is int and type(seq) is int and type(t_cmd) is float and type(t_meas) is float
            and type(learned) is bool and _float_list(state) and _float_list(delta_v) and _float_list(v_meas)
            and _float_list(label) and _float_list(error)):  # as a learning process sends them (tolist())
        return encode(_record(n, t_cmd, t_meas, seq, state, delta_v, v_meas, label, error, learned))
    return encode(sample_record_of(sample[1:]))


def _float_list(v: Any) -> bool:
    return type(v) is list and all(type(x) is float for x in v)
