"""The direction of imports (DESIGN §3): no cycle between modules, recording/ a leaf under the
service (it imports the schemas and the field's libraries, nothing else of ours), and of mcap only
its public modules."""
from __future__ import annotations

import ast
import importlib.util
from pathlib import Path

import pytest

PACKAGES = ("ffcomp.schemas", "ffcomp.service", "ffcomp.clients", "ffcomp.sim", "ffcomp.bench")


def _modules() -> dict[str, Path]:
    """Every module of ours: name -> source file (found through the installed package)."""
    out: dict[str, Path] = {}
    for pkg in PACKAGES:
        spec = importlib.util.find_spec(pkg)
        assert spec is not None and spec.submodule_search_locations, pkg
        root = Path(list(spec.submodule_search_locations)[0])
        for path in root.rglob("*.py"):
            parts = path.relative_to(root).with_suffix("").parts
            name = ".".join((pkg, *parts))
            out[name.removesuffix(".__init__")] = path
    return out


MODULES = _modules()


def _top_level_imports(path: Path, name: str) -> set[str]:
    """Modules imported when ``name`` is imported: module-level statements (not the lazy imports
    inside functions, not ``if TYPE_CHECKING``), each as its full dotted name."""
    tree = ast.parse(path.read_text(), str(path))
    found: set[str] = set()
    is_pkg = path.name == "__init__.py"

    def visit(body: list[ast.stmt]) -> None:
        for node in body:
            if isinstance(node, ast.Import):
                found.update(a.name for a in node.names)
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    head = name.split(".")[: len(name.split(".")) - node.level + (1 if is_pkg else 0)]
                    base = ".".join([*head, base]) if base else ".".join(head)
                found.add(base)
                found.update(f"{base}.{a.name}" for a in node.names)
            elif isinstance(node, ast.If) and not (isinstance(node.test, ast.Name) and node.test.id == "TYPE_CHECKING"):
                visit(node.body)
                visit(node.orelse)
            elif isinstance(node, ast.Try):
                visit(node.body)
                for h in node.handlers:
                    visit(h.body)

    visit(tree.body)
    return found


GRAPH = {name: {m for m in _top_level_imports(path, name) if m in MODULES and m != name}
         for name, path in MODULES.items()}


def test_no_import_cycle_between_modules() -> None:
    state: dict[str, int] = {}  # 1 on the stack, 2 done

    def walk(node: str, stack: list[str]) -> None:
        state[node] = 1
        for nxt in sorted(GRAPH[node]):
            if state.get(nxt) == 1:
                cycle = stack[stack.index(nxt):] + [nxt] if nxt in stack else [node, nxt]
                pytest.fail("import cycle: " + " -> ".join(cycle))
            if nxt not in state:
                walk(nxt, stack + [nxt])
        state[node] = 2

    for name in sorted(GRAPH):
        if name not in state:
            walk(name, [name])


def test_recording_is_a_leaf_of_the_service() -> None:
    """recording/ imports only itself and the schemas of ours; the rest of the service may use it."""
    inside = [m for m in MODULES if m.startswith("ffcomp.service.recording")]
    assert "ffcomp.service.recording.writer" in inside
    for mod in inside:
        ours = {m for m in _top_level_imports(MODULES[mod], mod) if m.startswith("ffcomp")}
        outside = {m for m in ours if not (m.startswith("ffcomp.service.recording") or m == "ffcomp"
                                           or m.startswith("ffcomp.schemas"))}
        assert not outside, f"{mod} imports {sorted(outside)}"


def test_recording_uses_only_mcaps_public_modules() -> None:
    """No mcap.data_stream, opcode or other internals: each import is a public module or a name from one."""
    public = {"mcap", "mcap.reader", "mcap.exceptions", "mcap.records", "mcap.stream_reader", "mcap.writer"}
    for mod in MODULES:
        used = {m for m in _top_level_imports(MODULES[mod], mod) if m.startswith("mcap.")}
        private = {m for m in used if m not in public and m.rsplit(".", 1)[0] not in public}
        assert not private, f"{mod} imports {sorted(private)}"
