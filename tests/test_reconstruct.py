"""End-to-end incremental reconstruction on a small synthetic scene with exact ground truth.

Fast tests use the GT masks (``--masks``) and the SIFT matcher so they exercise the mapper itself (pairs,
quantised tracks, POPE bootstrap, PnP, GTSAM BA, checkpoints, resume) in well under a minute; the default
models and the detector run in the ``slow`` test.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

from popesfm.eval.reconstruction import evaluate_poses, poses_of
from popesfm.sfm.config import ReconstructConfig
from popesfm.sfm.pipeline import reconstruct
from popesfm.sfm.run import ReconstructError
from popesfm.sfm.state import load_output
from popesfm.synthetic import SceneConfig, generate_scene, load_gt


def _kstr(K) -> str:
    K = np.asarray(K, float)
    return f"{K[0, 0]},{K[1, 1]},{K[0, 2]},{K[1, 2]}"


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("scene")
    generate_scene(root, SceneConfig(views=10, seed=1, elevation_deg=(25, 40)))
    gt = load_gt(root)
    masks = root / "masks"
    masks.mkdir()
    for im in gt["images"]:
        shutil.copy(root / im["mask"], masks / im["name"])
    # a view without the object (the ground and distractors seen upside down), with an empty mask
    import cv2

    bgr = cv2.imread(str(root / "images" / "000.png"))
    cv2.imwrite(str(root / "images" / "999.png"), np.ascontiguousarray(bgr[::-1, ::-1]))
    cv2.imwrite(str(masks / "999.png"), np.zeros(bgr.shape[:2], np.uint8))
    return root, gt


def _fast_config() -> ReconstructConfig:
    cfg = ReconstructConfig()  # default models (the detector is replaced by the GT masks)
    cfg.mapper.num_neighbors = 3
    cfg.mapper.crop_size = 512
    return cfg


def _gt_poses(gt):
    return {im["name"]: (np.asarray(im["R"]), np.asarray(im["t"])) for im in gt["images"]}


def _run(scene, out, cfg=None, **kw):
    root, gt = scene
    return reconstruct(
        root / "images",
        root / "prompt.png",
        out,
        cfg or _fast_config(),
        intrinsics=_kstr(gt["images"][0]["K"]),
        prompt_intrinsics=_kstr(gt["prompt"]["K"]),
        masks=root / "masks",
        **kw,
    )


@pytest.fixture(scope="module")
def full_run(scene, tmp_path_factory):
    out = tmp_path_factory.mktemp("out") / "run"
    return _run(scene, out)


def test_all_views_registered_accurately(scene, full_run):
    _, gt = scene
    res = full_run
    assert res.num_registered == len(gt["images"])
    ev = evaluate_poses(poses_of(res.reconstruction), _gt_poses(gt))
    assert ev["registered"] == len(gt["images"])
    assert ev["rot_err_aligned_max"] < 2.0, ev["rot_err_aligned"]
    assert ev["RRA@5"] >= 0.95


def test_outputs_and_report(scene, full_run):
    _, gt = scene
    out = full_run.out_dir
    rec, report = load_output(out)
    names = {im.name for im in rec.images.values() if im.has_pose}
    assert {im["name"] for im in gt["images"]} <= names
    assert report["prompt"]["name"] in names
    prompt_img = next(im for im in rec.images.values() if im.name == report["prompt"]["name"])
    T = prompt_img.cam_from_world()
    assert np.allclose(T.rotation.matrix(), np.eye(3), atol=1e-9) and np.allclose(T.translation, 0, atol=1e-9)
    assert report["finished"] is True
    assert report["totals"]["registered"] == len(gt["images"])
    assert all(v["status"] == "registered" for v in report["views"] if v["name"] != "999.png")
    assert (out / "points.ply").stat().st_size > 1000
    assert len(list((out / "masks").glob("*.png"))) == len(gt["images"]) + 1
    # semi-dense tracks span more than two views
    assert report["totals"]["mean_track_length"] > 2.0
    assert report["totals"]["mean_reprojection_error"] < 1.5
    # bundle adjustment lowered the reprojection error
    bas = report["bundle"]
    assert bas and all(b["final_rmse"] <= b["initial_rmse"] + 1e-9 for b in bas)
    assert any(b["final_rmse"] < b["initial_rmse"] for b in bas)
    # the final polish: every observation of the written model within mapper.final_max_reproj_error
    polish = report["polish"]
    assert polish["max_reproj_error"] == ReconstructConfig().mapper.final_max_reproj_error > 0
    assert 0 < polish["observations_after"] <= polish["observations_before"]
    assert rec.compute_num_observations() == polish["observations_after"]

    def error(p, el) -> float:
        img = rec.image(el.image_id)
        return float(np.linalg.norm(img.project_point(p.xyz) - img.points2D[el.point2D_idx].xy))

    worst = max(error(p, el) for p in rec.points3D.values() for el in p.track.elements)
    assert worst <= polish["max_reproj_error"] + 1e-6
    # the bootstrap's rotation is well determined here (no warning); an LM-O-like one would be warned about
    chosen = next(e for e in report["bootstrap"]["tried"] if e["view"] == report["bootstrap"]["view"])
    assert 0 < chosen["rot_sigma_deg"] < 1.0
    assert not any(w.startswith("the bootstrap pair") for w in report["warnings"])


def test_interrupt_then_resume_gives_the_same_result(scene, full_run, tmp_path, monkeypatch):
    _, gt = scene
    out = tmp_path / "run"
    # Interrupt (as Ctrl-C would) right after the third checkpoint.
    from popesfm.sfm.run import RunState

    calls = {"n": 0}
    orig = RunState.checkpoint

    def checkpoint(self):
        orig(self)
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt

    monkeypatch.setattr(RunState, "checkpoint", checkpoint)
    # reuse the full run's matches (this test is about the mapping state; matching is cached alike)
    _seed_cache(out, full_run.out_dir)
    with pytest.raises(KeyboardInterrupt):
        _run(scene, out, resume=True)  # a folder with only cache/ resumes from that cache
    monkeypatch.setattr(RunState, "checkpoint", orig)
    rec, report = load_output(out)  # a valid output folder after the interruption
    assert report["finished"] is False
    done_before = report["totals"]["registered"]
    assert 1 <= done_before < len(gt["images"])
    with pytest.raises(ReconstructError):  # refuses to reuse the folder silently
        _run(scene, out)
    res = _run(scene, out, resume=True)
    assert res.report["resumed"] == 1
    assert res.num_registered == full_run.num_registered
    # what the finished part decided is kept: the bootstrap view (never taken out), the registration order
    assert res.report["bootstrap"]["view"] == report["bootstrap"]["view"]
    after = {v["name"]: v for v in res.report["views"]}
    kept = {v["name"]: v["registration_order"] for v in report["views"] if "registration_order" in v}
    assert kept and all(after[n].get("registration_order") == o for n, o in kept.items())
    ev = evaluate_poses(poses_of(res.reconstruction), _gt_poses(gt))
    assert ev["rot_err_aligned_max"] < 2.0
    # nothing was recomputed: matches are cached
    assert len(list((out / "cache" / "matches").glob("*.npz"))) == res.report["pairs"]


def test_resume_with_other_matching_settings_is_refused(scene, full_run, tmp_path):
    """The cache (detections, matches, keypoint ids) belongs to the settings it was made with: a --resume with
    other ones would mix old and new results silently, so it stops with a one-line reason; the same settings
    resume (here: a finished run, nothing left to do)."""
    out = tmp_path / "run"
    shutil.copytree(full_run.out_dir, out)
    settings = json.loads((out / "cache" / "settings.json").read_text())
    assert settings["mapper"]["crop_size"] == 512 and settings["masks"].endswith("masks")
    cfg = _fast_config()
    cfg.mapper.crop_size = 640
    with pytest.raises(ReconstructError, match=r"other settings \(mapper.crop_size 512 -> 640\)") as exc:
        _run(scene, out, cfg, resume=True)
    assert exc.value.code == 2 and "\n" not in str(exc.value)
    cfg = _fast_config()
    cfg.models.matcher = "lightglue-disk"
    with pytest.raises(ReconstructError, match="models.matcher 'xfeat' -> 'lightglue-disk'"):
        _run(scene, out, cfg, resume=True)
    cfg = _fast_config()
    cfg.mapper.num_neighbors = 5  # another pair list: other keypoint ids in the rebuilt database
    with pytest.raises(ReconstructError, match="mapper.num_neighbors 3 -> 5"):
        _run(scene, out, cfg, resume=True)
    assert json.loads((out / "cache" / "settings.json").read_text()) == settings  # the record is kept
    res = _run(scene, out, resume=True)
    assert res.num_registered == full_run.num_registered


def test_resume_with_other_input_images_is_refused(scene, full_run, tmp_path):
    """The cache is keyed by image names: a --resume after an image was replaced, added or removed would
    reuse a stale detection and match list (the pair list, and so the keypoint ids, depend on every view)."""
    import cv2

    root, gt = scene
    out = tmp_path / "run"
    shutil.copytree(full_run.out_dir, out)
    images = tmp_path / "images"
    shutil.copytree(root / "images", images)

    def resume():
        return reconstruct(
            images,
            root / "prompt.png",
            out,
            _fast_config(),
            intrinsics=_kstr(gt["images"][0]["K"]),
            prompt_intrinsics=_kstr(gt["prompt"]["K"]),
            masks=root / "masks",
            resume=True,
        )

    bgr = cv2.imread(str(images / "003.png"))
    cv2.imwrite(str(images / "003.png"), np.ascontiguousarray(bgr[:, ::-1]))  # another picture, same name
    with pytest.raises(ReconstructError, match=r"other input images \(1 image\(s\) changed: 003.png\)") as exc:
        resume()
    assert exc.value.code == 2 and "\n" not in str(exc.value)
    shutil.copy(root / "images" / "003.png", images / "003.png")
    (images / "999.png").unlink()
    cv2.imwrite(str(images / "new.png"), np.ascontiguousarray(bgr[::-1]))  # (a copy would be skipped as a duplicate)
    with pytest.raises(ReconstructError, match=r"1 image\(s\) new: new.png; 1 image\(s\) gone: 999.png"):
        resume()
    (images / "new.png").unlink()
    shutil.copy(root / "images" / "999.png", images / "999.png")
    assert resume().num_registered == full_run.num_registered  # the same files again: resumes


def test_a_bad_configuration_is_refused_before_any_work(scene, tmp_path):
    cfg = _fast_config()
    cfg.mapper.num_neighbors = -1  # set in Python, not through --set: reconstruct checks it too
    with pytest.raises(
        ReconstructError, match=r"^bad configuration: mapper: num_neighbors must be a number at least 0"
    ) as exc:
        _run(scene, tmp_path / "out", cfg)
    assert exc.value.code == 2 and not (tmp_path / "out").exists()


def _seed_cache(out: Path, source: Path | None) -> None:
    """A popesfm output folder holding ``source``'s cached matches and the settings they were made with."""
    from popesfm.sfm.outdir import claim_output

    claim_output(out).release()
    if source is not None:
        shutil.copytree(source / "cache" / "matches", out / "cache" / "matches")
        shutil.copy(source / "cache" / "settings.json", out / "cache" / "settings.json")


