"""Synthetic scenes (popesfm/synthetic/): the ground truth is exact for the rendered pixels.

Poses are ``cam_from_object`` (X_cam = R X_object + t, OpenCV axes); pixels in the COLMAP convention.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner
from scipy.optimize import least_squares
from scipy.spatial import ConvexHull
from scipy.spatial.transform import Rotation

from popesfm import synthetic as S
from popesfm.geometry.epipolar import essential_from_pose, sampson_residual
from popesfm.synthetic.textures import DISTRACTOR_PHOTOS, TARGET_PHOTOS

# The scene of `popesfm synth OUT --views 12 --seed 3` (the acceptance command).
SCENE_CFG = S.SceneConfig(views=12, seed=3)
EDGE_EPS = 1e-3  # px: pixel centres closer than this to a projected edge may go either way


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("synth") / "s"
    S.generate_scene(out, SCENE_CFG)
    return out


@pytest.fixture(scope="module")
def gt(scene_dir) -> dict:
    return S.load_gt(scene_dir)


@pytest.fixture(scope="module")
def scene(gt) -> S.Scene:
    return S.make_scene(S.SceneConfig.from_dict(gt["config"]))


def _hull_signed_distance(pts2d: np.ndarray, width: int, height: int) -> np.ndarray:
    """Signed distance (px, > 0 inside) of every pixel centre to the convex hull of pts2d, computed as
    the minimum over the hull's edge lines (exact inside; a lower bound of the violation outside)."""
    hull = pts2d[ConvexHull(pts2d).vertices]  # counter-clockwise in (x, y)
    xs = np.arange(width) + 0.5
    ys = np.arange(height) + 0.5
    X, Y = np.meshgrid(xs, ys)
    sd = np.full((height, width), np.inf)
    for a, b in zip(hull, np.roll(hull, -1, axis=0)):
        e = b - a
        n = np.array([-e[1], e[0]]) / np.linalg.norm(e)  # inward normal for a CCW polygon (y down too)
        sd = np.minimum(sd, (X - a[0]) * n[0] + (Y - a[1]) * n[1])
    return sd


def _rot_err_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    return float(np.degrees(Rotation.from_matrix(Ra @ Rb.T).magnitude()))


# ----------------------------------------------------------------------------------------------- files
def test_gt_files_and_schema(scene_dir, gt):
    raw = json.loads((scene_dir / "gt.json").read_text())
    assert raw["units"].startswith("object units")
    assert len(gt["images"]) == SCENE_CFG.views
    obj = gt["object"]
    assert np.allclose(obj["bbox_min"], -obj["bbox_max"])  # origin at the target's centre
    assert obj["corners"].shape == (8, 3)
    assert obj["diameter"] == pytest.approx(np.linalg.norm(obj["bbox_max"] - obj["bbox_min"]))
    assert gt["ground"]["z"] == pytest.approx(obj["bbox_min"][2])
    assert 3 <= len(gt["distractors"]) <= 6
    centers = []
    for e in gt["images"] + [gt["prompt"]]:
        img = cv2.imread(e["path"])
        assert img is not None and img.shape == (e["height"], e["width"], 3)
        m = cv2.imread(e["mask_path"], cv2.IMREAD_UNCHANGED)
        assert m.dtype == np.uint8 and m.shape == (e["height"], e["width"])
        assert set(np.unique(m)) <= {0, 255}
        mask = S.load_mask(e)
        ys, xs = np.nonzero(mask)
        assert list(e["box"]) == [xs.min(), ys.min(), xs.max() + 1, ys.max() + 1]
        R, t = e["R"], e["t"]
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-12) and np.linalg.det(R) == pytest.approx(1.0)
        assert np.allclose(e["camera_center"], -R.T @ t)
        assert e["visible_fraction"] > 0.3
        centers.append(e["camera_center"])
        rig = S.cam_from_object(e)
        assert np.allclose(rig.rotation.matrix(), R) and np.allclose(rig.translation, t)
    # the prompt view is not one of the images
    centers = np.array(centers)
    assert np.min(np.linalg.norm(centers[:-1] - centers[-1], axis=1)) > 0.3
    # clutter: some views see the target partially occluded
    assert sum(e["visible_fraction"] < 0.98 for e in gt["images"]) >= 1
    assert min(e["visible_fraction"] for e in gt["images"]) >= SCENE_CFG.min_visible_fraction


