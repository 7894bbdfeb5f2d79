"""The open-world detector of POPE: find the prompted object in a target image.

Steps of :meth:`Detector.detect` (every constant is in :class:`DetectConfig`):

1. **Prompt**: the prompt image is resized so its longer side is ``prompt_size``; its object mask is the
   user's, or MobileSAM's answer to a centre box prompt (the prompt is a tight crop of the object).
2. **Proposals** (``mode="full"`` / ``"global-only"``): SAM masks of the target.  The paper runs SAM's
   automatic grid (25-107 s per frame on 2 CPU cores with MobileSAM); here the grid is replaced by point
   prompts where the object is likely to be (``proposals="guided"``): peaks of the back-projection of the
   prompt's colour histogram onto the target (the likelihood ratio of each hue/saturation bin between the
   prompt's object pixels and the whole target), clusters of the prompt's matches against the whole target
   frame (with the prompt shrunk to ``guide_prompt_size`` so that its scale is near the object's in a
   full frame), optionally peaks of the similarity between the prompt's SAM features and the target's,
   plus an optional coarse grid (``grid_points``).  ``proposals="grid"`` is the automatic grid.  Recall of
   each guide against the grid on LM-O: docs/benchmarks.md.  The guides are in :mod:`popesfm.detect.guides`.
3. **Crops**: each proposal box enlarged by ``crop_enlarge`` (30 %), made square, resized to ``crop_size``
   (512) with the crop's intrinsics (:func:`popesfm.crop.make_crop`).
4. **Global retrieval**: cosine similarity of the prompt's global descriptor with each proposal's; the
   ``top_k`` (3) best go on.
5. **Hierarchical re-rank**: the prompt is matched against each of the top-K crops; the paper's criterion
   is the fraction of the matches whose confidence is at least ``sigma`` (here the denominator is at least
   ``criterion_min_matches``, so two lucky matches do not score 1.0); the best criterion wins.  The
   criterion is chosen per matcher (see below).  ``mode="global-only"`` skips this step (top-1 of the
   retrieval, the paper's ablation row).  ``select="subject"`` (the reconstruction's default) replaces
   the re-rank by a prior of photos taken of one object (:mod:`popesfm.detect.subject`): among the top-K, the
   proposal with the largest area per distance of its centroid from the image centre (``subject_score``),
   unless it surrounds another candidate (the ground around the object; ``choose_subject``); SAM's mask for
   the box around the top-K joins the candidates when it resembles the prompt at least as much as that pick
   (``subject_union``: an object made of parts that SAM proposes one by one).  On views that show a
   side of the object the prompt does not, the re-rank has nothing to match and picks by noise, and where
   it has, it prefers the one face that matches over the whole object (measured in docs/benchmarks.md,
   "Choosing the object among the proposals"); the pose task keeps the paper's re-rank.

``mode="whole-image"`` skips detection entirely: the prompt is matched against the whole target (the
paper's "LoFTR" baseline row); the returned box is the extent of the matched target keypoints.

Coordinates: boxes, masks and keypoints are in each image's own pixels (COLMAP convention).  The crops
carry their intrinsics (``Crop.K``), so the matches of the chosen crop give the relative pose directly
(a crop does not change the camera's pose).

``criterion`` and ``sigma`` per matcher (:data:`CRITERION`, :data:`SIGMA`): each backend's confidence has
its own scale (see :mod:`popesfm.models.matchers`).  LoFTR's fraction at 0.9 is the paper's; for XFeat* (the
default) the fraction was not discriminative and the re-rank counts geometrically verified matches
(``criterion="inliers"``: fundamental-matrix inliers), see the comment at :data:`CRITERION` and
docs/benchmarks.md; the other backends keep the paper's fraction with sigma 0.8 (sift 0.3), not calibrated.

After the re-rank the winner's mask may be grown (``refine_mask``): SAM prompted with the winner's
confident matches, adopted only when the new mask contains the old one and verifies at least as well.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from ..crop import make_crop
from ..types import Crop, Matches, Proposal
from .config import CRITERION, SIGMA, DetectConfig, DetectionError
from .guides import clusters, colour_peaks, peaks
from .subject import choose_subject

__all__ = ["Detection", "Detector"]


@dataclass
class Detection:
    """Result of :meth:`Detector.detect`.

    ``box`` / ``mask`` are the chosen object in the target image (pixels, COLMAP convention); ``crop`` is
    the target crop around it (with its K) and ``prompt_crop`` the resized prompt (with its K when the
    prompt's K was given); ``matches`` are prompt-crop <-> target-crop matches of the winner (each in its
    crop's pixels).  ``proposals`` holds, per proposal, ``box``, ``score`` (segmenter), ``global`` (cosine)
    and ``criterion`` (None when not re-ranked; ``subject`` and ``surrounds`` with ``select="subject"``,
    whose union candidate, when it was a candidate, is the last entry with ``union_of``); ``chosen`` indexes it
    (-1: none); ``score`` is the winner's criterion (its global cosine with ``select="subject"`` or
    ``mode="global-only"``).  ``status`` is "ok" or
    "failed" with a ``reason``; ``seconds`` per stage.  ``candidates`` maps each re-ranked (or, for
    global-only and subject, the chosen; none with ``matches=False``) proposal index to its (crop, matches),
    for diagnostics and ablations.
    """

    status: str
    reason: str = ""
    box: np.ndarray | None = None
    mask: np.ndarray | None = None
    crop: Crop | None = None
    prompt_crop: Crop | None = None
    matches: Matches | None = None
    proposals: list[dict[str, Any]] = field(default_factory=list)
    chosen: int = -1
    score: float = 0.0
    seconds: dict[str, float] = field(default_factory=dict)
    candidates: dict[int, tuple[Crop, Matches]] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.status == "ok"


def _dilate(mask: np.ndarray, px: int) -> np.ndarray:
    if px <= 0:
        return mask
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * px + 1, 2 * px + 1))
    return cv2.dilate(mask.astype(np.uint8), k) > 0


def _f_inliers(m: Matches, error_px: float) -> int:
    """Matches consistent with one fundamental matrix (MAGSAC++, seeded); 0 for fewer than 8 matches."""
    from ..models.verify import fundamental_inliers

    return fundamental_inliers(m.kpts0, m.kpts1, error_px)


class Detector:
    """POPE's open-world detector, holding the models (loaded once, reused for every call).

    ``models`` is a :class:`popesfm.models.loading.Models` (segmenter, descriptor, matcher) or anything with those
    three attributes; ``matcher_name`` picks ``sigma`` when ``config.sigma`` is None.
    """

    def __init__(self, models: Any, config: DetectConfig | None = None):
        self.models = models
        self.config = config or DetectConfig()
        self.config.check()

    @property
    def sigma(self) -> float:
        if self.config.sigma is not None:
            return float(self.config.sigma)
        name = getattr(self.models.matcher, "name", "")
        return SIGMA.get(name, 0.8)

    @property
    def criterion(self) -> str:
        if self.config.criterion != "auto":
            return self.config.criterion
        return CRITERION.get(getattr(self.models.matcher, "name", ""), "fraction")

    def criterion_value(self, m: Matches) -> float:
        """Re-rank criterion of one crop's matches: "fraction" = share of matches with confidence >= sigma
        (denominator at least ``criterion_min_matches``), "count" = their number, "sum" = the sum of their
        confidences, "inliers" = the number of matches consistent with one fundamental matrix (MAGSAC++,
        ``verify_error_px``; geometric verification, independent of the confidences' scale)."""
        if self.criterion == "inliers":
            return float(_f_inliers(m, self.config.verify_error_px))
        keep = m.confidence >= self.sigma
        n_conf = float(keep.sum())
        if self.criterion == "count":
            return n_conf
        if self.criterion == "sum":
            return float(m.confidence[keep].sum())
        if self.criterion == "fraction":
            return n_conf / max(len(m), self.config.criterion_min_matches)
        raise ValueError(f"unknown criterion {self.criterion!r} (fraction | count | sum | inliers | auto)")

    # ------------------------------------------------------------------------------------------ prompt
    def prepare_prompt(
        self, prompt_image: np.ndarray, K_prompt: np.ndarray | None, prompt_mask: np.ndarray | None = None
    ) -> Crop:
        """The prompt resized to ``prompt_size`` (longer side) with its K and object mask."""
        cfg = self.config
        h, w = prompt_image.shape[:2]
        if prompt_mask is not None and np.asarray(prompt_mask).shape != (h, w):
            raise DetectionError(f"prompt mask has shape {np.asarray(prompt_mask).shape}, prompt image {(h, w)}")
        pc = make_crop(
            prompt_image,
            np.array([0.0, 0.0, w, h]),
            K=K_prompt,
            size=cfg.prompt_size,
            mask=None if prompt_mask is None else np.asarray(prompt_mask, bool),
            square=False,
        )
        if pc.mask is None:
            if cfg.prompt_mask == "segment":
                ph, pw = pc.image.shape[:2]
                inset = 0.03
                box = np.array([pw * inset, ph * inset, pw * (1 - inset), ph * (1 - inset)])
                prop = self.models.segmenter.segment(pc.image, points=np.array([[pw / 2, ph / 2]]), box=box)
                frac = prop.mask.mean()
                pc.mask = prop.mask if 0.02 <= frac <= 0.97 else np.ones((ph, pw), bool)
            elif cfg.prompt_mask == "full":
                pc.mask = np.ones(pc.image.shape[:2], bool)
            else:
                raise ValueError(f"unknown prompt_mask {cfg.prompt_mask!r} (segment | full)")
        return pc

    def prompt_embedding(self, pc: Crop) -> np.ndarray:
        return np.asarray(self.models.descriptor.embed([pc.image], masks=[pc.mask]), np.float32)[0]

    # ------------------------------------------------------------------------------------------ steps
    def _match(self, pc: Crop, image: np.ndarray, mask: np.ndarray | None) -> Matches:
        cfg = self.config
        m0 = m1 = None
        if cfg.mask_matching:
            d0 = int(round(cfg.mask_dilate * max(pc.image.shape[:2])))
            m0 = _dilate(pc.mask, d0) if pc.mask is not None else None
            if mask is not None:
                m1 = _dilate(mask, int(round(cfg.mask_dilate * max(image.shape[:2]))))
        return self.models.matcher.match(pc.image, image, m0, m1)

    def _guide_points(self, pc: Crop, target: np.ndarray, seconds: dict[str, float]) -> np.ndarray:
        cfg = self.config
        h, w = target.shape[:2]
        pts = []
        if cfg.guide_colour:
            t0 = time.perf_counter()
            pts.append(colour_peaks(pc.image, pc.mask, target, cfg.max_guided, spread=cfg.guide_colour_spread))
            seconds["guide_colour"] = time.perf_counter() - t0
        if cfg.guide_matches:
            t0 = time.perf_counter()
            small = make_crop(
                pc.image,
                np.array([0.0, 0.0, pc.image.shape[1], pc.image.shape[0]]),
                size=cfg.guide_prompt_size,
                mask=pc.mask,
                square=False,
            )
            m = self._guide_matcher().match(small.image, target, small.mask, None)
            seconds["guide_match"] = time.perf_counter() - t0
            if len(m):
                pts.append(clusters(m.kpts1, m.confidence, cfg.cluster_radius * max(h, w), cfg.max_guided))
        if cfg.guide_features:
            t0 = time.perf_counter()
            pts.append(self._feature_peaks(pc, target, cfg.max_guided))
            seconds["guide_features"] = time.perf_counter() - t0
        if cfg.grid_points > 0:
            g = (np.arange(cfg.grid_points) + 0.5) / cfg.grid_points
            xs, ys = np.meshgrid(g * w, g * h)
            pts.append(np.stack([xs.ravel(), ys.ravel()], 1))
        return np.concatenate(pts) if pts else np.zeros((0, 2))

    def _guide_matcher(self):
        """The pose matcher, but accepting small images as they are (the shrunk prompt is not upscaled)."""
        if getattr(self, "_gm", None) is None:
            from ..models.matchers import build_matcher

            mm = self.models.matcher
            name = getattr(mm, "name", None)
            mcfg = getattr(self.models, "config", None)
            try:
                self._gm = build_matcher(name, mcfg, min_size=min(64, self.config.guide_prompt_size))
            except (TypeError, ValueError):
                self._gm = mm
        return self._gm

    def _feature_peaks(self, pc: Crop, target: np.ndarray, max_n: int) -> np.ndarray:
        """Peaks of the similarity between the prompt's SAM features (inside its mask) and the target's."""
        seg = self.models.segmenter
        fp = seg.image_features(pc.image)  # (C, hp, wp)
        hp, wp = fp.shape[1:]
        cm = (
            cv2.resize(pc.mask.astype(np.uint8), (wp, hp), interpolation=cv2.INTER_AREA) > 0
            if pc.mask is not None
            else np.ones((hp, wp), bool)
        )
        if not cm.any():
            cm[:] = True
        P = fp[:, cm].T
        P /= np.linalg.norm(P, axis=1, keepdims=True) + 1e-8
        ft = seg.image_features(target)
        st = seg.feature_stride(target.shape)
        C, ht, wt = ft.shape
        T = ft.reshape(C, -1).T
        T = T / (np.linalg.norm(T, axis=1, keepdims=True) + 1e-8)
        sim = T @ P.T  # (cells, prompt cells)
        k = min(5, sim.shape[1])
        score = np.sort(sim, axis=1)[:, -k:].mean(1).reshape(ht, wt)
        score = cv2.blur(score.astype(np.float32), (3, 3))
        best = peaks(score, max_n)
        return np.array([[(c + 0.5) * st, (r + 0.5) * st] for r, c, _ in best]).reshape(-1, 2)

    def _proposals(self, pc: Crop, target: np.ndarray, seconds: dict[str, float]) -> list[Proposal]:
        cfg = self.config
        seg = self.models.segmenter
        t0 = time.perf_counter()
        seg.set_image(target)
        seconds["encode"] = time.perf_counter() - t0
        if cfg.proposals == "grid":
            t0 = time.perf_counter()
            props = seg.propose(target)
        else:
            pts = self._guide_points(pc, target, seconds)
            t0 = time.perf_counter()
            props = seg.propose(target, points=pts) if len(pts) else []
        seconds["propose"] = time.perf_counter() - t0
        props = sorted(props, key=lambda p: -p.score)[: cfg.max_proposals]
        return props

    def _refine(self, prompt: Crop, target: np.ndarray, K_target, prop: Proposal, crop: Crop, m: Matches, sig: float):
        """Grow the winner's mask to the whole object: SAM prompted with the winner's confident matches.

        SAM often proposes one part of an object (a face of a box, one colour of a two-colour object); the
        matches of the winner mark where the prompted object is.  Adopted when the new mask contains the
        old one (>= 80 % of it), is at most ``refine_max_growth`` times larger, and its crop's criterion is
        not lower.  Returns (box, mask, crop, matches, criterion) or None.
        """
        cfg = self.config
        conf = m.confidence >= sig
        sel: np.ndarray = conf if conf.sum() >= 8 else np.argsort(-m.confidence)[: min(len(m), 32)]
        pts = crop.to_full(m.kpts1[sel])
        if len(pts) < 4:
            return None
        old_area = max(float(prop.mask.sum()), 1.0)
        bw, bh = prop.box[2] - prop.box[0], prop.box[3] - prop.box[1]
        seeds = clusters(pts, np.ones(len(pts)), 0.15 * max(bw, bh), 6)
        if len(seeds) < 2:
            return None
        new = self.models.segmenter.segment(target, points=seeds, multimask=False)
        area = float(new.mask.sum())
        if area <= old_area * 1.05 or area > cfg.refine_max_growth * old_area:
            return None
        if (new.mask & prop.mask).sum() < 0.8 * old_area:
            return None
        c = make_crop(
            target, new.box, K=K_target, size=cfg.crop_size, mask=new.mask, enlarge=cfg.crop_enlarge, square=True
        )
        m2 = self._match(prompt, c.image, c.mask)
        crit_old = self.criterion_value(m)
        crit = self.criterion_value(m2)
        if crit < crit_old or len(m2) < len(m):
            return None
        return new.box.copy(), new.mask, c, m2, crit

    def _union_candidate(self, target: np.ndarray, cands: list[Proposal], q: np.ndarray):
        """SAM's mask for the box around ``cands`` and its global cosine with the prompt embedding ``q``, or
        None when SAM returns nothing (``DetectConfig.subject_union``)."""
        boxes = np.array([c.box for c in cands], np.float64)
        box = np.array([boxes[:, 0].min(), boxes[:, 1].min(), boxes[:, 2].max(), boxes[:, 3].max()])
        prop = self.models.segmenter.segment(target, box=box, multimask=False)
        if not prop.mask.any():
            return None
        g = float(np.asarray(self.models.descriptor.embed_regions(target, [prop.mask], [prop.box]), np.float32)[0] @ q)
        return prop, g

    # ------------------------------------------------------------------------------------------ main
    def detect(
        self,
        prompt_image: np.ndarray,
        prompt_mask: np.ndarray | None,
        target_image: np.ndarray,
        K_prompt: np.ndarray | None = None,
        K_target: np.ndarray | None = None,
        prompt: Crop | None = None,
        matches: bool = True,
    ) -> Detection:
        """Find the prompted object in ``target_image``.

        ``prompt_image`` (H, W, 3) uint8 RGB: a tight view of the object; ``prompt_mask``: its (H, W) bool
        object mask or None (then segmented, see ``DetectConfig.prompt_mask``).  ``K_prompt`` /
        ``K_target``: 3x3 intrinsics (COLMAP convention), carried to the crops (may be None).  ``prompt``:
        an already prepared prompt (:meth:`prepare_prompt`), reused across targets.  ``matches=False``:
        with ``select="subject"`` the winner is not matched to the prompt (``Detection.matches`` is None;
        the reconstruction matches the views itself).
        """
        cfg = self.config
        seconds: dict[str, float] = {}
        t_all = time.perf_counter()
        if prompt is None:
            t0 = time.perf_counter()
            prompt = self.prepare_prompt(prompt_image, K_prompt, prompt_mask)
            seconds["prompt"] = time.perf_counter() - t0
        H, W = target_image.shape[:2]

        if cfg.mode == "whole-image":
            t0 = time.perf_counter()
            m = self._match(prompt, target_image, None)
            seconds["match"] = time.perf_counter() - t0
            full_crop = make_crop(target_image, np.array([0.0, 0.0, W, H]), K=K_target, size=None, square=False)
            box = None
            if len(m) >= 4:
                lo = np.percentile(m.kpts1, 5, axis=0)
                hi = np.percentile(m.kpts1, 95, axis=0)
                box = np.array([lo[0], lo[1], hi[0], hi[1]])
            seconds["total"] = time.perf_counter() - t_all
            return Detection(
                "ok" if len(m) else "failed",
                "" if len(m) else "no matches between prompt and target",
                box=box,
                crop=full_crop,
                prompt_crop=prompt,
                matches=m,
                seconds=seconds,
                score=float(len(m)),
            )

        props = self._proposals(prompt, target_image, seconds)
        if not props:
            seconds["total"] = time.perf_counter() - t_all
            return Detection("failed", "no object proposals in the target image", prompt_crop=prompt, seconds=seconds)

        t0 = time.perf_counter()
        q = self.prompt_embedding(prompt)
        emb = np.asarray(
            self.models.descriptor.embed_regions(target_image, [p.mask for p in props], [p.box for p in props]),
            np.float32,
        )
        glob = emb @ q
        seconds["retrieve"] = time.perf_counter() - t0
        rows: list[dict[str, Any]] = [
            {
                "box": [float(v) for v in p.box],
                "score": float(p.score),
                "global": float(g),
                "criterion": None,
                "num_matches": None,
            }
            for p, g in zip(props, glob)
        ]
        crops: dict[int, Crop] = {}

        def crop(i: int) -> Crop:
            if i not in crops:
                crops[i] = make_crop(
                    target_image,
                    props[i].box,
                    K=K_target,
                    size=cfg.crop_size,
                    mask=props[i].mask,
                    enlarge=cfg.crop_enlarge,
                    square=True,
                )
            return crops[i]

        order = np.argsort(-glob)

        t0 = time.perf_counter()
        sig = self.sigma
        cands: dict[int, tuple[Crop, Matches]] = {}
        subject = cfg.mode == "full" and cfg.select == "subject"
        if subject:
            top = [int(i) for i in order[: max(1, cfg.top_k)]]
            k, subj, surrounds = choose_subject([props[i].mask for i in top], cfg.subject_eps)
            if cfg.subject_union and len(top) > 1:
                union = self._union_candidate(target_image, [props[i] for i in top], q)
                if union is not None and union[1] >= glob[top[k]]:
                    k2, subj2, sur2 = choose_subject([props[i].mask for i in top] + [union[0].mask], cfg.subject_eps)
                    props.append(union[0])
                    rows.append(
                        {
                            "box": [float(v) for v in union[0].box],
                            "score": float(union[0].score),
                            "global": float(union[1]),
                            "criterion": None,
                            "num_matches": None,
                            "union_of": top,
                        }
                    )
                    glob = np.append(glob, np.float32(union[1]))
                    top, k, subj, surrounds = top + [len(props) - 1], k2, subj2, sur2
            for i, sc, sr in zip(top, subj, surrounds):
                rows[i]["subject"] = sc
                rows[i]["surrounds"] = sr
            best = top[k]
            best_crit = float(glob[best])
            best_m = None
            if matches:  # the pose task needs the winner's matches; the reconstruction matches views itself
                best_m = self._match(prompt, crop(best).image, crop(best).mask)
                cands[best] = (crop(best), best_m)
                rows[best]["num_matches"] = len(best_m)
        elif cfg.mode == "global-only":
            best = int(order[0])
            best_m = self._match(prompt, crop(best).image, crop(best).mask)
            cands[best] = (crop(best), best_m)
            rows[best]["num_matches"] = len(best_m)
            best_crit = float(glob[best])
        else:
            best, best_crit, best_m = -1, -1.0, None
            for i in order[: max(1, cfg.top_k)]:
                i = int(i)
                m = self._match(prompt, crop(i).image, crop(i).mask)
                cands[i] = (crop(i), m)
                crit = self.criterion_value(m)
                rows[i]["criterion"] = crit
                rows[i]["num_matches"] = len(m)
                if crit > best_crit:
                    best, best_crit, best_m = i, crit, m
        seconds["select" if subject else "rerank"] = time.perf_counter() - t0
        box, mask, wcrop = props[best].box.copy(), props[best].mask, crop(best)
        if cfg.refine_mask and best_m is not None and not subject:
            t0 = time.perf_counter()
            ref = self._refine(prompt, target_image, K_target, props[best], wcrop, best_m, sig)
            if ref is not None:
                box, mask, wcrop, best_m, crit = ref
                rows[best]["refined_box"] = [float(v) for v in box]
                rows[best]["refined_criterion"] = crit
            seconds["refine"] = time.perf_counter() - t0
        seconds["total"] = time.perf_counter() - t_all
        det = Detection(
            "ok",
            "",
            box=box,
            mask=mask,
            crop=wcrop,
            prompt_crop=prompt,
            matches=best_m,
            proposals=rows,
            chosen=best,
            score=best_crit,
            seconds=seconds,
            candidates=cands,
        )
        if cfg.mode == "full" and cfg.select == "rerank" and best_crit < cfg.min_criterion:
            det.status = "failed"
            det.reason = (
                f"no proposal resembles the prompt: best re-rank criterion {best_crit:.2f} < {cfg.min_criterion:g}"
            )
        return det
