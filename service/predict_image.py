"""Predict-only images of a published model, for a server whose learning runs in another process.

A published model pickled whole (the compensator with its learner, residual, guard, statistics and
last good copies) takes the receiving process far longer to rebuild than a predict takes
(docs/measurements.md), and it would rebuild every robot's model at the publication rate. A
predict needs much less: for a compensator with compiled steps (LWPR, with or without the RLS
residual; service/compensator.py) the compiled predict step reads only the learner's receptive-field
store, its counters and parameters, the residual's weights and the guard's gains, with constants
that follow from the robot's class. An image carries those arrays as bytes and a few numbers; the
receiver wraps the bytes as arrays without copying them again and calls the same compiled step, so
its predictions are the published model's, bit for bit.

Compensators without compiled steps (RLS or SOGP learners) have no image: their publications go
over whole.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from ffcomp.service.learners._lwpr_kernels import IST_NUM
from ffcomp.service.robot import PublishedModel

IMAGE_VERSION = 1


def image_of(pub: PublishedModel) -> tuple[Any, ...] | None:
    """The predict-only image of ``pub`` (a plain tuple, cheap to pickle), or None if its
    compensator has no compiled predict step."""
    comp = pub.comp
    steps = comp._steps
    if steps is None:
        return None
    lrn = comp.learner
    used = min(int(lrn._ist[:, IST_NUM].max()) + 1, lrn._data.shape[1])  # the RFs in use (as LWPR.copy keeps)
    data = lrn._data[:, :used]
    rW = comp.residual._W if comp.residual is not None else None
    gain = comp.guard.gain if comp.guard is not None else None
    return (IMAGE_VERSION, pub.version, pub.n, pub.updates, pub.model_size, pub.frozen, comp.trained,
            bytearray(steps.cp.tobytes()), data.shape, bytearray(data.tobytes()), bytearray(lrn._ist.tobytes()),
            bytearray(lrn._fp.tobytes()), None if rW is None else (rW.shape, bytearray(rW.tobytes())),
            None if gain is None else bytearray(gain.tobytes()))


def _array(buf: bytearray, dtype: type, shape: tuple[int, ...]) -> np.ndarray:
    return np.frombuffer(buf, dtype=dtype).reshape(shape)  # writable (a bytearray): numba's types need it


class ImageModel:
    """What predict reads in the server's process when learning runs in another: the image of a
    published model, with PublishedModel's predict-side fields (n, model_size, frozen, version)."""

    __slots__ = ("version", "n", "updates", "model_size", "frozen", "trained", "_n", "_ck", "_cp", "_data", "_ist",
                 "_fp", "_rW", "_gain")

    def __init__(self, image: tuple[Any, ...], template: Any) -> None:
        """``image`` from :func:`image_of`; ``template`` any compensator with compiled steps and the
        same number of axes (its kernel module and stand-ins for an absent residual or guard; the
        constants are the image's own, so a model restored with older settings predicts as it did)."""
        (v, self.version, self.n, self.updates, self.model_size, self.frozen, self.trained, cp, shape, data, ist, fp,
         residual, gain) = image
        if v != IMAGE_VERSION:
            raise ValueError(f"predict image version {v!r}, this server reads {IMAGE_VERSION}")
        steps = template._steps
        if steps is None:
            raise ValueError("the template compensator has no compiled steps")
        n = steps.n
        self._n = n
        self._ck = steps.ck
        self._cp = _array(cp, np.float64, (len(cp) // 8,))
        if int(self._cp[self._ck.CP_N_AXES]) != n:
            raise ValueError(f"predict image of {int(self._cp[self._ck.CP_N_AXES])} axes, the robot's class has {n}")
        self._data = _array(data, np.float64, shape)
        self._ist = _array(ist, np.int64, (shape[0], len(ist) // (8 * shape[0])))
        self._fp = _array(fp, np.float64, (len(fp) // 8,))
        self._rW = steps.no_residual[1] if residual is None else _array(residual[1], np.float64, residual[0])
        self._gain = steps.no_guard[4] if gain is None else _array(gain, np.float64, (n,))

    def predict_lists(self, state: np.ndarray) -> tuple[list[float], list[float], bool]:
        """Compensator.predict_lists of the published model, by the same compiled step."""
        n = self._n
        if not self.trained:
            return [0.0] * n, state.tolist()[:n], False
        ck = self._ck
        out = np.empty(2 * n)
        status = ck.predict_step(state, self._data, self._ist, self._fp, self._rW, self._cp, self._gain, out)
        if status == ck.REFUSED:  # never for a state the server checked; never send what it cannot compute
            return [0.0] * n, state.tolist()[:n], False
        vals = out.tolist()
        if status == ck.DONE:
            return vals[:n], vals[n:], True
        return [0.0] * n, vals[n:], False  # ZERO (v_des = 0) or NONFINITE
