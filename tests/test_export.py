"""Exports (popesfm/export): round trips, axis conventions, ground-truth comparisons, bad cases."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from _outputs import BOX_MAX, BOX_MIN, ViewSpec, fake_gt_scene, gt_pose, look_at, output_from_gt, write_output
from PIL import Image
from scipy.spatial.transform import Rotation

from popesfm.export import ExportError, MissingImagesError, export_output, load_source, make_frame
from popesfm.export.common import undistort_maps
from popesfm.export.frames import canonical_axes, diameter, inlier_mask
from popesfm.export.nerf import NERFSTUDIO_APPLIED_TRANSFORM, c2w_opengl, cam_from_world_opencv, ngp_world_transform
from popesfm.io import read_ply

MODEL_SCALE = 0.5


# ---------------------------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    return fake_gt_scene(tmp_path_factory.mktemp("scene") / "s", n_views=5)


@pytest.fixture(scope="module")
def out(scene, tmp_path_factory) -> Path:
    return output_from_gt(scene, tmp_path_factory.mktemp("out") / "OUT", model_scale=MODEL_SCALE)


def model_poses(out_dir: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    src = load_source(out_dir)
    return {v.name: (v.R, v.t) for v in src.views}


def se3(R, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def nerfstudio_ray(frame: dict, top: dict, u: float, v: float) -> tuple[np.ndarray, np.ndarray]:
    """Ray (origin, direction) of pixel (u, v) as nerfstudio generates it: camera direction
    ((u - cx) / fx, -(v - cy) / fy, -1) rotated by the c2w; pixel coordinates include the +0.5 offset,
    so (u, v) are COLMAP coordinates."""
    K = {**top, **frame}
    d_cam = np.array([(u - K["cx"]) / K["fl_x"], -(v - K["cy"]) / K["fl_y"], -1.0])
    T = np.asarray(frame["transform_matrix"])
    return T[:3, 3], T[:3, :3] @ d_cam


def on_ray(o, d, X, tol=1e-6) -> bool:
    d = d / np.linalg.norm(d)
    w = X - o
    return float(w @ d) > 0 and np.linalg.norm(w - (w @ d) * d) < tol * max(1.0, np.linalg.norm(w))


# --------------------------------------------------------------------------------------------- frames
def test_canonical_frame_is_invariant_and_right_handed():
    rng = np.random.default_rng(3)
    # skewed cloud with distinct extents: a box plus a lump on +x and +y (gives the sign rule something)
    P = rng.random((3000, 3)) * [4.0, 2.0, 1.0]
    P = np.concatenate([P, rng.random((400, 3)) * [0.5, 0.4, 0.3] + [3.5, 1.6, 0.0]])
    f1 = make_frame(P, "canonical")
    Y1 = f1.points(P)
    assert np.isclose(np.linalg.det(f1.R), 1.0) and np.allclose(f1.R @ f1.R.T, np.eye(3))
    assert diameter(Y1[inlier_mask(Y1)]) == pytest.approx(1.0, rel=1e-9)  # unit = diameter
    assert np.allclose(np.median(Y1[inlier_mask(Y1)], axis=0), 0, atol=1e-9)  # robust centre = origin
    assert np.mean(Y1[:, 0] ** 3) > 0 and np.mean(Y1[:, 1] ** 3) > 0  # sign rule
    var = Y1.var(0)
    assert var[0] > var[1] > var[2]
    # the same object seen in another world frame (rotation, translation, scale) gets the same coordinates
    Rr = Rotation.from_euler("xyz", [30, -50, 100], degrees=True).as_matrix()
    Q = 3.7 * P @ Rr.T + [5.0, -2.0, 1.0]
    Y2 = make_frame(Q, "canonical").points(Q)
    assert np.allclose(Y1, Y2, atol=1e-9)
    # with an object size the unit is metres: diameter = object_size
    f3 = make_frame(Q, "canonical", object_size=0.25)
    assert f3.units == "m" and f3.diameter_in_frame == pytest.approx(0.25)
    assert np.allclose(f3.points(Q), 0.25 * Y1, atol=1e-9)
    # prompt frame: identity unless an object size is given
    f4 = make_frame(Q, "prompt")
    assert f4.units == "model" and f4.scale == 1.0 and np.allclose(f4.points(Q), Q)
    f5 = make_frame(Q, "prompt", object_size=2.0)
    assert f5.R.tolist() == np.eye(3).tolist() and f5.diameter_in_frame == pytest.approx(2.0)


def test_canonical_sign_tie_break_and_pose_mapping():
    # a perfectly symmetric cloud: third moments vanish, the largest component decides the sign
    g = np.array([[x, y, z] for x in (-2, -1, 1, 2) for y in (-1, 1) for z in (-0.5, 0.5)], float)
    R, c = canonical_axes(g + [1.0, 2.0, 3.0])
    assert np.allclose(np.abs(R), np.eye(3)) and np.allclose(np.diag(R), 1) and np.allclose(c, [1, 2, 3])
    # pose mapping keeps projections: X_cam is the same (up to the frame scale)
    f = make_frame(np.random.default_rng(0).normal(size=(500, 3)), "canonical", object_size=0.3)
    Rc, tc = Rotation.random(random_state=1).as_matrix(), np.array([0.1, -0.2, 3.0])
    X = np.array([0.2, 0.1, -0.3])
    Rf, tf = f.pose(Rc, tc)
    assert np.allclose(Rf @ f.points(X)[0] + tf, f.scale * (Rc @ X + tc))
    assert np.allclose(f.points_to_world(f.points(X)), X)


def test_scipy_outlier_rule_matches_open3d():
    pytest.importorskip("open3d")
    from popesfm.export.ply import clean_cloud

    rng = np.random.default_rng(0)
    P = np.concatenate([rng.normal(size=(800, 3)), rng.normal(size=(20, 3)) * 0.5 + 8.0])
    kept, _ = clean_cloud(P, np.zeros((len(P), 3), np.uint8))
    mine = P[inlier_mask(P)]
    assert len(kept) == len(mine) and np.allclose(np.sort(kept, 0), np.sort(mine, 0))


# --------------------------------------------------------------------------------------------- COLMAP
@pytest.mark.parametrize("fmt", ["colmap-bin", "colmap-text"])
def test_colmap_round_trip(out, tmp_path, fmt):
    import pycolmap

    res = export_output(out, fmt, tmp_path / "c")[fmt]
    rec = pycolmap.Reconstruction(str(tmp_path / "c" / "sparse" / "0"))
    ext = ".bin" if fmt == "colmap-bin" else ".txt"
    assert (tmp_path / "c" / "sparse" / "0" / f"images{ext}").is_file()
    orig = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    assert rec.num_images() == orig.num_images() == 6 and rec.num_points3D() == orig.num_points3D()
    for iid, im in orig.images.items():
        e = rec.images[iid]
        assert e.name == im.name
        assert np.allclose(e.cam_from_world().matrix(), im.cam_from_world().matrix(), atol=1e-12)
        assert (tmp_path / "c" / "images" / im.name).is_file()  # images placed, prompt included
    assert res["images"] == 6
    for cid, cam in orig.cameras.items():
        assert rec.cameras[cid].model_name == cam.model_name
        assert np.allclose(rec.cameras[cid].params, cam.params)


def test_colmap_canonical_frame(out, tmp_path):
    import pycolmap

    export_output(out, "colmap-bin", tmp_path / "c", frame="canonical", object_size=0.2, link_images=True)
    rec = pycolmap.Reconstruction(str(tmp_path / "c" / "sparse" / "0"))
    src = load_source(out)
    f = make_frame(src.points, "canonical", object_size=0.2)
    for v in src.views:
        R, t = f.pose(v.R, v.t)
        M = rec.find_image_with_name(v.name).cam_from_world().matrix()
        assert np.allclose(M[:, :3], R, atol=1e-9) and np.allclose(M[:, 3], t, atol=1e-9)
    assert (tmp_path / "c" / "images" / "000.png").is_symlink()
    pts = np.array([p.xyz for p in rec.points3D.values()])
    assert diameter(pts[inlier_mask(pts)]) == pytest.approx(0.2, rel=1e-6)


# ----------------------------------------------------------------------------------------- nerfstudio
@pytest.mark.parametrize("keep", [False, True])
def test_nerfstudio_round_trip(out, tmp_path, keep):
    res = export_output(out, "nerfstudio", tmp_path / "ns", keep_coords=keep)["nerfstudio"]
    d = tmp_path / "ns"
    tj = json.loads((d / "transforms.json").read_text())
    poses = model_poses(out)
    A = np.eye(4)
    if not keep:
        A[:3] = NERFSTUDIO_APPLIED_TRANSFORM
    assert np.allclose(np.asarray(tj["applied_transform"]), A[:3])
    assert res["frames"] == len(tj["frames"]) == 5 and res["masks"]  # the prompt is not a frame
    assert tj["camera_model"] == "OPENCV" and tj["w"] == 160 and tj["h"] == 120
    assert tj["fl_x"] == 150.0 and tj["cx"] == 80.0 and tj["k1"] == 0.0
    for fr in tj["frames"]:
        name = Path(fr["file_path"]).name
        T = np.linalg.inv(A) @ np.asarray(fr["transform_matrix"])
        R, t = cam_from_world_opencv(T)
        assert np.allclose(R, poses[name][0], atol=1e-6) and np.allclose(t, poses[name][1], atol=1e-6)
        img = Image.open(d / fr["file_path"])
        mk = np.asarray(Image.open(d / fr["mask_path"]))
        assert mk.shape == (img.height, img.width) and mk.dtype == np.uint8
        assert set(np.unique(mk)) <= {0, 255}
        # white = object: the mask equals OUT/masks
        assert np.array_equal(mk > 0, np.asarray(Image.open(out / "masks" / name)) > 0)
    pts, cols = read_ply(d / tj["ply_file_path"])
    src = load_source(out)
    keep_m = inlier_mask(src.points)
    assert np.allclose(pts, src.points[keep_m] @ A[:3, :3].T, atol=1e-5) and cols is not None


def test_nerfstudio_axis_convention_hand_computed(tmp_path):
    """An object 2 units in front of an identity OpenCV camera; nerfstudio (OpenGL axes, z-up world)."""
    K = np.array([[100.0, 0, 32], [0, 100.0, 24], [0, 0, 1]])
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(300, 3)) * 0.05 + [0.0, 0.0, 2.0]
    cols = rng.integers(0, 255, (300, 3)).astype(np.uint8)
    R1, t1 = look_at(np.array([0.5, 0.0, 0.3]), np.array([0.0, 0.0, 2.0]))
    views = [ViewSpec("a.png", K, 64, 48, np.eye(3), np.zeros(3)), ViewSpec("b.png", K, 64, 48, R1, t1)]
    o = write_output(tmp_path / "OUT", tmp_path / "images", views, pts, cols)
    X = np.array([0.1, -0.05, 2.0])  # projects to u = 100 * 0.05 + 32 = 37, v = 100 * -0.025 + 24 = 21.5
    u, v = 37.0, 21.5
    # keep_coords: the camera-to-world of the identity camera is diag(1, -1, -1, 1): it looks along its -z
    export_output(o, "nerfstudio", tmp_path / "k", keep_coords=True)
    tj = json.loads((tmp_path / "k" / "transforms.json").read_text())
    fa = next(f for f in tj["frames"] if f["file_path"].endswith("a.png"))
    assert np.allclose(fa["transform_matrix"], np.diag([1.0, -1, -1, 1]))
    assert on_ray(*nerfstudio_ray(fa, tj, u, v), X)
    # default: world turned to (x, z, -y): the object is at +y, the camera looks along +y, its up is +z
    export_output(o, "nerfstudio", tmp_path / "d")
    tj = json.loads((tmp_path / "d" / "transforms.json").read_text())
    fa = next(f for f in tj["frames"] if f["file_path"].endswith("a.png"))
    T = np.asarray(fa["transform_matrix"])
    assert np.allclose(T, [[1, 0, 0, 0], [0, 0, -1, 0], [0, 1, 0, 0], [0, 0, 0, 1]])
    assert np.allclose(-T[:3, 2], [0, 1, 0]) and np.allclose(T[:3, 1], [0, 0, 1])
    X_saved = np.array([0.1, 2.0, 0.05])
    assert on_ray(*nerfstudio_ray(fa, tj, u, v), X_saved)
    # and for the second (general) camera every point lies on its pixel's ray
    fb = next(f for f in tj["frames"] if f["file_path"].endswith("b.png"))
    for P in pts[:20]:
        Xc = R1 @ P + t1
        ub, vb = K[0, 0] * Xc[0] / Xc[2] + K[0, 2], K[1, 1] * Xc[1] / Xc[2] + K[1, 2]
        assert on_ray(*nerfstudio_ray(fb, tj, ub, vb), NERFSTUDIO_APPLIED_TRANSFORM[:, :3] @ P)


def test_nerfstudio_include_prompt_per_frame_intrinsics(out, tmp_path):
    export_output(out, "nerfstudio", tmp_path / "ns", include_prompt=True, link_images=True)
    tj = json.loads((tmp_path / "ns" / "transforms.json").read_text())
    assert len(tj["frames"]) == 6 and "fl_x" not in tj  # two cameras -> intrinsics per frame
    pf = next(f for f in tj["frames"] if f["file_path"] == "images/prompt.png")
    assert pf["w"] == 80 and pf["fl_x"] == 110.0 and pf["camera_model"] == "OPENCV"
    assert (tmp_path / "ns" / "images" / "prompt.png").is_symlink()


# ---------------------------------------------------------------------------------------- instant-ngp
def test_instant_ngp_keep_coords_round_trip(out, tmp_path):
    export_output(out, "instant-ngp", tmp_path / "n", keep_coords=True)
    tj = json.loads((tmp_path / "n" / "transforms.json").read_text())
    poses = model_poses(out)
    for key in (
        "camera_angle_x",
        "camera_angle_y",
        "fl_x",
        "fl_y",
        "k1",
        "k2",
        "p1",
        "p2",
        "cx",
        "cy",
        "w",
        "h",
        "aabb_scale",
        "frames",
    ):
        assert key in tj
    assert tj["camera_angle_x"] == pytest.approx(2 * np.arctan(160 / 300)) and tj["aabb_scale"] == 32
    assert len(tj["frames"]) == 5
    for fr in tj["frames"]:
        assert fr["file_path"].startswith("./images/") and fr["sharpness"] > 0
        assert (tmp_path / "n" / fr["file_path"]).is_file()
        R, t = cam_from_world_opencv(fr["transform_matrix"])
        name = Path(fr["file_path"]).name
        assert np.allclose(R, poses[name][0], atol=1e-6) and np.allclose(t, poses[name][1], atol=1e-6)


def test_instant_ngp_recentring_like_colmap2nerf(out, tmp_path):
    export_output(out, "instant-ngp", tmp_path / "n", alpha_masks=True)
    tj = json.loads((tmp_path / "n" / "transforms.json").read_text())
    tr = tj["popesfm"]["ngp_transform"]
    s, Rw, off = tr["scale"], np.asarray(tr["R"]), np.asarray(tr["offset"])
    assert np.isclose(np.linalg.det(Rw), 1.0)
    poses = model_poses(out)
    Ts = [np.asarray(f["transform_matrix"]) for f in tj["frames"]]
    # (4) mean camera distance to the origin is 4
    assert np.mean([np.linalg.norm(T[:3, 3]) for T in Ts]) == pytest.approx(4.0)
    # (2) the summed camera up vectors point along +z
    up = np.sum([T[:3, 1] for T in Ts], axis=0)
    assert np.allclose(up / np.linalg.norm(up), [0, 0, 1], atol=1e-9)
    # (3) every camera looks at the object centre (the fake scene's look-at point) -> it is the new origin
    src = load_source(out)
    prompt = next(v for v in src.views if v.is_prompt)
    assert np.allclose(prompt.R, np.eye(3)) and np.allclose(prompt.t, 0)
    gt = json.loads((Path(src.report["images_dir"]).parent / "gt.json").read_text())
    obj_origin_world = MODEL_SCALE * gt_pose(gt["prompt"])[1]  # object origin in the model world
    X_ngp = s * (Rw @ obj_origin_world - off)
    assert np.linalg.norm(X_ngp) < 1e-3
    # undoing the documented transform gives the poses back
    for fr, T in zip(tj["frames"], Ts):
        T0 = np.eye(4)
        T0[:3, :3] = Rw.T @ T[:3, :3]
        T0[:3, 3] = Rw.T @ (T[:3, 3] / s + off)
        R, t = cam_from_world_opencv(T0)
        name = Path(fr["file_path"]).name
        assert np.allclose(R, poses[name][0], atol=1e-6) and np.allclose(t, poses[name][1], atol=1e-6)
        # alpha masks: RGBA images whose alpha is the object mask
        rgba = np.asarray(Image.open(tmp_path / "n" / fr["file_path"]))
        assert rgba.shape[2] == 4
        assert np.array_equal(rgba[..., 3] > 0, np.asarray(Image.open(out / "masks" / name)) > 0)


def test_instant_ngp_ray_convention_after_reorientation(tmp_path):
    """Points lie on the rays of the pixels they project to, in instant-ngp's (reoriented) coordinates."""
    K = np.array([[120.0, 0, 40], [0, 120.0, 30], [0, 0, 1]])
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(200, 3)) * 0.1 + [0.0, 0.0, 2.0]
    cols = np.full((200, 3), 128, np.uint8)
    views = []
    for i, az in enumerate([0.0, 0.6, 1.2]):
        c = np.array([2 * np.sin(az), -0.5, 2 - 2 * np.cos(az)])
        views.append(ViewSpec(f"{i}.png", K, 80, 60, *look_at(c, np.array([0.0, 0.0, 2.0]))))
    o = write_output(tmp_path / "OUT", tmp_path / "images", views, pts, cols)
    export_output(o, "instant-ngp", tmp_path / "n")
    tj = json.loads((tmp_path / "n" / "transforms.json").read_text())
    tr = tj["popesfm"]["ngp_transform"]
    for fr, spec in zip(tj["frames"], views):
        for P in pts[:10]:
            Xc = spec.R @ P + spec.t
            u, v = K[0, 0] * Xc[0] / Xc[2] + K[0, 2], K[1, 1] * Xc[1] / Xc[2] + K[1, 2]
            X_ngp = tr["scale"] * (np.asarray(tr["R"]) @ P - np.asarray(tr["offset"]))
            assert on_ray(*nerfstudio_ray(fr, tj, u, v), X_ngp)
    # the three cameras look at (0, 0, 2): it becomes the origin
    X0 = tr["scale"] * (np.asarray(tr["R"]) @ [0, 0, 2.0] - np.asarray(tr["offset"]))
    assert np.linalg.norm(X0) < 1e-4


