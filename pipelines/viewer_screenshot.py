"""Screenshot of the viewer for the README (docs/viewer.png), taken in headless chromium.

    python -m pipelines.viewer_screenshot --out OUT            # a real reconstruction output folder
    python -m pipelines.viewer_screenshot                      # no OUT: a synthetic scene's ground truth

Without ``--out`` a synthetic scene (popesfm.synthetic) is rendered and an output folder is written from its
*ground truth*: the exact cameras, and points sampled on the target box's faces, coloured from the views that
see them.  That shows what the viewer draws; it is not a reconstruction result (rerun with ``--out`` on a
``popesfm reconstruct`` output for that).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))  # the DevTools browser driver lives with the tests


def _sample_box_surface(bmin: np.ndarray, bmax: np.ndarray, n: int, rng) -> tuple[np.ndarray, np.ndarray]:
    """``n`` points uniformly on the box surface and their outward normals."""
    size = bmax - bmin
    areas = np.array([size[1] * size[2], size[0] * size[2], size[0] * size[1]] * 2)
    face = rng.choice(6, n, p=areas / areas.sum())
    u = rng.uniform(size=(n, 3)) * size + bmin
    normals = np.zeros((n, 3))
    for f in range(6):
        ax, hi = f % 3, f >= 3
        sel = face == f
        u[sel, ax] = bmax[ax] if hi else bmin[ax]
        normals[sel, ax] = 1.0 if hi else -1.0
    return u, normals


def output_from_ground_truth(scene: Path, out: Path, n_points: int = 40_000, seed: int = 0) -> Path:
    """Write an output folder (layout of popesfm.sfm.state) from a synthetic scene's ground truth."""
    import pycolmap

    from popesfm.sfm.state import OutputLayout, atomic_write_json, write_model_atomic
    from popesfm.synthetic import cam_from_object, load_gt, load_mask

    gt = load_gt(scene)
    rng = np.random.default_rng(seed)
    X, N = _sample_box_surface(gt["object"]["bbox_min"], gt["object"]["bbox_max"], n_points, rng)
    entries = [gt["prompt"]] + gt["images"]
    rec = pycolmap.Reconstruction()
    col_sum = np.zeros((n_points, 3))
    seen = np.zeros(n_points, int)
    obs: list[list[tuple[int, int]]] = [[] for _ in range(n_points)]
    lay = OutputLayout(out)
    lay.masks.mkdir(parents=True, exist_ok=True)
    for k, e in enumerate(entries, start=1):
        K = e["K"]
        cam = pycolmap.Camera.create_from_model_name(k, "PINHOLE", float(K[0, 0]), int(e["width"]), int(e["height"]))
        cam.params = [K[0, 0], K[1, 1], K[0, 2], K[1, 2]]
        rec.add_camera_with_trivial_rig(cam)
        R, t = e["R"], e["t"]
        C = -R.T @ t
        Xc = X @ R.T + t
        uv = Xc[:, :2] / Xc[:, 2:3] @ K[:2, :2].T + K[:2, 2]
        img = cv2.cvtColor(cv2.imread(e["path"]), cv2.COLOR_BGR2RGB)
        mask = load_mask(e)
        cv2.imwrite(str(lay.mask_path(e["name"])), mask.astype(np.uint8) * 255)
        h, w = mask.shape
        inside = (Xc[:, 2] > 0) & (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv[:, 0] < w) & (uv[:, 1] < h)
        facing = np.einsum("ij,ij->i", N, C - X) > 0
        vis = inside & facing
        px = np.clip(uv[vis].astype(int), 0, [w - 1, h - 1])
        ok = mask[px[:, 1], px[:, 0]]
        idx = np.flatnonzero(vis)[ok]
        col_sum[idx] += img[px[ok, 1], px[ok, 0]]
        seen[idx] += 1
        image = pycolmap.Image(name=e["name"], keypoints=uv[idx], camera_id=k, image_id=k)
        rec.add_image_with_trivial_frame(image, cam_from_object(e))
        for j, p in enumerate(idx):
            obs[p].append((k, j))
    for p in np.flatnonzero(seen >= 2):
        track = pycolmap.Track()
        for k, j in obs[p]:
            track.add_element(k, j)
        pid = rec.add_point3D(X[p], track, (col_sum[p] / seen[p]).astype(np.uint8))
        for k, j in obs[p]:
            rec.image(k).set_point3D_for_point2D(j, pid)
    write_model_atomic(rec, lay.sparse)
    views = [{"name": e["name"], "status": "registered", "reason": "", "seconds": {}} for e in gt["images"]]
    report = {
        "version": 1,
        "images_dir": str((scene / "images").resolve()),
        "prompt": {"name": gt["prompt"]["name"], "path": str(Path(gt["prompt"]["path"]).resolve())},
        "views": views,
        "totals": {"registered": len(views), "views": len(views), "points": rec.num_points3D()},
        "config": {"source": "synthetic ground truth (pipelines/viewer_screenshot.py)"},
        "finished": True,
    }
    atomic_write_json(lay.report, report)
    return out


def render_screenshot(out_dir: Path, png: Path, chromium: str | None = None, show: str | None = None) -> Path:
    """Serve ``out_dir`` with the viewer, load it in headless chromium, save the page as ``png``."""
    from _browser import Browser

    from popesfm.sfm.state import OutputLayout, read_report
    from popesfm.viewer import view_output
    from popesfm.viewer.scene import load_mask, load_rgb

    viewer = view_output(out_dir, port=0, block=False, verbose=False)
    try:
        report = read_report(out_dir)
        names = [v["name"] for v in report["views"] if v.get("status") == "registered"]
        name = show or (names[len(names) // 2] if names else None)
        if name is not None:
            img = load_rgb(Path(report["images_dir"]) / name, 640)
            mp = OutputLayout(out_dir).mask_path(name)
            viewer.show_view(name, img, load_mask(mp) if mp.is_file() else None, stage="retrieved mask")
        viewer.wait_until_idle(60)
        with Browser(width=1600, height=900, binary=chromium, timeout=60) as b:
            b.goto(viewer.url)
            b.wait_for("document.body.innerText.includes('views registered')", timeout=60)
            # close viser's "software WebGL" notice (headless chromium renders with SwiftShader)
            b.evaluate("""(() => { const sel = '.mantine-Notification-root, [role=alert]';
                                   for (const n of document.querySelectorAll(sel))
                                       { if (n.innerText.includes('WebGL')) n.remove(); } })()""")
            time.sleep(3.0)
            b.screenshot(png)
    finally:
        viewer.close()
    return png


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=None, help="output folder to show (default: synthetic GT)")
    ap.add_argument("--png", type=Path, default=ROOT / "docs" / "viewer.png")
    ap.add_argument("--views", type=int, default=12)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--show", default=None, help="view shown in the current-view panel")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="popesfm-shot-") as tmp:
        out = args.out
        if out is None:
            from popesfm.synthetic import SceneConfig, generate_scene

            scene = Path(tmp) / "scene"
            generate_scene(scene, SceneConfig(views=args.views, seed=args.seed))
            out = output_from_ground_truth(scene, Path(tmp) / "out")
        args.png.parent.mkdir(parents=True, exist_ok=True)
        print(render_screenshot(out, args.png, show=args.show))


if __name__ == "__main__":
    raise SystemExit(main())
