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
    assert "File too large" in st["last_error"] or "Errno 27" in st["last_error"]
    assert st["written"] + st["dropped"] >= 6000
    assert any(e["reason"] == "write_error" for e in res["events"])
    records = list(LogSet.of([tmp_path / "log"]).records())
    # everything counted as written is readable; a failed write may still have left a whole chunk
    assert len(records) >= st["written"] > 0
    assert any(r.topic == "/server/events" and r.message["event"] == "drop" for r in records)
    print(f"\nEFBIG: written {st['written']}, dropped {st['dropped']}, write errors {st['write_errors']}, "
          f"files {st['files']}, worst record() call {res['worst_record_s'] * 1e6:.0f} us")



def _frame_chunks(msgs, chunk_bytes):
    """(records, channel ids, log times, offsets) chunks of (channel id, log time, data, sequence)
    messages, framed as the recorder frames them."""
    from ffcomp.service.recording.mcapfile import MESSAGE_FIXED, MESSAGE_HEAD

    chunks, buf, cids, times, offsets = [], bytearray(), [], [], []
    for cid, t, data, seq in msgs:
        cids.append(cid)
        times.append(t)
        offsets.append(len(buf))
        buf += MESSAGE_HEAD.pack(0x05, MESSAGE_FIXED + len(data), cid, seq, t, t) + data
        if len(buf) >= chunk_bytes:
            chunks.append((bytes(buf), cids, times, offsets))
            buf, cids, times, offsets = bytearray(), [], [], []
    if buf:
        chunks.append((bytes(buf), cids, times, offsets))
    return chunks


def _check_message_indexes(raw):
    """Every message index entry of every chunk points at a message record of its channel with
    its log time, and the entries cover every message of the chunk (what seeking readers use)."""
    import io

    import zstandard

    summary = make_reader(io.BytesIO(raw)).get_summary()
    total = 0
    for ci in summary.chunk_indexes:
        body = raw[ci.chunk_start_offset + 9: ci.chunk_start_offset + ci.chunk_length]
        start, end, size, _crc, clen = struct.unpack_from("<QQQII", body, 0)
        (dlen,) = struct.unpack_from("<Q", body, 32 + clen)
        data = body[40 + clen: 40 + clen + dlen]
        records = zstandard.decompress(data, size) if ci.compression == "zstd" else data
        assert (start, end, len(records)) == (ci.message_start_time, ci.message_end_time, ci.uncompressed_size)
        entries = 0
        for cid, at in ci.message_index_offsets.items():
            op, _length, icid, n = struct.unpack_from("<BQHI", raw, at)
            assert (op, icid) == (0x07, cid)
            pairs = struct.unpack_from(f"<{n // 8}Q", raw, at + 15)
            for t, off in zip(pairs[::2], pairs[1::2]):
                mop, _mlen, mcid, _seq, mt = struct.unpack_from("<BQHIQ", records, off)
                assert (mop, mcid, mt) == (0x05, cid, t)
                entries += 1
        count = 0
        pos = 0
        while pos < len(records):
            op, length = struct.unpack_from("<BQ", records, pos)
            count += op == 0x05
            pos += 9 + length
        assert entries == count
        total += count
        # the chunk record is exactly chunk_length long, and its message indexes exactly follow it
        op, length = struct.unpack_from("<BQ", raw, ci.chunk_start_offset)
        assert op == 0x06 and 9 + length == ci.chunk_length
        at = ci.chunk_start_offset + ci.chunk_length
        while raw[at] == 0x07:
            at += 9 + struct.unpack_from("<Q", raw, at + 1)[0]
        assert at - ci.chunk_start_offset - ci.chunk_length == ci.message_index_length
    assert total == summary.statistics.message_count
    # the footer's CRC: over the summary section and the footer's own fields before it
    import zlib

    footer = raw[-8 - 29: -8]
    op, _length, summary_start, offsets_start, crc = struct.unpack("<BQQQI", footer)
    assert op == 0x02 and crc == zlib.crc32(raw[summary_start: len(raw) - 8 - 29] + footer[:-4])


