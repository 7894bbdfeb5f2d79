"""The scripts in ``examples/`` run as a user would run them, on a tiny synthetic scene (6 views, 320x240).

One reconstruction (``reconstruct_object.py``, with the scene's GT masks instead of the detector) is shared:
``export_for_splatting.py`` resumes it (a finished run is reused), so only ``custom_stage.py`` reconstructs
a second time.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from popesfm.sfm.state import load_output
from popesfm.synthetic import SceneConfig, generate_scene, load_gt

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = sorted(p.name for p in (ROOT / "examples").glob("*.py"))
VIEWS = 6


def run_example(script: str, *args: object, timeout: float = 900) -> subprocess.CompletedProcess:
    env = dict(os.environ, OMP_WAIT_POLICY="PASSIVE")
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH", "")) if p)
    r = subprocess.run(
        [sys.executable, str(ROOT / "examples" / script), *map(str, args)],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    assert r.returncode == 0, f"{script} exited {r.returncode}:\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    return r


def kstr(K: np.ndarray) -> str:
    return f"{K[0, 0]},{K[1, 1]},{K[0, 2]},{K[1, 2]}"


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("scene")
    generate_scene(root, SceneConfig(views=VIEWS, seed=1, width=320, height=240, elevation_deg=(25, 40)))
    gt = load_gt(root)
    intrinsics = ["--intrinsics", kstr(gt["images"][0]["K"]), "--prompt-intrinsics", kstr(gt["prompt"]["K"])]
    return root, gt, intrinsics


@pytest.fixture(scope="module")
def reconstruction(scene, tmp_path_factory):
    root, _, intrinsics = scene
    out = tmp_path_factory.mktemp("recon") / "out"
    r = run_example(
        "reconstruct_object.py", root / "images", root / "prompt.png", out, "--masks", root / "gt_masks", *intrinsics
    )
    return out, r.stdout


def registered(stdout: str) -> int:
    m = re.search(r"^registered (\d+)/(\d+) views", stdout, re.M)
    assert m, stdout
    assert int(m.group(2)) == VIEWS
    return int(m.group(1))


def test_examples_present():
    assert {"reconstruct_object.py", "custom_stage.py", "two_view_pose.py", "export_for_splatting.py"} <= set(EXAMPLES)


@pytest.mark.parametrize("script", EXAMPLES)
def test_example_help(script):
    r = run_example(script, "--help", timeout=120)
    assert r.stdout.startswith("usage:")


def test_reconstruct_object(scene, reconstruction):
    _, gt, _ = scene
    out, stdout = reconstruction
    statuses = dict(re.findall(r"^(\S+\.png): (\w+)", stdout, re.M))
    assert set(statuses) == {im["name"] for im in gt["images"]}  # one line per view, with its status
    assert registered(stdout) >= VIEWS - 1
    rec, report = load_output(out)
    assert report["finished"] and rec.num_reg_images() == registered(stdout) + 1  # + the prompt camera


def test_export_for_splatting(scene, reconstruction, tmp_path):
    root, _, intrinsics = scene
    out, _ = reconstruction
    to = tmp_path / "splat"
    r = run_example(
        "export_for_splatting.py",
        root / "images",
        root / "prompt.png",
        out,
        "--to",
        to,
        "--masks",
        root / "gt_masks",
        *intrinsics,
    )
    n = registered(r.stdout)
    transforms = json.loads((to / "nerfstudio" / "transforms.json").read_text())
    assert len(transforms["frames"]) == n
    assert (to / "nerfstudio" / transforms["ply_file_path"]).is_file()
    assert (to / "ply" / "points.ply").stat().st_size > 0


def test_two_view_pose(scene, tmp_path):
    root, gt, _ = scene
    view = gt["images"][0]
    r = run_example(
        "two_view_pose.py",
        root / "prompt.png",
        view["path"],
        "--prompt-K",
        kstr(gt["prompt"]["K"]),
        "--target-K",
        kstr(view["K"]),
        "--json",
        tmp_path / "pose.json",
    )
    assert "X_target = R @ X_prompt + t" in r.stdout
    R = np.asarray(json.loads((tmp_path / "pose.json").read_text())["R"])
    R_gt = view["R"] @ gt["prompt"]["R"].T  # both cam_from_object: X_view = R_gt @ X_prompt + t
    err = np.degrees(np.arccos(np.clip((np.trace(R.T @ R_gt) - 1) / 2, -1, 1)))
    assert err < 10, err


def test_custom_stage(scene, tmp_path):
    root, gt, intrinsics = scene
    source = tmp_path / "their_masks"  # another tool's masks: JPEG, values 0 / 127
    source.mkdir()
    for entry in [*gt["images"], gt["prompt"]]:
        mask = cv2.imread(entry["mask_path"], cv2.IMREAD_GRAYSCALE)
        cv2.imwrite(str(source / (Path(entry["name"]).stem + ".jpg")), mask // 2)
    out = tmp_path / "out"
    r = run_example("custom_stage.py", root / "images", root / "prompt.png", out, "--source-masks", source, *intrinsics)
    written = sorted(p.name for p in (tmp_path / "out.masks").iterdir())
    assert written == sorted([im["name"] for im in gt["images"]] + ["prompt.png"])
    mask = cv2.imread(str(tmp_path / "out.masks" / "000.png"), cv2.IMREAD_GRAYSCALE) > 0
    truth = cv2.imread(gt["images"][0]["mask_path"], cv2.IMREAD_GRAYSCALE) > 0
    assert (mask & truth).sum() / (mask | truth).sum() > 0.95
    assert registered(r.stdout) >= VIEWS - 1
