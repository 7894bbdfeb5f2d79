"""CUDA out of memory in a model: retry at a smaller input size, then on the CPU, with a warning.

A full GPU (another process, a large image) should slow a run down, never end it. Every backend routes its
forward pass through :func:`with_oom_fallback`: on ``torch.cuda.OutOfMemoryError`` the cached GPU memory is
released, the call is retried once with the backend's smaller setting (``shrink``), and if that runs out of
memory too the backend moves to the CPU for good (``to_cpu``) and the call is retried there. Each step logs
one warning on the ``popesfm`` logger (the CLI prints it as ``popesfm: warning: ...``).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import TypeVar

log = logging.getLogger("popesfm.models")
T = TypeVar("T")


def is_cuda_oom(exc: BaseException) -> bool:
    """True for torch's CUDA out-of-memory error (also in the older RuntimeError form)."""
    try:
        import torch

        if isinstance(exc, torch.cuda.OutOfMemoryError):
            return True
    except (ImportError, AttributeError):  # pragma: no cover - torch without cuda stubs
        pass
    return isinstance(exc, RuntimeError) and "CUDA out of memory" in str(exc)


def _free() -> None:
    try:
        import gc

        import torch

        gc.collect()
        if torch.cuda.is_available():
            torch.cuda.empty_cache()
    except Exception:  # pragma: no cover - freeing memory must never fail a run
        pass


def with_oom_fallback(
    what: str, attempt: Callable[[], T], shrink: Callable[[], str | None] | None, to_cpu: Callable[[], None]
) -> T:
    """``attempt()``; on CUDA OOM retry after ``shrink()`` (returns what it changed, e.g. ``"512 px"``, or None
    when it cannot shrink), then after ``to_cpu()``. Other exceptions, and an OOM after the move, propagate."""
    try:
        return attempt()
    except Exception as exc:  # noqa: BLE001 - filtered just below
        if not is_cuda_oom(exc):
            raise
    _free()  # outside the except block: the failed frames (and their GPU tensors) are gone
    desc = shrink() if shrink is not None else None
    if desc:
        log.warning("CUDA out of memory in %s; retrying at %s", what, desc)
        try:
            return attempt()
        except Exception as exc:  # noqa: BLE001
            if not is_cuda_oom(exc):
                raise
        _free()
    log.warning("CUDA out of memory in %s; continuing on the CPU (slower)", what)
    to_cpu()
    return attempt()
