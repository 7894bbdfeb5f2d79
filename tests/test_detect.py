"""The open-world detector (popesfm.detect) on synthetic scenes with distractors."""

from __future__ import annotations

import numpy as np
import pytest

from popesfm.detect import DetectConfig, Detector
from popesfm.detect.guides import clusters, colour_peaks, peaks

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
    c = clusters(pts, np.ones(len(pts)), radius=15, max_n=2)
    assert len(c) == 2
    assert np.linalg.norm(c[0] - [100, 100]) < 10 and np.linalg.norm(c[1] - [300, 200]) < 10
    heat = np.zeros((20, 30))
    heat[5, 7], heat[15, 20] = 2.0, 1.0
    pk = peaks(heat, 2)
    assert [(r, c) for r, c, _ in pk] == [(5, 7), (15, 20)]


@pytest.mark.slow
@pytest.mark.xfail(
    strict=True,
    reason="issue 4 open: the detector retrieves 2 of these 3 synthetic views "
    "(box IoU 0.98, 0.82, 0.21 on 2026-12-12 and 2026-12-17: in view 2 SAM proposes the box's "
    "faces separately and the best-verified face wins); target >= 90 %",
)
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
        ((e, det),) = results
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
@pytest.mark.xfail(
    strict=True,
    reason="issue 4 open: 9 of 12 views retrieved on 2026-12-17 (view 2: a face of "
    "the box wins; views 8, 9 see the object from the side the prompt does not show and the GT "
    "proposal ranks 6th by colour, outside the re-ranked candidates; measured with top-5); target >= 90 %",
)
def test_detector_all_views(scene, models):
    results, _ = _detect(models, scene, range(SCENE_VIEWS))
    ious = [_box_iou(det.box, e["box"]) if det.ok else 0.0 for e, det in results]
    assert np.mean(np.array(ious) > 0.5) >= 0.9, ious


# ---------------------------------------------------------------------------------- the subject prior
def _disc(shape, centre, radius):
    yy, xx = np.mgrid[: shape[0], : shape[1]]
    return (xx - centre[0]) ** 2 + (yy - centre[1]) ** 2 <= radius**2


def test_subject_score_prefers_the_whole_central_object():
    from popesfm.detect.subject import subject_score

    shape = (240, 320)
    whole = _disc(shape, (160, 120), 60)  # the object, in the middle of the photo
    face = whole & (np.mgrid[:240, :320][1] < 160)  # one half of it
    ground = np.zeros(shape, bool)
    ground[150:, :] = True  # larger than the object, but off-centre
    distractor = _disc(shape, (40, 40), 35)
    scores = {
        k: subject_score(m)
        for k, m in {"whole": whole, "face": face, "ground": ground, "distractor": distractor}.items()
    }
    assert max(scores, key=scores.get) == "whole", scores
    assert subject_score(np.zeros(shape, bool)) == 0.0


class _StubSegmenter:
    """``propose`` returns the given proposals; ``segment`` (the box prompt of the union candidate) returns
    ``union`` (None: an empty mask)."""

    def __init__(self, proposals, union=None):
        self.proposals, self.union, self.boxes = proposals, union, []

    def set_image(self, image):
        pass

    def propose(self, image, points=None):
        return list(self.proposals)

    def segment(self, image, points=None, labels=None, box=None, multimask=True):
        from popesfm.crop import mask_box
        from popesfm.types import Proposal

        self.boxes.append(np.asarray(box, float))
        m = self.union if self.union is not None else np.zeros(image.shape[:2], bool)
        return Proposal(mask=m, box=mask_box(m) if m.any() else np.zeros(4), score=0.9)


class _StubDescriptor:
    """Cosine with the prompt per region: ``sims`` maps masks (compared by value) to it."""

    def __init__(self, sims):
        self.sims = sims  # [(mask, cosine)]

    def embed(self, images, masks=None):
        return np.array([[1.0, 0.0]] * len(images), np.float32)

    def embed_regions(self, image, masks, boxes):
        out = []
        for m in masks:
            s = next(c for ref, c in self.sims if np.array_equal(ref, m))
            out.append([s, np.sqrt(max(0.0, 1 - s * s))])
        return np.array(out, np.float32)


class _CountingMatcher:
    name = "xfeat"

    def __init__(self):
        self.calls = 0

    def match(self, a, b, ma=None, mb=None):
        from popesfm.types import Matches

        self.calls += 1
        pts = np.array([[10.0, 10.0], [20.0, 30.0], [40.0, 15.0]])
        return Matches(pts, pts, np.ones(3))