def test_resume_refusal_needs_a_cache_and_compares_shared_keys(tmp_path):
    from popesfm.sfm.resume import cache_settings, resume_refusal
    from popesfm.sfm.state import OutputLayout

    layout = OutputLayout(tmp_path / "out")
    (layout.cache / "matches").mkdir(parents=True)
    made = cache_settings(_fast_config(), None, "500,500,320,240", None)
    (layout.cache / "settings.json").write_text(json.dumps(made, default=str))
    other = _fast_config()
    other.models.matcher = "lightglue-disk"
    now = cache_settings(other, None, "500.0, 500, 320.0,240", None)  # the same intrinsics, written otherwise
    assert resume_refusal(layout, now) == ""  # nothing cached yet: nothing to mix
    np.savez(layout.cache / "matches" / "a__b.npz", kpts0=np.zeros((0, 2)))
    why = resume_refusal(layout, now)
    assert why.endswith("belong to those") and "models.matcher 'xfeat' -> 'lightglue-disk'" in why
    assert "intrinsics" not in why
    older = json.loads(json.dumps(made, default=str))
    del older["mapper"]["rotation_gain_ratio"]  # a key an older version did not record: not compared
    (layout.cache / "settings.json").write_text(json.dumps(older, default=str))
    assert resume_refusal(layout, cache_settings(_fast_config(), None, "500,500,320,240", None)) == ""
    # cached results whose settings are unknown are never reused
    (layout.cache / "settings.json").write_text("{not json")
    assert "settings.json is damaged" in resume_refusal(layout, made)
    (layout.cache / "settings.json").unlink()
    layout.report.write_text(json.dumps({"config": {"models": {"matcher": "xfeat"}, "mapper": {"crop_size": 640}}}))
    assert "no settings.json" in resume_refusal(layout, made)


