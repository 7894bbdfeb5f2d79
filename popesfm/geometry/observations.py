"""Vectorised access to the observations of a ``pycolmap.Reconstruction`` and their reprojection errors.

Conventions: 2-D points are COLMAP pixel coordinates (top-left corner (0, 0), first pixel centre (0.5, 0.5));
poses are pycolmap ``cam_from_world`` (``X_cam = R @ X_world + t``, OpenCV axes, z forward).  Reprojection
errors are Euclidean distances in pixels between an observation and the projection of its 3-D point.

* :func:`gather_observations` — the observations of some points (default all) in some images (default all)
  as flat arrays (:class:`Observations`);
* :func:`observation_errors` — reprojection error and depth of each of them (used by
  :mod:`popesfm.geometry.bundle` for its report and to leave out points behind a camera).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
import pycolmap

__all__ = ["Observations", "gather_observations", "observation_errors"]


def _rigid_matrix(r: pycolmap.Rigid3d) -> np.ndarray:
    return np.asarray(r.matrix(), dtype=np.float64)


def _project(camera: pycolmap.Camera, cam_from_world: np.ndarray, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project (N, 3) world points with a 3x4 ``cam_from_world``: returns (N, 2) pixels and (N,) depths."""
    xc = xyz @ cam_from_world[:, :3].T + cam_from_world[:, 3]
    depth = xc[:, 2].copy()
    uv = np.full((len(xyz), 2), np.nan)
    ok = depth > 0
    if np.any(ok):
        uv[ok] = np.asarray(camera.img_from_cam(xc[ok]), dtype=np.float64).reshape(-1, 2)
    return uv, depth


@dataclass
class Observations:
    """All (or a subset of) the observations of a reconstruction as flat arrays (one row each)."""

    point3D_ids: np.ndarray  # (M,) int64
    image_ids: np.ndarray  # (M,) int64
    point2D_idx: np.ndarray  # (M,) int64
    xy: np.ndarray  # (M, 2) float64, COLMAP pixels

    def __len__(self) -> int:
        return len(self.point3D_ids)


def gather_observations(
    rec: pycolmap.Reconstruction,
    point_ids: Iterable[int] | None = None,
    image_ids: Iterable[int] | None = None,
) -> Observations:
    """Observations of the given points (default all) restricted to the given images (default all)."""
    pids, iids, idxs = [], [], []
    points = rec.points3D
    ids = points.keys() if point_ids is None else point_ids
    for pid in ids:
        for el in points[int(pid)].track.elements:
            pids.append(int(pid))
            iids.append(el.image_id)
            idxs.append(el.point2D_idx)
    p = np.asarray(pids, dtype=np.int64)
    i = np.asarray(iids, dtype=np.int64)
    k = np.asarray(idxs, dtype=np.int64)
    if image_ids is not None:
        keep = np.isin(i, np.fromiter((int(v) for v in image_ids), dtype=np.int64))
        p, i, k = p[keep], i[keep], k[keep]
    xy = np.zeros((len(p), 2))
    for iid in np.unique(i):
        sel = np.flatnonzero(i == iid)
        pts2d = rec.image(int(iid)).points2D
        xy[sel] = np.array([pts2d[int(j)].xy for j in k[sel]], dtype=np.float64).reshape(-1, 2)
    return Observations(p, i, k, xy)


def observation_errors(rec: pycolmap.Reconstruction, obs: Observations) -> tuple[np.ndarray, np.ndarray]:
    """Reprojection error (px, inf when behind the camera) and depth of every observation in ``obs``."""
    err = np.full(len(obs), np.inf)
    depth = np.zeros(len(obs))
    if len(obs) == 0:
        return err, depth
    uniq, inv = np.unique(obs.point3D_ids, return_inverse=True)
    xyz = np.array([rec.points3D[int(p)].xyz for p in uniq], dtype=np.float64).reshape(-1, 3)[inv]
    for iid in np.unique(obs.image_ids):
        sel = np.flatnonzero(obs.image_ids == iid)
        img = rec.image(int(iid))
        uv, d = _project(rec.camera(img.camera_id), _rigid_matrix(img.cam_from_world()), xyz[sel])
        depth[sel] = d
        e = np.linalg.norm(uv - obs.xy[sel], axis=1)
        err[sel] = np.where(d > 0, e, np.inf)
    return err, depth