def test_textures_are_rich_and_target_photos_are_its_own(scene):
    """No flat colours: every face texture and the ground vary strongly; the target's photos are not
    used on distractors."""
    for tex in scene.face_textures + [scene.ground[0]]:
        std = tex.reshape(-1, 3).std(axis=0)
        assert std.min() > 8.0 and std.mean() > 15.0
        gx = np.abs(np.diff(tex.astype(np.float32), axis=1)).mean()
        assert gx > 1.0  # fine detail, not only smooth gradients (a flat face: 0)
    assert not set(TARGET_PHOTOS) & set(DISTRACTOR_PHOTOS)
    assert len({t.tobytes() for t in scene.face_textures[:6]}) == 6  # six different target faces


def test_images_are_the_renders_of_the_gt_poses(gt, scene):
    """The written pixels are exactly what the renderer gives for the gt K and pose."""
    for e in gt["images"][:2]:
        rgb, ids, _ = scene.render(e["K"], e["R"], e["t"], e["width"], e["height"])
        assert np.array_equal(cv2.imread(e["path"])[..., ::-1], rgb)
        assert np.array_equal(S.load_mask(e), ids == S.ID_TARGET)


# -------------------------------------------------------------------------------------------- geometry
def test_projected_corners_match_rendered_silhouette(gt, scene):
    """The hull of the gt projection of the 3-D box corners is the rendered silhouette, sub-pixel."""
    corners = gt["object"]["corners"]
    for e in gt["images"]:
        W, H = e["width"], e["height"]
        uv = S.project(e["K"], e["R"], e["t"], corners)
        sd = _hull_signed_distance(uv, W, H)
        ids, _ = scene.render_ids(e["K"], e["R"], e["t"], W, H, objects=[0], ground=False)
        sil = ids == S.ID_TARGET
        assert sil.sum() > 1000
        wrong = sil != (sd > 0)
        assert np.all(np.abs(sd[wrong]) < EDGE_EPS), f"{e['name']}: silhouette off by {np.abs(sd[wrong]).max()}"
        # the visible gt mask lies inside the projected silhouette
        mask = S.load_mask(e)
        assert np.all(sd[mask] > -EDGE_EPS)
        # the test is sharp: the same check with the pixel centres at integers (a 0.5 px shift) fails
        sd_shift = _hull_signed_distance(uv + 0.5, W, H)
        wrong = sil != (sd_shift > 0)
        assert np.abs(sd_shift[wrong]).max() > 0.3


def test_projected_points_hit_the_rendered_depth(gt, scene):
    """Points on the visible box faces project to pixels whose rendered depth is their camera z."""
    e = max(gt["images"], key=lambda e: e["visible_fraction"])
    lo, hi = gt["object"]["bbox_min"], gt["object"]["bbox_max"]
    ids, depth = scene.render_ids(e["K"], e["R"], e["t"], e["width"], e["height"])
    # ray through pixel centres: back-project the pixel centres of the target with the rendered depth
    ys, xs = np.nonzero(ids == S.ID_TARGET)
    z = depth[ys, xs].astype(np.float64)
    pix = np.stack([xs + 0.5, ys + 0.5, np.ones_like(z)], 1)
    Xc = (pix @ np.linalg.inv(e["K"]).T) * z[:, None]
    X = (Xc - e["t"]) @ e["R"]  # object frame
    # every back-projected point lies on the box surface (float32 depth: ~1e-6 relative)
    dist_out = np.max(np.abs(X) - hi, axis=1)
    assert np.all(np.abs(dist_out) < 1e-5 * np.max(z))
    assert np.allclose(lo, -hi)


def test_visible_masks_respect_occlusion(gt, scene):
    occluded_pixels = 0
    for e in gt["images"]:
        W, H = e["width"], e["height"]
        ids, depth = scene.render_ids(e["K"], e["R"], e["t"], W, H)
        tid, tdepth = scene.render_ids(e["K"], e["R"], e["t"], W, H, objects=[0], ground=False)
        mask = S.load_mask(e)
        sil = tid == S.ID_TARGET
        assert np.array_equal(mask, ids == S.ID_TARGET)
        assert not np.any(mask & ~sil)  # mask within the unoccluded silhouette
        assert np.array_equal(depth[mask], tdepth[mask])
        hidden = sil & ~mask
        # a hidden target pixel is covered by a distractor that is nearer than the target there
        assert np.all(ids[hidden] >= 2)
        assert np.all(depth[hidden] < tdepth[hidden])
        assert e["visible_fraction"] == pytest.approx(mask.sum() / sil.sum())
        occluded_pixels += int(hidden.sum())
    assert occluded_pixels > 0