@pytest.mark.parametrize("compression, level", [("zstd", 1), ("zstd", 3), ("none", 3)])
def test_chunk_file_reads_back_as_mcaps_writer_file(compression, level):
    """McapChunkFile (the recorder's file writer) against mcap's own Writer on the same messages
    (three channels, out-of-order log times, chunks rolling over at 8 KB): mcap's readers read the same
    messages, channels, schemas, metadata and statistics from both, the CRCs check, and every
    message index entry points at its message."""
    import io
    import random

    from mcap.stream_reader import StreamReader
    from mcap.writer import CompressionType, Writer

    from ffcomp.service.recording.mcapfile import McapChunkFile

    rnd = random.Random(3)
    msgs = [(rnd.randint(1, 3), 10_000 + i * 7 - rnd.randint(0, 50), rnd.randbytes(rnd.randint(0, 300)), i + 1)
            for i in range(3000)]
    schema = b'{"type": "object"}'

    ref = io.BytesIO()
    w = Writer(ref, chunk_size=8 * 1024, compression=CompressionType.ZSTD)
    w.start(profile="", library="x")
    w.add_metadata("m", {"a": "1"})
    sid = w.register_schema("s", "jsonschema", schema)
    for topic in ("/a", "/b", "/c"):
        w.register_channel(topic, "msgpack", sid, {"kind": topic})
    for cid, t, data, seq in msgs:
        w.add_message(cid, log_time=t, data=data, publish_time=t, sequence=seq)
    w.finish()

    ours = io.BytesIO()
    f = McapChunkFile(ours, compression=compression, zstd_level=level, library="x")
    f.add_metadata("m", {"a": "1"})
    f.add_schema(1, "s", "jsonschema", schema)
    for cid, topic in enumerate(("/a", "/b", "/c"), 1):
        f.add_channel(cid, topic, "msgpack", 1, {"kind": topic})
    for records, cids, times, offsets in _frame_chunks(msgs, 8 * 1024):
        f.add_chunk(records, cids, times, offsets)
    f.finish()
    assert f.size == len(ours.getvalue())

    def read(raw):
        r = make_reader(io.BytesIO(raw))
        s = r.get_summary()
        got = [(ch.topic, m.log_time, m.publish_time, m.data, m.sequence)
               for _, ch, m in r.iter_messages(log_time_order=False)]
        meta = [(m.name, m.metadata) for m in r.iter_metadata()]
        st = s.statistics
        return (got, meta, {c.id: (c.topic, c.schema_id, c.metadata) for c in s.channels.values()},
                {k: (v.name, v.data) for k, v in s.schemas.items()},
                (st.message_count, dict(st.channel_message_counts), st.message_start_time, st.message_end_time,
                 st.channel_count, st.schema_count, st.metadata_count))

    raw = ours.getvalue()
    assert read(raw) == read(ref.getvalue())
    assert [m[3] for m in read(raw)[0]] == [d for _, _, d, _ in msgs]
    assert {c.compression for c in make_reader(io.BytesIO(raw)).get_summary().chunk_indexes} == \
        {"" if compression == "none" else "zstd"}
    assert sum(1 for r in StreamReader(io.BytesIO(raw), validate_crcs=True).records) > 3000
    _check_message_indexes(raw)


def test_chunk_file_refuses_what_it_cannot_write(tmp_path):
    import io

    from ffcomp.service.recording.mcapfile import McapChunkFile

    with pytest.raises(ValueError, match="compression"):
        McapChunkFile(io.BytesIO(), compression="brotli")
    f = McapChunkFile(io.BytesIO())
    with pytest.raises(ValueError, match="schema 4"):
        f.add_channel(1, "/a", "msgpack", 4, {})
    with pytest.raises(ValueError, match="not declared"):
        f.add_chunk(b"x" * 31, [9], [0], [0])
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


def test_fast_linear_reader_matches_mcap_stream_reader(tmp_path):
    """service.recording.linear yields what mcap's StreamReader yields, on a clean file and on the
    same file cut at many points (a killed writer), and fails where it fails."""
    from mcap.records import Channel, Message, Schema
    from mcap.stream_reader import StreamReader

    from ffcomp.service.recording import linear

    rec = McapRecorder(tmp_path / "log", flush_interval=0.01)
    sim = LiveSim(rec)
    sim.add("r1")
    sim.add("r2")
    for _ in range(5):
        sim.run(20, ["r1", "r2"])
        assert rec.drain()
    rec.close()
    (path,) = (tmp_path / "log").glob("*.mcap")
    data = path.read_bytes()

    def read(reader_records):
        out, err = [], None
        try:
            for r in reader_records:
                if isinstance(r, (Message, linear.RawMessage)):
                    out.append(("m", r.channel_id, r.sequence, r.log_time, bytes(r.data)))
                elif isinstance(r, (Channel, Schema)):
                    out.append((type(r).__name__, r.id))
        except Exception as exc:  # noqa: BLE001 - comparing which error, not handling it
            err = type(exc).__name__
        return out, err

    for cut in [len(data)] + list(range(9, len(data), max(1, len(data) // 23))):
        part = tmp_path / "part.mcap"
        part.write_bytes(data[:cut])
        with open(part, "rb") as f:
            want, want_err = read(StreamReader(f, validate_crcs=True).records)
        with open(part, "rb") as f:
            got, got_err = read(linear.records(f))
        assert got == want, f"cut at {cut}"
        assert (got_err is None) == (want_err is None), (cut, got_err, want_err)
        if cut == len(data):
            assert got_err is None and sum(1 for g in got if g[0] == "m") == sim.sent
