"""popesfm: promptable object pose estimation (POPE) grown into incremental object-centric SfM.

Public API (imports stay light: nothing heavy and no model is loaded at import time)::

    from popesfm import reconstruct, estimate_pose, load_models

* :func:`reconstruct` -- folder of photos + prompt image -> ``OUT/`` (pycolmap model, report, masks, PLY).
* :func:`estimate_pose` -- two-view promptable pose: ``X_target = R @ X_prompt + t`` (OpenCV axes).
"""

from __future__ import annotations

__version__ = "0.1.0"

_LAZY = {
    "reconstruct": ("popesfm.sfm.pipeline", "reconstruct"),
    "ReconstructConfig": ("popesfm.sfm.config", "ReconstructConfig"),
    "estimate_pose": ("popesfm.pose", "estimate_pose"),
    "load_models": ("popesfm.pose", "load_models"),
    "PoseConfig": ("popesfm.pose", "PoseConfig"),
}

__all__ = ["__version__", *_LAZY]


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        mod, attr = _LAZY[name]
        return getattr(importlib.import_module(mod), attr)
    raise AttributeError(f"module 'popesfm' has no attribute {name!r}")
