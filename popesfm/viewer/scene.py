"""What the viewer draws, computed from a model: cameras, points, filters, the mask overlay, the framing.

Pure functions and small dataclasses, no server: :mod:`popesfm.viewer.live` draws what they return.

Pose convention: the model's poses are pycolmap ``cam_from_world`` (OpenCV camera axes: x right, y down,
z forward).  viser draws frustums from ``world_from_camera`` with the same OpenCV camera axes and wxyz
quaternions; the conversion is :func:`world_from_cam`, quaternions via scipy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

# Colours (RGB) of the scene elements.
PROMPT_COLOR = (255, 140, 0)  # prompt camera: orange
CAMERA_COLOR = (40, 90, 210)  # other registered cameras: blue
CURRENT_COLOR = (20, 170, 60)  # the view being processed: green
MASK_COLOR = (0, 200, 255)  # retrieved mask overlay: cyan


@dataclass
class ViewerConfig:
    """Viewer settings (defaults suit objects of any scale: sizes are relative to the scene)."""

    update_interval_s: float = 0.5  # minimum time between two copies of the model in on_update
    max_overhead_fraction: float = 0.05  # copy + conversion may take at most this fraction of the wall time
    max_points: int = 400_000  # more points are subsampled (uniformly) before they are sent to browsers
    thumbnail_px: int = 160  # longest side of the frustum thumbnails
    panel_px: int = 320  # longest side of the current-view image in the GUI panel
    poll_s: float = 1.0  # view_output: re-read period of an unfinished output folder
    point_size: float | None = None  # world units; None: the scene radius / 80
    frustum_scale: float | None = None  # world units; None: 0.07 x the median camera-to-object distance
    title: str = "popesfm"


@dataclass
class CameraView:
    """One registered image, ready to draw.

    ``R_world_cam`` (3, 3) and ``center`` (3,) are ``world_from_cam`` (OpenCV camera axes): a camera point
    ``X_c`` maps to the world as ``R_world_cam @ X_c + center``.  ``fov_y``: vertical field of view (radians).
    """

    name: str
    R_world_cam: np.ndarray
    center: np.ndarray
    fov_y: float
    aspect: float
    width: int
    height: int

    @property
    def wxyz(self) -> np.ndarray:
        return wxyz_from_matrix(self.R_world_cam)


@dataclass
class SceneSnapshot:
    """What the viewer draws: the points (xyz float32, rgb uint8, optional per-point track length and mean
    reprojection error in pixels) and the registered cameras."""

    xyz: np.ndarray
    rgb: np.ndarray
    cameras: list[CameraView]
    track_length: np.ndarray | None = None
    error: np.ndarray | None = None

    @property
    def num_points(self) -> int:
        return int(len(self.xyz))

    @property
    def has_attributes(self) -> bool:
        return self.track_length is not None and self.error is not None


def world_from_cam(cam_from_world: Any) -> tuple[np.ndarray, np.ndarray]:
    """``pycolmap.Rigid3d`` cam_from_world -> (R_world_cam (3, 3), camera centre (3,)) = world_from_cam."""
    inv = cam_from_world.inverse()
    return np.asarray(inv.rotation.matrix(), dtype=np.float64), np.asarray(inv.translation, dtype=np.float64)


def wxyz_from_matrix(R: np.ndarray) -> np.ndarray:
    """Rotation matrix -> unit quaternion (w, x, y, z) as viser wants it (scipy, scalar first)."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(np.asarray(R, dtype=np.float64)).as_quat(scalar_first=True)


def camera_views_from_reconstruction(rec: Any) -> list[CameraView]:
    """Every image of ``rec`` that has a pose, as :class:`CameraView` (world_from_cam, OpenCV axes)."""
    views: list[CameraView] = []
    for image in rec.images.values():
        if not image.has_pose:
            continue
        cam = image.camera if image.has_camera_ptr else rec.camera(image.camera_id)
        R, c = world_from_cam(image.cam_from_world())
        K = np.asarray(cam.calibration_matrix())
        h, w = int(cam.height), int(cam.width)
        fy = float(K[1, 1]) if K[1, 1] > 0 else float(max(w, h))
        views.append(
            CameraView(
                name=image.name,
                R_world_cam=R,
                center=c,
                fov_y=2.0 * math.atan2(h / 2.0, fy),
                aspect=w / max(h, 1),
                width=w,
                height=h,
            )
        )
    return views


