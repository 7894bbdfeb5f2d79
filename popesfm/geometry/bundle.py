"""GTSAM bundle adjustment of a ``pycolmap.Reconstruction`` (global or local), in place.

Conventions
-----------
* The reconstruction holds pycolmap poses ``cam_from_world`` (``X_cam = R @ X_world + t``, OpenCV axes).
  GTSAM's ``Pose3`` of a camera is the *inverse*, ``world_from_cam`` (the camera's pose in the world), with
  the same OpenCV axes (``PinholeCamera`` projects with z forward).  :func:`pose3_from_rigid3d` and
  :func:`rigid3d_from_pose3` convert between them; nothing else in this module touches a pose matrix.
* Pixels: COLMAP's convention (image corner at (0, 0)).  COLMAP's principal point already includes it, so a
  GTSAM calibration built from the same ``cx, cy`` projects to the same pixels as ``pycolmap.Camera``.

Intrinsics (one calibration per pycolmap camera, shared by all its images)
---------------------------------------------------------------------------
Held constant: a ``GenericProjectionFactor`` with a fixed ``Cal3_S2`` (SIMPLE_PINHOLE, PINHOLE) or
``Cal3DS2`` (SIMPLE_RADIAL, RADIAL, OPENCV: radial ``1 + k1 r^2 + k2 r^4`` and OpenCV tangential terms,
the same polynomial as COLMAP).  Refined: a ``GeneralSFMFactor2`` with a calibration variable

=============== ================ ==========================================================
COLMAP model    GTSAM type       optimised components (the others held by a tight prior)
=============== ================ ==========================================================
SIMPLE_PINHOLE  ``Cal3f``        f (principal point is a constant of Cal3f)
PINHOLE         ``Cal3_S2``      fx, fy [, cx, cy]; skew held at 0
SIMPLE_RADIAL   ``Cal3Bundler``  f [, k]; k2 held at 0 (Cal3Bundler = f, k1, k2, fixed cx, cy)
RADIAL          ``Cal3Bundler``  f [, k1, k2]
OPENCV          ``Cal3DS2``      fx, fy [, cx, cy] [, k1, k2, p1, p2]; skew held at 0
=============== ================ ==========================================================

Principal-point refinement is possible only for PINHOLE and OPENCV (the GTSAM types for the other models
keep it constant, as COLMAP's default ``refine_principal_point=False`` does); the report notes it.

Gauge (7 DoF of a similarity: rotation, translation, scale)
------------------------------------------------------------
The *constant* images are ``fixed_image_ids`` plus, in local BA, every registered image outside
``image_ids`` that observes one of the optimised points (its pose is a constraint, never changed).
* no constant image: the lowest image id of ``image_ids`` is held constant (pass the prompt's image id in
  ``fixed_image_ids`` to anchor the world frame on the prompt camera, whose pose is the identity);
* exactly one constant image (C0) and no constant point seen by an optimised image: C0's pose fixes rotation
  and translation, and the scale is fixed by holding one coordinate of the *scale anchor* point (the optimised
  point with the most observations in the problem, ties to the lowest id): the world axis along which
  ``X - C0`` is largest (>= |X - C0| / sqrt 3).  A point is used rather than a second camera because Point3
  retracts linearly, so the tight prior is exactly linear; a tight prior on a camera's position or baseline
  length is curved under Pose3's retraction and stalls Levenberg–Marquardt (measured: 50+ iterations instead
  of 12 on the same problem).  The other coordinates of that point stay free;
* two or more constant images with distinct centres fix the gauge by themselves.
Constant poses / points are GTSAM variables under a tight prior (sigma 1e-7 relative to the scene size) and
are never written back, so they stay bit-identical in the reconstruction.
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pycolmap

from .observations import Observations, gather_observations, observation_errors

__all__ = [
    "SUPPORTED_CAMERA_MODELS",
    "BundleConfig",
    "BundleReport",
    "bundle_adjust",
    "covisible_images",
    "pose3_from_rigid3d",
    "rigid3d_from_pose3",
]

SUPPORTED_CAMERA_MODELS = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV")


@dataclass
class BundleConfig:
    """Bundle-adjustment settings.

    ``sigma_px``: pixel noise of an observation; ``huber_px``: Huber threshold (px) of the robust loss;
    ``refine_*``: which intrinsics are optimised (for cameras used by an optimised image); LM parameters
    go to ``gtsam.LevenbergMarquardtParams``; ``gauge_sigma``: relative sigma of the priors that hold
    constant poses / points / fixed calibration components.
    """

    sigma_px: float = 1.0
    huber_px: float = 2.0
    max_iterations: int = 50
    relative_error_tol: float = 1e-5  # the Huber tail converges linearly; 1e-5 stops within 0.1 % of the optimum
    absolute_error_tol: float = 1e-6
    lambda_initial: float = 1e-4
    lambda_factor: float = 10.0
    diagonal_damping: bool = True
    ordering: str = "COLAMD"  # "COLAMD" | "METIS" | "SCHUR" (points, then poses, then calibrations)
    linear_solver: str = "MULTIFRONTAL_CHOLESKY"
    refine_focal_length: bool = False
    refine_principal_point: bool = False
    refine_extra_params: bool = False
    refine_points: bool = True
    min_track_length: int = 2  # points with fewer usable observations in the problem are held constant (>= 2)
    gauge_sigma: float = 1e-7
    verbose: bool = False

    def check(self) -> None:
        """Raise ValueError (one line) for a value GTSAM cannot use."""
        from ..config import check_fields

        check_fields(
            self,
            {
                "sigma_px": (1e-9, None),
                "huber_px": (1e-9, None),
                "max_iterations": (1, None),
                "relative_error_tol": (0.0, None),
                "absolute_error_tol": (0.0, None),
                "lambda_initial": (0.0, None),
                "lambda_factor": (1.0, None),
                "min_track_length": (2, None),
                "gauge_sigma": (1e-15, None),
            },
            {
                "ordering": ("COLAMD", "METIS", "SCHUR"),
                "linear_solver": (
                    "MULTIFRONTAL_CHOLESKY",
                    "MULTIFRONTAL_QR",
                    "SEQUENTIAL_CHOLESKY",
                    "SEQUENTIAL_QR",
                    "CHOLMOD",
                ),
            },
        )


@dataclass
class BundleReport:
    """What :func:`bundle_adjust` did.  RMSE / median are over the problem's observations (px), outliers included."""

    initial_rmse: float
    final_rmse: float
    initial_median: float
    final_median: float
    iterations: int
    seconds: float
    num_residuals: int
    num_images: int  # optimised images
    num_constant_images: int
    num_points: int  # optimised points
    num_constant_points: int
    num_skipped: int  # observations left out (point behind the camera at the start)
    initial_cost: float = 0.0  # GTSAM objective (robust, whitened)
    final_cost: float = 0.0
    gauge: str = ""
    notes: list[str] = field(default_factory=list)

    def to_json(self) -> dict:
        d = dict(self.__dict__)
        for k, v in d.items():
            if isinstance(v, float):
                d[k] = round(v, 6)
        return d


