"""Learning samples framed in bulk as MCAP message records (the recorder's writer thread).

A sample record is a msgpack map of fixed shape (records.sample_record): three ints, two floats,
five float vectors and a bool. Building the dict and encoding it costs ~3.5 µs per sample in a
hot loop and ~20 µs on the server's busy learning thread (measured at 11 robots x 100 Hz), for
the most frequent record there is (one per robot per measurement). So the learning thread only
queues the values, and the writer frames them in slices (writer.SAMPLE_SLICE): every record of one
state/vector length is one row of a packed numpy structured array whose constant bytes (MCAP
header opcode, msgpack keys and type markers) come from a template row, and whose values are
assigned column by column.

The bytes are valid msgpack that decodes to exactly ``sample_record(...)``'s dict (same keys in
the same order, ints as ints, floats bit for bit, the bool as a bool); they differ from msgpack's
own encoding only in that every int is written as uint64 and every array with a 16-bit length
(a fixed layout; msgpack allows any width). A test checks the decoded values.
"""
from __future__ import annotations

from functools import lru_cache
from operator import attrgetter
from typing import Any, Sequence

import numpy as np

from ffcomp.service.recording.mcapfile import MESSAGE_FIXED

QueuedSample = tuple
"""(robot, n, t_cmd, t_meas, seq, state, delta_v, v_meas, label, error, learned): what the
learning worker hands to McapRecorder.record_samples"""
HEADER = np.dtype([("op", "u1"), ("length", "<u8"), ("channel", "<u2"), ("sequence", "<u4"), ("log_time", "<u8"),
                   ("publish_time", "<u8")])
"""The MCAP message record header, packed (31 bytes): the record length excludes opcode and length"""
_VECTORS = ("state", "delta_v", "v_meas", "label", "error")


def _key(name: str) -> bytes:
    raw = name.encode()
    assert len(raw) < 32
    return bytes([0xA0 | len(raw)]) + raw


@lru_cache(maxsize=None)
def _layout(n_state: int, n_axes: int) -> tuple[np.dtype, bytes]:
    """(dtype, template row bytes) of one framed sample record with these vector lengths."""
    fields: list[tuple[str, Any]] = []
    const: dict[str, Any] = {}

    def lit(name: str, raw: bytes) -> None:
        fields.append((name, f"S{len(raw)}"))
        const[name] = raw

    def elem(name: str, marker: int, dtype: str) -> None:
        fields.append((name + "_m", "u1"))
        const[name + "_m"] = marker
        fields.append((name, dtype))

    item = np.dtype([("m", "u1"), ("x", ">f8")])
    fields += [(name, HEADER.fields[name][0]) for name in HEADER.names]
    lit("map", b"\x8b")  # fixmap of 11 entries
    lit("k_v", _key("v") + b"\x01")
    lit("k_n", _key("n"))
    elem("n", 0xCF, ">u8")
    lit("k_t_cmd", _key("t_cmd"))
    elem("t_cmd", 0xCB, ">f8")
    lit("k_t_meas", _key("t_meas"))
    elem("t_meas", 0xCB, ">f8")
    lit("k_seq", _key("seq"))
    elem("seq", 0xCF, ">u8")
    for name in _VECTORS:
        n = n_state if name == "state" else n_axes
        lit("k_" + name, _key(name) + b"\xdc" + n.to_bytes(2, "big"))  # key, array16 header
        fields.append((name, item, (n,)))
    lit("k_learned", _key("learned"))
    fields.append(("learned", "u1"))
    dtype = np.dtype(fields)  # packed: no padding between fields
    template = np.zeros(1, dtype)
    for name, value in const.items():
        template[name] = value
    for name in _VECTORS:
        template[name]["m"] = 0xCB
    template["op"] = 0x05
    template["length"] = dtype.itemsize - 1 - 8  # the record length excludes opcode and length
    assert dtype.itemsize - HEADER.itemsize + MESSAGE_FIXED == template["length"][0]
    return dtype, template.tobytes()


