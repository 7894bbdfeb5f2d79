"""Two-view relative pose from correspondences with known intrinsics, with degeneracy handling.

Pose convention (everywhere in this module)
-------------------------------------------
``(R, t)`` maps camera-0 coordinates to camera-1 coordinates: ``X_1 = R @ X_0 + t`` (OpenCV camera axes:
x right, y down, z forward).  In pycolmap terms this is ``cam1_from_cam0``.  Keypoints and ``K`` follow
the COLMAP pixel convention (top-left image corner at (0, 0), centre of the top-left pixel at (0.5, 0.5)).
``t`` has unit norm (the scale of a two-view reconstruction is unobservable), except for the
``"rotation"`` model (no observable baseline) where ``t`` is the zero vector; :func:`scale_from_box` turns
a unit ``t`` into a metric one when the object's size is known.

Models (chosen like COLMAP's two-view geometry, see :func:`relative_pose`)
------------------------------------------------------------------------
* ``"essential"``: 5-point essential matrix in LO-RANSAC (pycolmap, tangent Sampson error) or MAGSAC++
  (OpenCV), cheirality check, non-linear refinement on the inliers.
* ``"rotation"``: a rotation-only model (``x_1 ~ K_1 R K_0^-1 x_0``, 2-point RANSAC + Kabsch) for pairs
  whose parallax is too small for the essential matrix (nearly pure rotation).
* ``"homography"``: a plane-induced homography decomposed into (R, t) with the cheirality check, used when
  a homography explains nearly all essential-matrix inliers and its pose has at least as much support.

A pair whose evidence is weak is returned with ``status="failed"`` and a reason (too few matches or
inliers, too low an inlier ratio, a rotation that changes when some matches are left out (``bootstrap``),
an ill-conditioned rotation) instead of a wrong pose.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .epipolar import (
    bearings,
    mean_focal,
    normalized_points,
    sampson_error,
    sampson_residual,
    skew,
    triangulate,
)
from .rotation_model import fit_rotation_model
from .rotations import rotation_difference_deg

__all__ = [
    "TwoViewConfig",
    "TwoViewResult",
    "relative_pose",
    "scale_from_box",
]


@dataclass
class TwoViewConfig:
    """Constants of :func:`relative_pose` (all overridable with ``--set twoview.KEY=VALUE``)."""

    estimator: str = (
        "magsac"  # essential-matrix estimator: "magsac" (OpenCV USAC MAGSAC++) | "ransac" | "pycolmap" (LO-RANSAC)
    )
    max_error_px: float = 2.0  # inlier threshold (pixels; Sampson / reprojection error)
    confidence: float = 0.9999
    max_iters: int = 10000
    min_iters: int = 200
    refine: bool = True  # non-linear refinement of the essential pose on its inliers
    seed: int = 0  # RANSAC seed (fixed: repeatable results)
    # Degeneracy handling.
    detect_degenerate: bool = True  # fit rotation-only and homography models and choose like COLMAP
    min_tri_angle_deg: float = 1.0  # median triangulation angle below this (and the rotation explaining
    # max_h_inlier_ratio of the essential inliers) -> rotation-only model
    max_rot_inlier_ratio: float = 1.1  # rotation inliers >= this * essential inliers -> rotation-only model
    max_h_inlier_ratio: float = 0.8  # homography inliers > this * essential inliers -> try the planar pose
    # Calibrated failure (a pose is only claimed when the evidence supports it).
    min_matches: int = 15
    min_inliers: int = 15
    min_inlier_ratio: float = 0.0
    max_rot_sigma_deg: float = 180.0  # fail when the rotation's 1-sigma uncertainty (Gauss-Newton) exceeds this
    bootstrap: int = 0  # re-estimate on this many random subsets of the matches (0 = off) ...
    bootstrap_fraction: float = 0.8  # ... each holding this share of them
    max_rot_spread_deg: float = float("inf")  # fail when the median bootstrap rotation deviates more than this

    def check(self) -> None:
        """Raise ValueError (one line) for a value the estimators cannot use."""
        from ..config import check_fields

        check_fields(
            self,
            {
                "max_error_px": (1e-9, None),
                "confidence": (0.0, 1.0),
                "max_iters": (1, None),
                "min_iters": (0, None),
                "min_tri_angle_deg": (0.0, 180.0),
                "max_rot_inlier_ratio": (0.0, None),
                "max_h_inlier_ratio": (0.0, None),
                "min_matches": (0, None),
                "min_inliers": (0, None),
                "min_inlier_ratio": (0.0, 1.0),
                "max_rot_sigma_deg": (0.0, None),
                "bootstrap": (0, None),
                "bootstrap_fraction": (1e-3, 1.0),
                "max_rot_spread_deg": (0.0, math.inf),
            },
            {"estimator": ("magsac", "ransac", "pycolmap")},
        )


@dataclass
class TwoViewResult:
    """Output of :func:`relative_pose`: ``X_1 = R @ X_0 + t`` (camera 0 -> camera 1, OpenCV axes).

    ``status`` is ``"ok"`` or ``"failed"`` (then ``reason`` says why; R and t may still hold the best
    estimate, for diagnostics, or be None when none could be computed).  ``t`` is unit-norm, zero for the
    ``"rotation"`` model.  ``inlier_mask`` is (N,) bool over the input correspondences.
    """

    status: str
    reason: str = ""
    R: np.ndarray | None = None
    t: np.ndarray | None = None
    inlier_mask: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    num_matches: int = 0
    num_inliers: int = 0
    model: str = ""  # "essential" | "rotation" | "homography" | "" (nothing estimated)
    tri_angle_deg: float = 0.0  # median triangulation angle of the essential inliers
    rot_sigma_deg: float = float("inf")  # 1-sigma rotation uncertainty (largest axis) from the Gauss-Newton covariance
    rot_spread_deg: float | None = None  # median rotation change over the bootstrap re-estimates (None: not run)
    support: dict[str, int] = field(default_factory=dict)  # inliers of each model tried
    seconds: float = 0.0

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    @property
    def inlier_ratio(self) -> float:
        return self.num_inliers / max(self.num_matches, 1)

    def to_json(self) -> dict[str, Any]:
        return {
            "status": self.status,
            "reason": self.reason,
            "model": self.model,
            "R": None if self.R is None else np.asarray(self.R).tolist(),
            "t": None if self.t is None else np.asarray(self.t).tolist(),
            "num_matches": self.num_matches,
            "num_inliers": self.num_inliers,
            "tri_angle_deg": round(float(self.tri_angle_deg), 3),
            "rot_sigma_deg": None if not np.isfinite(self.rot_sigma_deg) else round(float(self.rot_sigma_deg), 3),
            "rot_spread_deg": None if self.rot_spread_deg is None else round(float(self.rot_spread_deg), 3),
            "support": dict(self.support),
            "seconds": round(self.seconds, 4),
        }


# ---------------------------------------------------------------------------------------------------
# small helpers
# ---------------------------------------------------------------------------------------------------


def _camera(K: np.ndarray, size: tuple[int, int] | None):
    import pycolmap

    fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
    if size is None:
        size = (max(int(round(2 * abs(cx))), 1), max(int(round(2 * abs(cy))), 1))
    return pycolmap.Camera(model="PINHOLE", width=int(size[0]), height=int(size[1]), params=[fx, fy, cx, cy])


# ---------------------------------------------------------------------------------------------------
# models
# ---------------------------------------------------------------------------------------------------


def _ransac_options(cfg: TwoViewConfig, max_error: float):
    import pycolmap

    return pycolmap.RANSACOptions(
        max_error=float(max_error),
        confidence=float(cfg.confidence),
        min_inlier_ratio=0.01,
        min_num_trials=int(cfg.min_iters),
        max_num_trials=int(cfg.max_iters),
        random_seed=int(cfg.seed),
    )


def _essential(kpts0, kpts1, K0, K1, cfg: TwoViewConfig, sizes) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(R, t_unit, inlier_mask) of the essential-matrix model, or None."""
    import pycolmap

    cam0, cam1 = _camera(K0, sizes[0]), _camera(K1, sizes[1])
    if cfg.estimator == "pycolmap":
        res = pycolmap.estimate_relative_pose(cam0, kpts0, cam1, kpts1, _ransac_options(cfg, cfg.max_error_px))
        if res is None:
            return None
        pose = res["cam2_from_cam1"]
        mask = np.asarray(res["inlier_mask"], bool).reshape(-1)
    elif cfg.estimator in ("magsac", "ransac"):
        import cv2

        f = mean_focal(K0, K1)
        n0 = normalized_points(kpts0, K0)
        n1 = normalized_points(kpts1, K1)
        method = cv2.USAC_MAGSAC if cfg.estimator == "magsac" else cv2.RANSAC
        cv2.setRNGSeed(int(cfg.seed))
        E, m_cv = cv2.findEssentialMat(
            n0,
            n1,
            np.eye(3),
            method=method,
            prob=float(cfg.confidence),
            threshold=float(cfg.max_error_px) / f,
            maxIters=int(cfg.max_iters),
        )
        if E is None or m_cv is None:
            return None
        E = E[:3]
        m = np.asarray(m_cv).reshape(-1).astype(bool)
        _, Rc, tc, m2 = cv2.recoverPose(E, n0, n1, np.eye(3), mask=m.astype(np.uint8).copy())
        mask = m & (np.asarray(m2).reshape(-1) > 0)
        if mask.sum() < 5:
            return None
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(Rc), tc.reshape(3))
    else:
        raise ValueError(f"unknown two-view estimator {cfg.estimator!r} (pycolmap | magsac | ransac)")
    if cfg.refine and mask.sum() >= 6:
        try:
            ref = pycolmap.refine_relative_pose(pose, cam0, kpts0, cam1, kpts1, mask)
        except Exception:  # pragma: no cover - refinement is best effort
            ref = None
        if ref is not None:
            pose = ref["cam2_from_cam1"]
    R = np.asarray(pose.rotation.matrix(), np.float64)
    t = np.asarray(pose.translation, np.float64).reshape(3)
    nt = np.linalg.norm(t)
    if nt < 1e-12:
        return None
    t = t / nt
    # Re-score after refinement: inliers by Sampson error and cheirality (points in front of both cameras).
    err = sampson_error(kpts0, kpts1, K0, K1, R, t)
    _, _, front = triangulate(kpts0, kpts1, K0, K1, R, t)
    mask = (err <= cfg.max_error_px) & front
    return R, t, mask


