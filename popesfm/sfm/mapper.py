"""The incremental object reconstruction: ``popesfm reconstruct images/ --prompt obj.png``.

The loop, in the order it runs (each step a short function below)::

    views   = list + intrinsics priors                     (io)
    detect  = per view: segment -> retrieve -> subject     (detect.Detector; or --masks)   [cached]
    pairs   = prompt x every view  +  each view x its k most similar views                 (matching)
    match   = matcher on the object crops, back to full-image pixels                       [cached]
    db      = quantised keypoints + matches + verified two-view geometries                 (database)
    init    = POPE two-view pose prompt <-> best view, triangulate                         (twoview)
    loop    { next-best view -> PnP -> silhouette veto (doubtful poses wait for confident ones)
              -> triangulate -> local GTSAM BA -> filter -> checkpoint }
    retry   = failed views x more registered views: match, append to the graph, loop again  [cached]
    finish  = global GTSAM BA, retriangulate, filter, write OUT/                           (state)

The correspondence graph, next-best-view selection (most visible 3-D points), PnP registration
(LO-RANSAC + refinement, as ``pycolmap.estimate_and_refine_absolute_pose``), track continuation,
merging and filtering are pycolmap's ``IncrementalMapper``; bundle adjustment is GTSAM
(:mod:`popesfm.geometry.bundle`).  Views that fail are retried each time the model has grown (up to
``max_reg_trials`` failed attempts; a pose put back to wait for confident ones is not a failure, see
:func:`confident_first`); after the main loop the retry pass matches them to more registered views and tries
again (``retry_rounds``, ``retry_neighbors``); a view that still fails keeps a precise reason.

Poses in the output follow pycolmap: ``cam_from_world`` (OpenCV axes); the world frame is the prompt
camera's frame (its pose is the identity) and the unit of length is the distance between the prompt
camera and the first registered view unless ``object_size`` is given.
"""
from __future__ import annotations

import dataclasses
import logging
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from ..config import ModelConfig
from ..io import (ImageError, Intrinsics, check_intrinsics, image_size, intrinsics_prior, list_image_entries,
                  load_image, parse_intrinsics)
from ..io import save_mask
from .consistency import VerifiedPair, contradicted, load_verified_pairs, most_contradicted, pair_support
from .outdir import OutputFolderError, claim_output
from .state import (DamagedOutputError, OutputLayout, atomic_write_json, load_output, read_cached_npz, read_model,
                    read_report, write_model_atomic)
from .views import View

T = TypeVar("T")

log = logging.getLogger("popesfm.mapper")


class ReconstructError(RuntimeError):
    """A reconstruction could not start or finish; the message is one line and says what to do.

    ``code`` is the CLI exit code: 2 for bad input (fix the arguments / files), 1 when the job ran and failed.
    """

    def __init__(self, message: str, code: int = 1):
        super().__init__(message)
        self.code = code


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
        return {"crop_size": self.crop_size, "enlarge": self.crop_enlarge, "object_centric": not self.use_background,
                "rotations": self.rotation_search, "rotation_gate": self.rotation_gate_inliers,
                "rotation_gain": (self.rotation_gain_ratio, self.rotation_gain_margin)}

    def check(self) -> None:
        """Raise ValueError (one line) for a value the mapper cannot use."""
        from ..config import check_fields
        from .database import CAMERA_MODELS

        unit = (0.0, 1.0)
        check_fields(self, {
            "num_neighbors": (0, None), "sequential_neighbors": (0, None), "crop_size": (32, None),
            "crop_enlarge": (1.0, None), "cell_size": (0.0, None), "rotation_search": (1, 360),
            "rotation_gate_inliers": (0, None), "rotation_gain_ratio": (0.0, None),
            "min_pair_inliers": (1, None), "pair_max_error": (1e-6, None), "init_candidates": (1, None),
            "init_min_points": (1, None), "init_min_tri_angle": (0.0, 180.0), "bootstrap_warn_sigma_deg": (0.0, None),
            "abs_pose_min_inliers": (4, None), "abs_pose_min_inlier_ratio": unit, "abs_pose_max_error": (1e-6, None),
            "filter_max_reproj_error": (1e-6, None), "final_max_reproj_error": (0.0, None),
            "filter_min_tri_angle": (0.0, 180.0), "local_ba_images": (1, None),
            "global_ba_every": (1, None), "max_reg_trials": (1, None), "retry_rounds": (0, None),
            "retry_neighbors": (0, None), "min_silhouette_agreement": unit, "retry_min_silhouette_agreement": unit,
            "confident_silhouette_agreement": unit, "defer_candidates": (0, None), "min_pair_consistency": unit,
            "contradiction_min_matches": (0, None), "max_evictions": (0, None), "max_image_side": (64, None),
            "blank_std": (0.0, None)}, {"camera_model": CAMERA_MODELS})


@dataclass
class ReconstructConfig:
    """Everything :func:`reconstruct` needs; ``--set section.key=value`` reaches every field."""

    # A sparse matcher: a view's keypoints are the same in every pair it is matched in, so tracks chain
    # across views exactly (semi-dense matchers need quantisation and lose track continuity; measured on
    # synthetic scenes in docs/benchmarks.md).
    # 2048 keypoints per crop, all inside the object mask (docs/benchmarks.md, "Speed of the reconstruction")
    models: ModelConfig = field(default_factory=lambda: ModelConfig(matcher="xfeat", descriptor="color",
                                                                    max_keypoints=2048))
    mapper: MapperConfig = field(default_factory=MapperConfig)
    detect: Any = None  # popesfm.detect.DetectConfig (filled lazily)
    bundle: Any = None  # popesfm.geometry.bundle.BundleConfig (filled lazily)
    twoview: Any = None  # popesfm.geometry.twoview.TwoViewConfig (filled lazily)

    def check(self) -> None:
        """Raise ValueError (one line, naming the section) for a value no stage can use."""
        for name in ("models", "detect", "mapper", "bundle", "twoview"):
            check = getattr(getattr(self, name), "check", None)
            if callable(check):
                try:
                    check()
                except ValueError as exc:
                    raise ValueError(f"{name}: {exc}") from None

    def __post_init__(self) -> None:
        if self.detect is None:
            from ..detect import DetectConfig

            # photos of the object: the subject prior picks among the retrieval's top 3 instead of the
            # paper's re-rank (docs/benchmarks.md, "Choosing the object among the proposals")
            self.detect = DetectConfig(select="subject")
        if self.bundle is None:
            from ..geometry.bundle import BundleConfig

            self.bundle = BundleConfig()
        if self.twoview is None:
            from ..geometry.twoview import TwoViewConfig

            self.twoview = TwoViewConfig()


@dataclass
class ReconstructResult:
    """Summary of a run. ``reconstruction`` is the pycolmap model (cam_from_world poses, prompt frame)."""

    out_dir: Path
    reconstruction: Any
    report: dict
    num_registered: int
    num_views: int

    @property
    def ok(self) -> bool:
        return self.num_registered >= 1


# --------------------------------------------------------------------------------------------------
# Inputs
# --------------------------------------------------------------------------------------------------

def _views_from_inputs(images_dir: Path, prompt_path: Path, intrinsics: str | None,
                       prompt_intrinsics: str | None) -> tuple[View, list[View], list[dict]]:
    """The prompt view and the image views (header reads only), plus per-file problems."""
    files, skipped = list_image_entries(images_dir)
    if not files:
        raise ImageError(f"no images (png, jpg, ...) in {images_dir}"
                         + (f" ({len(skipped)} skipped: {skipped[0][0]}: {skipped[0][1]})" if skipped else ""))
    given = parse_intrinsics(intrinsics) if intrinsics else None
    problems: list[dict] = [{"name": n, "status": "failed", "reason": why} for n, why in skipped]
    views: list[View] = []
    sized: list[tuple[Path, int, int]] = []
    for p, dup in zip(files, _duplicates(files)):
        if dup is not None:
            problems.append({"name": p.name, "status": "failed", "reason": f"duplicate of {dup} (identical file)"})
            continue
        try:
            w, h = image_size(p)
        except ImageError as exc:
            problems.append({"name": p.name, "status": "failed", "reason": str(exc)})
            continue
        sized.append((p, w, h))
    given_size = None
    if given is not None and sized:  # --intrinsics belong to the most common image size
        from collections import Counter

        given_size = Counter((w, h) for _, w, h in sized).most_common(1)[0][0]
        check_intrinsics(given, *given_size, "--intrinsics")
    for p, w, h in sized:
        if given is not None:
            intr = _intrinsics_for_size(given, given_size, (w, h), p)
        else:
            intr = intrinsics_prior(p, w, h)
        K = intr.K
        views.append(View(name=p.name, path=p, width=w, height=h, K=K, intrinsics_source=intr.source,
                          camera_key=(w, h, round(K[0, 0], 3), round(K[1, 1], 3), round(K[0, 2], 3),
                                      round(K[1, 2], 3))))
        if given is not None and (w, h) != given_size:
            views[-1].info["intrinsics"] = (f"--intrinsics (for {given_size[0]}x{given_size[1]}) scaled to {w}x{h}"
                                            if intr.source == "given" else
                                            f"{intr.source} (--intrinsics are for {given_size[0]}x{given_size[1]})")
    try:
        pw, ph = image_size(prompt_path)
        load_image(prompt_path)  # one image: read it whole now, so a corrupt prompt fails before OUT is made
    except ImageError as exc:
        raise ReconstructError(f"prompt: {exc}", code=2) from None
    if prompt_intrinsics:
        pintr = parse_intrinsics(prompt_intrinsics)
        check_intrinsics(pintr, pw, ph, "--prompt-intrinsics", crop=True)
        pK = pintr.K
        psrc = "given"
    else:
        # A prompt is usually a crop of a photo taken with a camera like the views': same focal length,
        # principal point at the crop's centre.
        f = float(np.median([v.K[0, 0] for v in views])) if views else 1.2 * max(pw, ph)
        pK = Intrinsics(f, f, pw / 2, ph / 2).K
        psrc = "views' focal, centred principal point"
    pname = prompt_path.name
    if any(v.name == pname for v in views):
        pname = "prompt_" + pname
    prompt = View(name=pname, path=prompt_path, width=pw, height=ph, K=pK, intrinsics_source=psrc,
                  is_prompt=True, camera_key=("prompt",))
    return prompt, views, problems


