"""Rotation-only two-view model ``x_1 ~ K_1 R K_0^-1 x_0`` for pairs without observable parallax.

Pose convention: ``R`` maps camera-0 coordinates to camera-1 coordinates (``X_1 = R @ X_0``, OpenCV axes);
pixels and ``K`` in the COLMAP convention.  Used by :func:`popesfm.geometry.twoview.relative_pose` next to
the essential matrix, for nearly pure rotations (COLMAP's panoramic case).
"""

from __future__ import annotations

import numpy as np

from .epipolar import bearings, rotation_transfer_error

__all__ = ["fit_rotation_model"]


def _kabsch_batch(b0: np.ndarray, b1: np.ndarray) -> np.ndarray:
    """Rotations R (M, 3, 3) minimising sum ||R b0 - b1||^2 for batches b0, b1 (M, k, 3).

    One batched SVD for all the RANSAC hypotheses: scipy's ``Rotation.align_vectors`` solves one problem per
    call, and 2,000 calls take about 40x as long as this (measured: 0.9 s against 25 ms), once per pair.
    """
    M = np.einsum("mki,mkj->mij", b1, b0)
    U, _, Vt = np.linalg.svd(M)
    d = np.sign(np.linalg.det(U @ Vt))
    D = np.tile(np.eye(3), (len(M), 1, 1))
    D[:, 2, 2] = d
    return U @ D @ Vt


def _align(b0: np.ndarray, b1: np.ndarray) -> np.ndarray:
    """The rotation R minimising sum ||R b0 - b1||^2 over the rows of b0, b1 (k, 3) (Kabsch).

    A degenerate set (all rays parallel) still gives a rotation, as the batched SVD does; the caller's
    inlier test judges it, so scipy's warning about it is not shown."""
    import warnings

    from scipy.spatial.transform import Rotation

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        return Rotation.align_vectors(b1, b0)[0].as_matrix()


def fit_rotation_model(
    kpts0: np.ndarray,
    kpts1: np.ndarray,
    K0: np.ndarray,
    K1: np.ndarray,
    max_error_px: float,
    min_iters: int = 200,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray] | None:
    """``(R, inlier_mask)`` of the rotation-only model, or None: 2-point RANSAC (between 200 and 2,000
    seeded hypotheses, at least ``min_iters``), then a local optimisation that refits R on the inliers until
    the set is stable.  Inliers have a transfer error (pixels in image 1) <= ``max_error_px``."""
    n = len(kpts0)
    if n < 2:
        return None
    rng = np.random.default_rng(seed)
    b0 = bearings(kpts0, K0)
    b1 = bearings(kpts1, K1)
    num = int(min(max(min_iters, 200), 2000))
    i = rng.integers(0, n, size=(num, 2))
    i = i[i[:, 0] != i[:, 1]]
    if len(i) == 0:
        return None
    Rs = _kabsch_batch(b0[i], b1[i])
    # score all hypotheses (reprojection into image 1)
    best, best_n = None, -1
    for chunk in np.array_split(np.arange(len(Rs)), max(1, len(Rs) // 256)):
        p = np.einsum("mij,nj->mni", Rs[chunk], b0) @ K1.T
        z = p[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            err = np.linalg.norm(p[..., :2] / z[..., None] - kpts1[None], axis=2)
        err[z <= 1e-9] = np.inf
        cnt = (err <= max_error_px).sum(axis=1)
        j = int(np.argmax(cnt))
        if cnt[j] > best_n:
            best_n, best = int(cnt[j]), Rs[chunk][j]
    if best is None:
        return None
    R = best
    mask = rotation_transfer_error(R, kpts0, kpts1, K0, K1) <= max_error_px
    for _ in range(5):  # local optimisation: refit on the inliers until the set is stable
        if mask.sum() < 2:
            break
        R = _align(b0[mask], b1[mask])
        new = rotation_transfer_error(R, kpts0, kpts1, K0, K1) <= max_error_px
        if np.array_equal(new, mask):
            break
        mask = new
    return R, mask
