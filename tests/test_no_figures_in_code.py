"""Measured timings do not live in comments or docstrings (they go stale as the code and the
machine change): docs/measurements.md holds the ones behind design choices, the benchmarks print
the current ones. Flagged: a time (µs, us, ms) next to a word of measuring or costing, or an
approximate time ("~5 us")."""
from __future__ import annotations

import ast
import io
import re
import tokenize
from pathlib import Path

import pytest

from conftest import REPO

ROOTS = ("ffcomp", "schemas", "service", "clients", "sim", "bench")
TIME = r"\d[\d.,]*(?:\s?[-–]\s?\d[\d.,]*)?\s?(?:µs|us|ms)\b"
FLAGGED = re.compile(rf"(?:[~≈]\s?{TIME})|(?:(?:measured|costs?|took|faster|slower)\b[^.;]{{0,60}}{TIME})", re.I)


def _texts(path: Path) -> list[tuple[int, str]]:
    src = path.read_text()
    out = [(t.start[0], t.string) for t in tokenize.generate_tokens(io.StringIO(src).readline)
           if t.type == tokenize.COMMENT]
    for node in ast.walk(ast.parse(src)):
        if isinstance(node, (ast.Module, ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            doc = ast.get_docstring(node, clean=False)
            if doc:
                out += [(node.body[0].lineno + i, line) for i, line in enumerate(doc.splitlines())]
    return out


FILES = sorted(p for root in ROOTS for p in (REPO / root).rglob("*.py"))


@pytest.mark.parametrize("path", FILES, ids=[str(p.relative_to(REPO)) for p in FILES])
def test_no_measured_timings_in_comments_or_docstrings(path: Path) -> None:
    found = [f"{path.relative_to(REPO)}:{line}: {text.strip()}" for line, text in _texts(path) if FLAGGED.search(text)]
    assert not found, "measured figures belong in docs/measurements.md or a benchmark's output:\n" + "\n".join(found)
