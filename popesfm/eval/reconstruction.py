"""Compare a reconstruction's camera poses with ground truth (by image name).

Poses are ``cam_from_world`` (OpenCV axes) on both sides; the GT world frame may differ from the
reconstruction's (prompt frame, arbitrary scale): pairwise metrics (RRA/RTA, mAA) are gauge-free, and the
absolute rotation errors are taken after the Sim(3) alignment of camera centres (Umeyama).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from . import metrics as M

Pose = tuple[np.ndarray, np.ndarray]


def poses_of(rec) -> dict[str, Pose]:
    """``{image name: (R, t)}`` of the registered images of a pycolmap Reconstruction (cam_from_world)."""
    out = {}
    for img in rec.images.values():
        if img.has_pose:
            T = img.cam_from_world()
            out[img.name] = (np.asarray(T.rotation.matrix()), np.asarray(T.translation))
    return out


def evaluate_poses(pred: Mapping[str, Pose], gt: Mapping[str, Pose], thresholds=(5, 15, 30)) -> dict[str, Any]:
    """Registration rate, RRA/RTA@k, mAA@k over all GT pairs, ATE after Sim(3) alignment, and the
    per-view rotation error after aligning the rotations (median / max), in degrees."""
    res: dict[str, Any] = dict(M.rra_rta(pred, gt, thresholds))
    common = sorted(k for k in gt if k in pred)
    res["views"] = len(gt)
    res["registered"] = len(common)
    res["registration_rate"] = len(common) / max(len(gt), 1)
    if len(common) >= 3:
        pc = M.camera_centers([pred[k] for k in common])
        gc = M.camera_centers([gt[k] for k in common])
        try:
            a = M.ate(pc, gc)
            res["ATE_rmse"] = a["rmse"]
            res["ATE_rel"] = a["rmse"] / max(float(np.linalg.norm(gc - gc.mean(0), axis=1).mean()), 1e-12)
            R_align = a["R"]  # gt_world ~ s R pred_world + t  => R_gt_cam_from_world ~ R_pred @ R_align^T
            errs = [M.rotation_error(np.asarray(pred[k][0]) @ R_align.T, np.asarray(gt[k][0])) for k in common]
            res["rot_err_aligned_median"] = float(np.median(errs))
            res["rot_err_aligned_max"] = float(np.max(errs))
            res["rot_err_aligned"] = {k: float(e) for k, e in zip(common, errs)}
        except ValueError:
            pass
    return res
