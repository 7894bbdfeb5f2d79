"""Absolute pose (PnP) of one view from 2D–3D correspondences, over pycolmap's LO-RANSAC + refinement.

Conventions: ``points2D`` are COLMAP pixels (top-left corner (0, 0), first pixel centre (0.5, 0.5));
``points3D`` are world coordinates; the returned pose is pycolmap ``cam_from_world``
(``X_cam = R @ X_world + t``, OpenCV axes: x right, y down, z forward).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import pycolmap

__all__ = ["PnPOptions", "PnPResult", "estimate_absolute_pose"]


@dataclass
class PnPOptions:
    """Thresholds of :func:`estimate_absolute_pose`.

    ``max_error_px``: RANSAC inlier threshold (reprojection error, px).  A pose is accepted when it has at
    least ``min_inliers`` inliers and an inlier ratio >= ``min_inlier_ratio``.  ``refine_focal_length`` /
    ``refine_extra_params`` let the non-linear refinement adjust the camera (returned in
    :attr:`PnPResult.camera`; the caller's camera is never modified).  ``estimate_focal_length`` makes the
    minimal solver estimate the focal length too (P4Pf) for views whose intrinsics are unknown.
    """

    max_error_px: float = 8.0
    min_inliers: int = 30
    min_inlier_ratio: float = 0.1
    confidence: float = 0.99999
    min_num_trials: int = 100
    max_num_trials: int = 10000
    refine: bool = True
    refine_focal_length: bool = False
    refine_extra_params: bool = False
    estimate_focal_length: bool = False
    random_seed: int = 0  # >= 0: deterministic RANSAC


@dataclass
class PnPResult:
    """Outcome of a PnP registration.

    ``cam_from_world`` is the pose (pycolmap convention) or None when no pose was found; ``inlier_mask`` is
    over the input correspondences; ``reason`` is empty on success, else says which check failed with its
    numbers (e.g. ``"PnP: 12 inliers < 30"``).  ``camera`` is the (possibly refined) camera used.
    """

    success: bool
    cam_from_world: pycolmap.Rigid3d | None
    inlier_mask: np.ndarray
    num_inliers: int
    reason: str = ""
    num_points: int = 0
    mean_error_px: float = float("nan")  # mean reprojection error of the inliers
    camera: pycolmap.Camera | None = None
    seconds: float = 0.0
    extra: dict = field(default_factory=dict)

    @property
    def inlier_ratio(self) -> float:
        return self.num_inliers / self.num_points if self.num_points else 0.0


def _copy_camera(camera: pycolmap.Camera) -> pycolmap.Camera:
    return pycolmap.Camera(
        model=camera.model, width=camera.width, height=camera.height,
        params=np.asarray(camera.params, dtype=np.float64).copy(), camera_id=camera.camera_id,
    )


def estimate_absolute_pose(
    points2D: np.ndarray,
    points3D: np.ndarray,
    camera: pycolmap.Camera,
    options: PnPOptions | None = None,
) -> PnPResult:
    """Register a view: pose ``cam_from_world`` from (N, 2) pixels and their (N, 3) world points.

    Runs ``pycolmap.estimate_and_refine_absolute_pose`` (P3P / P4Pf LO-RANSAC, then Levenberg–Marquardt
    refinement on the inliers) and applies the acceptance checks of ``options``.  Duplicate 2-D points with
    different 3-D candidates are allowed (RANSAC chooses).
    """
    opt = options or PnPOptions()
    t0 = time.perf_counter()
    p2 = np.asarray(points2D, dtype=np.float64).reshape(-1, 2)
    p3 = np.asarray(points3D, dtype=np.float64).reshape(-1, 3)
    n = len(p2)
    if len(p3) != n:
        raise ValueError(f"estimate_absolute_pose: {n} 2-D points but {len(p3)} 3-D points")
    finite = np.isfinite(p2).all(1) & np.isfinite(p3).all(1)
    cam = _copy_camera(camera)
    fail_mask = np.zeros(n, bool)

    def fail(reason: str, **kw) -> PnPResult:
        return PnPResult(False, kw.pop("pose", None), kw.pop("mask", fail_mask), kw.pop("num_inliers", 0), reason,
                         num_points=n, camera=cam, seconds=time.perf_counter() - t0, **kw)

    n_ok = int(finite.sum())
    need = max(opt.min_inliers, 4 if opt.estimate_focal_length else 3)
    if n_ok < need:
        return fail(f"PnP: {n_ok} correspondences < {need}")

    est = pycolmap.AbsolutePoseEstimationOptions()
    est.estimate_focal_length = bool(opt.estimate_focal_length)
    est.ransac.max_error = float(opt.max_error_px)
    est.ransac.min_inlier_ratio = float(min(opt.min_inlier_ratio, 1.0))
    est.ransac.confidence = float(opt.confidence)
    est.ransac.min_num_trials = int(opt.min_num_trials)
    est.ransac.max_num_trials = int(opt.max_num_trials)
    est.ransac.random_seed = int(opt.random_seed)
    ref = pycolmap.AbsolutePoseRefinementOptions()
    ref.refine_focal_length = bool(opt.refine_focal_length or opt.estimate_focal_length)
    ref.refine_extra_params = bool(opt.refine_extra_params)
    if not opt.refine:
        ref.max_num_iterations = 0
    idx = np.flatnonzero(finite)
    out = pycolmap.estimate_and_refine_absolute_pose(p2[idx], p3[idx], cam, est, ref)
    if out is None:
        return fail(f"PnP: RANSAC found no pose from {n_ok} correspondences (max error {opt.max_error_px:g} px)")
    pose: pycolmap.Rigid3d = out["cam_from_world"]
    mask = np.zeros(n, bool)
    mask[idx] = np.asarray(out["inlier_mask"], dtype=bool)
    k = int(mask.sum())
    m = np.asarray(pose.matrix(), dtype=np.float64)
    xc = p3[mask] @ m[:, :3].T + m[:, 3]
    err = np.linalg.norm(np.asarray(cam.img_from_cam(xc), dtype=np.float64).reshape(-1, 2) - p2[mask], axis=1) if k else np.zeros(0)
    mean_err = float(err.mean()) if k else float("nan")
    if k < opt.min_inliers:
        return fail(f"PnP: {k} inliers < {opt.min_inliers}", pose=pose, mask=mask, num_inliers=k, mean_error_px=mean_err)
    ratio = k / n
    if ratio < opt.min_inlier_ratio:
        return fail(f"PnP: inlier ratio {ratio:.2f} < {opt.min_inlier_ratio:.2f} ({k}/{n})", pose=pose, mask=mask,
                    num_inliers=k, mean_error_px=mean_err)
    return PnPResult(True, pose, mask, k, "", num_points=n, mean_error_px=mean_err, camera=cam,
                     seconds=time.perf_counter() - t0)
