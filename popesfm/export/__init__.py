"""Exporters of a finished (or in-progress) output folder to the formats other tools read.

Entry point: :func:`export_output`.  Formats (docs/formats.md has every convention):

=============== ===========================================================================
``colmap-bin``  ``sparse/0/*.bin`` + ``images/`` (pycolmap ``write_binary``)
``colmap-text`` ``sparse/0/*.txt`` + ``images/`` (pycolmap ``write_text``)
``nerfstudio``  ``transforms.json`` (nerfstudio's conventions) + ``images/`` + ``masks/`` + ``sparse_pc.ply``
``instant-ngp`` ``transforms.json`` as instant-ngp's ``colmap2nerf.py`` writes it + ``images/``
``ply``         ``points.ply``: the cleaned, coloured object cloud (open3d)
``bop``         a one-scene BOP dataset (``scene_camera.json``, ``scene_gt.json``, rgb, masks, models_info)
``onepose``     a OnePose object folder (``color/``, ``intrin_ba/``, ``poses_ba/``, ``box3d_corners.txt``)
=============== ===========================================================================

Every exporter also writes ``export_info.json`` (frame, units, scale) next to its files.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ..io import Open3DUnavailable
from .common import ExportError, MissingImagesError, Source, load_source
from .frames import FRAMES, ExportFrame, make_frame

FORMATS = ("colmap-bin", "colmap-text", "nerfstudio", "instant-ngp", "ply", "bop", "onepose")

# Options each format accepts (besides frame / object_size); anything else is an error.
FORMAT_OPTIONS: dict[str, set[str]] = {
    "colmap-bin": {"link_images", "with_images"},
    "colmap-text": {"link_images", "with_images"},
    "nerfstudio": {"link_images", "include_prompt", "keep_coords", "masks", "nb_neighbors", "std_ratio"},
    "instant-ngp": {"link_images", "include_prompt", "keep_coords", "aabb_scale", "alpha_masks"},
    "ply": {"voxel_size", "nb_neighbors", "std_ratio"},
    "bop": {"obj_id", "scene_id", "split", "include_prompt", "nb_neighbors", "std_ratio"},
    "onepose": {"seq", "include_prompt", "nb_neighbors", "std_ratio"},
}

__all__ = [
    "FORMATS",
    "FORMAT_OPTIONS",
    "FRAMES",
    "ExportError",
    "MissingImagesError",
    "ExportFrame",
    "Source",
    "export_output",
    "load_source",
    "make_frame",
    "parse_formats",
]


def parse_formats(fmt: str | Sequence[str]) -> list[str]:
    """``"nerfstudio,ply"`` or ``["nerfstudio", "ply"]`` -> validated list (order kept, no duplicates)."""
    items = fmt.split(",") if isinstance(fmt, str) else list(fmt)
    out: list[str] = []
    for f in (s.strip().lower() for s in items):
        if not f:
            continue
        if f not in FORMATS:
            raise ExportError(f"unknown export format {f!r} (choose from {', '.join(FORMATS)})")
        if f not in out:
            out.append(f)
    if not out:
        raise ExportError(f"no export format given (choose from {', '.join(FORMATS)})")
    return out


def export_output(
    out_dir: str | os.PathLike,
    fmt: str | Sequence[str],
    to: str | os.PathLike,
    frame: str = "prompt",
    object_size: float | None = None,
    overwrite: bool = False,
    **opts: Any,
) -> dict[str, Any]:
    """Export the reconstruction in ``out_dir`` (a popesfm ``OUT/``) to ``to`` in one or more formats.

    ``fmt``: one format or several (comma-separated string or list); with one format the files go
    directly into ``to``, with several each format gets ``to/FORMAT/``.  ``frame``: ``"prompt"`` (the
    prompt camera's frame, default) or ``"canonical"`` (see :mod:`popesfm.export.frames`).
    ``object_size``: the object's diameter in metres -> metric units.  Other options (``opts``), by
    format: ``link_images`` (symlink instead of copy), ``with_images`` (COLMAP: also place the images,
    default True), ``include_prompt`` (also export the prompt crop as a view; COLMAP always has it),
    ``keep_coords`` (nerfstudio / instant-ngp: no world reorientation), ``masks`` (nerfstudio, default
    True), ``aabb_scale`` (instant-ngp, default 32), ``alpha_masks`` (instant-ngp RGBA images),
    ``voxel_size`` (ply), ``nb_neighbors`` / ``std_ratio`` (outlier removal, default 20 / 2.0),
    ``obj_id`` / ``scene_id`` / ``split`` (BOP, default 1 / 1 / "test"), ``seq`` (OnePose sequence
    folder, default "popesfm-1").  An option that no requested format takes is an error; an option is
    passed only to the formats that take it.  ``to`` must be new or empty unless ``overwrite``: then the
    files the export writes replace those of the same names, and every other file there is left alone.

    Poses: the model's ``cam_from_world`` (OpenCV axes) moved into the export frame, then written in
    each format's own convention (docs/formats.md).

    Returns ``{format: summary dict}``.  Raises :class:`ExportError` (a ``ValueError``) for a bad format,
    frame or option, an empty model or an unsupported camera, and :class:`MissingImagesError` (also a
    ``FileNotFoundError``) when ``out_dir`` or an input image is missing.
    """
    formats = parse_formats(fmt)
    if frame not in FRAMES:
        raise ExportError(f"unknown frame {frame!r} (choose from {', '.join(FRAMES)})")
    accepted = set().union(*(FORMAT_OPTIONS[f] for f in formats))
    unknown = sorted(k for k in opts if k not in accepted)
    if unknown:
        raise ExportError(f"option {unknown[0]!r} does not apply to format(s) {', '.join(formats)}")
    src = load_source(out_dir)
    nb = int(opts.get("nb_neighbors", 20))
    sr = float(opts.get("std_ratio", 2.0))
    try:
        ef = make_frame(src.points, frame=frame, object_size=object_size, nb_neighbors=nb, std_ratio=sr)
    except ValueError as e:
        raise ExportError(str(e)) from None
    to = Path(to)
    if to.resolve() == Path(out_dir).resolve():
        raise ExportError("the export folder must not be the output folder itself")
    if to.exists() and not to.is_dir():
        raise ExportError(f"{to} exists and is not a folder")
    if to.is_dir() and any(to.iterdir()) and not overwrite:
        raise ExportError(
            f"{to} exists and is not empty; choose a new or empty folder, or pass --overwrite to "
            f"replace the files the export writes (other files there are kept)"
        )
    results: dict[str, Any] = {}
    for f in formats:
        dest = to if len(formats) == 1 else to / f
        dest.mkdir(parents=True, exist_ok=True)
        kw = {k: v for k, v in opts.items() if k in FORMAT_OPTIONS[f]}
        try:
            results[f] = _export_one(src, ef, f, dest, kw)
        except Open3DUnavailable as e:  # the PLY writer or the outlier removal needs open3d
            raise ExportError(str(e)) from None
    return results


def _export_one(src: Source, ef: ExportFrame, f: str, dest: Path, kw: dict[str, Any]) -> dict[str, Any]:
    if f in ("colmap-bin", "colmap-text"):
        from .colmap import export_colmap

        return export_colmap(src, ef, dest, binary=(f == "colmap-bin"), **kw)
    if f == "nerfstudio":
        from .nerf import export_nerfstudio

        return export_nerfstudio(src, ef, dest, **kw)
    if f == "instant-ngp":
        from .nerf import export_instant_ngp

        return export_instant_ngp(src, ef, dest, **kw)
    if f == "ply":
        from .ply import export_ply

        return export_ply(src, ef, dest, **kw)
    if f == "bop":
        from .bop import export_bop

        return export_bop(src, ef, dest, **kw)
    if f == "onepose":
        from .onepose import export_onepose

        return export_onepose(src, ef, dest, **kw)
    raise ExportError(f"unknown export format {f!r}")  # pragma: no cover - parse_formats guards
