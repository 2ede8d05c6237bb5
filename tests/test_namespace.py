"""Everything installs under one namespace: ``ffcomp.*`` imports, the old top-level names do not."""
from __future__ import annotations

import subprocess
import sys
from importlib import metadata

import pytest

SUBPACKAGES = ("schemas", "service", "clients", "sim", "bench")


@pytest.mark.parametrize("name", SUBPACKAGES)
def test_old_top_level_name_is_not_importable(name: str, tmp_path) -> None:
    # A fresh interpreter in an empty folder sees only what is installed, not the work tree.
    code = f"import importlib.util, sys; sys.exit(0 if importlib.util.find_spec({name!r}) is None else 1)"
    assert subprocess.run([sys.executable, "-c", code], cwd=tmp_path).returncode == 0, f"`import {name}` works"


@pytest.mark.parametrize("name", SUBPACKAGES)
def test_subpackage_imports_under_ffcomp(name: str, tmp_path) -> None:
    code = f"import ffcomp.{name}"
    proc = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr


def test_distribution_installs_one_top_level_package() -> None:
    top = (metadata.distribution("ffcomp").read_text("top_level.txt") or "").split()
    assert top in ([], ["ffcomp"]), top  # editable installs may not write top_level.txt


def test_short_client_import() -> None:
    from ffcomp import CompensationClient
    from ffcomp.clients import CompensationClient as Long

    assert CompensationClient is Long
    with pytest.raises(AttributeError):
        _ = __import__("ffcomp").no_such_name