def test_view_without_the_object_gets_a_reason(full_run):
    entry = next(v for v in full_run.report["views"] if v["name"] == "999.png")
    assert entry["status"] == "failed"
    assert "empty" in entry["reason"]
    report = json.loads((full_run.out_dir / "report.json").read_text())
    assert any(v["name"] == "999.png" and "empty" in v["reason"] for v in report["views"])


@pytest.mark.slow
def test_default_models_with_detection(scene, tmp_path):
    """The product path: default offline models, the detector finds the object (no masks given)."""
    root, gt = scene
    res = reconstruct(
        root / "images",
        root / "prompt.png",
        tmp_path / "out",
        ReconstructConfig(),
        intrinsics=_kstr(gt["images"][0]["K"]),
        prompt_intrinsics=_kstr(gt["prompt"]["K"]),
    )
    # 999.png is 000.png turned by 180 degrees: it does show the object (upside down; only its GT *mask* is
    # empty, for the masks test).  The detector may find it: then its pose must be 000's camera rolled by
    # 180 degrees about the optical axis (the principal point is the image centre).
    gtp = _gt_poses(gt)
    flip = np.diag([-1.0, -1.0, 1.0])
    R0, t0 = gtp["000.png"]
    gtp["999.png"] = (flip @ R0, flip @ t0)
    ev = evaluate_poses(poses_of(res.reconstruction), gtp)
    entry = next(v for v in res.report["views"] if v["name"] == "999.png")
    assert ev["registered"] - (entry["status"] == "registered") >= len(gt["images"]) - 1
    assert entry["status"] == "registered" or entry["reason"]
    # With the paper's re-rank the detector's masks here covered one face of the object (IoU 0.25-0.44 with
    # the GT masks) and the model was off by 2.6-2.8 deg (median); the subject choice gives whole-object
    # masks in 9 of 10 views (IoU 0.83-0.99) and 0.21 deg median, 0.35 max on 2026-12-17
    # (docs/benchmarks.md, "Choosing the object among the proposals"); a wrong model is off by tens of degrees.
    assert ev["rot_err_aligned_median"] < 1.0 and ev["rot_err_aligned_max"] < 2.0


