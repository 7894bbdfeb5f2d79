"""The ``popesfm`` command line: :func:`main` (the click group) and :func:`run` (the console entry)."""

from __future__ import annotations

from .main import main, run

__all__ = ["main", "run"]