def _input_warnings(prompt: View, views: list[View], prompt_intrinsics: str | None) -> list[str]:
    """Inputs that work but probably not as the user meant (logged, and kept in report.json)."""
    out = []
    long_views = float(np.median([max(v.width, v.height) for v in views]))
    if not prompt_intrinsics and max(prompt.width, prompt.height) > 1.5 * long_views:
        out.append(f"the prompt ({prompt.width}x{prompt.height}) is larger than the views (longer side "
                   f"{long_views:.0f} px), so it is not a crop of a photo like them and its default focal length "
                   f"(the views', {prompt.K[0, 0]:.0f} px) is probably wrong: pass --prompt-intrinsics")
    sizes = sorted({(v.width, v.height) for v in views})
    if len(sizes) > 1:
        out.append(f"the views have {len(sizes)} image sizes ({', '.join(f'{w}x{h}' for w, h in sizes[:4])}"
                   f"{', ...' if len(sizes) > 4 else ''}): one camera per size")
    return out


def _hash_file(h, path: Path) -> None:
    """Feed the bytes of ``path`` to the hashlib object ``h`` (in 1 MiB blocks)."""
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)


def _duplicates(files: list[Path]) -> list[str | None]:
    """For each file, the name of an earlier byte-identical file, else None (only equal-sized files are hashed)."""
    import hashlib
    from collections import defaultdict

    by_size: dict[int, list[int]] = defaultdict(list)
    for i, p in enumerate(files):
        try:
            by_size[p.stat().st_size].append(i)
        except OSError:
            pass
    out: list[str | None] = [None] * len(files)
    for idx in by_size.values():
        if len(idx) < 2:
            continue
        seen: dict[bytes, str] = {}
        for i in idx:
            h = hashlib.blake2b(digest_size=16)
            try:
                _hash_file(h, files[i])
            except OSError:
                continue  # unreadable: reported when its header is read
            d = h.digest()
            if d in seen:
                out[i] = seen[d]
            else:
                seen[d] = files[i].name
    return out


def _intrinsics_for_size(given: Intrinsics, given_size: tuple[int, int], size: tuple[int, int], path: Path
                         ) -> Intrinsics:
    """``--intrinsics`` for a view of ``size``: as given for the most common size, scaled for the same camera at
    another resolution (same aspect ratio), else the prior of that size (one camera per size either way)."""
    (gw, gh), (w, h) = given_size, size
    if (w, h) == (gw, gh):
        return given
    sx, sy = w / gw, h / gh
    if abs(sx - sy) <= 0.01 * max(sx, sy):
        # as exact as the given ones (same camera): "given", so the mapper keeps them fixed like those
        return Intrinsics(given.fx * sx, given.fy * sy, given.cx * sx, given.cy * sy, source="given")
    return intrinsics_prior(path, w, h)


# --------------------------------------------------------------------------------------------------
# The run
# --------------------------------------------------------------------------------------------------

class _Run:
    """State of one reconstruction run (kept small: paths, views, the report; pixels are loaded lazily)."""

    def __init__(self, layout: OutputLayout, config: ReconstructConfig, observer=None):
        self.layout = layout
        self.cfg = config
        self.obs = observer
        self.t0 = time.time()
        self.report: dict[str, Any] = {}
        self.prompt: View | None = None
        self.views: list[View] = []
        self.all: list[View] = []  # prompt first, then views (index = position in the database - 1)
        self.rec = None
        self.mapper = None
        self.cache = None
        self.seconds: dict[str, float] = {}
        self._models: dict[str, Any] = {}
        self._logged_stage: tuple[str, str | None] | None = None
        self.descs = None  # global descriptors, one row per entry of ``all`` (None: not computed)
        self.pair_stats: dict = {}  # (i, j) -> database.PairStats of the current correspondence graph

    # ---------------------------------------------------------------- helpers
    def stage(self, name: str, view: str | None = None, image=None, mask=None) -> None:
        self.report["stage"] = name
        if (name, view) != self._logged_stage:  # a stage reports its image, then its mask: one log line
            self._logged_stage = (name, view)
            log.info("%s%s", name, f" {view}" if view else "")
        if self.obs is not None:
            try:
                self.obs.on_stage(view or "", name, image=image, mask=mask)
            except Exception as exc:  # the viewer must never stop a run
                log.warning("viewer: %s", exc)

    def timed(self, key: str, t: float) -> None:
        self.seconds[key] = self.seconds.get(key, 0.0) + (time.time() - t)

    def view_entry(self, v: View) -> dict:
        e = {"name": v.name, "status": v.status, "reason": v.reason}
        e.update(v.info)
        return e

    def write_report(self, finished: bool = False) -> None:
        rec = self.rec
        reg = sum(1 for v in self.views if v.status == "registered")
        totals = {"registered": reg, "views": len(self.views), "points": 0, "mean_track_length": 0.0,
                  "mean_reprojection_error": 0.0, "seconds": round(time.time() - self.t0 + self.report.get(
                      "previous_seconds", 0.0), 2), "stage_seconds": {k: round(v, 2) for k, v in self.seconds.items()}}
        if rec is not None and rec.num_points3D() > 0:
            totals["points"] = int(rec.num_points3D())
            totals["mean_track_length"] = round(float(rec.compute_mean_track_length()), 3)
            totals["mean_reprojection_error"] = round(float(rec.compute_mean_reprojection_error()), 4)
        self.report.update({
            "version": 1,
            "images_dir": str(Path(self.report["images_dir"]).resolve()),
            "prompt": {"name": self.prompt.name, "path": str(Path(self.prompt.path).resolve()),
                       "status": self.prompt.status, "intrinsics": self.prompt.intrinsics_source,
                       **({"pair_consistency": self.prompt.info["pair_consistency"]}
                          if "pair_consistency" in self.prompt.info else {})},
            "views": [self.view_entry(v) for v in self.views] + self.report.get("unreadable", []),
            "totals": totals,
            "finished": finished,
        })
        atomic_write_json(self.layout.report, self.report)

    def checkpoint(self) -> None:
        if self.rec is not None and self.rec.num_reg_images() > 0:
            write_model_atomic(self.rec, self.layout.sparse)
        self.write_report()
        if self.obs is not None and self.rec is not None:
            try:
                self.obs.on_update(self.rec, self.report)
            except Exception as exc:
                log.warning("viewer: %s", exc)

    def model(self, kind: str):
        """The shared models (loaded lazily, once): ``"models"`` (segmenter, descriptor, matcher) or
        ``"detector"`` (POPE's detector over them)."""
        if kind not in self._models:
            if kind == "models":
                from ..models.loading import load_models

                # the segmenter is built only when the detector runs (not with --masks)
                m = load_models(self.cfg.models, eager=False)
                m.matcher, m.descriptor  # noqa: B018 - a missing weight fails here, before any work
                self._models[kind] = m
            elif kind == "detector":
                from ..detect import Detector

                self._models[kind] = Detector(self.model("models"), self.cfg.detect)
            else:
                raise KeyError(kind)
        return self._models[kind]

    @property
    def matcher(self):
        return self.model("models").matcher

    @property
    def descriptor(self):
        return self.model("models").descriptor


def _detect(run: _Run, masks_dir: Path | None) -> None:
    """Per view: the object's mask and box (user masks when given, else the detector), cached."""
    det_cache = run.layout.cache / "detections"
    det_cache.mkdir(parents=True, exist_ok=True)
    prompt = run.prompt
    prompt_img, prompt_alpha = load_image(prompt.path, with_alpha=True)
    prompt_mask = prompt_alpha
    if masks_dir is not None and (Path(masks_dir) / (Path(prompt.path).name)).exists():
        from ..io import load_mask

        prompt_mask = load_mask(Path(masks_dir) / Path(prompt.path).name)
    prompt_crop = None
    need_detector = masks_dir is None and any(read_cached_npz(det_cache / f"{v.name}.npz") is None
                                              for v in run.views)
    cached_prompt_mask = run.layout.mask_path(prompt.name)
    if prompt_mask is None and cached_prompt_mask.is_file():
        from ..io import load_mask

        prompt_mask = load_mask(cached_prompt_mask)  # segmented in an earlier (interrupted) run
        if prompt_mask.shape != prompt_img.shape[:2]:
            prompt_mask = None
    if prompt_mask is None and need_detector:
        import cv2

        # the detector segments the prompt (a tight view of the object) once; reused for every view
        prompt_crop = run.model("detector").prepare_prompt(prompt_img, prompt.K, None)
        prompt_mask = cv2.resize(prompt_crop.mask.astype(np.uint8), (prompt.width, prompt.height),
                                 interpolation=cv2.INTER_NEAREST) > 0
    elif need_detector:
        prompt_crop = run.model("detector").prepare_prompt(prompt_img, prompt.K, prompt_mask)
    if prompt_mask is None:
        prompt_mask = np.ones(prompt_img.shape[:2], bool)
    save_mask(run.layout.mask_path(prompt.name), prompt_mask)
    prompt.mask_path = run.layout.mask_path(prompt.name)
    from ..crop import mask_box

    prompt.box = mask_box(prompt_mask)
    for v in run.views:
        cache_file = det_cache / f"{v.name}.npz"
        mpath = run.layout.mask_path(v.name)
        d = read_cached_npz(cache_file)
        if d is not None and (mpath.is_file() or not bool(d["found"])):
            v.info["detection"] = {"score": float(d["score"]), "reason": str(d["reason"])}
            if bool(d["found"]):
                v.box, v.mask_path, v.status = d["box"], mpath, "detected"
            else:
                v.status, v.reason = "failed", str(d["reason"])
            continue
        t = time.time()
        run.stage("detect", v.name)
        try:
            image = v.load()
        except ImageError as exc:
            v.status, v.reason = "failed", str(exc)
            run.write_report()
            continue
        if (image.shape[1], image.shape[0]) != (v.width, v.height):  # the file changed since its header was read
            v.status, v.reason = "failed", (f"image is {image.shape[1]}x{image.shape[0]}, its header said "
                                            f"{v.width}x{v.height}")
            continue
        blank = _blank_reason(image, run.cfg.mapper.blank_std)
        if blank:
            v.status, v.reason = "failed", blank
            v.info["detection"] = {"score": 0.0, "reason": blank}
            run.write_report()
            continue
        found, score, reason, mask = False, 0.0, "", None
        if masks_dir is not None:
            mp = _user_mask_file(Path(masks_dir), v.name)
            if mp is None:
                reason = f"no mask for {v.name} in {masks_dir}"
            else:
                from ..io import load_mask

                mask = load_mask(mp)
                if mask.shape != image.shape[:2]:
                    reason = f"mask {mp.name} is {mask.shape[1]}x{mask.shape[0]}, image is {v.width}x{v.height}"
                    mask = None
                elif mask.sum() < 64:
                    reason = f"mask {mp.name} is (nearly) empty"
                    mask = None
                else:
                    found, score = True, 1.0
        else:
            small, K_small, scale = _downscaled(image, v.K, run.cfg.mapper.max_image_side)
            det = run.model("detector").detect(prompt_img, prompt_mask, small, K_prompt=prompt.K, K_target=K_small,
                                               prompt=prompt_crop, matches=False)
            del small
            score = float(getattr(det, "score", 0.0))
            if det.ok:
                found, mask = True, det.mask
                if scale != 1.0:  # back to the original pixels
                    import cv2

                    mask = cv2.resize(np.asarray(mask, np.uint8) * 255, (v.width, v.height),
                                      interpolation=cv2.INTER_LINEAR) > 127
                    v.info["detected_at"] = [int(round(v.width * scale)), int(round(v.height * scale))]
            else:
                reason = det.reason or "object not found"
        if found:
            save_mask(mpath, mask)
            v.box, v.mask_path, v.status = mask_box(mask), mpath, "detected"
        else:
            v.status, v.reason = "failed", reason
        np.savez(cache_file.with_name(cache_file.name + ".tmp.npz"), found=found, score=score, reason=reason,
                 box=v.box if v.box is not None else np.zeros(4))
        cache_file.with_name(cache_file.name + ".tmp.npz").replace(cache_file)
        v.info["detection"] = {"score": round(score, 4), "reason": reason}
        v.info.setdefault("seconds", {})["detect"] = round(time.time() - t, 3)
        run.stage("detect", v.name, image=image, mask=mask)
        run.timed("detect", t)
        run.write_report()


