"""Cheap geometric verification of a match set: the inliers of one fundamental matrix.

Used to score matches (the matchers' in-plane rotation search, the detector's re-rank criterion, the
mapper's choice of a pair's rotation); it knows nothing of cameras, so it sits in models/, below
:mod:`popesfm.geometry` and everything that verifies matches.
"""

from __future__ import annotations

import numpy as np


def fundamental_inliers(kpts0: np.ndarray, kpts1: np.ndarray, max_error: float = 4.0, max_iters: int = 2000) -> int:
    """Correspondences consistent with one fundamental matrix (OpenCV MAGSAC++, ``max_error`` px, seeded so
    that a rerun gives the same count); 0 for fewer than 8."""
    import cv2

    if len(kpts0) < 8:
        return 0
    cv2.setRNGSeed(0)
    try:
        _F, inl = cv2.findFundamentalMat(
            np.asarray(kpts0, np.float64).reshape(-1, 2),
            np.asarray(kpts1, np.float64).reshape(-1, 2),
            cv2.USAC_MAGSAC,
            float(max_error),
            0.999,
            int(max_iters),
        )
    except cv2.error:
        return 0
    return 0 if inl is None else int(inl.sum())
