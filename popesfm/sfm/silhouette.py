"""The silhouette check of a pose: how many of the model's points, seen from it, fall on the view's object
mask (:func:`silhouette_agreement`), and the completion of a mask that misses part of the object, prompted
where the pose projects the model (:func:`complete_mask`; ``mapper.complete_masks``).  A completed
silhouette is kept in ``cache/silhouettes/`` for the check only (matching keeps the original mask).

``cam_from_world``: 3x4, pycolmap convention (``X_cam = R X_world + t``); pixels in COLMAP's convention.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from ..io import load_mask, save_mask
from .run import RunState
from .views import View

log = logging.getLogger(__name__)


def _fill_hull(points: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """(H, W) bool: the filled convex hull of integer pixel ``points`` (N, 2) (x, y)."""
    import cv2

    out = np.zeros(shape, np.uint8)
    cv2.fillPoly(out, [cv2.convexHull(np.asarray(points, np.int32).reshape(-1, 1, 2))], 1)
    return out > 0


def _hull(m: np.ndarray) -> np.ndarray:
    """(H, W) bool: the filled convex hull of the (H, W) bool mask ``m``."""
    import cv2

    cs, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    return _fill_hull(np.concatenate(cs), m.shape)


def _dilate_1pct(m: np.ndarray) -> np.ndarray:
    """(H, W) bool ``m`` dilated by 1 % of the image diagonal (at least 2 px): the veto's tolerance."""
    import cv2

    h, w = m.shape
    r = max(2, int(round(0.01 * np.hypot(h, w))))
    return cv2.dilate(m.astype(np.uint8), np.ones((2 * r + 1, 2 * r + 1), np.uint8)) > 0


def project_model(run: RunState, cam_from_world: np.ndarray, camera) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (COLMAP convention) of the model's points in front of the camera, and the in-front flags.
    ``cam_from_world``: 3x4, pycolmap convention (X_cam = R X_world + t)."""
    xyz = np.array([p.xyz for p in run.rec.points3D.values()]).reshape(-1, 3)
    T = np.asarray(cam_from_world, float)
    pc = xyz @ T[:, :3].T + T[:, 3]
    front = pc[:, 2] > 1e-9
    uv = camera.img_from_cam(pc[front]) if np.any(front) else np.zeros((0, 2))
    return np.asarray(uv, float).reshape(-1, 2), front


def silhouette_file(run: RunState, v: View) -> Path:
    """``cache/silhouettes/NAME.png``: ``v``'s completed silhouette (when a pose completed its mask)."""
    return run.layout.cache / "silhouettes" / f"{v.name}.png"


def silhouette_mask(run: RunState, v: View) -> np.ndarray | None:
    """The view's object mask for the veto: its completed silhouette when one was made, else its mask."""
    if getattr(run, "layout", None) is not None:
        f = silhouette_file(run, v)
        if f.is_file():
            return load_mask(f)
    return v.load_mask()


def complete_mask(run: RunState, v: View, cam_from_world: np.ndarray, camera, min_agreement: float) -> dict | None:
    """Try to complete ``v``'s mask with SAM where the pose says the object is (see
    ``MapperConfig.complete_masks``).  Returns the numbers of an adopted completion (the silhouette is then
    saved for the veto) or None.  ``cam_from_world``: 3x4, pycolmap convention."""
    import cv2

    old = silhouette_mask(run, v)
    if old is None or not old.any():
        return None
    projected = project_model(run, cam_from_world, camera)
    uv, front = projected
    h, w = old.shape
    ok = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    if ok.sum() < 30:
        return None
    uv = uv[ok]
    # 1. the old mask must lie inside the hull of the projected points: the pose puts the object where the
    #    mask saw (part of) it, only larger
    proj = _fill_hull(np.floor(uv), (h, w))
    old_area = float(old.sum())
    inside_old = float((old & _dilate_1pct(proj)).sum()) / old_area
    if inside_old < 0.9:
        return None
    # 2. SAM: the box of the projected points and a point deep inside the old mask
    lo, hi = np.percentile(uv, 2, axis=0), np.percentile(uv, 98, axis=0)
    box = np.array([lo[0], lo[1], hi[0], hi[1]])
    dist = cv2.distanceTransform(old.astype(np.uint8), cv2.DIST_L2, 5)
    yx = np.unravel_index(int(np.argmax(dist)), dist.shape)
    seed = np.array([[yx[1] + 0.5, yx[0] + 0.5]])
    try:
        seg = run.model("models").segmenter
        new = seg.segment(v.load(), points=seed, box=box, multimask=False).mask
    except Exception as exc:  # completion is an extra check: it must never break the run
        log.debug("mask completion of %s: %s", v.name, exc)
        return None
    # 3. the new mask holds the old one and matches the projected points' hull
    if float((new & old).sum()) < 0.8 * old_area or new.sum() <= 1.05 * old_area:
        return None
    iou = float((new & proj).sum()) / max(float((new | proj).sum()), 1.0)
    if iou < 0.5:
        return None
    agree = silhouette_agreement(run, v, cam_from_world, camera, mask=new, projected=projected)
    info = {
        "area_before": int(old_area),
        "area_after": int(new.sum()),
        "iou_with_projection": round(iou, 3),
        "agreement_after": round(agree, 4),
    }
    if not (np.isfinite(agree) and agree >= min_agreement):
        return None
    f = silhouette_file(run, v)
    f.parent.mkdir(parents=True, exist_ok=True)
    save_mask(f, new)
    return info


def silhouette_agreement(
    run: RunState,
    v: View,
    cam_from_world: np.ndarray,
    camera,
    mask: np.ndarray | None = None,
    projected: tuple | None = None,
) -> float:
    """Fraction of the model's 3-D points that, seen from ``cam_from_world``, lie in front of the camera and
    project inside the convex hull of ``v``'s object mask, dilated by 1 % of the image diagonal, among those
    that project into the image or lie behind the camera (nan without a mask or points).

    The model's points are on the object (matching is restricted to the masks), so from a right pose they
    all fall on the object's silhouette; a pose PnP found from a repeated or mirror-symmetric structure
    (lego seen from the back matched to its front) puts part of them off it.  The convex hull, not the
    mask itself, so that points hidden by an occluder in this view (cut out of its mask) still count as on
    the object.  ``mask``: use this (H, W) bool mask instead of the view's silhouette; ``projected``: the
    model's projection from this pose when already computed (:func:`project_model`'s result)."""
    if run.cfg.mapper.use_background or run.rec.num_points3D() == 0:
        return float("nan")
    m = silhouette_mask(run, v) if mask is None else mask
    if m is None or not m.any():
        return float("nan")
    uv, front = project_model(run, cam_from_world, camera) if projected is None else projected
    if not np.any(front):
        return 0.0
    h, w = m.shape
    dil = _dilate_1pct(_hull(m))
    u, vv = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
    ok = (u >= 0) & (u < w) & (vv >= 0) & (vv < h)
    inside = int(np.sum(dil[vv[ok], u[ok]]))
    # points beyond the image border (an object larger than the frame) tell nothing; behind the camera: off
    return inside / max(int(np.sum(ok)) + int(np.sum(~front)), 1)
