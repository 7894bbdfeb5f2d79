"""The detector's settings (:class:`DetectConfig`, ``--set detect.KEY=VALUE``) and the per-matcher re-rank
criterion; what they mean is in :mod:`popesfm.detect.detector`'s docstring."""

from __future__ import annotations

from dataclasses import dataclass

# Re-rank criterion and its confidence threshold per matcher (see the module docstring).  The paper's
# criterion is the *fraction* of matches with confidence >= sigma (0.9 for LoFTR).  Calibrated for XFeat* on
# LM-O pairs of a draw disjoint from the benchmark's (pipelines/lmo.py; docs/benchmarks.md): the fraction is
# not discriminative (XFeat*'s refinement confidences lie in 0.25-0.6 for right and wrong crops alike; 0.2-0.55
# accuracy against other objects' crops for every sigma); against the detector's real top-K candidates the
# number of fundamental-matrix inliers picked the right crop most often (top-5: 0.46 of all pairs, sum of
# confidences 0.41, number of matches 0.42, fraction <= 0.33).
CRITERION: dict[str, str] = {
    "loftr": "fraction",  # the paper's
    "loftr-indoor": "fraction",
    "xfeat-star": "inliers",
}
SIGMA: dict[str, float] = {
    "loftr": 0.9,  # the paper's value
    "loftr-indoor": 0.9,
    "lightglue-disk": 0.8,
    "lightglue-aliked": 0.8,
    "xfeat": 0.8,
    "xfeat-star": 0.0,  # (unused by "inliers") every returned match; the backend drops confidences <= 0.25
    "sift": 0.3,
}
MODES = ("full", "global-only", "whole-image")
SELECT = ("rerank", "subject")


class DetectionError(ValueError):
    """Inputs the detector cannot work with (the message is one line)."""


@dataclass
class DetectConfig:
    """Constants of the detector (``--set detect.KEY=VALUE``)."""

    mode: str = "full"  # "full" | "global-only" | "whole-image" (see the module docstring)
    crop_enlarge: float = 1.3  # proposal box enlargement before cropping (paper: 30 %)
    crop_size: int = 512  # crop side after resizing (paper: 512)
    prompt_size: int = 512  # the prompt is resized so that its longer side is this
    top_k: int = 3  # candidates of the choice (re-ranked by matching, or the subject's; paper: 3; pose task: 5)
    # how the winner is chosen among the top_k: "rerank" (the paper: matching against the prompt) |
    # "subject" (photos taken of the object: the largest, most central of the top_k; no matching; the
    # reconstruction's default, measured in docs/benchmarks.md, "Choosing the object among the proposals")
    select: str = "rerank"
    subject_eps: float = 0.05  # "subject" score = area / (centroid's distance from the centre + this)
    # "subject": SAM prompted with the box around the top_k is one more candidate (an object made of parts,
    # each proposed alone), taken only when it resembles the prompt at least as much as the subject pick
    subject_union: bool = True
    criterion: str = "auto"  # "fraction" (paper) | "count" | "sum" | "inliers" | "auto" = CRITERION[matcher]
    verify_error_px: float = 2.0  # fundamental-matrix inlier threshold of the "inliers" criterion (crop pixels)
    sigma: float | None = None  # re-rank confidence threshold; None = SIGMA[matcher]
    criterion_min_matches: int = 20  # denominator floor of the "fraction" criterion
    min_criterion: float = 0.0  # best criterion below this -> status "failed" (re-rank only)
    # proposals
    proposals: str = "guided"  # "guided" (colour peaks + match clusters [+ features, grid]) | "grid" (automatic)
    guide_colour: bool = True  # point prompts at peaks of the prompt's colour-histogram back-projection
    # ... and up to max_guided more colour peaks spread over the view (>= a tenth of its longer side apart):
    # for an object on a large region of one prompt colour (lego's base plate), where every peak lands on
    # that region; off by default (it cost the demo scene a view: docs/benchmarks.md, "spread colour seeds")
    guide_colour_spread: bool = False
    guide_matches: bool = True  # point prompts at clusters of the prompt's whole-frame matches
    guide_prompt_size: int = 160  # the prompt's longer side for the whole-frame guide matching
    guide_features: bool = False  # point prompts at peaks of SAM-feature similarity with the prompt
    max_guided: int = 8  # at most this many point prompts from each guide
    cluster_radius: float = 0.05  # match-cluster radius, as a fraction of the target's longer side
    grid_points: int = 0  # coarse grid added to the guided prompts (n x n; 0 = none)
    max_proposals: int = 30  # proposals kept for retrieval (best segmenter score first)
    # prompt mask and matching
    prompt_mask: str = "segment"  # "segment" (SAM, centre box prompt) | "full" (no mask)
    mask_matching: bool = True  # restrict re-rank / pose matches to the (dilated) masks
    mask_dilate: float = 0.04  # mask dilation, as a fraction of the crop side
    refine_mask: bool = True  # grow the winner's mask with SAM prompted at its confident matches (re-rank only)
    refine_max_growth: float = 4.0  # a refined mask may be at most this many times the winner's area

    def check(self) -> None:
        """Raise ValueError (one line) for values no detector can use."""
        if self.mode not in MODES:
            raise ValueError(f"unknown detect mode {self.mode!r}; choose one of {', '.join(MODES)}")
        if self.proposals not in ("guided", "grid"):
            raise ValueError(f"unknown proposals {self.proposals!r}; choose guided or grid")
        if self.select not in SELECT:
            raise ValueError(f"unknown select {self.select!r}; choose one of {', '.join(SELECT)}")
        from ..config import check_fields

        check_fields(
            self,
            {
                "crop_enlarge": (1.0, None),
                "crop_size": (32, None),
                "prompt_size": (32, None),
                "top_k": (1, None),
                "subject_eps": (1e-9, None),
                "verify_error_px": (1e-9, None),
                "criterion_min_matches": (1, None),
                "min_criterion": (0.0, None),
                "guide_prompt_size": (32, None),
                "max_guided": (0, None),
                "cluster_radius": (1e-9, 1.0),
                "grid_points": (0, 64),
                "max_proposals": (1, None),
                "mask_dilate": (0.0, 1.0),
                "refine_max_growth": (1.0, None),
            },
        )
        if self.sigma is not None:
            check_fields(self, {"sigma": (0.0, None)})
