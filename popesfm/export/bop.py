"""``bop`` and ``onepose``: object-pose dataset layouts.

Both describe the **object-to-camera** pose of every view: the "model" / "object" frame is the export
frame (:mod:`popesfm.export.frames`: the prompt camera's frame by default, or the canonical frame), so a
pose is ``X_cam = R @ X_obj + t`` in OpenCV camera axes, exactly the model's ``cam_from_world`` moved into
that frame.  Both formats assume pinhole images: views whose camera has distortion are **undistorted**
(resampled to the pinhole ``K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` of the same camera), and their
masks too (nearest neighbour).  ``K`` is written as COLMAP has it (pixel centres at +0.5) -- BOP and OnePose
themselves do not state a sub-pixel convention.

Image ids: when every exported image's file stem is a distinct non-negative integer (``000008.png``) that
integer is its id, else the views are numbered 0, 1, ... in name order; ``export_info.json`` maps ids to
names either way.

Units: with ``--object-size`` (the object's diameter in metres) BOP translations are in **millimetres**
(BOP's unit) and OnePose ones in **metres** (OnePose's unit); otherwise both are in the frame's units --
object diameters for the canonical frame, the reconstruction's own arbitrary units for the prompt frame.
``export_info.json`` says which (``"units"``), with the factor from model units (``"scale"``).

BOP layout (``TO`` is the dataset root)::

    TO/models_info.json                   {obj_id: diameter, min_x/y/z, size_x/y/z} (cleaned points)
    TO/models/obj_OOOOOO.ply              the cleaned object points (points only, no mesh)
    TO/camera.json                        cx, cy, fx, fy, width, height (when all views share a camera)
    TO/SPLIT_targets_bop19.json           [{im_id, inst_count: 1, obj_id, scene_id}] (bop_toolkit's targets)
    TO/SPLIT/SSSSSS/rgb/IIIIII.png        the views (PNG)
    TO/SPLIT/SSSSSS/mask_visib/IIIIII_000000.png   object mask (255 = object)
    TO/SPLIT/SSSSSS/scene_camera.json     {im_id: {"cam_K": 9 floats row-major}}
    TO/SPLIT/SSSSSS/scene_gt.json         {im_id: [{"cam_R_m2c": 9 floats, "cam_t_m2c": 3, "obj_id"}]}
    TO/SPLIT/SSSSSS/scene_gt_info.json    {im_id: [{"bbox_obj", "bbox_visib", "px_count_visib"}]}
    TO/export_info.json                   units, frame, ids -> names

There are no depth images, so ``scene_camera.json`` has no ``depth_scale``.
``bbox_obj`` is the box of the projected cleaned points, ``bbox_visib`` and ``px_count_visib`` come from
the mask; BOP's ``visib_fract`` and ``px_count_all`` need a rendered model and are not written.

OnePose layout (as OnePose's ``parse_scanned_data.py`` writes it and OnePose / POPE evaluation reads it)::

    TO/box3d_corners.txt                  8x3 corners of the object's box in the object frame
    TO/SEQ/color/I.png                    the views (full images, not OnePose's 512x512 crops)
    TO/SEQ/intrin_ba/I.txt                3x3 K of that image
    TO/SEQ/poses_ba/I.txt                 4x4 object-to-camera pose
    TO/SEQ/intrinsics.txt                 "fx: ..\\nfy: ..\\ncx: ..\\ncy: .." of the first view
    TO/export_info.json

The box is the axis-aligned box (in the object frame) of the cleaned points -- tight and centred on the
object in the canonical frame -- with OnePose's corner order: (-x,-y,-z), (+x,-y,-z), (+x,-y,+z),
(-x,-y,+z), (-x,+y,-z), (+x,+y,-z), (+x,+y,+z), (-x,+y,+z).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ..io import write_ply
from .common import (
    RegisteredView,
    Source,
    check_image_sizes,
    check_images,
    has_distortion,
    pinhole_K,
    pinhole_params,
    read_mask,
    read_rgb,
    undistort,
    undistort_maps,
    write_json,
    write_mask_png,
    write_png,
)
from .frames import ExportFrame, inlier_mask


def image_ids(views: list[RegisteredView]) -> list[int]:
    """Integer stems when they are all distinct non-negative integers, else 0..N-1 (see module doc)."""
    stems = [Path(v.name).stem for v in views]
    if all(s.isdigit() for s in stems) and len({int(s) for s in stems}) == len(stems):
        return [int(s) for s in stems]
    return list(range(len(views)))


def box_corners(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """(8, 3) corners of the box [lo, hi] in OnePose's order (see module docstring)."""
    x0, y0, z0 = lo
    x1, y1, z1 = hi
    return np.array(
        [
            [x0, y0, z0],
            [x1, y0, z0],
            [x1, y0, z1],
            [x0, y0, z1],
            [x0, y1, z0],
            [x1, y1, z0],
            [x1, y1, z1],
            [x0, y1, z1],
        ],
        dtype=np.float64,
    )


def _units(frame: ExportFrame, metric_factor: float, metric_name: str) -> tuple[float, str]:
    if frame.units == "m":
        return metric_factor, metric_name
    if frame.units == "diameter":
        return 1.0, "object diameters (canonical frame: the object's diameter is 1)"
    return 1.0, "model units (the reconstruction's arbitrary scale; pass --object-size for metric units)"


