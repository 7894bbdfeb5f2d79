"""Do a model's poses agree with the verified matches between its views?  (Ghost registrations.)

A view can be registered on the wrong side of an object through matches between its mirror-like or
repeated structures and a view already in the model (a "ghost": lego's front and back, the two ends of a
symmetric part).  PnP accepts such a pose because the ghost's 2D-3D correspondences agree with *that*
view's points; the verified matches the view has with its true neighbours, registered later or matched
with fewer inliers, then disagree with the model.  This module measures, for every registered view, how
many of the verified (two-view RANSAC) inlier matches it has with other registered views agree with the
relative pose the model gives the pair (Sampson distance, as COLMAP's verification measures it), so the
mapper can take a contradicted view out and register it again once its true neighbours are there
(``MapperConfig.min_pair_consistency``).

Poses: pycolmap's ``cam_from_world`` (OpenCV axes, ``X_cam = R X_world + t``); the relative pose of a pair
(a, b) is ``X_b = R_ab X_a + t_ab``.
"""

from __future__ import annotations

from collections.abc import Collection
from dataclasses import dataclass, field

import numpy as np

from ..geometry.epipolar import essential_from_pose, sampson_distance


@dataclass
class VerifiedPair:
    """The verified inlier matches of images ``a`` and ``b`` (COLMAP image ids): pixel coordinates (COLMAP
    convention) as the database holds them, i.e. in the frame of each image's camera in the model (the
    prompt's on its centred canvas, :func:`popesfm.sfm.bootstrap.centre_prompt_camera`)."""

    a: int
    b: int
    kpts_a: np.ndarray  # (N, 2)
    kpts_b: np.ndarray  # (N, 2)


@dataclass
class Support:
    """How a registered view's verified matches with the other registered views agree with the model."""

    agreeing: int = 0  # inlier matches within the threshold of the epipolar geometry of the model's poses
    disagreeing: int = 0
    pairs: dict[int, tuple[int, int]] = field(default_factory=dict)  # other image id -> (agreeing, total)

    @property
    def ratio(self) -> float:
        n = self.agreeing + self.disagreeing
        return self.agreeing / n if n else 1.0

    def worst(self) -> tuple[int, int]:
        """(other image id, disagreeing matches) of the pair with the most disagreeing matches (possibly 0);
        (-1, 0) when the view has no pair."""
        if not self.pairs:
            return -1, 0
        other = max(self.pairs, key=lambda o: self.pairs[o][1] - self.pairs[o][0])
        return other, self.pairs[other][1] - self.pairs[other][0]


def load_verified_pairs(db) -> list[VerifiedPair]:
    """Every pair of a pycolmap ``Database`` with verified inlier matches (read once per mapper pass)."""
    import pycolmap

    pair_ids, geometries = db.read_two_view_geometries()
    keypoints: dict[int, np.ndarray] = {}

    def kp(i: int) -> np.ndarray:
        if i not in keypoints:
            keypoints[i] = np.asarray(db.read_keypoints(i))[:, :2].astype(np.float64)
        return keypoints[i]

    out = []
    for pid, g in zip(pair_ids, geometries):
        inl = np.asarray(g.inlier_matches)
        if len(inl) == 0:
            continue
        a, b = pycolmap.pair_id_to_image_pair(pid)
        out.append(VerifiedPair(int(a), int(b), kp(a)[inl[:, 0]], kp(b)[inl[:, 1]]))
    return out


def _agreeing(
    camera_a, camera_b, kpts_a: np.ndarray, kpts_b: np.ndarray, R: np.ndarray, t: np.ndarray, max_error: float
) -> np.ndarray:
    """Which matches agree with ``X_b = R X_a + t``, measured as COLMAP's calibrated two-view verification
    does: Sampson distance of the normalised (undistorted) points, threshold ``max_error`` pixels divided by
    each camera's mean focal length and averaged; for ``t = 0`` the normalised transfer error of ``R``."""
    xa = np.c_[camera_a.cam_from_img(np.asarray(kpts_a, np.float64)), np.ones(len(kpts_a))]
    xb = np.c_[camera_b.cam_from_img(np.asarray(kpts_b, np.float64)), np.ones(len(kpts_b))]
    thr = 0.5 * (max_error / camera_a.mean_focal_length() + max_error / camera_b.mean_focal_length())
    norm = float(np.linalg.norm(t))
    if norm < 1e-12:
        p = xa @ R.T
        with np.errstate(divide="ignore", invalid="ignore"):
            err = np.linalg.norm(p[:, :2] / p[:, 2:3] - xb[:, :2], axis=1)
        return (p[:, 2] > 1e-9) & (err < thr)
    return sampson_distance(essential_from_pose(R, t), xa, xb) < thr


def pair_support(
    rec, pairs: list[VerifiedPair], max_error: float, exclude: Collection[int] = frozenset()
) -> dict[int, Support]:
    """Support of every registered image of ``rec`` (pycolmap ``Reconstruction``) by the ``pairs`` whose two
    images are registered and not in ``exclude``: a match agrees when it lies within ``max_error`` pixels
    (COLMAP's verification measure, :func:`_agreeing`) of the epipolar geometry of the model's relative pose
    ``X_b = R_ab X_a + t_ab`` (from the two ``cam_from_world`` poses)."""
    poses, cams = {}, {}
    for iid, img in rec.images.items():
        if img.has_pose:
            poses[iid] = img.cam_from_world()
            cams[iid] = rec.camera(img.camera_id)
    out = {iid: Support() for iid in poses}
    for p in pairs:
        if p.a not in poses or p.b not in poses or p.a in exclude or p.b in exclude:
            continue
        b_from_a = (poses[p.b] * poses[p.a].inverse()).matrix()
        R, t = b_from_a[:, :3], b_from_a[:, 3]
        good = int(_agreeing(cams[p.a], cams[p.b], p.kpts_a, p.kpts_b, R, t, max_error).sum())
        n = len(p.kpts_a)
        for x, y in ((p.a, p.b), (p.b, p.a)):
            s = out[x]
            s.agreeing += good
            s.disagreeing += n - good
            s.pairs[y] = (good, n)
    return out


def contradicted(support: dict[int, Support], min_ratio: float, min_disagreeing: int) -> list[int]:
    """The images whose share of agreeing matches is below ``min_ratio`` with at least ``min_disagreeing``
    disagreeing, lowest share first."""
    bad = sorted(
        (s.ratio, iid) for iid, s in support.items() if s.ratio < min_ratio and s.disagreeing >= min_disagreeing
    )
    return [iid for _, iid in bad]


def most_contradicted(
    support: dict[int, Support], min_ratio: float, min_disagreeing: int, protected: set[int]
) -> int | None:
    """The registered image whose verified matches disagree most with the model (lowest share that agrees),
    among those with a share below ``min_ratio`` and at least ``min_disagreeing`` disagreeing matches;
    ``protected`` images (the mapper's: the prompt and the bootstrap view, which the model is built from) are
    never chosen.  None: none is."""
    bad = [iid for iid in contradicted(support, min_ratio, min_disagreeing) if iid not in protected]
    return bad[0] if bad else None