def test_subject_selection_picks_among_the_retrievals_top_k_without_matching():
    from types import SimpleNamespace

    from popesfm.crop import mask_box
    from popesfm.types import Proposal

    shape = (240, 320)
    whole = _disc(shape, (160, 120), 60)
    face = whole & (np.mgrid[:240, :320][1] < 160)
    ground = np.zeros(shape, bool)
    ground[150:, :] = True
    big_unlike = _disc(shape, (160, 120), 100)  # most "subject-like", but the retrieval ranks it last
    masks = [face, ground, whole, big_unlike]
    props = [Proposal(mask=m, box=mask_box(m), score=0.9) for m in masks]
    matcher = _CountingMatcher()
    models = SimpleNamespace(
        segmenter=_StubSegmenter(props),
        descriptor=_StubDescriptor(list(zip(masks, [0.9, 0.85, 0.8, 0.1]))),
        matcher=matcher,
    )
    rng = np.random.default_rng(0)
    prompt = rng.integers(0, 255, (100, 100, 3), dtype=np.uint8)
    target = rng.integers(0, 255, shape + (3,), dtype=np.uint8)
    det = Detector(models, DetectConfig(select="subject", proposals="grid"))
    pc = det.prepare_prompt(prompt, None, np.ones((100, 100), bool))
    res = det.detect(prompt, None, target, prompt=pc, matches=False)
    assert res.ok and res.chosen == 2, [p.get("subject") for p in res.proposals]  # the whole object, not the face
    assert res.matches is None and matcher.calls == 0
    assert res.proposals[3].get("subject") is None  # outside the top 3: never considered
    assert res.score == pytest.approx(0.8, abs=1e-5)  # its global cosine
    # the pose task asks for the winner's matches: one matching call, no re-rank
    res = det.detect(prompt, None, target, prompt=pc)
    assert res.chosen == 2 and matcher.calls == 1 and len(res.matches) == 3
    # the paper's re-rank matches each of the top 3
    matcher.calls = 0
    Detector(models, DetectConfig(select="rerank", proposals="grid", refine_mask=False)).detect(
        prompt, None, target, prompt=pc
    )
    assert matcher.calls == 3


def test_bad_select_is_a_one_line_error():
    from popesfm.config import apply_overrides
    from popesfm.sfm.config import ReconstructConfig

    cfg = ReconstructConfig()
    assert cfg.detect.select == "subject"  # the reconstruction's default (photos of the object)
    with pytest.raises(ValueError, match="unknown select 'best'"):
        apply_overrides(cfg, ["detect.select=best"])
    with pytest.raises(ValueError):
        Detector(object(), DetectConfig(select="nope"))


def test_the_ground_around_the_object_is_not_the_subject():
    from popesfm.detect.subject import choose_subject

    shape = (240, 320)
    obj = _disc(shape, (170, 130), 40)
    ground = ~_disc(shape, (170, 130), 44)  # everything but the object (and a rim): large and centred
    ground[:20] = False  # the sky: the ground does not reach the top border
    k, scores, surrounds = choose_subject([ground, obj])
    assert scores[0] > scores[1]  # by area and centrality alone the ground would win
    assert surrounds == [True, False] and k == 1
    k, _, surrounds = choose_subject([ground.astype(np.uint8) * 255, obj.astype(np.uint8)])  # any mask dtype
    assert surrounds == [True, False] and k == 1
    # two objects side by side: neither surrounds the other
    a, b = _disc(shape, (100, 120), 50), _disc(shape, (230, 120), 30)
    k, _, surrounds = choose_subject([b, a])
    assert surrounds == [False, False] and k == 1


@pytest.mark.slow
def test_subject_choice_finds_the_object_in_every_view(scene):
    """The reconstruction's detector (its models, ``select="subject"``) on the 12 views the re-rank gets 9 of:
    the chosen box overlaps the GT box (IoU > 0.5) in >= 90 % of them (12 of 12 on 2026-12-17)."""
    from popesfm.io import load_image
    from popesfm.pose import load_models
    from popesfm.sfm.config import ReconstructConfig

    cfg = ReconstructConfig()
    cfg.models.device = "cpu"
    det = Detector(load_models(cfg.models), cfg.detect)
    prompt = load_image(scene["prompt"]["path"])
    pc = det.prepare_prompt(prompt, scene["prompt"]["K"], None)
    ious = []
    for e in scene["images"]:
        d = det.detect(prompt, None, load_image(e["path"]), scene["prompt"]["K"], e["K"], prompt=pc, matches=False)
        assert d.ok and d.matches is None and "rerank" not in d.seconds
        ious.append(_box_iou(d.box, e["box"]))
    assert np.mean(np.array(ious) > 0.5) >= 0.9, np.round(ious, 2)


