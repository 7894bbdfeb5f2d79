"""``sift``: OpenCV SIFT + mutual nearest neighbour + Lowe ratio test (no weights).

Confidence: 1 - Lowe ratio (nearest / second nearest descriptor distance); a match is returned if the ratio
is below ``MatcherConfig.ratio`` (0.8).  The keypoint budget is spent inside the mask.  OpenCV keypoints
have pixel centres at integers (+0.5; with ``enable_precise_upscale``, as OpenCV's default first octave
shifts them by 0.25 px).
"""

from __future__ import annotations

import cv2
import numpy as np

from .base import BackendInfo, BaseMatcher


class SIFT(BaseMatcher):
    info = BackendInfo(
        "sift",
        (),
        "OpenCV SIFT + mutual nearest neighbour + Lowe ratio test (no weights)",
        divisor=1,
        max_keypoints=4096,
        filter_threshold=0.0,
        half=False,
    )

    def _match_resized(self, image0, image1, mask0, mask1):
        # enable_precise_upscale: without it OpenCV's doubled first octave shifts keypoints by +0.25 px
        sift = cv2.SIFT_create(  # type: ignore[attr-defined]
            nfeatures=int(self.max_keypoints),
            nOctaveLayers=3,
            contrastThreshold=0.04,
            edgeThreshold=10,
            sigma=1.6,
            enable_precise_upscale=True,
        )

        def detect(img, mask):
            gray = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
            m = None if mask is None else mask.astype(np.uint8) * 255
            kps, desc = sift.detectAndCompute(gray, m)
            pts = np.array([k.pt for k in kps], dtype=np.float64).reshape(-1, 2) + 0.5  # centres at integers
            return pts, desc

        p0, d0 = detect(image0, mask0)
        p1, d1 = detect(image1, mask1)
        if d0 is None or d1 is None or len(p0) < 2 or len(p1) < 2:
            return np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0)
        bf = cv2.BFMatcher(cv2.NORM_L2)
        fwd = bf.knnMatch(d0, d1, k=2)
        bwd = bf.match(d1, d0)
        back = np.full(len(p1), -1, dtype=np.int64)
        for m in bwd:
            back[m.queryIdx] = m.trainIdx
        i0, i1, conf = [], [], []
        for pair in fwd:
            if len(pair) < 2:
                continue
            a, b = pair
            ratio = a.distance / max(b.distance, 1e-12)
            if ratio < self.cfg.ratio and back[a.trainIdx] == a.queryIdx:
                i0.append(a.queryIdx)
                i1.append(a.trainIdx)
                conf.append(1.0 - ratio)
        return p0[np.asarray(i0, np.int64)], p1[np.asarray(i1, np.int64)], np.asarray(conf, dtype=np.float64)
