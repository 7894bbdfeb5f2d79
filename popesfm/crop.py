"""Crops around an object box, with the crop's intrinsics (COLMAP pixel convention)."""

from __future__ import annotations

import cv2
import numpy as np

from .types import Crop


def enlarge_box(box: np.ndarray, factor: float, square: bool = True, min_size: float = 16.0) -> np.ndarray:
    """Box (x0, y0, x1, y1) scaled by ``factor`` about its centre (made square first when ``square``)."""
    x0, y0, x1, y1 = [float(v) for v in box]
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    w, h = max(x1 - x0, min_size), max(y1 - y0, min_size)
    if square:
        w = h = max(w, h)
    w, h = w * factor, h * factor
    return np.array([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2])


def make_crop(
    image: np.ndarray,
    box: np.ndarray,
    K: np.ndarray | None = None,
    size: int | None = 512,
    mask: np.ndarray | None = None,
    enlarge: float = 1.0,
    square: bool = True,
) -> Crop:
    """Crop ``image`` to ``box`` (enlarged by ``enlarge``), resized so its longer side is ``size`` px.

    Pixels outside the image are black. The returned :class:`Crop` carries the crop's intrinsics
    (``K`` shifted by the window's corner and scaled), so crop pixel ``p`` and full pixel ``q`` relate by
    ``p = (q - box[:2]) * scale`` in COLMAP's convention (corners at integers).
    """
    win = enlarge_box(box, enlarge, square=square) if (enlarge != 1.0 or square) else np.asarray(box, float)
    x0, y0, x1, y1 = win
    bw, bh = x1 - x0, y1 - y0
    if size is None:
        out_w, out_h = max(int(round(bw)), 1), max(int(round(bh)), 1)
    else:
        s = size / max(bw, bh)
        out_w, out_h = max(int(round(bw * s)), 1), max(int(round(bh * s)), 1)
    sx, sy = out_w / bw, out_h / bh
    # Affine map full -> crop: p = (q - win0) * s. With OpenCV's warpAffine (pixel centres at integers)
    # the same map holds for centres: (q_cv + .5 - win0) * s - .5.
    A = np.array([[sx, 0, (0.5 - x0) * sx - 0.5], [0, sy, (0.5 - y0) * sy - 0.5]])
    interp = cv2.INTER_AREA if sx < 1 else cv2.INTER_LINEAR
    crop_img = cv2.warpAffine(
        image, A, (out_w, out_h), flags=interp, borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0)
    )
    crop_mask = None
    if mask is not None:
        crop_mask = (
            cv2.warpAffine(
                mask.astype(np.uint8),
                A,
                (out_w, out_h),
                flags=cv2.INTER_NEAREST,
                borderMode=cv2.BORDER_CONSTANT,
                borderValue=0,
            )
            > 0
        )
    Kc = None
    if K is not None:
        K = np.asarray(K, dtype=np.float64)
        Kc = np.array(
            [[K[0, 0] * sx, K[0, 1] * sx, (K[0, 2] - x0) * sx], [0, K[1, 1] * sy, (K[1, 2] - y0) * sy], [0, 0, 1.0]]
        )
    return Crop(image=crop_img, K=Kc, box=np.array([x0, y0, x1, y1]), scale=np.array([sx, sy]), mask=crop_mask)


def mask_box(mask: np.ndarray) -> np.ndarray | None:
    """Tight box (x0, y0, x1, y1) float64 of a mask (non-zero = inside) in COLMAP pixel-corner coordinates:
    the first pixel's top-left corner to one past the last pixel, so a one-pixel mask at (i, j) gives
    (j, i, j + 1, i + 1).

    Empty-mask rule: an empty mask has no box and gives **None**; each caller decides what that means
    (the whole image, a zero box, no view).
    """
    m = np.asarray(mask)
    ys = np.flatnonzero(m.any(axis=1))
    if len(ys) == 0:
        return None
    xs = np.flatnonzero(m.any(axis=0))
    return np.array([xs[0], ys[0], xs[-1] + 1, ys[-1] + 1], dtype=np.float64)
