"""Promptable two-view pose (POPE): ``estimate_pose(prompt, target, K_prompt, K_target) -> PoseResult``.

Pose convention: the result's ``(R, t)`` maps prompt-camera coordinates to target-camera coordinates,
``X_target = R @ X_prompt + t`` (OpenCV camera axes).  ``t`` has unit norm (two views fix no scale), is the
zero vector when the rotation-only model was chosen (no observable baseline), and is metric (in the unit
of ``object_size``) when ``PoseConfig.object_size`` is given (:func:`popesfm.geometry.twoview.scale_from_box`).
Keypoints, boxes and K follow the COLMAP pixel convention.

Pipeline: :class:`popesfm.detect.Detector` finds the object in the target (proposals -> crops -> global
retrieval -> re-rank by confident matches), then :func:`popesfm.geometry.twoview.relative_pose` estimates
the relative pose from the winning crop's matches in the crops' pixels with the crops' K (the prompt
resized to ``detect.prompt_size``, the target crop of ``detect.crop_size``); the matches are reported in
each image's own pixels (the prompt as given, the full target).  Whatever goes wrong (unreadable image, bad
K, no proposal, too few matches or inliers) gives ``status="failed"`` and a one-line ``reason``; nothing raises except a
missing model weight (:class:`popesfm.models.weights.MissingWeightsError`, raised by :func:`load_models`).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .config import ModelConfig
from .detect import DetectConfig, Detection, DetectionError, Detector
from .geometry.twoview import TwoViewConfig, relative_pose, scale_from_box
from .models.loading import Models
from .models.loading import load_models as _load_models
from .types import Matches, PoseResult

__all__ = [
    "PoseConfig",
    "load_models",
    "estimate_pose",
    "estimate_pose_batch",
    "run_pairs_file",
    "read_pairs",
    "save_visualisation",
    "pose_from_detection",
    "default_K",
    "DEFAULT_MATCHER",
]

# Matcher of the pose task: XFeat* (semi-dense) was the most accurate offline matcher on the LM-O pairs and
# among the fastest on a CPU (pipelines/lmo.py; docs/benchmarks.md, "Two-view pose on LINEMOD-Occluded").
DEFAULT_MATCHER = "xfeat-star"
DEFAULT_DESCRIPTOR = "color"


def _default_models() -> ModelConfig:
    return ModelConfig(matcher=DEFAULT_MATCHER, descriptor=DEFAULT_DESCRIPTOR)


# Calibrated failure of the pose task (pipelines/lmo.py on an LM-O pair draw disjoint from the benchmark's;
# docs/benchmarks.md): a pose is claimed only with >= 25 inliers and a rotation that moves by <= 5 deg
# (median) when 20 % of the matches are left out; otherwise "failed" with the reason.
POSE_TWOVIEW: dict[str, Any] = dict(min_inliers=25, bootstrap=6, bootstrap_fraction=0.8, max_rot_spread_deg=5.0)


@dataclass
class PoseConfig:
    """Everything :func:`estimate_pose` uses (``--set models.matcher=sift``, ``--set twoview.min_inliers=30``, ...)."""

    models: ModelConfig = field(default_factory=_default_models)
    # top-5 re-rank for the pose task: on LM-O (pipelines/lmo_detector.py) the inlier criterion picks the
    # right crop in 0.65 of the pairs with 5 vs 0.56 with the paper's 3; the reconstruction does not
    # re-rank (it chooses the photo's subject among the top 3: docs/benchmarks.md, "Choosing the object
    # among the proposals")
    detect: DetectConfig = field(default_factory=lambda: DetectConfig(top_k=5))
    twoview: TwoViewConfig = field(default_factory=lambda: TwoViewConfig(**POSE_TWOVIEW))
    object_size: float | None = None  # the object's largest 3-D extent: gives a metric t (same unit)


def load_models(config: PoseConfig | ModelConfig | None = None, eager: bool = True) -> Models:
    """The segmenter, descriptor and matcher of ``config`` (:func:`popesfm.models.loading.load_models`); without
    a config, the pose task's (:data:`DEFAULT_MATCHER`, :data:`DEFAULT_DESCRIPTOR`).

    ``eager`` (default) builds all three now; ``eager=False`` builds each on first use.  Raises
    :class:`popesfm.models.weights.MissingWeightsError` (one-line message) when a weight is missing.
    """
    if isinstance(config, PoseConfig):
        mc = config.models
    else:
        mc = config if config is not None else _default_models()
    return _load_models(mc, eager)


# ------------------------------------------------------------------------------------------ inputs
def _load(image: Any, which: str) -> tuple[np.ndarray, str | None]:
    """(RGB uint8 array, path or None); raises ValueError with a one-line message."""
    from .io import ImageError, load_image

    if isinstance(image, (str, Path)):
        try:
            return load_image(image), str(image)
        except ImageError as exc:
            raise ValueError(f"{which}: {exc}") from None
    arr = np.asarray(image)
    if arr.ndim == 2:
        arr = np.repeat(arr[..., None], 3, axis=2)
    if arr.ndim != 3 or arr.shape[2] not in (3, 4) or min(arr.shape[:2]) < 8:
        raise ValueError(f"{which}: expected an (H, W, 3) RGB image, got an array of shape {arr.shape}")
    arr = arr[..., :3]
    if arr.dtype != np.uint8:
        arr = np.clip(arr, 0, 255).astype(np.uint8)
    return np.ascontiguousarray(arr), None


def _check_K(K: Any, which: str, shape: tuple[int, int]) -> np.ndarray:
    try:
        K = np.asarray(K, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{which}: K must be a 3x3 matrix of numbers") from None
    if K.shape == (4,):  # fx, fy, cx, cy
        K = np.array([[K[0], 0, K[2]], [0, K[1], K[3]], [0, 0, 1.0]])
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise ValueError(f"{which}: K must be a finite 3x3 matrix (got shape {K.shape})")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or abs(K[2, 2] - 1) > 1e-6 or np.any(K[2, :2] != 0):
        raise ValueError(f"{which}: K must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0")
    return K


def default_K(image_shape: tuple[int, ...], path: str | None = None) -> tuple[np.ndarray, str]:
    """The documented intrinsics prior: EXIF focal when present, else 1.2 * max(w, h); centred principal
    point.  Returns (K, source)."""
    from .io import intrinsics_prior

    h, w = image_shape[:2]
    intr = intrinsics_prior(path, w, h)
    return intr.K, intr.source


def _failed(reason: str, seconds: dict[str, float] | None = None, **kw: Any) -> PoseResult:
    return PoseResult(status="failed", reason=reason, seconds=dict(seconds or {}), **kw)


# ------------------------------------------------------------------------------------------ main
def estimate_pose(
    prompt: Any,
    target: Any,
    K_prompt: Any = None,
    K_target: Any = None,
    config: PoseConfig | None = None,
    models: Models | None = None,
    prompt_mask: np.ndarray | None = None,
    detector: Detector | None = None,
) -> PoseResult:
    """Relative pose of the target camera w.r.t. the prompt camera: ``X_target = R @ X_prompt + t``.

    ``prompt`` / ``target``: image paths or (H, W, 3) uint8 RGB arrays; the prompt is a tight view of the
    object, the target any view that contains it.  ``K_prompt`` / ``K_target``: 3x3 intrinsics in the
    COLMAP pixel convention (or ``(fx, fy, cx, cy)``); ``None`` uses :func:`default_K` and adds a warning
    to ``reason``.  ``prompt_mask``: optional (H, W) bool object mask of the prompt.  ``models``: from
    :func:`load_models` (loaded here when None; pass them to reuse across calls).

    Returns a :class:`popesfm.types.PoseResult` with R, t, the chosen box and mask in the target, every
    proposal's global score and criterion, the matches (prompt / target pixels) and inliers, per-stage
    seconds, and ``status`` "ok" or "failed" with a reason.
    """
    cfg = config or PoseConfig()
    seconds: dict[str, float] = {}
    t_all = time.perf_counter()
    warnings: list[str] = []
    try:
        t0 = time.perf_counter()
        p_img, p_path = _load(prompt, "prompt")
        t_img, t_path = _load(target, "target")
        seconds["load"] = time.perf_counter() - t0
        if K_prompt is None:
            K_prompt, src = default_K(p_img.shape, p_path)
            warnings.append(f"prompt K from {src}")
        if K_target is None:
            K_target, src = default_K(t_img.shape, t_path)
            warnings.append(f"target K from {src}")
        Kp = _check_K(K_prompt, "prompt", p_img.shape[:2])
        Kt = _check_K(K_target, "target", t_img.shape[:2])
        ph, pw = p_img.shape[:2]
        th, tw = t_img.shape[:2]
        if ph * pw > th * tw and ph >= th and pw >= tw:
            raise ValueError(
                f"the prompt ({pw}x{ph}) is larger than the target ({tw}x{th}); the prompt must be "
                "a tight view of the object, the target the scene"
            )
        if prompt_mask is not None:
            prompt_mask = np.asarray(prompt_mask, bool)
            if prompt_mask.shape != (ph, pw):
                raise ValueError(f"prompt mask has shape {prompt_mask.shape}, the prompt image {(ph, pw)}")
            if not prompt_mask.any():
                raise ValueError("the prompt mask is empty")
    except ValueError as exc:
        seconds["total"] = time.perf_counter() - t_all
        return _failed(str(exc), seconds)

    if detector is None:
        models = models or load_models(cfg)
        detector = Detector(models, cfg.detect)
    try:
        det = detector.detect(p_img, prompt_mask, t_img, K_prompt=Kp, K_target=Kt)
    except DetectionError as exc:
        seconds["total"] = time.perf_counter() - t_all
        return _failed(str(exc), seconds)
    return _finish(det, Kp, Kt, cfg, seconds, t_all, warnings)


def pose_from_detection(
    det: Detection,
    K_prompt: np.ndarray,
    K_target: np.ndarray,
    config: PoseConfig | None = None,
    candidate: int | None = None,
) -> PoseResult:
    """The pose (``X_target = R @ X_prompt + t``) from a :class:`~popesfm.detect.Detection`: from its winner,
    or from the re-ranked proposal ``candidate`` (an index of ``det.candidates``; e.g. the global top-1 for
    the global-only ablation without detecting twice)."""
    import copy

    if candidate is not None and candidate != det.chosen:
        if candidate not in det.candidates:
            raise ValueError(
                f"proposal {candidate} was not matched to the prompt (matched: "
                f"{sorted(det.candidates) or 'none'}); only re-ranked proposals have a pose"
            )
        crop, m = det.candidates[candidate]
        det = copy.copy(det)
        det.crop, det.matches, det.chosen = crop, m, candidate
        det.box = np.asarray(det.proposals[candidate]["box"], np.float64)
        det.mask = None  # the full-image mask of a non-winning proposal is not kept
        crit = det.proposals[candidate]["criterion"]
        det.score = float(crit if crit is not None else det.proposals[candidate]["global"])
        det.status, det.reason = "ok", ""
    return _finish(
        det,
        np.asarray(K_prompt, np.float64),
        np.asarray(K_target, np.float64),
        config or PoseConfig(),
        {},
        time.perf_counter(),
        [],
    )


def _finish(
    det: Detection,
    Kp: np.ndarray,
    Kt: np.ndarray,
    cfg: PoseConfig,
    seconds: dict[str, float],
    t_all: float,
    warnings: list[str],
) -> PoseResult:
    seconds.update({k: v for k, v in det.seconds.items() if k != "total"})
    res = PoseResult(status="failed", box=det.box, mask=det.mask, score=float(det.score), proposals=det.proposals)
    warn = "; ".join(warnings)

    def out(status: str, reason: str) -> PoseResult:
        seconds["total"] = time.perf_counter() - t_all
        res.status = status
        res.reason = "; ".join(r for r in (reason, warn) if r)
        res.seconds = seconds
        return res

    if not det.ok:
        return out("failed", det.reason)
    assert det.prompt_crop is not None and det.crop is not None  # an ok detection has both
    m = det.matches if det.matches is not None else Matches.empty()
    # The pose is estimated in the matching crops' pixels with the crops' K (a crop does not change the
    # camera's pose): both sides then have similar scales and ``twoview.max_error_px`` means crop pixels.
    Kp_c = det.prompt_crop.K if det.prompt_crop.K is not None else Kp
    Kt_c = det.crop.K if det.crop.K is not None else Kt
    t0 = time.perf_counter()
    tv = relative_pose(m.kpts0, m.kpts1, Kp_c, Kt_c, cfg.twoview)
    # matches reported in each image's own pixels: the prompt as given, the full target
    res.matches = Matches(det.prompt_crop.to_full(m.kpts0), det.crop.to_full(m.kpts1), m.confidence)
    res.num_matches = len(m)
    seconds["pose"] = time.perf_counter() - t0
    res.inliers = tv.inlier_mask
    res.num_inliers = tv.num_inliers
    res.model = tv.model
    res.R, res.t = tv.R, tv.t
    if tv.R is not None and tv.t is not None and cfg.object_size is not None and det.box is not None:
        pbox = _prompt_box(det.prompt_crop)
        if pbox is not None:
            try:
                tm, _info = scale_from_box(tv.R, tv.t, Kp, pbox, Kt, det.box, object_size=cfg.object_size)
                res.t, res.metric = tm, True
            except ValueError:
                pass
    return out(tv.status, tv.reason)


def _prompt_box(pc) -> np.ndarray | None:
    """The prompt object's box in the prompt image's own pixels (None without a mask or for an empty one)."""
    from .crop import mask_box

    if pc.mask is None:
        return None
    b = mask_box(pc.mask)
    if b is None:
        return None
    return pc.to_full(b.reshape(2, 2)).ravel()


# ------------------------------------------------------------------------------------------ batch
def read_pairs(path: str | Path) -> list[dict[str, Any]]:
    """Read a PAIRS.json: ``{"pairs": [{"id", "prompt", "prompt_K": 3x3, "target", "target_K": 3x3}]}``.

    Image paths are resolved relative to the file's folder (absolute paths are kept); ``prompt_K`` /
    ``target_K`` may be omitted (the intrinsics prior is used), ``prompt_mask`` (a mask image path) and
    ``object_size`` are optional.  Raises ValueError (one line) on a malformed file.
    """
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise ValueError(f"pairs file not found: {path}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"pairs file {path} is not valid JSON: {exc}") from None
    pairs = data.get("pairs") if isinstance(data, dict) else None
    if not isinstance(pairs, list):
        raise ValueError(f'pairs file {path} must be an object with a list "pairs"')
    out = []
    for i, p in enumerate(pairs):
        if not isinstance(p, dict) or "prompt" not in p or "target" not in p:
            raise ValueError(f'pair {i} of {path} needs at least "prompt" and "target"')
        q = dict(p)
        q.setdefault("id", str(i))
        for key in ("prompt", "target", "prompt_mask"):
            if q.get(key) is not None:
                v = Path(str(q[key])).expanduser()
                q[key] = str(v if v.is_absolute() else path.parent / v)
        out.append(q)
    return out


def _result_row(pair_id: Any, res: PoseResult) -> dict[str, Any]:
    return {
        "id": pair_id,
        "status": res.status,
        "reason": res.reason,
        "R": None if res.R is None else np.asarray(res.R).tolist(),
        "t": None if res.t is None else np.asarray(res.t).ravel().tolist(),
        "box": None if res.box is None else [float(v) for v in res.box],
        "score": float(res.score),
        "num_matches": int(res.num_matches),
        "num_inliers": int(res.num_inliers),
        "model": res.model,
        "metric": bool(res.metric),
        "seconds": {k: round(float(v), 4) for k, v in res.seconds.items()},
    }


def estimate_pose_batch(
    pairs: Sequence[dict[str, Any]],
    config: PoseConfig | None = None,
    models: Models | None = None,
    progress: bool | Callable[[int, int], None] = True,
) -> list[PoseResult]:
    """:func:`estimate_pose` over pairs (dicts with prompt, target, prompt_K, target_K, optional
    prompt_mask, object_size), loading the models once.  A pair that fails is a failed result with its
    reason; the batch never stops on one pair.  ``progress``: a rich progress bar on stderr (True; removed
    when the batch ends), none (False) or a callback ``f(done, total)``."""
    cfg = config or PoseConfig()
    models = models or load_models(cfg)
    detector = Detector(models, cfg.detect)
    results: list[PoseResult] = []
    bar = None
    if progress is True:
        from .progress import CountBar

        bar = CountBar(len(pairs), "pose", unit="pairs")
    try:
        for i, p in enumerate(pairs):
            results.append(_batch_pair(p, cfg, models, detector))
            if bar is not None:
                bar.update()
            elif callable(progress):
                progress(i + 1, len(pairs))
    finally:
        if bar is not None:
            bar.close()
    return results


def _batch_pair(p: dict[str, Any], cfg: PoseConfig, models: Models, detector: Detector) -> PoseResult:
    """One pair of :func:`estimate_pose_batch`: a failed result for anything but a missing weight."""
    pc = cfg
    if p.get("object_size") is not None:
        import copy

        pc = copy.copy(cfg)
        pc.object_size = float(p["object_size"])
    mask = None
    if p.get("prompt_mask"):
        from .io import ImageError, load_mask

        try:
            mask = load_mask(p["prompt_mask"])
        except ImageError as exc:
            return _failed(f"prompt_mask: {exc}")
    try:
        return estimate_pose(
            p["prompt"],
            p["target"],
            p.get("prompt_K"),
            p.get("target_K"),
            config=pc,
            models=models,
            prompt_mask=mask,
            detector=detector,
        )
    except Exception as exc:  # one bad pair never stops the batch
        from .models.weights import MissingWeightsError

        if isinstance(exc, MissingWeightsError):
            raise
        return _failed(f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}")


def run_pairs_file(
    pairs_json: str | Path,
    out_json: str | Path,
    config: PoseConfig | None = None,
    models: Models | None = None,
    progress: bool = True,
) -> list[dict[str, Any]]:
    """Read PAIRS.json, estimate every pair, write RESULTS.json (same order); returns the result rows.

    RESULTS.json: ``{"results": [{"id", "status": "ok"|"failed", "reason", "R": 3x3, "t": 3,
    "box": [x0, y0, x1, y1], "score", "num_inliers", "seconds", ...}]}``.
    """
    pairs = read_pairs(pairs_json)
    results = estimate_pose_batch(pairs, config, models, progress)
    rows = [_result_row(p["id"], r) for p, r in zip(pairs, results)]
    out = Path(out_json)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text(json.dumps({"results": rows}, indent=1))
    tmp.replace(out)
    return rows


# ------------------------------------------------------------------------------------------ pictures
def save_visualisation(
    res: PoseResult, prompt: np.ndarray, target: np.ndarray, out_dir: str | Path, stem: str = "pose"
) -> list[Path]:
    """Write ``STEM_proposals.png`` (every proposal box, retrieval rank and criterion; the chosen one
    thick), ``STEM_mask.png`` (the retrieved mask over the target) and ``STEM_matches.png`` (prompt |
    target with the matches: inliers green, outliers red).  Returns the paths written."""
    import cv2

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    tgt = cv2.cvtColor(np.ascontiguousarray(target), cv2.COLOR_RGB2BGR)
    vis = tgt.copy()
    # retrieval rank over the segmenter's proposals (the subject choice's union candidate is not one of them)
    order = sorted(
        (i for i in range(len(res.proposals)) if "union_of" not in res.proposals[i]),
        key=lambda i: -res.proposals[i]["global"],
    )
    order += [i for i in range(len(res.proposals)) if "union_of" in res.proposals[i]]
    for rank, i in enumerate(order):
        p = res.proposals[i]
        b = np.round(p["box"]).astype(int)
        chosen = res.box is not None and np.allclose(p["box"], res.box)
        candidate = p["criterion"] is not None or "subject" in p
        col = (0, 255, 0) if chosen else ((0, 200, 255) if candidate else (180, 180, 180))
        cv2.rectangle(vis, tuple(b[:2]), tuple(b[2:] - 1), col, 3 if chosen else 1)
        label = ("union" if "union_of" in p else f"#{rank + 1}") + f" g{p['global']:.2f}"
        label += f" c{p['criterion']:.2f}" if p["criterion"] is not None else ""
        label += f" s{p['subject']:.2f}" if "subject" in p else ""
        cv2.putText(
            vis, label, (int(b[0]), max(10, int(b[1]) - 3)), cv2.FONT_HERSHEY_SIMPLEX, 0.35, col, 1, cv2.LINE_AA
        )
    path = out_dir / f"{stem}_proposals.png"
    cv2.imwrite(str(path), vis)
    written.append(path)
    if res.mask is not None:
        ov = tgt.copy()
        ov[res.mask] = (0.5 * ov[res.mask] + 0.5 * np.array([0, 255, 0])).astype(np.uint8)
        path = out_dir / f"{stem}_mask.png"
        cv2.imwrite(str(path), ov)
        written.append(path)
    pr = cv2.cvtColor(np.ascontiguousarray(prompt), cv2.COLOR_RGB2BGR)
    s = tgt.shape[0] / pr.shape[0]
    pr_r = cv2.resize(pr, (max(1, int(round(pr.shape[1] * s))), tgt.shape[0]))
    canvas = np.concatenate([pr_r, tgt], axis=1)
    if res.matches is not None and len(res.matches):
        inl = res.inliers if res.inliers is not None else np.zeros(len(res.matches), bool)
        for (a, b), ok in zip(zip(res.matches.kpts0, res.matches.kpts1), inl):
            pa = (int(a[0] * s), int(a[1] * s))
            pb = (int(b[0] + pr_r.shape[1]), int(b[1]))
            cv2.line(canvas, pa, pb, (0, 220, 0) if ok else (0, 0, 255), 1, cv2.LINE_AA)
    txt = f"{res.status} {res.model} inliers {res.num_inliers}/{res.num_matches}"
    cv2.putText(canvas, txt, (5, 15), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    path = out_dir / f"{stem}_matches.png"
    cv2.imwrite(str(path), canvas)
    written.append(path)
    return written
