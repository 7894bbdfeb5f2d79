"""The open-world detector (popesfm.detect) on synthetic scenes with distractors."""
from __future__ import annotations

import numpy as np
import pytest

from popesfm.detect import DetectConfig, Detector, _clusters, _peaks

SCENE_VIEWS, SCENE_SEED = 12, 5  # views 30 deg apart; the prompt half-way between views 0 and 1


def _box_iou(a, b):
    x0, y0 = max(a[0], b[0]), max(a[1], b[1])
    x1, y1 = min(a[2], b[2]), min(a[3], b[3])
    inter = max(0.0, x1 - x0) * max(0.0, y1 - y0)
    u = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / u if u > 0 else 0.0


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    from popesfm.synthetic import SceneConfig, generate_scene, load_gt

    out = tmp_path_factory.getbasetemp() / f"pose_scene_{SCENE_SEED}"
    if not (out / "gt.json").exists():
        generate_scene(out, SceneConfig(views=SCENE_VIEWS, seed=SCENE_SEED), overwrite=True)
    return load_gt(out)


@pytest.fixture(scope="module")
def models():
    from popesfm.pose import PoseConfig, load_models

    cfg = PoseConfig()
    cfg.models.device = "cpu"
    return load_models(cfg)


def _detect(models, gt, views, mode="full"):
    from popesfm.io import load_image

    det = Detector(models, DetectConfig(mode=mode))
    prompt = load_image(gt["prompt"]["path"])
    pc = det.prepare_prompt(prompt, gt["prompt"]["K"], None)
    out = []
    for i in views:
        e = gt["images"][i]
        out.append((e, det.detect(prompt, None, load_image(e["path"]), gt["prompt"]["K"], e["K"], prompt=pc)))
    return out, pc


def test_clusters_and_peaks():
    rng = np.random.default_rng(0)
    a = rng.normal([100, 100], 3, (30, 2))
    b = rng.normal([300, 200], 3, (10, 2))
    noise = rng.uniform(0, 400, (5, 2))
    pts = np.concatenate([a, b, noise])
    c = _clusters(pts, np.ones(len(pts)), radius=15, max_n=2)
    assert len(c) == 2
    assert np.linalg.norm(c[0] - [100, 100]) < 10 and np.linalg.norm(c[1] - [300, 200]) < 10
    heat = np.zeros((20, 30))
    heat[5, 7], heat[15, 20] = 2.0, 1.0
    pk = _peaks(heat, 2)
    assert [(r, c) for r, c, _ in pk] == [(5, 7), (15, 20)]


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason="issue 4 open: the detector retrieves 2 of these 3 synthetic views "
                   "(box IoU 0.98, 0.82, 0.21 on 2026-12-12 and 2026-12-17: in view 2 SAM proposes the box's "
                   "faces separately and the best-verified face wins); target >= 90 %")
def test_detector_finds_target_among_distractors(scene, models):
    """Full method: the chosen box overlaps the GT box (IoU > 0.5) in >= 90 % of the views."""
    views = [0, 1, 2]
    results, pc = _detect(models, scene, views)
    ious = []
    for e, det in results:
        assert det.ok, det.reason
        assert det.crop is not None and det.crop.K is not None and det.crop.image.shape[:2] == (512, 512)
        assert len(det.proposals) >= 2  # distractors are proposed too
        assert all(("global" in p and "criterion" in p) for p in det.proposals)
        assert sum(p["criterion"] is not None for p in det.proposals) <= DetectConfig().top_k
        assert set(det.seconds) >= {"encode", "propose", "retrieve", "rerank", "total"}
        ious.append(_box_iou(det.box, e["box"]))
    assert np.mean(np.array(ious) > 0.5) >= 0.9, ious
    # the prompt's own mask (segmented from a centre box prompt) matches its GT mask
    from popesfm.synthetic import load_mask

    gm = load_mask(scene["prompt"])
    import cv2

    m = cv2.resize(pc.mask.astype(np.uint8), gm.shape[::-1], interpolation=cv2.INTER_NEAREST) > 0
    assert (m & gm).sum() / (m | gm).sum() > 0.7


@pytest.mark.slow
def test_ablation_modes(scene, models):
    for mode in ("global-only", "whole-image"):
        results, _ = _detect(models, scene, [1], mode=mode)
        (e, det), = results
        assert det.ok, det.reason
        assert det.box is not None
        assert det.matches is not None and len(det.matches) > 0
        if mode == "global-only":
            assert all(p["criterion"] is None for p in det.proposals)


def test_no_proposals_is_a_status(models):
    from popesfm.io import load_image  # noqa: F401  (models fixture loads the segmenter)

    det = Detector(models, DetectConfig())
    rng = np.random.default_rng(1)
    prompt = rng.integers(0, 255, (120, 100, 3), dtype=np.uint8)
    flat = np.full((240, 320, 3), 128, np.uint8)
    res = det.detect(prompt, None, flat)
    assert not res.ok
    assert res.reason


def test_bad_mode():
    with pytest.raises(ValueError):
        Detector(object(), DetectConfig(mode="nope"))


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason="issue 4 open: 9 of 12 views retrieved on 2026-12-17 (view 2: a face of "
                   "the box wins; views 8, 9 see the object from the side the prompt does not show and the GT "
                   "proposal ranks 6th by colour, outside the re-ranked candidates; measured with top-5); target >= 90 %")
def test_detector_all_views(scene, models):
    results, _ = _detect(models, scene, range(SCENE_VIEWS))
    ious = [_box_iou(det.box, e["box"]) if det.ok else 0.0 for e, det in results]
    assert np.mean(np.array(ious) > 0.5) >= 0.9, ious