def test_ngp_world_transform_opposite_up_is_deterministic():
    # cameras upside down in colmap2nerf's permuted frame: the up vector is -z -> a fixed 180 degree turn
    T = c2w_opengl(np.eye(3), np.zeros(3))
    s1, R1, _ = ngp_world_transform([T, T])
    s2, R2, _ = ngp_world_transform([T, T])
    assert np.array_equal(R1, R2) and np.isclose(np.linalg.det(R1), 1.0) and s1 == 1.0


# ------------------------------------------------------------------------------------------------ PLY
def test_ply_export_cleans_and_downsamples(out, tmp_path):
    o3d = pytest.importorskip("open3d")
    src = load_source(out)
    r = export_output(out, "ply", tmp_path / "p")["ply"]
    pc = o3d.io.read_point_cloud(str(tmp_path / "p" / "points.ply"))
    P = np.asarray(pc.points)
    assert len(P) == r["points"] == inlier_mask(src.points).sum() and pc.has_colors()
    assert np.allclose(np.asarray(pc.colors), 200 / 255, atol=1e-6)
    r2 = export_output(out, "ply", tmp_path / "p2", voxel_size=0.08, frame="canonical")["ply"]  # diameters
    assert r2["points"] < r["points"] / 3
    Q = np.asarray(o3d.io.read_point_cloud(str(tmp_path / "p2" / "points.ply")).points)
    assert np.abs(Q).max() <= 0.6  # canonical frame: diameter 1, centred