# --------------------------------------------------------------------------------------------- poses


def pose3_from_rigid3d(cam_from_world: pycolmap.Rigid3d):
    """pycolmap ``cam_from_world`` -> GTSAM ``Pose3`` ``world_from_cam`` (same OpenCV camera axes)."""
    import gtsam

    m = np.asarray(cam_from_world.matrix(), dtype=np.float64)
    r_cw, t_cw = m[:, :3], m[:, 3]
    return gtsam.Pose3(gtsam.Rot3(r_cw.T), -r_cw.T @ t_cw)


def rigid3d_from_pose3(world_from_cam) -> pycolmap.Rigid3d:
    """GTSAM ``Pose3`` ``world_from_cam`` -> pycolmap ``cam_from_world``."""
    r_wc = np.asarray(world_from_cam.rotation().matrix(), dtype=np.float64)
    t_wc = np.asarray(world_from_cam.translation(), dtype=np.float64)
    return pycolmap.Rigid3d(pycolmap.Rotation3d(r_wc.T), -r_wc.T @ t_wc)


# ---------------------------------------------------------------------------------------- calibration


def _fixed_calibration(camera: pycolmap.Camera):
    """A constant GTSAM calibration projecting exactly as ``camera``; returns (calibration, factor class)."""
    import gtsam

    name, p = camera.model.name, np.asarray(camera.params, dtype=np.float64)
    if name == "SIMPLE_PINHOLE":
        return gtsam.Cal3_S2(p[0], p[0], 0.0, p[1], p[2]), gtsam.GenericProjectionFactorCal3_S2
    if name == "PINHOLE":
        return gtsam.Cal3_S2(p[0], p[1], 0.0, p[2], p[3]), gtsam.GenericProjectionFactorCal3_S2
    if name == "SIMPLE_RADIAL":
        return gtsam.Cal3DS2(p[0], p[0], 0.0, p[1], p[2], p[3], 0.0, 0.0, 0.0), gtsam.GenericProjectionFactorCal3DS2
    if name == "RADIAL":
        return gtsam.Cal3DS2(p[0], p[0], 0.0, p[1], p[2], p[3], p[4], 0.0, 0.0), gtsam.GenericProjectionFactorCal3DS2
    if name == "OPENCV":
        return gtsam.Cal3DS2(p[0], p[1], 0.0, p[2], p[3], *p[4:8]), gtsam.GenericProjectionFactorCal3DS2
    raise ValueError(_unsupported(name))


