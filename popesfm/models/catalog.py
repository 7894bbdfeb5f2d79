"""The catalogue of model backends: what exists, whether its weights are here, and checking a choice.

Each backend module (``segmenters``, ``matchers``, ``describe``) lists its backends with ``available_backends()``;
this module gathers them (for ``popesfm models``) and checks a :class:`popesfm.config.ModelConfig` before
any work, so that a misspelt backend, a device this machine lacks or missing weights are one line before a
run writes anything.
"""

from __future__ import annotations

import importlib
import re

from ..config import ModelConfig
from .weights import MissingWeightsError, update_explicit

KINDS = (("segmenter", "segmenters"), ("matcher", "matchers"), ("descriptor", "describe"))


def backend_rows() -> tuple[list[dict], list[str]]:
    """Rows of every backend module's ``available_backends()`` and notes for modules that are not there."""
    rows, notes = [], []
    for kind, mod in KINDS:
        try:
            module = importlib.import_module(f"popesfm.models.{mod}")
        except ModuleNotFoundError as exc:
            if exc.name != f"popesfm.models.{mod}":
                raise
            notes.append(f"{kind}s: popesfm.models.{mod} is not installed")
            continue
        if not hasattr(module, "available_backends"):
            notes.append(f"{kind}s: popesfm.models.{mod} lists no backends")
            continue
        rows.extend(module.available_backends())
    return rows, notes


def check_device(device: str | None) -> None:
    """Raise ValueError (one line) for a device name torch cannot use here."""
    req = (device or "auto").strip()
    if req in ("auto", "cpu"):
        return
    if not re.fullmatch(r"cuda(:\d+)?", req):
        raise ValueError(f"unknown device {req!r}; choose auto, cpu, cuda or cuda:N")
    import torch

    if not torch.cuda.is_available():
        raise ValueError(f"device {req!r}: CUDA is not available on this machine; use --device cpu (or auto)")
    index = int(req.split(":")[1]) if ":" in req else 0
    if index >= torch.cuda.device_count():
        raise ValueError(f"device {req!r}: this machine has {torch.cuda.device_count()} CUDA device(s)")


def check_models(cfg: ModelConfig) -> None:
    """Check ``cfg``'s backends, device and weights before any work.

    Raises ValueError (unknown backend or device) or :class:`MissingWeightsError` (weights of a chosen
    backend not on this machine, downloads not allowed), each with a one-line message.
    """
    check_device(cfg.device)
    update_explicit(cfg.weights)
    rows, _ = backend_rows()
    by_kind: dict[str, dict[str, dict]] = {}
    for r in rows:
        by_kind.setdefault(r["kind"], {})[r["name"]] = r
    chosen = [("segmenter", cfg.segmenter), ("matcher", cfg.matcher)]
    chosen += [("descriptor", p) for p in str(cfg.descriptor).split("+")]
    for kind, name in chosen:
        known = by_kind.get(kind, {})
        if name not in known:
            raise ValueError(f"unknown {kind} {name!r}; choose one of {', '.join(known)} (see `popesfm models`)")
        row = known[name]
        if not row["available"] and not cfg.allow_download:
            raise MissingWeightsError(f"{kind} {name}: {row['source']}")