def _user_mask_file(masks_dir: Path, name: str) -> Path | None:
    """A view's mask in the ``--masks`` folder: NAME, NAME's stem + .png or NAME + .png (None: none)."""
    cand = [masks_dir / name, masks_dir / (Path(name).stem + ".png"), masks_dir / (name + ".png")]
    return next((c for c in cand if c.is_file()), None)


def _blank_reason(image: np.ndarray, min_std: float) -> str:
    """Why ``image`` cannot be used (an all-black / all-white / one-colour frame), or ""."""
    step = max(1, int(np.sqrt(image.shape[0] * image.shape[1] / 250_000)))  # ~250k pixels are enough
    grey = image[::step, ::step].astype(np.float32).mean(axis=2)
    if float(grey.std()) >= min_std:
        return ""
    m = float(grey.mean())
    kind = "all black" if m < 16 else "all white" if m > 239 else f"a single colour (mean grey {m:.0f})"
    return f"blank frame: {kind}, nothing to match"


def _downscaled(image: np.ndarray, K: np.ndarray, max_side: int) -> tuple[np.ndarray, np.ndarray, float]:
    """``image`` with its longer side at most ``max_side`` (area filter), its K, and the scale (1.0: unchanged).

    K follows COLMAP's pixel convention (pixel centres at +0.5), where scaling pixels scales K's first two rows.
    """
    h, w = image.shape[:2]
    if max_side <= 0 or max(h, w) <= max_side:
        return image, K, 1.0
    import cv2

    s = max_side / max(h, w)
    nw, nh = max(1, int(round(w * s))), max(1, int(round(h * s)))
    small = cv2.resize(image, (nw, nh), interpolation=cv2.INTER_AREA)
    Ks = np.asarray(K, np.float64).copy()
    Ks[0] *= nw / w
    Ks[1] *= nh / h
    return small, Ks, s


def _match(run: _Run) -> dict[tuple[int, int], Any]:
    """Select pairs and match them on object crops (cached). Keys are indices into ``run.all``."""
    from .matching import match_views, select_pairs

    mc = run.cfg.mapper
    active = [i for i, v in enumerate(run.all) if v.is_prompt or v.status == "detected"]
    descs = None
    k = mc.num_neighbors
    if len(active) > k + 2:
        t = time.time()
        run.stage("describe")
        dcache = run.layout.cache / "descriptors.npz"
        names = [run.all[i].name for i in active]
        d = read_cached_npz(dcache)
        if d is not None and list(d["names"]) == names:
            descs = d["desc"]
        if descs is None:
            try:
                desc = run.descriptor
                crops = [run.all[i].crop(224, mc.crop_enlarge) for i in active]
                descs = desc.embed([c.image for c in crops], [c.mask for c in crops])
                np.savez(dcache, names=np.array(names), desc=descs)
            except Exception as exc:  # descriptor unavailable: fall back to file order
                log.warning("descriptor unavailable (%s); pairing views by file order", exc)
                descs = None
        run.timed("describe", t)
    full = None
    if descs is not None:
        full = np.zeros((len(run.all), descs.shape[1]), np.float32)
        full[active] = descs
    run.descs = full
    sub_pairs = select_pairs(len(active), None if descs is None else descs, k, prompt_index=0,
                             sequential=mc.sequential_neighbors)
    pairs = [(active[a], active[b]) for a, b in sub_pairs]
    # pairs an earlier (interrupted) run's retry pass added: appended, as then, so keypoint ids match
    seen = set(pairs)
    pairs += [p for p in _saved_retry_pairs(run, active) if p not in seen]
    from .matching import MatchStore

    out = MatchStore(run.layout.cache, [v.name for v in run.all])  # on disk: only the keys in memory
    matcher = None
    turned = 0
    for n, (i, j) in enumerate(pairs):
        a, b = run.all[i], run.all[j]
        t = time.time()
        # a damaged cache file is deleted here (with a warning), so the pair is matched again
        cached = read_cached_npz(run.layout.cache / "matches" / f"{a.name}__{b.name}.npz") is not None
        if not cached:
            run.stage(f"match {n + 1}/{len(pairs)}", b.name)
            matcher = matcher or run.matcher
        m = match_views(matcher, a, b, cache_dir=run.layout.cache, **mc.match_options())
        turned += m.rotation != 0
        out[(i, j)] = m
        run.timed("match", t)
    run.report["pairs"] = len(pairs)
    run.report["pairs_turned"] = int(turned)  # matched with one crop turned (the rotation search)
    return out


def _mapper_options(run: _Run):
    import pycolmap

    mc = run.cfg.mapper
    o = pycolmap.IncrementalMapperOptions()
    o.abs_pose_min_num_inliers = mc.abs_pose_min_inliers
    o.abs_pose_min_inlier_ratio = mc.abs_pose_min_inlier_ratio
    o.abs_pose_max_error = mc.abs_pose_max_error
    o.filter_max_reproj_error = mc.filter_max_reproj_error
    o.filter_min_tri_angle = mc.filter_min_tri_angle
    o.ba_local_num_images = mc.local_ba_images
    o.max_reg_trials = mc.max_reg_trials
    refine = any(v.intrinsics_source != "given" for v in run.views)
    o.abs_pose_refine_focal_length = refine
    o.abs_pose_refine_extra_params = refine
    o.random_seed = mc.seed
    o.num_threads = max(1, os.cpu_count() or 1)
    return o


def _tri_options():
    import pycolmap

    t = pycolmap.IncrementalTriangulatorOptions()
    return t


def _bundle(run: _Run, image_ids: list[int] | None, stage: str) -> None:
    from ..geometry.bundle import bundle_adjust

    t = time.time()
    run.stage(stage)
    prompt_id = run.prompt.image_id
    cfg = dataclasses.replace(run.cfg.bundle)
    if any(v.intrinsics_source != "given" for v in run.views):  # a prior: refine it
        cfg.refine_focal_length = True
        cfg.refine_extra_params = True
    # Gauge: the prompt camera (identity pose) is held constant; it is never an optimised image, so its
    # own camera's intrinsics stay as given.
    fixed = [prompt_id] if run.rec.exists_image(prompt_id) and run.rec.image(prompt_id).has_pose else []
    if image_ids is not None:
        image_ids = [i for i in image_ids if i not in fixed]
    rep = bundle_adjust(run.rec, image_ids=image_ids, fixed_image_ids=fixed, config=cfg)
    run.report.setdefault("bundle", []).append(
        {"stage": stage, "images": None if image_ids is None else len(image_ids),
         "initial_rmse": round(float(rep.initial_rmse), 4), "final_rmse": round(float(rep.final_rmse), 4),
         "seconds": round(float(rep.seconds), 3)})
    run.timed("bundle", t)