def _scene_pixels(img: np.ndarray) -> int:
    """Pixels of the 3-D canvas (left of the GUI panel) that are not the white background."""
    canvas = img[:, : int(img.shape[1] * 0.75)]
    return int(np.sum(np.any(np.abs(canvas.astype(int) - 255) > 40, axis=2)))


def test_live_viewer_during_a_real_reconstruct(scene, full_run, tmp_path, browser):
    """`reconstruct --viewer` in a real browser: after more views are registered the page shows more."""
    from popesfm.sfm.observer import CompositeObserver
    from popesfm.viewer import LiveViewer, ViewerConfig

    b = browser
    out = tmp_path / "run"
    _seed_cache(out, full_run.out_dir)  # the full run's matches: this test is about the viewer
    shots: list[tuple[int, int]] = []

    class Shooter:
        """Takes a screenshot when 2 views are registered, and at the end."""

        def __init__(self, live):
            self.live = live

        def _shot(self, registered):
            self.live.wait_until_idle(20)
            time.sleep(1.5)
            shots.append((registered, _scene_pixels(b.screenshot())))

        def on_update(self, rec, report):
            reg = report["totals"]["registered"]
            if reg >= 2 and not shots:
                self._shot(reg)

        def on_finish(self, report):
            self._shot(report["totals"]["registered"])

    with LiveViewer(port=0, config=ViewerConfig(update_interval_s=0.0), verbose=False) as live:
        b.goto(live.url)
        b.wait_for("document.body.innerText.includes('Progress')", timeout=30)
        res = _run(scene, out, resume=True, observer=CompositeObserver(live, Shooter(live)))
        b.wait_for(f"document.body.innerText.includes('{res.num_registered} / ')", timeout=30)
        text = b.text()
    assert len(shots) == 2, shots
    (r0, p0), (r1, p1) = shots
    assert r1 > r0
    assert p1 > 1.2 * p0 > 0, shots
    assert "999.png" in text  # the per-view status list shows every view, the failed one too


def test_retry_pass_registers_views_the_main_loop_left(scene, tmp_path):
    """A sparse pair graph (one neighbour, no file-order neighbours, upright matching only: the rotation
    search links the prompt to views whose top face it sees turned, and then every view registers at once)
    leaves views unregistered after the main loop; the retry pass matches them to more registered views and
    registers them, correctly."""
    _, gt = scene
    cfg = _fast_config()
    cfg.mapper.num_neighbors = 1
    cfg.mapper.sequential_neighbors = 0
    cfg.mapper.rotation_search = 1

    def run(out, **kw):
        first = tmp_path / "no_retry"
        if not out.exists():
            _seed_cache(out, first if first.exists() else None)  # the first run's matches
        return _run(scene, out, cfg, resume=True, **kw)

    cfg.mapper.retry_rounds = 0
    without = run(tmp_path / "no_retry")
    assert without.num_registered < len(gt["images"]) - 1, "the sparse graph should leave views for the retry"
    assert without.report["retry"] == []
    cfg.mapper.retry_rounds = 3
    res = run(tmp_path / "retry")
    assert res.num_registered == len(gt["images"])
    ev = evaluate_poses(poses_of(res.reconstruction), _gt_poses(gt))
    assert ev["RRA@5"] >= 0.95 and ev["rot_err_aligned_max"] < 2.0, ev["rot_err_aligned"]
    rounds = res.report["retry"]
    added = {n for r in rounds for n in r["registered"]}
    assert added and added <= set(rounds[0]["failed"])
    assert res.report["pairs"] > without.report["pairs"]
    # resuming the folder rebuilds the same graph (retry pairs appended) and keeps the model
    again = run(tmp_path / "retry")
    assert again.num_registered == res.num_registered


def test_silhouette_agreement_separates_right_and_wrong_poses(scene, full_run):
    """The pose veto's measure: ~all model points fall on the object's silhouette from a registered view's pose
    (occluders included), far fewer from a pose a few degrees off."""
    from types import SimpleNamespace

    from scipy.spatial.transform import Rotation

    from popesfm.sfm.config import MapperConfig
    from popesfm.sfm.silhouette import silhouette_agreement
    from popesfm.sfm.state import OutputLayout
    from popesfm.sfm.views import View

    rec = full_run.reconstruction
    run = SimpleNamespace(rec=rec, cfg=SimpleNamespace(mapper=MapperConfig()))
    thr = MapperConfig().retry_min_silhouette_agreement  # the strict threshold
    assert MapperConfig().min_silhouette_agreement <= thr
    checked = 0
    for img in rec.images.values():
        if not img.has_pose or img.name == full_run.report["prompt"]["name"]:
            continue
        v = View(
            name=img.name,
            path=Path(img.name),
            width=0,
            height=0,
            K=np.eye(3),
            mask_path=OutputLayout(full_run.out_dir).mask_path(img.name),
        )
        T = img.cam_from_world().matrix()
        cam = rec.camera(img.camera_id)
        assert silhouette_agreement(run, v, T, cam) >= thr
        off = T.copy()
        off[:, :3] = Rotation.from_euler("y", 8, degrees=True).as_matrix() @ T[:, :3]
        off[:, 3] = Rotation.from_euler("y", 8, degrees=True).as_matrix() @ T[:, 3]
        assert silhouette_agreement(run, v, off, cam) < thr - 0.1
        checked += 1
    assert checked >= 5