class _ImageWriter:
    """Writes a view's image (and mask) as PNG, undistorted to its pinhole K when needed."""

    def __init__(self) -> None:
        self._maps: dict[int, tuple[np.ndarray, np.ndarray] | None] = {}

    def maps(self, v: RegisteredView):
        cid = int(v.camera.camera_id)
        if cid not in self._maps:
            self._maps[cid] = undistort_maps(v.camera) if has_distortion(v.camera) else None
        return self._maps[cid]

    def image(self, v: RegisteredView, dst: Path) -> None:
        rgb = read_rgb(v.image_path)
        m = self.maps(v)
        write_png(dst, rgb if m is None else undistort(rgb, m))

    def mask(self, v: RegisteredView) -> np.ndarray | None:
        if v.mask_path is None:
            return None
        mk = read_mask(v.mask_path)
        m = self.maps(v)
        if m is not None:
            mk = undistort(mk.astype(np.uint8) * 255, m, nearest=True) > 127
        return mk


def _cleaned(src: Source, frame: ExportFrame, nb_neighbors: int, std_ratio: float):
    pts = frame.points(src.points)
    keep = inlier_mask(pts, nb_neighbors, std_ratio) if len(pts) else np.zeros(0, bool)
    return pts[keep], src.colors[keep]


def _bbox_xywh(u: np.ndarray, v: np.ndarray) -> list[int]:
    x0, y0 = int(np.floor(u.min())), int(np.floor(v.min()))
    x1, y1 = int(np.ceil(u.max())), int(np.ceil(v.max()))
    return [x0, y0, x1 - x0, y1 - y0]


def export_bop(
    src: Source,
    frame: ExportFrame,
    to: Path,
    obj_id: int = 1,
    scene_id: int = 1,
    split: str = "test",
    include_prompt: bool = False,
    nb_neighbors: int = 20,
    std_ratio: float = 2.0,
) -> dict[str, Any]:
    """Write a one-scene BOP dataset under ``to`` (layout in the module docstring)."""
    views = src.select(include_prompt)
    check_images(views)
    check_image_sizes(views)
    factor, units = _units(frame, 1000.0, "mm")
    scene = to / split / f"{scene_id:06d}"
    ids = image_ids(views)
    pts, cols = _cleaned(src, frame, nb_neighbors, std_ratio)
    writer = _ImageWriter()
    scene_camera: dict[str, Any] = {}
    scene_gt: dict[str, Any] = {}
    scene_gt_info: dict[str, Any] = {}
    names: dict[str, str] = {}
    for im_id, v in zip(ids, views):
        R, t = frame.pose(v.R, v.t)
        K = pinhole_K(v.camera)
        key = str(im_id)
        names[key] = v.name
        scene_camera[key] = {"cam_K": K.ravel().tolist()}
        scene_gt[key] = [{"cam_R_m2c": R.ravel().tolist(), "cam_t_m2c": (factor * t).tolist(), "obj_id": int(obj_id)}]
        writer.image(v, scene / "rgb" / f"{im_id:06d}.png")
        info: dict[str, Any] = {}
        if len(pts):
            Xc = pts @ R.T + t
            front = Xc[:, 2] > 0
            if front.any():
                uv = Xc[front, :2] / Xc[front, 2:3] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
                info["bbox_obj"] = _bbox_xywh(uv[:, 0], uv[:, 1])
        mk = writer.mask(v)
        if mk is not None:
            write_mask_png(scene / "mask_visib" / f"{im_id:06d}_000000.png", mk)
            ys, xs = np.nonzero(mk)
            info["px_count_visib"] = int(len(xs))
            # box of whole pixels (x, y, w, h); BOP writes [-1, -1, -1, -1] for an empty mask
            info["bbox_visib"] = (
                [int(xs.min()), int(ys.min()), int(xs.max() - xs.min() + 1), int(ys.max() - ys.min() + 1)]
                if len(xs)
                else [-1, -1, -1, -1]
            )
        scene_gt_info[key] = [info]
    write_json(
        to / f"{split}_targets_bop19.json",
        [{"im_id": int(i), "inst_count": 1, "obj_id": int(obj_id), "scene_id": int(scene_id)} for i in ids],
    )
    write_json(scene / "scene_camera.json", scene_camera)
    write_json(scene / "scene_gt.json", scene_gt)
    write_json(scene / "scene_gt_info.json", scene_gt_info)
    if len(pts):
        P = pts * factor
        lo, hi = P.min(0), P.max(0)
        write_json(
            to / "models_info.json",
            {
                str(obj_id): {
                    "diameter": frame.diameter_in_frame * factor,
                    "min_x": lo[0],
                    "min_y": lo[1],
                    "min_z": lo[2],
                    "size_x": hi[0] - lo[0],
                    "size_y": hi[1] - lo[1],
                    "size_z": hi[2] - lo[2],
                }
            },
        )
        write_ply(to / "models" / f"obj_{obj_id:06d}.ply", P, cols)
    cams = {int(v.camera.camera_id): v.camera for v in views}
    if len(cams) == 1:
        cam = next(iter(cams.values()))
        fx, fy, cx, cy = pinhole_params(cam)
        write_json(
            to / "camera.json",
            {"cx": cx, "cy": cy, "fx": fx, "fy": fy, "width": int(cam.width), "height": int(cam.height)},
        )
    write_json(
        to / "export_info.json",
        {
            "format": "bop",
            "units": units,
            "scale": frame.scale * factor,
            "scale_definition": "export units per reconstruction unit: X_export = scale * R @ (X_model - centre)",
            "obj_id": int(obj_id),
            "scene": f"{split}/{scene_id:06d}",
            "images": names,
            "undistorted": sorted({v.name for v in views if has_distortion(v.camera)}),
            "prompt_included": include_prompt,
            "frame": frame.to_json(),
        },
    )
    return {"path": str(scene), "frames": len(views), "units": units}
