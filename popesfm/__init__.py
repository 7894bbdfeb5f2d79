"""popesfm: promptable object pose estimation (POPE) grown into incremental object-centric SfM.

Public API (imports stay light: no model is loaded at import time)::

    from popesfm import estimate_pose, reconstruct, load_models
"""
from __future__ import annotations

__version__ = "0.1.0"

__all__ = ["__version__"]
