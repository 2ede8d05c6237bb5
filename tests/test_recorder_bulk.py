"""The recorder's bulk calls, record_pair and record_samples, against what record() with the same
messages writes; what the writer cannot encode is counted; queue order is file order."""
from __future__ import annotations

import struct
import time

import numpy as np
import pytest

from ffcomp.service.recording import McapRecorder
from ffcomp.service.recording.reader import LogSet
from ffcomp.schemas import codec
from ffcomp.service.recording.records import LearnedSample, encode_sample, sample_record, sample_record_of


def _canonical(x):
    """Floats by their bits (NaN payloads and -0.0 included), so == compares bit for bit."""
    if isinstance(x, float):
        return ("f", struct.pack("<d", x))
    if isinstance(x, dict):
        return {k: _canonical(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_canonical(v) for v in x]
    return (type(x).__name__, x)


def _sample(rng, cid, n_state, n_axes, **over):
    s = {"cid": cid, "t": 1_700_000_000_000_000_000 + int(rng.integers(0, 10**9)), "n": int(rng.integers(1, 2**40)),
         "t_cmd": float(rng.normal()), "t_meas": float(rng.normal()), "seq": int(rng.integers(0, 2**40)),
         "state": rng.normal(size=n_state), "delta_v": rng.normal(size=n_axes), "v_meas": rng.normal(size=n_axes),
         "label": rng.normal(size=n_axes), "error": rng.normal(size=n_axes), "learned": bool(rng.integers(0, 2))}
    s.update(over)
    return s


def _as_tuple(s):
    return (s["cid"], s["t"], s["n"], s["t_cmd"], s["t_meas"], s["seq"], s["state"], s["delta_v"], s["v_meas"],
            s["label"], s["error"], s["learned"])


def _read(path):
    out = {}
    for r in LogSet.of([path]).records():
        out.setdefault(r.topic, []).append((r.log_time_ns, r.sequence, _canonical(r.message)))
    return out


def test_pair_and_batch_calls_log_what_single_records_log(tmp_path):
    """record_pair and record_samples write the same channels, sequences, log times and messages
    as the equivalent record() calls."""
    from ffcomp.schemas import codec

    rng = np.random.default_rng(3)
    bulk = McapRecorder(tmp_path / "bulk", flush_interval=0.01, chunk_size=2048)
    single = McapRecorder(tmp_path / "single", flush_interval=0.01, chunk_size=2048)
    t = time.time_ns()
    for i in range(200):
        robot = f"r{i % 3}"
        req = codec.encode_predict_request(0.01 * i, i, [0.1, 0.2, 0.3])
        rep = codec.encode({"v": 1, "seq": i, "t": 0.01 * i, "delta_v": [0.0] * 3, "v_cmd": [0.1] * 3,
                            "compensating": False, "model": {"samples": i, "model_size": 0, "frozen": False}})
        bulk.record_pair(("predict_request", "predict_reply"), robot, req, rep, t + i)
        single.record("predict_request", robot, req, t + i)
        single.record("predict_reply", robot, rep, t + i)
        if i % 2:
            s = _sample(rng, 0, 6, 3, n=i)
            bulk.record_samples([(robot, *_as_tuple(s)[2:])], t + i)
            single.record("sample", robot, sample_record(
                s["n"], t_cmd=s["t_cmd"], t_meas=s["t_meas"], seq=s["seq"], state=s["state"], delta_v=s["delta_v"],
                v_meas=s["v_meas"], label=s["label"], error=s["error"], learned=s["learned"]), t + i)
    bulk.close()
    single.close()
    a, b = _read(tmp_path / "bulk"), _read(tmp_path / "single")
    assert set(a) == {f"/robot/r{k}/{kind}" for k in range(3) for kind in ("predict_request", "predict_reply", "sample")}
    assert a == b
    assert bulk.stats()["written"] == single.stats()["written"] == 200 * 2 + 100


def test_samples_msgpack_cannot_encode_are_counted_and_the_rest_written(tmp_path):
    """What msgpack can encode is written (a negative seq), what it cannot (n beyond uint64) is
    counted as an encode error, reported in the log, and nothing else is lost."""
    rng = np.random.default_rng(4)
    rec = McapRecorder(tmp_path, flush_interval=0.01)
    ok = _sample(rng, 0, 6, 3, n=1)
    negative = _sample(rng, 0, 6, 3, n=2, seq=-5)
    huge = _sample(rng, 0, 6, 3, n=2**70)
    rec.record_samples([("r1", *_as_tuple(x)[2:]) for x in (ok, negative, huge)], 10)
    rec.record("event", None, {"v": 1, "event": "late"}, -3)  # a log time that is not a uint64
    rec.record("event", None, {"v": 1, "event": "after"}, 11)
    rec.close()
    st = rec.stats()
    assert st["encode_errors"] == 2 and st["dropped"] == 2 and st["written"] == 4
    records = list(LogSet.of([tmp_path]).records())
    assert [r.message["n"] for r in records if r.kind == "sample"] == [1, 2]
    assert [r.message["seq"] for r in records if r.kind == "sample"] == [ok["seq"], -5]
    events = [r.message for r in records if r.kind == "event"]
    assert [e["event"] for e in events] == ["after", "drop"] and events[1]["detail"]["encode_errors"] == 2


def test_bulk_calls_drop_and_count_when_the_queue_is_full(tmp_path):
    rng = np.random.default_rng(5)
    events = []
    rec = McapRecorder(tmp_path, flush_interval=0.01, queue_size=10, on_event=events.append)
    batch = [("r1", *_as_tuple(_sample(rng, 0, 6, 3, n=k + 1))[2:]) for k in range(11)]
    rec.record_samples(batch, 1)  # 11 > 10: the whole batch is dropped, and counted
    pairs = 20_000
    for _ in range(pairs):
        rec.record_pair(("predict_request", "predict_reply"), "r1", b"\x80", b"\x80", 2)
    rec.close()
    st = rec.stats()
    records = list(LogSet.of([tmp_path]).records())
    requests = sum(1 for r in records if r.kind == "predict_request")
    assert requests == sum(1 for r in records if r.kind == "predict_reply") > 0  # pairs stay whole
    assert st["dropped_queue_full"] == 11 + 2 * (pairs - requests) and st["dropped"] == st["dropped_queue_full"]
    assert st["written"] == len(records) == 2 * requests + sum(1 for r in records if r.kind == "event")
    assert events and events[0]["reason"] == "queue_full"


def test_a_record_queued_before_a_sample_stays_before_it_in_the_file(tmp_path):
    """More records queued than one writer slice, then a robot's config event, then its first
    sample: in file order (what replay reads) the event still comes first."""
    from ffcomp.service.recording.writer import SLICE

    rng = np.random.default_rng(6)
    rec = McapRecorder(tmp_path, flush_interval=5.0)
    for i in range(SLICE + 50):
        rec.record("observe", "r0", {"v": 1, "t": float(i), "v_meas": [0.0, 0.0, 0.0]}, i + 1)
    rec.record("event", "r1", {"v": 1, "event": "config", "detail": {"n": 0}}, 10_000)
    rec.record_samples([("r1", *_as_tuple(_sample(rng, 0, 6, 3, n=1))[2:])], 10_001)
    assert rec.drain()
    rec.close()
    order = [r.kind for r in LogSet.of([tmp_path]).records() if r.robot == "r1"]
    assert order == ["event", "sample"]


def test_a_record_with_a_log_time_that_is_not_a_uint64_is_counted_and_its_neighbours_written(tmp_path):
    rec = McapRecorder(tmp_path, flush_interval=0.01)
    for i, t in enumerate([10, 1.5, 11, -1, 2**64, True, np.uint64(12)]):  # a numpy int is a time too
        rec.record("event", None, {"v": 1, "event": f"e{i}"}, t)
    rec.close()
    st = rec.stats()
    assert st["encode_errors"] == 4 and st["written"] == 4  # three good ones and the drop report
    records = list(LogSet.of([tmp_path]).records())
    assert [r.message["event"] for r in records] == ["e0", "e2", "e6", "drop"]
    assert [r.sequence for r in records] == [1, 2, 3, 4]  # a refused record takes no sequence number
    assert [r.log_time_ns for r in records][:3] == [10, 11, 12]


def test_record_samples_refuses_what_is_not_a_batch_and_queues_nothing_for_no_samples(tmp_path):
    rec = McapRecorder(tmp_path, flush_interval=0.01)
    sample = ("r1", 1, 0.5, 0.6, 1, np.zeros(6), np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3), True)
    with pytest.raises(TypeError):
        rec.record_samples([sample], (5,))
    with pytest.raises(TypeError):
        rec.record_samples([list(sample)], 5)
    rec.record_samples([], 6)
    assert rec.stats()["queued"] == 0
    rec.record_samples([sample], 7)
    rec.close()
    assert [(r.kind, r.log_time_ns) for r in LogSet.of([tmp_path]).records()] == [("sample", 7)]