def test_sift_two_view_pose_agrees_with_gt(scene):
    """SIFT + ratio test + essential matrix (RANSAC) on two renders 20 deg apart: rotation error < 1 deg.

    The estimator is OpenCV's USAC RANSAC with local optimisation (USAC_ACCURATE): the classic cv2.RANSAC
    flag alone scatters by up to ~1.2 deg on these ground-dominated matches (up to a wrong 28 deg model
    seen during development), which says nothing about the ground truth."""
    W, H = 640, 480
    K = S.intrinsics(W, H)
    R0, t0 = S.orbit_camera(40.0, 30.0, 4.0)
    R1, t1 = S.orbit_camera(60.0, 30.0, 4.0, roll_deg=2.0)
    im0, _, _ = scene.render(K, R0, t0, W, H)
    im1, _, _ = scene.render(K, R1, t1, W, H)
    sift = cv2.SIFT_create()
    k0, d0 = sift.detectAndCompute(cv2.cvtColor(im0, cv2.COLOR_RGB2GRAY), None)
    k1, d1 = sift.detectAndCompute(cv2.cvtColor(im1, cv2.COLOR_RGB2GRAY), None)
    knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(d0, d1, k=2)
    good = [m for m, n in (p for p in knn if len(p) == 2) if m.distance < 0.75 * n.distance]
    assert len(good) > 150
    p0 = np.array([k0[m.queryIdx].pt for m in good]) + 0.5  # OpenCV -> COLMAP pixel convention
    p1 = np.array([k1[m.trainIdx].pt for m in good]) + 0.5
    Kinv = np.linalg.inv(K)
    n0 = (np.c_[p0, np.ones(len(p0))] @ Kinv.T)[:, :2]
    n1 = (np.c_[p1, np.ones(len(p1))] @ Kinv.T)[:, :2]
    cv2.setRNGSeed(0)
    E, inl = cv2.findEssentialMat(n0, n1, np.eye(3), method=cv2.USAC_ACCURATE, prob=0.9999, threshold=1.0 / K[0, 0])
    _, R, t, _ = cv2.recoverPose(E, n0, n1, np.eye(3), mask=inl)
    R_gt = R1 @ R0.T
    t_gt = t1 - R_gt @ t0
    assert _rot_err_deg(R, R_gt) < 1.0
    cos = float(t.ravel() @ t_gt / np.linalg.norm(t_gt))
    assert np.degrees(np.arccos(np.clip(cos, -1, 1))) < 5.0
    # sharper: refining (R, t) on the inliers (robust Sampson error) leaves only SIFT's localisation
    # noise; any bias in the gt (focal, principal point, pose) would remain.
    keep = inl.ravel() > 0
    a, b = np.c_[n0[keep], np.ones(keep.sum())], np.c_[n1[keep], np.ones(keep.sum())]

    def sampson(x):
        return K[0, 0] * sampson_residual(essential_from_pose(Rotation.from_rotvec(x[:3]).as_matrix(), x[3:]), a, b)

    x = least_squares(sampson, np.r_[Rotation.from_matrix(R).as_rotvec(), t.ravel()], loss="soft_l1", f_scale=0.5).x
    assert _rot_err_deg(Rotation.from_rotvec(x[:3]).as_matrix(), R_gt) < 0.15


