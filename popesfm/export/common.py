"""What every exporter shares: reading ``OUT/``, choosing the views, copying images, masks, cameras.

Pose convention: :class:`RegisteredView` carries the model's ``cam_from_world`` as ``(R, t)``
(``X_cam = R @ X_world + t``, OpenCV camera axes), the world being the reconstruction's world frame
(the prompt camera's frame, see :mod:`popesfm.sfm.state`).  Exporters turn it into their own convention
through an :class:`popesfm.export.frames.ExportFrame`.
"""

from __future__ import annotations

import logging
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger("popesfm.export")


class ExportError(ValueError):
    """An export that cannot be done as asked (bad format name, empty model, unsupported camera...)."""


class MissingImagesError(ExportError, FileNotFoundError):
    """Images (or the output folder itself) that an export needs are not where the report says."""


@dataclass
class RegisteredView:
    """One registered image of the finished model (camera, pose, files), with everything an exporter needs;
    not :class:`popesfm.sfm.views.View`, the mapper's record of an input image while it is being processed.

    ``R``, ``t``: ``cam_from_world`` of the model (OpenCV axes, model units).
    ``image_path``: the input image on disk (``report["images_dir"] / name``, or the prompt's path).
    ``mask_path``: ``OUT/masks/...`` when it exists, else ``None``.
    """

    name: str
    image_id: int
    camera: Any  # pycolmap.Camera
    R: np.ndarray
    t: np.ndarray
    image_path: Path
    mask_path: Path | None
    is_prompt: bool = False

    @property
    def center(self) -> np.ndarray:
        """Camera centre in world coordinates: ``-R^T t``."""
        return -self.R.T @ self.t


@dataclass
class Source:
    """A reconstruction output folder read back for exporting (see :func:`load_source`)."""

    out_dir: Path
    rec: Any  # pycolmap.Reconstruction
    report: dict[str, Any]
    views: list[RegisteredView]  # every registered image, sorted by name; the prompt flagged
    points: np.ndarray  # (N, 3) float64, model world
    colors: np.ndarray  # (N, 3) uint8 RGB
    point_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))

    @property
    def prompt_name(self) -> str | None:
        return (self.report.get("prompt") or {}).get("name")

    def select(self, include_prompt: bool = False) -> list[RegisteredView]:
        """Registered views to export: the input images, plus the prompt when ``include_prompt``."""
        views = [v for v in self.views if include_prompt or not v.is_prompt]
        if not views:
            what = "registered views" if include_prompt else "registered views besides the prompt"
            raise ExportError(f"{self.out_dir}: the model has no {what}; nothing to export")
        return views


def load_source(out_dir: str | os.PathLike) -> Source:
    """Read ``OUT/`` (model + report) with :func:`popesfm.sfm.state.load_output`.

    Raises :class:`MissingImagesError` when ``out_dir`` is not an output folder and :class:`ExportError`
    when the model has no registered image.
    """
    from popesfm.sfm.state import OutputLayout, load_output

    out_dir = Path(out_dir)
    if not out_dir.is_dir():
        raise MissingImagesError(f"{out_dir} does not exist")
    try:
        rec, report = load_output(out_dir)
    except FileNotFoundError as e:
        raise MissingImagesError(str(e)) from None
    layout = OutputLayout(out_dir)
    images_dir = Path(report.get("images_dir") or "")
    if report.get("images_dir") and not images_dir.is_absolute():
        images_dir = (out_dir / images_dir).resolve()
    prompt = report.get("prompt") or {}
    prompt_name = prompt.get("name")
    views: list[RegisteredView] = []
    for image_id, image in rec.images.items():
        if not image.has_pose:
            continue
        pose = image.cam_from_world()
        M = pose.matrix()
        is_prompt = prompt_name is not None and image.name == prompt_name
        if is_prompt and prompt.get("path"):
            path = Path(prompt["path"])
            if not path.is_absolute():
                path = (out_dir / path).resolve()
        else:
            path = images_dir / image.name
        mask = layout.mask_path(image.name)
        views.append(
            RegisteredView(
                name=image.name,
                image_id=int(image_id),
                camera=rec.cameras[image.camera_id],
                R=np.array(M[:, :3], dtype=np.float64),
                t=np.array(M[:, 3], dtype=np.float64),
                image_path=path,
                mask_path=mask if mask.is_file() else None,
                is_prompt=is_prompt,
            )
        )
    if not views:
        raise ExportError(f"{out_dir}: the model is empty (no registered image); nothing to export")
    views.sort(key=lambda v: (v.is_prompt is False, v.name))  # prompt first, then by name
    ids = np.array(sorted(rec.points3D.keys()), dtype=np.int64)
    if len(ids):
        pts = np.array([rec.points3D[i].xyz for i in ids], dtype=np.float64).reshape(-1, 3)
        cols = np.array([rec.points3D[i].color for i in ids], dtype=np.uint8).reshape(-1, 3)
    else:
        pts, cols = np.zeros((0, 3)), np.zeros((0, 3), np.uint8)
    return Source(out_dir=out_dir, rec=rec, report=report, views=views, points=pts, colors=cols, point_ids=ids)


