"""GTSAM bundle adjustment (popesfm.geometry.bundle) and observation access (popesfm.geometry.observations)."""

from __future__ import annotations

import numpy as np
import pycolmap
import pytest

from popesfm.geometry.bundle import (
    BundleConfig,
    bundle_adjust,
    covisible_images,
    pose3_from_rigid3d,
    rigid3d_from_pose3,
)
from popesfm.geometry.observations import gather_observations, observation_errors
from popesfm.synthetic import make_synthetic_problem


def _rot_err_deg(a: pycolmap.Rigid3d, b: pycolmap.Rigid3d) -> float:
    return float(np.degrees(a.rotation.angle_to(b.rotation)))


def _poses(rec):
    return {i: np.asarray(rec.image(i).cam_from_world().matrix()).copy() for i in rec.reg_image_ids()}


# ------------------------------------------------------------------------------------------ conventions


@pytest.mark.parametrize("model", ["SIMPLE_RADIAL", "OPENCV", "PINHOLE"])
def test_gtsam_projection_matches_pycolmap(model):
    import gtsam

    from popesfm.geometry.bundle import _fixed_calibration

    prob = make_synthetic_problem(num_images=3, num_points=50, camera_model=model, distortion=-0.05, seed=3)
    rec = prob.gt
    img = rec.image(2)
    pose = pose3_from_rigid3d(img.cam_from_world())
    back = rigid3d_from_pose3(pose)
    np.testing.assert_allclose(back.matrix(), img.cam_from_world().matrix(), atol=1e-12)
    cal, _ = _fixed_calibration(rec.camera(1))
    cam_cls = gtsam.PinholeCameraCal3DS2 if isinstance(cal, gtsam.Cal3DS2) else gtsam.PinholeCameraCal3_S2
    cam = cam_cls(pose, cal)
    for p2d in img.get_observation_points2D()[:20]:
        xyz = rec.points3D[p2d.point3D_id].xyz
        np.testing.assert_allclose(cam.project(xyz), img.project_point(xyz), atol=1e-9)


# ------------------------------------------------------------------------------------------ global BA


def test_global_ba_reaches_noise_level_recovers_poses_and_keeps_the_gauge():
    prob = make_synthetic_problem(num_images=10, num_points=500, noise_px=0.5, outlier_fraction=0.03, seed=0)
    rec = prob.rec
    before = _poses(rec)
    rep = bundle_adjust(rec, fixed_image_ids=[1])
    assert rep.initial_rmse > 10 and rep.final_rmse < rep.initial_rmse
    assert rep.num_images == 9 and rep.num_constant_images == 1 and rep.num_skipped == 0
    assert rep.final_cost < 0.05 * rep.initial_cost

    def inlier_rmse(r):
        obs = gather_observations(r)
        err, _ = observation_errors(r, obs)
        out = np.array([(i, k) in prob.outliers for i, k in zip(obs.image_ids.tolist(), obs.point2D_idx.tolist())])
        return float(np.sqrt(np.mean(err[~out] ** 2))), float(np.median(err[out])) if out.any() else 0.0

    # the optimum reached from the ground-truth start is the best any BA can do on these observations
    oracle = pycolmap.Reconstruction(prob.gt)
    bundle_adjust(oracle, fixed_image_ids=[1])
    ours, out_median = inlier_rmse(rec)
    assert ours < 1.05 * inlier_rmse(oracle)[0]
    assert out_median > 10  # the robust loss did not bend the model to the outliers
    # filtering the outliers and adjusting again ends at the noise level (E|e|^2 = 2 sigma^2 minus fitted dof)
    pycolmap.ObservationManager(rec).filter_all_points3D(4.0, 1.0)
    bundle_adjust(rec, fixed_image_ids=[1])
    assert inlier_rmse(rec)[0] < np.sqrt(2) * prob.noise_px
    # gauge: image 1 (the prompt, identity) is bit-identical; the scale is held by one point coordinate
    np.testing.assert_array_equal(_poses(rec)[1], before[1])
    assert "scale: point" in rep.gauge
    # poses agree with ground truth up to the noise floor
    for i in rec.reg_image_ids():
        assert _rot_err_deg(rec.image(i).cam_from_world(), prob.gt.image(i).cam_from_world()) < 0.3
    init_err = [
        _rot_err_deg(r, prob.gt.image(i).cam_from_world())
        for i, r in ((i, pycolmap.Rigid3d(before[i])) for i in before)
    ]
    assert np.mean(init_err) > 0.5  # the start was genuinely off
    # centres agree with GT up to the scale left free by the gauge (image 1 is at the origin in both)
    c = np.array([rec.image(i).projection_center() for i in sorted(rec.reg_image_ids())])
    g = np.array([prob.gt.image(i).projection_center() for i in sorted(rec.reg_image_ids())])
    s = float(np.sum(c * g) / np.sum(c * c))
    assert np.max(np.linalg.norm(s * c - g, axis=1)) < 0.02 * 4.0


def test_default_gauge_fixes_the_lowest_image_and_intrinsics_stay_put():
    prob = make_synthetic_problem(num_images=6, num_points=300, seed=4)
    rec = prob.rec
    before = _poses(rec)
    params = np.asarray(rec.camera(1).params).copy()
    rep = bundle_adjust(rec)
    assert "constant poses [1]" in rep.gauge
    np.testing.assert_array_equal(_poses(rec)[1], before[1])
    np.testing.assert_array_equal(rec.camera(1).params, params)
    assert rep.final_median < 1.5 * prob.noise_px


# ------------------------------------------------------------------------------------------- local BA