def _unsupported(name: str) -> str:
    return f"bundle_adjust: camera model {name} is not supported (supported: {', '.join(SUPPORTED_CAMERA_MODELS)})"


@dataclass
class _VarCalib:
    value: Any  # gtsam calibration
    factor: type  # GeneralSFMFactor2<Calib>
    prior: type | None  # PriorFactor<Calib>
    free: np.ndarray  # (dim,) bool: optimised components
    getter: str  # Values.atXXX


def _variable_calibration(camera: pycolmap.Camera, cfg: BundleConfig, notes: list[str]) -> _VarCalib | None:
    """The calibration variable of a refined camera, or None when none of its parameters is refined."""
    import gtsam

    name, p = camera.model.name, np.asarray(camera.params, dtype=np.float64)
    fo, pp, ex = cfg.refine_focal_length, cfg.refine_principal_point, cfg.refine_extra_params
    if pp and name in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL"):
        notes.append(f"camera {camera.camera_id} ({name}): principal point kept constant (GTSAM type has it fixed)")
    if name == "SIMPLE_PINHOLE":
        if not fo:
            return None
        return _VarCalib(gtsam.Cal3f(p[0], p[1], p[2]), gtsam.GeneralSFMFactor2Cal3f, None, np.array([True]), "atCal3f")
    cal: Any  # the gtsam calibration type of the model
    if name == "PINHOLE":
        free = np.array([fo, fo, False, pp, pp])
        cal = gtsam.Cal3_S2(p[0], p[1], 0.0, p[2], p[3])
        vc = _VarCalib(cal, gtsam.GeneralSFMFactor2Cal3_S2, gtsam.PriorFactorCal3_S2, free, "atCal3_S2")
    elif name in ("SIMPLE_RADIAL", "RADIAL"):
        k2 = p[4] if name == "RADIAL" else 0.0
        free = np.array([fo, ex, ex and name == "RADIAL"])
        cal = gtsam.Cal3Bundler(p[0], p[3], k2, p[1], p[2])
        vc = _VarCalib(cal, gtsam.GeneralSFMFactor2Cal3Bundler, gtsam.PriorFactorCal3Bundler, free, "atCal3Bundler")
    elif name == "OPENCV":
        free = np.array([fo, fo, False, pp, pp, ex, ex, ex, ex])
        cal = gtsam.Cal3DS2(p[0], p[1], 0.0, p[2], p[3], *p[4:8])
        vc = _VarCalib(cal, gtsam.GeneralSFMFactor2Cal3DS2, gtsam.PriorFactorCal3DS2, free, "atCal3DS2")
    else:
        raise ValueError(_unsupported(name))
    return vc if vc.free.any() else None


