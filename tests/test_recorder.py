"""The MCAP recorder: channels and schemas, flush bound after SIGKILL, rotation, and that a slow
or failing disk makes it drop and count, never block or raise."""
from __future__ import annotations

import json
import mmap
import os
import signal
import struct
import subprocess
import sys
import textwrap
import time

import pytest
from mcap.reader import make_reader

from ffcomp.service.recording import McapRecorder
from ffcomp.service.recording.reader import LogSet
from test_recorder_support import LiveSim

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)


def test_channels_schemas_and_clean_close(tmp_path):
    events = []
    rec = McapRecorder(tmp_path, flush_interval=0.02, on_event=events.append)
    sim = LiveSim(rec)
    sim.add("r1")
    sim.add("r2")
    sim.run(30, ["r1", "r2"])
    sim.summary("r1")
    rec.record("event", None, {"v": 1, "event": "start"}, time.time_ns())
    rec.close()
    st = rec.stats()
    assert st["written"] == sim.sent + 1 and st["dropped"] == 0 and st["files"] == 1 and st["current_file"] is None
    (path,) = tmp_path.glob("*.mcap")
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    topics = {c.topic: c for c in summary.channels.values()}
    assert set(topics) == {f"/robot/{r}/{k}" for r in ("r1", "r2") for k in ("predict_request", "predict_reply", "observe", "sample", "event")} | {"/robot/r1/summary", "/server/events"}
    for ch in topics.values():
        sch = summary.schemas[ch.schema_id]
        assert ch.message_encoding == "msgpack" and sch.encoding == "jsonschema"
        assert json.loads(sch.data)["title"].startswith("ffcomp.")
    assert {c.compression for c in summary.chunk_indexes} == {"zstd"}
    assert events == []


def test_bad_kind_is_refused_at_the_call(tmp_path):
    with McapRecorder(tmp_path) as rec:
        with pytest.raises(ValueError):
            rec.record("predict", "r1", {}, 0)
        with pytest.raises(ValueError):
            rec.record("sample", None, {}, 0)


def test_unencodable_message_is_counted_and_skipped(tmp_path):
    with McapRecorder(tmp_path, flush_interval=0.01) as rec:
        rec.record("event", None, {"v": 1, "event": "x", "detail": {"obj": object()}}, 1)
        rec.record("event", None, {"v": 1, "event": "ok"}, 2)
    st = rec.stats()
    assert st["encode_errors"] == 1 and st["dropped"] == 1 and "cannot encode" in st["last_error"]
    events = [r.message for r in LogSet.of([tmp_path]).records()]
    assert [e["event"] for e in events] == ["ok", "drop"] and events[1]["detail"]["encode_errors"] == 1
    assert st["written"] == 2


def test_full_queue_drops_counts_and_reports(tmp_path):
    """A queue of 20 cannot absorb a burst of 20 000: record() drops, counts, reports the first drop
    through on_event, and the log gets a drop event once writing catches up."""
    events = []
    rec = McapRecorder(tmp_path, flush_interval=0.01, queue_size=20, on_event=events.append)
    n = 20_000
    for i in range(n):
        rec.record("observe", "r1", {"v": 1, "t": i * 0.01, "v_meas": [0.0, 0.0, 0.0]}, i)
    rec.close()
    st = rec.stats()
    assert st["dropped_queue_full"] > 0 and st["dropped"] == st["dropped_queue_full"]
    records = list(LogSet.of([tmp_path]).records())
    assert len(records) == st["written"]
    assert sum(1 for r in records if r.kind == "observe") == n - st["dropped_queue_full"]
    assert events and events[0]["event"] == "drop" and events[0]["reason"] == "queue_full"
    drops = [r.message for r in LogSet.of([tmp_path]).records() if r.topic == "/server/events"]
    assert drops and drops[0]["event"] == "drop" and sum(d["detail"]["dropped"] for d in drops) == st["dropped_queue_full"]


def test_rotation_by_time_keeps_every_file_clean(tmp_path):
    rec = McapRecorder(tmp_path, flush_interval=0.01, rotate_seconds=0.03)
    deadline = time.monotonic() + 5
    i = 0
    while len(list(tmp_path.glob("*.mcap"))) < 3 and time.monotonic() < deadline:
        rec.record("observe", "r1", {"v": 1, "t": i * 0.01, "v_meas": [0.0]}, i)
        i += 1
        time.sleep(0.002)
    rec.close()
    logs = LogSet.of([tmp_path])
    seen = [r.message["t"] for r in logs.records()]
    assert len(logs.paths) >= 3 and all(r.clean for r in logs.reports)
    assert seen == [k * 0.01 for k in range(i)]