def points_from_reconstruction(rec: Any, with_attributes: bool = True) -> dict[str, np.ndarray]:
    """The 3-D points of ``rec`` as arrays: ``xyz`` (N, 3) float32, ``rgb`` (N, 3) uint8 and, with
    ``with_attributes``, ``track_length`` (N,) int32 and ``error`` (N,) float32 (mean reprojection error, px).

    Read through pycolmap's Python API, one point at a time (pycolmap has no bulk accessor): 4-5 µs a point,
    6-8 µs with the attributes (pipelines/bench_viewer.py, 50k points); the live viewer does it in its own
    thread, on a copy of the model (:class:`ModelCopy`).
    """
    n = rec.num_points3D()
    xyz = np.empty((n, 3), np.float32)
    rgb = np.empty((n, 3), np.uint8)
    if not with_attributes:
        for k, p in enumerate(rec.points3D.values()):
            xyz[k] = p.xyz
            rgb[k] = p.color
        return {"xyz": xyz, "rgb": rgb}
    tl = np.empty(n, np.int32)
    err = np.empty(n, np.float32)
    for k, p in enumerate(rec.points3D.values()):
        xyz[k] = p.xyz
        rgb[k] = p.color
        tl[k] = p.track.length()
        err[k] = p.error if p.has_error() else np.nan
    return {"xyz": xyz, "rgb": rgb, "track_length": tl, "error": err}


def snapshot_from_reconstruction(rec: Any, with_attributes: bool = True) -> SceneSnapshot:
    """A :class:`SceneSnapshot` of ``rec`` (a ``pycolmap.Reconstruction``, poses cam_from_world)."""
    pts = points_from_reconstruction(rec, with_attributes=with_attributes)
    return SceneSnapshot(
        xyz=pts["xyz"],
        rgb=pts["rgb"],
        cameras=camera_views_from_reconstruction(rec),
        track_length=pts.get("track_length"),
        error=pts.get("error"),
    )


@dataclass
class ModelCopy:
    """What the live viewer copies of the mapper's model in the mapper's thread: the camera poses and a C++
    copy of the model (``pycolmap.Reconstruction(rec)``, about as fast as pycolmap's own PLY export); its
    points are read in the viewer's thread by :meth:`to_snapshot` (the slow part, in Python)."""

    cameras: list[CameraView]
    report: dict
    rec_copy: Any
    with_attributes: bool = False  # also read track lengths and errors (for the filters)

    @classmethod
    def of(cls, rec: Any, report: dict | None, with_attributes: bool) -> ModelCopy:
        import pycolmap

        return cls(
            cameras=camera_views_from_reconstruction(rec),
            report=digest_report(report),
            rec_copy=pycolmap.Reconstruction(rec),
            with_attributes=with_attributes,
        )

    def to_snapshot(self) -> SceneSnapshot:
        pts = points_from_reconstruction(self.rec_copy, with_attributes=self.with_attributes)
        self.rec_copy = None  # the copy is read once; free it now
        return SceneSnapshot(
            xyz=pts["xyz"],
            rgb=pts["rgb"],
            cameras=self.cameras,
            track_length=pts.get("track_length"),
            error=pts.get("error"),
        )


def filter_points(snapshot: SceneSnapshot, min_track_length: int = 0, max_error: float = 0.0) -> np.ndarray:
    """Boolean keep-mask of the snapshot's points: track length >= ``min_track_length`` and mean reprojection
    error <= ``max_error`` pixels (``max_error <= 0``: no limit).  Without attributes every point is kept."""
    keep = np.ones(snapshot.num_points, bool)
    if snapshot.track_length is not None and min_track_length > 0:
        keep &= snapshot.track_length >= min_track_length
    if snapshot.error is not None and max_error > 0:
        keep &= ~(snapshot.error > max_error)  # points without an error (NaN) are kept
    return keep


def overlay_mask(
    image: np.ndarray, mask: np.ndarray | None, color: tuple[int, int, int] = MASK_COLOR, alpha: float = 0.45
) -> np.ndarray:
    """``image`` (H, W, 3) uint8 with ``mask`` (H, W) bool blended in ``color`` and its outline drawn."""
    import cv2

    out = np.ascontiguousarray(image[..., :3]).copy()
    if mask is None:
        return out
    m = np.asarray(mask).astype(bool)
    if m.shape != out.shape[:2]:
        m = cv2.resize(m.astype(np.uint8), (out.shape[1], out.shape[0]), interpolation=cv2.INTER_NEAREST) > 0
    col = np.array(color, np.float32)
    out[m] = (out[m].astype(np.float32) * (1 - alpha) + col * alpha).astype(np.uint8)
    contours, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    cv2.drawContours(out, contours, -1, tuple(int(c) for c in color), max(1, round(max(out.shape[:2]) / 200)))
    return out


def downscale(image: np.ndarray, max_px: int) -> np.ndarray:
    """``image`` shrunk (INTER_AREA) so that its longest side is at most ``max_px``."""
    import cv2

    h, w = image.shape[:2]
    s = max_px / max(h, w)
    if s >= 1:
        return np.ascontiguousarray(image)
    return cv2.resize(image, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA)


