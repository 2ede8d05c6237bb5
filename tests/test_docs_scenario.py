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
    its = {k: [[float(x) for x in cell.split("/")] for cell in v.split()] for k, v in rows.items()}
    assert its["lwpr"][-1][0] < 0.7 * its["none"][-1][0], rows  # xy error cut in the frozen last iteration
    for lw, no in zip(its["lwpr"], its["none"]):  # and no harm on either axis in any iteration
        assert lw[0] <= 1.05 * no[0] and lw[1] <= 1.05 * no[1], rows
