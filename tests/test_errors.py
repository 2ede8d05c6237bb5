"""One error root: every exception class ffcomp defines derives from FfcompError, and keeps the
builtin it was before, so code that catches the builtin still does."""
from __future__ import annotations

import importlib
import inspect

import pytest

import ffcomp
from ffcomp.schemas.errors import FfcompError

# module -> {class: the builtin it also is}
EXPECTED = {
    "ffcomp.schemas.errors": {"MessageError": ValueError},
    "ffcomp.service.errors": {"ConfigError": ValueError, "InputError": ValueError, "StateError": ValueError,
                              "UnavailableError": RuntimeError},
    "ffcomp.service.datalock": {"DirectoryInUse": OSError},
    "ffcomp.service.process": {"ServerNotReady": RuntimeError},
    "ffcomp.service.recording.errors": {"RecordingConfigError": ValueError, "BadRecordError": (ValueError, TypeError),
                                        "LogNotFoundError": FileNotFoundError, "LogFormatError": ValueError},
    "ffcomp.clients.errors": {"ClientConfigError": ValueError, "ServerUnavailable": ConnectionError,
                              "AdminError": RuntimeError},
}


@pytest.mark.parametrize("module", sorted(EXPECTED))
def test_every_error_class_has_the_one_root_and_its_builtin(module: str) -> None:
    mod = importlib.import_module(module)
    defined = {name: cls for name, cls in inspect.getmembers(mod, inspect.isclass)
               if issubclass(cls, BaseException) and cls.__module__ == module}
    assert set(EXPECTED[module]) <= set(defined)
    for name, cls in defined.items():
        assert issubclass(cls, FfcompError), f"{module}.{name} does not derive from FfcompError"
    for name, builtin in EXPECTED[module].items():
        assert issubclass(defined[name], builtin), f"{module}.{name} is no longer a {builtin}"


def test_the_root_is_the_same_class_everywhere() -> None:
    from ffcomp.service.errors import FfcompError as from_service

    assert ffcomp.FfcompError is FfcompError is from_service


def test_a_raised_recording_error_is_caught_as_the_root_and_as_the_builtin(tmp_path) -> None:
    from ffcomp.service.recording import McapRecorder
    from ffcomp.service.recording.layout import log_files

    with pytest.raises(FfcompError):
        McapRecorder(tmp_path, flush_interval=0)
    with pytest.raises(FileNotFoundError):
        log_files([tmp_path / "missing"])
    rec = McapRecorder(tmp_path)
    try:
        with pytest.raises(TypeError):
            rec.record_samples([["r1"]], 1)
        with pytest.raises(ValueError):
            rec.record("sample", None, {}, 1)
    finally:
        rec.close()