def subsample_view(a: np.ndarray | None, max_px: int) -> np.ndarray | None:
    """Cheap (strided) copy of an image/mask at most ~2x ``max_px`` on its longest side (mapper thread: µs)."""
    if a is None:
        return None
    a = np.asarray(a)
    step = max(1, int(max(a.shape[:2]) // (2 * max_px)))
    return np.array(a[::step, ::step], copy=True)


def load_rgb(path: Path, max_px: int) -> np.ndarray | None:
    """The image file ``path`` as RGB uint8, longest side at most ``max_px``; ``None`` when unreadable."""
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        return None
    return downscale(cv2.cvtColor(img, cv2.COLOR_BGR2RGB), max_px)


def load_mask(path: Path) -> np.ndarray | None:
    """A stored object mask (``OUT/masks``) as (H, W) bool, or ``None`` when it cannot be read."""
    from ..io import ImageError
    from ..io import load_mask as read_mask

    try:
        return read_mask(path)
    except ImageError:
        return None


def digest_report(report: dict | None) -> dict:
    """The few report fields the viewer shows, copied (the mapper keeps mutating its dict)."""
    report = report or {}
    views = [
        {
            "name": str(v.get("name", "")),
            "status": str(v.get("status", "pending")),
            "reason": str(v.get("reason") or ""),
            "num_inliers": v.get("num_inliers"),
        }
        for v in report.get("views", []) or []
    ]
    prompt = dict(report.get("prompt") or {})
    return {
        "images_dir": report.get("images_dir"),
        "prompt": prompt,
        "views": views,
        "totals": dict(report.get("totals") or {}),
        "finished": bool(report.get("finished", False)),
    }


def scene_scale(snapshot: SceneSnapshot, config: ViewerConfig) -> dict[str, Any] | None:
    """Sizes of the drawing, from the first non-empty snapshot: ``centre`` (3,) and ``radius`` of the points
    (median, 90th percentile of the distances), ``distance`` (median camera-to-centre), ``frustum`` and
    ``point`` sizes (world units).  ``None`` for a snapshot without points and cameras."""
    if snapshot.num_points == 0 and not snapshot.cameras:
        return None
    if snapshot.num_points > 0:
        centre = np.median(snapshot.xyz, axis=0).astype(np.float64)
        radius = float(np.percentile(np.linalg.norm(snapshot.xyz - centre, axis=1), 90)) or 1.0
    else:
        centre = np.mean([c.center for c in snapshot.cameras], axis=0)
        radius = 1.0
    dists = [float(np.linalg.norm(c.center - centre)) for c in snapshot.cameras]
    distance = float(np.median(dists)) if dists else 3.0 * radius
    distance = max(distance, 1e-6)
    return {
        "centre": centre,
        "radius": radius,
        "distance": distance,
        "frustum": config.frustum_scale or 0.07 * distance,
        "point": config.point_size or radius / 80.0,
    }


def initial_camera(
    cameras: list[CameraView], prompt_name: str | None, scale: dict[str, Any]
) -> tuple[np.ndarray, np.ndarray]:
    """(up direction, position) of the browser's first camera, which looks at ``scale["centre"]``.

    Up is the cameras' mean -y axis (OpenCV: y down); the position is beside the prompt camera (the first
    camera without a prompt), high above the camera ring, looking down at the object.
    """
    from scipy.spatial.transform import Rotation

    ref = next((c for c in cameras if c.name == prompt_name), cameras[0])
    centre = scale["centre"]
    up = -np.mean([c.R_world_cam[:, 1] for c in cameras], axis=0)
    if np.linalg.norm(up) < 1e-6:
        up = -ref.R_world_cam[:, 1]
    up = up / np.linalg.norm(up)
    back = ref.center - centre  # from the object towards the reference camera, made horizontal
    back = back - np.dot(back, up) * up
    if np.linalg.norm(back) < 1e-9 * max(1.0, scale["distance"]):
        back = -ref.R_world_cam[:, 2] - np.dot(-ref.R_world_cam[:, 2], up) * up
    back = back / (np.linalg.norm(back) or 1.0)
    back = Rotation.from_rotvec(up * math.radians(35.0)).apply(back)  # beside the prompt, not behind it
    d = max(scale["distance"], 2.5 * scale["radius"])
    pos = centre + back * d * 1.4 + up * d * 2.4  # high above the camera ring, looking down at the object
    return up, pos


def safe_name(name: str) -> str:
    """``name`` with every character but letters, digits and ``._-`` replaced by ``_`` (a scene-node name)."""
    return "".join(ch if ch.isalnum() or ch in "._-" else "_" for ch in name)


def view_label(name: str, status: str, reason: str, num_inliers: Any) -> tuple[str, tuple[int, int, int]]:
    """Label and colour of a view's button in the views list."""
    if status == "prompt":
        return f"{name} · prompt", PROMPT_COLOR
    if status == "registered":
        extra = f" · {int(num_inliers)} inliers" if isinstance(num_inliers, (int, float)) and num_inliers else ""
        return f"{name} · registered{extra}", (46, 160, 67)
    if status == "failed":
        short = (reason[:40] + "...") if len(reason) > 43 else reason
        return f"{name} · failed{': ' + short if short else ''}", (200, 50, 50)
    return f"{name} · {status}", (140, 140, 140)
