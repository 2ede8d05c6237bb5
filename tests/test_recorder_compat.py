"""Logs written before the recorder moved to Foxglove's SDK still read and replay.

tests/data/recordings/pre_sdk.mcap was written by the previous recorder (its own chunk writer,
sequences counted for the recorder's life) from LiveSim's two RLS robots, r1 frozen and unfrozen,
r2 reset; pre_sdk.json holds what it was sent and each live model's state hash at the end."""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

from ffcomp.service import logtools, replay
from ffcomp.service.compensator import SETTINGS_ADDED_LATER
from ffcomp.service.recording.reader import LogSet
from ffcomp.schemas import codec

#: the compensator state's fields when pre_sdk.json was written
STATE_KEYS = ("format_version", "settings", "frozen", "n_learned", "n_frozen_skipped", "err_ms", "err_count",
              "learner", "residual", "guard", "clips")

#: the guard state's fields then
GUARD_KEYS = ("s_ee", "s_ep", "s_pp", "weight")

DATA = Path(__file__).parent / "data" / "recordings"
OLD = DATA / "pre_sdk.mcap"
EXPECT = json.loads((DATA / "pre_sdk.json").read_text())


def test_old_log_reads_every_message():
    logs = LogSet.of([OLD])
    kinds = [r.kind for r in logs.records()]
    (rep,) = logs.reports
    assert rep.clean and rep.error is None and rep.undecodable == 0
    assert len(kinds) == EXPECT["sent"] + 1  # + the server's "start" event
    assert kinds.count("sample") == sum(r["n"] for r in EXPECT["robots"].values())
    assert rep.metadata["ffcomp"]["format"] == "ffcomp-log"


def test_old_log_replays_bit_exact():
    res = replay.replay([OLD])
    assert set(res.robots) == set(EXPECT["robots"])
    for rid, want in EXPECT["robots"].items():
        rb = res.robots[rid]
        assert rb.exact and rb.n == want["n"]
        # the state as it was when the file was written: fields added to the state since (the
        # last-good copy, its counter) are bookkeeping, not the model the log rebuilds
        state = {k: v for k, v in rb.comp.get_state().items() if k in STATE_KEYS}
        # settings added since rebuild with the values that behave as the code did then
        assert {k: state["settings"].pop(k) for k in SETTINGS_ADDED_LATER} == SETTINGS_ADDED_LATER
        if state["guard"] is not None:
            state["guard"] = {k: state["guard"][k] for k in GUARD_KEYS}
        assert hashlib.sha256(codec.encode(state)).hexdigest() == want["state_sha256"], rid


def test_old_log_info_and_export(tmp_path, capsys):
    info = logtools.file_info(OLD)
    assert info["clean"] and info["messages"] == EXPECT["sent"] + 1 and info["robots"] == ["r1", "r2"]
    out = tmp_path / "out.mcap"
    assert logtools.main(["export", str(OLD), str(out)]) == 0
    assert f"exported {EXPECT['sent'] + 1} messages" in capsys.readouterr().out
    exported = LogSet.of([out])
    assert sum(1 for _ in exported.records()) == EXPECT["sent"] + 1 and exported.reports[0].clean