def frame_samples(samples: Sequence[QueuedSample], channels: Sequence[int], times: Sequence[int],
                  sequences: Sequence[int]) -> list[tuple[bytearray, np.ndarray, np.ndarray, np.ndarray]]:
    """Frame ``samples`` as MCAP message records, with, per sample in the same order, its channel
    id and sequence (the recorder's own, trusted) and its log time.

    Returns, per group of samples that share vector lengths, (the group's records back to back,
    their channel ids, log times, and offsets in the records). Raises ValueError for a sample this
    layout cannot hold (an int beyond uint64, a float that is not one, vectors of unequal
    lengths), which the caller then encodes one by one."""
    if not samples:
        return []
    n = len(samples)
    cols = list(zip(*samples))
    widths = [set(map(len, cols[k])) for k in range(5, 10)]  # state, delta_v, v_meas, label, error
    if all(len(w) == 1 for w in widths) and widths[1] == widths[2] == widths[3] == widths[4]:
        (n_state,), (n_axis,) = widths[0], widths[1]  # one robot class: the usual case
        groups: dict[tuple[int, int], Any] = {(n_state, n_axis): range(n)}
    else:
        groups = {}
        for i, s in enumerate(samples):
            if not len(s[6]) == len(s[7]) == len(s[8]) == len(s[9]):
                raise ValueError("sample v_meas, label, error and delta_v differ in length")
            groups.setdefault((len(s[5]), len(s[6])), []).append(i)
    out = []
    for (n_state, n_axes), idx in groups.items():
        dtype, template = _layout(n_state, n_axes)
        whole = len(idx) == n
        if not whole:
            cols = list(zip(*[samples[i] for i in idx]))
        size = len(idx)
        cids = np.asarray(channels, dtype=np.int64)
        seqs = np.asarray(sequences, dtype=np.uint32)
        if not whole:
            cids, seqs = cids[idx], seqs[idx]
        log_times = _unsigned(times if whole else [times[i] for i in idx], np.uint64, "log time")
        # the template repeated (a memcpy), then the values: broadcasting a structured row is ~40x slower
        records = bytearray(template) * size
        rows = np.frombuffer(records, dtype)
        rows["channel"] = cids
        rows["sequence"] = seqs
        rows["log_time"] = log_times
        rows["publish_time"] = log_times
        rows["n"] = _unsigned(cols[1], np.uint64, "sample n")
        rows["t_cmd"] = _real(cols[2], "t_cmd")
        rows["t_meas"] = _real(cols[3], "t_meas")
        rows["seq"] = _unsigned(cols[4], np.uint64, "sample seq")
        for k, name in enumerate(_VECTORS):
            width = n_state if name == "state" else n_axes
            rows[name]["x"] = _floats(cols[5 + k], size * width).reshape(size, width)
        rows["learned"] = np.array(cols[10], dtype=bool).view(np.uint8) + np.uint8(0xC2)  # false, true
        out.append((records, cids, log_times, dtype.itemsize * np.arange(size, dtype=np.uint64)))
    return out


_F64 = {np.dtype(np.float64)}
_dtype_of = attrgetter("dtype")


def _floats(vectors: Sequence[Any], total: int) -> np.ndarray:
    """A column of vectors (lengths checked by the caller) back to back as float64: their bytes
    joined when all are float64 arrays (3x faster than np.concatenate; a strided one is not
    bytes-like: TypeError), else concatenated (ints and narrower floats convert exactly)."""
    try:
        if set(map(_dtype_of, vectors)) != _F64:
            raise TypeError
        values = np.frombuffer(b"".join(vectors), np.float64)
    except (AttributeError, TypeError):
        values = np.concatenate(vectors)
        if values.dtype.kind not in "fiu":
            raise ValueError("a sample vector holds something that is not a number") from None
    if values.shape != (total,):
        raise ValueError("sample vectors: not the lengths they claim")
    return values


def _unsigned(values: Sequence[Any], dtype: Any, what: str) -> np.ndarray:
    """``values`` as ``dtype`` if every one is a Python int that fits it; else ValueError (never a
    wrapped negative, a truncated float or a None; numpy's own inference turns big ints into floats)."""
    if set(map(type, values)) != {int}:
        raise ValueError(f"a {what} is not an int")
    if min(values) < 0:  # numpy < 2 wraps a negative int into the unsigned type
        raise ValueError(f"a {what} is negative")
    try:
        return np.array(values, dtype=dtype)
    except OverflowError:
        raise ValueError(f"a {what} is not an unsigned int of {np.dtype(dtype).itemsize * 8} bits") from None


def _real(values: Sequence[Any], what: str) -> np.ndarray:
    """``values`` as float64 if every one is a Python float or int (what sample_record's float()
    takes from the server); else ValueError."""
    if not set(map(type, values)) <= {float, int}:
        raise ValueError(f"a {what} is not a number")
    return np.array(values, dtype=np.float64)
