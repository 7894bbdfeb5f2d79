"""``ply``: the object's coloured point cloud, cleaned with open3d.

Steps: the model's 3D points (with their colours) are put in the export frame, cleaned with open3d's
``remove_statistical_outlier(nb_neighbors, std_ratio)``, optionally voxel-downsampled
(``voxel_down_sample(voxel_size)``, ``voxel_size`` in the export frame's units), and written as
``TO/points.ply`` (binary, float xyz + uchar rgb) by :func:`popesfm.io.write_ply` (open3d).

open3d is imported lazily (:func:`popesfm.io.import_open3d`); when it cannot be imported (typically the
system library libusb-1.0 is missing) the export fails with a one-line :class:`ExportError` naming the fix.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ..io import import_open3d, write_ply
from .common import ExportError, Source, write_json
from .frames import ExportFrame


def clean_cloud(
    points: np.ndarray,
    colors: np.ndarray,
    nb_neighbors: int = 20,
    std_ratio: float = 2.0,
    voxel_size: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Statistical outlier removal then optional voxel downsampling, with open3d.

    Returns ``(points (M, 3) float64, colors (M, 3) uint8)``.  With fewer than ``nb_neighbors + 1``
    points no outlier removal is done.
    """
    o3d = import_open3d()
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    cols = np.asarray(colors, dtype=np.uint8).reshape(-1, 3)
    pc = o3d.geometry.PointCloud()
    pc.points = o3d.utility.Vector3dVector(pts)
    pc.colors = o3d.utility.Vector3dVector(cols.astype(np.float64) / 255.0)
    if len(pts) > nb_neighbors:
        pc, _ = pc.remove_statistical_outlier(nb_neighbors=nb_neighbors, std_ratio=std_ratio)
    if voxel_size is not None:
        if not voxel_size > 0:
            raise ExportError(f"--voxel-size must be positive (got {voxel_size})")
        pc = pc.voxel_down_sample(voxel_size=float(voxel_size))
    out_c = np.clip(np.round(np.asarray(pc.colors) * 255.0), 0, 255).astype(np.uint8)
    return np.asarray(pc.points, dtype=np.float64), out_c


def export_ply(
    src: Source,
    frame: ExportFrame,
    to: Path,
    voxel_size: float | None = None,
    nb_neighbors: int = 20,
    std_ratio: float = 2.0,
    filename: str = "points.ply",
) -> dict[str, Any]:
    """Write ``to/points.ply`` (cleaned, coloured object cloud in ``frame``) and ``to/export_info.json``."""
    if len(src.points) == 0:
        raise ExportError(f"{src.out_dir}: the model has no 3D points; nothing to write to a PLY")
    pts, cols = clean_cloud(frame.points(src.points), src.colors, nb_neighbors, std_ratio, voxel_size)
    to.mkdir(parents=True, exist_ok=True)
    path = to / filename
    try:
        write_ply(path, pts, cols)
    except OSError as e:  # e.g. "open3d could not write TO/points.ply"
        raise ExportError(str(e)) from None
    info = {
        "format": "ply",
        "file": filename,
        "points_in": int(len(src.points)),
        "points_out": int(len(pts)),
        "statistical_outlier_removal": {"nb_neighbors": nb_neighbors, "std_ratio": std_ratio},
        "voxel_size": voxel_size,
        "frame": frame.to_json(),
    }
    write_json(to / "export_info.json", info)
    return {"path": str(path), "points": int(len(pts))}
