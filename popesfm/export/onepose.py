"""``onepose``: the OnePose object-folder layout.

Layout, units, image ids and undistortion are documented in :mod:`popesfm.export.bop` (shared with BOP).
Poses in ``poses_ba/I.txt`` are 4x4 object-to-camera ``[R | t]`` (``X_cam = R X_obj + t``, OpenCV axes),
the object frame being the export frame.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from .bop import _cleaned, _ImageWriter, _units, box_corners, image_ids
from .common import (
    ExportError,
    Source,
    check_image_sizes,
    check_images,
    has_distortion,
    pinhole_K,
    pinhole_params,
    write_json,
)
from .frames import ExportFrame

__all__ = ["export_onepose", "box_corners", "image_ids"]


def export_onepose(
    src: Source,
    frame: ExportFrame,
    to: Path,
    seq: str = "popesfm-1",
    include_prompt: bool = False,
    nb_neighbors: int = 20,
    std_ratio: float = 2.0,
) -> dict[str, Any]:
    """Write a one-sequence OnePose object folder under ``to`` (layout in the module docstring)."""
    views = src.select(include_prompt)
    check_images(views)
    check_image_sizes(views)
    if not seq or "/" in seq:
        raise ExportError(f"bad OnePose sequence name {seq!r}")
    factor, units = _units(frame, 1.0, "m")
    pts, _ = _cleaned(src, frame, nb_neighbors, std_ratio)
    if len(pts) < 2:
        raise ExportError(f"{src.out_dir}: the model has no 3D points for OnePose's box3d_corners.txt")
    P = pts * factor
    corners = box_corners(P.min(0), P.max(0))
    to.mkdir(parents=True, exist_ok=True)
    np.savetxt(to / "box3d_corners.txt", corners)
    root = to / seq
    for d in ("color", "intrin_ba", "poses_ba"):
        (root / d).mkdir(parents=True, exist_ok=True)
    writer = _ImageWriter()
    names: dict[str, str] = {}
    for i, v in zip(image_ids(views), views):
        R, t = frame.pose(v.R, v.t)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, factor * t
        np.savetxt(root / "poses_ba" / f"{i}.txt", T)
        np.savetxt(root / "intrin_ba" / f"{i}.txt", pinhole_K(v.camera))
        writer.image(v, root / "color" / f"{i}.png")
        names[str(i)] = v.name
    fx, fy, cx, cy = pinhole_params(views[0].camera)
    (root / "intrinsics.txt").write_text(f"fx: {fx}\nfy: {fy}\ncx: {cx}\ncy: {cy}")
    write_json(
        to / "export_info.json",
        {
            "format": "onepose",
            "units": units,
            "scale": frame.scale * factor,
            "scale_definition": "export units per reconstruction unit: X_export = scale * R @ (X_model - centre)",
            "sequence": seq,
            "images": names,
            "undistorted": sorted({v.name for v in views if has_distortion(v.camera)}),
            "prompt_included": include_prompt,
            "frame": frame.to_json(),
        },
    )
    return {"path": str(root), "frames": len(views), "units": units}
