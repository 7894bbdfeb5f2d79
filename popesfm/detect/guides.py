"""Where the prompted object is likely to be in a target image: point prompts for the segmenter.

The detector (:class:`popesfm.detect.Detector`, ``proposals="guided"``) prompts SAM at these points instead of
its automatic grid: :func:`colour_peaks` (peaks of the back-projection of the prompt's colour histogram) and
:func:`clusters` (dense clusters of the prompt's matches against the whole target frame); :func:`peaks` finds
the local maxima of a 2-D score map (also of the SAM-feature similarity guide).  Points are in COLMAP pixel
coordinates of the target.
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["clusters", "peaks", "colour_peaks"]


def clusters(pts: np.ndarray, weights: np.ndarray, radius: float, max_n: int) -> np.ndarray:
    """Greedy density clusters: repeatedly take the point with the largest weighted neighbour count
    within ``radius``; return up to ``max_n`` such points (members of the densest clusters first)."""
    if len(pts) == 0:
        return np.zeros((0, 2))
    d2 = ((pts[:, None, :] - pts[None, :, :]) ** 2).sum(-1)
    near = d2 <= radius**2
    alive = np.ones(len(pts), bool)
    out: list[np.ndarray] = []
    while alive.any() and len(out) < max_n:
        dens = (near[:, alive] * weights[alive][None]).sum(1)
        dens[~alive] = -1
        i = int(np.argmax(dens))
        if dens[i] <= 0:
            break
        members = near[i] & alive
        # the member closest to the weighted mean (a point on the object, not between parts)
        c = (pts[members] * weights[members, None]).sum(0) / max(weights[members].sum(), 1e-9)
        j = np.flatnonzero(members)[np.argmin(((pts[members] - c) ** 2).sum(1))]
        out.append(pts[j])
        alive &= ~(d2[i] <= (2 * radius) ** 2)
    return np.asarray(out).reshape(-1, 2)


def peaks(heat: np.ndarray, max_n: int, min_dist: int = 2) -> list[tuple[int, int, float]]:
    """Local maxima (row, col, value) of a 2-D map, best first, at least ``min_dist`` cells apart."""
    h = heat.copy()
    out = []
    for _ in range(max_n):
        i = int(np.argmax(h))
        r, c = divmod(i, h.shape[1])
        v = float(h[r, c])
        if not np.isfinite(v) or v <= -1e8:
            break
        out.append((r, c, v))
        h[max(0, r - min_dist) : r + min_dist + 1, max(0, c - min_dist) : c + min_dist + 1] = -1e9
    return out


def colour_peaks(
    prompt: np.ndarray, mask: np.ndarray | None, target: np.ndarray, max_n: int, spread: bool = False
) -> np.ndarray:
    """Peaks (COLMAP points) of the back-projection of the prompt object's hue/saturation histogram.

    Each bin's value is the likelihood ratio between the prompt's object pixels and the whole target
    (colours common in the target count little), capped at its 95th percentile; the back-projection is
    blurred at 1/40 of the target's longer side and its ``max_n`` best maxima taken at least 24 px apart;
    with ``spread``, up to ``max_n`` more at least a tenth of that side apart, those not already near one
    (a large uniform region of one prompt colour, such as a base plate, otherwise takes every peak and SAM
    gets no point on the object's other colours).
    """
    hp = cv2.cvtColor(prompt, cv2.COLOR_RGB2HSV)
    ht = cv2.cvtColor(target, cv2.COLOR_RGB2HSV)
    m = None if mask is None else mask.astype(np.uint8)
    bins, ranges = [30, 16], [0, 180, 0, 256]
    fg = cv2.calcHist([hp], [0, 1], m, bins, ranges)
    bg = cv2.calcHist([ht], [0, 1], None, bins, ranges)
    ratio = (fg / max(float(fg.sum()), 1.0)) / (bg / max(float(bg.sum()), 1.0) + 1e-6)
    if not (fg > 0).any():
        return np.zeros((0, 2))
    ratio = np.minimum(ratio, np.percentile(ratio[fg > 0], 95))
    ratio = (ratio / max(float(ratio.max()), 1e-12) * 255).astype(np.float32)
    bp: np.ndarray = cv2.calcBackProject([ht], [0, 1], ratio, ranges, 1).astype(np.float32)
    s = max(target.shape[:2]) / 40.0
    k = int(2 * s) | 1
    bp = cv2.GaussianBlur(bp, (k, k), s)
    cell = 8
    small = cv2.resize(bp, (max(1, bp.shape[1] // cell), max(1, bp.shape[0] // cell)), interpolation=cv2.INTER_AREA)
    pk = peaks(small, max_n, min_dist=3)
    wide = max(3, int(round(max(target.shape[:2]) / (10 * cell))))
    if spread and wide > 3:
        pk += [
            q
            for q in peaks(small, max_n, min_dist=wide)
            if all(max(abs(q[0] - r), abs(q[1] - c)) > 3 for r, c, _ in pk)
        ]
    sx, sy = bp.shape[1] / small.shape[1], bp.shape[0] / small.shape[0]
    return np.array([[(c + 0.5) * sx, (r + 0.5) * sy] for r, c, v in pk if v > 0]).reshape(-1, 2)
