"""Two-view relative pose (popesfm.geometry.twoview) on exact synthetic correspondences."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from popesfm.geometry.epipolar import sampson_error, triangulate
from popesfm.geometry.rotations import rotation_difference_deg
from popesfm.geometry.twoview import TwoViewConfig, relative_pose, scale_from_box

K0 = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
K1 = np.array([[620.0, 0, 330], [0, 610, 250], [0, 0, 1]])


def _project(K, X):
    x = X @ K.T
    return x[:, :2] / x[:, 2:3]


def _scene(rng, rot_deg, t, n=300, noise=0.0, outliers=0.0, depth=5.0, spread=1.0, axis=(0.3, 1.0, 0.1)):
    X = rng.uniform(-spread, spread, (n, 3)) + [0, 0, depth]
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    R = Rotation.from_rotvec(np.radians(rot_deg) * axis).as_matrix()
    t = np.asarray(t, float)
    p0 = _project(K0, X) + rng.normal(0, noise, (n, 2))
    p1 = _project(K1, X @ R.T + t) + rng.normal(0, noise, (n, 2))
    k = int(outliers * n)
    p1[:k] = rng.uniform([0, 0], [640, 480], (k, 2))
    return p0, p1, R, t


def _terr(t_est, t):
    c = abs(float(t_est @ t)) / (np.linalg.norm(t_est) * np.linalg.norm(t))
    return float(np.degrees(np.arccos(np.clip(c, -1, 1))))


@pytest.mark.parametrize("estimator", ["pycolmap", "magsac"])
def test_exact_geometry(estimator):
    rng = np.random.default_rng(0)
    p0, p1, R, t = _scene(rng, 20, [-1.5, 0.1, 0.3])
    res = relative_pose(p0, p1, K0, K1, TwoViewConfig(estimator=estimator))
    assert res.ok, res.reason
    assert res.model == "essential"
    assert rotation_difference_deg(res.R, R) < 0.05
    assert _terr(res.t, t) < 0.1
    assert res.t @ t > 0  # sign fixed by the cheirality check
    assert abs(np.linalg.norm(res.t) - 1) < 1e-9
    assert res.num_inliers >= 295


@pytest.mark.parametrize("estimator", ["pycolmap", "magsac"])
def test_noise_and_outliers(estimator):
    rng = np.random.default_rng(1)
    p0, p1, R, t = _scene(rng, 15, [1.0, -0.2, 0.2], noise=0.5, outliers=0.3)
    res = relative_pose(p0, p1, K0, K1, TwoViewConfig(estimator=estimator))
    assert res.ok, res.reason
    assert rotation_difference_deg(res.R, R) < 1.0
    assert _terr(res.t, t) < 3.0
    # the outliers (first 30 %) are rejected, the inliers kept
    assert res.inlier_mask[:90].mean() < 0.1
    assert res.inlier_mask[90:].mean() > 0.9
    assert np.isfinite(res.rot_sigma_deg) and res.rot_sigma_deg < 2.0


def test_pure_rotation_uses_rotation_model():
    rng = np.random.default_rng(2)
    p0, p1, R, _ = _scene(rng, 6, [0, 0, 0], noise=0.3, outliers=0.2)
    res = relative_pose(p0, p1, K0, K1)
    assert res.ok, res.reason
    assert res.model == "rotation"
    assert np.allclose(res.t, 0)
    assert rotation_difference_deg(res.R, R) < 0.3
    assert res.tri_angle_deg < 1.0 or res.support["rotation"] >= 0.9 * res.support["essential"]


def test_too_few_matches_and_inliers():
    rng = np.random.default_rng(3)
    p0, p1, _, _ = _scene(rng, 10, [1, 0, 0], n=8)
    res = relative_pose(p0, p1, K0, K1)
    assert not res.ok and "too few matches" in res.reason
    assert res.inlier_mask.shape == (8,)
    # enough matches, but nearly all random: a calibrated failure, not a pose
    p0, p1, _, _ = _scene(rng, 10, [1, 0, 0], n=100, outliers=0.95)
    res = relative_pose(p0, p1, K0, K1, TwoViewConfig(min_inliers=30))
    assert not res.ok
    assert "inliers" in res.reason
    # empty input
    res = relative_pose(np.zeros((0, 2)), np.zeros((0, 2)), K0, K1)
    assert not res.ok


def test_mismatched_lengths_raise():
    with pytest.raises(ValueError):
        relative_pose(np.zeros((10, 2)), np.zeros((9, 2)), K0, K1)


def test_triangulate_and_sampson():
    rng = np.random.default_rng(4)
    X = rng.uniform(-1, 1, (50, 3)) + [0, 0, 6]
    R = Rotation.from_euler("y", 12, degrees=True).as_matrix()
    t = np.array([-1.0, 0.0, 0.1])
    p0, p1 = _project(K0, X), _project(K1, X @ R.T + t)
    X0, ang, valid = triangulate(p0, p1, K0, K1, R, t)
    assert valid.all()
    assert np.abs(X0 - X).max() < 1e-6
    assert (ang > 5).all()
    assert sampson_error(p0, p1, K0, K1, R, t).max() < 1e-6
    # the rotation-only residual of a translated pair is large
    assert sampson_error(p0, p1, K0, K1, R, np.zeros(3)).mean() > 5


def test_scale_from_box():
    # object centre 2 m in front of camera 0; camera 1 translated; boxes from the projected object size
    R = Rotation.from_euler("y", 10, degrees=True).as_matrix()
    t_true = np.array([0.3, 0.0, 0.2])
    c0 = np.array([0.0, 0.0, 2.0])
    c1 = R @ c0 + t_true
    size = 0.2

    def box(K, c):
        u = K @ (c / c[2])
        half = 0.5 * K[0, 0] * size / c[2]
        return np.array([u[0] - half, u[1] - half, u[0] + half, u[1] + half])

    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    tm, info = scale_from_box(R, t_true / np.linalg.norm(t_true), K, box(K, c0), K, box(K, c1), object_size=size)
    assert np.allclose(tm, t_true, atol=1e-6)
    assert info["residual"] < 1e-6
    # with the known prompt centre instead of the size
    tm2, _ = scale_from_box(R, t_true / np.linalg.norm(t_true), K, box(K, c0), K, box(K, c1), center0=c0)
    assert np.allclose(tm2, t_true, atol=1e-6)
    with pytest.raises(ValueError):
        scale_from_box(R, t_true, K, box(K, c0), K, box(K, c1))


def test_degenerate_inputs_never_raise():
    rng = np.random.default_rng(5)
    p0, p1, R, _ = _scene(rng, 15, [1.0, 0, 0.2], n=60)
    p0[:5] = np.nan  # non-finite correspondences are ignored, the mask still covers all of them
    res = relative_pose(p0, p1, K0, K1)
    assert res.ok and res.inlier_mask.shape == (60,) and not res.inlier_mask[:5].any()
    assert rotation_difference_deg(res.R, R) < 0.5
    # all points identical, or all on one line: a failed status, no exception
    same = np.tile([[320.0, 240.0]], (30, 1))
    assert relative_pose(same, same, K0, K1).status in ("ok", "failed")
    line = np.c_[np.linspace(0, 600, 40), np.full(40, 200.0)]
    r = relative_pose(line, line + [5, 0], K0, K1)
    assert r.status in ("ok", "failed")
    with pytest.raises(ValueError):
        relative_pose(p0, p1, K0, K1, TwoViewConfig(estimator="nope"))


def test_bootstrap_spread_flags_unstable_poses():
    rng = np.random.default_rng(6)
    p0, p1, R, t = _scene(rng, 15, [1.0, -0.2, 0.2], noise=0.5, outliers=0.2)
    cfg = TwoViewConfig(bootstrap=6, max_rot_spread_deg=5.0)
    res = relative_pose(p0, p1, K0, K1, cfg)
    assert res.ok, res.reason
    assert res.rot_spread_deg is not None and res.rot_spread_deg < 0.5
    assert rotation_difference_deg(res.R, R) < 1.0
    # pure noise: whatever RANSAC finds changes from subset to subset
    q0 = rng.uniform([0, 0], [640, 480], (120, 2))
    q1 = rng.uniform([0, 0], [640, 480], (120, 2))
    res = relative_pose(q0, q1, K0, K1, TwoViewConfig(bootstrap=6, max_rot_spread_deg=5.0, min_inliers=0))
    assert not res.ok
    assert "unstable" in res.reason and res.rot_spread_deg > 5.0
