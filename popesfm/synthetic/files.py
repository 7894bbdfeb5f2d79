"""The folder of a synthetic scene: :func:`generate_scene` renders and writes it, :func:`load_gt` and
:func:`load_mask` read it back.

Files written by :func:`generate_scene` (and ``popesfm synth OUT``)::

    OUT/images/000.png ...      the views (RGB)
    OUT/prompt.png              tight crop of the target from an extra view that is not among the images
    OUT/gt_masks/000.png ...    visible (occlusion-aware) mask of the target, uint8 0/255
    OUT/gt_masks/prompt.png     the same for the prompt crop
    OUT/gt.json                 ground truth (schema below)

``gt.json``::

    {"units": "object units (box size given by object.bbox)",
     "convention": ...,
     "images": [{"name": "000.png", "width", "height", "K": 3x3,
                 "cam_from_object": {"R": 3x3, "t": [3]}, "camera_center": [3],
                 "mask": "gt_masks/000.png", "box": [x0, y0, x1, y1],   # visible mask extent (corners)
                 "visible_fraction", "full_box"}, ...],             # full_box: unoccluded silhouette
     "prompt": {same keys, with the crop's own K, plus "source_box": crop window in its full render,
                "source_width", "source_height", "source_K"},
     "object": {"kind": "box", "bbox_min": [3], "bbox_max": [3], "corners": 8x3, "diameter", "size"},
     "ground": {"z"}, "distractors": [{"id", "kind", "vertices"}], "config": {SceneConfig fields}}

``corners[k]`` has x from bbox_max when bit 0 of k is set, y when bit 1 is set, z when bit 2 is set.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import asdict
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ..crop import mask_box
from .camera import intrinsics, orbit_camera
from .scene import Scene, SceneConfig, make_scene

UNITS = "object units (box size given by object.bbox)"
CONVENTION = (
    "world frame = object frame (origin at the target box centre, z up, ground plane z = bbox_min[2]); "
    "cam_from_object: X_cam = R @ X_object + t, OpenCV camera axes (x right, y down, z forward); "
    "pixels and K in the COLMAP convention (top-left pixel centre = (0.5, 0.5)); boxes [x0, y0, x1, y1] "
    "are pixel-corner extents"
)


def _sample_view(
    scene: Scene,
    rng: np.random.Generator,
    az_deg: float,
    el_deg: float,
    radius: float,
    K: np.ndarray,
    width: int,
    height: int,
    min_visible: float,
    jitter: bool = True,
    max_el: float = 80.0,
):
    """Draw jittered poses around (az, el, radius) until the target is visible enough and inside the
    frame; returns (R, t, vis, sil, fraction)."""
    cfg = scene.config
    for attempt in range(40):
        el = min(el_deg + 4.0 * (attempt // 6), max_el)
        az = az_deg + (rng.uniform(-1, 1) * cfg.azimuth_jitter_deg if jitter else 0.0)
        if attempt:
            az += rng.uniform(-1, 1) * min(3.0 * attempt, 25.0)
            el += rng.uniform(-3, 3)
        r = radius * (1 + rng.uniform(-cfg.radius_jitter, cfg.radius_jitter))
        dirn = rng.normal(size=3)
        dirn /= np.linalg.norm(dirn)
        L = dirn * cfg.lookat_jitter * rng.uniform(0, 1) ** (1 / 3)
        roll = rng.uniform(-1, 1) * cfg.roll_jitter_deg if jitter else 0.0
        el = float(np.clip(el, 1.0, max_el))
        R, t = orbit_camera(az, el, r, L, roll)
        C = -R.T @ t
        if any(np.all(s.normals @ C <= s.offsets + 0.05) for s in scene.solids):
            continue  # inside (or touching) an object
        vis, sil, frac = scene.visibility(K, R, t, width, height)
        border = sil[0].any() or sil[-1].any() or sil[:, 0].any() or sil[:, -1].any()
        if frac >= min_visible and not border and vis.sum() >= 64:
            return R, t, vis, sil, frac
    raise RuntimeError(
        f"could not find a view near azimuth {az_deg:.1f}, elevation {el_deg:.1f} that "
        f"shows >= {min_visible:.0%} of the target; adjust the scene configuration"
    )


def _pose_entry(
    name: str,
    mask_name: str,
    width: int,
    height: int,
    K: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    vis: np.ndarray,
    sil: np.ndarray,
    frac: float,
) -> dict[str, Any]:
    box, full_box = mask_box(vis), mask_box(sil)
    return {
        "name": name,
        "width": int(width),
        "height": int(height),
        "K": np.asarray(K).tolist(),
        "cam_from_object": {"R": np.asarray(R).tolist(), "t": np.asarray(t).reshape(3).tolist()},
        "camera_center": (-np.asarray(R).T @ np.asarray(t).reshape(3)).tolist(),
        # an empty mask is written as the box [0, 0, 0, 0]
        "mask": mask_name,
        "box": [0, 0, 0, 0] if box is None else np.asarray(box, dtype=np.int64).tolist(),
        "full_box": [0, 0, 0, 0] if full_box is None else np.asarray(full_box, dtype=np.int64).tolist(),
        "visible_fraction": float(frac),
    }


def _write_png(path: Path, img: np.ndarray) -> None:
    if img.ndim == 3:
        img = img[..., ::-1]
    if not cv2.imwrite(str(path), np.ascontiguousarray(img)):
        raise OSError(f"could not write {path}")


def _prepare_out(out: Path, overwrite: bool) -> None:
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"{out} exists and is not a folder")
    if out.is_dir() and any(out.iterdir()):
        if not overwrite:
            raise FileExistsError(f"{out} exists and is not empty (use overwrite)")
        pat = re.compile(r"^(\d+|prompt)\.png$")
        for sub in ("images", "gt_masks"):
            d = out / sub
            if d.is_dir():
                for p in d.iterdir():
                    if p.is_file() and pat.match(p.name):
                        p.unlink()
        for name in ("prompt.png", "gt.json"):
            if (out / name).is_file():
                (out / name).unlink()
    (out / "images").mkdir(parents=True, exist_ok=True)
    (out / "gt_masks").mkdir(parents=True, exist_ok=True)


def generate_scene(out_dir: str | Path, config: SceneConfig | None = None, overwrite: bool = False) -> dict[str, Any]:
    """Render a scene and write ``OUT/images``, ``OUT/prompt.png``, ``OUT/gt_masks`` and ``OUT/gt.json``.

    Poses in the result are ``cam_from_object`` (``X_cam = R @ X_object + t``, OpenCV axes; the object
    frame is the target box frame).  Returns the gt dict exactly as written (lists, not arrays).  Raises
    ``FileExistsError`` when ``out_dir`` is not empty and ``overwrite`` is False.  Deterministic: the same
    config gives byte-identical files.
    """
    cfg = config or SceneConfig()
    out = Path(out_dir)
    _prepare_out(out, overwrite)
    scene = make_scene(cfg)
    rng = np.random.default_rng(np.random.SeedSequence([int(cfg.seed), 0xCA3]))
    W, H = cfg.width, cfg.height
    K = intrinsics(W, H, cfg.focal_factor)
    n = cfg.views
    digits = max(3, len(str(n - 1)))
    phase = rng.uniform(0, 360)
    el_lo, el_hi = cfg.elevation_deg
    el_phase = rng.uniform(0, 2 * np.pi)
    images = []
    for i in range(n):
        az = phase + 360.0 * i / n
        el = 0.5 * (el_lo + el_hi) + 0.5 * (el_hi - el_lo) * math.sin(4 * np.pi * i / n + el_phase)
        el = float(np.clip(el + rng.uniform(-3, 3), el_lo, el_hi))
        R, t, vis, sil, frac = _sample_view(
            scene, rng, az, el, cfg.radius, K, W, H, cfg.min_visible_fraction, max_el=max(el_hi, 75.0)
        )
        rgb, _, _ = scene.render(K, R, t, W, H)
        name = f"{i:0{digits}d}.png"
        _write_png(out / "images" / name, rgb)
        _write_png(out / "gt_masks" / name, vis.astype(np.uint8) * 255)
        images.append(_pose_entry(name, f"gt_masks/{name}", W, H, K, R, t, vis, sil, frac))
    # prompt: an extra view half-way between the first two image azimuths, tightly cropped
    pr = cfg.prompt_radius if cfg.prompt_radius is not None else 0.85 * cfg.radius
    R, t, vis, sil, frac = _sample_view(
        scene,
        rng,
        phase + 180.0 / n,
        cfg.prompt_elevation_deg,
        pr,
        K,
        W,
        H,
        cfg.prompt_min_visible_fraction,
        jitter=False,
    )
    rgb, _, _ = scene.render(K, R, t, W, H)
    box = mask_box(vis)  # never empty: _sample_view returns views with >= 64 visible target pixels
    bx0, by0, bx1, by1 = [0, 0, 0, 0] if box is None else np.asarray(box, dtype=np.int64).tolist()
    m = int(round(cfg.prompt_margin * max(bx1 - bx0, by1 - by0))) + 2
    x0, y0, x1, y1 = max(0, bx0 - m), max(0, by0 - m), min(W, bx1 + m), min(H, by1 + m)
    Kp = K.copy()
    Kp[0, 2] -= x0
    Kp[1, 2] -= y0
    pvis, psil = vis[y0:y1, x0:x1], sil[y0:y1, x0:x1]
    _write_png(out / "prompt.png", rgb[y0:y1, x0:x1])
    _write_png(out / "gt_masks" / "prompt.png", pvis.astype(np.uint8) * 255)
    prompt = _pose_entry("prompt.png", "gt_masks/prompt.png", x1 - x0, y1 - y0, Kp, R, t, pvis, psil, frac)
    prompt.update({"source_box": [x0, y0, x1, y1], "source_width": W, "source_height": H, "source_K": K.tolist()})
    gt = {
        "units": UNITS,
        "convention": CONVENTION,
        "images": images,
        "prompt": prompt,
        "object": scene.object_info(),
        "ground": {"z": scene.ground_z},
        "distractors": [
            {"id": k + 1, "kind": s.kind, "vertices": s.vertices.tolist()} for k, s in enumerate(scene.solids) if k > 0
        ],
        "config": asdict(cfg),
    }
    (out / "gt.json").write_text(json.dumps(gt, indent=1) + "\n")
    return gt


def _arrays(entry: dict[str, Any]) -> None:
    entry["K"] = np.asarray(entry["K"], dtype=np.float64)
    entry["cam_from_object"]["R"] = np.asarray(entry["cam_from_object"]["R"], dtype=np.float64)
    entry["cam_from_object"]["t"] = np.asarray(entry["cam_from_object"]["t"], dtype=np.float64)
    entry["R"] = entry["cam_from_object"]["R"]
    entry["t"] = entry["cam_from_object"]["t"]
    for k in ("camera_center", "box", "full_box", "source_box", "source_K"):
        if k in entry:
            entry[k] = np.asarray(entry[k], dtype=np.float64)


def load_gt(out_dir: str | Path) -> dict[str, Any]:
    """Read ``OUT/gt.json`` with numpy arrays: per image / prompt ``K`` (3, 3), ``R`` (3, 3) and ``t`` (3,)
    (``cam_from_object``: ``X_cam = R @ X_object + t``; also under ``entry["cam_from_object"]``), boxes,
    and ``object`` bbox_min / bbox_max / corners as arrays.  ``entry["path"]`` / ``entry["mask_path"]`` are
    absolute paths of the image and its gt mask."""
    out = Path(out_dir)
    gt = json.loads((out / "gt.json").read_text())
    for e in gt["images"]:
        _arrays(e)
        e["path"] = str(out / "images" / e["name"])
        e["mask_path"] = str(out / e["mask"])
    _arrays(gt["prompt"])
    gt["prompt"]["path"] = str(out / gt["prompt"]["name"])
    gt["prompt"]["mask_path"] = str(out / gt["prompt"]["mask"])
    for k in ("bbox_min", "bbox_max", "corners", "size"):
        gt["object"][k] = np.asarray(gt["object"][k], dtype=np.float64)
    for d in gt.get("distractors", []):
        d["vertices"] = np.asarray(d["vertices"], dtype=np.float64)
    return gt


def load_mask(entry: dict[str, Any]) -> np.ndarray:
    """The gt visible mask of a ``load_gt`` image / prompt entry as (H, W) bool."""
    m = cv2.imread(entry["mask_path"], cv2.IMREAD_GRAYSCALE)
    if m is None:
        raise FileNotFoundError(entry["mask_path"])
    return m > 127


def cam_from_object(entry: dict[str, Any]):
    """``pycolmap.Rigid3d`` cam_from_object of a ``load_gt`` entry (X_cam = R @ X_object + t)."""
    import pycolmap

    return pycolmap.Rigid3d(pycolmap.Rotation3d(np.asarray(entry["R"])), np.asarray(entry["t"]))
