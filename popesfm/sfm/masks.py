"""Detection stage: per view, the object's mask and box, from the user's mask files (``--masks``) or the
detector (POPE's segment -> retrieve -> choose, :class:`popesfm.detect.Detector`); cached per view in
``cache/detections/``, the masks written to ``OUT/masks/``.  Blank frames are failed here; views larger
than ``mapper.max_image_side`` reach the detector downscaled, their masks scaled back to the original pixels.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from ..crop import mask_box
from ..io import ImageError, load_image, load_mask, save_mask
from .run import ReconstructError, RunState
from .state import read_cached_npz
from .views import View


def detect_objects(run: RunState, masks_dir: Path | None) -> None:
    """Per view: the object's mask and box (user masks when given, else the detector), cached; sets each
    view's ``status`` to "detected" (``box``, ``mask_path``) or "failed" (``reason``)."""
    det_cache = run.layout.cache / "detections"
    det_cache.mkdir(parents=True, exist_ok=True)
    prompt = run.prompt
    prompt_img, prompt_alpha = load_image(prompt.path, with_alpha=True)
    prompt_mask = prompt_alpha
    if masks_dir is not None and (Path(masks_dir) / (Path(prompt.path).name)).exists():
        prompt_mask = load_mask(Path(masks_dir) / Path(prompt.path).name)
    prompt_crop = None
    need_detector = masks_dir is None and any(read_cached_npz(det_cache / f"{v.name}.npz") is None for v in run.views)
    cached_prompt_mask = run.layout.mask_path(prompt.name)
    if prompt_mask is None and cached_prompt_mask.is_file():
        prompt_mask = load_mask(cached_prompt_mask)  # segmented in an earlier (interrupted) run
        if prompt_mask.shape != prompt_img.shape[:2]:
            prompt_mask = None
    if prompt_mask is None and need_detector:
        import cv2

        # the detector segments the prompt (a tight view of the object) once; reused for every view
        prompt_crop = run.model("detector").prepare_prompt(prompt_img, prompt.K, None)
        prompt_mask = (
            cv2.resize(
                prompt_crop.mask.astype(np.uint8), (prompt.width, prompt.height), interpolation=cv2.INTER_NEAREST
            )
            > 0
        )
    elif need_detector:
        prompt_crop = run.model("detector").prepare_prompt(prompt_img, prompt.K, prompt_mask)
    if prompt_mask is None:
        prompt_mask = np.ones(prompt_img.shape[:2], bool)
    save_mask(run.layout.mask_path(prompt.name), prompt_mask)
    prompt.mask_path = run.layout.mask_path(prompt.name)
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
            v.status, v.reason = (
                "failed",
                (f"image is {image.shape[1]}x{image.shape[0]}, its header said {v.width}x{v.height}"),
            )
            continue
        blank = blank_reason(image, run.cfg.mapper.blank_std)
        if blank:
            v.status, v.reason = "failed", blank
            v.info["detection"] = {"score": 0.0, "reason": blank}
            run.write_report()
            continue
        found, score, reason, mask = False, 0.0, "", None
        if masks_dir is not None:
            mp = user_mask_file(Path(masks_dir), v.name)
            if mp is None:
                reason = f"no mask for {v.name} in {masks_dir}"
            else:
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
            small, K_small, scale = downscaled(image, v.K, run.cfg.mapper.max_image_side)
            det = run.model("detector").detect(
                prompt_img, prompt_mask, small, K_prompt=prompt.K, K_target=K_small, prompt=prompt_crop, matches=False
            )
            del small
            score = float(getattr(det, "score", 0.0))
            if det.ok:
                found, mask = True, det.mask
                if scale != 1.0:  # back to the original pixels
                    import cv2

                    mask = (
                        cv2.resize(
                            np.asarray(mask, np.uint8) * 255, (v.width, v.height), interpolation=cv2.INTER_LINEAR
                        )
                        > 127
                    )
                    v.info["detected_at"] = [int(round(v.width * scale)), int(round(v.height * scale))]
            else:
                reason = det.reason or "object not found"
        if found:
            assert mask is not None  # found: a user mask or the detector's
            save_mask(mpath, mask)
            v.box, v.mask_path, v.status = mask_box(mask), mpath, "detected"
        else:
            v.status, v.reason = "failed", reason
        np.savez(
            cache_file.with_name(cache_file.name + ".tmp.npz"),
            found=found,
            score=score,
            reason=reason,
            box=v.box if v.box is not None else np.zeros(4),
        )
        cache_file.with_name(cache_file.name + ".tmp.npz").replace(cache_file)
        v.info["detection"] = {"score": round(score, 4), "reason": reason}
        v.info.setdefault("seconds", {})["detect"] = round(time.time() - t, 3)
        run.stage("detect", v.name, image=image, mask=mask)
        run.timed("detect", t)
        run.write_report()


def user_mask_file(masks_dir: Path, name: str) -> Path | None:
    """A view's mask in the ``--masks`` folder: NAME, NAME's stem + .png or NAME + .png (None: none)."""
    cand = [masks_dir / name, masks_dir / (Path(name).stem + ".png"), masks_dir / (name + ".png")]
    return next((c for c in cand if c.is_file()), None)


def blank_reason(image: np.ndarray, min_std: float) -> str:
    """Why ``image`` cannot be used (an all-black / all-white / one-colour frame), or ""."""
    step = max(1, int(np.sqrt(image.shape[0] * image.shape[1] / 250_000)))  # ~250k pixels are enough
    grey = image[::step, ::step].astype(np.float32).mean(axis=2)
    if float(grey.std()) >= min_std:
        return ""
    m = float(grey.mean())
    kind = "all black" if m < 16 else "all white" if m > 239 else f"a single colour (mean grey {m:.0f})"
    return f"blank frame: {kind}, nothing to match"


def downscaled(image: np.ndarray, K: np.ndarray, max_side: int) -> tuple[np.ndarray, np.ndarray, float]:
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


def require_detections(run: RunState) -> list[View]:
    """The views the object was found in; with none, the report is finished and a :class:`ReconstructError`
    says why (per view in report.json)."""
    found = [v for v in run.views if v.status == "detected"]
    if not found:  # nothing to reconstruct: say why, per view in report.json
        run.write_report(finished=True)
        reasons = "; ".join(f"{v.name}: {v.reason}" for v in run.views[:3])
        raise ReconstructError(
            f"the object was not found in any of the {len(run.views)} views ({reasons}"
            f"{'; ...' if len(run.views) > 3 else ''}); details in {run.layout.report}"
        )
    return found
