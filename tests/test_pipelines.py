"""Every benchmark runner in ``pipelines/`` imports and answers ``python -m pipelines.NAME --help`` (no data)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
RUNNERS = sorted(p.stem for p in (ROOT / "pipelines").glob("*.py") if p.stem not in ("__init__", "datasets"))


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