def test_confident_poses_are_registered_before_doubtful_ones():
    """The main loop's order: a pose below the confident agreement is undone while later candidates are
    tried; the best doubtful one is registered only when none is confident; nothing is lost."""
    from popesfm.sfm.register import confident_first

    def run(agreements, confident=0.975, max_deferred=8):
        log = []

        def attempt(c):
            log.append(("try", c))
            return agreements[c]

        def undo(c):
            log.append(("undo", c))

        return confident_first(list(agreements), attempt, undo, confident, max_deferred), log

    # a mirror-matched pose first in line (0.82) waits; the confident one after it is taken
    (pick, deferred), log = run({"ghost": 0.82, "failed": None, "right": 1.0})
    assert (pick, deferred) == ("right", False)
    assert log == [("try", "ghost"), ("undo", "ghost"), ("try", "failed"), ("try", "right")]
    # none confident (occluded views): the best agreement is registered after all, marked as deferred
    (pick, deferred), log = run({"a": 0.80, "b": 0.93, "c": None})
    assert (pick, deferred) == ("b", True)
    assert log[-1] == ("try", "b") and ("undo", "b") in log
    # at most max_deferred poses are put back per step; the later candidates are not tried
    (pick, deferred), log = run({"a": 0.80, "b": 0.90, "c": 1.0}, max_deferred=2)
    assert (pick, deferred) == ("b", True) and ("try", "c") not in log
    # off (confident 0): the first pose that registers, as COLMAP's order; nothing registers: None
    assert run({"a": None, "b": 0.6, "c": 1.0}, confident=0.0)[0] == ("b", False)
    assert run({"a": None, "b": None})[0] == (None, False)
    # an agreement that cannot be computed (no mask) does not hold a view back
    assert run({"a": float("nan"), "b": 1.0})[0] == ("a", False)
    # the put-back poses no longer register: the candidates not tried yet are, without waiting
    tries = {"a": [0.8, None], "b": [0.8, None], "c": [0.7]}

    def flaky(c):
        return tries[c].pop(0)

    assert confident_first(["a", "b", "c"], flaky, lambda c: None, 0.9, 2) == ("c", False)
    # max_deferred 0: no waiting (the first pose that registers)
    assert run({"a": 0.6, "b": 1.0}, max_deferred=0)[0] == ("a", False)


def test_off_centre_prompt_crop_gets_a_camera_colmap_triangulates_with():
    """A crop of an off-centre object has its principal point outside the crop (and an upscaled crop a focal
    of many widths): pycolmap calls that camera bogus and its triangulator skips the image. The prompt is
    moved onto a centred canvas: a valid camera, the same rays for every keypoint."""
    from types import SimpleNamespace

    import pycolmap

    from popesfm.sfm.bootstrap import centre_prompt_camera
    from popesfm.sfm.views import View
    from popesfm.types import Matches

    K = np.array([[2749.3, 0, -208.6], [0, 2754.9, 210.6], [0, 0, 1.0]])  # an LM-O prompt crop, 512 px
    prompt = View(name="prompt.png", path=Path("prompt.png"), width=512, height=512, K=K.copy(), is_prompt=True)
    before = pycolmap.Camera(model="PINHOLE", width=512, height=512, params=[2749.3, 2754.9, -208.6, 210.6])
    assert before.has_bogus_params(0.1, 10.0, 1.0)
    rng = np.random.default_rng(0)
    k0 = rng.uniform(0, 512, (50, 2))
    k1 = rng.uniform(0, 640, (50, 2))
    pm = {(0, 3): Matches(k0.copy(), k1.copy(), np.ones(50)), (2, 3): Matches(k1.copy(), k1.copy(), np.ones(50))}
    run = SimpleNamespace(prompt=prompt, report={})
    centre_prompt_camera(run, pm)
    Kc = prompt.K
    after = pycolmap.Camera(
        model="PINHOLE", width=prompt.width, height=prompt.height, params=[Kc[0, 0], Kc[1, 1], Kc[0, 2], Kc[1, 2]]
    )
    assert not after.has_bogus_params(0.1, 10.0, 1.0)
    rays0 = (k0 - K[[0, 1], [2, 2]]) / K[[0, 1], [0, 1]]
    rays1 = (pm[(0, 3)].kpts0 - Kc[[0, 1], [2, 2]]) / Kc[[0, 1], [0, 1]]
    assert np.allclose(rays0, rays1)
    kc = pm[(0, 3)].kpts0
    assert kc.min() >= 0 and kc[:, 0].max() <= prompt.width and kc[:, 1].max() <= prompt.height
    assert np.array_equal(pm[(0, 3)].kpts1, k1) and np.array_equal(pm[(2, 3)].kpts0, k1)  # other views untouched
    assert run.report["prompt_canvas"]["size"] == [prompt.width, prompt.height]


