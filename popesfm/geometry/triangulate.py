"""Triangulation and point-cloud hygiene over a ``pycolmap.Reconstruction``.

Conventions: 2-D points are COLMAP pixel coordinates (top-left corner (0, 0), first pixel centre (0.5, 0.5));
poses are pycolmap ``cam_from_world`` (``X_cam = R @ X_world + t``, OpenCV axes, z forward).  Reprojection
errors are Euclidean distances in pixels between an observation and the projection of its 3-D point.

Main entries
------------
* :func:`triangulate_views` — one point from >= 2 posed views (pycolmap LO-RANSAC over the views with a
  reprojection-error residual), then checked for triangulation angle, reprojection error and cheirality.
* :func:`triangulate_track` / :func:`triangulate_and_add` — the same, reading poses / cameras / keypoints
  from a reconstruction (the latter adds the point with its inlier observations).
* :func:`filter_points` — COLMAP-style filtering: drop observations with a large reprojection error or
  negative depth, then points whose triangulation angle is too small.
* :func:`reprojection_errors`, :func:`mean_track_length` — summary numbers for reports.
* :func:`gather_observations`, :func:`observation_errors` — vectorised access to all observations, shared
  with :mod:`popesfm.geometry.bundle`.
"""
from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np
import pycolmap

__all__ = [
    "TriangulationOptions",
    "TriangulatedPoint",
    "Observations",
    "triangulate_views",
    "triangulate_track",
    "triangulate_and_add",
    "triangulation_angle_deg",
    "gather_observations",
    "observation_errors",
    "point_triangulation_angles",
    "filter_points",
    "reprojection_errors",
    "mean_track_length",
]


@dataclass
class TriangulationOptions:
    """Acceptance thresholds of :func:`triangulate_views`.

    ``max_reproj_error`` (px) is both the RANSAC inlier threshold and the final per-view check;
    ``min_tri_angle_deg`` is checked on the largest angle between two inlier rays (as COLMAP does);
    ``min_depth`` rejects points behind (or on) any inlier camera.
    """

    max_reproj_error: float = 4.0
    min_tri_angle_deg: float = 1.5
    min_depth: float = 1e-9
    ransac_confidence: float = 0.9999
    max_num_trials: int = 1000
    random_seed: int = 0


@dataclass
class TriangulatedPoint:
    """Result of triangulating one point.

    ``xyz`` is in world coordinates (None when the estimator failed); ``inlier_mask`` is over the input
    views; ``errors_px`` are the reprojection errors in every input view (inf behind the camera);
    ``tri_angle_deg`` the largest angle between two inlier rays; ``reason`` is empty on success.
    """

    success: bool
    xyz: np.ndarray | None = None
    inlier_mask: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    errors_px: np.ndarray = field(default_factory=lambda: np.zeros(0))
    tri_angle_deg: float = 0.0
    reason: str = ""

    @property
    def num_inliers(self) -> int:
        return int(np.count_nonzero(self.inlier_mask))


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


def _centres(cams_from_world: Sequence[np.ndarray]) -> np.ndarray:
    return np.stack([-m[:, :3].T @ m[:, 3] for m in cams_from_world])


def triangulation_angle_deg(centres: np.ndarray, xyz: np.ndarray) -> float:
    """Largest angle (degrees) at ``xyz`` between the rays to any two of the (M, 3) camera ``centres``."""
    centres = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
    if len(centres) < 2:
        return 0.0
    rays = centres - np.asarray(xyz, dtype=np.float64).reshape(1, 3)
    n = np.linalg.norm(rays, axis=1, keepdims=True)
    rays = rays / np.maximum(n, 1e-300)
    cos = np.clip(rays @ rays.T, -1.0, 1.0)
    return float(np.degrees(np.arccos(cos.min())))


