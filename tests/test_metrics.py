"""Metrics against hand-computed cases (popesfm/eval/metrics.py)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from popesfm.eval import metrics as M


def rot(axis: str, deg: float) -> np.ndarray:
    return Rotation.from_euler(axis, deg, degrees=True).as_matrix()


# ----------------------------------------------------------------------------------------- angles
def test_rotation_error_hand_cases():
    assert M.rotation_error(np.eye(3), np.eye(3)) == pytest.approx(0.0, abs=1e-6)
    assert M.rotation_error(rot("z", 30), np.eye(3)) == pytest.approx(30.0)
    assert M.rotation_error(rot("x", 10), rot("x", -25)) == pytest.approx(35.0)
    assert M.rotation_error(rot("y", 180), np.eye(3)) == pytest.approx(180.0)
    # geodesic: 90 about x then 90 about y is a 120 degree rotation about (1, 1, -1) / sqrt(3)
    assert M.rotation_error(rot("y", 90) @ rot("x", 90), np.eye(3)) == pytest.approx(120.0)
    # round-off outside [-1, 1] never gives NaN
    R = rot("z", 1e-9)
    assert math.isfinite(M.rotation_error(R, R * (1 + 1e-12)))


def test_translation_direction_error_pope_convention():
    assert M.translation_direction_error([1, 0, 0], [2, 0, 0]) == pytest.approx(0.0)
    assert M.translation_direction_error([1, 0, 0], [0, 3, 0]) == pytest.approx(90.0)
    # opposite direction: 180 -> 0 with the sign ambiguity, 180 without
    assert M.translation_direction_error([1, 0, 0], [-1, 0, 0]) == pytest.approx(0.0)
    assert M.translation_direction_error([1, 0, 0], [-1, 0, 0], ambiguous=False) == pytest.approx(180.0)
    # 150 degrees -> min(150, 30) = 30
    t = [math.cos(math.radians(150)), math.sin(math.radians(150)), 0]
    assert M.translation_direction_error(t, [1, 0, 0]) == pytest.approx(30.0)
    assert M.translation_direction_error(t, [1, 0, 0], ambiguous=False) == pytest.approx(150.0)
    assert math.isnan(M.translation_direction_error([0, 0, 0], [1, 0, 0]))
    assert M.vector_angle([1, 1e-9, 0], [1, 0, 0]) == pytest.approx(math.degrees(1e-9), rel=1e-6)


def test_failures_count_as_90():
    gt = (rot("z", 10), np.array([1.0, 0, 0]))
    assert M.relative_pose_errors(None, gt) == (90.0, 90.0)
    assert M.relative_pose_errors((None, None), gt) == (90.0, 90.0)
    assert M.relative_pose_errors((np.full((3, 3), np.nan), np.ones(3)), gt) == (90.0, 90.0)
    er, et = M.relative_pose_errors((np.eye(3), np.array([0.0, 0, 0])), gt)
    assert er == pytest.approx(10.0) and et == 90.0  # zero-length translation is a translation failure
    er, et = M.relative_pose_errors((np.eye(3), np.array([0.0, 2, 0])), gt)
    assert (er, et) == (pytest.approx(10.0), pytest.approx(90.0))
    np.testing.assert_array_equal(
        M.errors_with_failures([1.0, None, float("nan"), float("inf"), 3]), [1.0, 90.0, 90.0, 90.0, 3.0]
    )
    assert M.pose_error(rot("z", 4), [1, 0, 0], np.eye(3), [1, 0.1, 0]) == pytest.approx(
        max(4.0, math.degrees(math.atan(0.1)))
    )


# ------------------------------------------------------------------------------------- statistics
def test_accuracy_and_median():
    errs = [1.0, 4.0, 5.0, 12.0, None]
    assert M.accuracy_at(errs, 5) == pytest.approx(2 / 5)  # strict: 5.0 is not < 5
    assert M.accuracy_at(errs, 5.0001) == pytest.approx(3 / 5)
    assert M.median_error(errs) == pytest.approx(5.0)
    assert M.median_error([1.0, None, None]) == math.inf
    assert math.isnan(M.accuracy_at([], 5))
    s = M.summarize([1.0, 2.0], thresholds=(5,), auc_thresholds=(5,))
    assert s["acc@5"] == 1.0 and s["median"] == pytest.approx(1.5) and s["n"] == 2


def test_pose_auc_hand_computed():
    # errors 1, 3; k = 5: recall curve (0,0) (1,.5) (3,1) then flat to 5:
    # area = .25 + 1.5 + 2 = 3.75 -> / 5 = 0.75
    assert M.pose_auc([3.0, 1.0], [5])[0] == pytest.approx(0.75)
    # k = 2 stops between the two errors: (0,0) (1,.5) (2,.5): area .25 + .5 = .75 -> / 2
    assert M.pose_auc([3.0, 1.0], [2])[0] == pytest.approx(0.375)
    # one failure: (0,0) (1,.5) then flat .5 to 5: .25 + 2 = 2.25 -> .45
    assert M.pose_auc([1.0, None], [5])[0] == pytest.approx(0.45)
    assert M.pose_auc([1.0, float("inf")], [5])[0] == pytest.approx(0.45)
    # perfect -> 1, everything above k -> 0
    assert M.pose_auc([0.0, 0.0, 0.0], [5, 10]) == [pytest.approx(1.0), pytest.approx(1.0)]
    assert M.pose_auc([6.0, 7.0], [5])[0] == pytest.approx(0.0)
    # uniform errors on [0, k] -> area of the diagonal ramp ~ 1/2
    assert M.pose_auc(np.linspace(0, 10, 10001)[1:], [10])[0] == pytest.approx(0.5, abs=1e-3)


# ------------------------------------------------------------------------------- multi-view metrics
def _random_poses(n: int, seed: int = 0) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(seed)
    out = {}
    for i in range(n):
        R = Rotation.from_rotvec(rng.normal(size=3) * 0.5).as_matrix()
        out[f"{i:03d}.png"] = (R, rng.normal(size=3))
    return out


def _apply_sim3(poses, s, Rw, tw):
    """Same cameras in a new world frame X_new = s Rw X + tw (cam_from_world poses)."""
    out = {}
    for k, (R, t) in poses.items():
        # X_cam = R X + t = R Rw^T (X_new - tw) / s + t  ->  scaled camera: R' = R Rw^T, t' = s t - R' tw
        R2 = R @ Rw.T
        out[k] = (R2, s * t - R2 @ tw)
    return out


def test_rra_rta_gauge_invariant_and_missing_views():
    gt = _random_poses(5)
    pred = _apply_sim3(gt, 2.5, rot("x", 40) @ rot("z", 10), np.array([1.0, -2, 3]))
    r = M.rra_rta(pred, gt, thresholds=(1,))
    assert r["RRA@1"] == 1.0 and r["RTA@1"] == 1.0 and r["mAA@1"] == pytest.approx(1.0)
    assert r["pairs"] == 10 and r["registered"] == 5
    er, et, pairs = M.pairwise_errors(pred, gt)
    assert np.max(er) < 1e-5 and np.max(et) < 1e-5 and pairs[0] == ("000.png", "001.png")
    # one view missing: its 4 pairs (out of 10) fail
    del pred["002.png"]
    r = M.rra_rta(pred, gt, thresholds=(1,))
    assert r["RRA@1"] == pytest.approx(0.6) and r["RTA@1"] == pytest.approx(0.6) and r["registered"] == 4


def test_rra_rta_hand_computed_pair():
    # two cameras; GT b = a rotated 20 deg about y and shifted along x; prediction rotates by 25 deg
    gt = {"a": (np.eye(3), np.zeros(3)), "b": (rot("y", 20), np.array([1.0, 0, 0]))}
    pred = {"a": (np.eye(3), np.zeros(3)), "b": (rot("y", 25), np.array([1.0, 1.0, 0]))}
    r = M.rra_rta(pred, gt, thresholds=(5.5, 44, 46))
    er, et, _ = M.pairwise_errors(pred, gt)
    assert er[0] == pytest.approx(5.0) and et[0] == pytest.approx(45.0)
    assert r["RRA@5.5"] == 1.0 and r["RTA@44"] == 0.0 and r["RTA@46"] == 1.0


def test_umeyama_and_ate():
    rng = np.random.default_rng(1)
    src = rng.normal(size=(20, 3))
    R = rot("z", 33) @ rot("x", -70)
    dst = 0.3 * src @ R.T + np.array([5.0, 1, -2])
    s, R_est, t_est = M.umeyama_sim3(src, dst)
    assert s == pytest.approx(0.3) and np.allclose(R_est, R) and np.allclose(t_est, [5, 1, -2])
    assert np.linalg.det(R_est) == pytest.approx(1.0)
    # reflected target: still a proper rotation
    _, R_ref, _ = M.umeyama_sim3(src, src * np.array([1, 1, -1]))
    assert np.linalg.det(R_ref) == pytest.approx(1.0)
    # ATE: perturb two of four centres by +-0.1 along x (zero mean, so alignment is unchanged in x):
    gt_c = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=float)
    pred_c = gt_c.copy()
    pred_c[0, 0] += 0.1
    pred_c[1, 0] -= 0.1
    e = M.ate(pred_c, gt_c, with_scale=False)
    assert e["rmse"] < 0.1 and e["max"] <= 0.1 + 1e-9
    assert M.ate(dst, src)["rmse"] == pytest.approx(0.0, abs=1e-9)
    # camera centres of cam_from_world poses
    C = M.camera_centers([(rot("y", 90), np.array([0.0, 0, 2]))])
    assert np.allclose(rot("y", 90) @ C[0] + [0, 0, 2], 0)
    with pytest.raises(ValueError):
        M.umeyama_sim3(src[:2], dst[:2])


# ------------------------------------------------------------------------------------ symmetries
def test_symmetric_rotation_error():
    S = np.eye(4)
    S[:3, :3] = rot("z", 180)
    R_gt = rot("x", 30)
    R_pred = R_gt @ rot("z", 180) @ rot("z", 3)  # the flipped object, 3 degrees off
    assert M.rotation_error(R_pred, R_gt) == pytest.approx(177.0)
    assert M.symmetric_rotation_error(R_pred, R_gt, [S.ravel().tolist()]) == pytest.approx(3.0)
    assert M.symmetric_rotation_error(R_pred, R_gt, []) == pytest.approx(177.0)


def test_symmetric_relative_pose_error_and_models_info():
    info = {
        "symmetries_discrete": [
            np.concatenate(
                [
                    np.r_[rot("z", 180).ravel()[:3], 0],
                    np.r_[rot("z", 180).ravel()[3:6], 0],
                    np.r_[rot("z", 180).ravel()[6:], 0],
                    [0, 0, 0, 1],
                ]
            ).tolist()
        ]
    }
    syms = M.symmetries_from_models_info(info)
    assert len(syms) == 2 and np.allclose(syms[0], np.eye(4)) and np.allclose(syms[1][:3, :3], rot("z", 180))
    Ta = (rot("y", 10), np.array([0.0, 0, 500]))
    Tb = (rot("y", 40) @ rot("x", 5), np.array([50.0, 0, 480]))
    # prediction = the relative pose towards the symmetric twin of b
    Sb = Tb[0] @ rot("z", 180)
    R_rel = Sb @ Ta[0].T
    t_rel = Tb[1] - R_rel @ Ta[1]
    er, et = M.symmetric_relative_pose_error((R_rel, t_rel), Ta, Tb, syms)
    assert er == pytest.approx(0.0, abs=1e-6) and et == pytest.approx(0.0, abs=1e-6)
    er0, _ = M.symmetric_relative_pose_error((R_rel, t_rel), Ta, Tb, [])
    assert er0 > 90
    assert M.symmetric_relative_pose_error(None, Ta, Tb, syms) == (90.0, 90.0)
    # continuous symmetry about z: 4 samples -> 4 transforms, rotation about the axis through the offset
    cs = M.symmetries_from_models_info(
        {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [1, 0, 0]}]}, continuous_steps=4
    )
    assert len(cs) == 4 and np.allclose(cs[2][:3, :3], rot("z", 180))
    assert np.allclose(cs[2] @ [1, 0, 5, 1], [1, 0, 5, 1])  # points on the axis stay


def test_lmo_eggbox_symmetry(shared_data):
    """LM-O's eggbox (obj 10) has a discrete ~180 degree symmetry in models_info.json: a prediction of the
    flipped box is correct up to the symmetry."""
    info = json.loads((shared_data / "lmo" / "models" / "models_info.json").read_text())["10"]
    syms = M.symmetries_from_models_info(info)
    assert len(syms) == 2
    S = np.asarray(info["symmetries_discrete"][0]).reshape(4, 4)
    assert np.allclose(syms[1][:3, :3], S[:3, :3], atol=1e-3) and np.isclose(np.linalg.det(syms[1][:3, :3]), 1)
    R_gt = rot("x", 20) @ rot("y", -35)
    R_pred = R_gt @ syms[1][:3, :3]
    assert M.rotation_error(R_pred, R_gt) > 170
    assert M.symmetric_rotation_error(R_pred, R_gt, info["symmetries_discrete"]) == pytest.approx(0.0, abs=1e-4)
    # no symmetry for the ape (obj 1): the plain error
    assert M.symmetries_from_models_info(
        json.loads((shared_data / "lmo" / "models" / "models_info.json").read_text())["1"]
    ) == [pytest.approx(np.eye(4))]
