"""The settings of a reconstruction: :class:`MapperConfig` (``--set mapper.KEY=VALUE``) and
:class:`ReconstructConfig`, one typed section per stage (models, detect, mapper, bundle, twoview)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from ..config import ModelConfig

if TYPE_CHECKING:
    from ..detect import DetectConfig
    from ..geometry.bundle import BundleConfig
    from ..geometry.twoview import TwoViewConfig


@dataclass
class MapperConfig:
    """Constants of the incremental mapper (all overridable: ``--set mapper.KEY=VALUE``)."""

    num_neighbors: int = 5  # each view is matched to its k most similar views (+ the prompt)
    sequential_neighbors: int = 1  # ... and to its neighbours in file order (0 = off)
    crop_size: int = 640  # longer side of the object crops the matcher sees
    crop_enlarge: float = 1.3  # crop = object box enlarged by this factor
    cell_size: float = 2.0  # keypoint quantisation cell (px) for track building
    # In-plane rotation search (sfm.matching.match_views): unless the pair's cheap upright score reaches
    # rotation_gate_inliers, one crop is also scored turned by every 360 / rotation_search degrees and the
    # pair matched at the best angle (views from above, and an object's top face seen from different
    # sides, differ by a turn of the image); 1 = upright only; object crops only (not with use_background)
    rotation_search: int = 4
    rotation_gate_inliers: int = 100
    rotation_gain_ratio: float = 1.3  # a turned angle is matched in full when its score is >= ratio x upright
    rotation_gain_margin: float = 10.0  # ... and >= upright + margin
    min_pair_inliers: int = 15  # verified matches for a pair to enter the graph
    pair_max_error: float = 4.0  # px, two-view RANSAC threshold
    init_candidates: int = 5  # views tried for the bootstrap with the prompt
    init_min_points: int = 30  # triangulated points for a bootstrap to be accepted
    init_min_tri_angle: float = 1.0  # deg, median triangulation angle of the bootstrap
    # a warning (report.json -> warnings) when the chosen bootstrap's rotation uncertainty (Gauss-Newton
    # 1-sigma) exceeds this: 0.25-0.5 deg on DTU, lego and the synthetic scenes, 2-8 deg on LM-O objects
    # of 50-120 px, whose models are mostly wrong (docs/benchmarks.md)
    bootstrap_warn_sigma_deg: float = 2.0
    abs_pose_min_inliers: int = 30
    abs_pose_min_inlier_ratio: float = 0.25
    abs_pose_max_error: float = 8.0  # px
    filter_max_reproj_error: float = 4.0  # px
    # Final polish: after the last global refinement, observations whose reprojection error exceeds this
    # are dropped and the model is bundle-adjusted again (twice); 0 = off.  The mapping itself keeps the
    # looser filter_max_reproj_error (a tighter one while views are added changes which views link up).
    final_max_reproj_error: float = 3.0  # px
    filter_min_tri_angle: float = 1.5  # deg
    local_ba_images: int = 6
    global_ba_every: int = 5  # global BA every N registered views (and at the end)
    max_reg_trials: int = 3  # a failing view is retried this often as the model grows
    # Retry pass, after the main loop: each view that failed is matched to up to retry_neighbors more
    # registered views (those nearest, by viewing direction, to the registered view it matches best),
    # the new pairs join the correspondence graph and registration is tried again (same PnP thresholds);
    # repeated while views get added, at most retry_rounds times (0 = off).
    retry_rounds: int = 3
    retry_neighbors: int = 8
    # A PnP pose is kept only if at least this fraction of the model's points, seen from it, project into
    # the convex hull of the view's object mask (dilated by 1 % of the diagonal), else the registration is
    # undone (0 = off).  Loose in the main loop (occluded views score lower with right poses), strict in
    # the retry pass, whose extra pairs are where mirror-symmetric wrong matches come in (docs/benchmarks.md).
    min_silhouette_agreement: float = 0.5
    retry_min_silhouette_agreement: float = 0.975
    # Confident views first: in the main loop a pose that passes the loose veto but agrees less than
    # confident_silhouette_agreement is put back and the next candidate tried (at most defer_candidates
    # poses put back per step); the best put-back pose is registered only when no candidate is confident
    # (occluded views still get in, later), so a chain of right registrations can reach a view before a
    # mirror-matched pose of it does.  An agreement that cannot be computed (no mask) does not wait.
    # defer_candidates = 0: off.
    confident_silhouette_agreement: float = 0.9
    defer_candidates: int = 8
    # Contradicted views out: after each registration, every registered view's verified inlier matches
    # with the other registered views are checked against the model's relative poses (Sampson distance <
    # pair_max_error); a view of which less than min_pair_consistency of them agree, with at least
    # contradiction_min_matches disagreeing, is taken out of the model (worst first, one at a time) and
    # offered again once one more view it has verified matches with is registered: a ghost registered
    # through mirror matches before its true neighbours were in, whose matches with them contradict it once
    # they are.  The prompt and the bootstrap view are never taken out; a view taken out max_evictions times
    # is not offered again (it fails, with that reason).  min_pair_consistency = 0: off.
    # The vote can also take out a *right* pose while its mirror pairs outnumber its true neighbours
    # registered so far, and a true neighbour may itself wait for this view (lego-ring's r_050 and r_067:
    # the right pose wins at the fourth offer, once r_067 is in).  Each offer needs one more registered
    # neighbour, so max_evictions is only the safety net against two views taking each other out in turn.
    min_pair_consistency: float = 0.5
    contradiction_min_matches: int = 50
    max_evictions: int = 5
    # Before a veto, a mask that misses part of the object (SAM proposed one face of it) is completed: SAM,
    # prompted with the box of the model's points as the pose projects them and with the mask's own
    # interior, segments the view again; the pose is kept if the old mask lies inside the projected points'
    # hull, the new mask contains the old one and agrees with the pose.  The completed silhouette serves
    # the veto only (cache/silhouettes/); matching keeps the original mask.
    complete_masks: bool = True
    camera_model: str = "SIMPLE_RADIAL"
    use_background: bool = False  # also match the static background (not object-centric)
    seed: int = 0
    # Views whose longer side exceeds this are downscaled (area filter) for the detector; its mask and box
    # are scaled back, so masks, keypoints, intrinsics and poses stay in the original pixels.  (The matcher
    # and the descriptor see the object crops, resized to crop_size / 224 px, whatever the image size.)
    max_image_side: int = 1600
    blank_std: float = 2.0  # a view whose grey-level standard deviation is below this is a blank frame

    def match_options(self) -> dict:
        """The keyword arguments of :func:`popesfm.sfm.matching.match_views` these settings give."""
        return {
            "crop_size": self.crop_size,
            "enlarge": self.crop_enlarge,
            "object_centric": not self.use_background,
            "rotations": self.rotation_search,
            "rotation_gate": self.rotation_gate_inliers,
            "rotation_gain": (self.rotation_gain_ratio, self.rotation_gain_margin),
        }

    def check(self) -> None:
        """Raise ValueError (one line) for a value the mapper cannot use."""
        from ..config import check_fields
        from .database import CAMERA_MODELS

        unit = (0.0, 1.0)
        check_fields(
            self,
            {
                "num_neighbors": (0, None),
                "sequential_neighbors": (0, None),
                "crop_size": (32, None),
                "crop_enlarge": (1.0, None),
                "cell_size": (0.0, None),
                "rotation_search": (1, 360),
                "rotation_gate_inliers": (0, None),
                "rotation_gain_ratio": (0.0, None),
                "min_pair_inliers": (1, None),
                "pair_max_error": (1e-6, None),
                "init_candidates": (1, None),
                "init_min_points": (1, None),
                "init_min_tri_angle": (0.0, 180.0),
                "bootstrap_warn_sigma_deg": (0.0, None),
                "abs_pose_min_inliers": (4, None),
                "abs_pose_min_inlier_ratio": unit,
                "abs_pose_max_error": (1e-6, None),
                "filter_max_reproj_error": (1e-6, None),
                "final_max_reproj_error": (0.0, None),
                "filter_min_tri_angle": (0.0, 180.0),
                "local_ba_images": (1, None),
                "global_ba_every": (1, None),
                "max_reg_trials": (1, None),
                "retry_rounds": (0, None),
                "retry_neighbors": (0, None),
                "min_silhouette_agreement": unit,
                "retry_min_silhouette_agreement": unit,
                "confident_silhouette_agreement": unit,
                "defer_candidates": (0, None),
                "min_pair_consistency": unit,
                "contradiction_min_matches": (0, None),
                "max_evictions": (0, None),
                "max_image_side": (64, None),
                "blank_std": (0.0, None),
            },
            {"camera_model": CAMERA_MODELS},
        )


def _detect_config() -> DetectConfig:
    from ..detect import DetectConfig

    # photos of the object: the subject prior picks among the retrieval's top 3 instead of the
    # paper's re-rank (docs/benchmarks.md, "Choosing the object among the proposals")
    return DetectConfig(select="subject")


def _bundle_config() -> BundleConfig:
    from ..geometry.bundle import BundleConfig

    return BundleConfig()


def _twoview_config() -> TwoViewConfig:
    from ..geometry.twoview import TwoViewConfig

    return TwoViewConfig()


@dataclass
class ReconstructConfig:
    """Everything :func:`popesfm.sfm.pipeline.reconstruct` needs; ``--set section.key=value`` reaches every field.

    The detector, bundle-adjustment and two-view sections are built when a config is made (their modules are
    imported then, not when this one is: no model code runs at import time)."""

    # A sparse matcher: a view's keypoints are the same in every pair it is matched in, so tracks chain
    # across views exactly (semi-dense matchers need quantisation and lose track continuity; measured on
    # synthetic scenes in docs/benchmarks.md).
    # 2048 keypoints per crop, all inside the object mask (docs/benchmarks.md, "Speed of the reconstruction")
    models: ModelConfig = field(
        default_factory=lambda: ModelConfig(matcher="xfeat", descriptor="color", max_keypoints=2048)
    )
    mapper: MapperConfig = field(default_factory=MapperConfig)
    detect: DetectConfig = field(default_factory=_detect_config)
    bundle: BundleConfig = field(default_factory=_bundle_config)
    twoview: TwoViewConfig = field(default_factory=_twoview_config)

    def check(self) -> None:
        """Raise ValueError (one line, naming the section) for a value no stage can use."""
        for name in ("models", "detect", "mapper", "bundle", "twoview"):
            check = getattr(getattr(self, name), "check", None)
            if callable(check):
                try:
                    check()
                except ValueError as exc:
                    raise ValueError(f"{name}: {exc}") from None


def config_dict(cfg: ReconstructConfig) -> dict:
    """Each section of ``cfg`` as a dict (the ``config`` of report.json)."""
    out = {}
    for f in dataclasses.fields(cfg):
        val = getattr(cfg, f.name)
        out[f.name] = dataclasses.asdict(val) if dataclasses.is_dataclass(val) and not isinstance(val, type) else val
    return out