def _register_initial(run: _Run, pair_stats) -> bool:
    """Bootstrap: POPE two-view pose between the prompt and the best few views; keep the best."""
    import pycolmap
    from scipy.spatial.transform import Rotation

    from ..geometry.twoview import relative_pose

    mc = run.cfg.mapper
    opts = _mapper_options(run)
    tri = _tri_options()
    cands = sorted(((st.num_inliers, j) for (i, j), st in pair_stats.items() if i == 0 and
                    st.num_inliers >= mc.min_pair_inliers), reverse=True)[: mc.init_candidates]
    if not cands:
        run.report["bootstrap"] = {"status": "failed", "reason": "no view shares enough verified matches with "
                                   f"the prompt (need {mc.min_pair_inliers})"}
        return False
    tried = []
    best = None
    graph = run.cache.correspondence_graph
    prompt = run.prompt
    for n_in, j in cands:
        v = run.all[j]
        corr = graph.extract_matches_between_images(prompt.image_id, v.image_id)
        corr = np.asarray(corr, dtype=np.int64).reshape(-1, 2)
        kp0 = np.asarray(run.db.read_keypoints(prompt.image_id))[:, :2]
        kp1 = np.asarray(run.db.read_keypoints(v.image_id))[:, :2]
        x0, x1 = kp0[corr[:, 0]], kp1[corr[:, 1]]
        tv = relative_pose(x0, x1, prompt.K, v.K, run.cfg.twoview)
        entry = {"view": v.name, "verified_matches": int(n_in), "status": "ok" if tv.ok else "failed",
                 "reason": tv.reason, "inliers": int(tv.num_inliers), "model": tv.model,
                 "rot_sigma_deg": round(float(tv.rot_sigma_deg), 3) if np.isfinite(tv.rot_sigma_deg) else None}
        if tv.ok and (tv.model == "rotation" or tv.t is None or np.linalg.norm(tv.t) < 1e-9):
            entry.update({"status": "failed", "reason": "no parallax (rotation-only pair)"})
        if entry["status"] != "ok":
            tried.append(entry)
            continue
        # trial registration: triangulate and measure
        rec = pycolmap.Reconstruction()
        mapper = pycolmap.IncrementalMapper(run.cache)
        mapper.begin_reconstruction(rec)
        t = np.asarray(tv.t, float).ravel()
        t = t / max(np.linalg.norm(t), 1e-12)
        rel = pycolmap.Rigid3d(pycolmap.Rotation3d(Rotation.from_matrix(tv.R).as_quat()), t)
        mapper.register_initial_image_pair(opts, prompt.image_id, v.image_id, rel)
        mapper.triangulate_image(tri, prompt.image_id)
        mapper.triangulate_image(tri, v.image_id)
        npts = rec.num_points3D()
        angle = 0.0
        if npts:
            c0 = rec.image(prompt.image_id).projection_center()
            c1 = rec.image(v.image_id).projection_center()
            xyz = np.array([p.xyz for p in rec.points3D.values()])
            r0, r1 = xyz - c0, xyz - c1
            cosang = np.sum(r0 * r1, 1) / np.maximum(np.linalg.norm(r0, axis=1) * np.linalg.norm(r1, axis=1), 1e-12)
            angle = float(np.degrees(np.median(np.arccos(np.clip(cosang, -1, 1)))))
        rot = float(np.degrees(np.arccos(np.clip((np.trace(np.asarray(tv.R, float)) - 1) / 2, -1, 1))))
        entry.update({"points": int(npts), "median_tri_angle": round(angle, 2), "rotation": round(rot, 2)})
        tried.append(entry)
        score = npts * min(angle, 10.0)  # many points, seen under a useful angle
        if npts < mc.init_min_points or angle < mc.init_min_tri_angle:
            mapper.end_reconstruction(True)
            entry["status"] = "rejected"
            entry["reason"] = (f"{npts} points < {mc.init_min_points}" if npts < mc.init_min_points else
                               f"median triangulation angle {angle:.2f} deg < {mc.init_min_tri_angle}")
        elif best is None or score > best[0]:
            if best is not None:
                best[2].end_reconstruction(True)
                best[4]["status"] = "ok, not the best"
            best = (score, rec, mapper, v, entry)
        else:
            mapper.end_reconstruction(True)
            entry["status"] = "ok, not the best"
    run.report["bootstrap"] = {"tried": tried}
    if best is None:
        run.report["bootstrap"]["status"] = "failed"
        run.report["bootstrap"]["reason"] = "no bootstrap pair with the prompt: " + "; ".join(
            f"{e['view']}: {e['reason']}" for e in tried)
        return False
    _, run.rec, run.mapper, v, _ = best
    run.report["bootstrap"].update({"status": "ok", "view": v.name})
    sigma = best[4].get("rot_sigma_deg")
    if sigma is not None and sigma > mc.bootstrap_warn_sigma_deg:
        msg = (f"the bootstrap pair (prompt, {v.name}) determines its rotation poorly (1-sigma {sigma:.1f} deg > "
               f"{mc.bootstrap_warn_sigma_deg:g}): a small object or little shared surface; the poses may be wrong")
        log.warning(msg)
        run.report["bootstrap"]["warning"] = msg
        run.report.setdefault("warnings", []).append(msg)
    prompt.status = "registered"
    v.status, v.reason = "registered", ""
    v.info["registered_as"] = "bootstrap"
    return True


def _failure_reason(run: _Run, v: View) -> str:
    """A precise reason why ``v`` does not register now (numbers included)."""
    mc = run.cfg.mapper
    obs = run.mapper.observation_manager
    try:
        nvis = int(obs.num_visible_points3D(v.image_id))
    except Exception:
        nvis = -1
    try:
        ncorr = int(run.cache.correspondence_graph.num_correspondences_for_image(v.image_id))
    except IndexError:  # an image without any verified pair is not in the graph at all
        ncorr = 0
    if ncorr == 0:
        return "no verified matches with the prompt or its neighbours"
    if 0 <= nvis < mc.abs_pose_min_inliers:
        return f"PnP: {nvis} 2D-3D correspondences < {mc.abs_pose_min_inliers}"
    # enough correspondences: run PnP here to report its inliers
    try:
        import pycolmap

        pts2, pts3 = [], []
        img = run.rec.image(v.image_id)
        for idx, p2 in enumerate(img.points2D):
            for c in run.cache.correspondence_graph.extract_correspondences(v.image_id, idx):
                other = run.rec.image(c.image_id)
                if not other.has_pose:
                    continue
                q = other.points2D[c.point2D_idx]
                if q.has_point3D():
                    pts2.append(p2.xy)
                    pts3.append(run.rec.point3D(q.point3D_id).xyz)
                    break
        if len(pts2) >= 4:
            eo = pycolmap.AbsolutePoseEstimationOptions()
            eo.ransac.max_error = mc.abs_pose_max_error
            res = pycolmap.estimate_and_refine_absolute_pose(np.array(pts2), np.array(pts3),
                                                             run.rec.camera(img.camera_id), eo)
            n_in = 0 if res is None else int(np.sum(res["inlier_mask"]))
            ratio = n_in / max(len(pts2), 1)
            if n_in < mc.abs_pose_min_inliers:
                return f"PnP: {n_in} inliers < {mc.abs_pose_min_inliers} (of {len(pts2)} 2D-3D correspondences)"
            if ratio < mc.abs_pose_min_inlier_ratio:
                return f"PnP: inlier ratio {ratio:.2f} < {mc.abs_pose_min_inlier_ratio} ({n_in} of {len(pts2)})"
    except Exception as exc:  # reason reporting must never break the run
        log.debug("failure reason: %s", exc)
    return f"PnP failed with {nvis} visible 3D points"


def _incremental(run: _Run, min_agreement: float | None = None, defer: bool = True) -> None:
    """Register views one by one (next-best first), triangulate, refine, checkpoint after each.
    ``min_agreement``: the silhouette veto's threshold (default ``mapper.min_silhouette_agreement``);
    ``defer``: doubtful poses wait for confident ones (:func:`confident_first`; the main loop only)."""
    mc = run.cfg.mapper
    if min_agreement is None:
        min_agreement = mc.min_silhouette_agreement
    opts = _mapper_options(run)
    tri = _tri_options()
    by_id = {v.image_id: v for v in run.all}
    for v in run.all:  # a veto reason belongs to the last attempt
        v.info.pop("vetoed", None)
    confident = mc.confident_silhouette_agreement if defer and mc.defer_candidates > 0 else 0.0
    # COLMAP counts every attempt, a put-back one too, and stops offering a view after max_reg_trials:
    # the failed attempts are counted here instead (each call has a fresh IncrementalMapper, as COLMAP's count)
    failures: dict[int, int] = {}  # failed or vetoed attempts per view
    opts.max_reg_trials = 1 << 30
    fresh_completion: set[int] = set()  # views whose mask the last attempt's pose completed
    agreement: dict[int, float] = {}  # silhouette agreement of each view's last pose
    t = time.time()
    pairs = load_verified_pairs(run.db) if mc.min_pair_consistency > 0 else []
    run.timed("consistency", t)
    neighbours: dict[int, set[int]] = {}  # views each view has verified matches with
    for pr in pairs:
        neighbours.setdefault(pr.a, set()).add(pr.b)
        neighbours.setdefault(pr.b, set()).add(pr.a)
    # a view taken out waits until one more of its neighbours is registered (new evidence for PnP); one taken
    # out max_evictions times is not offered again
    waiting: dict[int, int] = {}  # view -> its registered neighbours when it was taken out

    def registered_neighbours(iid: int) -> int:
        return sum(1 for j in neighbours.get(iid, ()) if by_id[j].status == "registered")

    def may_try(iid: int) -> bool:
        v = by_id[iid]
        return (v.status != "registered" and failures.get(iid, 0) < mc.max_reg_trials
                and len(v.info.get("evicted", [])) < mc.max_evictions
                and registered_neighbours(iid) > waiting.get(iid, -1))

    def attempt(iid: int) -> float | None:
        """Register ``iid`` by PnP; None when it fails or is vetoed, else its silhouette agreement."""
        v = by_id[iid]
        run.stage("register", v.name)
        if not run.mapper.register_next_image(opts, iid):
            failures[iid] = failures.get(iid, 0) + 1
            return None
        had_completion = "mask_completed" in v.info
        veto, agree = _pose_veto(run, v, min_agreement)
        if veto:  # a pose that contradicts the view's object mask: undone, as COLMAP's frame filter does
            undo(iid)
            v.info["vetoed"] = veto
            failures[iid] = failures.get(iid, 0) + 1
            return None
        if not had_completion and "mask_completed" in v.info:
            fresh_completion.add(iid)
        agreement[iid] = agree if np.isfinite(agree) else _pose_agreement(run, v)
        return agreement[iid]

    def undo(iid: int) -> None:
        run.mapper.observation_manager.deregister_frame(run.rec.image(iid).frame_id)
        if iid in fresh_completion:  # a silhouette completed by a pose that is put back is not kept
            fresh_completion.discard(iid)
            by_id[iid].info.pop("mask_completed", None)
            _silhouette_file(run, by_id[iid]).unlink(missing_ok=True)

    since_global = 0
    while True:
        t = time.time()
        run.stage("next view")
        nxt = [i for i in run.mapper.find_next_images(opts, False) if may_try(i)]
        registered_id, was_deferred = confident_first(nxt, attempt, undo, confident, mc.defer_candidates)
        fresh_completion.clear()
        if was_deferred:
            by_id[registered_id].info["deferred"] = True
        run.timed("register", t)
        if registered_id is None:
            break
        v = by_id[registered_id]
        v.status, v.reason = "registered", ""
        v.info.pop("vetoed", None)
        v.info["silhouette_agreement"] = round(agreement[registered_id], 4)
        # the n-th registration of the run (the prompt and the bootstrap view are 1 and 2); a view taken out
        # and registered again gets a new number
        v.info["registration_order"] = 1 + max([2] + [x.info.get("registration_order", 0) for x in run.all])
        t = time.time()
        run.stage("triangulate", v.name)
        run.mapper.triangulate_image(tri, registered_id)
        run.timed("triangulate", t)
        v.info["num_points2D_with_3D"] = int(run.rec.image(registered_id).num_points3D)
        local = [registered_id] + [i for i in run.mapper.find_local_bundle(opts, registered_id)]
        _bundle(run, local, "local bundle adjustment")
        run.mapper.complete_and_merge_tracks(tri)
        run.mapper.filter_points(opts)
        t = time.time()
        for out in _evict_contradicted(run, pairs, v.name, opts):  # not a failed trial: offered again later
            waiting[out] = registered_neighbours(out)
        run.timed("consistency", t)
        since_global += 1
        if since_global >= mc.global_ba_every:
            _global_refine(run, opts, tri)
            since_global = 0
        run.checkpoint()