def test_local_ba_touches_only_the_given_images_and_their_points():
    prob = make_synthetic_problem(num_images=10, num_points=500, outlier_fraction=0.0, seed=5)
    rec = pycolmap.Reconstruction(prob.gt)  # exact everywhere ...
    rng = np.random.default_rng(0)
    for i in (5, 6):  # ... but the two views being refined
        pose = rec.image(i).cam_from_world()
        d = pycolmap.Rotation3d(np.radians(1.0) * rng.normal(size=3) / np.sqrt(3))
        rec.frame(rec.image(i).frame_id).rig_from_world = pycolmap.Rigid3d(
            d * pose.rotation, pose.translation + 0.1 * rng.normal(size=3)
        )
    before = _poses(rec)
    pts_before = {p: rec.points3D[p].xyz.copy() for p in rec.points3D}
    seen = {p.point3D_id for i in (5, 6) for p in rec.image(i).get_observation_points2D()}
    nb = covisible_images(rec, 5)
    assert 6 in nb and 5 not in nb
    rep = bundle_adjust(rec, image_ids=[5, 6])
    assert rep.num_images == 2 and rep.num_constant_images >= 2
    assert "scale" not in rep.gauge  # two or more constant cameras fix the gauge by themselves
    after = _poses(rec)
    for i in before:
        if i in (5, 6):
            assert _rot_err_deg(rec.image(i).cam_from_world(), prob.gt.image(i).cam_from_world()) < 0.1
        else:
            np.testing.assert_array_equal(after[i], before[i])
    for p, xyz in pts_before.items():
        if p not in seen:
            np.testing.assert_array_equal(rec.points3D[p].xyz, xyz)
    assert any(not np.array_equal(rec.points3D[p].xyz, pts_before[p]) for p in seen)
    assert rep.final_median < 1.5 * prob.noise_px


def test_local_ba_with_a_point_subset_holds_the_other_points():
    prob = make_synthetic_problem(num_images=6, num_points=300, outlier_fraction=0.0, seed=6)
    rec = prob.rec
    seen = sorted({p.point3D_id for p in rec.image(3).get_observation_points2D()})
    var, const = seen[: len(seen) // 2], seen[len(seen) // 2 :]
    frozen = {p: rec.points3D[p].xyz.copy() for p in const}
    rep = bundle_adjust(rec, image_ids=[3], point_ids=var)
    assert rep.num_points == len(var) and rep.num_constant_points == len(const)
    for p, xyz in frozen.items():
        np.testing.assert_array_equal(rec.points3D[p].xyz, xyz)


# ------------------------------------------------------------------------------------------ intrinsics


@pytest.mark.parametrize("model", ["SIMPLE_RADIAL", "PINHOLE"])
def test_refine_intrinsics_recovers_a_perturbed_focal_length(model):
    prob = make_synthetic_problem(num_images=12, num_points=600, focal_error=0.03, camera_model=model, seed=1)
    rec = prob.rec
    f_true = np.asarray(prob.gt.camera(1).params)[list(prob.gt.camera(1).focal_length_idxs())]
    rep = bundle_adjust(rec, fixed_image_ids=[1], config=BundleConfig(refine_focal_length=True))
    f = np.asarray(rec.camera(1).params)[list(rec.camera(1).focal_length_idxs())]
    assert np.all(np.abs(f / f_true - 1) < 0.003), (f, f_true)
    # principal point and distortion were not refined
    pp = list(rec.camera(1).principal_point_idxs())
    np.testing.assert_array_equal(np.asarray(rec.camera(1).params)[pp], np.asarray(prob.gt.camera(1).params)[pp])
    assert rep.final_median < 1.5 * prob.noise_px


# ------------------------------------------------------------------------------------------ observations


def test_observation_errors_match_pycolmap_projection():
    prob = make_synthetic_problem(num_images=8, num_points=400, noise_px=0.3, outlier_fraction=0.05, seed=7)
    rec = prob.gt
    obs = gather_observations(rec)
    assert len(obs) == rec.compute_num_observations()
    err, depth = observation_errors(rec, obs)
    ref = [
        np.linalg.norm(rec.image(i).project_point(rec.points3D[p].xyz) - xy)
        for p, i, xy in zip(obs.point3D_ids.tolist(), obs.image_ids.tolist(), obs.xy)
    ]
    np.testing.assert_allclose(err, ref, rtol=1e-9, atol=1e-9)
    assert np.all(depth > 0)
    # a subset of points in a subset of images
    pid = int(obs.point3D_ids[0])
    sub = gather_observations(rec, [pid], image_ids=[int(obs.image_ids[0])])
    assert len(sub) == 1 and sub.point3D_ids[0] == pid
    assert observation_errors(rec, sub)[0][0] == pytest.approx(err[0])


def test_unsupported_camera_model_and_weak_images_are_reported():
    prob = make_synthetic_problem(num_images=5, num_points=200, seed=8)
    rec = prob.rec
    rec.camera(1).model = pycolmap.CameraModelId.SIMPLE_RADIAL_FISHEYE  # same parameter count, other model
    with pytest.raises(ValueError, match="SIMPLE_RADIAL_FISHEYE is not supported"):
        bundle_adjust(rec)
    rec = prob.gt
    # strip image 4 down to two observations: its pose cannot be determined, so it is held constant
    for idx in list(rec.image(4).get_observation_point2D_idxs())[2:]:
        rec.delete_observation(4, idx)
    assert rec.image(4).num_points3D == 2
    before = _poses(rec)[4]
    rep = bundle_adjust(rec, fixed_image_ids=[1])
    assert any("images [4] held constant" in n for n in rep.notes)
    np.testing.assert_array_equal(_poses(rec)[4], before)