_CHILD = textwrap.dedent("""
    import mmap, os, struct, sys, time
    sys.path.insert(0, {here!r})
    from ffcomp.service.recording import McapRecorder
    counter = mmap.mmap(os.open({counter!r}, os.O_RDWR), 8)
    rec = McapRecorder({logdir!r}, flush_interval={flush!r})
    rate = {rate}
    t0 = time.perf_counter()
    i = 0
    while True:
        rec.record("observe", "r1", {{"v": 1, "t": i / rate, "v_meas": [0.1, 0.2, 0.3]}}, time.time_ns())
        i += 1
        counter[:8] = struct.pack("<q", i)   # shared page: survives SIGKILL
        if i == 200:
            print("ready", flush=True)
        delay = t0 + i / rate - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
""")


def test_sigkill_loses_at_most_about_one_flush_interval(tmp_path):
    """A child records 2000 msg/s with a 100 ms flush and is SIGKILLed: the footer-less file yields
    all but the last ~flush interval of messages. (Measured, and bounded generously in the assert:
    the machine is shared, so the writer thread can run late.)"""
    counter = tmp_path / "counter"
    counter.write_bytes(b"\0" * 8)
    rate, flush = 2000, 0.1
    code = _CHILD.format(here=ROOT, counter=str(counter), logdir=str(tmp_path / "log"), flush=flush, rate=rate)
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        assert proc.stdout.readline().strip() == "ready"
        time.sleep(1.23)
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    with open(counter, "r+b") as f:
        sent = struct.unpack("<q", mmap.mmap(f.fileno(), 8)[:8])[0]
    logs = LogSet.of([tmp_path / "log"])
    got = [r.message["t"] for r in logs.records()]
    assert not logs.reports[0].clean
    assert got == [k / rate for k in range(len(got))], "recovered messages must be a gap-free prefix"
    lost = sent - len(got)
    print(f"\nSIGKILL: sent {sent}, recovered {len(got)}, lost {lost} = {lost / rate * 1000:.0f} ms "
          f"of messages (flush interval {flush * 1000:.0f} ms)")
    assert 0 <= lost <= 3 * rate * flush


_FSIZE_CHILD = textwrap.dedent("""
    import json, resource, signal, sys, time
    sys.path.insert(0, {here!r})
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)            # writes past the limit fail with EFBIG
    resource.setrlimit(resource.RLIMIT_FSIZE, (30000, 30000))
    from ffcomp.service.recording import McapRecorder
    events = []
    rec = McapRecorder({logdir!r}, flush_interval=0.01, retry_interval=0.05, on_event=events.append)
    worst = 0.0
    for i in range(6000):
        t = time.perf_counter()
        rec.record("observe", "r1", {{"v": 1, "t": i * 0.001, "v_meas": [0.1, 0.2, 0.3]}}, time.time_ns())
        worst = max(worst, time.perf_counter() - t)
        if i % 50 == 0:
            time.sleep(0.005)
    rec.close()
    print(json.dumps({{"stats": rec.stats(), "events": events, "worst_record_s": worst}}))
""")


def test_failing_disk_drops_and_counts_without_blocking(tmp_path):
    """A real write failure: the child's file-size limit (RLIMIT_FSIZE) makes writes fail with
    EFBIG, as a full disk does with ENOSPC. record() keeps returning at once, the failures are
    counted and reported, and a new file is started after each failure."""
    code = _FSIZE_CHILD.format(here=ROOT, logdir=str(tmp_path / "log"))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout.strip().splitlines()[-1])
    st = res["stats"]
    assert st["write_errors"] > 0 and st["dropped_io"] > 0 and st["files"] > 1
    # the SDK's words for EFBIG (and ENOSPC); a later write to the same writer may be refused with
    # "attempted another write after a write method failed", which can be the last error
    assert "I/O error" in st["last_error"] or "after a write method failed" in st["last_error"], st["last_error"]
    assert any(e["reason"] == "write_error" and "I/O error" in e.get("error", "") for e in res["events"])
    assert st["written"] + st["dropped"] >= 6000
    assert any(e["reason"] == "write_error" for e in res["events"])
    records = list(LogSet.of([tmp_path / "log"]).records())
    # everything counted as written is readable; a failed write may still have left a whole chunk
    assert len(records) >= st["written"] > 0
    assert any(r.topic == "/server/events" and r.message["event"] == "drop" for r in records)
    print(f"\nEFBIG: written {st['written']}, dropped {st['dropped']}, write errors {st['write_errors']}, "
          f"files {st['files']}, worst record() call {res['worst_record_s'] * 1e6:.0f} us")


