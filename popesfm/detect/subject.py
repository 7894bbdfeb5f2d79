"""Choosing the subject of a photo among the detector's candidate masks (``DetectConfig.select="subject"``).

Photos taken of one object (the reconstruction's input) frame it large and near the centre: among the
retrieval's top K, :func:`choose_subject` takes the best :func:`subject_score` (area per distance of the
centroid from the image centre, :func:`centre_distance`) among the masks that do not surround another
candidate (the ground or table around the object).  Measured in docs/benchmarks.md, "Choosing the object
among the proposals".
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["subject_score", "centre_distance", "choose_subject"]


def subject_score(mask: np.ndarray, eps: float = 0.05) -> float:
    """How much a proposal looks like the subject of a photo taken of it: its area (a fraction of the image)
    over the distance of its centroid from the image centre (in image widths / heights) plus ``eps``.

    Photos of one object (the reconstruction's input) frame it large and near the centre; a face of the
    object is smaller than the whole, a distractor or the ground is off-centre.  Used by
    ``DetectConfig.select="subject"`` among the ``top_k`` proposals of the global retrieval (through
    :func:`choose_subject`).
    """
    m = np.asarray(mask, bool)
    if not m.any():
        return 0.0
    return float(m.mean()) / (centre_distance(m) + float(eps))


def centre_distance(mask: np.ndarray) -> float:
    """Distance of the mask's centroid from the image centre, in image widths / heights (1.0 if empty)."""
    m = np.asarray(mask, bool)
    h, w = m.shape
    ys, xs = np.nonzero(m)
    if len(xs) == 0:
        return 1.0
    return float(np.hypot((xs.mean() + 0.5) / w - 0.5, (ys.mean() + 0.5) / h - 0.5))


def _fill_holes(mask: np.ndarray) -> np.ndarray:
    """``mask`` with its holes (background regions not connected to the image border) filled."""
    m = np.asarray(mask, bool)
    _, lab = cv2.connectedComponents((~m).astype(np.uint8), connectivity=4)
    border = np.unique(np.concatenate([lab[0], lab[-1], lab[:, 0], lab[:, -1]]))
    hole = ~m & ~np.isin(lab, border)
    return m | hole


def choose_subject(masks: list[np.ndarray], eps: float = 0.05) -> tuple[int, list[float], list[bool]]:
    """The subject among candidate masks (the retrieval's top K): the best :func:`subject_score` among the
    candidates that do not *surround* another one.  A mask surrounds another when that one lies in its
    holes (>= 90 % of it inside the filled mask, <= 10 % on the mask itself): the ground or table around
    the object, large and centred, is the object's background, not the object.  Not caught: a ground
    whose gap around the object reaches the image border (the object's outline crosses the ground's, as
    for an object standing up into the wall behind it); there the score alone decides.  Masks of any
    dtype (non-zero = inside).  Returns (index into ``masks``, every candidate's score, every candidate's
    "surrounds another" flag)."""
    masks = [np.asarray(m, bool) for m in masks]
    scores = [subject_score(m, eps) for m in masks]
    areas = [float(m.sum()) for m in masks]
    surrounds = [False] * len(masks)
    for a, ma in enumerate(masks):
        filled = None
        for b, mb in enumerate(masks):
            if a == b or areas[b] == 0 or areas[b] >= areas[a]:
                continue
            if float((mb & ma).sum()) > 0.1 * areas[b]:
                continue
            filled = _fill_holes(ma) if filled is None else filled
            if float((mb & filled).sum()) >= 0.9 * areas[b]:
                surrounds[a] = True
                break
    eligible = [i for i in range(len(masks)) if not surrounds[i]] or list(range(len(masks)))
    return max(eligible, key=lambda i: scores[i]), scores, surrounds
