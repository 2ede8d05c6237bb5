"""Compiled byte-level loops of the recorder's writer thread (numba, like the LWPR kernels).

Framing a record or an index entry in Python is a handful of bytecodes each (struct.pack, list
appends, counters), ~1 µs per record on the writer thread; here the loops over a slice's records
run compiled and without the GIL, so the server's other threads run meanwhile. The Python side
only gathers what the queue holds into arrays (one C call per column).

The kernels are compiled once, eagerly, for exactly these argument types (cached on disk); a
call with anything else raises TypeError.
"""
from __future__ import annotations

import numpy as np
from numba import njit, types

_BYTES_IN = types.Array(types.uint8, 1, "C", readonly=True)
_BYTES = types.uint8[::1]
_I64 = types.int64[::1]
_U64 = types.uint64[::1]
_U32 = types.uint32[::1]

MESSAGE_OPCODE = 0x05
MESSAGE_INDEX_OPCODE = 0x07
MESSAGE_HEAD_SIZE = 31  # opcode 1, record length 8, channel 2, sequence 4, log time 8, publish time 8
INDEX_HEAD_SIZE = 15  # opcode 1, record length 8, channel 2, entries length 4
INDEX_ENTRY_SIZE = 16  # log time 8, offset 8


@njit(cache=True, nogil=True, inline="always")
def _put(out, at, value, size):
    """``value`` as a little-endian unsigned int of ``size`` bytes at ``out[at]``."""
    v = np.uint64(value)
    for k in range(size):
        out[at + k] = np.uint8((v >> np.uint64(8 * k)) & np.uint64(0xFF))


@njit(types.void(_BYTES_IN, _I64, _I64, _U64, _U32, _BYTES, _U64), cache=True, nogil=True)
def frame_messages(data, lengths, channels, times, sequences, out, offsets):
    """MCAP message records into ``out`` (sized sum(lengths) + MESSAGE_HEAD_SIZE each): message i is
    ``data``'s next ``lengths[i]`` bytes, on channel ``channels[i]`` at log (and publish) time
    ``times[i]``, with the channel's next sequence (``sequences[channel]``, advanced here, 32-bit);
    its offset in ``out`` goes to ``offsets[i]``."""
    m = lengths.shape[0]
    if channels.shape[0] != m or times.shape[0] != m or offsets.shape[0] != m:
        raise ValueError("frame_messages: lengths, channels, times and offsets differ in length")
    total = 0
    for i in range(m):  # a running total that never exceeds data (a plain sum of int64 could wrap)
        if lengths[i] < 0 or lengths[i] > data.shape[0] - total:
            raise ValueError("frame_messages: a negative length, or lengths beyond data")
        total += lengths[i]
        if not 0 <= channels[i] < sequences.shape[0]:
            raise ValueError("frame_messages: a channel without a sequence")
    if total != data.shape[0] or out.shape[0] != data.shape[0] + MESSAGE_HEAD_SIZE * m:
        raise ValueError("frame_messages: data or out does not match the lengths")
    src = 0
    at = 0
    for i in range(m):
        n = lengths[i]
        c = channels[i]
        seq = np.uint32(sequences[c] + np.uint32(1))
        sequences[c] = seq
        offsets[i] = at
        out[at] = MESSAGE_OPCODE
        _put(out, at + 1, MESSAGE_HEAD_SIZE - 9 + n, 8)  # the record length excludes opcode and itself
        _put(out, at + 9, c, 2)
        _put(out, at + 11, seq, 4)
        _put(out, at + 15, times[i], 8)
        _put(out, at + 23, times[i], 8)
        for k in range(n):  # an explicit loop: numba's slice assignment is ~10x slower here
            out[at + MESSAGE_HEAD_SIZE + k] = data[src + k]
        src += n
        at += MESSAGE_HEAD_SIZE + n


@njit(cache=True, nogil=True, inline="always")
def _check_sequences(channels, per_message, sequences):
    if per_message.shape[0] != channels.shape[0]:
        raise ValueError("sequences: one per message, and as many as channels")
    for i in range(channels.shape[0]):
        if not 0 <= channels[i] < sequences.shape[0]:
            raise ValueError("sequences: a channel without a sequence")


@njit(types.void(_I64, _U32, _U32), cache=True, nogil=True)
def take_sequences(channels, sequences, out):
    """``out[i]``: the next sequence of channel ``channels[i]`` (``sequences[channel]`` advanced, 32-bit)."""
    _check_sequences(channels, out, sequences)
    for i in range(channels.shape[0]):
        c = channels[i]
        seq = np.uint32(sequences[c] + np.uint32(1))
        sequences[c] = seq
        out[i] = seq


@njit(types.void(_I64, _U32, _U32), cache=True, nogil=True)
def give_back_sequences(channels, taken, sequences):
    """Undo take_sequences(channels, sequences, taken): the messages were not written."""
    _check_sequences(channels, taken, sequences)
    for i in range(channels.shape[0] - 1, -1, -1):
        sequences[channels[i]] = np.uint32(taken[i] - np.uint32(1))


@njit(types.Tuple((_BYTES, _I64, _I64, _I64))(_I64, _U64, _U64), cache=True, nogil=True)
def message_indexes(channels, times, offsets):
    """A chunk's message index records, one per channel in ascending id, each listing (log time,
    offset) of the channel's messages in the order given. Returns (the records back to back,
    channel ids, message counts, each record's offset in the bytes)."""
    n = channels.shape[0]
    if times.shape[0] != n or offsets.shape[0] != n:
        raise ValueError("message_indexes: channels, times and offsets differ in length")
    top = 0
    for i in range(n):
        if not 0 <= channels[i] <= 0xFFFF:
            raise ValueError("message_indexes: a channel id that is not 16-bit")
        top = max(top, channels[i])
    counts = np.zeros(top + 1, dtype=np.int64)
    for i in range(n):
        counts[channels[i]] += 1
    ids = np.flatnonzero(counts)
    g = ids.shape[0]
    out = np.empty(INDEX_HEAD_SIZE * g + INDEX_ENTRY_SIZE * n, dtype=np.uint8)
    heads = np.empty(g, dtype=np.int64)
    cursor = np.zeros(top + 1, dtype=np.int64)  # where a channel's next entry goes
    at = 0
    for k in range(g):
        c = ids[k]
        size = INDEX_ENTRY_SIZE * counts[c]
        heads[k] = at
        out[at] = MESSAGE_INDEX_OPCODE
        _put(out, at + 1, 2 + 4 + size, 8)
        _put(out, at + 9, c, 2)
        _put(out, at + 11, size, 4)
        cursor[c] = at + INDEX_HEAD_SIZE
        at += INDEX_HEAD_SIZE + size
    for i in range(n):
        c = channels[i]
        p = cursor[c]
        _put(out, p, times[i], 8)
        _put(out, p + 8, offsets[i], 8)
        cursor[c] = p + INDEX_ENTRY_SIZE
    return out, ids, counts[ids], heads