def test_bad_options_are_refused(tmp_path):
    with pytest.raises(ValueError, match="zstd_level"):
        McapRecorder(tmp_path / "bad", zstd_level=0)
    with pytest.raises(ValueError, match="compression"):
        McapRecorder(tmp_path / "bad", compression="brotli")


def test_wire_bytes_are_recorded_as_they_are(tmp_path):
    from ffcomp.schemas import codec

    raw = codec.encode_predict_request(1.5, 7, [0.1, 0.2, 0.3])
    with McapRecorder(tmp_path, flush_interval=0.01) as rec:
        rec.record("predict_request", "r1", raw, 5)
    (r,) = list(LogSet.of([tmp_path]).records())
    assert r.message == codec.decode_predict_request(raw) and r.kind == "predict_request"


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_seeking_and_non_seeking_readers_read_the_same_messages(tmp_path, compression):
    """mcap's seeking reader (summary, chunk indexes) and its non-seeking one read the same
    messages from a recorded file, in the order the recorder's own reader yields them, with
    publish time = log time and per-channel sequences counting up."""
    from mcap.reader import NonSeekingReader

    rec = McapRecorder(tmp_path, flush_interval=0.01, chunk_size=4096, compression=compression)
    sim = LiveSim(rec)
    sim.add("r1")
    sim.add("r2")
    for _ in range(4):
        sim.run(25, ["r1", "r2"])
        assert rec.drain()
    rec.close()
    (path,) = tmp_path.glob("*.mcap")

    def rows(it):
        return [(ch.topic, m.log_time, m.publish_time, m.sequence, bytes(m.data)) for _, ch, m in it]

    with open(path, "rb") as f:
        reader = make_reader(f)
        seeking = rows(reader.iter_messages(log_time_order=False))
        summary = reader.get_summary()
    with open(path, "rb") as f:
        streaming = rows(NonSeekingReader(f, validate_crcs=True).iter_messages(log_time_order=False))
    ours = [(r.topic, r.log_time_ns, r.sequence) for r in LogSet.of([path]).records(decode=False)]
    assert len(seeking) == sim.sent == summary.statistics.message_count
    assert sorted(seeking) == sorted(streaming)
    assert [(t, lt, s) for t, lt, _, s, _ in streaming] == ours
    assert all(lt == pt for _, lt, pt, _, _ in seeking)
    last: dict[str, int] = {}
    for topic, _, _, seq, _ in streaming:
        assert seq > last.get(topic, -1)
        last[topic] = seq
    assert len(summary.chunk_indexes) > 1
    assert {c.compression for c in summary.chunk_indexes} == {"" if compression == "none" else compression}


def test_a_file_cut_anywhere_reads_up_to_the_cut(tmp_path):
    """A file cut at any byte (a killed writer) yields a prefix of the messages the whole file
    holds, reports why it stopped, and never raises."""
    rec = McapRecorder(tmp_path / "log", flush_interval=0.01, chunk_size=2048)
    sim = LiveSim(rec)
    sim.add("r1")
    for _ in range(5):
        sim.run(20, ["r1"])
        assert rec.drain()
    rec.close()
    (path,) = (tmp_path / "log").glob("*.mcap")
    data = path.read_bytes()
    whole = [(r.topic, r.sequence) for r in LogSet.of([path]).records(decode=False)]
    assert len(whole) == sim.sent
    seen = set()
    for cut in range(9, len(data), max(1, len(data) // 41)):
        part = tmp_path / "part.mcap"
        part.write_bytes(data[:cut])
        logs = LogSet.of([part])
        got = [(r.topic, r.sequence) for r in logs.records(decode=False)]
        assert got == whole[:len(got)], f"cut at {cut}"
        assert not logs.reports[0].clean and logs.reports[0].error
        seen.add(len(got))
    assert len(seen) > 3  # the cuts fell in different chunks


def test_recorders_implement_the_whole_protocol(tmp_path):
    from ffcomp.service.hooks import NullRecorder, Recorder

    with McapRecorder(tmp_path) as rec:
        assert isinstance(rec, Recorder)
        assert rec.position() == {"file": None, "log_time_ns": 0} and rec.drain()
    null = NullRecorder()
    assert isinstance(null, Recorder) and null.drain() and null.position()["file"] is None
