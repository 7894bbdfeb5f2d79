"""LM-O: accuracy of the incremental reconstruction as the number of views grows (2, 4, 8, 16).

Per LM-O object (BOP scene 000002; see ../shared/data/README.md): the frames in which the object is at least
``--min-visib`` visible (BOP ``visib_fract``); one of them (the middle one in frame order) is the prompt,
cropped to the object's ``bbox_visib`` enlarged 30 % (``datasets.prompt_crop``, 512 px, crop intrinsics);
16 others, evenly spread in frame order over those within ``--max-angle`` (40) degrees of GT rotation from
the prompt (widened in 10-degree steps where fewer qualify), are the views, and the N-view sets (N = 2, 4, 8,
16) are evenly spaced subsets of those 16 (nested): the same range of viewpoints, covered more densely.
Only the object's pixels are used: each frame's object mask is
**rendered from the CAD model at the GT pose** (``models_eval``; painter's algorithm over every annotated
object of the frame, so annotated occluders are cut out; the unannotated benchvise and cables are not) and
given to both methods (popesfm ``--masks``; COLMAP ``mask_path``).  The true intrinsics are given.

Metrics (the objects moved during the recording, so only object-relative poses are valid):

* ``prompt-rel``: per registered view, the rotation error of its pose relative to the prompt camera (the
  reconstruction's world frame) against ``R_m2c(view) R_m2c(prompt)^T``, smallest over the object's
  discrete symmetries; the median over the registered views.  Baseline ``identity``: R = I for every view
  (always "registered"), i.e. the median GT rotation between prompt and views.
* ``pairwise``: median relative-rotation error over all pairs of registered views (gauge-free, no prompt);
  computed for popesfm, pycolmap's SIFT pipeline on the same masked frames, and identity.

Writes a markdown table (``--out``), a JSON file beside it and a PNG plot (``--plot``).

    python -m pipelines.bench_lmo_views --out /tmp/lmov/results.md --plot docs/lmo_views.png
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

import cv2
import numpy as np

from .datasets import LMO, OBJECTS, LmoPair, kstr, load_lmo, prompt_crop, symmetric_rotation_error, visible_mask


def pick_frames(data, obj_id: int, min_visib: float, n_views: int, max_angle: float) -> tuple[int, list[int], float]:
    """The prompt frame (the middle eligible frame in frame order) and ``n_views`` frames evenly spread (in
    frame order) over the eligible frames whose GT rotation to the prompt is at most ``max_angle`` degrees
    (widened by 10 degrees until there are enough); returns the angle used too."""
    frames = sorted(f for f, d in data.instances.items() if obj_id in d and d[obj_id].visib_fract >= min_visib)
    if len(frames) < n_views + 1:
        raise ValueError(f"object {obj_id}: only {len(frames)} frames with visib_fract >= {min_visib}")
    prompt = frames[len(frames) // 2]
    ang = {f: symmetric_rotation_error(data, _pair(data, obj_id, prompt, f), np.eye(3)) for f in frames}
    while True:
        rest = [f for f in frames if f != prompt and ang[f] <= max_angle]
        if len(rest) >= n_views:
            break
        max_angle += 10.0
    views = [rest[int(round(i))] for i in np.linspace(0, len(rest) - 1, n_views)]
    return prompt, views, max_angle


def subset(views: list[int], n: int) -> list[int]:
    return [views[int(round(i))] for i in np.linspace(0, len(views) - 1, n)]


def prepare(data, obj_id: int, prompt_frame: int, views: list[int], root: Path) -> dict:
    """``root/images`` (the full frames), ``root/masks`` (rendered visible masks), ``root/prompt.png``."""
    from popesfm.crop import make_crop
    from popesfm.io import load_image

    if root.exists():
        shutil.rmtree(root)
    (root / "images").mkdir(parents=True)
    (root / "masks").mkdir()
    for f in views:
        name = f"{f:06d}.jpg"
        shutil.copy(data.image_path(f), root / "images" / name)
        m = visible_mask(data, f, obj_id, (480, 640))
        cv2.imwrite(str(root / "masks" / f"{f:06d}.png"), m.astype(np.uint8) * 255)
    inst = data.instances[prompt_frame][obj_id]
    pair = LmoPair(
        id="prompt",
        obj_id=obj_id,
        frame_a=prompt_frame,
        frame_b=prompt_frame,
        R_gt=np.eye(3),
        t_gt=np.zeros(3),
        angle_gt=0.0,
        bin=0,
        box_a=inst.box_visib.copy(),
        box_b=inst.box_visib.copy(),
    )
    c = prompt_crop(data, pair)
    img = load_image(data.image_path(prompt_frame))
    m = visible_mask(data, prompt_frame, obj_id, img.shape[:2])
    cm = make_crop(img, inst.box_visib, K=data.K[prompt_frame], size=512, enlarge=1.3, square=True, mask=m)
    cv2.imwrite(str(root / "prompt.png"), cv2.cvtColor(c.image, cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(root / "masks" / "prompt.png"), np.asarray(cm.mask, np.uint8) * 255)
    return {"K": data.K[views[0]], "prompt_K": np.asarray(c.K, float)}


def _pair(data, obj_id, fa, fb) -> LmoPair:
    a = data.instances[fa][obj_id]
    return LmoPair(
        id="",
        obj_id=obj_id,
        frame_a=fa,
        frame_b=fb,
        R_gt=np.eye(3),
        t_gt=np.zeros(3),
        angle_gt=0.0,
        bin=0,
        box_a=a.box_visib,
        box_b=data.instances[fb][obj_id].box_visib,
    )


def score(
    data, obj_id: int, prompt_frame: int, views: list[int], poses: dict[int, np.ndarray], with_prompt: bool
) -> dict:
    """``poses``: frame -> R cam_from_world (world = prompt camera when ``with_prompt``)."""
    out: dict = {"registered": len(poses), "views": len(views)}
    if with_prompt:
        errs = [symmetric_rotation_error(data, _pair(data, obj_id, prompt_frame, f), R) for f, R in poses.items()]
        out["prompt_rel_median"] = float(np.median(errs)) if errs else float("nan")
        out["prompt_rel"] = {str(f): round(e, 2) for f, e in zip(poses, errs)}
    reg = sorted(poses)
    pe = []
    for i, fa in enumerate(reg):
        for fb in reg[i + 1 :]:
            pe.append(symmetric_rotation_error(data, _pair(data, obj_id, fa, fb), poses[fb] @ poses[fa].T))
    out["pairwise_median"] = float(np.median(pe)) if pe else float("nan")
    return out


def _crop_intrinsics_allowed() -> None:
    """A prompt crop's principal point is negative when the object lies right of / below the frame's centre
    (``cx_crop = (cx - x0) * scale``); ``popesfm.io.parse_intrinsics`` rejects that (input validation meant
    for whole photos), so the benchmark parses the prompt's intrinsics itself."""
    import popesfm.sfm.inputs as inputs_mod
    from popesfm.io import Intrinsics

    def parse(text: str) -> Intrinsics:
        fx, fy, cx, cy = (float(v) for v in text.split(","))
        return Intrinsics(fx, fy, cx, cy)

    inputs_mod.parse_intrinsics = parse


