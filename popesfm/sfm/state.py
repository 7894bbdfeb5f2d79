"""The output folder of a reconstruction: its layout, atomic writes, and reading it back.

Layout of ``OUT/`` (everything a later command needs; see docs/formats.md)::

    OUT/sparse/0/        pycolmap binary model (cameras / images / points3D / rigs / frames).
                         Image names equal the input file names; the prompt is an image of its own,
                         named ``report["prompt"]["name"]``.  World frame = the prompt camera's frame
                         (the prompt's ``cam_from_world`` is the identity) unless stated otherwise.
    OUT/report.json      run report: inputs, per-view status / reason / numbers, totals, seconds.
    OUT/masks/NAME.png   object mask per image (uint8, 255 = object), same resolution as the image.
    OUT/points.ply       coloured object point cloud.
    OUT/cache/           per-view detections and matches (resume recomputes nothing).
    OUT/log.txt          the run's log.

``report.json`` schema (version 1)::

    {"version": 1, "images_dir": "/abs/images", "prompt": {"name": "obj.png", "path": "/abs/obj.png"},
     "views": [{"name": "000.png", "status": "registered" | "failed" | "pending",
                "reason": "...", "num_inliers": 0, "seconds": {...}}, ...],
     "totals": {"registered": 0, "views": 0, "points": 0, "mean_track_length": 0.0,
                "mean_reprojection_error": 0.0, "seconds": 0.0},
     "config": {...}, "finished": false}

Poses in the model follow pycolmap: ``cam_from_world`` (Rigid3d, quaternion xyzw), OpenCV camera axes.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..io import atomic_write_bytes


@dataclass(frozen=True)
class OutputLayout:
    root: Path

    @property
    def sparse(self) -> Path:
        return self.root / "sparse" / "0"

    @property
    def report(self) -> Path:
        return self.root / "report.json"

    @property
    def masks(self) -> Path:
        return self.root / "masks"

    @property
    def ply(self) -> Path:
        return self.root / "points.ply"

    @property
    def cache(self) -> Path:
        return self.root / "cache"

    @property
    def log(self) -> Path:
        return self.root / "log.txt"

    def mask_path(self, image_name: str) -> Path:
        """``masks/NAME`` for PNG inputs, ``masks/NAME.png`` otherwise (e.g. ``a.jpg`` -> ``masks/a.jpg.png``)."""
        n = Path(image_name).name
        return self.masks / (n if n.lower().endswith(".png") else n + ".png")


def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.bool_,)):
        return bool(o)
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def atomic_write_json(path: Path, obj: Any) -> None:
    atomic_write_bytes(Path(path), json.dumps(obj, indent=2, default=_json_default).encode())


def write_model_atomic(rec, sparse_dir: Path) -> None:
    """Write a ``pycolmap.Reconstruction`` to ``sparse_dir`` so that a reader never sees a half-written model.

    The model is written to a sibling temp folder, then swapped in with renames; the previous model survives
    intact if writing fails (e.g. disk full).
    """
    sparse_dir = Path(sparse_dir)
    sparse_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{sparse_dir.name}.", dir=sparse_dir.parent))
    try:
        rec.write(str(tmp))
        for f in tmp.iterdir():  # fsync the files before the swap
            with open(f, "rb") as fh:
                os.fsync(fh.fileno())
        _check_written(tmp)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    old = None
    if sparse_dir.exists():
        old = sparse_dir.with_name(f".{sparse_dir.name}.old")
        shutil.rmtree(old, ignore_errors=True)
        os.replace(sparse_dir, old)
    os.replace(tmp, sparse_dir)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
    from .matching import release_memory

    release_memory()  # after each registered view: what bundle adjustment freed goes back to the OS


def _damaged_model_file(folder: Path) -> str:
    """The name of the first COLMAP binary file in ``folder`` that is not whole, "" when all are: every record
    that the count at a file's start announces is there and nothing follows (images.bin and points3D.bin,
    written last, are walked record by record; the small files must hold at least their count).

    This walk cannot be left to pycolmap's reader (4.2): it does not check its stream, so a truncated
    cameras.bin reads back as a whole model, trailing bytes are ignored, a truncated images.bin either fails
    on a stray id or loops forever on the failed stream (measured: a copy cut in half never returned), and a
    garbage count makes it reserve memory for that many records before reading any."""
    import struct

    # the smallest record of each small file (a camera: ids, size and three parameters), so that a count
    # field no file of this size can hold is caught before any reader reserves memory for it
    for name, min_record in (("cameras.bin", 48), ("rigs.bin", 8), ("frames.bin", 8)):
        f = folder / name
        if not f.is_file():
            continue
        head = f.read_bytes()[:8] if f.stat().st_size >= 8 else b""
        if len(head) < 8 or struct.unpack("<Q", head)[0] * min_record > f.stat().st_size - 8:
            return name
    name = "images.bin"
    try:
        data = (folder / name).read_bytes()
        (n,) = struct.unpack_from("<Q", data, 0)
        pos = 8
        for _ in range(n):  # id u32, qvec 4d, tvec 3d, camera_id u32, name\0, n u64, n x (x, y, point3D_id)
            pos += 64
            end = data.index(b"\0", pos)
            (m,) = struct.unpack_from("<Q", data, end + 1)
            pos = end + 9 + 24 * m
        if pos != len(data):
            return name
        name = "points3D.bin"
        data = (folder / name).read_bytes()
        (n,) = struct.unpack_from("<Q", data, 0)
        pos = 8
        for _ in range(n):  # id u64, xyz 3d, rgb 3u8, error d, track length u64, track x (image_id, idx) u32
            (t,) = struct.unpack_from("<Q", data, pos + 43)
            pos += 51 + 8 * t
        return "" if pos == len(data) else name
    except (OSError, struct.error, ValueError):
        return name


def _check_written(folder: Path) -> None:
    """pycolmap's writer does not report a failed write (on a full disk it leaves truncated files and returns
    normally), so a model is only swapped in once its files are whole."""
    import errno

    if not _damaged_model_file(folder):
        return
    st = os.statvfs(folder)
    size = sum(f.stat().st_size for f in folder.iterdir())
    if st.f_bavail * st.f_frsize < max(size, 1 << 20):  # (nearly) no space left: that is why
        raise OSError(errno.ENOSPC, "No space left on device (the new checkpoint could not be written whole)")
    raise OSError(errno.EIO, f"the model written to {folder} is incomplete")


class DamagedOutputError(ValueError):
    """A file of an output folder cannot be read (one line naming it and how to start over)."""


def read_cached_npz(path: Path) -> dict[str, np.ndarray] | None:
    """The arrays of a cache file, or None when there is none; a damaged one (truncated, not an npz, a key
    missing) is deleted with a warning naming it, so its stage recomputes it from the inputs."""
    import logging
    import zipfile

    path = Path(path)
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as d:
            return {k: d[k] for k in d.files}
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile) as exc:
        logging.getLogger("popesfm").warning(
            "cache file %s is damaged (%s); computing it again",
            path,
            str(exc).splitlines()[0] if str(exc) else type(exc).__name__,
        )
        path.unlink(missing_ok=True)
        return None


def read_report(out_dir: Path) -> dict[str, Any]:
    path = OutputLayout(Path(out_dir)).report
    if not path.is_file():
        raise FileNotFoundError(f"{out_dir} is not a popesfm output folder (no report.json)")
    try:
        report = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        report = exc
    if not isinstance(report, dict):
        raise DamagedOutputError(f"{path} is damaged (not a JSON report); start again with --overwrite")
    return report


def check_model_files(folder: Path) -> None:
    """Raise :class:`DamagedOutputError` unless the COLMAP binary model in ``folder`` is whole (checked
    before pycolmap reads it: a garbage count field would have it allocate gigabytes first)."""
    bad = _damaged_model_file(Path(folder))
    if bad:
        raise DamagedOutputError(
            f"{Path(folder) / bad} is damaged (truncated or not a COLMAP model file); start again with --overwrite"
        )


def load_output(out_dir: Path):
    """Read ``OUT/`` back: returns ``(pycolmap.Reconstruction, report dict)``.

    Raises ``FileNotFoundError`` with a one-line message when the folder is not a popesfm output, and
    :class:`DamagedOutputError` when its report or model is damaged.
    """
    layout = OutputLayout(Path(out_dir))
    report = read_report(out_dir)
    sparse = layout.sparse
    old = sparse.with_name(f".{sparse.name}.old")
    if not (sparse / "images.bin").is_file() and (old / "images.bin").is_file():
        sparse = old  # crashed in the middle of a swap: the previous model is intact
    if not (sparse / "images.bin").is_file():
        raise FileNotFoundError(f"{out_dir} has no model yet (no sparse/0/images.bin)")
    return read_model(sparse), report


def read_model(folder: Path):
    """``pycolmap.Reconstruction`` of a binary model folder, checked first (:func:`check_model_files`)."""
    import pycolmap

    check_model_files(folder)
    try:
        return pycolmap.Reconstruction(str(folder))
    except (RuntimeError, ValueError) as exc:
        why = str(exc).splitlines()[0] if str(exc) else exc
        raise DamagedOutputError(
            f"the model in {folder} cannot be read ({why}); start again with --overwrite"
        ) from None