def _homography_pose(kpts0, kpts1, K0, K1, cfg: TwoViewConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray, int] | None:
    """(R, t_unit, Sampson-inlier mask of that pose, homography inliers) from a plane-induced homography."""
    import pycolmap

    res = pycolmap.estimate_homography_matrix(kpts0, kpts1, _ransac_options(cfg, cfg.max_error_px))
    if res is None:
        return None
    hmask = np.asarray(res["inlier_mask"], bool).reshape(-1)
    nH = int(hmask.sum())
    if nH < 4:
        return None
    try:
        dec = pycolmap.pose_from_homography_matrix(
            np.asarray(res["H"], np.float64), K0, K1, bearings(kpts0[hmask], K0), bearings(kpts1[hmask], K1)
        )
    except Exception:  # pragma: no cover
        return None
    pose = dec.get("cam2_from_cam1") if isinstance(dec, dict) else None
    if pose is None:
        return None
    R = np.asarray(pose.rotation.matrix(), np.float64)
    t = np.asarray(pose.translation, np.float64).reshape(3)
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
        return None
    if np.linalg.norm(t) < 1e-9:
        return R, np.zeros(3), hmask, nH
    t = t / np.linalg.norm(t)
    err = sampson_error(kpts0, kpts1, K0, K1, R, t)
    _, _, front = triangulate(kpts0, kpts1, K0, K1, R, t)
    return R, t, (err <= cfg.max_error_px) & front, nH