def run_popesfm(root: Path, info: dict, out: Path, seed_cache: Path | None) -> tuple[dict[int, np.ndarray], dict]:
    from popesfm.sfm.config import ReconstructConfig
    from popesfm.sfm.pipeline import reconstruct
    from popesfm.sfm.run import ReconstructError

    _crop_intrinsics_allowed()

    if out.exists():
        shutil.rmtree(out)
    (out / "cache").mkdir(parents=True)
    if seed_cache is not None and seed_cache.is_dir():  # matches of the same crops from a larger set
        shutil.copytree(seed_cache, out / "cache" / "matches")
    t = time.time()
    try:
        res = reconstruct(
            root / "images",
            root / "prompt.png",
            out,
            ReconstructConfig(),
            intrinsics=kstr(info["K"]),
            prompt_intrinsics=kstr(info["prompt_K"]),
            masks=root / "masks",
            resume=True,
        )
    except ReconstructError as exc:
        return {}, {"error": str(exc), "seconds": time.time() - t}
    poses = {}
    for img in res.reconstruction.images.values():
        if img.has_pose and img.name != res.report["prompt"]["name"]:
            poses[int(Path(img.name).stem)] = img.cam_from_world().rotation.matrix()
    reasons = {v["name"]: v["reason"] for v in res.report["views"] if v["status"] != "registered"}
    return poses, {"seconds": time.time() - t, "reasons": reasons, "retry": res.report.get("retry", [])}