def triangulate_views(
    points2D: np.ndarray,
    cams_from_world: Sequence[pycolmap.Rigid3d],
    cameras: Sequence[pycolmap.Camera],
    options: TriangulationOptions | None = None,
) -> TriangulatedPoint:
    """Triangulate one world point from its pixel observations in >= 2 posed views.

    ``points2D`` (M, 2) COLMAP pixels, ``cams_from_world[i]`` the pose of view i (pycolmap ``cam_from_world``),
    ``cameras[i]`` its intrinsics.  Uses ``pycolmap.estimate_triangulation`` (LO-RANSAC over the views,
    reprojection-error residual, threshold ``options.max_reproj_error`` px), then requires >= 2 inlier views
    with positive depth, every inlier error <= the threshold and a triangulation angle >=
    ``options.min_tri_angle_deg``.  The failure ``reason`` states the failed check with its numbers.
    """
    opt = options or TriangulationOptions()
    pts = np.asarray(points2D, dtype=np.float64).reshape(-1, 2)
    m = len(pts)
    if len(cams_from_world) != m or len(cameras) != m:
        raise ValueError(f"triangulate_views: {m} points, {len(cams_from_world)} poses, {len(cameras)} cameras")
    if m < 2:
        return TriangulatedPoint(False, inlier_mask=np.zeros(m, bool), errors_px=np.full(m, np.inf),
                                 reason=f"triangulation: {m} view(s) < 2")
    est = pycolmap.EstimateTriangulationOptions()
    est.min_tri_angle = 0.0  # checked below, with a precise reason
    est.residual_type = pycolmap.TriangulationResidualType.REPROJECTION_ERROR
    est.ransac.max_error = float(opt.max_reproj_error)
    est.ransac.confidence = float(opt.ransac_confidence)
    est.ransac.max_num_trials = int(opt.max_num_trials)
    est.ransac.random_seed = int(opt.random_seed)
    out = pycolmap.estimate_triangulation(pts, list(cams_from_world), list(cameras), est)
    if out is None:
        return TriangulatedPoint(False, inlier_mask=np.zeros(m, bool), errors_px=np.full(m, np.inf),
                                 reason=f"triangulation: no consistent point over {m} views")
    xyz = np.asarray(out["xyz"], dtype=np.float64).reshape(3)
    mats = [_rigid_matrix(c) for c in cams_from_world]
    errors = np.empty(m)
    depths = np.empty(m)
    for i in range(m):
        uv, d = _project(cameras[i], mats[i], xyz[None])
        depths[i] = d[0]
        errors[i] = np.inf if not d[0] > 0 else float(np.linalg.norm(uv[0] - pts[i]))
    inl = np.asarray(out["inliers"], dtype=bool).reshape(m)
    inl &= (depths > opt.min_depth) & (errors <= opt.max_reproj_error)
    res = TriangulatedPoint(False, xyz=xyz, inlier_mask=inl, errors_px=errors)
    if inl.sum() < 2:
        behind = int(np.count_nonzero(depths <= opt.min_depth))
        res.reason = (f"triangulation: {int(inl.sum())} inlier view(s) < 2 "
                      f"(max error {opt.max_reproj_error:g} px, {behind} behind the camera)")
        return res
    res.tri_angle_deg = triangulation_angle_deg(_centres([mats[i] for i in np.flatnonzero(inl)]), xyz)
    if res.tri_angle_deg < opt.min_tri_angle_deg:
        res.reason = f"triangulation: angle {res.tri_angle_deg:.2f} deg < {opt.min_tri_angle_deg:g} deg"
        return res
    res.success = True
    return res


def triangulate_track(
    rec: pycolmap.Reconstruction,
    observations: Sequence[tuple[int, np.ndarray]],
    options: TriangulationOptions | None = None,
) -> TriangulatedPoint:
    """Triangulate from ``[(image_id, xy), ...]`` of registered images of ``rec`` (poses ``cam_from_world``)."""
    poses, cams, pts = [], [], []
    for image_id, xy in observations:
        img = rec.image(int(image_id))
        if not img.has_pose:
            raise ValueError(f"triangulate_track: image {image_id} ({img.name}) is not registered")
        poses.append(img.cam_from_world())
        cams.append(rec.camera(img.camera_id))
        pts.append(np.asarray(xy, dtype=np.float64).reshape(2))
    return triangulate_views(np.array(pts).reshape(-1, 2), poses, cams, options)