def test_a_partial_mask_is_completed_by_a_right_pose_not_by_a_wrong_one(scene, full_run, tmp_path):
    """A view whose mask covers only part of the object (SAM proposed one face) makes a right pose look wrong to
    the silhouette veto; the completion (SAM prompted where the pose projects the model) repairs the silhouette
    for the right pose and refuses a pose from elsewhere."""
    from types import SimpleNamespace

    from scipy.spatial.transform import Rotation

    from popesfm.io import load_mask, save_mask
    from popesfm.models.loading import load_models
    from popesfm.sfm.config import MapperConfig
    from popesfm.sfm.silhouette import complete_mask, silhouette_agreement
    from popesfm.sfm.state import OutputLayout
    from popesfm.sfm.views import View

    root, gt = scene
    rec = full_run.reconstruction
    layout = OutputLayout(tmp_path / "out")
    layout.cache.mkdir(parents=True)
    models = load_models(ReconstructConfig().models, eager=False)
    run = SimpleNamespace(rec=rec, cfg=SimpleNamespace(mapper=MapperConfig()), layout=layout, model=lambda kind: models)
    thr = MapperConfig().retry_min_silhouette_agreement
    imgs = sorted(
        (im for im in rec.images.values() if im.has_pose and im.name != full_run.report["prompt"]["name"]),
        key=lambda im: im.name,
    )
    done = 0
    for img in imgs[:3]:
        full = load_mask(OutputLayout(full_run.out_dir).mask_path(img.name))
        ys, xs = np.nonzero(full)
        part = full & (np.arange(full.shape[1])[None, :] < np.percentile(xs, 35))  # the left third
        save_mask(tmp_path / f"{img.name}.part.png", part)
        v = View(
            name=img.name,
            path=root / "images" / img.name,
            width=full.shape[1],
            height=full.shape[0],
            K=np.eye(3),
            mask_path=tmp_path / f"{img.name}.part.png",
        )
        T, cam = img.cam_from_world().matrix(), rec.camera(img.camera_id)
        before = silhouette_agreement(run, v, T, cam)
        assert before < thr
        info = complete_mask(run, v, T, cam, thr)
        if info is None:  # SAM may not complete every view; most it must
            continue
        done += 1
        assert info["area_after"] > 1.5 * info["area_before"] and info["agreement_after"] >= thr
        assert silhouette_agreement(run, v, T, cam) >= thr  # the veto now reads the completed silhouette
        # a pose 20 degrees off (the model projects beside the mask) completes nothing
        (layout.cache / "silhouettes" / f"{img.name}.png").unlink()
        for deg in (-20, 20):
            Ry = Rotation.from_euler("y", deg, degrees=True).as_matrix()
            off = np.hstack([Ry @ T[:, :3], (Ry @ T[:, 3])[:, None]])
            assert complete_mask(run, v, off, cam, thr) is None
    assert done >= 2


def test_pair_support_and_the_most_contradicted_view():
    """consistency.py on exact geometry: four cameras round a point cloud (one with another focal length);
    every pair agrees until one camera is put on the far side; then that camera, not the neighbour whose only
    disagreeing pair is with it, is the most contradicted; thresholds and protected views are honoured."""
    import pycolmap

    from popesfm.sfm.consistency import VerifiedPair, contradicted, most_contradicted, pair_support
    from popesfm.synthetic import orbit_camera, project

    rng = np.random.default_rng(0)
    X = rng.uniform(-0.5, 0.5, (400, 3))
    rec = pycolmap.Reconstruction()
    Ks = {
        1: np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]]),
        2: np.array([[900.0, 0, 320], [0, 900, 240], [0, 0, 1]]),
    }
    for cid, K in Ks.items():
        rec.add_camera_with_trivial_rig(pycolmap.Camera.create_from_model_name(cid, "PINHOLE", K[0, 0], 640, 480))
    poses, cam = {}, {1: 1, 2: 1, 3: 1, 4: 2}
    for iid, (az, r) in enumerate([(0, 3.0), (25, 3.0), (50, 3.0), (75, 5.0)], start=1):
        poses[iid] = orbit_camera(az, 30, r)
        rec.add_image_with_trivial_frame(
            pycolmap.Image(name=f"{iid}.png", camera_id=cam[iid], image_id=iid),
            pycolmap.Rigid3d(pycolmap.Rotation3d(poses[iid][0]), poses[iid][1]),
        )
    pts = {i: project(Ks[cam[i]], *poses[i], X) for i in poses}
    pairs = [VerifiedPair(a, b, pts[a], pts[b]) for a in poses for b in poses if a < b]
    support = pair_support(rec, pairs, 2.0)
    assert all(s.ratio == 1.0 and s.disagreeing == 0 and len(s.pairs) == 3 for s in support.values())
    assert most_contradicted(support, 0.5, 50, set()) is None
    swapped = [
        p if p.b != 4 else VerifiedPair(p.a, p.b, pts[p.a], project(Ks[1], *poses[4], X)) for p in pairs
    ]  # camera 4's points as if seen through camera 1's K
    assert pair_support(rec, swapped, 2.0)[4].ratio < 0.2
    # camera 4 on the far side; one "mirror" pair (with camera 3) agrees with the wrong pose
    R, t = orbit_camera(75 + 180, 30, 5.0)
    rec.frame(rec.image(4).frame_id).rig_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(R), t)
    pairs[-1] = VerifiedPair(3, 4, pts[3], project(Ks[2], R, t, X))
    support = pair_support(rec, pairs, 2.0)
    assert support[4].pairs[3] == (400, 400) and support[4].pairs[1][0] < 40
    assert support[4].ratio < 0.4 and support[1].ratio < 0.7 and support[3].ratio == 1.0
    assert support[4].worst()[0] in (1, 2)
    assert contradicted(support, 0.5, 50) == [4]
    assert most_contradicted(support, 0.5, 50, set()) == 4
    assert most_contradicted(support, 0.5, 50, {4}) is None  # camera 1 agrees on 2 of its 3 pairs
    assert most_contradicted(support, 0.5, 10**6, set()) is None
    assert most_contradicted(support, 0.0, 50, set()) is None
    # without camera 4's pairs nobody is contradicted
    assert all(s.ratio == 1.0 for s in pair_support(rec, pairs, 2.0, exclude={4}).values())


