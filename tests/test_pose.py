"""estimate_pose / pose-batch / the CLI: synthetic pairs with exact GT, bad inputs, the batch format, LM-O."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from popesfm.pose import PoseConfig, estimate_pose, read_pairs, run_pairs_file

SCENE_VIEWS, SCENE_SEED = 12, 5  # views 30 deg apart; the prompt half-way between views 0 and 1 (15 deg each)


def _angle(Ra, Rb):
    return float(np.degrees(np.arccos(np.clip((np.trace(Ra.T @ Rb) - 1) / 2, -1, 1))))


def _relative_gt(gt, i):
    """GT prompt -> view i: X_view = R X_prompt + t."""
    Rp, tp = gt["prompt"]["R"], gt["prompt"]["t"]
    Rv, tv = gt["images"][i]["R"], gt["images"][i]["t"]
    R = Rv @ Rp.T
    return R, tv - R @ tp


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    from popesfm.synthetic import SceneConfig, generate_scene, load_gt

    out = tmp_path_factory.getbasetemp() / f"pose_scene_{SCENE_SEED}"
    if not (out / "gt.json").exists():
        generate_scene(out, SceneConfig(views=SCENE_VIEWS, seed=SCENE_SEED), overwrite=True)
    return load_gt(out)


@pytest.fixture(scope="module")
def cfg():
    c = PoseConfig()
    c.models.device = "cpu"
    return c


@pytest.fixture(scope="module")
def models(cfg):
    from popesfm.pose import load_models

    return load_models(cfg)


def test_pose_on_synthetic_pairs(scene, cfg, models):
    """Relative pose error < 5 deg on pairs <= 30 deg apart (views 0 and 1 are 15 deg from the prompt)."""
    for i in (0, 1):
        e = scene["images"][i]
        R_gt, t_gt = _relative_gt(scene, i)
        assert _angle(np.eye(3), R_gt) <= 30
        res = estimate_pose(scene["prompt"]["path"], e["path"], scene["prompt"]["K"], e["K"], cfg, models)
        assert res.ok, res.reason
        assert res.R is not None and res.R.shape == (3, 3)
        assert _angle(res.R, R_gt) < 5.0, (i, _angle(res.R, R_gt), res.model, res.num_inliers)
        if res.model != "rotation":
            c = abs(res.t @ t_gt) / np.linalg.norm(t_gt)
            assert np.degrees(np.arccos(min(c, 1.0))) < 15
        assert res.num_inliers >= cfg.twoview.min_inliers
        assert res.matches is not None and res.inliers.shape == (len(res.matches),)
        assert res.box is not None and res.mask is not None
        js = res.to_json()
        json.dumps(js)
        assert js["status"] == "ok" and len(js["proposals"]) >= 1 and "total" in js["seconds"]


def test_bad_inputs_give_a_status(tmp_path, scene, cfg):
    """Missing file, non-image, prompt larger than target, bad K: failed with a reason (no model needed)."""
    not_image = tmp_path / "notes.png"
    not_image.write_text("hello")
    target = scene["images"][0]["path"]
    cases = {
        "missing": (tmp_path / "nope.png", target, None),
        "not an image": (not_image, target, None),
        "larger": (np.zeros((600, 800, 3), np.uint8), np.zeros((480, 640, 3), np.uint8), None),
        "bad K": (scene["prompt"]["path"], target, np.eye(2)),
    }
    for name, (p, t, K) in cases.items():
        res = estimate_pose(p, t, K, None, cfg, models=None)  # fails before any model is loaded
        assert res.status == "failed", name
        assert res.reason and "\n" not in res.reason, name
        assert res.R is None
    assert "not found" in estimate_pose(tmp_path / "nope.png", target, None, None, cfg).reason
    assert "larger" in estimate_pose(*cases["larger"][:2], None, None, cfg).reason


def test_too_few_matches_is_a_status(scene, cfg, models):
    rng = np.random.default_rng(0)
    noise = rng.integers(0, 256, (160, 160, 3), dtype=np.uint8)
    flat_target = np.full((480, 640, 3), 90, np.uint8)
    res = estimate_pose(noise, flat_target, None, None, cfg, models)
    assert res.status == "failed" and res.reason
    assert "K from" in res.reason  # the intrinsics-prior warning is kept with the reason


def test_pose_batch_round_trip(tmp_path, scene, cfg, models):
    root = Path(scene["prompt"]["path"]).parent
    pairs = {
        "pairs": [
            {
                "id": "a",
                "prompt": "prompt.png",
                "prompt_K": scene["prompt"]["K"].tolist(),
                "target": "images/" + scene["images"][1]["name"],
                "target_K": scene["images"][1]["K"].tolist(),
            },
            {"id": "missing", "prompt": "prompt.png", "target": "images/does_not_exist.png"},
            {"id": 7, "prompt": str(root / "prompt.png"), "target": str(Path(scene["images"][0]["path"]))},
        ]
    }
    pf = root / "pairs_test.json"
    pf.write_text(json.dumps(pairs))
    assert [p["id"] for p in read_pairs(pf)] == ["a", "missing", 7]
    out = tmp_path / "res" / "results.json"
    rows = run_pairs_file(pf, out, cfg, models=models, progress=False)
    data = json.loads(out.read_text())
    assert data["results"] == rows
    assert [r["id"] for r in rows] == ["a", "missing", 7]
    for r in rows:
        assert set(r) >= {"id", "status", "reason", "R", "t", "box", "score", "num_inliers", "seconds"}
        assert r["status"] in ("ok", "failed")
    ok = rows[0]
    assert ok["status"] == "ok", ok["reason"]
    assert np.asarray(ok["R"]).shape == (3, 3) and len(ok["t"]) == 3 and len(ok["box"]) == 4
    R_gt, _ = _relative_gt(scene, 1)
    assert _angle(np.asarray(ok["R"]), R_gt) < 5
    assert rows[1]["status"] == "failed" and "not found" in rows[1]["reason"]
    assert "K from" in rows[2]["reason"]  # no K given: the prior, with a warning
    with pytest.raises(ValueError):
        read_pairs(tmp_path / "none.json")
    bad = tmp_path / "bad.json"
    bad.write_text('{"pairs": [{"id": 1}]}')
    with pytest.raises(ValueError):
        read_pairs(bad)


def test_cli_errors_are_one_line(tmp_path):
    from click.testing import CliRunner

    from popesfm.cli import main

    r = CliRunner().invoke(main, ["pose", "--prompt", str(tmp_path / "x.png"), "--target", str(tmp_path / "y.png")])
    assert r.exit_code == 2
    assert "Traceback" not in r.output and "not found" in r.output
    r = CliRunner().invoke(main, ["pose-batch", str(tmp_path / "none.json"), "--out", str(tmp_path / "o.json")])
    assert r.exit_code == 2 and "Traceback" not in r.output
    r = CliRunner().invoke(main, ["pose", "--prompt", "a", "--target", "b", "--prompt-K", "1,2"])
    assert r.exit_code == 2 and "--prompt-K" in r.output
    r = CliRunner().invoke(main, ["pose", "--prompt", "a", "--target", "b", "--set", "detect.nope=1"])
    assert r.exit_code == 2 and "nope" in r.output


@pytest.mark.slow
def test_cli_pose_writes_json_and_pictures(tmp_path, scene, models):
    from click.testing import CliRunner

    from popesfm.cli import main

    K = scene["prompt"]["K"]
    Kt = scene["images"][0]["K"]
    args = [
        "pose",
        "--prompt",
        scene["prompt"]["path"],
        "--target",
        scene["images"][0]["path"],
        "--prompt-K",
        f"{K[0, 0]},{K[1, 1]},{K[0, 2]},{K[1, 2]}",
        "--target-K",
        f"{Kt[0, 0]},{Kt[1, 1]},{Kt[0, 2]},{Kt[1, 2]}",
        "--json",
        str(tmp_path / "r.json"),
        "--save-vis",
        str(tmp_path / "vis"),
        "--device",
        "cpu",
    ]
    r = CliRunner().invoke(main, args)
    assert r.exit_code == 0, r.output
    js = json.loads((tmp_path / "r.json").read_text())
    assert js["status"] == "ok"
    R_gt, _ = _relative_gt(scene, 0)
    assert _angle(np.asarray(js["R"]), R_gt) < 5
    assert {p.name for p in (tmp_path / "vis").iterdir()} >= {"pose_proposals.png", "pose_matches.png"}


@pytest.mark.data
def test_lmo_pairs(shared_data, cfg, models):
    """A few real LM-O pairs: the pipeline runs end to end and finds the object."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from pipelines.datasets import box_iou, load_lmo, make_pairs, prompt_crop, symmetric_rotation_error
    from popesfm.io import load_image

    data = load_lmo(shared_data / "lmo")
    pairs = [p for p in make_pairs(data, "paper", 1, objects=[5, 8]) if p.bin in (1, 3)][:2]
    assert len(pairs) == 2
    found = 0
    for p in pairs:
        crop = prompt_crop(data, p)
        res = estimate_pose(crop.image, load_image(data.image_path(p.frame_b)), crop.K, data.K[p.frame_b], cfg, models)
        assert res.status in ("ok", "failed") and (res.ok or res.reason)
        if res.box is not None and box_iou(res.box, p.box_b) > 0.5:
            found += 1
        err = symmetric_rotation_error(data, p, res.R if res.ok else None)
        assert 0 <= err <= 180
    assert found >= 1
