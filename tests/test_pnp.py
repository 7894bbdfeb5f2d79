"""Absolute pose (popesfm.geometry.pnp) on synthetic 2D–3D correspondences."""
from __future__ import annotations

import numpy as np
import pycolmap

from popesfm.geometry.pnp import PnPOptions, estimate_absolute_pose


def _camera(f: float = 600.0) -> pycolmap.Camera:
    return pycolmap.Camera(model="SIMPLE_RADIAL", width=640, height=480, params=[f, 320.0, 240.0, -0.02], camera_id=1)


def _scene(rng, n=300, outlier_frac=0.3, noise=0.3):
    """World points in front of a camera with pose cam_from_world, their noisy pixels, and outliers."""
    cam = _camera()
    gt = pycolmap.Rigid3d(pycolmap.Rotation3d(np.array([0.3, -0.5, 0.2])), np.array([0.4, -0.2, 1.0]))
    xc = np.column_stack([rng.uniform(-1.5, 1.5, n), rng.uniform(-1.1, 1.1, n), rng.uniform(3.0, 6.0, n)])
    m = gt.matrix()
    xw = (xc - m[:, 3]) @ m[:, :3]  # X_world = R^T (X_cam - t)
    uv = np.asarray(cam.img_from_cam(xc)) + rng.normal(scale=noise, size=(n, 2))
    k = int(outlier_frac * n)
    out = rng.choice(n, k, replace=False)
    uv[out] = rng.uniform([0, 0], [640, 480], (k, 2))
    return cam, gt, uv, xw, out


def _errors(pose: pycolmap.Rigid3d, gt: pycolmap.Rigid3d) -> tuple[float, float]:
    rot = np.degrees(pose.rotation.angle_to(gt.rotation))
    centre = lambda p: -p.rotation.matrix().T @ p.translation  # noqa: E731
    return rot, float(np.linalg.norm(centre(pose) - centre(gt)))


def test_pose_with_outliers_is_accurate():
    rng = np.random.default_rng(0)
    cam, gt, uv, xw, out = _scene(rng)
    res = estimate_absolute_pose(uv, xw, cam)
    assert res.success, res.reason
    assert res.reason == ""
    rot, dc = _errors(res.cam_from_world, gt)
    assert rot < 0.1
    assert dc < 0.01  # scene depth 3-6 units
    inl = np.ones(len(uv), bool)
    inl[out] = False
    assert res.num_inliers >= 0.98 * inl.sum()
    assert not res.inlier_mask[out].any() or res.inlier_mask[out].mean() < 0.05  # random outliers rejected
    assert res.mean_error_px < 1.0
    # deterministic with the default seed
    again = estimate_absolute_pose(uv, xw, cam)
    np.testing.assert_allclose(again.cam_from_world.matrix(), res.cam_from_world.matrix())


def test_failure_reasons_are_precise():
    rng = np.random.default_rng(1)
    cam, gt, uv, xw, _ = _scene(rng, n=300, outlier_frac=0.0)
    few = estimate_absolute_pose(uv[:12], xw[:12], cam)
    assert not few.success and few.cam_from_world is None
    assert few.reason == "PnP: 12 correspondences < 30"
    # 20 good correspondences drowned in 60 outliers: a pose may be found, but with too few inliers
    bad = np.concatenate([uv[:20], rng.uniform([0, 0], [640, 480], (60, 2))])
    res = estimate_absolute_pose(bad, xw[:80], cam, PnPOptions(min_inliers=30))
    assert not res.success
    assert res.num_inliers < 30
    assert res.reason.startswith("PnP: ")
    assert res.reason == f"PnP: {res.num_inliers} inliers < 30" or "found no pose" in res.reason
    # the inlier-ratio check
    ok = estimate_absolute_pose(bad, xw[:80], cam, PnPOptions(min_inliers=10, min_inlier_ratio=0.5))
    assert not ok.success and ok.reason.startswith("PnP: inlier ratio")


def test_focal_refinement_returns_a_new_camera():
    rng = np.random.default_rng(2)
    cam_true, gt, uv, xw, _ = _scene(rng, outlier_frac=0.1)
    wrong = _camera(f=640.0)  # 6.7 % off
    res = estimate_absolute_pose(uv, xw, wrong, PnPOptions(refine_focal_length=True))
    assert res.success, res.reason
    assert abs(res.camera.params[0] - 600.0) < 3.0
    assert wrong.params[0] == 640.0  # the caller's camera is untouched
    fixed = estimate_absolute_pose(uv, xw, wrong)
    assert _errors(res.cam_from_world, gt)[0] < _errors(fixed.cam_from_world, gt)[0]
