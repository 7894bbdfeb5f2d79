"""Small typed records passed between the stages.

Conventions used everywhere in popesfm
--------------------------------------
* Images are ``numpy.ndarray`` of shape (H, W, 3), dtype uint8, **RGB**.
* Masks are ``numpy.ndarray`` of shape (H, W), dtype bool.
* 2-D points are in COLMAP pixel coordinates: the top-left *corner* of the image is (0, 0), the centre of
  the top-left pixel is (0.5, 0.5); x to the right, y down. Intrinsics ``K`` (3x3) use the same convention,
  so a centred principal point is (w / 2, h / 2).
* Boxes are ``(x0, y0, x1, y1)`` in the same coordinates (corners, x1 > x0, y1 > y0).
* Cameras use OpenCV axes (x right, y down, z forward).  Poses are stored as pycolmap does
  (``cam_from_world``).  A relative pose (R, t) maps prompt-camera coordinates to target-camera
  coordinates: ``X_target = R @ X_prompt + t``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass
class Proposal:
    """One object proposal of a segmenter: a binary mask, its tight box and a quality score in [0, 1]."""

    mask: np.ndarray  # (H, W) bool
    box: np.ndarray  # (4,) float64, x0, y0, x1, y1 (pixel corners, COLMAP convention)
    score: float = 1.0

    @property
    def area(self) -> int:
        return int(self.mask.sum())


@dataclass
class Matches:
    """Correspondences between two images.

    ``kpts0`` / ``kpts1`` are (N, 2) float64 in each image's own pixel coordinates (COLMAP convention,
    see the module docstring).  ``confidence`` is (N,) in [0, 1]; its meaning is documented per backend
    (see :mod:`popesfm.models.matchers`).
    """

    kpts0: np.ndarray
    kpts1: np.ndarray
    confidence: np.ndarray
    # degrees (counter-clockwise) by which image1 was turned to be matched (a rotation search found the
    # pair at that angle; the keypoints are upright pixels all the same)
    rotation: float = 0.0

    def __post_init__(self) -> None:
        self.kpts0 = np.asarray(self.kpts0, dtype=np.float64).reshape(-1, 2)
        self.kpts1 = np.asarray(self.kpts1, dtype=np.float64).reshape(-1, 2)
        self.confidence = np.asarray(self.confidence, dtype=np.float64).reshape(-1)
        n = len(self.kpts0)
        if len(self.kpts1) != n or len(self.confidence) != n:
            raise ValueError(
                f"Matches: kpts0 ({n}), kpts1 ({len(self.kpts1)}) and confidence "
                f"({len(self.confidence)}) must have the same length"
            )

    def __len__(self) -> int:
        return len(self.kpts0)

    @staticmethod
    def empty() -> Matches:
        return Matches(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros((0,)))


@dataclass
class Crop:
    """A crop of a full image: ``image`` is the (resized) crop, ``K`` its intrinsics.

    ``box`` is the crop window in the full image (may extend past the border; outside pixels are black).
    ``scale`` maps full-image pixels to crop pixels: ``p_crop = (p_full - box[:2]) * scale``.
    """

    image: np.ndarray
    K: np.ndarray | None  # None when the full image's K was not given
    box: np.ndarray
    scale: np.ndarray  # (2,) sx, sy
    mask: np.ndarray | None = None

    def to_full(self, pts: np.ndarray) -> np.ndarray:
        """Map (N, 2) crop pixel coordinates back to full-image pixel coordinates."""
        return np.asarray(pts, dtype=np.float64) / self.scale + self.box[:2]

    def from_full(self, pts: np.ndarray) -> np.ndarray:
        """Map (N, 2) full-image pixel coordinates to crop pixel coordinates."""
        return (np.asarray(pts, dtype=np.float64) - self.box[:2]) * self.scale


@dataclass
class PoseResult:
    """Result of :func:`popesfm.estimate_pose` (two-view promptable pose).

    ``R`` (3x3) and ``t`` (3,) give ``X_target = R @ X_prompt + t`` in OpenCV camera axes; ``t`` has unit
    norm unless ``metric`` is True (then it is in the units of the object size given).  ``status`` is
    ``"ok"`` or ``"failed"``; ``reason`` says why it failed (or carries a warning when ok).
    """

    status: str
    reason: str = ""
    R: np.ndarray | None = None
    t: np.ndarray | None = None
    metric: bool = False
    box: np.ndarray | None = None  # chosen box in the target image
    mask: np.ndarray | None = None  # chosen mask in the target image
    score: float = 0.0  # criterion of the chosen proposal
    num_matches: int = 0
    num_inliers: int = 0
    model: str = ""  # geometric model used: "essential" | "rotation" | ...
    proposals: list[dict[str, Any]] = field(default_factory=list)  # per proposal: box, global, criterion
    matches: Matches | None = None  # prompt<->target matches (full-image coordinates)
    inliers: np.ndarray | None = None  # (N,) bool over ``matches``
    seconds: dict[str, float] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    def to_json(self) -> dict[str, Any]:
        return {
            "status": self.status,
            "reason": self.reason,
            "R": None if self.R is None else np.asarray(self.R).tolist(),
            "t": None if self.t is None else np.asarray(self.t).ravel().tolist(),
            "metric": self.metric,
            "box": None if self.box is None else [float(v) for v in self.box],
            "score": float(self.score),
            "num_matches": int(self.num_matches),
            "num_inliers": int(self.num_inliers),
            "model": self.model,
            "proposals": self.proposals,
            "seconds": {k: round(float(v), 4) for k, v in self.seconds.items()},
        }