def _full_sample(rng, **over):
    values = {"robot": "r1", "n": int(rng.integers(1, 2**40)), "t_cmd": float(rng.normal()),
              "t_meas": float(rng.normal()), "seq": int(rng.integers(-2**40, 2**40)),
              "state": rng.normal(size=int(rng.integers(1, 20))), "learned": bool(rng.integers(0, 2))}
    m = int(rng.integers(1, 20))
    for name in ("delta_v", "v_meas", "label", "error"):
        values[name] = rng.normal(size=m) * 10.0 ** float(rng.integers(-300, 300))
    values["label"][0] = -0.0
    values["error"][-1] = float(["inf", "-inf", "nan", "0"][int(rng.integers(0, 4))])
    values.update(over)
    return LearnedSample(**values)


@pytest.mark.parametrize("over", [
    {},  # the learning worker's types: the fast path
    {"n": np.int64(7)}, {"seq": np.int32(-3)}, {"t_cmd": np.float64(1.5)}, {"t_meas": 2}, {"learned": np.bool_(True)},
    {"state": [0.5, 1.0]}, {"v_meas": [0.5, 1.0, 2.0]}, {"delta_v": np.arange(3)}, {"v_meas": np.ones(3, dtype=np.float32) / 3},
    {"error": np.zeros((2, 3))},
], ids=lambda o: ",".join(f"{k}:{type(v).__name__}" for k, v in o.items()) or "worker")
def test_encode_sample_gives_the_codecs_bytes_for_any_values(over):
    """The writer's sample encoding is byte for byte the codec's encoding of sample_record, whatever
    the values' types: the fast path for the worker's own types, the general one for the rest."""
    rng = np.random.default_rng(11)
    encode = codec.encoder()
    for _ in range(200):
        s = _full_sample(rng, **over)
        assert encode_sample(s, encode) == codec.encode(sample_record_of(s[1:]))
