"""Do a model's poses agree with the verified matches between its views?  (Ghost registrations.)

A view can be registered on the wrong side of an object through matches between its mirror-like or
repeated structures and a view already in the model (a "ghost": lego's front and back, the two ends of a
symmetric part).  PnP accepts such a pose because the ghost's 2D-3D correspondences agree with *that*
view's points; the verified matches the view has with its true neighbours, registered later or matched
with fewer inliers, then disagree with the model.  This module measures, for every registered view, how
many of the verified (two-view RANSAC) inlier matches it has with other registered views agree with the
relative pose the model gives the pair (Sampson distance), so the mapper can take a contradicted view out
and register it again once its true neighbours are there (``MapperConfig.min_pair_consistency``).

Poses: pycolmap's ``cam_from_world`` (OpenCV axes, ``X_cam = R X_world + t``); the relative pose of a pair
(a, b) is ``X_b = R_ab X_a + t_ab``.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..geometry.twoview import sampson_error


@dataclass
class VerifiedPair:
    """The verified inlier matches of images ``a`` and ``b`` (COLMAP image ids), pixel coordinates."""

    a: int
    b: int
    kpts_a: np.ndarray  # (N, 2)
    kpts_b: np.ndarray  # (N, 2)


@dataclass
class Support:
    """How a registered view's verified matches with the other registered views agree with the model."""

    consistent: int = 0  # inlier matches whose Sampson distance under the model's relative pose is small
    inconsistent: int = 0
    pairs: dict[int, tuple[int, int]] = field(default_factory=dict)  # other image id -> (consistent, total)

    @property
    def ratio(self) -> float:
        n = self.consistent + self.inconsistent
        return self.consistent / n if n else 1.0

    def worst(self) -> tuple[int, int]:
        """(other image id, disagreeing matches) of the pair that disagrees most; (-1, 0) when none."""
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


def pair_support(rec, pairs: list[VerifiedPair], max_error: float) -> dict[int, Support]:
    """Support of every registered image of ``rec`` (pycolmap ``Reconstruction``) by the ``pairs`` whose
    both images are registered: a match agrees when its Sampson distance (pixels) to the epipolar geometry
    of the model's relative pose ``X_b = R_ab X_a + t_ab`` is below ``max_error``."""
    poses, Ks = {}, {}
    for iid, img in rec.images.items():
        if img.has_pose:
            poses[iid] = img.cam_from_world().matrix()
            Ks[iid] = rec.camera(img.camera_id).calibration_matrix()
    out = {iid: Support() for iid in poses}
    for p in pairs:
        if p.a not in poses or p.b not in poses:
            continue
        Ta, Tb = poses[p.a], poses[p.b]
        R = Tb[:, :3] @ Ta[:, :3].T
        t = Tb[:, 3] - R @ Ta[:, 3]
        good = int((sampson_error(p.kpts_a, p.kpts_b, Ks[p.a], Ks[p.b], R, t) < max_error).sum())
        n = len(p.kpts_a)
        for x, y in ((p.a, p.b), (p.b, p.a)):
            s = out[x]
            s.consistent += good
            s.inconsistent += n - good
            s.pairs[y] = (good, n)
    return out


def most_contradicted(support: dict[int, Support], min_ratio: float, min_disagreeing: int,
                      protected: set[int]) -> int | None:
    """The registered image whose verified matches disagree most with the model (lowest share that agrees),
    among those with a share below ``min_ratio`` and at least ``min_disagreeing`` disagreeing matches;
    ``protected`` images (the prompt and the bootstrap view: the gauge) are never chosen.  None: none is."""
    bad = [(s.ratio, iid) for iid, s in support.items()
           if iid not in protected and s.ratio < min_ratio and s.inconsistent >= min_disagreeing]
    return min(bad)[1] if bad else None
