"""``colmap-bin`` / ``colmap-text``: the model as pycolmap writes it, plus its images.

Writes ``TO/sparse/0/`` (cameras, images, points3D, rigs, frames; ``.bin`` or ``.txt``) and
``TO/images/`` (copies or symlinks of every registered image, the prompt included), i.e. the layout
COLMAP, gaussian-splatting trainers and nerfstudio's ``colmap`` dataparser read.  All registered images
are in the model, the prompt crop too (it is a view of its own with its own camera).

Poses stay ``cam_from_world`` with OpenCV axes (COLMAP's convention).  With ``--frame canonical`` or
``--object-size`` the whole model (points and poses) is moved into the export frame with
``Reconstruction.transform(Sim3d)``, so the exported world is ``X_frame`` of
:class:`popesfm.export.frames.ExportFrame`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from .common import Source, check_images, place_file, write_json
from .frames import ExportFrame


def transformed_model(src: Source, frame: ExportFrame):
    """A copy of the model moved into ``frame`` (the original is not modified)."""
    import pycolmap

    rec = pycolmap.Reconstruction(src.rec)
    if not (frame.scale == 1.0 and np.allclose(frame.R, np.eye(3)) and not np.any(frame.centre)):
        M = frame.matrix()
        sim = pycolmap.Sim3d(frame.scale, pycolmap.Rotation3d(frame.R), M[:3, 3])
        rec.transform(sim)
    return rec


def export_colmap(
    src: Source, frame: ExportFrame, to: Path, binary: bool = True, link_images: bool = False, with_images: bool = True
) -> dict[str, Any]:
    """Write ``to/sparse/0`` (binary or text) and ``to/images/``; returns a short summary."""
    rec = transformed_model(src, frame)
    sparse = to / "sparse" / "0"
    sparse.mkdir(parents=True, exist_ok=True)
    if binary:
        rec.write_binary(str(sparse))
    else:
        rec.write_text(str(sparse))
    n_img = 0
    if with_images:
        check_images(src.views)
        for v in src.views:
            place_file(v.image_path, to / "images" / v.name, link_images)
            n_img += 1
    write_json(
        to / "export_info.json",
        {
            "format": "colmap-bin" if binary else "colmap-text",
            "sparse": "sparse/0",
            "images": "images" if with_images else None,
            "registered_images": len(src.views),
            "points": rec.num_points3D(),
            "frame": frame.to_json(),
        },
    )
    return {"path": str(sparse), "images": n_img, "points": int(rec.num_points3D())}