def test_ply_removes_a_far_outlier(tmp_path):
    pytest.importorskip("open3d")
    K = np.array([[100.0, 0, 32], [0, 100.0, 24], [0, 0, 1]])
    rng = np.random.default_rng(0)
    pts = np.concatenate([rng.normal(size=(300, 3)) * 0.05 + [0, 0, 2.0], [[0.3, 0.2, 2.5]]])
    R1, t1 = look_at(np.array([0.4, 0.0, 0.2]), np.array([0.0, 0.0, 2.0]))
    views = [ViewSpec("a.png", K, 64, 48, np.eye(3), np.zeros(3)), ViewSpec("b.png", K, 64, 48, R1, t1)]
    o = write_output(tmp_path / "OUT", tmp_path / "images", views, pts, np.zeros((301, 3), np.uint8))
    n_in = load_source(o).points.shape[0]
    export_output(o, "ply", tmp_path / "p")
    from popesfm.io import import_open3d

    P = np.asarray(import_open3d().io.read_point_cloud(str(tmp_path / "p" / "points.ply")).points)
    assert len(P) < n_in and np.linalg.norm(P - [0.3, 0.2, 2.5], axis=1).min() > 0.1


def test_missing_open3d_gives_one_line_error(out, tmp_path, monkeypatch):
    import builtins

    real_import = builtins.__import__

    def fake_import(name, *a, **k):
        if name == "open3d":
            raise OSError("libusb-1.0.so.0: cannot open shared object file: No such file or directory")
        return real_import(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", fake_import)
    with pytest.raises(ExportError, match="libusb-1.0") as ei:
        export_output(out, "ply", tmp_path / "p")
    assert "\n" not in str(ei.value)


# ---------------------------------------------------------------------------------------- BOP / OnePose
def _gt_relative(gt: dict) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """GT object(= prompt frame)-to-camera poses in metric units: T_i @ inv(T_prompt)."""
    Tp = se3(*gt_pose(gt["prompt"]))
    return {
        e["name"]: tuple((lambda T: (T[:3, :3], T[:3, 3]))(se3(*gt_pose(e)) @ np.linalg.inv(Tp))) for e in gt["images"]
    }


def _check_bop(root: Path, gt: dict, object_size: float, tol_scale: float):
    info = json.loads((root / "export_info.json").read_text())
    assert info["units"] == "mm"
    scene = root / "test" / "000001"
    sg = json.loads((scene / "scene_gt.json").read_text())
    sc = json.loads((scene / "scene_camera.json").read_text())
    rel = _gt_relative(gt)
    diam_gt = float(np.linalg.norm(np.asarray(gt["object"]["bbox_max"]) - np.asarray(gt["object"]["bbox_min"])))
    metric = object_size / diam_gt  # metres per GT unit
    for im_id, name in info["images"].items():
        e = next(x for x in gt["images"] if x["name"] == name)
        R = np.asarray(sg[im_id][0]["cam_R_m2c"]).reshape(3, 3)
        t = np.asarray(sg[im_id][0]["cam_t_m2c"])
        Rg, tg = rel[name]
        assert np.allclose(R, Rg, atol=1e-6)
        # the documented scale maps model units to mm exactly; the model is the GT times MODEL_SCALE
        assert np.allclose(t / info["scale"], MODEL_SCALE * tg, atol=1e-6)
        # and the metric translation matches the GT one (diameter measured on the cloud vs the GT box)
        assert np.allclose(t / 1000.0, metric * tg, rtol=tol_scale, atol=tol_scale * np.linalg.norm(metric * tg))
        assert np.allclose(np.asarray(sc[im_id]["cam_K"]).reshape(3, 3), e["K"])
        assert (scene / "rgb" / f"{int(im_id):06d}.png").is_file()
        mk = np.asarray(Image.open(scene / "mask_visib" / f"{int(im_id):06d}_000000.png")) > 0
        gm = np.asarray(Image.open(Path(gt["_dir"]) / e["mask"])) > 0
        assert np.array_equal(mk, gm)
    mi = json.loads((root / "models_info.json").read_text())["1"]
    assert mi["diameter"] == pytest.approx(1000 * object_size, rel=1e-6)


def test_bop_matches_ground_truth(scene, out, tmp_path):
    gt = json.loads((scene / "gt.json").read_text())
    gt["_dir"] = str(scene)
    export_output(out, "bop", tmp_path / "bop", object_size=0.3)
    _check_bop(tmp_path / "bop", gt, 0.3, tol_scale=0.01)
    targets = json.loads((tmp_path / "bop" / "test_targets_bop19.json").read_text())
    assert targets[0] == {"im_id": 0, "inst_count": 1, "obj_id": 1, "scene_id": 1} and len(targets) == 5
    gi = json.loads((tmp_path / "bop" / "test" / "000001" / "scene_gt_info.json").read_text())
    assert gi["0"][0]["px_count_visib"] > 100 and len(gi["0"][0]["bbox_obj"]) == 4


def test_bop_canonical_frame_box_extents(scene, out, tmp_path):
    """In the canonical frame the axes follow the box's edges: models_info sizes = the box's extents."""
    export_output(out, "bop", tmp_path / "bop", frame="canonical", object_size=0.3)
    mi = json.loads((tmp_path / "bop" / "models_info.json").read_text())["1"]
    size = np.array([mi["size_x"], mi["size_y"], mi["size_z"]])
    box = BOX_MAX - BOX_MIN
    expected = 1000 * 0.3 * box / np.linalg.norm(box)  # mm, x longest first
    assert np.allclose(size, expected, rtol=0.02)
    # relative rotations between views are still the GT ones
    gt = json.loads((scene / "gt.json").read_text())
    sg = json.loads((tmp_path / "bop" / "test" / "000001" / "scene_gt.json").read_text())
    Ra, Rb = (np.asarray(sg[k][0]["cam_R_m2c"]).reshape(3, 3) for k in ("0", "3"))
    Ga, Gb = gt_pose(gt["images"][0])[0], gt_pose(gt["images"][3])[0]
    assert np.allclose(Rb @ Ra.T, Gb @ Ga.T, atol=1e-6)
    info = json.loads((tmp_path / "bop" / "export_info.json").read_text())
    assert info["frame"]["name"] == "canonical"


def test_bop_object_units_without_size(out, tmp_path):
    export_output(out, "bop", tmp_path / "bop", frame="canonical", obj_id=7, scene_id=3)
    info = json.loads((tmp_path / "bop" / "export_info.json").read_text())
    assert info["units"].startswith("object diameters") and info["obj_id"] == 7
    sg = json.loads((tmp_path / "bop" / "test" / "000003" / "scene_gt.json").read_text())
    assert sg["0"][0]["obj_id"] == 7
    assert json.loads((tmp_path / "bop" / "models_info.json").read_text())["7"]["diameter"] == pytest.approx(1.0)


def test_onepose_matches_ground_truth(scene, out, tmp_path):
    gt = json.loads((scene / "gt.json").read_text())
    export_output(out, "onepose", tmp_path / "op", object_size=0.3)
    root = tmp_path / "op" / "popesfm-1"
    info = json.loads((tmp_path / "op" / "export_info.json").read_text())
    assert info["units"] == "m"
    rel = _gt_relative(gt)
    metric = 0.3 / np.linalg.norm(BOX_MAX - BOX_MIN)
    for i, name in info["images"].items():
        T = np.loadtxt(root / "poses_ba" / f"{i}.txt")
        assert T.shape == (4, 4) and np.allclose(T[3], [0, 0, 0, 1])
        Rg, tg = rel[name]
        assert np.allclose(T[:3, :3], Rg, atol=1e-6)
        assert np.allclose(T[:3, 3] / info["scale"], MODEL_SCALE * tg, atol=1e-6)
        assert np.allclose(T[:3, 3], metric * tg, rtol=0.01, atol=0.01 * np.linalg.norm(metric * tg))
        K = np.loadtxt(root / "intrin_ba" / f"{i}.txt")
        assert np.allclose(K, next(e for e in gt["images"] if e["name"] == name)["K"])
        assert Image.open(root / "color" / f"{i}.png").size == (160, 120)
    corners = np.loadtxt(tmp_path / "op" / "box3d_corners.txt")
    assert corners.shape == (8, 3)
    assert (root / "intrinsics.txt").read_text().startswith("fx: 150.0")
    # the exported (axis-aligned, prompt frame) box is the box of the GT corners in the prompt frame, up to
    # the few extreme points the outlier removal trims (3 % of the size)
    Tp = se3(*gt_pose(gt["prompt"]))
    C = metric * (np.asarray(gt["object"]["corners"]) @ Tp[:3, :3].T + Tp[:3, 3])
    assert np.allclose(corners.min(0), C.min(0), atol=0.03 * 0.3)
    assert np.allclose(corners.max(0), C.max(0), atol=0.03 * 0.3)
    assert np.allclose(corners[6] - corners[0], corners.max(0) - corners.min(0))  # OnePose corner order


@pytest.fixture(scope="module")
def synth_out(tmp_path_factory):
    """A real popesfm.synthetic scene and its perfect reconstruction (when the generator is present)."""
    synthetic = pytest.importorskip("popesfm.synthetic")
    root = tmp_path_factory.mktemp("synth")
    synthetic.generate_scene(root / "scene", synthetic.SceneConfig(views=4, seed=2, width=320, height=240))
    return root / "scene", output_from_gt(root / "scene", root / "OUT", model_scale=MODEL_SCALE)


def test_bop_and_onepose_on_synthetic_scene(synth_out, tmp_path):
    scene, o = synth_out
    gt = json.loads((scene / "gt.json").read_text())
    gt["_dir"] = str(scene)
    size = 0.25
    export_output(o, "bop,onepose", tmp_path / "x", object_size=size)
    _check_bop(tmp_path / "x" / "bop", gt, size, tol_scale=0.01)
    info = json.loads((tmp_path / "x" / "onepose" / "export_info.json").read_text())
    rel = _gt_relative(gt)
    for i, name in info["images"].items():
        T = np.loadtxt(tmp_path / "x" / "onepose" / "popesfm-1" / "poses_ba" / f"{i}.txt")
        assert np.allclose(T[:3, :3], rel[name][0], atol=1e-6)
        assert np.allclose(T[:3, 3] / info["scale"], MODEL_SCALE * rel[name][1], atol=1e-6)


# -------------------------------------------------------------------------------------- distortion, ids
def test_undistort_maps_follow_the_camera_model():
    import pycolmap

    cam = pycolmap.Camera.create_from_model_name(1, "SIMPLE_RADIAL", 100.0, 64, 48)
    cam.params = [100.0, 32.0, 24.0, -0.2]
    mx, my = undistort_maps(cam)
    i, j = 60, 40  # pixel index in the pinhole image -> COLMAP coords (60.5, 40.5)
    ray = np.array([(60.5 - 32) / 100, (40.5 - 24) / 100, 1.0])
    uv = cam.img_from_cam(ray)
    assert mx[j, i] == pytest.approx(uv[0] - 0.5, abs=1e-4) and my[j, i] == pytest.approx(uv[1] - 0.5, abs=1e-4)
    assert abs(mx[j, i] - (i)) > 0.5  # the distortion is not negligible there


def test_bop_undistorts_radial_views(scene, tmp_path):
    o = output_from_gt(scene, tmp_path / "OUT", model_scale=MODEL_SCALE, max_views=2)
    # give the views' camera a radial distortion (the images are not re-rendered: this tests the plumbing)
    import pycolmap

    rec = pycolmap.Reconstruction(str(o / "sparse" / "0"))
    for cid, cam in rec.cameras.items():
        if cam.model_name == "SIMPLE_RADIAL":
            p = list(cam.params)
            p[3] = 0.05
            cam.params = p
            rec.cameras[cid] = cam
    rec.write(str(o / "sparse" / "0"))
    export_output(o, "bop", tmp_path / "bop")
    info = json.loads((tmp_path / "bop" / "export_info.json").read_text())
    assert info["undistorted"] == ["000.png", "001.png"]
    a = np.asarray(Image.open(tmp_path / "bop" / "test" / "000001" / "rgb" / "000000.png"))
    b = np.asarray(Image.open(scene / "images" / "000.png"))
    assert a.shape == b.shape and not np.array_equal(a, b)


def test_image_ids_use_numeric_stems(tmp_path):
    from popesfm.export.bop import image_ids

    class V:
        def __init__(self, n):
            self.name = n

    assert image_ids([V("000008.jpg"), V("000012.jpg")]) == [8, 12]
    assert image_ids([V("a.png"), V("b.png")]) == [0, 1]
    assert image_ids([V("1.png"), V("01.png")]) == [0, 1]  # not distinct as integers


# ------------------------------------------------------------------------------------------- bad cases
def test_bad_cases(out, tmp_path):
    with pytest.raises(ExportError, match="unknown export format 'nerf'"):
        export_output(out, "nerf", tmp_path / "x")
    with pytest.raises(ExportError, match="unknown frame"):
        export_output(out, "ply", tmp_path / "x", frame="object")
    with pytest.raises(ExportError, match="does not apply"):
        export_output(out, "ply", tmp_path / "x", keep_coords=True)
    with pytest.raises(ExportError, match="positive"):
        export_output(out, "bop", tmp_path / "x", object_size=-1.0)
    with pytest.raises(MissingImagesError, match="no report.json"):
        export_output(tmp_path, "ply", tmp_path / "x")
    with pytest.raises(FileNotFoundError):
        export_output(tmp_path / "nope", "ply", tmp_path / "x")
    with pytest.raises(ExportError, match="must not be the output folder"):
        export_output(out, "ply", out)


def test_missing_images_and_empty_model(scene, tmp_path):
    import pycolmap

    s2 = tmp_path / "scene"
    shutil.copytree(scene, s2)
    o = output_from_gt(s2, tmp_path / "OUT", max_views=2)
    (s2 / "images" / "001.png").unlink()
    with pytest.raises(MissingImagesError, match=r"missing input image .*001\.png") as ei:
        export_output(o, "nerfstudio", tmp_path / "ns")
    assert "\n" not in str(ei.value)
    export_output(o, "ply", tmp_path / "p")  # needs no images
    # empty model: no registered image
    empty = tmp_path / "EMPTY"
    (empty / "sparse" / "0").mkdir(parents=True)
    pycolmap.Reconstruction().write(str(empty / "sparse" / "0"))
    (empty / "report.json").write_text(
        json.dumps({"version": 1, "images_dir": str(s2 / "images"), "prompt": None, "views": []})
    )
    with pytest.raises(ExportError, match="empty"):
        export_output(empty, "colmap-bin", tmp_path / "c")
    # the prompt alone is registered: nothing for nerfstudio, fine for COLMAP
    only_prompt = output_from_gt(s2, tmp_path / "OUT1", max_views=1)
    rec = pycolmap.Reconstruction(str(only_prompt / "sparse" / "0"))
    rec.deregister_frame(rec.find_image_with_name("000.png").frame_id)
    rec.write(str(only_prompt / "sparse" / "0"))
    with pytest.raises(ExportError, match="besides the prompt"):
        export_output(only_prompt, "nerfstudio", tmp_path / "n1")


def test_canonical_needs_points(tmp_path):
    K = np.array([[100.0, 0, 32], [0, 100.0, 24], [0, 0, 1]])
    views = [ViewSpec("a.png", K, 64, 48, np.eye(3), np.zeros(3))]
    o = write_output(tmp_path / "OUT", tmp_path / "images", views, np.zeros((0, 3)), np.zeros((0, 3), np.uint8))
    with pytest.raises(ExportError, match="canonical frame needs the object's 3D points"):
        export_output(o, "nerfstudio", tmp_path / "n", frame="canonical")
    with pytest.raises(ExportError, match="no 3D points"):
        export_output(o, "ply", tmp_path / "p")
    export_output(o, "nerfstudio", tmp_path / "n2")  # the prompt frame needs no points


# ------------------------------------------------------------------------------------------------ CLI
def test_cli_export(out, tmp_path):
    from click.testing import CliRunner

    from popesfm.cli import main

    r = CliRunner().invoke(
        main,
        [
            "export",
            str(out),
            "--format",
            "nerfstudio,colmap-text",
            "--to",
            str(tmp_path / "e"),
            "--frame",
            "canonical",
            "--object-size",
            "0.3",
            "--link-images",
        ],
    )
    assert r.exit_code == 0, r.output
    assert (tmp_path / "e" / "nerfstudio" / "transforms.json").is_file()
    assert (tmp_path / "e" / "colmap-text" / "sparse" / "0" / "images.txt").is_file()
    assert "nerfstudio" in r.output
    r = CliRunner().invoke(main, ["export", str(out), "--format", "obj", "--to", str(tmp_path / "f")])
    assert r.exit_code == 2
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("popesfm: error: unknown export format 'obj'")
    r = CliRunner().invoke(main, ["export", str(tmp_path / "nope"), "--format", "ply", "--to", str(tmp_path / "g")])
    assert r.exit_code == 2 and "does not exist" in r.output and "Traceback" not in r.output
