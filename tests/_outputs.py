"""Build popesfm output folders (``OUT/``, layout of popesfm/sfm/state.py) with known poses, for tests.

* :func:`write_output` -- from explicit views (K, cam_from_world) and 3D points: writes the pycolmap
  model (trivial rigs / frames), ``report.json``, ``masks/``, and (optionally) renders the images by
  splatting the points, so images, masks and poses agree.
* :func:`fake_gt_scene` -- a tiny scene in the layout of ``popesfm synth`` (images/, prompt.png,
  gt_masks/, gt.json with ``cam_from_object`` poses), for when popesfm.synthetic is not at hand.
* :func:`output_from_gt` -- the "perfect reconstruction" of a scene with a gt.json: world = the prompt
  camera's frame scaled by ``model_scale`` (SfM has no metric scale), points sampled on the object's box.

Poses are ``cam_from_world`` ``(R, t)``, OpenCV axes, ``X_cam = R X_world + t``.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image
from scipy.spatial.transform import Rotation


@dataclass
class ViewSpec:
    name: str
    K: np.ndarray  # 3x3, COLMAP pixel convention
    width: int
    height: int
    R: np.ndarray  # cam_from_world
    t: np.ndarray
    model: str = "PINHOLE"  # PINHOLE | SIMPLE_RADIAL | SIMPLE_PINHOLE
    k: float = 0.0  # SIMPLE_RADIAL distortion


def look_at(center: np.ndarray, target: np.ndarray, up=(0.0, -1.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """cam_from_world of an OpenCV camera at ``center`` looking at ``target`` (image-up ~ ``-up``)."""
    z = np.asarray(target, float) - np.asarray(center, float)
    z /= np.linalg.norm(z)
    x = np.cross(-np.asarray(up, float), z)  # down x forward = right
    if np.linalg.norm(x) < 1e-8:
        x = np.cross(z, [1.0, 0, 0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return R, -R @ np.asarray(center, float)


def _camera(spec: ViewSpec, camera_id: int):
    import pycolmap

    fx, fy, cx, cy = spec.K[0, 0], spec.K[1, 1], spec.K[0, 2], spec.K[1, 2]
    if spec.model == "PINHOLE":
        params = [fx, fy, cx, cy]
    elif spec.model == "SIMPLE_PINHOLE":
        params = [fx, cx, cy]
    elif spec.model == "SIMPLE_RADIAL":
        params = [fx, cx, cy, spec.k]
    else:
        raise ValueError(spec.model)
    cam = pycolmap.Camera.create_from_model_name(camera_id, spec.model, float(fx), spec.width, spec.height)
    cam.params = params
    return cam


def render(spec: ViewSpec, points: np.ndarray, colors: np.ndarray, radius: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Splat points (z-buffer) into an (H, W, 3) image; mask = splatted pixels.  Pinhole projection."""
    H, W = spec.height, spec.width
    img = np.full((H, W, 3), 30, np.uint8)
    depth = np.full((H, W), np.inf)
    Xc = points @ spec.R.T + spec.t
    for X, c in zip(Xc, colors):
        if X[2] <= 1e-6:
            continue
        u = spec.K[0, 0] * X[0] / X[2] + spec.K[0, 2] - 0.5  # COLMAP -> pixel index
        v = spec.K[1, 1] * X[1] / X[2] + spec.K[1, 2] - 0.5
        iu, iv = int(round(u)), int(round(v))
        u0, u1 = max(iu - radius, 0), min(iu + radius + 1, W)
        v0, v1 = max(iv - radius, 0), min(iv + radius + 1, H)
        if u0 >= u1 or v0 >= v1:
            continue
        blk = depth[v0:v1, u0:u1]
        closer = X[2] < blk
        blk[closer] = X[2]
        img[v0:v1, u0:u1][closer] = c
    return img, np.isfinite(depth)


