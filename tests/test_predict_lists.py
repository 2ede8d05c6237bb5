"""Compensator.predict_lists (the server's hot path, Python floats) returns exactly the numbers of
predict_state (numpy): same values bit for bit, in every branch (before min_samples, v_des zero,
clipping at the output bounds, compensating)."""
from __future__ import annotations

import numpy as np
import pytest

from ffcomp.service.compensator import Compensator, CompensatorSettings
from ffcomp.service.learners import make


def _bits(values) -> list[int]:
    return np.asarray(values, dtype=np.float64).view(np.int64).tolist()


def _trained(learner: str, min_samples: int, out_bound: float) -> Compensator:
    settings = CompensatorSettings(n_axes=3, use_acc=True, input_bounds=[2.0, 2.0, 10.0, 3.0, 3.0, 50.0],
                                   output_bounds=[out_bound, out_bound, 5 * out_bound], min_samples=min_samples)
    params = {"lwpr": {"init_D": 5.0, "w_gen": 0.2, "init_alpha": 50.0}, "rls": {"lam": 0.999}}[learner]
    comp = Compensator(make(learner, 6, 3, **params), settings)
    rng = np.random.default_rng(7)
    for _ in range(300):
        s = rng.uniform(-1, 1, 6)
        comp.learn(s, np.zeros(3), s[:3] * 1.3 + 0.4)  # large errors: the labels hit the bounds
    return comp


@pytest.mark.parametrize("learner", ["lwpr", "rls"])
@pytest.mark.parametrize("min_samples,out_bound", [(50, 1.0), (50, 0.05), (10_000, 1.0)])
def test_predict_lists_equals_predict_state_bit_for_bit(learner, min_samples, out_bound):
    comp = _trained(learner, min_samples, out_bound)
    rng = np.random.default_rng(11)
    states = [rng.uniform(-1.5, 1.5, 6) for _ in range(200)]
    states += [np.array([0.0, 0.0, 0.0, 0.5, 0.1, 0.2]), np.array([-0.0, 0.0, 0.0, 0.0, 0.0, 0.0])]
    clipped = 0
    for s in states:
        ref = comp.predict_state(s)
        dv, v_cmd, compensating = comp.predict_lists(s)
        assert type(dv) is list and type(v_cmd) is list and all(type(x) is float for x in dv + v_cmd)
        assert _bits(dv) == _bits(ref.delta_v) and _bits(v_cmd) == _bits(ref.v_cmd)
        assert compensating is ref.compensating
        clipped += sum(abs(x) == b for x, b in zip(dv, comp._out_list))
    if min_samples < 300 and out_bound < 0.1:
        assert clipped > 0, "the clipping branch was not exercised"
