"""Packing numpy arrays into plain msgpack-able values, exactly (bit for bit)."""
from __future__ import annotations

from typing import Any

import numpy as np

from ffcomp.service.errors import StateError


def pack_array(a: np.ndarray) -> dict[str, Any]:
    """{dtype, shape, data: raw little-endian bytes}: exact round trip, compact in msgpack."""
    a = np.ascontiguousarray(a)
    dt = a.dtype.newbyteorder("<") if a.dtype.byteorder not in ("|", "=", "<") else a.dtype
    return {"dtype": np.dtype(dt).str, "shape": list(a.shape), "data": a.astype(dt, copy=False).tobytes()}


def unpack_array(d: Any, name: str = "array") -> np.ndarray:
    try:
        out = np.frombuffer(d["data"], dtype=np.dtype(d["dtype"])).reshape(d["shape"])
    except (KeyError, TypeError, ValueError) as exc:
        raise StateError(f"cannot decode {name}: {exc}") from exc
    return out.astype(out.dtype.newbyteorder("="), copy=True)