def triangulate_and_add(
    rec: pycolmap.Reconstruction,
    elements: Sequence[tuple[int, int]],
    options: TriangulationOptions | None = None,
) -> tuple[int | None, TriangulatedPoint]:
    """Triangulate a track of ``[(image_id, point2D_idx), ...]`` and add it to ``rec`` with its inliers.

    Elements whose image is unregistered, or whose 2-D point already belongs to a 3-D point, are left out
    (and reported as outliers in the returned mask, which is over ``elements``).  Returns
    ``(point3D_id or None, result)``.
    """
    usable = []
    for k, (iid, idx) in enumerate(elements):
        img = rec.image(int(iid))
        if img.has_pose and int(idx) < img.num_points2D() and not img.points2D[int(idx)].has_point3D():
            usable.append(k)
    full_mask = np.zeros(len(elements), bool)
    errors = np.full(len(elements), np.inf)
    if len(usable) < 2:
        return None, TriangulatedPoint(False, inlier_mask=full_mask, errors_px=errors,
                                       reason=f"triangulation: {len(usable)} usable view(s) < 2")
    obs = [(elements[k][0], rec.image(int(elements[k][0])).points2D[int(elements[k][1])].xy) for k in usable]
    res = triangulate_track(rec, obs, options)
    full_mask[usable] = res.inlier_mask
    errors[usable] = res.errors_px
    res.inlier_mask, res.errors_px = full_mask, errors
    if not res.success:
        return None, res
    track = pycolmap.Track()
    for k in np.flatnonzero(full_mask):
        track.add_element(int(elements[k][0]), int(elements[k][1]))
    pid = rec.add_point3D(res.xyz, track)
    return int(pid), res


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


def point_triangulation_angles(rec: pycolmap.Reconstruction, point_ids: Iterable[int] | None = None) -> dict[int, float]:
    """Largest triangulation angle (degrees) of each point over its registered observations."""
    centres: dict[int, np.ndarray] = {}
    out: dict[int, float] = {}
    ids = rec.points3D.keys() if point_ids is None else point_ids
    for pid in ids:
        p = rec.points3D[int(pid)]
        cs = []
        for el in p.track.elements:
            c = centres.get(el.image_id)
            if c is None:
                c = np.asarray(rec.image(el.image_id).projection_center(), dtype=np.float64)
                centres[el.image_id] = c
            cs.append(c)
        out[int(pid)] = triangulation_angle_deg(np.array(cs), p.xyz)
    return out


def filter_points(
    rec: pycolmap.Reconstruction,
    max_reproj_error: float = 4.0,
    min_tri_angle_deg: float = 1.5,
    point_ids: Iterable[int] | None = None,
) -> int:
    """Filter 3-D points of ``rec`` in place (all points, or only ``point_ids``); returns observations removed.

    1. Every observation with reprojection error > ``max_reproj_error`` px or non-positive depth is deleted
       (a point left with a single observation is deleted with it, as pycolmap does).
    2. Every remaining point whose largest triangulation angle is < ``min_tri_angle_deg`` is deleted.

    The return value counts observations (like COLMAP's ``FilterPoints3D``), so deleting a 2-view point counts 2.
    """
    ids = list(rec.points3D.keys()) if point_ids is None else [int(p) for p in point_ids if rec.exists_point3D(int(p))]
    before = rec.compute_num_observations()
    obs = gather_observations(rec, ids)
    err, depth = observation_errors(rec, obs)
    bad = ~(err <= max_reproj_error) | ~(depth > 0)
    for iid, idx in zip(obs.image_ids[bad].tolist(), obs.point2D_idx[bad].tolist()):
        img = rec.image(iid)
        if img.points2D[idx].has_point3D():  # may have gone with a deleted 2-view point
            rec.delete_observation(iid, idx)
    remaining = [p for p in ids if rec.exists_point3D(p)]
    if min_tri_angle_deg > 0:
        for pid, ang in point_triangulation_angles(rec, remaining).items():
            if ang < min_tri_angle_deg:
                rec.delete_point3D(pid)
    return int(before - rec.compute_num_observations())


def reprojection_errors(rec: pycolmap.Reconstruction, point_ids: Iterable[int] | None = None) -> float:
    """Mean reprojection error (px) over all observations of ``rec`` (or of ``point_ids``); 0 when none."""
    obs = gather_observations(rec, point_ids)
    if len(obs) == 0:
        return 0.0
    err, _ = observation_errors(rec, obs)
    return float(np.mean(err))


def mean_track_length(rec: pycolmap.Reconstruction) -> float:
    """Mean number of observations per 3-D point (0 when there is no point)."""
    n = rec.num_points3D()
    return float(rec.compute_num_observations()) / n if n else 0.0