def run_colmap(root: Path, info: dict, out: Path) -> tuple[dict[int, np.ndarray], dict]:
    import pycolmap

    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    t = time.time()
    ro = pycolmap.ImageReaderOptions()
    ro.camera_model = "PINHOLE"
    K = info["K"]
    ro.camera_params = ",".join(f"{v:.6f}" for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
    mdir = out / "masks"
    mdir.mkdir()
    names = sorted(p.name for p in (root / "images").iterdir())
    for n in names:  # COLMAP reads mask_path/NAME.png (0 = ignore)
        shutil.copy(root / "masks" / (Path(n).stem + ".png"), mdir / (n + ".png"))
    ro.mask_path = str(mdir)
    from .bench_reconstruct import colmap_sift_mapping

    try:
        recs = colmap_sift_mapping(out / "database.db", root / "images", names, ro, out / "sparse")
    except Exception as exc:  # noqa: BLE001
        return {}, {"error": str(exc), "seconds": time.time() - t}
    if not recs:
        return {}, {"error": "no model", "seconds": time.time() - t}
    rec = max(recs.values(), key=lambda r: r.num_reg_images())
    poses = {
        int(Path(im.name).stem): im.cam_from_world().rotation.matrix() for im in rec.images.values() if im.has_pose
    }
    return poses, {"seconds": time.time() - t}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--objects", default=",".join(str(o) for o in OBJECTS))
    ap.add_argument("--views", default="16,8,4,2", help="set sizes (the largest first: its matches seed the rest)")
    ap.add_argument("--min-visib", type=float, default=0.7)
    ap.add_argument("--max-angle", type=float, default=40.0, help="views within this GT rotation of the prompt")
    ap.add_argument("--methods", default="popesfm,colmap,identity")
    ap.add_argument("--work", default="/tmp/popesfm_bench_lmo_views")
    ap.add_argument("--out", default="/tmp/popesfm_bench_lmo_views/results.md")
    ap.add_argument("--plot", default=None)
    args = ap.parse_args(argv)
    data = load_lmo(LMO)
    sizes = sorted((int(s) for s in args.views.split(",")), reverse=True)
    methods = [m.strip() for m in args.methods.split(",")]
    work = Path(args.work)
    results = []
    for obj in [int(o) for o in args.objects.split(",")]:
        prompt, views16, max_angle = pick_frames(data, obj, args.min_visib, sizes[0], args.max_angle)
        seed = None
        for n in sizes:
            views = subset(views16, n)
            root = work / f"o{obj:02d}" / f"n{n:02d}" / "data"
            info = prepare(data, obj, prompt, views, root)
            gt_angles = [symmetric_rotation_error(data, _pair(data, obj, prompt, f), np.eye(3)) for f in views]
            base = {
                "object": OBJECTS[obj],
                "obj_id": obj,
                "n": n,
                "prompt_frame": prompt,
                "frames": views,
                "max_angle": max_angle,
                "gt_prompt_angle_median": float(np.median(gt_angles)),
            }
            for m in methods:
                print(f"[{OBJECTS[obj]} n={n}] {m} ...", flush=True)
                if m == "popesfm":
                    out = root.parent / "popesfm"
                    poses, extra = run_popesfm(root, info, out, seed)
                    seed = out / "cache" / "matches" if seed is None else seed
                    r = score(data, obj, prompt, views, poses, with_prompt=True)
                elif m == "colmap":
                    poses, extra = run_colmap(root, info, root.parent / "colmap")
                    r = score(data, obj, prompt, views, poses, with_prompt=False)
                elif m == "identity":
                    poses, extra = {f: np.eye(3) for f in views}, {"seconds": 0.0}
                    r = score(data, obj, prompt, views, poses, with_prompt=True)
                else:
                    raise SystemExit(f"unknown method {m}")
                r.update(base)
                r.update({"method": m, **extra})
                results.append(r)
                print({k: v for k, v in r.items() if k not in ("prompt_rel", "reasons", "retry", "frames")}, flush=True)
            Path(args.out).parent.mkdir(parents=True, exist_ok=True)
            Path(args.out).with_suffix(".json").write_text(json.dumps(results, indent=1, default=float))
    write_table(results, Path(args.out))
    if args.plot:
        plot(results, Path(args.plot))
    return 0


def _f(x, nd=1) -> str:
    return "-" if x is None or not np.isfinite(x) else f"{x:.{nd}f}"


def write_table(results: list[dict], path: Path) -> None:
    rows = [
        "| object | N | popesfm registered | popesfm prompt-rel median (deg) | identity prompt-rel median | "
        "popesfm pairwise median | colmap registered | colmap pairwise median | identity pairwise median | "
        "popesfm s |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    key = {}
    for r in results:
        key.setdefault((r["object"], r["n"]), {})[r["method"]] = r
    for (obj, n), d in key.items():
        p, c, i = d.get("popesfm", {}), d.get("colmap", {}), d.get("identity", {})
        rows.append(
            f"| {obj} | {n} | {p.get('registered', '-')}/{n} | {_f(p.get('prompt_rel_median'))} | "
            f"{_f(i.get('prompt_rel_median'))} | {_f(p.get('pairwise_median'))} | "
            f"{c.get('registered', '-')}/{n} | {_f(c.get('pairwise_median'))} | {_f(i.get('pairwise_median'))} | "
            f"{_f(p.get('seconds'), 0)} |"
        )
    path.write_text("\n".join(rows) + "\n")
    print("\n".join(rows))


def plot(results: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    objs = sorted({r["object"] for r in results}, key=lambda o: [k for k, v in OBJECTS.items() if v == o][0])
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    cmap = plt.get_cmap("tab10")
    for k, o in enumerate(objs):
        rs = sorted((r for r in results if r["object"] == o and r["method"] == "popesfm"), key=lambda r: r["n"])
        ids = sorted((r for r in results if r["object"] == o and r["method"] == "identity"), key=lambda r: r["n"])
        ns = [r["n"] for r in rs]
        axes[0].plot(ns, [r.get("prompt_rel_median", np.nan) for r in rs], "o-", color=cmap(k), label=o)
        axes[0].plot([r["n"] for r in ids], [r["prompt_rel_median"] for r in ids], ":", color=cmap(k), alpha=0.6)
        axes[1].plot(ns, [r["registered"] / r["n"] for r in rs], "o-", color=cmap(k), label=o)
    axes[0].set_xscale("log", base=2)
    axes[1].set_xscale("log", base=2)
    for ax in axes:
        ax.set_xticks([2, 4, 8, 16])
        ax.set_xticklabels(["2", "4", "8", "16"])
        ax.set_xlabel("number of views")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("median rotation error vs prompt (deg)\nsolid: popesfm (registered views), dotted: R = I")
    axes[1].set_ylabel("fraction of views registered")
    axes[0].legend(fontsize=8, ncol=2)
    fig.suptitle("LM-O scene 000002: popesfm reconstruction accuracy vs number of views (rendered GT masks)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    raise SystemExit(main())
