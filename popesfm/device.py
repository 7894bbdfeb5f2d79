"""The one place that chooses the torch device: cuda when available, else cpu."""

from __future__ import annotations

import functools
import os


@functools.cache
def get_device(requested: str | None = None) -> str:
    """Return ``"cuda"`` when a GPU is usable (unless ``requested`` / ``POPESFM_DEVICE`` says otherwise), else
    ``"cpu"``."""
    import torch

    req = requested or os.environ.get("POPESFM_DEVICE") or "auto"
    if req == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if req.startswith("cuda") and not torch.cuda.is_available():
        raise RuntimeError(f"device {req!r} requested but CUDA is not available; use --device cpu")
    return req