# ------------------------------------------------------------------------------------------------ prompt
def test_prompt_crop_consistent_with_its_K_and_pose(gt, scene):
    p = gt["prompt"]
    x0, y0, x1, y1 = (int(v) for v in p["source_box"])
    assert (p["width"], p["height"]) == (x1 - x0, y1 - y0)
    Kfull = p["source_K"]
    assert np.allclose(p["K"], Kfull - np.array([[0, 0, x0], [0, 0, y0], [0, 0, 0]]))
    # the crop is the crop of a full render from the prompt pose
    rgb, ids, _ = scene.render(Kfull, p["R"], p["t"], int(p["source_width"]), int(p["source_height"]))
    assert np.array_equal(cv2.imread(p["path"])[..., ::-1], rgb[y0:y1, x0:x1])
    assert np.array_equal(S.load_mask(p), ids[y0:y1, x0:x1] == S.ID_TARGET)
    # all box corners project inside the prompt image with its own K; the crop is tight
    uv = S.project(p["K"], p["R"], p["t"], gt["object"]["corners"])
    assert np.all(uv >= 0) and np.all(uv[:, 0] <= p["width"]) and np.all(uv[:, 1] <= p["height"])
    span = uv.max(axis=0) - uv.min(axis=0)
    assert span[0] > 0.7 * p["width"] and span[1] > 0.7 * p["height"]
    # and they agree with the prompt's mask to sub-pixel precision
    sd = _hull_signed_distance(uv, p["width"], p["height"])
    assert np.all(sd[S.load_mask(p)] > -EDGE_EPS)
    assert p["visible_fraction"] >= 0.98


# ---------------------------------------------------------------------------------------- determinism
def test_deterministic_by_seed(tmp_path):
    cfg = S.SceneConfig(views=2, seed=5, width=320, height=240, n_distractors=3)
    S.generate_scene(tmp_path / "a", cfg)
    S.generate_scene(tmp_path / "b", cfg)
    S.generate_scene(tmp_path / "c", S.SceneConfig(views=2, seed=6, width=320, height=240, n_distractors=3))
    files = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*") if p.is_file())
    assert len(files) == 2 + 2 + 3  # images, masks (+ prompt mask), prompt.png, gt.json
    for f in files:
        assert (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes(), f
    for f in ("images/000.png", "prompt.png", "gt.json"):
        assert (tmp_path / "a" / f).read_bytes() != (tmp_path / "c" / f).read_bytes(), f


def test_render_time_per_view(scene):
    """<= 0.5 s of CPU time per 640x480 view (process time: robust to other jobs on the machine)."""
    K = S.intrinsics(640, 480)
    R, t = S.orbit_camera(75.0, 35.0, 4.0)
    best = np.inf
    for _ in range(3):
        c0 = time.process_time()
        scene.render(K, R, t, 640, 480)
        best = min(best, time.process_time() - c0)
    assert best < 0.5


# ------------------------------------------------------------------------------------------------- CLI
def test_cli_synth_writes_and_refuses_existing(tmp_path):
    from popesfm.cli import main

    out = tmp_path / "scene"
    args = [
        "synth",
        str(out),
        "--views",
        "2",
        "--seed",
        "1",
        "--width",
        "320",
        "--height",
        "240",
        "--distractors",
        "3",
        "--elevation",
        "20,50",
        "--radius",
        "4.5",
    ]
    runner = CliRunner()
    res = runner.invoke(main, args)
    assert res.exit_code == 0, res.output
    assert "wrote 2 views" in res.output
    for f in ("images/000.png", "images/001.png", "prompt.png", "gt.json", "gt_masks/000.png", "gt_masks/prompt.png"):
        assert (out / f).is_file(), f
    g = S.load_gt(out)
    assert g["config"]["elevation_deg"] == [20.0, 50.0] and g["config"]["radius"] == 4.5
    assert len(g["distractors"]) == 3
    for e in g["images"]:
        el = np.degrees(np.arcsin(e["camera_center"][2] / np.linalg.norm(e["camera_center"])))
        assert 10.0 < el < 70.0
    before = (out / "gt.json").read_bytes()
    res = runner.invoke(main, args)
    assert res.exit_code == 2 and "not empty" in res.output
    assert (out / "gt.json").read_bytes() == before
    res = runner.invoke(
        main, ["synth", str(out), "--views", "1", "--seed", "2", "--width", "320", "--height", "240", "--overwrite"]
    )
    assert res.exit_code == 0, res.output
    assert (out / "gt.json").read_bytes() != before
    assert not (out / "images" / "001.png").exists()  # stale views of the previous scene are removed
    res = runner.invoke(main, ["synth", str(tmp_path / "x"), "--elevation", "60,10"])
    assert res.exit_code == 2 and "--elevation" in res.output
    res = runner.invoke(main, ["synth", "--help"])
    assert res.exit_code == 0 and "--views" in res.output
