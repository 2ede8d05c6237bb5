"""The scenario example in docs/scenarios.md runs as written, and the learner beats no compensation."""
from __future__ import annotations

import contextlib
import io
import re

from conftest import REPO


def test_scenario_example_runs() -> None:
    text = (REPO / "docs" / "scenarios.md").read_text()
    (code,) = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    assert len(code.strip().splitlines()) <= 35
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        exec(compile(code, "docs/scenarios.md", "exec"), {"__name__": "scenario"})
    rows = dict(line.split(" ", 1) for line in out.getvalue().strip().splitlines())
    assert set(rows) == {"none", "lwpr"}
    last = {k: [float(x) for x in v.split()[-1].split("/")] for k, v in rows.items()}
    assert last["lwpr"][0] < 0.7 * last["none"][0], rows  # xy error cut in the frozen last iteration
