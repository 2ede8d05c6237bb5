"""`ffcomp log info` and `ffcomp log export` (JSON copy for Foxglove, checked against the schemas)."""
from __future__ import annotations

import json

import jsonschema
from mcap.reader import make_reader

from ffcomp.service import logtools
from ffcomp.service.recording import McapRecorder
from test_recorder_support import LiveSim


def _log(tmp_path, steps=60):
    # small chunks: a file of several chunks however fast the machine writes it (cut in half below)
    rec = McapRecorder(tmp_path / "log", flush_interval=0.02, chunk_size=4096)
    sim = LiveSim(rec)
    sim.add("r1")
    sim.add("r2")
    sim.run(steps, ["r1", "r2"])
    sim.event("r1", "freeze")
    sim.summary("r2")
    rec.record("event", None, {"v": 1, "event": "start", "detail": {"server": "s1"}}, 1)
    rec.close()
    return sim, next((tmp_path / "log").glob("*.mcap"))


def test_log_info_counts_and_clean_flag(tmp_path, capsys):
    sim, path = _log(tmp_path)
    info = logtools.file_info(path)
    assert info["clean"] and info["robots"] == ["r1", "r2"]
    assert info["per_topic"]["/robot/r1/sample"] == 60 and info["per_topic"]["/robot/r2/observe"] == 60
    assert info["per_topic"]["/server/events"] == 1 and info["messages"] == sim.sent + 1
    assert info["sequence_missing"] == {} and info["sample_index_missing"] == {}
    # the out-of-order server event (log time 1 ns) shows as a long span, not as a crash
    assert info["metadata"]["ffcomp"]["format"] == "ffcomp-log"
    assert logtools.main(["info", str(tmp_path / "log"), "--json", str(tmp_path / "i.json")]) == 0
    out = capsys.readouterr().out
    assert "closed cleanly" in out and "/robot/r1/predict_reply" in out
    assert json.loads((tmp_path / "i.json").read_text())[0]["messages"] == info["messages"]


def test_log_info_on_a_crashed_file(tmp_path, capsys):
    _, path = _log(tmp_path)
    data = path.read_bytes()
    torn = tmp_path / "torn.mcap"
    torn.write_bytes(data[: len(data) // 2])
    info = logtools.file_info(torn)
    assert not info["clean"] and info["error"] and 0 < info["messages"]
    assert logtools.main(["info", str(torn)]) == 0
    assert "NOT closed cleanly" in capsys.readouterr().out


def test_export_is_json_and_matches_the_schemas(tmp_path, capsys):
    sim, path = _log(tmp_path)
    out = tmp_path / "foxglove.mcap"
    assert logtools.main(["export", str(path), str(out)]) == 0
    assert f"exported {sim.sent + 1} messages" in capsys.readouterr().out
    n = 0
    plotted = set()
    validators: dict[int, jsonschema.Draft202012Validator] = {}
    with open(out, "rb") as f:
        reader = make_reader(f)
        assert reader.get_summary() is not None  # a clean file
        for schema, channel, message in reader.iter_messages():
            assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
            msg = json.loads(message.data)
            v = validators.get(schema.id)
            if v is None:
                v = validators[schema.id] = jsonschema.Draft202012Validator(json.loads(schema.data))
                jsonschema.Draft202012Validator.check_schema(v.schema)
            v.validate(msg)
            n += 1
            for field in ("v_des", "v_cmd", "v_meas", "delta_v"):
                if field in msg:
                    plotted.add((channel.topic.split("/")[2], field))
    assert n == sim.sent + 1
    assert plotted == {(r, f) for r in ("r1", "r2") for f in ("v_des", "v_cmd", "v_meas", "delta_v")}


def test_export_refuses_to_overwrite_its_input(tmp_path, capsys):
    _, path = _log(tmp_path, steps=2)
    assert logtools.main(["export", str(path), str(path)]) == 2
    assert "overwrite" in capsys.readouterr().err
    assert logtools.main(["info", str(tmp_path / "missing.mcap")]) == 2
