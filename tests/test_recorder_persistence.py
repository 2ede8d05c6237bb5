"""`ffcomp serve` recording/snapshot options: defaults and checks (the wiring itself is tested end
to end in test_crash_e2e.py)."""
from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from ffcomp.service.hooks import NullRecorder
from ffcomp.service.persistence import Persistence, PersistenceOptions, add_arguments


def _args(*argv: str) -> argparse.Namespace:
    ap = argparse.ArgumentParser()
    add_arguments(ap)
    return ap.parse_args(list(argv))


def test_defaults_record_into_ffcomp_data(monkeypatch):
    monkeypatch.delenv("FFCOMP_DATA", raising=False)
    o = PersistenceOptions.from_args(_args())
    assert o.log_dir == Path("ffcomp-data/logs") and o.snapshot_dir == Path("ffcomp-data/snapshots")
    assert (o.flush_interval, o.snapshot_interval, o.restore) == (0.1, 60.0, True)
    assert o.rotate_bytes == 256 * 2**20 and o.rotate_seconds == 3600.0


def test_env_and_flags(monkeypatch, tmp_path):
    monkeypatch.setenv("FFCOMP_DATA", str(tmp_path))
    o = PersistenceOptions.from_args(_args())
    assert o.log_dir == tmp_path / "logs"
    o = PersistenceOptions.from_args(_args("--record", str(tmp_path / "r"), "--snapshot-dir", str(tmp_path / "s"),
                                           "--flush-interval", "0.02", "--rotate-mb", "1", "--snapshot-interval", "0",
                                           "--no-restore"))
    assert (o.log_dir, o.snapshot_dir, o.flush_interval, o.rotate_bytes, o.snapshot_interval, o.restore) == (
        tmp_path / "r", tmp_path / "s", 0.02, 2**20, 0.0, False)
    o = PersistenceOptions.from_args(_args("--no-record", "--no-snapshots"))
    assert o.log_dir is None and o.snapshot_dir is None
    p = Persistence(o)
    assert isinstance(p.open_recorder(), NullRecorder) and p.snapshot_hook is None


@pytest.mark.parametrize("flags", [["--flush-interval", "0"], ["--rotate-mb", "-1"], ["--snapshot-interval", "-5"]])
def test_bad_values_are_errors(flags):
    with pytest.raises(ValueError):
        PersistenceOptions.from_args(_args(*flags))


def test_recorder_stats_include_snapshots_and_recovery(tmp_path):
    p = Persistence(PersistenceOptions(log_dir=tmp_path / "logs", snapshot_dir=tmp_path / "snap", flush_interval=0.01))
    rec = p.open_recorder()
    p.restore(lambda robot, comp, n: None)
    st = rec.stats()
    assert st["recovery"]["robots"] == 0 and st["snapshots"]["written"] == 0 and st["written"] == 0
    rec.close()
    assert rec.stats()["written"] == 1  # the "restore" event


@pytest.mark.parametrize("choice, chunks", [(None, "zstd"), ("lz4", "lz4"), ("none", "")])
def test_log_compression_flag_sets_the_chunks_compression(tmp_path, choice, chunks):
    from mcap.reader import make_reader

    flags = ["--log-compression", choice] if choice else []
    o = PersistenceOptions.from_args(_args("--data", str(tmp_path), "--no-snapshots", *flags))
    rec = Persistence(o).open_recorder()
    rec.record("event", None, {"v": 1, "event": "probe", "message": "x", "detail": {}}, 1)
    rec.close()
    (path,) = (tmp_path / "logs").glob("*.mcap")
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert {c.compression for c in summary.chunk_indexes} == {chunks}


def test_unknown_log_compression_is_refused(capsys):
    with pytest.raises(SystemExit):
        _args("--log-compression", "gzip")
    assert "invalid choice: 'gzip'" in capsys.readouterr().err
