"""``nerfstudio`` and ``instant-ngp``: ``transforms.json`` + images (+ object masks).

Both files hold, per frame, a **camera-to-world** 4x4 ``transform_matrix`` in the NeRF / OpenGL camera
convention (x right, y up, z backwards: the camera looks along its -z), i.e.
``c2w_opengl = inv([R | t]) @ diag(1, -1, -1, 1)`` for a model pose ``cam_from_world = (R, t)`` in
OpenCV axes.  Intrinsics are the COLMAP ones unchanged (``cx``, ``cy`` in COLMAP's pixel convention,
which is also the one both tools use: pixel (i, j) is sampled at (i + 0.5, j + 0.5)).

By default only the input images are exported; the prompt crop (a view of its own with its own
intrinsics) is added with ``include_prompt=True`` (then intrinsics go per frame).

nerfstudio (``transforms.json`` as ``ns-process-data`` writes it from COLMAP)
    ``camera_model`` ("OPENCV" for the pinhole and radial COLMAP models, "OPENCV_FISHEYE" for the
    fisheye ones, as nerfstudio's own COLMAP converter maps them), ``fl_x``, ``fl_y``, ``cx``, ``cy``,
    ``w``, ``h``, ``k1``, ``k2``, ``p1``, ``p2`` (``k3``, ``k4`` for fisheye); frames with ``file_path``
    (``images/NAME``), ``transform_matrix``, ``mask_path`` (``masks/NAME.png``: 8-bit, 255 = object,
    0 = background, same size as the image -- nerfstudio samples only the non-zero pixels) and
    ``colmap_im_id``; ``applied_transform`` and ``ply_file_path`` (``sparse_pc.ply``, the cleaned
    object points in the same coordinates as the cameras).  World axes: like ``ns-process-data``, the
    world is turned so that z is up: ``applied_transform = [[1,0,0,0],[0,0,1,0],[0,-1,0,0]]`` maps the
    export frame (the prompt camera's OpenCV frame by default: y down) to the saved coordinates
    ``(x, z, -y)``.  With ``keep_coords=True`` the world stays the export frame and
    ``applied_transform`` is the identity.
instant-ngp (``transforms.json`` as ``scripts/colmap2nerf.py`` writes it)
    ``camera_angle_x``, ``camera_angle_y``, ``fl_x``, ``fl_y``, ``k1``, ``k2``, ``k3``, ``k4``, ``p1``,
    ``p2``, ``is_fisheye``, ``cx``, ``cy``, ``w``, ``h``, ``aabb_scale``; frames with ``file_path``
    (``./images/NAME``), ``sharpness`` (variance of the Laplacian of the grey image, as colmap2nerf) and
    ``transform_matrix``.  Unless ``keep_coords``, the scene is reoriented and rescaled exactly as
    colmap2nerf does: (1) world axes permuted to ``(y, x, -z)``; (2) rotated (smallest rotation) so that
    the sum of the cameras' up vectors becomes +z; (3) shifted so that the "centre of attention" -- the
    average of the closest points between every pair of optical axes, weighted by the squared sine of
    their angle, each point clamped to lie in front of both cameras -- is the origin; (4) scaled so that
    the mean camera distance to the origin is 4.  That similarity is written to the file as
    ``"popesfm": {"ngp_transform": {"scale", "R", "offset"}}`` with ``X_ngp = scale * (R @ X - offset)``,
    so that any point of the export frame can be brought into the NeRF's coordinates.  With
    ``alpha_masks=True`` the images are written as RGBA PNGs whose alpha is the object mask (instant-ngp
    then trains the background as transparent).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from ..io import write_ply
from .common import (
    ExportError,
    RegisteredView,
    Source,
    check_image_sizes,
    check_images,
    place_file,
    read_mask,
    read_rgb,
    write_json,
    write_mask_png,
    write_png,
)
from .frames import ExportFrame, inlier_mask

OPENCV_TO_OPENGL = np.diag([1.0, -1.0, -1.0, 1.0])
"""Right-multiplying an OpenCV camera-to-world by this gives the OpenGL/NeRF one (and vice versa)."""

NERFSTUDIO_APPLIED_TRANSFORM = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0], [0, -1.0, 0, 0]])
"""nerfstudio's ``applied_transform`` for COLMAP data: world ``(x, y, z) -> (x, z, -y)``."""

