"""The recorder's compiled loops (service/recording/_chunk_kernels.py) against plain-Python
references of the MCAP layout, and what they refuse (compiled code has no bounds checks)."""
from __future__ import annotations

import struct

import numpy as np
import pytest

from ffcomp.service.recording import McapRecorder
from ffcomp.service.recording._chunk_kernels import frame_messages, give_back_sequences, message_indexes, take_sequences
from ffcomp.service.recording.reader import LogSet


def _messages(rng, n):
    datas = [bytes(rng.integers(0, 256, size=int(rng.integers(0, 300)), dtype=np.uint8)) for _ in range(n)]
    datas[0] = b""  # an empty message is legal
    channels = rng.integers(1, 6, size=n).astype(np.int64)
    times = rng.integers(0, 2**63, size=n, dtype=np.uint64) * np.uint64(2)  # up to 2**64 - 2
    times[1] = np.uint64(2**64 - 1)
    return datas, channels, times


def test_frame_messages_writes_the_mcap_message_records_struct_would():
    rng = np.random.default_rng(11)
    datas, channels, times = _messages(rng, 200)
    sequences = np.zeros(0x10000, dtype=np.uint32)
    sequences[3] = 2**32 - 2  # wraps to 0 after two messages on channel 3
    start = sequences.copy()
    data = b"".join(datas)
    out = np.empty(len(data) + 31 * len(datas), dtype=np.uint8)
    offsets = np.empty(len(datas), dtype=np.uint64)
    frame_messages(np.frombuffer(data, np.uint8), np.array([len(d) for d in datas], dtype=np.int64), channels, times,
                   sequences, out, offsets)
    want, want_offsets, seq = b"", [], {c: int(start[c]) for c in range(6)}
    for d, c, t in zip(datas, channels.tolist(), times.tolist()):
        seq[c] = (seq[c] + 1) % 2**32
        want_offsets.append(len(want))
        want += struct.pack("<BQHIQQ", 0x05, 22 + len(d), c, seq[c], t, t) + d
    assert out.tobytes() == want and offsets.tolist() == want_offsets
    assert all(int(sequences[c]) == seq[c] for c in range(6)) and int(sequences[3]) < 2**32 - 2


def test_message_indexes_list_each_channel_in_ascending_id_with_entries_in_the_order_given():
    rng = np.random.default_rng(12)
    channels = rng.choice([7, 2, 300, 65535], size=500).astype(np.int64)
    times = rng.integers(0, 2**64 - 1, size=500, dtype=np.uint64)
    offsets = rng.integers(0, 2**40, size=500).astype(np.uint64)
    index, ids, counts, heads = message_indexes(channels, times, offsets)
    want, want_heads = b"", []
    for c in sorted(set(channels.tolist())):
        entries = [(int(t), int(o)) for cc, t, o in zip(channels.tolist(), times, offsets) if cc == c]
        want_heads.append(len(want))
        want += struct.pack("<BQHI", 0x07, 6 + 16 * len(entries), c, 16 * len(entries))
        want += b"".join(struct.pack("<QQ", t, o) for t, o in entries)
    assert index.tobytes() == want and heads.tolist() == want_heads
    assert ids.tolist() == sorted(set(channels.tolist()))
    assert counts.tolist() == [int((channels == c).sum()) for c in ids.tolist()]


def test_sequences_taken_and_given_back_leave_every_channel_where_it_was():
    sequences = np.zeros(0x10000, dtype=np.uint32)
    sequences[[1, 2]] = [5, 2**32 - 1]
    before = sequences.copy()
    channels = np.array([1, 2, 1, 2, 9], dtype=np.int64)
    taken = np.empty(5, dtype=np.uint32)
    take_sequences(channels, sequences, taken)
    assert taken.tolist() == [6, 0, 7, 1, 1] and sequences[[1, 2, 9]].tolist() == [7, 1, 1]
    give_back_sequences(channels, taken, sequences)
    assert np.array_equal(sequences, before)


def test_the_kernels_refuse_what_would_write_out_of_bounds():
    data = np.frombuffer(b"abcdef", np.uint8)
    lengths = np.array([2, 4], dtype=np.int64)
    channels = np.array([1, 2], dtype=np.int64)
    times = np.array([1, 2], dtype=np.uint64)
    sequences = np.zeros(0x10000, dtype=np.uint32)
    offsets = np.empty(2, dtype=np.uint64)
    good = np.empty(6 + 62, dtype=np.uint8)
    cases = [
        (data, lengths, channels, times, sequences, np.empty(6 + 61, dtype=np.uint8), offsets),  # out one byte short
        (data, np.array([2, 5], dtype=np.int64), channels, times, sequences, good, offsets),  # lengths beyond data
        (data, np.array([-1, 7], dtype=np.int64), channels, times, sequences, good, offsets),  # a negative length
        (data, lengths, np.array([1, 0x10000], dtype=np.int64), times, sequences, good, offsets),  # no such sequence
        (data, lengths, channels, times[:1], sequences, good, offsets),  # columns of unequal length
    ]
    for args in cases:
        with pytest.raises(ValueError):
            frame_messages(*args)
    assert not sequences.any()  # nothing was taken by a refused call
    with pytest.raises(ValueError):
        message_indexes(np.array([1, -1], dtype=np.int64), times, offsets)
    with pytest.raises(ValueError):
        message_indexes(np.array([1, 0x10000], dtype=np.int64), times, offsets)
    with pytest.raises(ValueError):
        take_sequences(np.array([0x10000], dtype=np.int64), sequences, np.empty(1, dtype=np.uint32))
    with pytest.raises(TypeError):  # compiled for these types only: no silent conversion
        frame_messages(data, lengths.astype(np.float64), channels, times, sequences, good, offsets)


def test_a_record_with_a_log_time_that_is_not_a_uint64_is_counted_and_its_neighbours_written(tmp_path):
    rec = McapRecorder(tmp_path, flush_interval=0.01)
    for i, t in enumerate([10, 1.5, 11, -1, 2**64, True, np.uint64(12)]):  # a numpy int is a time too
        rec.record("event", None, {"v": 1, "event": f"e{i}"}, t)
    rec.close()
    st = rec.stats()
    assert st["encode_errors"] == 4 and st["written"] == 4  # three good ones and the drop report
    events = [r.message["event"] for r in LogSet.of([tmp_path]).records()]
    assert events == ["e0", "e2", "e6", "drop"]
    seqs = [r.sequence for r in LogSet.of([tmp_path]).records()]
    assert seqs == [1, 2, 3, 4]  # a refused record takes no sequence number


def test_record_samples_refuses_a_log_time_that_is_not_an_int_and_queues_nothing_for_no_samples(tmp_path):
    rec = McapRecorder(tmp_path, flush_interval=0.01)
    sample = ("r1", 1, 0.5, 0.6, 1, np.zeros(6), np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3), True)
    with pytest.raises(TypeError):  # the queue tells a batch's log time from its samples by type
        rec.record_samples([sample], (5,))
    with pytest.raises(TypeError):
        rec.record_samples([list(sample)], 5)
    rec.record_samples([], 6)
    assert rec.stats()["queued"] == 0
    rec.record_samples([sample], 7)
    rec.close()
    assert [(r.kind, r.log_time_ns) for r in LogSet.of([tmp_path]).records()] == [("sample", 7)]