def write_output(
    out_dir: Path,
    images_dir: Path,
    views: list[ViewSpec],
    points: np.ndarray,
    colors: np.ndarray,
    prompt: ViewSpec | None = None,
    prompt_path: Path | None = None,
    render_images: bool = True,
    masks: dict[str, np.ndarray] | None = None,
    write_masks: bool = True,
) -> Path:
    """Write ``OUT/`` for the given views (and prompt) and points; returns ``out_dir``.

    With ``render_images`` the images (and masks, unless given) are rendered from the points into
    ``images_dir`` (and the prompt to ``prompt_path``).  Each camera gets its own pycolmap camera.
    """
    import pycolmap

    from popesfm.sfm.state import OutputLayout, atomic_write_json, write_model_atomic

    out_dir, images_dir = Path(out_dir), Path(images_dir)
    layout = OutputLayout(out_dir)
    images_dir.mkdir(parents=True, exist_ok=True)
    all_views = ([prompt] if prompt is not None else []) + list(views)
    if prompt is not None and prompt_path is None:
        prompt_path = out_dir.parent / f"{out_dir.name}_{prompt.name}"
    masks = dict(masks or {})
    rec = pycolmap.Reconstruction()
    obs: list[list[tuple[int, int]]] = [[] for _ in range(len(points))]
    cam_ids: dict[tuple, int] = {}
    for i, spec in enumerate(all_views):
        key = (spec.model, spec.width, spec.height, spec.k, tuple(np.asarray(spec.K).ravel()))
        if key not in cam_ids:  # views with identical intrinsics share one camera (as a mapper does)
            cam_ids[key] = len(cam_ids) + 1
            rec.add_camera_with_trivial_rig(_camera(spec, cam_ids[key]))
        cam = rec.cameras[cam_ids[key]]
        Xc = points @ spec.R.T + spec.t
        kp, idx = [], []
        for j, X in enumerate(Xc):
            if X[2] <= 1e-6:
                continue
            uv = cam.img_from_cam(X)
            if uv is not None and 0 <= uv[0] < spec.width and 0 <= uv[1] < spec.height:
                obs[j].append((i + 1, len(kp)))
                kp.append(uv)
                idx.append(j)
        image = pycolmap.Image(
            name=spec.name, keypoints=np.array(kp, float).reshape(-1, 2), camera_id=cam_ids[key], image_id=i + 1
        )
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(Rotation.from_matrix(spec.R).as_quat()), spec.t)
        rec.add_image_with_trivial_frame(image, pose)
        if render_images:
            img, mk = render(spec, points, colors)
            path = prompt_path if (prompt is not None and spec is prompt) else images_dir / spec.name
            Image.fromarray(img).save(path)
            masks.setdefault(spec.name, mk)
    for j, (X, c) in enumerate(zip(points, colors)):
        if len(obs[j]) >= 2:
            track = pycolmap.Track([pycolmap.TrackElement(iid, p2d) for iid, p2d in obs[j]])
            rec.add_point3D(X, track, np.asarray(c, np.uint8))
    write_model_atomic(rec, layout.sparse)
    if write_masks:
        for name, mk in masks.items():
            p = layout.mask_path(name)
            p.parent.mkdir(parents=True, exist_ok=True)
            Image.fromarray(np.where(mk, 255, 0).astype(np.uint8)).save(p)
    report = {
        "version": 1,
        "images_dir": str(images_dir.resolve()),
        "prompt": ({"name": prompt.name, "path": str(Path(prompt_path).resolve())} if prompt else None),
        "views": [
            {"name": v.name, "status": "registered", "reason": "", "num_inliers": 0, "seconds": {}} for v in views
        ],
        "totals": {
            "registered": len(views),
            "views": len(views),
            "points": rec.num_points3D(),
            "mean_track_length": 0.0,
            "mean_reprojection_error": 0.0,
            "seconds": 0.0,
        },
        "config": {},
        "finished": True,
    }
    atomic_write_json(layout.report, report)
    return out_dir


# ---------------------------------------------------------------------------------------------------
# gt.json scenes
# ---------------------------------------------------------------------------------------------------
BOX_MIN = np.array([-0.10, -0.06, -0.035])
BOX_MAX = np.array([0.10, 0.06, 0.035])