def _flip_about_up(rec, image_id: int, centre: np.ndarray, up: np.ndarray) -> None:
    """Turn an image's camera half way round the object (180 deg about ``up`` through ``centre``, world axes):
    the pose a mirror match gives a view of the far side."""
    import pycolmap
    from scipy.spatial.transform import Rotation

    flip = Rotation.from_rotvec(np.pi * up / np.linalg.norm(up)).as_matrix()
    T = rec.image(image_id).cam_from_world().matrix()
    R, t = T[:, :3] @ flip.T, T[:, 3] + T[:, :3] @ (centre - flip.T @ centre)
    rec.frame(rec.image(image_id).frame_id).rig_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(R), t)


def _centre_and_up(rec, prompt_id: int) -> tuple[np.ndarray, np.ndarray]:
    centre = np.median(np.array([p.xyz for p in rec.points3D.values()]), axis=0)
    return centre, -rec.image(prompt_id).cam_from_world().rotation.matrix()[1]  # the prompt's "up"


def test_a_view_its_verified_matches_contradict_is_taken_out(scene, full_run, tmp_path):
    """Ghost registrations: in a right model every view's verified matches agree with the relative poses and
    nothing is taken out; a view moved to the far side of the object (as a mirror match puts it) is
    contradicted by its matches with its true neighbours and taken out (its mask completion discarded); the
    bootstrap view never is, and a contradicted view that stays does not get its neighbours blamed."""
    from types import SimpleNamespace

    import pycolmap

    from popesfm.sfm.config import MapperConfig
    from popesfm.sfm.consistency import load_verified_pairs, pair_support
    from popesfm.sfm.evict import evict_contradicted
    from popesfm.sfm.views import View

    out = full_run.out_dir
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))  # a copy: the fixture's model stays as it is
    db = pycolmap.Database.open(str(out / "cache" / "database.db"))
    try:
        cache = pycolmap.DatabaseCache.create(db, pycolmap.DatabaseCacheOptions())
        pairs = load_verified_pairs(db)
    finally:
        db.close()
    mapper = pycolmap.IncrementalMapper(cache)
    mapper.begin_reconstruction(rec)
    report = full_run.report
    mc = MapperConfig()
    views = [
        View(
            name=img.name,
            path=Path(img.name),
            width=0,
            height=0,
            K=np.eye(3),
            image_id=iid,
            is_prompt=img.name == report["prompt"]["name"],
            status="registered",
        )
        for iid, img in rec.images.items()
        if img.has_pose
    ]
    run = SimpleNamespace(
        rec=rec,
        mapper=mapper,
        cache=cache,
        all=views,
        cfg=SimpleNamespace(mapper=mc),
        prompt=next(v for v in views if v.is_prompt),
        layout=SimpleNamespace(cache=tmp_path),
        report={"bootstrap": {"view": report["bootstrap"]["view"]}},
    )
    opts = pycolmap.IncrementalMapperOptions()
    support = pair_support(rec, pairs, mc.pair_max_error)
    assert len(support) == len(views) and min(s.ratio for s in support.values()) > 0.8
    shares = [v["pair_consistency"] for v in report["views"] if v["status"] == "registered"]  # in the report
    assert len(shares) == len(views) - 1 and all(0.8 * n < a <= n for a, n in shares)
    assert 0.8 * report["prompt"]["pair_consistency"][1] < report["prompt"]["pair_consistency"][0]
    assert evict_contradicted(run, pairs, "", opts) == []

    centre, up = _centre_and_up(rec, run.prompt.image_id)
    boot = report["bootstrap"]["view"]
    ghost = next(v for v in views if not v.is_prompt and v.name != boot)
    _flip_about_up(rec, ghost.image_id, centre, up)
    ghost.info["mask_completed"] = {"area_before": 1, "area_after": 2}  # as if that pose had completed it
    (tmp_path / "silhouettes").mkdir()
    (tmp_path / "silhouettes" / f"{ghost.name}.png").write_bytes(b"")
    s = pair_support(rec, pairs, mc.pair_max_error)[ghost.image_id]
    assert s.ratio < 0.2 and s.disagreeing >= mc.contradiction_min_matches
    assert evict_contradicted(run, pairs, "x.png", opts) == [ghost.image_id]
    assert not rec.image(ghost.image_id).has_pose and ghost.status == "detected"
    assert ghost.info["evicted"] == [
        {
            "after_registering": "x.png",
            "agreeing": s.agreeing,
            "disagreeing": s.disagreeing,
            "worst_pair": ghost.info["evicted"][0]["worst_pair"],
            "worst_pair_disagreeing": s.worst()[1],
        }
    ]
    assert "mask_completed" not in ghost.info and not (tmp_path / "silhouettes" / f"{ghost.name}.png").exists()
    assert sum(v.status == "registered" for v in views) == len(views) - 1
    assert all(rec.image(v.image_id).has_pose for v in views if v is not ghost)
    assert run.mapper is not mapper  # renewed on the same model
    # the bootstrap view is never taken out, though contradicted, and its neighbours are not blamed for it
    b = next(v for v in views if v.name == boot)
    _flip_about_up(rec, b.image_id, centre, up)
    s = pair_support(rec, pairs, mc.pair_max_error)
    assert s[b.image_id].ratio < mc.min_pair_consistency
    assert evict_contradicted(run, pairs, "", opts) == []