def _params_from_calibration(camera: pycolmap.Camera, cal) -> np.ndarray:
    """COLMAP parameter vector of ``camera``'s model from an optimised GTSAM calibration."""
    name, p = camera.model.name, np.asarray(camera.params, dtype=np.float64).copy()
    if name == "SIMPLE_PINHOLE":
        p[0] = cal.fx()
    elif name == "PINHOLE":
        p[:] = [cal.fx(), cal.fy(), cal.px(), cal.py()]
    elif name == "SIMPLE_RADIAL":
        p[0], p[3] = cal.fx(), cal.k1()
    elif name == "RADIAL":
        p[0], p[3], p[4] = cal.fx(), cal.k1(), cal.k2()
    elif name == "OPENCV":
        p[:] = [cal.fx(), cal.fy(), cal.px(), cal.py(), cal.k1(), cal.k2(), cal.p1(), cal.p2()]
    return p


# ------------------------------------------------------------------------------------------- selection


def covisible_images(
    rec: pycolmap.Reconstruction, image_id: int, max_images: int = 10, min_shared: int = 1
) -> list[int]:
    """Registered images sharing >= ``min_shared`` 3-D points with ``image_id``, most shared first (at most
    ``max_images``; ties broken by image id).  The usual neighbourhood of a local bundle adjustment."""
    counts: Counter[int] = Counter()
    img = rec.image(int(image_id))
    for p2d in img.get_observation_points2D():
        for el in rec.points3D[p2d.point3D_id].track.elements:
            if el.image_id != image_id:
                counts[el.image_id] += 1
    ranked = sorted((c for c in counts.items() if c[1] >= min_shared), key=lambda c: (-c[1], c[0]))
    return [int(i) for i, _ in ranked[:max_images]]


def _trivial_frame_check(rec: pycolmap.Reconstruction, image_id: int) -> None:
    img = rec.image(image_id)
    frame = rec.frame(img.frame_id)
    if frame.num_data_ids() != 1:
        raise ValueError(
            f"bundle_adjust: image {image_id} ({img.name}) belongs to a frame with {frame.num_data_ids()} images; "
            "only trivial rigs (one image per frame) are supported"
        )


# ------------------------------------------------------------------------------------------------ BA


def _rmse_median(err: np.ndarray) -> tuple[float, float]:
    e = err[np.isfinite(err)]
    if len(e) == 0:
        return 0.0, 0.0
    return float(np.sqrt(np.mean(e**2))), float(np.median(e))


