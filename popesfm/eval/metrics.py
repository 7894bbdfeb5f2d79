"""Pose-accuracy metrics against ground truth.

Pose convention everywhere in this module: a camera pose is ``cam_from_world`` given as ``(R, t)`` with
``X_cam = R @ X_world + t``, OpenCV camera axes (x right, y down, z forward), the same as pycolmap's
``Image.cam_from_world()``.  A relative pose ``(R, t)`` maps the first camera's coordinates to the second
one's: ``X_b = R @ X_a + t``.  All angles are returned in **degrees**.

What is here
------------
* :func:`rotation_error` -- geodesic angle between two rotations.
* :func:`translation_direction_error` -- angle between two translation directions, with the POPE /
  SuperGlue convention ``min(theta, 180 - theta)`` (an essential matrix fixes ``t`` only up to sign).
* :func:`relative_pose_errors` / :func:`errors_with_failures` -- per-pair errors where a failed estimate
  (``None`` or NaN) is counted as :data:`FAILURE_DEG` = 90 degrees (POPE's convention).
* :func:`accuracy_at`, :func:`median_error`, :func:`pose_auc` -- Acc@k, median, AUC@k (the SuperGlue /
  LoFTR trapezoid definition: area under the recall-vs-error curve up to k, normalised by k).
* :func:`rra_rta` -- VGGSfM-style RRA@k / RTA@k / mAA over all pairs of views; a view missing from the
  prediction makes each of its pairs a failure.
* :func:`umeyama_sim3`, :func:`camera_centers`, :func:`ate` -- Sim(3) alignment of camera centres and the
  absolute trajectory error (RMSE of the aligned centres).
* :func:`symmetric_rotation_error`, :func:`symmetric_relative_pose_error`,
  :func:`symmetries_from_models_info` -- errors that ignore an object's symmetries (BOP ``models_info``
  ``symmetries_discrete`` / ``symmetries_continuous``), for LINEMOD-Occluded.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from ..geometry.rotations import rotation_difference_deg

FAILURE_DEG = 90.0
"""Error (degrees) given to a failed estimate, as in the POPE evaluation."""

Pose = tuple[np.ndarray, np.ndarray]  # (R (3, 3), t (3,)), cam_from_world


# ---------------------------------------------------------------------------------------------------
# Basic angles
# ---------------------------------------------------------------------------------------------------
def rotation_error(R_pred: np.ndarray, R_gt: np.ndarray) -> float:
    """Geodesic angle (degrees, 0 to 180) between two rotations: the angle of ``R_pred^T R_gt``.

    Both are 3x3 rotation matrices in the same convention (e.g. both ``cam_from_world`` or both relative
    rotations ``X_b = R X_a + t``).  Computed by :func:`popesfm.geometry.rotations.rotation_difference_deg`
    (numerically stable near 0 and 180 degrees; never NaN for a slightly non-orthonormal input).
    """
    return rotation_difference_deg(
        np.asarray(R_pred, dtype=np.float64).reshape(3, 3), np.asarray(R_gt, dtype=np.float64).reshape(3, 3)
    )


def vector_angle(a: np.ndarray, b: np.ndarray) -> float:
    """Angle (degrees, in [0, 180]) between two 3-vectors; NaN when one of them has zero length."""
    a = np.asarray(a, dtype=np.float64).reshape(3)
    b = np.asarray(b, dtype=np.float64).reshape(3)
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    if na == 0.0 or nb == 0.0 or not np.isfinite(na * nb):
        return float("nan")
    # atan2 of |a x b| and a.b is accurate also for tiny and near-180 degree angles.
    return float(np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b)), float(a @ b))))


def translation_direction_error(t_pred: np.ndarray, t_gt: np.ndarray, ambiguous: bool = True) -> float:
    """Angle (degrees) between two translation directions (their lengths do not matter).

    With ``ambiguous=True`` (POPE / SuperGlue / VGGSfM convention) the error is ``min(theta, 180 - theta)``:
    a two-view estimate fixes the translation only up to sign, so opposite directions count as equal.
    Returns NaN when one of the vectors has zero length (e.g. a pure rotation).
    """
    theta = vector_angle(t_pred, t_gt)
    if ambiguous and np.isfinite(theta):
        theta = min(theta, 180.0 - theta)
    return theta


def pose_error(
    R_pred: np.ndarray, t_pred: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray, ambiguous: bool = True
) -> float:
    """``max(rotation error, translation-direction error)`` in degrees (the quantity SuperGlue's AUC uses).

    A NaN translation error (zero-length translation) counts as :data:`FAILURE_DEG`.
    """
    er = rotation_error(R_pred, R_gt)
    et = translation_direction_error(t_pred, t_gt, ambiguous=ambiguous)
    if not np.isfinite(et):
        et = FAILURE_DEG
    return max(er, et)


# ---------------------------------------------------------------------------------------------------
# Poses with failures
# ---------------------------------------------------------------------------------------------------
def _is_failed(x: Any) -> bool:
    if x is None:
        return True
    a = np.asarray(x, dtype=np.float64)
    return a.size == 0 or not np.all(np.isfinite(a))


def relative_pose_errors(
    pred: Pose | None, gt: Pose, ambiguous: bool = True, failure: float = FAILURE_DEG
) -> tuple[float, float]:
    """Rotation and translation-direction errors (degrees) of one relative pose estimate.

    ``pred`` and ``gt`` are ``(R, t)`` with ``X_b = R @ X_a + t``.  A failed estimate -- ``pred`` is
    ``None``, or R / t is ``None`` or contains NaN / inf -- gives ``(failure, failure)`` (90 degrees by
    default, POPE's convention).  A zero-length predicted translation counts as a translation failure.
    """
    if pred is None or _is_failed(pred[0]) or _is_failed(pred[1]):
        return failure, failure
    er = rotation_error(pred[0], gt[0])
    et = translation_direction_error(pred[1], gt[1], ambiguous=ambiguous)
    if not np.isfinite(et):
        et = failure
    return er, et


def errors_with_failures(errors: Sequence[float | None], failure: float = FAILURE_DEG) -> np.ndarray:
    """Float array of ``errors`` where ``None`` / NaN / inf entries (failed estimates) become ``failure``."""
    out = np.array([failure if e is None else float(e) for e in errors], dtype=np.float64)
    out[~np.isfinite(out)] = failure
    return out


# ---------------------------------------------------------------------------------------------------
# Summary statistics
# ---------------------------------------------------------------------------------------------------
def _as_errors(errors: Sequence[float | None] | np.ndarray) -> np.ndarray:
    """Errors as float64 with ``None`` / NaN mapped to +inf (never counted as accurate)."""
    a = np.array(
        [np.inf if e is None else float(e) for e in np.asarray(errors, dtype=object).ravel()], dtype=np.float64
    )
    a[np.isnan(a)] = np.inf
    return a


def accuracy_at(errors: Sequence[float | None] | np.ndarray, k: float) -> float:
    """Acc@k: fraction of errors ``< k`` (strictly; POPE / OnePose use ``<``).  ``None`` / NaN fail.

    Returns NaN for an empty list.
    """
    a = _as_errors(errors)
    if a.size == 0:
        return float("nan")
    return float(np.mean(a < k))


def median_error(errors: Sequence[float | None] | np.ndarray) -> float:
    """Median of the errors; ``None`` / NaN count as +inf (so the median of mostly-failed runs is inf).

    Returns NaN for an empty list.
    """
    a = _as_errors(errors)
    if a.size == 0:
        return float("nan")
    return float(np.median(a))


def pose_auc(errors: Sequence[float | None] | np.ndarray, thresholds: Sequence[float]) -> list[float]:
    """AUC@k for each threshold k, as SuperGlue's ``pose_auc`` (also used by LoFTR and LightGlue).

    The errors are sorted and the recall curve ``r(e) = #(errors <= e) / N`` is integrated with the
    trapezoid rule from 0 to k, starting from the point (0, 0) and closed at k with the last recall
    reached before k; the area is divided by k.  So a method that is perfect (all errors 0) scores 1 and
    every error >= k contributes nothing.  ``None`` / NaN / inf count as failures (they lower the recall).
    """
    a = _as_errors(errors)
    n = a.size
    if n == 0:
        return [float("nan") for _ in thresholds]
    e = np.sort(a)
    recall = np.arange(1, n + 1, dtype=np.float64) / n
    e = np.concatenate([[0.0], e])
    recall = np.concatenate([[0.0], recall])
    out = []
    for k in thresholds:
        k = float(k)
        m = int(np.searchsorted(e, k))  # e[:m] < k
        xs = np.concatenate([e[:m], [k]])
        ys = np.concatenate([recall[:m], [recall[m - 1]]])
        out.append(float(np.sum((xs[1:] - xs[:-1]) * (ys[1:] + ys[:-1]) / 2.0) / k))
    return out


def summarize(
    errors: Sequence[float | None] | np.ndarray,
    thresholds: Sequence[float] = (5, 10, 15, 30),
    auc_thresholds: Sequence[float] = (5, 10, 20),
) -> dict[str, float]:
    """Acc@k, AUC@k and the median of a list of errors (degrees), keyed ``acc@5``, ``auc@5``, ``median``."""
    out: dict[str, float] = {f"acc@{k:g}": accuracy_at(errors, k) for k in thresholds}
    out.update({f"auc@{k:g}": v for k, v in zip(auc_thresholds, pose_auc(errors, auc_thresholds))})
    out["median"] = median_error(errors)
    out["n"] = float(len(_as_errors(errors)))
    return out


# ---------------------------------------------------------------------------------------------------
# Multi-view: relative errors over all pairs (VGGSfM style)
# ---------------------------------------------------------------------------------------------------
def relative_pose(pose_a: Pose, pose_b: Pose) -> Pose:
    """Relative pose ``b_from_a`` of two ``cam_from_world`` poses: ``X_b = R X_a + t``.

    ``R = R_b R_a^T`` and ``t = t_b - R t_a``.
    """
    Ra, ta = np.asarray(pose_a[0], float).reshape(3, 3), np.asarray(pose_a[1], float).reshape(3)
    Rb, tb = np.asarray(pose_b[0], float).reshape(3, 3), np.asarray(pose_b[1], float).reshape(3)
    R = Rb @ Ra.T
    return R, tb - R @ ta


def pairwise_errors(
    pred: Mapping[Any, Pose | None], gt: Mapping[Any, Pose], ambiguous: bool = True
) -> tuple[np.ndarray, np.ndarray, list[tuple[Any, Any]]]:
    """Relative rotation and translation-direction errors (degrees) of every pair of GT views ``i < j``.

    ``pred`` and ``gt`` map a view key (e.g. the image name) to its ``cam_from_world`` ``(R, t)``; the
    pairs are those of the sorted GT keys.  For each pair the relative pose ``j_from_i`` of the prediction
    is compared with the GT one (the prediction's gauge -- world frame and scale -- therefore does not
    matter).  A pair with a view that is missing from ``pred`` or ``None`` gets +inf for both errors
    (a failure at every threshold).  ``ambiguous`` as in :func:`translation_direction_error` (VGGSfM
    uses ``True``).
    Returns ``(rot_errors, trans_errors, pairs)``.
    """
    keys = sorted(gt.keys(), key=str)
    rot, trans, pairs = [], [], []
    for a in range(len(keys)):
        for b in range(a + 1, len(keys)):
            i, j = keys[a], keys[b]
            pi, pj = pred.get(i), pred.get(j)
            pairs.append((i, j))
            if pi is None or pj is None or any(_is_failed(x) for x in (*pi, *pj)):
                rot.append(np.inf)
                trans.append(np.inf)
                continue
            Rg, tg = relative_pose(gt[i], gt[j])
            Rp, tp = relative_pose(pi, pj)
            rot.append(rotation_error(Rp, Rg))
            et = translation_direction_error(tp, tg, ambiguous=ambiguous)
            trans.append(np.inf if not np.isfinite(et) else et)
    return np.array(rot, dtype=np.float64), np.array(trans, dtype=np.float64), pairs


def rra_rta(
    pred: Mapping[Any, Pose | None],
    gt: Mapping[Any, Pose],
    thresholds: Sequence[float] = (5, 15, 30),
    ambiguous: bool = True,
) -> dict[str, float]:
    """VGGSfM-style multi-view metrics over all pairs of GT views.

    Returns ``RRA@k`` and ``RTA@k`` (fractions of pairs whose relative rotation / relative translation
    direction error is below k degrees), ``mAA@k`` (AUC@k of ``max(rotation, translation)`` error per
    pair, the :func:`pose_auc` definition), ``pairs`` and ``registered`` (number of GT views present in
    the prediction).  Poses are ``cam_from_world``; see :func:`pairwise_errors` for missing views.
    """
    er, et, pairs = pairwise_errors(pred, gt, ambiguous=ambiguous)
    out: dict[str, float] = {}
    both = np.maximum(er, et)
    for k in thresholds:
        out[f"RRA@{k:g}"] = accuracy_at(er, k)
        out[f"RTA@{k:g}"] = accuracy_at(et, k)
    for k, v in zip(thresholds, pose_auc(both, thresholds)):
        out[f"mAA@{k:g}"] = v
    out["pairs"] = float(len(pairs))
    out["registered"] = float(sum(1 for k in gt if pred.get(k) is not None))
    return out


# ---------------------------------------------------------------------------------------------------
# Sim(3) alignment and ATE
# ---------------------------------------------------------------------------------------------------
def camera_centers(poses: Sequence[Pose]) -> np.ndarray:
    """(N, 3) camera centres ``C = -R^T t`` of ``cam_from_world`` poses."""
    return np.array(
        [-np.asarray(R, float).reshape(3, 3).T @ np.asarray(t, float).reshape(3) for R, t in poses], dtype=np.float64
    ).reshape(-1, 3)


def umeyama_sim3(src: np.ndarray, dst: np.ndarray, with_scale: bool = True) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity ``dst ~ s R src + t`` (Umeyama 1991, by ``pycolmap.estimate_sim3d``).

    ``src``, ``dst``: (N, 3) corresponding points (e.g. predicted and GT camera centres), N >= 3 and not
    all collinear for a unique rotation.  Returns ``(s, R, t)`` with R a proper rotation (det +1); with
    ``with_scale=False`` s is fixed to 1 (SE(3) alignment, ``pycolmap.estimate_rigid3d``).  Raises
    ValueError for fewer than 3 points or a degenerate (identical or collinear) set.
    """
    import pycolmap

    src = np.asarray(src, dtype=np.float64).reshape(-1, 3)
    dst = np.asarray(dst, dtype=np.float64).reshape(-1, 3)
    if len(src) != len(dst) or len(src) < 3:
        raise ValueError(f"umeyama_sim3 needs >= 3 corresponding points (got {len(src)} and {len(dst)})")
    if with_scale and not np.any(src != src[0]):
        raise ValueError("umeyama_sim3: the source points are all identical")
    if with_scale:
        sim = pycolmap.estimate_sim3d(src, dst)
        if sim is None:
            raise ValueError("umeyama_sim3: the points are degenerate (collinear)")
        s, rotation, translation = float(sim.scale), sim.rotation, sim.translation
    else:
        rigid = pycolmap.estimate_rigid3d(src, dst)
        if rigid is None:
            raise ValueError("umeyama_sim3: the points are degenerate (identical or collinear)")
        s, rotation, translation = 1.0, rigid.rotation, rigid.translation
    R = np.asarray(rotation.matrix(), dtype=np.float64)
    t = np.asarray(translation, dtype=np.float64).reshape(3)
    return s, R, t


def ate(pred_centers: np.ndarray, gt_centers: np.ndarray, with_scale: bool = True) -> dict[str, Any]:
    """Absolute trajectory error of camera centres after Sim(3) (or SE(3)) alignment of pred onto GT.

    Returns ``{"rmse", "mean", "median", "max", "scale", "R", "t"}``: the errors are in GT units; (scale,
    R, t) is the alignment ``gt ~ scale R pred + t``.  Get the centres of ``cam_from_world`` poses with
    :func:`camera_centers`.
    """
    s, R, t = umeyama_sim3(pred_centers, gt_centers, with_scale=with_scale)
    aligned = (s * (R @ np.asarray(pred_centers, float).reshape(-1, 3).T)).T + t
    err = np.linalg.norm(aligned - np.asarray(gt_centers, float).reshape(-1, 3), axis=1)
    return {
        "rmse": float(np.sqrt(np.mean(err**2))),
        "mean": float(err.mean()),
        "median": float(np.median(err)),
        "max": float(err.max()),
        "scale": s,
        "R": R,
        "t": t,
    }


# ---------------------------------------------------------------------------------------------------
# Symmetric objects (BOP models_info)
# ---------------------------------------------------------------------------------------------------
def _as_4x4(S: Any) -> np.ndarray:
    a = np.asarray(S, dtype=np.float64)
    if a.size == 16:
        return a.reshape(4, 4)
    if a.shape == (3, 3):
        out = np.eye(4)
        out[:3, :3] = a
        return out
    raise ValueError(f"a symmetry must be a 4x4 (or flat 16) transform or a 3x3 rotation, got {a.shape}")


def _nearest_rotation(M: np.ndarray) -> np.ndarray:
    """The rotation closest to M (SVD); BOP's symmetry matrices are orthonormal only to ~1e-4."""
    U, _, Vt = np.linalg.svd(np.asarray(M, dtype=np.float64).reshape(3, 3))
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(U @ Vt))
    return U @ D @ Vt


def symmetries_from_models_info(info: Mapping[str, Any], continuous_steps: int = 360) -> list[np.ndarray]:
    """The symmetry transforms of one BOP ``models_info.json`` entry, identity first.

    ``symmetries_discrete`` are flat row-major 4x4 matrices (translation in the model's units, mm for
    BOP; the rotation part is replaced by the nearest rotation); each ``symmetries_continuous`` entry
    ``{"axis", "offset"}`` is sampled at ``continuous_steps`` angles and combined with every discrete one,
    as the BOP toolkit does.  A symmetry ``S`` means that the pose ``T_m2c`` and ``T_m2c @ S`` look the same.
    """
    disc = [np.eye(4)]
    for s in info.get("symmetries_discrete", []):
        S = _as_4x4(s).copy()
        S[:3, :3] = _nearest_rotation(S[:3, :3])
        disc.append(S)
    cont = [np.eye(4)]
    for c in info.get("symmetries_continuous", []):
        axis = np.asarray(c["axis"], dtype=np.float64)
        axis = axis / np.linalg.norm(axis)
        offset = np.asarray(c.get("offset", [0.0, 0.0, 0.0]), dtype=np.float64)
        from scipy.spatial.transform import Rotation

        for i in range(1, continuous_steps):
            R = Rotation.from_rotvec(axis * (2 * np.pi * i / continuous_steps)).as_matrix()
            T = np.eye(4)
            T[:3, :3] = R
            T[:3, 3] = offset - R @ offset  # rotation about the axis through `offset`
            cont.append(T)
    return [c @ d for c in cont for d in disc]


def symmetric_rotation_error(R_pred: np.ndarray, R_gt: np.ndarray, symmetries: Sequence[Any] = ()) -> float:
    """Smallest rotation error (degrees) of ``R_pred`` against the symmetric equivalents of ``R_gt``.

    ``R_pred``, ``R_gt``: object-to-camera (``cam_from_object``) rotations.  ``symmetries``: 4x4 (or flat
    16, or 3x3) transforms in the object frame as BOP's ``symmetries_discrete`` gives them; the identity
    is always included.  Error = ``min_S angle(R_pred, R_gt S_R)``; ``S_R`` is first replaced by the nearest
    rotation (BOP's matrices are orthonormal only to about 1e-4, which alone would read as ~0.07 deg).
    """
    Rg = np.asarray(R_gt, float).reshape(3, 3)
    errs = [rotation_error(R_pred, Rg)]
    errs += [rotation_error(R_pred, Rg @ _nearest_rotation(_as_4x4(S)[:3, :3])) for S in symmetries]
    return float(min(errs))


def symmetric_relative_pose_error(
    pred: Pose | None,
    gt_a: Pose,
    gt_b: Pose,
    symmetries: Sequence[Any] = (),
    ambiguous: bool = True,
    failure: float = FAILURE_DEG,
) -> tuple[float, float]:
    """Relative-pose errors (degrees) that do not penalise an object's symmetries (two-view, POPE task).

    ``gt_a``, ``gt_b``: object-to-camera poses ``(R, t)`` of the object in views a and b (BOP
    ``cam_R_m2c``, ``cam_t_m2c``).  ``pred``: the estimated relative pose ``X_b = R X_a + t`` (or ``None``
    for a failure -> ``(failure, failure)``).  Since ``T_b`` and ``T_b S`` are the same image for every
    symmetry ``S``, the GT relative pose is any of ``T_b S T_a^{-1}``; the ``S`` giving the smallest
    rotation error is used for both errors.  Returns ``(rotation_error, translation_direction_error)``.
    """
    if pred is None or _is_failed(pred[0]) or _is_failed(pred[1]):
        return failure, failure
    Ta = np.eye(4)
    Ta[:3, :3], Ta[:3, 3] = np.asarray(gt_a[0], float).reshape(3, 3), np.asarray(gt_a[1], float).reshape(3)
    Tb = np.eye(4)
    Tb[:3, :3], Tb[:3, 3] = np.asarray(gt_b[0], float).reshape(3, 3), np.asarray(gt_b[1], float).reshape(3)
    Ta_inv = np.linalg.inv(Ta)
    best: tuple[float, float] | None = None
    for S in [np.eye(4)] + [_as_4x4(s) for s in symmetries]:
        S = S.copy()
        S[:3, :3] = _nearest_rotation(S[:3, :3])
        T = Tb @ S @ Ta_inv
        er, et = relative_pose_errors(pred, (T[:3, :3], T[:3, 3]), ambiguous=ambiguous, failure=failure)
        if best is None or er < best[0]:
            best = (er, et)
    assert best is not None
    return best
