"""Epipolar primitives shared by the two-view estimators and the view-graph checks.

Pose convention: ``(R, t)`` maps camera-0 coordinates to camera-1 coordinates, ``X_1 = R @ X_0 + t``
(OpenCV camera axes: x right, y down, z forward; pycolmap's ``cam1_from_cam0``).  Pixels and ``K`` follow
the COLMAP convention (top-left image corner at (0, 0), centre of the top-left pixel at (0.5, 0.5)).
*Normalised* coordinates are ``K^-1 [u, v, 1]`` (homogeneous rows ``(x, y, 1)``); the essential matrix of
the pose is ``E = [t]_x R`` with ``t`` of unit length, so that ``x_1^T E x_0 = 0`` for a true match.

The Sampson distance is the first-order approximation of the distance of a match to the epipolar
geometry (what COLMAP's and OpenCV's RANSAC score): :func:`sampson_distance` in normalised coordinates,
:func:`sampson_error` in pixels (scaled by the mean focal length).
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "bearings",
    "essential_from_pose",
    "mean_focal",
    "normalized_points",
    "rotation_transfer_error",
    "sampson_distance",
    "sampson_error",
    "sampson_residual",
    "skew",
    "triangulate",
]


def skew(v: np.ndarray) -> np.ndarray:
    """The cross-product matrix ``[v]_x`` (``[v]_x @ w == np.cross(v, w)``)."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def essential_from_pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Essential matrix ``[t / |t|]_x R`` of the pose ``X_1 = R X_0 + t`` (``t`` must be non-zero)."""
    t = np.asarray(t, np.float64).reshape(3)
    return skew(t / np.linalg.norm(t)) @ np.asarray(R, np.float64)


def normalized_points(pts: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixel (COLMAP convention) -> normalised image coordinates (N, 2)."""
    Kinv = np.linalg.inv(K)
    h = np.c_[pts, np.ones(len(pts))] @ Kinv.T
    return h[:, :2] / h[:, 2:3]


def bearings(pts: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Unit viewing rays (N, 3) of pixels (COLMAP convention) in the camera frame."""
    n = np.c_[normalized_points(pts, K), np.ones(len(pts))]
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def mean_focal(K0: np.ndarray, K1: np.ndarray) -> float:
    """Geometric mean of the four focal lengths of two cameras (pixels per normalised unit)."""
    return float(np.sqrt(abs(K0[0, 0] * K0[1, 1] * K1[0, 0] * K1[1, 1])) ** 0.5)


def sampson_residual(E: np.ndarray, x0: np.ndarray, x1: np.ndarray) -> np.ndarray:
    """Signed Sampson residual of each match under ``E`` (normalised homogeneous rows x0, x1 (N, 3)).

    Its absolute value is :func:`sampson_distance`; the sign keeps the residual smooth through zero, as a
    least-squares solver or a numerical Jacobian needs.
    """
    Ex0 = x0 @ E.T
    Etx1 = x1 @ E
    num = np.sum(x1 * Ex0, axis=1)
    den = Ex0[:, 0] ** 2 + Ex0[:, 1] ** 2 + Etx1[:, 0] ** 2 + Etx1[:, 1] ** 2
    return num / np.sqrt(np.maximum(den, 1e-30))


def sampson_distance(E: np.ndarray, x0: np.ndarray, x1: np.ndarray) -> np.ndarray:
    """Sampson distance (normalised units) of each match under ``E`` (normalised homogeneous rows (N, 3))."""
    return np.abs(sampson_residual(E, x0, x1))


def sampson_error(
    kpts0: np.ndarray, kpts1: np.ndarray, K0: np.ndarray, K1: np.ndarray, R: np.ndarray, t: np.ndarray
) -> np.ndarray:
    """Sampson distance (pixels, scaled by the mean focal length) of each correspondence to the epipolar
    geometry of ``X_1 = R X_0 + t``; for ``t = 0`` the one-sided reprojection error of the rotation model."""
    kpts0 = np.asarray(kpts0, np.float64)
    kpts1 = np.asarray(kpts1, np.float64)
    if np.linalg.norm(t) < 1e-12:
        return rotation_transfer_error(R, kpts0, kpts1, K0, K1)
    x0 = np.c_[normalized_points(kpts0, K0), np.ones(len(kpts0))]
    x1 = np.c_[normalized_points(kpts1, K1), np.ones(len(kpts1))]
    return sampson_distance(essential_from_pose(R, t), x0, x1) * mean_focal(K0, K1)


def rotation_transfer_error(
    R: np.ndarray, kpts0: np.ndarray, kpts1: np.ndarray, K0: np.ndarray, K1: np.ndarray
) -> np.ndarray:
    """Reprojection error (pixels in image 1) of the rotation-only model ``x_1 ~ K_1 R K_0^-1 x_0``
    (inf for a ray that turns behind camera 1)."""
    b0 = bearings(kpts0, K0)
    p = (b0 @ R.T) @ K1.T
    z = p[:, 2]
    err = np.full(len(kpts0), np.inf)
    ok = z > 1e-9
    err[ok] = np.linalg.norm(p[ok, :2] / z[ok, None] - kpts1[ok], axis=1)
    return err


def triangulate(
    kpts0: np.ndarray, kpts1: np.ndarray, K0: np.ndarray, K1: np.ndarray, R: np.ndarray, t: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Linear (DLT) triangulation for the pose ``X_1 = R X_0 + t``.

    Returns ``(X0, tri_angle_deg, valid)``: points in camera-0 coordinates (N, 3), the triangulation angle
    of each point (degrees, between the rays from the two camera centres) and whether the point lies in
    front of both cameras.
    """
    kpts0 = np.asarray(kpts0, np.float64)
    kpts1 = np.asarray(kpts1, np.float64)
    n = len(kpts0)
    if n == 0:
        return np.zeros((0, 3)), np.zeros(0), np.zeros(0, bool)
    P0 = np.c_[np.eye(3), np.zeros(3)]
    P1 = np.c_[R, np.asarray(t, np.float64).reshape(3)]
    x0 = normalized_points(kpts0, K0)
    x1 = normalized_points(kpts1, K1)
    A = np.stack(
        [
            x0[:, 0:1] * P0[2] - P0[0],
            x0[:, 1:2] * P0[2] - P0[1],
            x1[:, 0:1] * P1[2] - P1[0],
            x1[:, 1:2] * P1[2] - P1[1],
        ],
        axis=1,
    )  # (N, 4, 4)
    finite = np.all(np.isfinite(A), axis=(1, 2))
    Xh = np.zeros((n, 4))
    if finite.any():
        try:
            _, _, Vt = np.linalg.svd(A[finite])
            Xh[finite] = Vt[:, -1, :]
        except np.linalg.LinAlgError:
            finite[:] = False
    w = Xh[:, 3]
    w = np.where(np.abs(w) < 1e-12, 1e-12, w)
    X0 = Xh[:, :3] / w[:, None]
    X1 = X0 @ R.T + np.asarray(t, np.float64).reshape(3)
    valid = finite & (X0[:, 2] > 0) & (X1[:, 2] > 0) & (np.abs(Xh[:, 3]) > 1e-12)
    C1 = -R.T @ np.asarray(t, np.float64).reshape(3)
    r0 = X0
    r1 = X0 - C1
    # angle between two rays (vectors), not a rotation angle
    cosang = np.sum(r0 * r1, axis=1) / np.maximum(np.linalg.norm(r0, axis=1) * np.linalg.norm(r1, axis=1), 1e-30)
    ang = np.degrees(np.arccos(np.clip(cosang, -1.0, 1.0)))
    return X0, ang, valid