def _exp_so3(w: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(w).as_matrix()


def _rotation_sigma(kpts0, kpts1, K0, K1, R, t, mask, max_error_px: float) -> float:
    """Largest 1-sigma rotation uncertainty (degrees) of the pose on its inliers (Gauss-Newton covariance).

    The residuals are the Sampson distances (the rotation model's reprojection errors when ``t = 0``); the
    noise level is their RMS, at least 0.5 px.  Narrow-field object views are nearly affine, where the
    out-of-plane rotation trades off against the translation (bas-relief ambiguity): this number exposes it.
    """
    idx = np.flatnonzero(mask)
    if len(idx) < 6:
        return float("inf")
    p0, p1 = kpts0[idx], kpts1[idx]
    rotation_only = np.linalg.norm(t) < 1e-12
    if not rotation_only:
        # tangent basis of the unit translation
        a = np.array([1.0, 0, 0]) if abs(t[0]) < 0.9 else np.array([0, 1.0, 0])
        u = np.cross(t, a)
        u /= np.linalg.norm(u)
        v = np.cross(t, u)

    def resid(params: np.ndarray) -> np.ndarray:
        Rp = _exp_so3(params[:3]) @ R
        if rotation_only:
            b0 = bearings(p0, K0)
            p = (b0 @ Rp.T) @ K1.T
            return (p[:, :2] / p[:, 2:3] - p1).ravel()
        tp = t + params[3] * u + params[4] * v
        tp = tp / np.linalg.norm(tp)
        x0 = np.c_[normalized_points(p0, K0), np.ones(len(p0))]
        x1 = np.c_[normalized_points(p1, K1), np.ones(len(p1))]
        return sampson_residual(skew(tp) @ Rp, x0, x1) * mean_focal(K0, K1)

    k = 3 if rotation_only else 5
    r0 = resid(np.zeros(k))
    eps = 1e-6
    J = np.empty((len(r0), k))
    for j in range(k):
        d = np.zeros(k)
        d[j] = eps
        J[:, j] = (resid(d) - resid(-d)) / (2 * eps)
    dof = max(len(r0) - k, 1)
    sigma2 = max(float(np.sum(r0**2) / dof), 0.25)
    try:
        cov = np.linalg.inv(J.T @ J) * sigma2
    except np.linalg.LinAlgError:
        return float("inf")
    ev = np.linalg.eigvalsh(cov[:3, :3])
    if not np.all(np.isfinite(ev)):
        return float("inf")
    return float(np.degrees(np.sqrt(max(ev.max(), 0.0))))


# ---------------------------------------------------------------------------------------------------
# entry point
# ---------------------------------------------------------------------------------------------------


def _guard(fn):
    """Run one model fit; numerical breakdowns on degenerate input (NaN, SVD failure) mean "no model"."""
    try:
        with np.errstate(all="ignore"):
            return fn()
    except (np.linalg.LinAlgError, ValueError, FloatingPointError):
        return None


def relative_pose(
    kpts0: np.ndarray,
    kpts1: np.ndarray,
    K0: np.ndarray,
    K1: np.ndarray,
    config: TwoViewConfig | None = None,
    image_sizes: tuple[tuple[int, int] | None, tuple[int, int] | None] = (None, None),
) -> TwoViewResult:
    """Relative pose ``X_1 = R @ X_0 + t`` of camera 1 w.r.t. camera 0 from matched pixels and known K.

    ``kpts0``/``kpts1`` are (N, 2) matched pixel positions (COLMAP convention) in image 0 / image 1 and
    ``K0``/``K1`` their 3x3 intrinsics.  Steps: essential matrix (robust + cheirality + refinement); with
    ``config.detect_degenerate`` also a rotation-only model and a homography; the model is chosen like
    COLMAP's two-view geometry: rotation-only when the essential inliers' median triangulation angle is
    below ``min_tri_angle_deg`` or the rotation explains nearly as many matches, the planar pose when the
    homography explains nearly all essential inliers and its pose is at least as well supported, else the
    essential pose.  Finally the calibrated failure checks (``min_inliers``, ``min_inlier_ratio``, the
    bootstrap rotation spread ``max_rot_spread_deg`` when ``bootstrap > 0``, ``max_rot_sigma_deg``) decide
    the status.  Never raises on degenerate input: it returns
    ``status="failed"`` with a reason.
    """
    cfg = config or TwoViewConfig()
    t_start = time.perf_counter()
    kpts0 = np.asarray(kpts0, np.float64).reshape(-1, 2)
    kpts1 = np.asarray(kpts1, np.float64).reshape(-1, 2)
    K0 = np.asarray(K0, np.float64)
    K1 = np.asarray(K1, np.float64)
    n = len(kpts0)
    if len(kpts1) != n:
        raise ValueError(f"kpts0 ({n}) and kpts1 ({len(kpts1)}) must have the same length")

    def done(res: TwoViewResult) -> TwoViewResult:
        res.num_matches = n
        res.seconds = time.perf_counter() - t_start
        if res.inlier_mask.size == 0:
            res.inlier_mask = np.zeros(n, bool)
        return res

    if cfg.estimator not in ("pycolmap", "magsac", "ransac"):
        raise ValueError(f"unknown two-view estimator {cfg.estimator!r} (pycolmap | magsac | ransac)")
    if not (np.all(np.isfinite(K0)) and np.all(np.isfinite(K1))) or K0.shape != (3, 3) or K1.shape != (3, 3):
        raise ValueError("K0 and K1 must be finite 3x3 matrices")
    finite = np.all(np.isfinite(kpts0), axis=1) & np.all(np.isfinite(kpts1), axis=1)
    if n < max(cfg.min_matches, 5) or finite.sum() < max(cfg.min_matches, 5):
        return done(TwoViewResult("failed", f"too few matches: {int(finite.sum())} (need {max(cfg.min_matches, 5)})"))
    if not finite.all():  # estimate on the finite correspondences, report the mask over all of them
        sub = relative_pose(kpts0[finite], kpts1[finite], K0, K1, cfg, image_sizes)
        full = np.zeros(n, bool)
        full[finite] = sub.inlier_mask
        sub.inlier_mask = full
        sub.num_matches = n
        sub.seconds = time.perf_counter() - t_start
        return sub

    support: dict[str, int] = {}
    ess = _guard(lambda: _essential(kpts0, kpts1, K0, K1, cfg, image_sizes))
    if ess is not None:
        R_e, t_e, m_e = ess
        support["essential"] = int(m_e.sum())
        _, ang, _ = triangulate(kpts0[m_e], kpts1[m_e], K0, K1, R_e, t_e)
        tri = float(np.median(ang)) if len(ang) else 0.0
    else:
        R_e = t_e = m_e = None
        support["essential"] = 0
        tri = 0.0

    model, R, t, mask = "", None, None, np.zeros(n, bool)
    if ess is not None:
        model, R, t, mask = "essential", R_e, t_e, m_e

    if cfg.detect_degenerate:
        rot = _guard(lambda: fit_rotation_model(kpts0, kpts1, K0, K1, cfg.max_error_px, cfg.min_iters, cfg.seed))
        if rot is not None:
            support["rotation"] = int(rot[1].sum())
            n_e, n_r = support["essential"], support["rotation"]
            # like COLMAP's panoramic case: the rotation explains (nearly) every essential inlier and the
            # parallax is small, or it explains clearly more matches than the essential matrix
            small_parallax = ess is None or (tri < cfg.min_tri_angle_deg and n_r >= cfg.max_h_inlier_ratio * n_e)
            if n_r >= 5 and (small_parallax or n_r >= cfg.max_rot_inlier_ratio * n_e):
                model, R, t, mask = "rotation", rot[0], np.zeros(3), rot[1]
        if model == "essential":
            hom = _guard(lambda: _homography_pose(kpts0, kpts1, K0, K1, cfg))
            if hom is not None:
                support["homography"] = hom[3]
                if (
                    hom[3] > cfg.max_h_inlier_ratio * support["essential"]
                    and np.linalg.norm(hom[1]) > 0
                    and hom[2].sum() > m_e.sum()
                ):
                    model, R, t, mask = "homography", hom[0], hom[1], hom[2]

    if R is None:
        return done(TwoViewResult("failed", "no geometric model could be fitted to the matches", support=support))

    ninl = int(mask.sum())
    spread = None
    if cfg.bootstrap > 0 and ninl >= cfg.min_inliers:
        spread = _bootstrap_spread(kpts0, kpts1, K0, K1, R, cfg, image_sizes)
    sigma = _guard(lambda: _rotation_sigma(kpts0, kpts1, K0, K1, R, t, mask, cfg.max_error_px))
    sigma = float("inf") if sigma is None else sigma
    res = TwoViewResult(
        "ok",
        "",
        R=R,
        t=t,
        inlier_mask=mask,
        num_inliers=ninl,
        model=model,
        tri_angle_deg=tri,
        rot_sigma_deg=sigma,
        rot_spread_deg=spread,
        support=support,
    )
    if ninl < cfg.min_inliers:
        res.status, res.reason = "failed", f"too little shared surface: {ninl} inliers (need {cfg.min_inliers})"
    elif ninl / n < cfg.min_inlier_ratio:
        res.status, res.reason = (
            "failed",
            (
                f"matches are mostly inconsistent: {ninl}/{n} inliers "
                f"({100 * ninl / n:.0f} % < {100 * cfg.min_inlier_ratio:.0f} %)"
            ),
        )
    elif spread is not None and spread > cfg.max_rot_spread_deg:
        res.status, res.reason = (
            "failed",
            (
                f"pose is unstable: the rotation changes by {spread:.1f} deg (median) when "
                f"{100 * (1 - cfg.bootstrap_fraction):.0f} % of the matches are left out "
                f"(> {cfg.max_rot_spread_deg:g} deg; {ninl} inliers)"
            ),
        )
    elif sigma > cfg.max_rot_sigma_deg:
        res.status, res.reason = (
            "failed",
            (f"rotation is ill-conditioned: 1-sigma {sigma:.1f} deg > {cfg.max_rot_sigma_deg:g} deg ({ninl} inliers)"),
        )
    return done(res)


def _bootstrap_spread(kpts0, kpts1, K0, K1, R, cfg: TwoViewConfig, image_sizes) -> float:
    """Median rotation change (degrees) when the estimate is repeated on ``cfg.bootstrap`` random subsets
    of ``bootstrap_fraction`` of the matches (seeded).  Small for a well-determined rotation; large when the
    inliers are a lucky coincidence or the geometry is ambiguous (narrow field of view, little parallax).
    A subset that gives no model counts 180."""
    import dataclasses

    n = len(kpts0)
    rng = np.random.default_rng(cfg.seed + 7919)
    sub_cfg = dataclasses.replace(
        cfg,
        bootstrap=0,
        min_inliers=0,
        min_matches=5,
        min_inlier_ratio=0.0,
        max_rot_sigma_deg=180.0,
        max_rot_spread_deg=float("inf"),
    )
    spreads = []
    for b in range(cfg.bootstrap):
        idx = rng.choice(n, size=max(5, int(round(cfg.bootstrap_fraction * n))), replace=False)
        sub_cfg.seed = cfg.seed + b + 1
        r = relative_pose(kpts0[idx], kpts1[idx], K0, K1, sub_cfg, image_sizes)
        spreads.append(rotation_difference_deg(r.R, R) if r.R is not None else 180.0)
    return float(np.median(spreads))


# ---------------------------------------------------------------------------------------------------
# metric scale
# ---------------------------------------------------------------------------------------------------


def _depth_from_box(K: np.ndarray, box: np.ndarray, object_size: float) -> tuple[np.ndarray, float]:
    """Approximate object centre (camera coordinates) from its image box and its 3-D size."""
    box = np.asarray(box, np.float64)
    w, h = box[2] - box[0], box[3] - box[1]
    if w <= 0 or h <= 0:
        raise ValueError(f"degenerate box {box.tolist()}")
    f = float(np.sqrt(K[0, 0] * K[1, 1]))
    depth = f * float(object_size) / max(w, h)
    c = np.array([(box[0] + box[2]) / 2, (box[1] + box[3]) / 2, 1.0])
    ray = np.linalg.inv(K) @ c
    return ray / ray[2] * depth, depth


def scale_from_box(
    R: np.ndarray,
    t: np.ndarray,
    K0: np.ndarray,
    box0: np.ndarray,
    K1: np.ndarray,
    box1: np.ndarray,
    object_size: float | None = None,
    center0: np.ndarray | None = None,
) -> tuple[np.ndarray, dict[str, float]]:
    """Metric translation for the relative pose ``X_1 = R X_0 + t`` (``t`` unit) from the object's boxes.

    The object's centre in camera 0 is ``center0`` when known (e.g. from the prompt's object pose: the
    translation of its ``cam_from_object``), else estimated from ``box0`` (pixels in image 0) and
    ``object_size`` (the object's largest 3-D extent, in the unit wanted for ``t``): depth
    ``f * object_size / max(box width, height)`` along the ray through the box centre (approximate: the
    box of a projection is smaller than the extent for most views).  In camera 1 the centre is predicted
    the same way from ``box1``.  The scale ``s`` minimises ``|R c0 + s t - c1|``; returns ``(s * t, info)``
    where info holds ``scale``, ``depth0``, ``depth1`` and ``residual`` (distance left, same unit).
    For a zero ``t`` (rotation model) the translation is ``c1 - R c0``.
    """
    R = np.asarray(R, np.float64)
    t = np.asarray(t, np.float64).reshape(3)
    if center0 is None:
        if object_size is None:
            raise ValueError("scale_from_box needs object_size (or center0)")
        c0, d0 = _depth_from_box(np.asarray(K0, np.float64), box0, object_size)
    else:
        c0 = np.asarray(center0, np.float64).reshape(3)
        d0 = float(c0[2])
    if object_size is None:
        # object size from the prompt box and the known centre depth
        b = np.asarray(box0, np.float64)
        f0 = float(np.sqrt(K0[0, 0] * K0[1, 1]))
        object_size = d0 * max(b[2] - b[0], b[3] - b[1]) / f0
    c1, d1 = _depth_from_box(np.asarray(K1, np.float64), box1, object_size)
    rc0 = R @ c0
    nt = np.linalg.norm(t)
    if nt < 1e-12:
        tm = c1 - rc0
        return tm, {"scale": float(np.linalg.norm(tm)), "depth0": d0, "depth1": d1, "residual": 0.0}
    tu = t / nt
    s = float(tu @ (c1 - rc0))
    resid = float(np.linalg.norm(rc0 + s * tu - c1))
    return s * tu, {"scale": s, "depth0": d0, "depth1": d1, "residual": resid}