def test_a_ghost_registration_is_taken_out_and_registered_right(scene, full_run, tmp_path, monkeypatch):
    """In the real loop: right after one view's registration its pose is replaced by its far-side ghost (as a
    mirror match gives); the check that follows takes it out, the view is offered again, registered at the
    right pose, and every view ends up as accurate as without the ghost."""
    import popesfm.sfm.register as register

    order = {v["name"]: v.get("registration_order", 0) for v in full_run.report["views"]}
    target = sorted((o, n) for n, o in order.items() if o)[len(order) // 3][1]  # registered in the main loop
    real_check, done = register.evict_contradicted, []

    def ghost_then_check(run, pairs, after, opts):
        if after == target and not done:
            done.append(after)
            v = next(x for x in run.all if x.name == target)
            _flip_about_up(run.rec, v.image_id, *_centre_and_up(run.rec, run.prompt.image_id))
        return real_check(run, pairs, after, opts)

    monkeypatch.setattr(register, "evict_contradicted", ghost_then_check)
    cfg = _fast_config()
    cfg.mapper.bootstrap_warn_sigma_deg = 0.0  # (and the bootstrap warning, with its threshold at 0)
    res = _run(scene, tmp_path / "run", cfg)
    assert sum(w.startswith("the bootstrap pair (prompt, ") for w in res.report["warnings"]) == 1
    assert done == [target]
    views = {v["name"]: v for v in res.report["views"]}
    assert len(views[target]["evicted"]) == 1 and views[target]["evicted"][0]["after_registering"] == target
    assert views[target]["status"] == "registered"
    # (registered later than usual, another view may be placed off while the target is out, and be taken
    # out in turn: every view taken out is back in the end)
    assert all(v["status"] == "registered" for v in views.values() if "evicted" in v)
    _, gt = scene
    ev = evaluate_poses(poses_of(res.reconstruction), _gt_poses(gt))
    ref = evaluate_poses(poses_of(full_run.reconstruction), _gt_poses(gt))
    assert ev["registered"] == ref["registered"] and ev["rot_err_aligned_max"] < 2.0, ev["rot_err_aligned"]


@pytest.mark.parametrize("first_attempt", ["vetoed", "doubtful"])
def test_registration_trials_count_failures_only(scene, full_run, tmp_path, monkeypatch, first_attempt):
    """The mapper's own trial count (mapper.max_reg_trials = 1 here): a vetoed first attempt uses up the
    view's only trial, so the main loop does not offer it again and the retry pass registers it; a doubtful
    pose that is put back (confident views first) is not a trial, so the main loop registers the view."""
    import popesfm.sfm.register as register

    order = {v["name"]: v.get("registration_order", 0) for v in full_run.report["views"]}
    target = sorted((o, n) for n, o in order.items() if o)[len(order) // 3][1]
    real_veto, seen = register.pose_veto, []

    def first_attempt_spoiled(run, v, min_agreement):
        if v.name == target and not seen:
            seen.append(v.name)
            if first_attempt == "vetoed":
                return "vetoed by the test", 0.0
            return "", 0.8  # passes the loose veto, below the confident agreement: put back
        return real_veto(run, v, min_agreement)

    monkeypatch.setattr(register, "pose_veto", first_attempt_spoiled)
    cfg = _fast_config()
    cfg.mapper.max_reg_trials = 1
    res = _run(scene, tmp_path / "run", cfg)
    assert seen == [target]
    views = {v["name"]: v for v in res.report["views"]}
    assert views[target]["status"] == "registered"
    in_retry = {n for r in res.report["retry"] for n in r["registered"]}
    assert (target in in_retry) == (first_attempt == "vetoed")