NGP_AXIS_PERMUTATION = np.array([[0.0, 1, 0], [1, 0, 0], [0, 0, -1]])
"""colmap2nerf's first world change: rows swapped x <-> y, then z negated."""


# ---------------------------------------------------------------------------------------------------
# Conventions
# ---------------------------------------------------------------------------------------------------
def c2w_opengl(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4x4 camera-to-world with OpenGL camera axes from ``cam_from_world`` ``(R, t)`` in OpenCV axes."""
    R = np.asarray(R, dtype=np.float64).reshape(3, 3)
    t = np.asarray(t, dtype=np.float64).reshape(3)
    T = np.eye(4)
    T[:3, :3] = R.T
    T[:3, 3] = -R.T @ t
    return T @ OPENCV_TO_OPENGL


def cam_from_world_opencv(c2w_gl: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`c2w_opengl`: ``(R, t)`` world-to-camera in OpenCV axes from a 4x4 (or 3x4) c2w.

    The rotation block of ``c2w_gl`` must be orthonormal (true for both exporters' matrices).
    """
    T = np.eye(4)
    T[:3, :] = np.asarray(c2w_gl, dtype=np.float64).reshape(-1, 4)[:3]
    C = T @ OPENCV_TO_OPENGL
    R = C[:3, :3].T
    return R, -R @ C[:3, 3]


def _nerfstudio_camera(cam: Any) -> dict[str, Any]:
    """Intrinsics as nerfstudio's COLMAP converter writes them (``parse_colmap_camera_params``)."""
    m = cam.model_name
    p = [float(x) for x in cam.params]
    out: dict[str, Any] = {"w": int(cam.width), "h": int(cam.height)}
    if m == "SIMPLE_PINHOLE":
        out.update(fl_x=p[0], fl_y=p[0], cx=p[1], cy=p[2], k1=0.0, k2=0.0, p1=0.0, p2=0.0)
        model = "OPENCV"
    elif m == "PINHOLE":
        out.update(fl_x=p[0], fl_y=p[1], cx=p[2], cy=p[3], k1=0.0, k2=0.0, p1=0.0, p2=0.0)
        model = "OPENCV"
    elif m == "SIMPLE_RADIAL":
        out.update(fl_x=p[0], fl_y=p[0], cx=p[1], cy=p[2], k1=p[3], k2=0.0, p1=0.0, p2=0.0)
        model = "OPENCV"
    elif m == "RADIAL":
        out.update(fl_x=p[0], fl_y=p[0], cx=p[1], cy=p[2], k1=p[3], k2=p[4], p1=0.0, p2=0.0)
        model = "OPENCV"
    elif m == "OPENCV":
        out.update(fl_x=p[0], fl_y=p[1], cx=p[2], cy=p[3], k1=p[4], k2=p[5], p1=p[6], p2=p[7])
        model = "OPENCV"
    elif m == "OPENCV_FISHEYE":
        out.update(fl_x=p[0], fl_y=p[1], cx=p[2], cy=p[3], k1=p[4], k2=p[5], k3=p[6], k4=p[7])
        model = "OPENCV_FISHEYE"
    elif m in ("SIMPLE_RADIAL_FISHEYE", "RADIAL_FISHEYE"):
        k2 = p[4] if m == "RADIAL_FISHEYE" else 0.0
        out.update(fl_x=p[0], fl_y=p[0], cx=p[1], cy=p[2], k1=p[3], k2=k2, k3=0.0, k4=0.0)
        model = "OPENCV_FISHEYE"
    else:
        raise ExportError(f"camera model {m} cannot be written for nerfstudio")
    out["camera_model"] = model
    return out


def _ngp_camera(cam: Any) -> dict[str, Any]:
    """Intrinsics as instant-ngp's colmap2nerf writes them."""
    m = cam.model_name
    p = [float(x) for x in cam.params]
    w, h = int(cam.width), int(cam.height)
    c: dict[str, Any] = {
        "w": w,
        "h": h,
        "k1": 0.0,
        "k2": 0.0,
        "k3": 0.0,
        "k4": 0.0,
        "p1": 0.0,
        "p2": 0.0,
        "is_fisheye": False,
    }
    if m == "SIMPLE_PINHOLE":
        c.update(fl_x=p[0], fl_y=p[0], cx=p[1], cy=p[2])
    elif m == "PINHOLE":
        c.update(fl_x=p[0], fl_y=p[1], cx=p[2], cy=p[3])
    elif m == "SIMPLE_RADIAL":
        c.update(fl_x=p[0], fl_y=p[0], cx=p[1], cy=p[2], k1=p[3])
    elif m == "RADIAL":
        c.update(fl_x=p[0], fl_y=p[0], cx=p[1], cy=p[2], k1=p[3], k2=p[4])
    elif m == "OPENCV":
        c.update(fl_x=p[0], fl_y=p[1], cx=p[2], cy=p[3], k1=p[4], k2=p[5], p1=p[6], p2=p[7])
    elif m == "OPENCV_FISHEYE":
        c.update(fl_x=p[0], fl_y=p[1], cx=p[2], cy=p[3], k1=p[4], k2=p[5], k3=p[6], k4=p[7], is_fisheye=True)
    elif m in ("SIMPLE_RADIAL_FISHEYE", "RADIAL_FISHEYE"):
        c.update(fl_x=p[0], fl_y=p[0], cx=p[1], cy=p[2], k1=p[3], is_fisheye=True)
        if m == "RADIAL_FISHEYE":
            c["k2"] = p[4]
    else:
        raise ExportError(f"camera model {m} cannot be written for instant-ngp")
    c["camera_angle_x"] = 2.0 * math.atan(w / (2.0 * c["fl_x"]))
    c["camera_angle_y"] = 2.0 * math.atan(h / (2.0 * c["fl_y"]))
    return c


_NGP_KEYS = (
    "camera_angle_x",
    "camera_angle_y",
    "fl_x",
    "fl_y",
    "k1",
    "k2",
    "k3",
    "k4",
    "p1",
    "p2",
    "is_fisheye",
    "cx",
    "cy",
    "w",
    "h",
)


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Smallest rotation taking direction ``a`` to direction ``b`` (Rodrigues, as colmap2nerf's rotmat).

    For exactly opposite directions (where colmap2nerf perturbs randomly) a 180 degree turn about an axis
    perpendicular to ``a`` is returned, deterministically.
    """
    a = np.asarray(a, float) / np.linalg.norm(a)
    b = np.asarray(b, float) / np.linalg.norm(b)
    v = np.cross(a, b)
    c = float(a @ b)
    if c < -1 + 1e-10:
        axis = np.cross(a, [1.0, 0, 0])
        if np.linalg.norm(axis) < 1e-6:
            axis = np.cross(a, [0, 1.0, 0])
        axis /= np.linalg.norm(axis)
        return 2.0 * np.outer(axis, axis) - np.eye(3)
    s = np.linalg.norm(v)
    K = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + K + K @ K * ((1 - c) / (s**2 + 1e-10))


def _closest_point_2_lines(oa, da, ob, db) -> tuple[np.ndarray, float]:
    """Midpoint of the closest points of two lines ``o + s d`` (s clamped to <= 0, i.e. in front of an
    OpenGL camera whose ``d`` is its +z) and the weight ``|da x db|^2`` (0 for parallel lines)."""
    da = da / np.linalg.norm(da)
    db = db / np.linalg.norm(db)
    c = np.cross(da, db)
    denom = float(c @ c)
    t = ob - oa
    ta = np.linalg.det(np.stack([t, db, c])) / (denom + 1e-10)
    tb = np.linalg.det(np.stack([t, da, c])) / (denom + 1e-10)
    ta, tb = min(ta, 0.0), min(tb, 0.0)
    return (oa + ta * da + ob + tb * db) * 0.5, denom


def ngp_world_transform(c2ws_gl: list[np.ndarray]) -> tuple[float, np.ndarray, np.ndarray]:
    """colmap2nerf's reorientation of OpenGL camera-to-worlds: returns ``(scale, R, offset)``.

    The new cameras are ``[R @ c2w[:3, :3] | scale * (R @ c2w[:3, 3] - offset)]``; a point maps as
    ``X_ngp = scale * (R @ X - offset)``.  See the module docstring for the four steps.
    """
    Rw = NGP_AXIS_PERMUTATION.copy()
    mats = [np.asarray(T, float) for T in c2ws_gl]
    up = np.sum([Rw @ T[:3, 1] for T in mats], axis=0)
    if np.linalg.norm(up) > 0:
        Rw = _rotation_between(up, np.array([0.0, 0.0, 1.0])) @ Rw
    origins = [Rw @ T[:3, 3] for T in mats]
    dirs = [Rw @ T[:3, 2] for T in mats]
    totp, totw = np.zeros(3), 0.0
    for i in range(len(mats)):
        for j in range(i + 1, len(mats)):
            p, w = _closest_point_2_lines(origins[i], dirs[i], origins[j], dirs[j])
            if w > 1e-5:
                totp += p * w
                totw += w
    offset = totp / totw if totw > 0 else np.zeros(3)
    avglen = float(np.mean([np.linalg.norm(o - offset) for o in origins]))
    scale = 4.0 / avglen if avglen > 0 else 1.0
    return scale, Rw, offset


# ---------------------------------------------------------------------------------------------------
# Shared pieces
# ---------------------------------------------------------------------------------------------------
def _mask_name(name: str) -> str:
    return name if name.lower().endswith(".png") else name + ".png"


def _prepare(src: Source, include_prompt: bool) -> list[RegisteredView]:
    views = src.select(include_prompt)
    check_images(views)
    check_image_sizes(views)
    names = [v.name for v in views]
    if len(set(names)) != len(names):
        raise ExportError("two exported views have the same file name (the prompt and an input image?)")
    return views


def _write_masks(views: list[RegisteredView], to: Path, required: bool) -> bool:
    """Write ``to/masks/NAME.png`` for every view (255 = object).  Returns whether masks were written.

    When some view has no mask in ``OUT/masks``: raise if ``required``, else write none (nerfstudio needs
    a mask for every frame or for none).
    """
    missing = [v.name for v in views if v.mask_path is None]
    if missing:
        if required:
            raise ExportError(
                f"no object mask for {missing[0]} (expected in OUT/masks/)"
                + (f" and {len(missing) - 1} more" if len(missing) > 1 else "")
            )
        return False
    for v in views:
        assert v.mask_path is not None  # every view has one (checked above)
        m = read_mask(v.mask_path)
        if m.shape != (int(v.camera.height), int(v.camera.width)):
            raise ExportError(
                f"mask {v.mask_path} is {m.shape[1]}x{m.shape[0]}, its image is {v.camera.width}x{v.camera.height}"
            )
        write_mask_png(to / "masks" / _mask_name(v.name), m)
    return True


def _intrinsics_layout(views: list[RegisteredView], cam_fn) -> tuple[dict[str, Any], dict[int, dict[str, Any]]]:
    """Shared intrinsics at the top level when all views have the same intrinsics, else per frame.

    Cameras are compared by value (model, size, parameters), not by camera id.
    """
    per = {int(v.camera.camera_id): cam_fn(v.camera) for v in views}
    distinct = {tuple(sorted(d.items())) for d in per.values()}
    if len(distinct) == 1:
        return next(iter(per.values())), {}
    return {}, per


# ---------------------------------------------------------------------------------------------------
# nerfstudio
# ---------------------------------------------------------------------------------------------------
def export_nerfstudio(
    src: Source,
    frame: ExportFrame,
    to: Path,
    link_images: bool = False,
    include_prompt: bool = False,
    keep_coords: bool = False,
    masks: bool = True,
    nb_neighbors: int = 20,
    std_ratio: float = 2.0,
) -> dict[str, Any]:
    """Write ``to/transforms.json``, ``to/images/``, ``to/masks/``, ``to/sparse_pc.ply`` for nerfstudio."""
    views = _prepare(src, include_prompt)
    A = np.eye(4)
    if not keep_coords:
        A[:3] = NERFSTUDIO_APPLIED_TRANSFORM
    top, per_cam = _intrinsics_layout(views, _nerfstudio_camera)
    have_masks = _write_masks(views, to, required=False) if masks else False
    frames = []
    for v in views:
        Rf, tf = frame.pose(v.R, v.t)
        T = A @ c2w_opengl(Rf, tf)
        place_file(v.image_path, to / "images" / v.name, link_images)
        f: dict[str, Any] = {
            "file_path": f"images/{v.name}",
            "transform_matrix": T.tolist(),
            "colmap_im_id": v.image_id,
        }
        if have_masks:
            f["mask_path"] = f"masks/{_mask_name(v.name)}"
        if per_cam:
            f.update(per_cam[int(v.camera.camera_id)])
        frames.append(f)
    out: dict[str, Any] = dict(top)
    out["frames"] = frames
    out["applied_transform"] = A[:3].tolist()
    pts = frame.points(src.points)
    keep = inlier_mask(pts, nb_neighbors, std_ratio)
    pts_saved = pts[keep] @ A[:3, :3].T + A[:3, 3]
    write_ply(to / "sparse_pc.ply", pts_saved, src.colors[keep])
    out["ply_file_path"] = "sparse_pc.ply"
    out["popesfm"] = {
        "frame": frame.to_json(),
        "keep_coords": keep_coords,
        "masks": have_masks,
        "prompt_included": include_prompt,
    }
    write_json(to / "transforms.json", out)
    if not have_masks and masks:
        from .common import log

        log.warning("nerfstudio export: some views have no object mask; transforms.json has no mask_path")
    return {"path": str(to / "transforms.json"), "frames": len(frames), "masks": have_masks, "points": int(keep.sum())}


# ---------------------------------------------------------------------------------------------------
# instant-ngp
# ---------------------------------------------------------------------------------------------------
def sharpness(path: Path) -> float:
    """Variance of the Laplacian of the grey image (colmap2nerf's ``sharpness``)."""
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise ExportError(f"cannot read image {path}")
    return float(cv2.Laplacian(img, cv2.CV_64F).var())


def export_instant_ngp(
    src: Source,
    frame: ExportFrame,
    to: Path,
    link_images: bool = False,
    include_prompt: bool = False,
    keep_coords: bool = False,
    aabb_scale: int = 32,
    alpha_masks: bool = False,
) -> dict[str, Any]:
    """Write ``to/transforms.json`` and ``to/images/`` as instant-ngp's colmap2nerf would."""
    if aabb_scale not in (1, 2, 4, 8, 16, 32, 64, 128):
        raise ExportError(f"aabb_scale must be a power of two from 1 to 128 (got {aabb_scale})")
    views = _prepare(src, include_prompt)
    if alpha_masks:
        missing = [v.name for v in views if v.mask_path is None]
        if missing:
            raise ExportError(f"alpha masks asked but {missing[0]} has no mask in OUT/masks/")
    top, per_cam = _intrinsics_layout(views, _ngp_camera)
    c2ws = [c2w_opengl(*frame.pose(v.R, v.t)) for v in views]
    if keep_coords:
        scale, Rw, offset = 1.0, np.eye(3), np.zeros(3)
    else:
        scale, Rw, offset = ngp_world_transform(c2ws)
    frames = []
    for v, T in zip(views, c2ws):
        Tn = np.eye(4)
        Tn[:3, :3] = Rw @ T[:3, :3]
        Tn[:3, 3] = scale * (Rw @ T[:3, 3] - offset)
        if alpha_masks:
            rel = f"images/{_mask_name(v.name)}"
            rgb = read_rgb(v.image_path)
            assert v.mask_path is not None  # alpha masks need every view's mask (checked first)
            m = read_mask(v.mask_path)
            if m.shape != rgb.shape[:2]:
                raise ExportError(f"mask {v.mask_path} does not have the size of {v.image_path}")
            write_png(to / rel, np.dstack([rgb, np.where(m, 255, 0).astype(np.uint8)]))
        else:
            rel = f"images/{v.name}"
            place_file(v.image_path, to / rel, link_images)
        f: dict[str, Any] = {
            "file_path": f"./{rel}",
            "sharpness": sharpness(v.image_path),
            "transform_matrix": Tn.tolist(),
        }
        if per_cam:
            f.update(per_cam[int(v.camera.camera_id)])
        frames.append(f)
    out: dict[str, Any] = {k: top[k] for k in _NGP_KEYS if k in top}
    out["aabb_scale"] = int(aabb_scale)
    out["frames"] = frames
    out["popesfm"] = {
        "frame": frame.to_json(),
        "keep_coords": keep_coords,
        "alpha_masks": alpha_masks,
        "prompt_included": include_prompt,
        "ngp_transform": {
            "scale": scale,
            "R": Rw.tolist(),
            "offset": offset.tolist(),
            "definition": "X_ngp = scale * (R @ X_frame - offset)",
        },
    }
    write_json(to / "transforms.json", out)
    return {"path": str(to / "transforms.json"), "frames": len(frames), "scale": scale}