def test_an_object_of_parts_is_chosen_whole_when_it_resembles_the_prompt():
    """``subject_union``: SAM's mask for the box around the top 3 joins the candidates only when it looks at
    least as much like the prompt as the subject pick does."""
    from types import SimpleNamespace

    from popesfm.crop import mask_box
    from popesfm.types import Proposal

    shape = (240, 320)
    yy, xx = np.mgrid[:240, :320]
    part_a = (abs(xx - 130) < 30) & (abs(yy - 120) < 50)  # an object made of two parts side by side
    part_b = (abs(xx - 195) < 30) & (abs(yy - 120) < 50)
    whole = (abs(xx - 162) < 64) & (abs(yy - 120) < 52)
    far = _disc(shape, (290, 30), 20)
    masks = [part_a, part_b, far]
    props = [Proposal(mask=m, box=mask_box(m), score=0.9) for m in masks]
    rng = np.random.default_rng(0)
    prompt = rng.integers(0, 255, (100, 100, 3), dtype=np.uint8)
    target = rng.integers(0, 255, shape + (3,), dtype=np.uint8)
    # part_b is the retrieval's top 1, part_a (more central) the subject pick: the union must resemble the
    # prompt at least as much as the pick (0.85), not as the top 1 (0.9)
    for union_sim, expect_whole in ((0.87, True), (0.5, False)):
        seg = _StubSegmenter(props, union=whole)
        models = SimpleNamespace(
            segmenter=seg,
            matcher=_CountingMatcher(),
            descriptor=_StubDescriptor(list(zip(masks, [0.85, 0.9, 0.7])) + [(whole, union_sim)]),
        )
        det = Detector(models, DetectConfig(select="subject", proposals="grid"))
        pc = det.prepare_prompt(prompt, None, np.ones((100, 100), bool))
        res = det.detect(prompt, None, target, prompt=pc, matches=False)
        # the box prompt spans the three candidates
        assert np.allclose(seg.boxes[-1], [101, 10, 311, 170], atol=1), seg.boxes[-1]
        if expect_whole:
            assert res.chosen == 3 and np.array_equal(res.mask, whole) and res.proposals[3]["union_of"] == [1, 0, 2]
            assert res.score == pytest.approx(0.87, abs=1e-5)
        else:  # less prompt-like than the pick: not a candidate, not even listed
            assert res.chosen == 0 and len(res.proposals) == 3
    # no union candidate when the config says so
    seg = _StubSegmenter(props, union=whole)
    models.segmenter = seg
    Detector(models, DetectConfig(select="subject", proposals="grid", subject_union=False)).detect(
        prompt, None, target, prompt=pc, matches=False
    )
    assert seg.boxes == []


def test_a_pose_from_a_proposal_that_was_not_matched_is_a_one_line_error():
    from popesfm.detect import Detection
    from popesfm.pose import pose_from_detection

    det = Detection(
        "ok",
        proposals=[
            {"box": [0, 0, 10, 10], "global": 0.9, "criterion": None},
            {"box": [5, 5, 20, 20], "global": 0.8, "criterion": None, "subject": 1.0},
        ],
        chosen=1,
    )
    with pytest.raises(ValueError, match="proposal 0 was not matched to the prompt"):
        pose_from_detection(det, np.eye(3), np.eye(3), candidate=0)


def test_spread_colour_peaks_reach_a_small_region_beside_a_large_one():
    """The colour guide's maxima sit where the back-projection is densest: on a large region of one prompt
    colour (lego's base plate) all of them, so SAM gets no point on the object's other colour unless the
    peaks are also spread (``detect.guide_colour_spread``)."""

    t = np.full((400, 400, 3), 255, np.uint8)
    t[250:370, 30:150] = (200, 180, 120)  # the plate colour, a large region
    t[40:70, 320:350] = (230, 190, 30)  # the other colour, small and far away
    p = np.full((100, 100, 3), 255, np.uint8)
    p[:, :94] = (200, 180, 120)  # the prompt's colours in the target's proportions: equal likelihood ratios
    p[:, 94:] = (230, 190, 30)

    def in_small(pk):
        return int(((pk[:, 0] > 310) & (pk[:, 0] < 360) & (pk[:, 1] > 30) & (pk[:, 1] < 80)).sum())

    near = colour_peaks(p, None, t, 8)
    spread = colour_peaks(p, None, t, 8, spread=True)
    assert len(near) == 8 and in_small(near) == 0
    assert in_small(spread) >= 1 and len(spread) > 8
    assert {tuple(q) for q in near} <= {tuple(q) for q in spread}  # the near peaks are kept