def box_surface_points(lo: np.ndarray, hi: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    """``n`` points uniformly on the surface of the box [lo, hi], plus its 8 corners."""
    rng = np.random.default_rng(seed)
    size = hi - lo
    areas = np.array([size[1] * size[2], size[0] * size[2], size[0] * size[1]])
    face_axis = rng.choice(3, size=n, p=areas / areas.sum())
    P = lo + rng.random((n, 3)) * size
    side = rng.integers(0, 2, n)
    P[np.arange(n), face_axis] = np.where(side == 1, hi[face_axis], lo[face_axis])
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    return np.concatenate([P, corners])


def _pose_json(R, t):
    return {"R": np.asarray(R).tolist(), "t": np.asarray(t).ravel().tolist()}


def fake_gt_scene(root: Path, n_views: int = 5, size: tuple[int, int] = (160, 120), seed: int = 0) -> Path:
    """A small scene in ``popesfm synth``'s layout: the object is a box of three different extents."""
    root = Path(root)
    (root / "images").mkdir(parents=True, exist_ok=True)
    (root / "gt_masks").mkdir(exist_ok=True)
    W, H = size
    K = np.array([[150.0, 0, W / 2], [0, 150.0, H / 2], [0, 0, 1]])
    pts = box_surface_points(BOX_MIN, BOX_MAX, 3000, seed)
    rng = np.random.default_rng(seed)
    face_col = rng.integers(40, 255, (6, 3))
    # colour by the face the point is on (+ texture noise)
    d = np.stack([np.abs(pts - BOX_MIN), np.abs(pts - BOX_MAX)], 1).reshape(len(pts), 6)
    cols = np.clip(face_col[np.argmin(d, 1)] + rng.integers(-30, 30, (len(pts), 3)), 0, 255).astype(np.uint8)
    entries = []

    def view(name, az, el, r, KK, w, h):
        c = r * np.array([np.cos(el) * np.sin(az), -np.sin(el), -np.cos(el) * np.cos(az)])
        R, t = look_at(c, np.zeros(3))
        spec = ViewSpec(name, KK, w, h, R, t)
        img, mk = render(spec, pts, cols)
        ys, xs = np.nonzero(mk)
        return spec, img, mk, [float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1)]

    for i in range(n_views):
        az = 2 * np.pi * i / n_views + 0.3
        spec, img, mk, box = view(f"{i:03d}.png", az, 0.35 + 0.1 * (i % 2), 0.6, K, W, H)
        Image.fromarray(img).save(root / "images" / spec.name)
        Image.fromarray(np.where(mk, 255, 0).astype(np.uint8)).save(root / "gt_masks" / spec.name)
        entries.append(
            {
                "name": spec.name,
                "width": W,
                "height": H,
                "K": K.tolist(),
                "cam_from_object": _pose_json(spec.R, spec.t),
                "mask": f"gt_masks/{spec.name}",
                "box": box,
                "visible_fraction": 1.0,
            }
        )
    Kp = np.array([[110.0, 0, 40.0], [0, 110.0, 40.0], [0, 0, 1]])
    pspec, pimg, pmk, pbox = view("prompt.png", 0.9, 0.5, 0.5, Kp, 80, 80)
    Image.fromarray(pimg).save(root / "prompt.png")
    Image.fromarray(np.where(pmk, 255, 0).astype(np.uint8)).save(root / "gt_masks" / "prompt.png")
    corners = np.array(
        [
            [x, y, z]
            for x in (BOX_MIN[0], BOX_MAX[0])
            for y in (BOX_MIN[1], BOX_MAX[1])
            for z in (BOX_MIN[2], BOX_MAX[2])
        ]
    )
    gt = {
        "images": entries,
        "prompt": {
            "name": "prompt.png",
            "width": 80,
            "height": 80,
            "K": Kp.tolist(),
            "cam_from_object": _pose_json(pspec.R, pspec.t),
            "mask": "gt_masks/prompt.png",
            "box": pbox,
            "visible_fraction": 1.0,
        },
        "object": {
            "bbox_min": BOX_MIN.tolist(),
            "bbox_max": BOX_MAX.tolist(),
            "corners": corners.tolist(),
            "diameter": float(np.linalg.norm(BOX_MAX - BOX_MIN)),
        },
    }
    (root / "gt.json").write_text(json.dumps(gt, indent=1))
    return root


def load_gt_json(scene: Path) -> dict:
    """gt.json as a dict (via popesfm.synthetic.load_gt when it returns one, else the file)."""
    return json.loads((Path(scene) / "gt.json").read_text())


def gt_pose(entry: dict) -> tuple[np.ndarray, np.ndarray]:
    p = entry["cam_from_object"]
    return np.asarray(p["R"], float), np.asarray(p["t"], float)


def output_from_gt(
    scene: Path,
    out_dir: Path,
    model_scale: float = 0.5,
    camera_model: str = "SIMPLE_RADIAL",
    n_points: int = 3000,
    seed: int = 0,
    max_views: int | None = None,
) -> Path:
    """The perfect ``OUT/`` of a gt.json scene (see module docstring); images stay in ``scene/images``.

    World = the prompt camera's frame times ``model_scale``: for a view with ``cam_from_object``
    ``(R_i, t_i)`` and the prompt's ``(R_p, t_p)``, ``cam_from_world = (R_i R_p^T, s (t_i - R_i R_p^T t_p))``.
    """
    scene = Path(scene)
    gt = load_gt_json(scene)
    Rp, tp = gt_pose(gt["prompt"])
    s = float(model_scale)

    def spec(e, model):
        Ri, ti = gt_pose(e)
        R = Ri @ Rp.T
        return ViewSpec(
            e["name"], np.asarray(e["K"], float), int(e["width"]), int(e["height"]), R, s * (ti - R @ tp), model=model
        )

    entries = gt["images"][:max_views] if max_views else gt["images"]
    views = [spec(e, camera_model) for e in entries]
    prompt = spec(gt["prompt"], "PINHOLE")
    lo, hi = np.asarray(gt["object"]["bbox_min"], float), np.asarray(gt["object"]["bbox_max"], float)
    P_obj = box_surface_points(lo, hi, n_points, seed)
    P_world = s * (P_obj @ Rp.T + tp)
    colors = np.full((len(P_world), 3), 200, np.uint8)
    masks = {}
    for e in list(entries) + [gt["prompt"]]:
        if e.get("mask") and (scene / e["mask"]).is_file():
            masks[e["name"]] = np.asarray(Image.open(scene / e["mask"]).convert("L")) > 127
    return write_output(
        out_dir,
        scene / "images",
        views,
        P_world,
        colors,
        prompt=prompt,
        prompt_path=scene / "prompt.png",
        render_images=False,
        masks=masks,
    )


def copy_scene(scene: Path, dst: Path) -> Path:
    shutil.copytree(scene, dst)
    return dst
