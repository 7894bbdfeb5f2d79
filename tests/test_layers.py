"""The package's shape (docs/architecture.md, "Layers"): imports only point down, no import circle (lazy
imports inside functions count too), no module over 600 lines."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "popesfm"

# top to bottom; a module may import its own layer or any layer below it. synthetic/ and eval/ sit beside
# the stack (they may use it; nothing in it uses them).
LAYERS = [
    ["__main__", "cli"],
    ["viewer", "export", "batch"],
    ["sfm"],
    ["detect", "pose"],
    ["geometry"],
    ["models"],
    ["io", "types", "config", "crop", "device", "progress", "__init__"],
]
BESIDE = {"synthetic", "eval"}  # the command line may use them (popesfm demo, popesfm synth)


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _imports(path: Path) -> set[str]:
    """popesfm modules that ``path`` imports (anywhere in it), as dotted names."""
    tree = ast.parse(path.read_text())
    me = _module_name(path)
    package = me if path.name == "__init__.py" else me.rsplit(".", 1)[0]
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.startswith("popesfm")}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            if not mod.startswith("popesfm"):
                continue
            for a in node.names:  # `from . import weights` names a module
                sub = f"{mod}.{a.name}"
                found.add(sub if _exists(sub) else mod)
    return {m for m in found if _exists(m)}


def _exists(mod: str) -> bool:
    p = ROOT.parent / Path(*mod.split("."))
    return p.with_suffix(".py").is_file() or (p / "__init__.py").is_file()


def _graph() -> dict[str, set[str]]:
    return {_module_name(p): _imports(p) for p in ROOT.rglob("*.py")}


def _top(mod: str) -> str:
    parts = mod.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def _layer(top: str) -> int:
    for i, names in enumerate(LAYERS):
        if top in names:
            return i
    raise KeyError(top)


def test_no_import_circle():
    graph = _graph()
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for n in sorted(graph.get(m, ())):
            if n == m or (m.startswith(n + ".") and n not in stack[:-1]):
                continue  # a module importing its own package's __init__ for names defined there
            if state.get(n) == 1:
                cycle = stack[stack.index(n) :] + [n]
                pytest.fail("import circle: " + " -> ".join(cycle))
            if state.get(n) is None:
                visit(n)
        stack.pop()
        state[m] = 2

    for m in sorted(graph):
        if state.get(m) is None:
            visit(m)


def test_imports_only_point_down():
    wrong = []
    for mod, deps in _graph().items():
        top = _top(mod)
        if top in BESIDE:
            continue
        for d in deps:
            dt = _top(d)
            if dt in BESIDE and top != "cli":
                wrong.append(f"{mod} imports {d} (synthetic/ and eval/ are not part of the library's stack)")
            elif dt not in BESIDE and top != "__init__" and _layer(dt) < _layer(top):
                wrong.append(f"{mod} imports {d}, a layer above it")
    assert not wrong, "\n".join(sorted(wrong))


def test_no_module_over_600_lines():
    long = {str(p.relative_to(ROOT)): n for p in ROOT.rglob("*.py") if (n := len(p.read_text().splitlines())) > 600}
    assert not long, long