def _fill_hull(points: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """(H, W) bool: the filled convex hull of integer pixel ``points`` (N, 2) (x, y)."""
    import cv2

    out = np.zeros(shape, np.uint8)
    cv2.fillPoly(out, [cv2.convexHull(np.asarray(points, np.int32).reshape(-1, 1, 2))], 1)
    return out > 0


def _hull(m: np.ndarray) -> np.ndarray:
    """(H, W) bool: the filled convex hull of the (H, W) bool mask ``m``."""
    import cv2

    cs, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    return _fill_hull(np.concatenate(cs), m.shape)


def _dilate_1pct(m: np.ndarray) -> np.ndarray:
    """(H, W) bool ``m`` dilated by 1 % of the image diagonal (at least 2 px): the veto's tolerance."""
    import cv2

    h, w = m.shape
    r = max(2, int(round(0.01 * np.hypot(h, w))))
    return cv2.dilate(m.astype(np.uint8), np.ones((2 * r + 1, 2 * r + 1), np.uint8)) > 0


def _project_model(run: _Run, cam_from_world: np.ndarray, camera) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (COLMAP convention) of the model's points in front of the camera, and the in-front flags.
    ``cam_from_world``: 3x4, pycolmap convention (X_cam = R X_world + t)."""
    xyz = np.array([p.xyz for p in run.rec.points3D.values()]).reshape(-1, 3)
    T = np.asarray(cam_from_world, float)
    pc = xyz @ T[:, :3].T + T[:, 3]
    front = pc[:, 2] > 1e-9
    uv = camera.img_from_cam(pc[front]) if np.any(front) else np.zeros((0, 2))
    return np.asarray(uv, float).reshape(-1, 2), front


def _silhouette_file(run: _Run, v: View) -> Path:
    return run.layout.cache / "silhouettes" / f"{v.name}.png"


def _silhouette_mask(run: _Run, v: View) -> np.ndarray | None:
    """The view's object mask for the veto: its completed silhouette when one was made, else its mask."""
    if getattr(run, "layout", None) is not None:
        f = _silhouette_file(run, v)
        if f.is_file():
            from ..io import load_mask

            return load_mask(f)
    return v.load_mask()


def _complete_mask(run: _Run, v: View, cam_from_world: np.ndarray, camera, min_agreement: float) -> dict | None:
    """Try to complete ``v``'s mask with SAM where the pose says the object is (see
    ``MapperConfig.complete_masks``).  Returns the numbers of an adopted completion (the silhouette is then
    saved for the veto) or None.  ``cam_from_world``: 3x4, pycolmap convention."""
    import cv2

    old = _silhouette_mask(run, v)
    if old is None or not old.any():
        return None
    projected = _project_model(run, cam_from_world, camera)
    uv, front = projected
    h, w = old.shape
    ok = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    if ok.sum() < 30:
        return None
    uv = uv[ok]
    # 1. the old mask must lie inside the hull of the projected points: the pose puts the object where the
    #    mask saw (part of) it, only larger
    proj = _fill_hull(np.floor(uv), (h, w))
    old_area = float(old.sum())
    inside_old = float((old & _dilate_1pct(proj)).sum()) / old_area
    if inside_old < 0.9:
        return None
    # 2. SAM: the box of the projected points and a point deep inside the old mask
    lo, hi = np.percentile(uv, 2, axis=0), np.percentile(uv, 98, axis=0)
    box = np.array([lo[0], lo[1], hi[0], hi[1]])
    dist = cv2.distanceTransform(old.astype(np.uint8), cv2.DIST_L2, 5)
    yx = np.unravel_index(int(np.argmax(dist)), dist.shape)
    seed = np.array([[yx[1] + 0.5, yx[0] + 0.5]])
    try:
        seg = run.model("models").segmenter
        new = seg.segment(v.load(), points=seed, box=box, multimask=False).mask
    except Exception as exc:  # completion is an extra check: it must never break the run
        log.debug("mask completion of %s: %s", v.name, exc)
        return None
    # 3. the new mask holds the old one and matches the projected points' hull
    if float((new & old).sum()) < 0.8 * old_area or new.sum() <= 1.05 * old_area:
        return None
    iou = float((new & proj).sum()) / max(float((new | proj).sum()), 1.0)
    if iou < 0.5:
        return None
    agree = _silhouette_agreement(run, v, cam_from_world, camera, mask=new, projected=projected)
    info = {"area_before": int(old_area), "area_after": int(new.sum()), "iou_with_projection": round(iou, 3),
            "agreement_after": round(agree, 4)}
    if not (np.isfinite(agree) and agree >= min_agreement):
        return None
    from ..io import save_mask

    f = _silhouette_file(run, v)
    f.parent.mkdir(parents=True, exist_ok=True)
    save_mask(f, new)
    return info


def _silhouette_agreement(run: _Run, v: View, cam_from_world: np.ndarray, camera,
                          mask: np.ndarray | None = None, projected: tuple | None = None) -> float:
    """Fraction of the model's 3-D points that, seen from ``cam_from_world``, lie in front of the camera and
    project inside the convex hull of ``v``'s object mask, dilated by 1 % of the image diagonal, among those
    that project into the image or lie behind the camera (nan without a mask or points).

    The model's points are on the object (matching is restricted to the masks), so from a right pose they
    all fall on the object's silhouette; a pose PnP found from a repeated or mirror-symmetric structure
    (lego seen from the back matched to its front) puts part of them off it.  The convex hull, not the
    mask itself, so that points hidden by an occluder in this view (cut out of its mask) still count as on
    the object.  ``mask``: use this (H, W) bool mask instead of the view's silhouette; ``projected``: the
    model's projection from this pose when already computed (:func:`_project_model`'s result)."""
    if run.cfg.mapper.use_background or run.rec.num_points3D() == 0:
        return float("nan")
    m = _silhouette_mask(run, v) if mask is None else mask
    if m is None or not m.any():
        return float("nan")
    uv, front = _project_model(run, cam_from_world, camera) if projected is None else projected
    if not np.any(front):
        return 0.0
    h, w = m.shape
    dil = _dilate_1pct(_hull(m))
    u, vv = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
    ok = (u >= 0) & (u < w) & (vv >= 0) & (vv < h)
    inside = int(np.sum(dil[vv[ok], u[ok]]))
    # points beyond the image border (an object larger than the frame) tell nothing; behind the camera: off
    return inside / max(int(np.sum(ok)) + int(np.sum(~front)), 1)


def _evict_contradicted(run: _Run, pairs: list[VerifiedPair], after: str, opts) -> list[int]:
    """Take the views whose verified matches mostly contradict the model out of it (worst first, support
    recomputed after each), so that they are offered again; returns their image ids
    (``mapper.min_pair_consistency``; ``after``: the view whose registration preceded the check).

    The prompt and the bootstrap view, which the model is built from, stay; when one of them is itself
    contradicted, its pairs are left out of the others' support (they would blame its right neighbours).
    After an eviction the IncrementalMapper is renewed on the same model (COLMAP's per-camera registration
    counts are not updated by ``deregister_frame`` alone) and the points are filtered again."""
    mc = run.cfg.mapper
    if mc.min_pair_consistency <= 0 or not pairs:
        return []
    by_id = {v.image_id: v for v in run.all}
    boot = run.report.get("bootstrap", {}).get("view")
    protected = {run.prompt.image_id} | {v.image_id for v in run.all if v.name == boot}
    out = []
    while True:
        support = pair_support(run.rec, pairs, mc.pair_max_error)
        stuck = {i for i in contradicted(support, mc.min_pair_consistency, mc.contradiction_min_matches)
                 if i in protected}
        if stuck:
            support = pair_support(run.rec, pairs, mc.pair_max_error, exclude=stuck)
        iid = most_contradicted(support, mc.min_pair_consistency, mc.contradiction_min_matches, protected)
        if iid is None:
            break
        v, s = by_id[iid], support[iid]
        other, n_bad = s.worst()
        entry = {"after_registering": after, "agreeing": s.agreeing, "disagreeing": s.disagreeing,
                 "worst_pair": by_id[other].name if other in by_id else "", "worst_pair_disagreeing": n_bad}
        log.info("%s: taken out of the model, %d of its %d verified matches with registered views disagree "
                 "with it (%d with %s)", v.name, s.disagreeing, s.agreeing + s.disagreeing, n_bad,
                 entry["worst_pair"])
        run.mapper.observation_manager.deregister_frame(run.rec.image(iid).frame_id)
        v.status, v.reason = "detected", ""
        for k in ("registration_order", "silhouette_agreement", "num_points2D_with_3D", "deferred"):
            v.info.pop(k, None)
        if v.info.pop("mask_completed", None) is not None:  # completed by the pose taken out: not kept
            _silhouette_file(run, v).unlink(missing_ok=True)
        v.info.setdefault("evicted", []).append(entry)
        out.append(iid)
    if out:
        run.mapper.end_reconstruction(False)
        _renew_mapper(run)
        run.mapper.filter_points(opts)
    return out


def _renew_mapper(run: _Run) -> None:
    """A fresh pycolmap ``IncrementalMapper`` on ``run.rec`` and ``run.cache`` (its registration bookkeeping
    rebuilt from the model: after a resume, a new correspondence graph, or views taken out)."""
    import pycolmap

    run.mapper = pycolmap.IncrementalMapper(run.cache)
    run.mapper.begin_reconstruction(run.rec)


def confident_first(candidates: Sequence[T], attempt: Callable[[T], float | None], undo: Callable[[T], None],
                    confident: float, max_deferred: int) -> tuple[T | None, bool]:
    """The candidate to register now, and whether it had been put back.

    Candidates are tried in order; ``attempt(c)`` registers c and returns its silhouette agreement (None:
    no pose, nothing to undo; nan: not computable, taken as confident).  With ``confident`` > 0 and
    ``max_deferred`` > 0, a pose agreeing less is undone (``undo(c)``) and the next candidate tried, until
    ``max_deferred`` poses are put back; when none is confident, the put-back poses are tried again, best
    agreement first, and if none of them registers any more, the candidates not tried yet, without waiting
    (so a doubtful pose - an occluded view's, or a mirror match's - waits for the confident ones but is
    never lost).  Returns (None, False) when no candidate registers."""
    waiting = confident > 0 and max_deferred > 0
    deferred: list[tuple[float, int, T]] = []
    untried = list(candidates)
    while untried:
        if waiting and len(deferred) >= max_deferred:
            break
        c = untried.pop(0)
        agree = attempt(c)
        if agree is None:
            continue
        if waiting and np.isfinite(agree) and agree < confident:
            undo(c)
            deferred.append((agree, -len(deferred), c))
            continue
        return c, False
    for _agree, _order, c in sorted(deferred, reverse=True):
        if attempt(c) is not None:
            return c, True
    for c in untried:
        if attempt(c) is not None:
            return c, False
    return None, False


def _pose_agreement(run: _Run, v: View) -> float:
    """Silhouette agreement of the pose ``v`` is registered at now (nan when it cannot be computed)."""
    img = run.rec.image(v.image_id)
    try:
        return _silhouette_agreement(run, v, img.cam_from_world().matrix(), run.rec.camera(img.camera_id))
    except Exception as exc:  # the check must never break the run
        log.debug("silhouette agreement: %s", exc)
        return float("nan")


def _pose_veto(run: _Run, v: View, min_agreement: float) -> tuple[str, float]:
    """Why the pose the mapper just registered ``v`` at must be undone (it contradicts v's object mask), or
    "", and the pose's silhouette agreement (after a completion of the mask; nan when not computed)."""
    if min_agreement <= 0:
        return "", float("nan")
    agree = _pose_agreement(run, v)
    img = run.rec.image(v.image_id)
    if np.isfinite(agree) and agree < min_agreement and run.cfg.mapper.complete_masks:
        done = _complete_mask(run, v, img.cam_from_world().matrix(), run.rec.camera(img.camera_id), min_agreement)
        if done is not None:
            done["agreement_before"] = round(agree, 4)
            v.info["mask_completed"] = done
            log.info("%s: mask completed by the pose (%d -> %d px), agreement %.1f%% -> %.1f%%", v.name,
                     done["area_before"], done["area_after"], 100 * agree, 100 * done["agreement_after"])
            return "", float(done["agreement_after"])
    if np.isfinite(agree) and agree < min_agreement:
        return (f"PnP pose ({img.num_points3D} inliers) rejected: only {100 * agree:.1f}% of the model's points "
                f"project onto the object's silhouette (< {100 * min_agreement:.1f}%: a repeated "
                f"or symmetric structure matched to the wrong side, or a mask that misses part of the object)"), agree
    return "", agree


def _global_refine(run: _Run, opts, tri) -> None:
    _bundle(run, None, "global bundle adjustment")
    run.mapper.retriangulate(tri)
    run.mapper.complete_and_merge_tracks(tri)
    run.mapper.filter_points(opts)


def _polish(run: _Run) -> None:
    """``mapper.final_max_reproj_error``: drop the observations beyond it, bundle-adjust, twice."""
    limit = run.cfg.mapper.final_max_reproj_error
    if limit <= 0 or run.rec.num_reg_images() < 3:
        return
    opts = _mapper_options(run)
    opts.filter_max_reproj_error = limit
    before = run.rec.compute_num_observations()
    for _ in range(2):
        run.mapper.filter_points(opts)
        _bundle(run, None, "final bundle adjustment")
    run.mapper.filter_points(opts)
    run.report["polish"] = {"max_reproj_error": limit, "observations_before": int(before),
                            "observations_after": int(run.rec.compute_num_observations())}


# --------------------------------------------------------------------------------------------------
# Retry pass: failed views against more registered views
# --------------------------------------------------------------------------------------------------

def _retry_file(run: _Run) -> Path:
    return run.layout.cache / "retry_pairs.json"


def _saved_retry_pairs(run: _Run, active: list[int]) -> list[tuple[int, int]]:
    """The retry pairs an earlier run of this output folder added (in their order), among ``active`` views."""
    import json

    f = _retry_file(run)
    if not f.is_file():
        return []
    try:
        names = json.loads(f.read_text())
    except ValueError:
        return []
    index = {run.all[i].name: i for i in active}
    out = []
    for a, b in names:
        if a in index and b in index:
            i, j = sorted((index[a], index[b]))
            out.append((i, j))
    return out


def _retry_pairs(run: _Run, failed: list[int], matched) -> list[tuple[int, int]]:
    """New pairs for the retry pass: each failed view with up to ``retry_neighbors`` registered views it is
    not matched with yet, nearest first.  Nearest = smallest angle, seen from the object (the points'
    median), between the registered view's centre and that of the registered view the failed one shares
    the most verified matches with; without such a partner, by descriptor similarity (else file order)."""
    mc = run.cfg.mapper
    rec = run.rec
    reg = [i for i, v in enumerate(run.all) if v.status == "registered" and rec.exists_image(v.image_id)
           and rec.image(v.image_id).has_pose]
    if not reg or mc.retry_neighbors <= 0:
        return []
    if rec.num_points3D() > 0:
        centre = np.median(np.array([p.xyz for p in rec.points3D.values()]), axis=0)
    else:
        centre = np.mean([rec.image(run.all[i].image_id).projection_center() for i in reg], axis=0)
    dirs = {}
    for i in reg:
        d = rec.image(run.all[i].image_id).projection_center() - centre
        dirs[i] = d / max(np.linalg.norm(d), 1e-12)
    out: list[tuple[int, int]] = []
    for f in failed:
        cand = [j for j in reg if not run.all[j].is_prompt and (min(f, j), max(f, j)) not in matched]
        if not cand:
            continue
        partners = [(st.num_inliers, j) for j in reg for key in [(min(f, j), max(f, j))]
                    if (st := run.pair_stats.get(key)) is not None and st.num_inliers >= mc.min_pair_inliers]
        if partners:
            p = max(partners)[1]
            cand.sort(key=lambda j: -float(dirs[j] @ dirs[p]))
        elif run.descs is not None:
            cand.sort(key=lambda j: -float(run.descs[f] @ run.descs[j]) / max(
                float(np.linalg.norm(run.descs[f]) * np.linalg.norm(run.descs[j])), 1e-12))
        else:
            cand.sort(key=lambda j: abs(j - f))
        for j in cand[: mc.retry_neighbors]:
            key = (min(f, j), max(f, j))
            if key not in out:
                out.append(key)
    return out


def _sync_keypoints(rec, db) -> None:
    """Give every image of ``rec`` the keypoints of ``db``: the database's ids extend the model's (ids are
    only appended), so earlier observations keep their index; positions take the database's values."""
    import pycolmap

    for iid, img in rec.images.items():
        kp = np.asarray(db.read_keypoints(iid), np.float64)[:, :2]
        pts = img.points2D
        n = len(pts)
        if len(kp) < n:
            raise ReconstructError(f"{img.name}: the model has {n} keypoints, cache/database.db only {len(kp)}; "
                                   f"the cache does not belong to this model (start again with --overwrite)")
        for k in range(n):
            pts[k].xy = kp[k]
        for k in range(n, len(kp)):
            pts.append(pycolmap.Point2D(kp[k]))


def _open_graph(run: _Run, db_path: Path, cameras: dict, pair_matches: dict) -> dict:
    """(Re)write the database from ``pair_matches`` (in order) and load its correspondence graph."""
    import pycolmap

    from .database import build_database

    mc = run.cfg.mapper
    if getattr(run, "db", None) is not None:
        run.db.close()
    stats = build_database(db_path, run.all, cameras, pair_matches, mc.cell_size, mc.min_pair_inliers,
                           mc.pair_max_error)
    run.pair_stats = stats
    run.report["pair_stats"] = {f"{run.all[i].name}|{run.all[j].name}": [s.num_matches, s.num_inliers]
                                for (i, j), s in stats.items()}
    run.db = pycolmap.Database.open(str(db_path))
    copt = pycolmap.DatabaseCacheOptions()
    copt.min_num_matches = mc.min_pair_inliers
    run.cache = pycolmap.DatabaseCache.create(run.db, copt)
    return stats


def _retry_failed(run: _Run, pair_matches: dict, cameras: dict, db_path: Path) -> None:
    """After the main loop: match the failed views to more registered views, append those pairs to the
    correspondence graph, register again; repeat while views get added (``mapper.retry_*``)."""
    import json

    from .matching import match_views
    from .state import atomic_write_json

    mc = run.cfg.mapper
    opts, tri = _mapper_options(run), _tri_options()
    log_ = run.report.setdefault("retry", [])
    for _ in range(max(0, mc.retry_rounds)):
        failed = [i for i, v in enumerate(run.all) if not v.is_prompt and v.status == "detected"]
        if not failed:
            break
        new = _retry_pairs(run, failed, set(pair_matches))
        if not new:
            break
        t = time.time()
        matcher = None
        for n, (i, j) in enumerate(new):
            a, b = run.all[i], run.all[j]
            if not (run.layout.cache / "matches" / f"{a.name}__{b.name}.npz").is_file():
                run.stage(f"retry: match {n + 1}/{len(new)}", b.name)
                matcher = matcher or run.matcher
            m = match_views(matcher, a, b, cache_dir=run.layout.cache, **mc.match_options())
            run.report["pairs_turned"] = run.report.get("pairs_turned", 0) + int(m.rotation != 0)
            pair_matches[(i, j)] = m
            for k in (i, j):
                if k in failed:
                    run.all[k].info["retry_pairs"] = run.all[k].info.get("retry_pairs", 0) + 1
        run.timed("match", t)
        prev = json.loads(_retry_file(run).read_text()) if _retry_file(run).is_file() else []
        atomic_write_json(_retry_file(run), prev + [[run.all[i].name, run.all[j].name] for i, j in new])
        t = time.time()
        run.stage("retry: verify pairs")
        run.mapper.end_reconstruction(False)  # drops the unregistered images; the next begin re-adds them
        _open_graph(run, db_path, cameras, pair_matches)
        _sync_keypoints(run.rec, run.db)
        _renew_mapper(run)
        run.timed("verify", t)
        run.report["pairs"] = len(pair_matches)
        before = {v.name for v in run.views if v.status == "registered"}
        _incremental(run, mc.retry_min_silhouette_agreement, defer=False)
        added = [v.name for v in run.views if v.status == "registered" and v.name not in before]
        log_.append({"round": len(log_) + 1, "failed": [run.all[i].name for i in failed], "pairs": len(new),
                     "registered": added, "seconds": round(time.time() - t, 2)})
        if not added:
            break
        _global_refine(run, opts, tri)
        run.checkpoint()


def _write_ply(run: _Run) -> None:
    rec = run.rec
    for iid, img in rec.images.items():
        if not img.has_pose:
            continue
        v = next(v for v in run.all if v.image_id == iid)
        try:
            rec.extract_colors_for_image(iid, str(Path(v.path).parent))
        except Exception as exc:
            log.debug("colours of %s: %s", v.name, exc)
    from .state import atomic_write_bytes

    tmp = run.layout.ply.with_name(".points.tmp.ply")
    rec.export_PLY(str(tmp))
    atomic_write_bytes(run.layout.ply, tmp.read_bytes())
    tmp.unlink(missing_ok=True)


def reconstruct(images: str | Path, prompt: str | Path, out: str | Path, config: ReconstructConfig | None = None,
                *, intrinsics: str | None = None, prompt_intrinsics: str | None = None,
                masks: str | Path | None = None, resume: bool = False, overwrite: bool = False,
                observer=None, progress: bool = False) -> ReconstructResult:
    """Reconstruct the prompted object from a folder of images; writes ``out/`` (see popesfm.sfm.state).

    ``intrinsics`` / ``prompt_intrinsics``: ``"fx,fy,cx,cy"`` (COLMAP pixel convention); without them a
    prior (EXIF, else focal 1.2 * max(w, h)) is used and refined.  ``masks``: a folder of object masks
    (same names as the images) that replaces detection.  Returns the pycolmap model whose poses are
    ``cam_from_world`` with the prompt camera at the identity.
    """
    cfg = config or ReconstructConfig()
    try:
        cfg.check()
    except ValueError as exc:
        raise ReconstructError(f"bad configuration: {exc}", code=2) from None
    from ..models.catalog import check_models

    try:  # before anything is written: a misspelt backend or a missing GPU leaves no output folder behind
        check_models(cfg.models)
    except ValueError as exc:
        raise ReconstructError(str(exc), code=2) from None
    images, prompt = Path(images), Path(prompt)
    try:  # inputs first: a bad input never leaves an output folder behind
        p, views, problems = _views_from_inputs(images, prompt, intrinsics, prompt_intrinsics)
    except (ImageError, ValueError) as exc:
        raise ReconstructError(str(exc), code=2) from None
    if masks is not None and not Path(masks).is_dir():
        raise ReconstructError(f"--masks: not a folder: {masks}", code=2)
    if not views:
        raise ReconstructError(f"none of the {len(problems)} image files in {images} can be read: "
                               + "; ".join(f"{q['name']}: {q['reason']}" for q in problems[:3]), code=2)
    if len(views) < 2:
        skipped = f" ({len(problems)} other file(s) skipped: {problems[0]['reason']})" if problems else ""
        raise ReconstructError(f"need at least 2 views to reconstruct, {images} has 1 usable image{skipped}; "
                               f"for the pose of one view use `popesfm pose --prompt PROMPT --target VIEW`", code=2)
    warnings = _input_warnings(p, views, prompt_intrinsics)
    try:
        claim = claim_output(out, resume, overwrite)
    except OutputFolderError as exc:
        raise ReconstructError(str(exc), code=2) from None
    try:
        claim.start_log()
        log.info("popesfm reconstruct %s --prompt %s --out %s (%d views%s)", images, prompt, out, len(views),
                 ", resumed" if resume else "")
        return _reconstruct_claimed(claim.layout, cfg, p, views, problems, warnings, images, masks, intrinsics,
                                    prompt_intrinsics, resume, observer)
    except DamagedOutputError as exc:
        raise ReconstructError(str(exc), code=2) from None
    except Exception:
        if not isinstance(sys.exc_info()[1], ReconstructError):
            claim.record_failure()
        raise
    finally:
        claim.release()


def _reconstruct_claimed(layout: OutputLayout, cfg: ReconstructConfig, p: View, views: list[View],
                         problems: list[dict], warnings: list[str], images: Path, masks, intrinsics: str | None,
                         prompt_intrinsics: str | None, resume: bool, observer) -> ReconstructResult:
    """:func:`reconstruct` in its claimed (marked, locked) output folder."""
    _check_cache_settings(layout, cache_settings(cfg, masks, intrinsics, prompt_intrinsics,
                                                 input_digests(p, views, masks)), resume)
    for w in warnings:
        log.warning(w)
    prev: dict = read_report(layout.root) if resume and layout.report.is_file() else {}
    if prev.get("finished") and (layout.sparse / "images.bin").is_file():
        # the same inputs and settings, already finished: nothing to redo (the model is not rewritten)
        rec, prev = load_output(layout.root)
        log.info("already finished; nothing to do")
        if observer is not None:
            try:
                observer.on_update(rec, prev)
                observer.on_finish(prev)
            except Exception as exc:
                log.warning("viewer: %s", exc)
        reg = sum(1 for e in prev.get("views", []) if e.get("status") == "registered")
        return ReconstructResult(layout.root, rec, prev, reg, len(views))
    run = _Run(layout, cfg, observer)
    if prev:
        run.report["previous_seconds"] = float(prev.get("totals", {}).get("seconds", 0.0))
        run.report["resumed"] = int(prev.get("resumed", 0))
    run.prompt, run.views, run.all = p, views, [p] + views
    run.report.update({"images_dir": str(images), "unreadable": problems, "warnings": warnings,
                       "config": _config_dict(cfg),
                       "intrinsics": {"views": sorted({v.intrinsics_source for v in views}),
                                      "prompt": p.intrinsics_source}})
    if observer is not None:
        try:
            observer.on_start([v.name for v in views], p.name)
        except Exception as exc:
            log.warning("viewer: %s", exc)
    _detect(run, Path(masks) if masks else None)
    found = [v for v in run.views if v.status == "detected"]
    if not found:  # nothing to reconstruct: say why, per view in report.json
        run.write_report(finished=True)
        reasons = "; ".join(f"{v.name}: {v.reason}" for v in run.views[:3])
        raise ReconstructError(f"the object was not found in any of the {len(run.views)} views ({reasons}"
                               f"{'; ...' if len(run.views) > 3 else ''}); details in {layout.report}")
    pair_matches = _match(run)
    from .database import make_camera

    _centre_prompt_camera(run, pair_matches)
    t = time.time()
    run.stage("verify pairs")
    cameras = {}
    for v in run.all:
        if v.camera_key not in cameras:
            cameras[v.camera_key] = make_camera("PINHOLE" if v.is_prompt else cfg.mapper.camera_model,
                                                v.width, v.height, v.K, len(cameras) + 1)
    db_path = layout.cache / "database.db"
    stats = _open_graph(run, db_path, cameras, pair_matches)
    for (i, j), s in stats.items():
        if i == 0:
            run.all[j].info["prompt_matches"] = [s.num_matches, s.num_inliers]
    run.timed("verify", t)
    import pycolmap

    resumed = False
    if resume and (layout.sparse / "images.bin").is_file():
        rec = read_model(layout.sparse)
        run.rec = rec
        _sync_keypoints(rec, run.db)  # the database may hold more keypoints (retry pairs) than the checkpoint
        _renew_mapper(run)
        for v in run.all:
            if rec.exists_image(v.image_id) and rec.image(v.image_id).has_pose:
                v.status, v.reason = "registered", ""
        # what the checks of the finished part decided: the bootstrap view (never taken out), each view's
        # evictions (at most mapper.max_evictions in the whole run) and registration order
        if "bootstrap" in prev:
            run.report["bootstrap"] = prev["bootstrap"]
            if prev["bootstrap"].get("warning"):
                run.report["warnings"].append(prev["bootstrap"]["warning"])
        before = {e.get("name"): e for e in prev.get("views", []) if isinstance(e, dict)}
        for v in run.views:
            for key in ("evicted", "registration_order"):
                if key in before.get(v.name, {}) and (key == "evicted" or v.status == "registered"):
                    v.info[key] = before[v.name][key]
        resumed = True
        run.report["resumed"] = run.report.get("resumed", 0) + 1
    else:
        t = time.time()
        run.stage("bootstrap")
        ok = _register_initial(run, stats)
        run.timed("bootstrap", t)
        if not ok:
            _finalise_failures(run)
            run.write_report(finished=True)
            raise ReconstructError(run.report["bootstrap"]["reason"])
        _bundle(run, None, "global bundle adjustment")
        run.mapper.filter_points(_mapper_options(run))
        run.checkpoint()
    _incremental(run)
    opts, tri = _mapper_options(run), _tri_options()
    _global_refine(run, opts, tri)
    _retry_failed(run, pair_matches, cameras, db_path)
    _global_refine(run, opts, tri) if run.rec.num_reg_images() > 2 else None
    _polish(run)
    _record_pair_consistency(run)
    _finalise_failures(run)
    run.stage("write")
    _write_ply(run)  # extracts the points' colours first, so the model below carries them too
    write_model_atomic(run.rec, layout.sparse)
    run.stage("done")
    run.write_report(finished=True)
    if observer is not None:
        try:
            observer.on_update(run.rec, run.report)
            observer.on_finish(run.report)
        except Exception as exc:
            log.warning("viewer: %s", exc)
    reg = sum(1 for v in run.views if v.status == "registered")
    t = run.report["totals"]
    log.info("registered %d/%d views + prompt, %d points, %.1f s", reg, len(run.views), t["points"], t["seconds"])
    return ReconstructResult(layout.root, run.rec, run.report, reg, len(run.views))


def _centre_prompt_camera(run: _Run, pair_matches: dict) -> None:
    """Give the prompt a camera COLMAP accepts.  A crop's principal point lies outside the crop when the
    object is off the photo's centre (``cx_crop = (cx - x0) * scale < 0``), and an upscaled crop of a small
    object has a focal length of many crop widths; pycolmap calls such a camera bogus and its triangulator
    skips the image (measured on LM-O: every bootstrap with the prompt ended with 0 points).  Same rays,
    valid camera: the prompt's keypoints are placed on a larger virtual canvas whose centre is the principal
    point (keypoints shifted by the canvas offset, K and size changed to match).  The prompt keeps the
    identity pose; only its camera in the model describes the canvas (``report.json`` -> ``prompt``)."""
    import pycolmap

    p = run.prompt
    K = np.asarray(p.K, float)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    cam = pycolmap.Camera(model="PINHOLE", width=int(p.width), height=int(p.height), params=[fx, fy, cx, cy])
    if not cam.has_bogus_params(0.1, 10.0, 1.0):
        return
    w2 = int(np.ceil(max(2 * max(cx, p.width - cx), fx / 8.0, p.width)))
    h2 = int(np.ceil(max(2 * max(cy, p.height - cy), fy / 8.0, p.height)))
    off = np.array([w2 / 2.0 - cx, h2 / 2.0 - cy])
    from ..types import Matches

    for key, m in list(pair_matches.items()):
        if key[0] == 0:  # the prompt is run.all[0]: pairs (0, j) carry its keypoints as kpts0
            pair_matches[key] = Matches(np.asarray(m.kpts0, float) + off, m.kpts1, m.confidence, m.rotation)
    Kc = K.copy()
    Kc[0, 2], Kc[1, 2] = w2 / 2.0, h2 / 2.0
    run.report["prompt_canvas"] = {"size": [w2, h2], "offset": [round(float(off[0]), 3), round(float(off[1]), 3)],
                                   "reason": "the crop's principal point / focal length make a camera COLMAP "
                                             "rejects; keypoints moved onto a centred canvas (same rays)"}
    p.K, p.width, p.height = Kc, w2, h2


def _record_pair_consistency(run: _Run) -> None:
    """Each registered view's share of verified matches with the other registered views that agree with the
    final model (report: ``pair_consistency`` = [agreeing, of]; a ghost left in shows as a low share)."""
    try:
        support = pair_support(run.rec, load_verified_pairs(run.db), run.cfg.mapper.pair_max_error)
    except Exception as exc:  # a diagnostic: never breaks the run
        log.debug("pair consistency: %s", exc)
        return
    for v in run.all:
        s = support.get(v.image_id)
        if s is not None:
            v.info["pair_consistency"] = [s.agreeing, s.agreeing + s.disagreeing]


def _finalise_failures(run: _Run) -> None:
    for v in run.views:
        if v.status == "registered":
            if run.rec is not None and not run.rec.image(v.image_id).has_pose:  # filtered out later
                v.status, v.reason = "failed", "deregistered after bundle adjustment (too few good points)"
            continue
        if v.status == "failed":
            continue
        if run.mapper is None:
            v.status, v.reason = "failed", "not reconstructed: " + run.report.get("bootstrap", {}).get("reason", "")
        else:
            v.status, v.reason = "failed", v.info.pop("vetoed", "") or _failure_reason(run, v)
            if v.info.get("evicted"):
                n = len(v.info["evicted"])
                v.reason += (f" (registered {n} time{'s' if n > 1 else ''} before and taken out: its verified "
                             f"matches contradicted that pose)")
            if v.info.get("retry_pairs"):
                v.reason += f" (after the retry pass: matched to {v.info['retry_pairs']} more registered views)"


# what the files of cache/ (detections, masks, descriptors, matches, the database's keypoint ids: they follow
# the pair list, so the pair selection too) and the checkpointed model's cameras were computed with: a resume
# with other values would mix the two
_CACHE_MAPPER_KEYS = ("num_neighbors", "sequential_neighbors", "crop_size", "crop_enlarge", "cell_size",
                      "rotation_search", "rotation_gate_inliers", "rotation_gain_ratio", "rotation_gain_margin",
                      "use_background", "blank_std", "camera_model")
_CACHE_MODEL_SKIP = ("device", "weights", "allow_download", "half")  # how a model runs, not what it computes
_DETECTOR_ONLY_MODEL_KEYS = ("segmenter", "encoder_canvas")


def input_digests(prompt: View, views: list[View], masks) -> dict:
    """``{"prompt": digest, "views": {name: digest}}``: a SHA-1 of each input file's bytes (with its mask file's
    when ``masks`` is a folder holding one), so a resume can tell that the images are the same."""
    import hashlib

    def digest(v: View) -> str:
        h = hashlib.sha1()
        mask = None
        if masks is not None:  # the file _detect reads (the prompt's: its file name)
            mask = Path(masks) / Path(v.path).name if v.is_prompt else _user_mask_file(Path(masks), v.name)
        for f in (Path(v.path), mask):
            if f is not None and f.is_file():
                _hash_file(h, f)
        return h.hexdigest()[:16]

    return {"prompt": digest(prompt), "views": {v.name: digest(v) for v in views}}


def _input_differences(old, new) -> list[str]:
    """What changed between two :func:`input_digests` (names of changed, added and removed views)."""
    if not isinstance(old, dict) or not isinstance(new, dict):
        return []
    out = ["the prompt image changed"] if "prompt" in old and "prompt" in new and old["prompt"] != new["prompt"] else []
    a, b = old.get("views"), new.get("views")
    if isinstance(a, dict) and isinstance(b, dict):
        for label, names in (("changed", [k for k in a if k in b and a[k] != b[k]]),
                             ("new", [k for k in b if k not in a]), ("gone", [k for k in a if k not in b])):
            if names:
                names = sorted(names)
                out.append(f"{len(names)} image(s) {label}: {', '.join(names[:3])}{', ...' if len(names) > 3 else ''}")
    return out


def cache_settings(cfg: ReconstructConfig, masks, intrinsics: str | None, prompt_intrinsics: str | None,
                   inputs: dict | None = None) -> dict:
    """The settings the cached results of an output folder depend on (``cache/settings.json``), as JSON reads
    them back; ``inputs`` (:func:`input_digests`): the input files themselves."""
    import json

    c = _config_dict(cfg)
    skip = _CACHE_MODEL_SKIP + (_DETECTOR_ONLY_MODEL_KEYS if masks is not None else ())
    mapper = {k: c["mapper"][k] for k in _CACHE_MAPPER_KEYS}
    if masks is None:
        mapper["max_image_side"] = c["mapper"]["max_image_side"]  # the detector's input size

    def numbers(text: str | None):
        return None if text is None else [round(float(x), 6) for x in str(text).split(",")]

    out = {"models": {k: v for k, v in c["models"].items() if k not in skip},
           "detect": c["detect"] if masks is None else "(--masks given)",
           "mapper": mapper,
           "masks": str(Path(masks).resolve()) if masks is not None else None,
           "intrinsics": numbers(intrinsics), "prompt_intrinsics": numbers(prompt_intrinsics)}
    if inputs is not None:
        out["inputs"] = inputs
    return json.loads(json.dumps(out, default=str))  # tuples as lists, as they read back


def _settings_differences(old: dict, new: dict, prefix: str = "") -> list[str]:
    """``"key old -> new"`` for each setting recorded on both sides that differs (a key only one side has,
    e.g. one a later version added, is not compared)."""
    out = []
    for k in sorted(set(old) & set(new)):
        a, b = old[k], new[k]
        if isinstance(a, dict) and isinstance(b, dict):
            out += _settings_differences(a, b, f"{prefix}{k}.")
        elif a != b:
            show = [x if not isinstance(x, dict) else "(the detector's settings)" for x in (a, b)]
            out.append(f"{prefix}{k} {show[0]!r} -> {show[1]!r}")
    return out


def resume_refusal(layout: OutputLayout, settings: dict) -> str:
    """Why ``layout``'s cache cannot be resumed with ``settings`` (the first differences from the settings it
    was made with, ``cache/settings.json``; that file missing or unreadable), or "" when it can (also when
    nothing is cached yet)."""
    import json

    cached = any(any((layout.cache / d).glob("*.npz")) for d in ("detections", "matches"))
    if not cached:
        return ""
    path = layout.cache / "settings.json"
    if not path.is_file():
        return f"{layout.root} holds cached results but no {path.name} saying what they were made with"
    try:
        old = json.loads(path.read_text())
    except (OSError, ValueError):
        old = None
    if not isinstance(old, dict):
        return f"{path} is damaged, so what its cached results were made with is unknown"
    inputs = _input_differences(old.get("inputs"), settings.get("inputs"))
    others = _settings_differences({k: v for k, v in old.items() if k != "inputs"},
                                   {k: v for k, v in settings.items() if k != "inputs"})
    diff = inputs + others
    if not diff:
        return ""
    what = " and ".join(w for w, d in (("other input images", inputs), ("other settings", others)) if d)
    return (f"{layout.root} was made with {what} ({'; '.join(diff[:3])}{'; ...' if len(diff) > 3 else ''}); "
            f"its cached detections and matches belong to those")


def _check_cache_settings(layout: OutputLayout, settings: dict, resume: bool) -> None:
    """Refuse a ``--resume`` whose settings differ from those the folder's cache was made with (its
    detections and matches would be mixed with new ones, silently); else record them."""
    if resume:
        why = resume_refusal(layout, settings)
        if why:
            raise ReconstructError(f"--resume: {why}: resume with the same inputs and settings, or start again with "
                                   f"--overwrite", code=2)
    atomic_write_json(layout.cache / "settings.json", settings)


def _config_dict(cfg: ReconstructConfig) -> dict:
    out = {}
    for f in dataclasses.fields(cfg):
        val = getattr(cfg, f.name)
        out[f.name] = dataclasses.asdict(val) if dataclasses.is_dataclass(val) else val
    return out
