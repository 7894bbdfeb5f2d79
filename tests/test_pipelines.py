"""Every benchmark runner in ``pipelines/`` imports and answers ``python -m pipelines.NAME --help`` (no data),
and every ``popesfm`` name a runner or an example imports (at the top or inside a function) exists."""

from __future__ import annotations

import ast
import importlib
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
RUNNERS = sorted(p.stem for p in (ROOT / "pipelines").glob("*.py") if p.stem not in ("__init__", "datasets"))
SCRIPTS = sorted([*(ROOT / "pipelines").glob("*.py"), *(ROOT / "examples").glob("*.py")])


def test_runners_found():
    assert {"bench_reconstruct", "lmo", "bench_scaling"} <= set(RUNNERS)


@pytest.mark.parametrize("name", RUNNERS)
def test_runner_help(name):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    r = subprocess.run(
        [sys.executable, "-m", f"pipelines.{name}", "--help"],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    assert "usage:" in r.stdout


def popesfm_imports(path: Path) -> list[tuple[str, str]]:
    """(module, name) of every ``from popesfm... import name`` in the file, wherever it stands."""
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.level == 0 and (node.module or "").split(".")[0] == "popesfm":
            found += [(node.module, alias.name) for alias in node.names]
    return found


@pytest.mark.parametrize("path", SCRIPTS, ids=lambda p: f"{p.parent.name}/{p.name}")
def test_popesfm_imports_resolve(path):
    missing = []
    for module, name in popesfm_imports(path):
        mod = importlib.import_module(module)
        if not hasattr(mod, name):
            try:
                importlib.import_module(f"{module}.{name}")
            except ImportError:
                missing.append(f"{module}.{name}")
    assert not missing, f"{path.name} imports names that popesfm no longer has: {', '.join(missing)}"