# ---------------------------------------------------------------------------------------------------
# Files
# ---------------------------------------------------------------------------------------------------
def check_images(views: list[RegisteredView]) -> None:
    """Raise :class:`MissingImagesError` (one line) when some views' image files do not exist."""
    missing = [v for v in views if not v.image_path.is_file()]
    if missing:
        first = missing[0].image_path
        more = f" and {len(missing) - 1} more" if len(missing) > 1 else ""
        raise MissingImagesError(
            f"missing input image {first}{more} (images_dir in report.json: "
            f"{first.parent}); move the images back or fix report.json"
        )


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) from the file header (no full decode)."""
    from PIL import Image

    with Image.open(path) as im:
        return int(im.width), int(im.height)


def check_image_sizes(views: list[RegisteredView]) -> None:
    """The image files must have the size of their camera (else every exported pose would be wrong)."""
    for v in views:
        w, h = image_size(v.image_path)
        if (w, h) != (int(v.camera.width), int(v.camera.height)):
            raise ExportError(
                f"{v.image_path} is {w}x{h} but its camera in the model is {v.camera.width}x{v.camera.height}"
            )


def place_file(src: Path, dst: Path, link: bool) -> None:
    """Copy ``src`` to ``dst`` (or symlink it with an absolute target when ``link``), replacing ``dst``."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    if dst.is_symlink() or dst.exists():
        dst.unlink()
    if link:
        os.symlink(Path(src).resolve(), dst)
    else:
        shutil.copy2(src, dst)


def read_rgb(path: Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB."""
    from PIL import Image

    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"))


def read_mask(path: Path) -> np.ndarray:
    """(H, W) bool: a pixel is object when its value is > 127 (any channel layout; alpha if present)."""
    from PIL import Image

    with Image.open(path) as im:
        if im.mode in ("RGBA", "LA"):
            a = np.asarray(im.getchannel("A"))
        else:
            a = np.asarray(im.convert("L"))
    return a > 127


def write_png(path: Path, array: np.ndarray) -> None:
    from PIL import Image

    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.ascontiguousarray(array)).save(path)


def write_mask_png(path: Path, mask: np.ndarray) -> None:
    """Single-channel 8-bit PNG, 255 = object, 0 = background."""
    write_png(path, np.where(np.asarray(mask, bool), 255, 0).astype(np.uint8))


def write_json(path: Path, obj: Any) -> None:
    from popesfm.sfm.state import atomic_write_json

    atomic_write_json(Path(path), obj)


# ---------------------------------------------------------------------------------------------------
# Cameras
# ---------------------------------------------------------------------------------------------------
def pinhole_params(camera: Any) -> tuple[float, float, float, float]:
    """(fx, fy, cx, cy) of a pycolmap camera (COLMAP pixel convention: pixel centres at +0.5)."""
    return (
        float(camera.focal_length_x),
        float(camera.focal_length_y),
        float(camera.principal_point_x),
        float(camera.principal_point_y),
    )


def pinhole_K(camera: Any) -> np.ndarray:
    fx, fy, cx, cy = pinhole_params(camera)
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def has_distortion(camera: Any, tol: float = 1e-12) -> bool:
    """True when the camera model has non-zero distortion parameters."""
    name = camera.model_name
    if name in ("SIMPLE_PINHOLE", "PINHOLE"):
        return False
    idx = list(camera.extra_params_idxs())
    params = np.asarray(camera.params, dtype=np.float64)
    return bool(np.any(np.abs(params[idx]) > tol)) if idx else False


def undistort_maps(camera: Any) -> tuple[np.ndarray, np.ndarray]:
    """cv2.remap maps from the pinhole image with :func:`pinhole_K` to the distorted input image.

    Output pixel (i, j) has COLMAP coordinates (i + 0.5, j + 0.5); its ray is projected with the full
    camera model (``camera.img_from_cam``), and the result is shifted by -0.5 into cv2's convention
    (pixel centres at integers).
    """
    w, h = int(camera.width), int(camera.height)
    fx, fy, cx, cy = pinhole_params(camera)
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    rays = np.stack([(u.ravel() - cx) / fx, (v.ravel() - cy) / fy, np.ones(u.size)], axis=1)
    uv = camera.img_from_cam(rays)
    mx = (uv[:, 0] - 0.5).reshape(h, w).astype(np.float32)
    my = (uv[:, 1] - 0.5).reshape(h, w).astype(np.float32)
    return mx, my


def undistort(image: np.ndarray, maps: tuple[np.ndarray, np.ndarray], nearest: bool = False) -> np.ndarray:
    import cv2

    return cv2.remap(
        image,
        maps[0],
        maps[1],
        cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=0,
    )