def bundle_adjust(
    rec: pycolmap.Reconstruction,
    image_ids: Iterable[int] | None = None,
    fixed_image_ids: Iterable[int] | None = None,
    point_ids: Iterable[int] | None = None,
    config: BundleConfig | None = None,
) -> BundleReport:
    """Bundle-adjust ``rec`` in place with GTSAM Levenberg–Marquardt and a Huber loss.

    ``image_ids``: images whose pose is optimised (default: all registered images = global BA).
    ``fixed_image_ids``: images whose pose is held constant (gauge; see the module docstring).
    ``point_ids``: points optimised (default: every point observed by an optimised image).  Points observed
    by optimised images but not in ``point_ids`` are held constant; registered images outside ``image_ids``
    that observe an optimised point are constant constraints (local BA).  Poses are pycolmap
    ``cam_from_world`` before and after; the optimised images' frames (``rig_from_world`` of trivial rigs),
    point positions and refined camera parameters are written back, and point errors updated.
    """
    import gtsam

    cfg = config or BundleConfig()
    t0 = time.perf_counter()
    notes: list[str] = []
    reg = {int(i) for i in rec.reg_image_ids()}
    fixed = {int(i) for i in (fixed_image_ids or ())}
    for i in fixed:
        if i not in reg:
            raise ValueError(f"bundle_adjust: fixed image {i} is not registered")
    if image_ids is None:
        var_imgs = reg - fixed
    else:
        var_imgs = {int(i) for i in image_ids}
        missing = var_imgs - reg
        if missing:
            raise ValueError(f"bundle_adjust: images {sorted(missing)} are not registered")
        var_imgs -= fixed

    # --- points and observations of the problem
    if point_ids is None:
        var_pts: set[int] = set()
        for iid in var_imgs:
            var_pts.update(int(p.point3D_id) for p in rec.image(iid).get_observation_points2D())
        const_pts: set[int] = set()
    else:
        var_pts = {int(p) for p in point_ids if rec.exists_point3D(int(p))}
        seen: set[int] = set()
        for iid in var_imgs:
            seen.update(int(p.point3D_id) for p in rec.image(iid).get_observation_points2D())
        const_pts = seen - var_pts
    all_pts = sorted(var_pts | const_pts)
    obs = gather_observations(rec, all_pts)
    obs_reg = np.isin(obs.image_ids, np.fromiter(reg, dtype=np.int64, count=len(reg)))
    obs = Observations(obs.point3D_ids[obs_reg], obs.image_ids[obs_reg], obs.point2D_idx[obs_reg], obs.xy[obs_reg])
    # constant-point observations only matter in optimised images
    keep = np.isin(obs.point3D_ids, np.fromiter(var_pts, dtype=np.int64, count=len(var_pts))) | np.isin(
        obs.image_ids, np.fromiter(var_imgs, dtype=np.int64, count=len(var_imgs))
    )
    obs = Observations(obs.point3D_ids[keep], obs.image_ids[keep], obs.point2D_idx[keep], obs.xy[keep])
    err0, depth0 = observation_errors(rec, obs)
    use = depth0 > 0  # observations behind their camera are left out (the point filter removes them)
    num_skipped = int(np.count_nonzero(~use))
    rmse0, med0 = _rmse_median(err0[use])
    if not cfg.refine_points:
        const_pts |= var_pts
        var_pts = set()
    else:  # a point needs two rays to be determined: shorter tracks are held constant
        pid_u, cnt = np.unique(obs.point3D_ids[use], return_counts=True)
        n_used = dict(zip(pid_u.tolist(), cnt.tolist()))
        short = {p for p in var_pts if n_used.get(p, 0) < max(2, cfg.min_track_length)}
        var_pts -= short
        const_pts |= short
    img_u, cnt = np.unique(obs.image_ids[use], return_counts=True)
    n_img_obs = dict(zip(img_u.tolist(), cnt.tolist()))
    weak = {i for i in var_imgs if n_img_obs.get(i, 0) < 3}  # a pose needs >= 3 points
    if weak:
        notes.append(f"images {sorted(weak)} held constant: fewer than 3 observations in the problem")
        var_imgs -= weak

    problem_imgs = {int(i) for i in img_u} | var_imgs
    const_imgs = (problem_imgs - var_imgs) | (fixed & problem_imgs)
    for iid in problem_imgs:
        _trivial_frame_check(rec, iid)

    def _report(**kw) -> BundleReport:
        base: dict[str, Any] = dict(
            initial_rmse=rmse0,
            final_rmse=rmse0,
            initial_median=med0,
            final_median=med0,
            iterations=0,
            seconds=time.perf_counter() - t0,
            num_residuals=int(use.sum()),
            num_images=len(var_imgs),
            num_constant_images=len(const_imgs),
            num_points=len(var_pts),
            num_constant_points=len(const_pts),
            num_skipped=num_skipped,
            notes=notes,
        )
        base.update(kw)
        return BundleReport(**base)

    if not var_imgs and not var_pts:
        return _report(gauge="nothing to optimise")

    # --- gauge
    centre = {iid: np.asarray(rec.image(iid).projection_center(), dtype=np.float64) for iid in problem_imgs}
    pts_xyz = {pid: np.asarray(rec.points3D[pid].xyz, dtype=np.float64) for pid in all_pts}
    if pts_xyz:
        cloud = np.array(list(pts_xyz.values()))
        scene = float(np.median(np.linalg.norm(np.array(list(centre.values())) - np.median(cloud, axis=0), axis=1)))
    else:
        scene = 1.0
    scene = scene if np.isfinite(scene) and scene > 0 else 1.0
    scale_anchor: tuple[int, int] | None = None  # (point id, world axis)
    if not const_imgs and var_imgs:
        anchor = min(var_imgs)
        var_imgs.discard(anchor)
        const_imgs.add(anchor)
    if var_imgs and var_pts:
        cs = sorted(const_imgs)
        distinct = [c for c in cs[1:] if np.linalg.norm(centre[c] - centre[cs[0]]) > 1e-9 * scene]
        var_idx = np.isin(obs.image_ids, np.fromiter(var_imgs, dtype=np.int64, count=len(var_imgs)))
        const_seen = bool(const_pts) and bool(
            np.isin(obs.point3D_ids[var_idx], np.fromiter(const_pts, dtype=np.int64, count=len(const_pts))).any()
        )
        if not distinct and not const_seen:
            c0 = cs[0]
            vp = np.isin(obs.point3D_ids, np.fromiter(var_pts, dtype=np.int64, count=len(var_pts)))
            pid_u, cnt = np.unique(obs.point3D_ids[vp & use], return_counts=True)
            for k in np.lexsort((pid_u, -cnt)):
                pid = int(pid_u[k])
                b = pts_xyz[pid] - centre[c0]
                if float(np.linalg.norm(b)) > 1e-9 * scene:
                    scale_anchor = (pid, int(np.argmax(np.abs(b))))
                    break
            if scale_anchor is None:
                notes.append("scale gauge not fixed: no optimised point away from the constant camera")
    gauge = f"constant poses {sorted(const_imgs)}"
    if scale_anchor is not None:
        pid, ax = scale_anchor
        gauge += f"; scale: point {pid} held along world {'xyz'[ax]} at {pts_xyz[pid][ax]:.6g}"
    elif const_pts:
        gauge += f"; {len(const_pts)} constant points"

    # --- graph
    xkey = lambda i: gtsam.symbol("x", i)
    pkey = lambda i: gtsam.symbol("p", i)
    kkey = lambda i: gtsam.symbol("k", i)
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    base_noise = gtsam.noiseModel.Isotropic.Sigma(2, cfg.sigma_px)
    noise = gtsam.noiseModel.Robust.Create(
        gtsam.noiseModel.mEstimator.Huber.Create(cfg.huber_px / cfg.sigma_px), base_noise
    )

    for iid in sorted(problem_imgs):
        values.insert(xkey(iid), pose3_from_rigid3d(rec.image(iid).cam_from_world()))
    s = cfg.gauge_sigma
    pose_prior = gtsam.noiseModel.Diagonal.Sigmas(np.array([s, s, s, s * scene, s * scene, s * scene]))
    for iid in sorted(const_imgs):
        graph.add(gtsam.PriorFactorPose3(xkey(iid), values.atPose3(xkey(iid)), pose_prior))
    for pid in all_pts:
        values.insert(pkey(pid), pts_xyz[pid])
    if scale_anchor is not None:
        pid, ax = scale_anchor
        prec = np.zeros(3)
        prec[ax] = 1.0 / (s * scene) ** 2
        graph.add(gtsam.PriorFactorPoint3(pkey(pid), pts_xyz[pid], gtsam.noiseModel.Diagonal.Precisions(prec)))
    pt_prior = gtsam.noiseModel.Isotropic.Sigma(3, s * scene)
    for pid in sorted(const_pts):
        graph.add(gtsam.PriorFactorPoint3(pkey(pid), pts_xyz[pid], pt_prior))

    # calibrations: refined for cameras used by an optimised image
    cam_ids = {int(rec.image(i).camera_id) for i in problem_imgs}
    refine_cams = {int(rec.image(i).camera_id) for i in var_imgs}
    var_cal: dict[int, _VarCalib] = {}
    fixed_cal: dict[int, tuple[object, type]] = {}
    for cid in sorted(cam_ids):
        cam = rec.camera(cid)
        vc = _variable_calibration(cam, cfg, notes) if cid in refine_cams else None
        if vc is None:
            fixed_cal[cid] = _fixed_calibration(cam)
            continue
        var_cal[cid] = vc
        values.insert(kkey(cid), vc.value)
        if vc.prior is not None and not vc.free.all():
            prec = np.where(vc.free, 0.0, 1.0 / s**2)  # free components: no information
            graph.add(vc.prior(kkey(cid), vc.value, gtsam.noiseModel.Diagonal.Precisions(prec)))

    img_cam = {iid: int(rec.image(iid).camera_id) for iid in problem_imgs}
    for pid, iid, xy in zip(obs.point3D_ids[use].tolist(), obs.image_ids[use].tolist(), obs.xy[use]):
        cid = img_cam[iid]
        vc = var_cal.get(cid)
        if vc is not None:
            graph.add(vc.factor(xy, noise, xkey(iid), pkey(pid), kkey(cid)))
        else:
            cal, fac = fixed_cal[cid]
            graph.add(fac(xy, noise, xkey(iid), pkey(pid), cal))

    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(int(cfg.max_iterations))
    params.setRelativeErrorTol(float(cfg.relative_error_tol))
    params.setAbsoluteErrorTol(float(cfg.absolute_error_tol))
    params.setlambdaInitial(float(cfg.lambda_initial))
    params.setlambdaFactor(float(cfg.lambda_factor))
    params.setDiagonalDamping(bool(cfg.diagonal_damping))
    if cfg.ordering == "SCHUR":  # points first, then poses, then calibrations: the classic BA elimination
        ordering = gtsam.Ordering()
        for pid in all_pts:
            ordering.push_back(pkey(pid))
        for iid in sorted(problem_imgs):
            ordering.push_back(xkey(iid))
        for cid in sorted(var_cal):
            ordering.push_back(kkey(cid))
        params.setOrdering(ordering)
    else:
        params.setOrderingType(cfg.ordering)
    params.setLinearSolverType(cfg.linear_solver)
    if cfg.verbose:
        params.setVerbosityLM("SUMMARY")
    initial_cost = float(graph.error(values))
    optimizer = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
    result = optimizer.optimize()
    final_cost = float(graph.error(result))
    iterations = int(optimizer.iterations())

    # --- write back (only what was optimised)
    for iid in var_imgs:
        rec.frame(rec.image(iid).frame_id).rig_from_world = rigid3d_from_pose3(result.atPose3(xkey(iid)))
    for pid in var_pts:
        rec.points3D[pid].xyz = np.asarray(result.atPoint3(pkey(pid)), dtype=np.float64)
    for cid, vc in var_cal.items():
        cam = rec.camera(cid)
        cam.params = _params_from_calibration(cam, getattr(result, vc.getter)(kkey(cid))).tolist()
    rec.update_point_3d_errors()

    err1, _ = observation_errors(rec, obs)
    rmse1, med1 = _rmse_median(err1[use])
    return _report(
        final_rmse=rmse1,
        final_median=med1,
        iterations=iterations,
        seconds=time.perf_counter() - t0,
        initial_cost=initial_cost,
        final_cost=final_cost,
        gauge=gauge,
    )
